"""The HTTP answer of an error, the same in the API and the dashboard.

A library error answers by its role (:mod:`mentalsim.errors`); an infrastructure error is not
the user's: a database that is down, locked or saturated is a 503 with ``Retry-After``, a
concurrent change that won a race a 409. The input is never echoed: it may hold a NaN, which
is not JSON.
"""

from __future__ import annotations

import logging

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import JSONResponse
from sqlalchemy.exc import DataError, IntegrityError, OperationalError
from sqlalchemy.exc import TimeoutError as SQLAlchemyTimeoutError

from mentalsim.errors import (
    BusyError,
    ConflictError,
    MentalsimError,
    NotFoundError,
    UnavailableError,
)

RETRY_AFTER = 5  # seconds a client waits before retrying after a 503

#: Role -> status, most specific first: an error takes the first role it has.
ROLES: tuple[tuple[type[MentalsimError], int], ...] = (
    (NotFoundError, 404),
    (ConflictError, 409),
    (BusyError, 429),
    (UnavailableError, 503),
    (MentalsimError, 422),
)
UNAVAILABLE = "the database is unavailable (down, locked or busy); retry later"
RACE = "a concurrent request changed the same data first; retry"
UNSTORABLE = (
    "a value of the request cannot be stored or searched for (a NUL character, a number out "
    "of range)"
)


def status_of(error: MentalsimError) -> int:
    """The HTTP status of a library error, by its role."""
    return next(status for role, status in ROLES if isinstance(error, role))


def install_error_handlers(app: FastAPI, log: logging.Logger) -> None:
    """Answer every library, validation and database error of ``app`` as ``{"detail": ...}``
    with the status of its role; ``log`` records each 503."""

    @app.exception_handler(MentalsimError)
    async def _library(request: Request, error: MentalsimError):
        status = status_of(error)
        if status == 503:
            return _unavailable(request, error, log)
        headers = {"Retry-After": str(error.retry_after)} if isinstance(error, BusyError) else None
        return JSONResponse({"detail": str(error)}, status_code=status, headers=headers)

    @app.exception_handler(OperationalError)
    @app.exception_handler(SQLAlchemyTimeoutError)
    async def _database(request: Request, error: Exception):
        return _unavailable(request, error, log)

    @app.exception_handler(IntegrityError)
    async def _race(request: Request, error: IntegrityError):
        return JSONResponse({"detail": RACE}, status_code=409)

    @app.exception_handler(DataError)
    async def _unstorable(request: Request, error: DataError):
        return JSONResponse({"detail": UNSTORABLE}, status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, error: RequestValidationError):
        return invalid_request(error)


def invalid_request(error: RequestValidationError) -> JSONResponse:
    """400 for a body that is not JSON; 422 naming each wrong field and what is wrong."""
    errors = error.errors()
    broken = [e for e in errors if e["type"] == "json_invalid"]
    if broken:
        reason = broken[0].get("ctx", {}).get("error", "cannot be parsed")
        return JSONResponse({"detail": f"malformed JSON body: {reason}"}, status_code=400)
    problems = [f"{_field(e['loc'])}: {_message(e)}" for e in errors]
    return JSONResponse({"detail": "; ".join(problems)}, status_code=422)


def _unavailable(request: Request, error: Exception, log: logging.Logger) -> JSONResponse:
    log.warning("503 on %s: %s", request.url.path, type(error).__name__)
    return JSONResponse(
        {"detail": UNAVAILABLE}, status_code=503, headers={"Retry-After": str(RETRY_AFTER)}
    )


def _message(error: dict) -> str:
    """Pydantic's message, without the "Value error, " of a validator's own ValueError."""
    if error["type"] == "value_error" and "error" in error.get("ctx", {}):
        return str(error["ctx"]["error"])
    return error["msg"]


def _field(loc) -> str:
    return ".".join(str(part) for part in loc if part != "body") or "body"
