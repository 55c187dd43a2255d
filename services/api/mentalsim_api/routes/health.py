"""``/healthz`` (alive), ``/readyz`` (database, broker, registry), ``/metrics`` (Prometheus).

They are ``async``, so they never wait for a thread of the pool that the other (sync) routes
share, however busy planning keeps it (S1); ``/readyz`` runs its blocking checks in a small
executor of its own, bounded by :data:`READY_TIMEOUT`.
"""

from __future__ import annotations

import asyncio

import redis
from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse
from prometheus_client import CONTENT_TYPE_LATEST
from sqlalchemy import func, select, text

from mentalsim.factory.storage import Model, ModelStatus
from mentalsim_api.deps import State, StateDep
from mentalsim_api.metrics import exposition
from mentalsim_api.schemas import Health, Readiness

router = APIRouter(tags=["health"])
READY_TIMEOUT = 5.0  # seconds: checks slower than this count as unreachable


@router.get("/healthz")
async def healthz() -> Health:
    """The process is alive (it never waits behind planning)."""
    return Health(status="alive")


def _database(state: State) -> tuple[str, str | None]:
    try:
        state.ensure_migrated()
        with state.sessions() as session:
            session.execute(text("SELECT 1"))
            champions = session.scalar(
                select(func.count()).select_from(Model).where(Model.status == ModelStatus.CHAMPION)
            )
        return "ok", f"{champions} champion(s)"
    except Exception as error:  # any driver error means: not ready
        return f"unreachable: {type(error).__name__}", None


def _broker(state: State) -> str:
    try:
        redis.Redis.from_url(state.settings.redis_url, socket_timeout=1).ping()
        return "ok"
    except redis.RedisError as error:
        return f"unreachable: {type(error).__name__}"


async def _check(state: State, check):
    loop = asyncio.get_running_loop()
    return await asyncio.wait_for(
        loop.run_in_executor(state.readiness, check, state), READY_TIMEOUT
    )


@router.get(
    "/readyz",
    response_model=Readiness,
    responses={503: {"model": Readiness, "description": "a dependency is unreachable"}},
)
async def readyz(state: StateDep) -> JSONResponse:
    """200 when the database and the broker answer (and the registry is readable), else 503
    with what failed."""
    checks: dict[str, str] = {}
    try:
        checks["database"], models = await _check(state, _database)
        if models is not None:
            checks["models"] = models
    except TimeoutError:
        checks["database"] = f"unreachable: no answer within {READY_TIMEOUT:g} s"
    try:
        checks["broker"] = await _check(state, _broker)
    except TimeoutError:
        checks["broker"] = f"unreachable: no answer within {READY_TIMEOUT:g} s"
    ready = checks["database"] == "ok" and checks["broker"] == "ok"
    body = Readiness(ready=ready, **checks).model_dump(exclude_none=True)
    return JSONResponse(body, status_code=200 if ready else 503)


@router.get(
    "/metrics",
    response_class=Response,  # not JSON: the 200 below is the only answer
    responses={200: {
        "content": {CONTENT_TYPE_LATEST.split(";")[0]: {"schema": {"type": "string"}}},
        "description": "Prometheus text exposition format",
    }},
)  # fmt: skip
def metrics(state: StateDep) -> Response:
    """Requests by route and status and latency histograms of every API worker, and the
    factory's jobs, queue depth, workers, plans per hour and champions' tau_w (Prometheus)."""
    return Response(exposition(state), media_type=CONTENT_TYPE_LATEST)
