"""``/healthz`` (alive), ``/readyz`` (database, broker, registry), ``/metrics`` (Prometheus)."""

from __future__ import annotations

import redis
from fastapi import APIRouter, Response
from fastapi.responses import JSONResponse, PlainTextResponse
from prometheus_client import CONTENT_TYPE_LATEST, generate_latest
from sqlalchemy import func, select, text

from mentalsim.storage import Model
from mentalsim_api.deps import StateDep

router = APIRouter(tags=["health"])


@router.get("/healthz")
def healthz() -> dict[str, str]:
    return {"status": "alive"}


@router.get("/readyz", responses={503: {"description": "a dependency is unreachable"}})
def readyz(state: StateDep):
    checks: dict[str, str] = {}
    try:
        state.ensure_migrated()
        with state.sessions() as session:
            session.execute(text("SELECT 1"))
            champions = session.scalar(
                select(func.count()).select_from(Model).where(Model.status == "champion")
            )
        checks["database"] = "ok"
        checks["models"] = f"{champions} champion(s)"
    except Exception as error:  # any driver error means: not ready
        checks["database"] = f"unreachable: {type(error).__name__}"
    try:
        redis.Redis.from_url(state.settings.redis_url, socket_timeout=1).ping()
        checks["broker"] = "ok"
    except redis.RedisError as error:
        checks["broker"] = f"unreachable: {type(error).__name__}"
    ready = checks["database"] == "ok" and checks["broker"] == "ok"
    return JSONResponse({"ready": ready, **checks}, status_code=200 if ready else 503)


@router.get(
    "/metrics",
    response_class=PlainTextResponse,
    responses={200: {"content": {"text/plain": {}}, "description": "Prometheus text format"}},
)
def metrics() -> Response:
    return Response(generate_latest(), media_type=CONTENT_TYPE_LATEST)
