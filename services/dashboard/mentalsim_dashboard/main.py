"""The dashboard application: the page in ``static/``, its JSON under ``/api``, read only.

The page polls the JSON every ``MENTALSIM_DASHBOARD_REFRESH`` seconds (default 3); nothing
here writes to the database but the schema migration every service runs at start. The replay
(``POST /api/replay``) simulates in this process and stores nothing.
"""

from __future__ import annotations

import logging
import math
from contextlib import asynccontextmanager
from pathlib import Path
from typing import Any

from fastapi import FastAPI
from fastapi.responses import FileResponse, JSONResponse
from fastapi.staticfiles import StaticFiles

from mentalsim import __version__
from mentalsim.app.http import install_error_handlers
from mentalsim.factory.registry import RegistryChampions
from mentalsim.factory.settings import Settings, load_settings
from mentalsim.factory.storage import make_engine, make_sessions, migrate, reader
from mentalsim_dashboard.deps import State
from mentalsim_dashboard.routes import campaigns, factory, replay

STATIC = Path(__file__).parent / "static"
log = logging.getLogger("mentalsim.dashboard")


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


def create_app(settings: Settings | None = None) -> FastAPI:
    """The dashboard on ``settings`` (default: read from the environment)."""
    settings = settings or load_settings()
    migrate(settings.database_url)
    engine = make_engine(settings.database_url)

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
        sessions=make_sessions(engine),
        refresh=settings.dashboard_refresh,
        champions=RegistryChampions(reader(engine)),
    )
    app.include_router(campaigns.router)
    app.include_router(factory.router)
    app.include_router(replay.router)
    app.mount("/static", StaticFiles(directory=STATIC), name="static")

    @app.get("/", include_in_schema=False)
    def index() -> FileResponse:
        return FileResponse(STATIC / "index.html")

    install_error_handlers(app, log)
    return app
