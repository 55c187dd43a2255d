"""The dashboard application: the page in ``static/``, its JSON under ``/api``, read only.

The page polls the JSON every ``MENTALSIM_DASHBOARD_REFRESH`` seconds (default 3); nothing
here writes to the database but the schema migration every service runs at start. The replay
(``POST /api/replay``) simulates in this process and stores nothing.
"""

from __future__ import annotations

import math
import os
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI, Request
from fastapi.exceptions import RequestValidationError
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from mentalsim import __version__
from mentalsim.errors import MentalsimError
from mentalsim.factory.campaigns import CampaignError
from mentalsim.factory.settings import load_settings
from mentalsim.factory.storage import make_engine, make_sessions, migrate
from mentalsim.sequencing import NoModelError
from mentalsim_dashboard.deps import ReplayBusy, State
from mentalsim_dashboard.routes import campaigns, factory, replay

STATIC = Path(__file__).parent / "static"


def _finite(value: Any) -> Any:
    """``value`` with NaN and infinities as ``None``: JSON has no NaN."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


class FiniteJSONResponse(JSONResponse):
    def render(self, content: Any) -> bytes:
        return super().render(_finite(content))


def create_app() -> FastAPI:
    settings = load_settings()
    migrate(settings.database_url)

    @asynccontextmanager
    async def lifespan(app: FastAPI):
        yield
        app.state.mentalsim.close()

    app = FastAPI(
        lifespan=lifespan,
        title="mentalsim dashboard",
        summary="Learning curve, preference patterns, Table 2, factory, its history and models, "
        "read only",
        version=__version__,
        default_response_class=FiniteJSONResponse,
    )
    app.state.mentalsim = State(
        settings=settings,
        sessions=make_sessions(make_engine(settings.database_url)),
        refresh=float(os.environ.get("MENTALSIM_DASHBOARD_REFRESH", "3")),
    )
    app.include_router(campaigns.router)
    app.include_router(factory.router)
    app.include_router(replay.router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    @app.exception_handler(CampaignError)
    @app.exception_handler(NoModelError)
    async def _unknown(request: Request, error: MentalsimError):
        return JSONResponse({"detail": str(error)}, status_code=404)

    @app.exception_handler(MentalsimError)
    async def _invalid_scene(request: Request, error: MentalsimError):
        return JSONResponse({"detail": str(error)}, status_code=422)

    @app.exception_handler(RequestValidationError)
    async def _invalid(request: Request, error: RequestValidationError):
        # never echo the input: it may hold a NaN, which is not JSON
        broken = [e for e in error.errors() if e["type"] == "json_invalid"]
        if broken:
            reason = broken[0].get("ctx", {}).get("error", "cannot be parsed")
            return JSONResponse({"detail": f"malformed JSON body: {reason}"}, status_code=400)
        problems = [
            f"{'.'.join(str(p) for p in e['loc'] if p != 'body') or 'body'}: "
            + str(e.get("ctx", {}).get("error", e["msg"]))
            for e in error.errors()
        ]
        return JSONResponse({"detail": "; ".join(problems)}, status_code=422)

    @app.exception_handler(ReplayBusy)
    async def _busy(request: Request, error: ReplayBusy):
        return JSONResponse({"detail": str(error)}, status_code=429, headers={"Retry-After": "1"})

    return app
