"""The FastAPI application: ``create_app(db_url, ...)``.

Endpoints (details and message examples in ``docs/SERVICE.md``; the OpenAPI schema is at ``/openapi.json``), one
router each in :mod:`physiopose.service.routers`:

* ``WS /v1/stream`` — frame-by-frame refinement (:mod:`physiopose.service.streams`);
* ``POST /v1/refine`` — a whole recording (landmark JSON, Parquet or CSV, as ``physiopose.io`` reads them);
* ``GET/PUT/DELETE /v1/participants/{id}``, ``GET /v1/participants`` — the learnt bone ratios, per tenant;
* ``GET /v1/sessions/{id}`` and its downloads — a finished recorded stream (:mod:`physiopose.service.records`);
* ``GET /``, ``/web/...``, ``/vendor/...`` — the device page (:mod:`physiopose.service.routers.device_page`);
* ``GET /healthz``, ``GET /metrics``.

There is no endpoint that accepts images or video: the service only ever sees landmarks.

A handler's answer is its response model (:mod:`physiopose.service.models`); one that does not validate (a NaN or
an infinity it computed, which JSON cannot carry) is logged and answered 500 with a one-line detail.
"""

from __future__ import annotations

import asyncio
import contextlib
import gc
import logging
import os
import time
from collections.abc import AsyncIterator, Callable
from concurrent.futures import ThreadPoolExecutor
from dataclasses import replace
from typing import Any

import anyio
from fastapi import FastAPI, Request, Response
from fastapi.exceptions import RequestValidationError, ResponseValidationError
from pydantic import ValidationError
from starlette.exceptions import HTTPException as StarletteHTTPException

import physiopose
from physiopose.service.auth import Authenticator, FailureLimiter
from physiopose.service.budget import make_ledger
from physiopose.service.clock import SYSTEM_CLOCK, Clock
from physiopose.service.context import AuthThrottled, ServiceContext, json_response
from physiopose.service.db import Storage, make_engine
from physiopose.service.fairness import FairShare
from physiopose.service.hardening import BodyLimit, SecurityHeaders, install_log_redaction
from physiopose.service.models import (
    EndedMessage,
    EndMessage,
    ErrorMessage,
    FrameMessage,
    RefineOptions,
    ResultMessage,
    StartedMessage,
    StartMessage,
    format_validation_error,
    one_line,
)
from physiopose.service.routers import device_page, operations, participants, refine, stream
from physiopose.service.routers import sessions as recorded_sessions
from physiopose.service.settings import ENV_DB_URL, ServiceSettings, default_db_url
from physiopose.service.uploads import purge_stale_uploads

__all__ = ["AuthThrottled", "ServiceContext", "app_from_env", "create_app", "warm_up"]

log = logging.getLogger("physiopose.service")


def warm_up() -> float:
    """Run the engine once on a short synthetic recording (loads numba's cache or compiles); returns seconds."""
    from physiopose.synthetic import synthetic_recording

    t = time.perf_counter()
    rec = synthetic_recording(n_frames=12, fps=30.0, seed=0)
    physiopose.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera)
    r = physiopose.Refiner(rec.camera, rec.fps)
    r.step(rec.normalized[0], rec.world[0], rec.visibility[0])
    r.step(None)
    # the stream's compiled frame checks, for every array type its frames come in (JSON, binary float32/64):
    # compiled (or loaded from numba's cache) at the first frame otherwise, a pause of 0.1-0.5 s
    from physiopose.service import framecheck

    framecheck.warm_up()
    return time.perf_counter() - t


async def _heartbeat(ctx: ServiceContext) -> None:
    """Keep this worker's open streams marked alive (the per-key stream limit spans worker processes), and end
    the streams (and forget the cached verification) of keys that were revoked or deleted.

    Every ``stream_heartbeat_s`` on the context's clock (physiopose.service.clock), counted from the end of the
    previous round (a slow database delays the next round, rounds never pile up); the first round one period
    after the worker starts. A round that fails is logged and the next one runs as usual."""
    while True:
        await ctx.clock.sleep(ctx.settings.stream_heartbeat_s)
        try:
            await anyio.to_thread.run_sync(ctx.storage.heartbeat_streams, sorted(ctx.local_streams))
            sessions = list(ctx.local_streams.values())
            key_ids = sorted({s.principal.api_key_id for s in sessions} | ctx.auth.cached_key_ids())
            invalid = await anyio.to_thread.run_sync(ctx.storage.invalid_key_ids, key_ids)
            if invalid:
                ctx.auth.forget(invalid)
                for session in sessions:
                    if session.principal.api_key_id in invalid:
                        session.revoke()
        except Exception:  # noqa: BLE001
            log.exception("stream heartbeat failed")


def _lifespan(ctx: ServiceContext) -> Callable[[FastAPI], contextlib.AbstractAsyncContextManager[None]]:
    """Per worker process: the refine executor, forgetting dead workers' streams, the warm-up, the heartbeat."""
    settings = ctx.settings

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        install_log_redaction()  # again: uvicorn configured its loggers' handlers after create_app
        ctx.refine_slots = asyncio.Semaphore(max(1, settings.max_concurrent_refines))
        ctx.refine_executor = ThreadPoolExecutor(
            max(1, settings.max_concurrent_refines),
            thread_name_prefix="physiopose-refine",
            initializer=refine.lower_priority,
        )
        try:
            spools = await anyio.to_thread.run_sync(purge_stale_uploads)
            if spools:
                log.info("removed %d upload folders of worker processes that are gone", spools)
        except Exception:  # noqa: BLE001
            log.exception("removing stale upload folders failed")
        try:
            purged = await anyio.to_thread.run_sync(ctx.storage.streams.purge_dead)
            if purged:
                log.info("forgot %d open streams of worker processes that are gone", purged)
        except Exception:  # noqa: BLE001
            log.exception("purging the streams of dead workers failed")
        if settings.warmup:
            seconds = await anyio.to_thread.run_sync(warm_up)
            log.info("engine warmed up in %.2f s", seconds)
        # the ~240,000 objects of the imports and the warm-up never die: out of the collector's sight, a full
        # collection no longer walks them (100-400 ms each on this VM, stalling every stream of the worker)
        gc.freeze()
        heartbeat = asyncio.create_task(_heartbeat(ctx))
        try:
            yield
        finally:
            heartbeat.cancel()
            await asyncio.gather(heartbeat, return_exceptions=True)
            ctx.refine_executor.shutdown(wait=False, cancel_futures=True)
            ctx.storage.close()

    return lifespan


async def _validation_error(request: Request, exc: Exception) -> Response:
    # one line, never the offending input (FastAPI's default echoes it, and cannot serialise a NaN)
    assert isinstance(exc, RequestValidationError)
    return json_response({"detail": format_validation_error(exc)}, 422)


async def _http_error(request: Request, exc: Exception) -> Response:
    # every error detail is one bounded line (some quote what a file or a library said about the input)
    assert isinstance(exc, StarletteHTTPException)
    detail = exc.detail if isinstance(exc.detail, str) else str(exc.detail)
    response = json_response({"detail": one_line(detail)}, exc.status_code)
    if exc.headers:
        response.headers.update(exc.headers)
    return response


async def _invalid_response(conn: Request, exc: Exception) -> Response:
    """A handler computed a body its response model refuses (a non-finite number, above all): a bug of the server,
    so a logged 500 with one line naming the field, never the values (nor invalid JSON, nor a silent null).

    ``ResponseValidationError`` is FastAPI's check of a returned value against the route's model; a pydantic
    ``ValidationError`` escaping a handler is a model the handler built itself. (A WebSocket's error is not an
    HTTP response: re-raised, it closes the stream as before.)"""
    if conn.scope.get("type") != "http":
        raise exc
    if isinstance(exc, ResponseValidationError):
        errors = list(exc.errors())
        where = "; ".join(
            ".".join(str(p) for p in e.get("loc", ()) if p != "response") + f": {e.get('msg', 'invalid')}"
            for e in errors[:3]
        )
    else:
        where = format_validation_error(exc)
    log.error("%s %s: the response failed its model (%s)", conn.method, conn.url.path, one_line(where))
    return json_response({"detail": one_line(f"internal error: the response failed its model ({where})")}, 500)


_UNREFERENCED_MODELS = (
    RefineOptions,
    StartMessage,
    FrameMessage,
    EndMessage,
    StartedMessage,
    ResultMessage,
    ErrorMessage,
    EndedMessage,
)
"""Models that no route references directly (the multipart options, the WebSocket messages)."""


def _openapi_with_all_models(app: FastAPI) -> Callable[[], dict[str, Any]]:
    def openapi() -> dict[str, Any]:
        if app.openapi_schema is None:
            spec = FastAPI.openapi(app)
            comps = spec.setdefault("components", {}).setdefault("schemas", {})
            for model in _UNREFERENCED_MODELS:
                js = model.model_json_schema(ref_template="#/components/schemas/{model}")
                comps.update(js.pop("$defs", {}))
                comps.setdefault(model.__name__, js)
            app.openapi_schema = spec
        return app.openapi_schema

    return openapi


def create_app(
    db_url: str | None = None,
    *,
    settings: ServiceSettings | None = None,
    migrate: bool = True,
    clock: Clock = SYSTEM_CLOCK,
    **limits: Any,
) -> FastAPI:
    """Build the service application.

    Args:
        db_url: SQLAlchemy URL of the database (default: ``$PHYSIOPOSE_DB_URL`` or a SQLite file in the user's
            data directory). SQLite files are created; the schema is brought up to date with Alembic.
        settings: limits (:class:`ServiceSettings`); default from ``PHYSIOPOSE_*`` environment variables.
        migrate: run the Alembic migrations now (``physiopose serve`` runs them once before starting workers).
        clock: what the service's timers read (:mod:`physiopose.service.clock`; tests give one they advance).
        **limits: individual :class:`ServiceSettings` fields overriding ``settings``.
    """
    db_url = db_url or default_db_url()
    if settings is None:
        settings = ServiceSettings.from_env(**limits)
    elif limits:
        settings = replace(settings, **limits)
    if migrate:
        from physiopose.service.migrate import upgrade

        upgrade(db_url)
    storage = Storage(db_url, make_engine(db_url, settings.db_pool_size, settings.db_max_overflow))
    ctx = ServiceContext(
        settings,
        storage,
        Authenticator(storage, settings.auth_cache_s, clock=clock.monotonic),
        db_url=db_url,
        failures=FailureLimiter(settings.auth_failures_per_minute, clock=clock.monotonic),
        fair=FairShare(settings.worker_busy_share, clock=clock.monotonic),
        ledger=make_ledger(settings.refine_ledger),
        clock=clock,
    )
    install_log_redaction()
    app = FastAPI(
        title="physiopose service",
        version=physiopose.__version__,
        summary="Physics-informed refinement of BlazePose landmarks; landmarks only, never images.",
        description=(
            "Streaming (WebSocket `/v1/stream`) and batch (`POST /v1/refine`) refinement of MediaPipe BlazePose "
            "landmarks into anatomically consistent 3D posture, with per-participant bone-ratio memory. "
            "No endpoint accepts images or video. See docs/SERVICE.md for the WebSocket protocol; its message "
            "schemas are at `GET /v1/stream/schema`."
        ),
        lifespan=_lifespan(ctx),
        docs_url="/docs" if settings.docs else None,
        redoc_url="/redoc" if settings.docs else None,
    )
    app.state.ctx = ctx
    app.state.settings = settings
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes, exempt=("/v1/refine",))
    app.add_middleware(SecurityHeaders)
    app.add_exception_handler(RequestValidationError, _validation_error)
    app.add_exception_handler(StarletteHTTPException, _http_error)
    app.add_exception_handler(ResponseValidationError, _invalid_response)
    app.add_exception_handler(ValidationError, _invalid_response)
    app.include_router(operations.router)
    app.include_router(participants.router)
    app.include_router(refine.router)
    app.include_router(stream.router)
    app.include_router(recorded_sessions.router)
    app.include_router(device_page.router)  # GET / (the device page) and its assets
    app.openapi = _openapi_with_all_models(app)  # type: ignore[method-assign]
    return app


def app_from_env() -> FastAPI:
    """uvicorn factory for worker processes: database from ``$PHYSIOPOSE_DB_URL``, limits from ``PHYSIOPOSE_*``."""
    migrate = os.environ.get("PHYSIOPOSE_MIGRATE", "1") != "0"
    return create_app(os.environ.get(ENV_DB_URL) or default_db_url(), migrate=migrate)
