"""The API application: assembled here; routes in ``routes/``, dependencies in ``deps.py``,
middleware in ``middleware.py``, error answers in :mod:`mentalsim.app.http`."""

from __future__ import annotations

import logging
from contextlib import asynccontextmanager

from fastapi import FastAPI
from fastapi.middleware.trustedhost import TrustedHostMiddleware
from sqlalchemy.exc import OperationalError

from mentalsim import __version__
from mentalsim.app.http import install_error_handlers
from mentalsim.factory.registry import RegistryChampions
from mentalsim.factory.settings import Settings, load_settings
from mentalsim.factory.storage import make_engine, make_sessions, migrate, reader
from mentalsim_api.deps import State
from mentalsim_api.middleware import BodyLimit, Measure
from mentalsim_api.routes import campaigns, health, models, sequence, simulate
from mentalsim_api.security import load_or_create_key

log = logging.getLogger("mentalsim.api")


def create_app(settings: Settings | None = None) -> FastAPI:
    """The API on ``settings`` (default: read from the environment)."""
    settings = settings or load_settings()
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
        champions=RegistryChampions(reader(engine)),
        api_key=load_or_create_key(settings),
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

    install_error_handlers(app, log)
    app.add_middleware(BodyLimit)
    app.add_middleware(Measure)

    # S6: a page that DNS-rebinds its own name to this machine sends that name as Host: 400
    app.add_middleware(TrustedHostMiddleware, allowed_hosts=list(settings.api_allowed_hosts))
    return app
