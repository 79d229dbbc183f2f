"""``GET /healthz`` (liveness and database) and ``GET /metrics`` (Prometheus); neither needs a key."""

from __future__ import annotations

import anyio
from fastapi import APIRouter, Depends, Response

import physiopose
from physiopose.service import metrics
from physiopose.service.context import ServiceContext, get_context, json_response
from physiopose.service.models import Health

router = APIRouter(tags=["operations"])


@router.get("/healthz", response_model=Health, summary="Liveness and database check")
async def healthz(ctx: ServiceContext = Depends(get_context)) -> Response:
    from physiopose.service.migrate import current_revision

    try:
        await anyio.to_thread.run_sync(ctx.storage.ping)
        rev = await anyio.to_thread.run_sync(current_revision, ctx.db_url)
        return json_response(
            {"status": "ok", "version": physiopose.__version__, "database": "ok", "schema_revision": rev}
        )
    except Exception as exc:  # noqa: BLE001
        return json_response(
            {
                "status": "degraded",
                "version": physiopose.__version__,
                "database": f"error: {type(exc).__name__}",
                "schema_revision": None,
            },
            503,
        )


@router.get(
    "/metrics",
    summary="Prometheus metrics (text exposition format)",
    response_class=Response,
    responses={200: {"content": {"text/plain": {}}}},
)
async def get_metrics() -> Response:
    body, ctype = metrics.render()
    return Response(body, media_type=ctype)
