"""``GET /healthz`` (liveness and database) and ``GET /metrics`` (Prometheus); neither needs a key."""

from __future__ import annotations

import anyio
from fastapi import APIRouter, Response

import physiopose
from physiopose.service import metrics
from physiopose.service.deps import ContextDep
from physiopose.service.models import Health

router = APIRouter(tags=["operations"])


@router.get(
    "/healthz",
    summary="Liveness and database check",
    responses={503: {"model": Health, "description": "the database cannot be reached"}},
)
async def healthz(ctx: ContextDep, response: Response) -> Health:
    from physiopose.service.migrate import current_revision

    try:
        await anyio.to_thread.run_sync(ctx.storage.ping)
        rev = await anyio.to_thread.run_sync(current_revision, ctx.db_url)
    except Exception as exc:  # noqa: BLE001
        response.status_code = 503
        return Health(
            status="degraded",
            version=physiopose.__version__,
            database=f"error: {type(exc).__name__}",
            schema_revision=None,
        )
    return Health(status="ok", version=physiopose.__version__, database="ok", schema_revision=rev)


@router.get(
    "/metrics",
    summary="Prometheus metrics (text exposition format)",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}},
)
async def get_metrics() -> Response:
    body, ctype = metrics.render()
    return Response(body, media_type=ctype)
