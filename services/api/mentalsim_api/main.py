"""The API application: built here, routes in ``routes/``, dependencies in ``deps.py``."""

from __future__ import annotations

import logging
import time
from contextlib import asynccontextmanager

from fastapi import FastAPI, HTTPException, Request
from fastapi.exceptions import RequestValidationError
from fastapi.middleware.trustedhost import TrustedHostMiddleware
from fastapi.responses import JSONResponse
from prometheus_client import Counter, Histogram
from sqlalchemy.exc import DataError, IntegrityError, OperationalError
from sqlalchemy.exc import TimeoutError as SQLAlchemyTimeoutError

from mentalsim import __version__
from mentalsim.errors import ConflictError, MentalsimError, UnavailableError
from mentalsim.factory.settings import load_settings
from mentalsim.factory.storage import make_engine, make_sessions, migrate, reader
from mentalsim.sequencing import NoModelError
from mentalsim_api.admission import PlanningBusy
from mentalsim_api.champions import Champions
from mentalsim_api.deps import State
from mentalsim_api.routes import campaigns, health, models, sequence, simulate
from mentalsim_api.security import load_or_create_key

MAX_BODY = 256 * 1024  # bytes: a 12-object scene is about 3 kB
TOO_LARGE = f"request body larger than {MAX_BODY} bytes"
RETRY_AFTER = 5  # seconds a client waits before retrying after a 503

log = logging.getLogger("mentalsim.api")

REQUESTS = Counter("mentalsim_api_requests_total", "HTTP requests", ["route", "status"])
LATENCY = Histogram("mentalsim_api_request_seconds", "HTTP request latency", ["route"])


class BodyLimit:
    """Refuse bodies over ``MAX_BODY`` with 413, counting bytes even without Content-Length."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        declared = dict(scope.get("headers", [])).get(b"content-length")
        if declared is not None and declared.isdigit() and int(declared) > MAX_BODY:
            response = JSONResponse({"detail": TOO_LARGE}, status_code=413)
            return await response(scope, receive, send)
        seen = 0

        async def counted():
            nonlocal seen
            message = await receive()
            seen += len(message.get("body", b""))
            if seen > MAX_BODY:  # an HTTPException: the body parser lets it through
                raise HTTPException(413, TOO_LARGE)
            return message

        await self.app(scope, counted, send)


class Measure:
    """Count each request by route and status and observe its latency (``/metrics``). Plain
    ASGI, not ``BaseHTTPMiddleware``: that one hides a client's disconnect from the routes
    that stop planning on it (``admission.until_disconnect``)."""

    def __init__(self, app):
        self.app = app

    async def __call__(self, scope, receive, send):
        if scope["type"] != "http":
            return await self.app(scope, receive, send)
        start, status = time.perf_counter(), 500

        async def sent(message):
            nonlocal status
            if message["type"] == "http.response.start":
                status = message["status"]
            await send(message)

        try:
            await self.app(scope, receive, sent)
        finally:
            route = scope.get("route")  # set in this scope by the router
            name = route.path if route is not None else "unmatched"
            REQUESTS.labels(name, str(status)).inc()
            LATENCY.labels(name).observe(time.perf_counter() - start)


def _message(error: dict) -> str:
    """Pydantic's message, without the "Value error, " of a validator's own ValueError."""
    if error["type"] == "value_error" and "error" in error.get("ctx", {}):
        return str(error["ctx"]["error"])
    return error["msg"]


def _field(loc) -> str:
    return ".".join(str(part) for part in loc if part != "body") or "body"


def create_app() -> FastAPI:
    settings = load_settings()
    try:
        migrate(settings.database_url)
        migrated = True
    except OperationalError as error:  # the database is down: start, answer 503, migrate later
        log.warning("database unreachable at start (%s); /readyz migrates it when it is back",
                    type(error).__name__)  # fmt: skip
        migrated = False
    engine = make_engine(settings.database_url)
    sessions = make_sessions(engine)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        app.state.mentalsim.start_planning()
        yield
        app.state.mentalsim.close()

    app = FastAPI(
        lifespan=lifespan,
        title="mentalsim",
        summary="Damage-avoiding removal sequences by mental simulation and learned strategies",
        version=__version__,
    )
    app.state.mentalsim = State(
        settings=settings,
        sessions=sessions,
        champions=Champions(reader(engine)),
        api_key=load_or_create_key(settings.var_dir),
        migrated=migrated,
    )
    for router in (
        sequence.router,
        simulate.router,
        campaigns.router,
        models.router,
        health.router,
    ):
        app.include_router(router)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, error: RequestValidationError):
        # never echo the input: it may hold a NaN, which is not JSON (a 500 otherwise)
        errors = error.errors()
        broken = [e for e in errors if e["type"] == "json_invalid"]
        if broken:
            reason = broken[0].get("ctx", {}).get("error", "cannot be parsed")
            return JSONResponse({"detail": f"malformed JSON body: {reason}"}, status_code=400)
        problems = [f"{_field(e['loc'])}: {_message(e)}" for e in errors]
        return JSONResponse({"detail": "; ".join(problems)}, status_code=422)

    @app.exception_handler(NoModelError)
    async def _no_model(request: Request, error: NoModelError):
        return JSONResponse({"detail": str(error)}, status_code=404)

    @app.exception_handler(ConflictError)
    async def _conflict(request: Request, error: ConflictError):
        return JSONResponse({"detail": str(error)}, status_code=409)

    @app.exception_handler(IntegrityError)
    async def _race(request: Request, error: IntegrityError):  # a concurrent change won
        return JSONResponse(
            {"detail": "a concurrent request changed the same data first; retry"},
            status_code=409,
        )

    @app.exception_handler(DataError)
    async def _unstorable(request: Request, error: DataError):  # e.g. a NUL in a string
        return JSONResponse(
            {"detail": "a value of the request cannot be stored or searched for (a NUL "
                       "character, a number out of range)"},
            status_code=422,
        )  # fmt: skip

    @app.exception_handler(PlanningBusy)
    async def _busy(request: Request, error: PlanningBusy):  # S1: refused at once, not queued
        return JSONResponse(
            {"detail": str(error)},
            status_code=429,
            headers={"Retry-After": str(error.retry_after)},
        )

    @app.exception_handler(UnavailableError)
    @app.exception_handler(OperationalError)
    @app.exception_handler(SQLAlchemyTimeoutError)
    async def _unavailable(request: Request, error: Exception):  # down, locked or saturated
        log.warning("503 on %s: %s", request.url.path, type(error).__name__)
        return JSONResponse(
            {"detail": "the database is unavailable (down, locked or busy); retry later"},
            status_code=503,
            headers={"Retry-After": str(RETRY_AFTER)},
        )

    @app.exception_handler(MentalsimError)
    async def _domain(request: Request, error: MentalsimError):
        return JSONResponse({"detail": str(error)}, status_code=422)

    app.add_middleware(BodyLimit)
    app.add_middleware(Measure)

    # S6: a page that DNS-rebinds its own name to this machine sends that name as Host: 400
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=list(settings.api_allowed_hosts))
    return app
