"""The FastAPI application: ``create_app(db_url, ...)``.

Endpoints (details and message examples in ``docs/SERVICE.md``; the OpenAPI schema is at ``/openapi.json``):

* ``WS /v1/stream`` — frame-by-frame refinement (:mod:`physiopose.service.streams`);
* ``POST /v1/refine`` — a whole recording (landmark JSON, Parquet or CSV, as ``physiopose.io`` reads them);
* ``GET/PUT/DELETE /v1/participants/{id}``, ``GET /v1/participants`` — the learnt bone ratios, per tenant;
* ``GET /healthz``, ``GET /metrics``.

There is no endpoint that accepts images or video: the service only ever sees landmarks.
"""

from __future__ import annotations

import asyncio
import contextlib
import json
import logging
import math
import os
import shutil
import tempfile
import threading
import time
from collections.abc import AsyncIterator
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

import anyio
import numpy as np
from fastapi import Depends, FastAPI, HTTPException, Query, Request, Response, status
from fastapi.exceptions import RequestValidationError
from fastapi.responses import StreamingResponse
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer
from pydantic import ValidationError
from starlette.background import BackgroundTask

import physiopose
from physiopose.service import metrics
from physiopose.service.auth import Authenticator, FailureLimiter
from physiopose.service.db import Principal, Storage
from physiopose.service.hardening import BodyLimit, SecurityHeaders, install_log_redaction
from physiopose.service.models import (
    PARTICIPANT_ID_PATTERN,
    CameraSpec,
    EndedMessage,
    EndMessage,
    ErrorMessage,
    FrameMessage,
    Health,
    ParticipantList,
    ParticipantOut,
    ParticipantPut,
    RefineOptions,
    RefineResponse,
    ResultMessage,
    StartedMessage,
    StartMessage,
    format_validation_error,
)
from physiopose.service.settings import ENV_DB_URL, ServiceSettings, default_db_url
from physiopose.service.streams import stream_endpoint
from physiopose.service.uploads import json_parse_estimate

if TYPE_CHECKING:
    from physiopose.service.streams import StreamSession

log = logging.getLogger("physiopose.service")

_UPLOAD_CHUNK = 1 << 20
_WORLD_LIMIT_M = 5.0  # the WebSocket frame limits (physiopose.service.models), applied to uploads too
_NORMALIZED_LIMIT = 10.0

_SUFFIX_BY_TYPE = {
    "application/json": ".json",
    "text/json": ".json",
    "text/csv": ".csv",
    "application/vnd.apache.parquet": ".parquet",
    "application/x-parquet": ".parquet",
    "application/parquet": ".parquet",
    "application/octet-stream": ".parquet",
}


class AuthThrottled(Exception):
    """Too many failed authentications from one client address."""

    def __init__(self, retry_after: float):
        super().__init__(f"retry after {retry_after:.0f} s")
        self.retry_after = retry_after


@dataclass
class ServiceContext:
    settings: ServiceSettings
    storage: Storage
    auth: Authenticator
    local_streams: dict[str, StreamSession] = field(default_factory=dict)
    refine_slots: asyncio.Semaphore | None = None
    refine_executor: ThreadPoolExecutor | None = None
    refines_pending: int = 0
    failures: FailureLimiter | None = None

    async def authenticate(self, key: str | None, address: str | None = None) -> Principal | None:
        """The key's principal, or None; raises :class:`AuthThrottled` for an address with too many failures.

        A key this worker verified recently is accepted even from a throttled address (no lookup, no hash).
        """
        hit = self.auth.cached(key)
        if hit is not None:
            return hit
        address = address or "unknown"
        if self.failures is not None:
            wait = self.failures.blocked(address)
            if wait is not None:
                raise AuthThrottled(wait)
        principal = await anyio.to_thread.run_sync(self.auth.verify, key) if key else None
        if principal is None and self.failures is not None:
            self.failures.failed(address)
        return principal


def _yield_gil() -> None:
    """Called by the batch job after every frame (~0.5 ms): hand the interpreter to the event loop if it waits.

    Without it the job thread keeps the GIL for the whole switch interval (5 ms) each time, and a stream's frame,
    which needs the GIL several times, waits that long at each step.
    """
    time.sleep(0)


def _lower_priority() -> None:
    """Executor thread initializer: batch jobs yield the CPU to the event loop's streams (Linux: per thread)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        pass


def warm_up() -> float:
    """Run the engine once on a short synthetic recording (loads numba's cache or compiles); returns seconds."""
    from physiopose.synthetic import synthetic_recording

    t = time.perf_counter()
    rec = synthetic_recording(n_frames=12, fps=30.0, seed=0)
    physiopose.refine_sequence(rec.normalized, rec.world, rec.visibility, rec.fps, rec.camera)
    r = physiopose.Refiner(rec.camera, rec.fps)
    r.step(rec.normalized[0], rec.world[0], rec.visibility[0])
    r.step(None)
    return time.perf_counter() - t


async def _heartbeat(ctx: ServiceContext) -> None:
    """Keep this worker's open streams marked alive (the per-key stream limit spans worker processes), and end
    the streams (and forget the cached verification) of keys that were revoked or deleted."""
    while True:
        await asyncio.sleep(ctx.settings.stream_heartbeat_s)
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


async def _rate_ticker() -> None:
    while True:
        await asyncio.sleep(1.0)
        metrics.RATE.tick()


# --- authentication dependency ----------------------------------------------------------------------------------
_bearer = HTTPBearer(auto_error=False, description="API key as a bearer token: 'Authorization: Bearer ppk_...'")
_header = APIKeyHeader(name="X-API-Key", auto_error=False, description="API key in the X-API-Key header")


async def require_principal(
    request: Request,
    bearer: HTTPAuthorizationCredentials | None = Depends(_bearer),
    header_key: str | None = Depends(_header),
) -> Principal:
    ctx: ServiceContext = request.app.state.ctx
    key = (bearer.credentials if bearer is not None else None) or header_key
    try:
        principal = await ctx.authenticate(key, request.client.host if request.client else None)
    except AuthThrottled as exc:
        metrics.AUTH_FAILURES.inc()
        raise HTTPException(
            429,
            "too many failed authentications from this address; retry later",
            headers={"Retry-After": str(math.ceil(exc.retry_after))},
        ) from None
    if principal is None:
        metrics.AUTH_FAILURES.inc()
        raise HTTPException(
            status.HTTP_401_UNAUTHORIZED, "missing or invalid API key", headers={"WWW-Authenticate": "Bearer"}
        )
    return principal


def _check_participant_id(participant_id: str) -> None:
    import re

    if not re.match(PARTICIPANT_ID_PATTERN, participant_id):
        raise HTTPException(
            422,
            "participant id must be 1-128 characters: letters, digits and . _ : @ - (starting with a letter or digit)",
        )


def _json(content: Any, status_code: int = 200) -> Response:
    return Response(
        json.dumps(content, allow_nan=False, separators=(",", ":")),
        status_code=status_code,
        media_type="application/json",
    )


def create_app(  # noqa: C901
    db_url: str | None = None,
    *,
    settings: ServiceSettings | None = None,
    migrate: bool = True,
    **limits: Any,
) -> FastAPI:
    """Build the service application.

    Args:
        db_url: SQLAlchemy URL of the database (default: ``$PHYSIOPOSE_DB_URL`` or a SQLite file in the user's
            data directory). SQLite files are created; the schema is brought up to date with Alembic.
        settings: limits (:class:`ServiceSettings`); default from ``PHYSIOPOSE_*`` environment variables.
        migrate: run the Alembic migrations now (``physiopose serve`` runs them once before starting workers).
        **limits: individual :class:`ServiceSettings` fields overriding ``settings``.
    """
    db_url = db_url or default_db_url()
    if settings is None:
        settings = ServiceSettings.from_env(**limits)
    elif limits:
        from dataclasses import replace

        settings = replace(settings, **limits)
    if migrate:
        from physiopose.service.migrate import upgrade

        upgrade(db_url)
    storage = Storage(db_url)
    ctx = ServiceContext(
        settings,
        storage,
        Authenticator(storage, settings.auth_cache_s),
        failures=FailureLimiter(settings.auth_failures_per_minute),
    )
    install_log_redaction()

    @contextlib.asynccontextmanager
    async def lifespan(app: FastAPI) -> AsyncIterator[None]:
        install_log_redaction()  # again: uvicorn configured its loggers' handlers after create_app
        ctx.refine_slots = asyncio.Semaphore(max(1, settings.max_concurrent_refines))
        ctx.refine_executor = ThreadPoolExecutor(
            max(1, settings.max_concurrent_refines), thread_name_prefix="physiopose-refine", initializer=_lower_priority
        )
        try:
            purged = await anyio.to_thread.run_sync(storage.purge_dead_streams)
            if purged:
                log.info("forgot %d open streams of worker processes that are gone", purged)
        except Exception:  # noqa: BLE001
            log.exception("purging the streams of dead workers failed")
        if settings.warmup:
            seconds = await anyio.to_thread.run_sync(warm_up)
            log.info("engine warmed up in %.2f s", seconds)
        tasks = [asyncio.create_task(_heartbeat(ctx)), asyncio.create_task(_rate_ticker())]
        try:
            yield
        finally:
            for t in tasks:
                t.cancel()
            await asyncio.gather(*tasks, return_exceptions=True)
            ctx.refine_executor.shutdown(wait=False, cancel_futures=True)
            storage.close()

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
        lifespan=lifespan,
        docs_url="/docs" if settings.docs else None,
        redoc_url="/redoc" if settings.docs else None,
    )
    app.state.ctx = ctx
    app.state.settings = settings
    app.add_middleware(BodyLimit, max_bytes=settings.max_body_bytes, exempt=("/v1/refine",))
    app.add_middleware(SecurityHeaders)

    @app.exception_handler(RequestValidationError)
    async def _validation_error(request: Request, exc: RequestValidationError) -> Response:
        # one line, never the offending input (FastAPI's default echoes it, and cannot serialise a NaN)
        return _json({"detail": format_validation_error(exc)}, 422)

    # --- operations ---------------------------------------------------------------------------------------------
    @app.get("/healthz", response_model=Health, tags=["operations"], summary="Liveness and database check")
    async def healthz() -> Response:
        from physiopose.service.migrate import current_revision

        try:
            await anyio.to_thread.run_sync(storage.ping)
            rev = await anyio.to_thread.run_sync(current_revision, db_url)
            return _json({"status": "ok", "version": physiopose.__version__, "database": "ok", "schema_revision": rev})
        except Exception as exc:  # noqa: BLE001
            return _json(
                {
                    "status": "degraded",
                    "version": physiopose.__version__,
                    "database": f"error: {type(exc).__name__}",
                    "schema_revision": None,
                },
                503,
            )

    @app.get(
        "/metrics",
        tags=["operations"],
        summary="Prometheus metrics (text exposition format)",
        response_class=Response,
        responses={200: {"content": {"text/plain": {}}}},
    )
    async def get_metrics() -> Response:
        body, ctype = metrics.render()
        return Response(body, media_type=ctype)

    # --- participants ---------------------------------------------------------------------------------------------
    @app.get(
        "/v1/participants",
        response_model=ParticipantList,
        tags=["participants"],
        summary="Participant ids of your tenant",
    )
    async def list_participants(principal: Principal = Depends(require_principal)) -> Response:
        ids = await anyio.to_thread.run_sync(storage.list_participants, principal.tenant_id)
        return _json({"participants": ids})

    @app.get(
        "/v1/participants/{participant_id}",
        response_model=ParticipantOut,
        tags=["participants"],
        summary="A participant's learnt bone ratios",
        responses={404: {"description": "no such participant"}},
    )
    async def get_participant(participant_id: str, principal: Principal = Depends(require_principal)) -> Response:
        _check_participant_id(participant_id)
        rec = await anyio.to_thread.run_sync(storage.get_participant, principal.tenant_id, participant_id)
        if rec is None:
            raise HTTPException(404, f"no participant {participant_id!r}")
        return _json(rec.to_json())

    @app.put(
        "/v1/participants/{participant_id}",
        response_model=ParticipantOut,
        tags=["participants"],
        summary="Set a participant's bone ratios (creates the participant)",
        responses={201: {"model": ParticipantOut, "description": "created"}},
    )
    async def put_participant(
        participant_id: str, body: ParticipantPut, principal: Principal = Depends(require_principal)
    ) -> Response:
        _check_participant_id(participant_id)
        try:
            state = body.bone_ratios.to_state().to_dict()
        except ValueError as exc:
            raise HTTPException(422, f"bone_ratios: {exc}") from None
        rec, created = await anyio.to_thread.run_sync(
            storage.put_participant, principal.tenant_id, participant_id, state
        )
        return _json(rec.to_json(), 201 if created else 200)

    @app.delete(
        "/v1/participants/{participant_id}",
        status_code=204,
        tags=["participants"],
        summary="Forget a participant",
        responses={404: {"description": "no such participant"}},
    )
    async def delete_participant(participant_id: str, principal: Principal = Depends(require_principal)) -> Response:
        _check_participant_id(participant_id)
        ok = await anyio.to_thread.run_sync(storage.delete_participant, principal.tenant_id, participant_id)
        if not ok:
            raise HTTPException(404, f"no participant {participant_id!r}")
        return Response(status_code=204)

    # --- batch refinement -----------------------------------------------------------------------------------------
    @app.post(
        "/v1/refine",
        tags=["refinement"],
        summary="Refine a whole recording",
        response_model=RefineResponse,
        responses={
            413: {"description": "upload too large or too many frames"},
            415: {"description": "unsupported content type"},
            422: {"description": "malformed landmarks or options"},
        },
        openapi_extra={
            "requestBody": {
                "required": True,
                "content": {
                    "application/json": {
                        "schema": {"type": "object", "description": "landmark JSON (docs/FILES.md section 2)"}
                    },
                    "application/vnd.apache.parquet": {
                        "schema": {
                            "type": "string",
                            "format": "binary",
                            "description": "landmark table (docs/FILES.md section 1)",
                        }
                    },
                    "text/csv": {"schema": {"type": "string", "description": "landmark table as CSV"}},
                    "multipart/form-data": {
                        "schema": {
                            "type": "object",
                            "required": ["landmarks"],
                            "properties": {
                                "landmarks": {
                                    "type": "string",
                                    "format": "binary",
                                    "description": "a .json, .parquet or .csv landmark file",
                                },
                                "options": {"$ref": "#/components/schemas/RefineOptions"},
                            },
                        }
                    },
                },
            }
        },
    )
    async def refine(
        request: Request,
        principal: Principal = Depends(require_principal),
        fps: float | None = Query(None, gt=0, le=1000, description="frame rate (default: from the file's times)"),
        participant_id: str | None = Query(None, pattern=PARTICIPANT_ID_PATTERN),
        height_m: float | None = Query(None, ge=0.5, le=2.8),
        width: int | None = Query(None, ge=16, le=20000, description="image width (default: the file's)"),
        height: int | None = Query(None, ge=16, le=20000, description="image height (default: the file's)"),
        hfov_deg: float | None = Query(None, gt=1, lt=179),
        fx: float | None = Query(None, gt=0),
        fy: float | None = Query(None, gt=0),
        cx: float | None = Query(None),
        cy: float | None = Query(None),
        reset: bool = Query(False, description="ignore the participant's stored ratios"),
        store: bool = Query(True, description="store the participant's ratios afterwards"),
    ) -> Response:
        t_start = time.perf_counter()
        cap = settings.max_upload_bytes
        ctype = request.headers.get("content-type", "").split(";")[0].strip().lower()
        clen = request.headers.get("content-length")
        if clen is not None and (not clen.isdigit() or int(clen) > cap):
            raise HTTPException(413, f"upload exceeds {cap} bytes")
        if ctype != "multipart/form-data" and _SUFFIX_BY_TYPE.get(ctype) is None:
            raise HTTPException(
                415,
                f"unsupported content type {ctype or '(none)'!r}: send landmark JSON "
                "(application/json), Parquet (application/vnd.apache.parquet), CSV "
                "(text/csv) or a multipart upload",
            )
        if ctype == "multipart/form-data" and clen is None:
            raise HTTPException(411, "multipart uploads need a Content-Length header")
        if ctx.refines_pending >= max(1, settings.max_concurrent_refines) + settings.max_queued_refines:
            metrics.REFINES.labels("503").inc()
            raise HTTPException(
                503, "too many refine jobs waiting on this server; retry later", headers={"Retry-After": "5"}
            )
        query_camera = {
            k: v
            for k, v in dict(width=width, height=height, hfov_deg=hfov_deg, fx=fx, fy=fy, cx=cx, cy=cy).items()
            if v is not None
        }
        ctx.refines_pending += 1
        tmpdir = tempfile.mkdtemp(prefix="physiopose-upload-")
        try:
            try:
                with anyio.fail_after(settings.body_timeout_s):  # TimeoutError (Python 3.10 has no asyncio.timeout)
                    path, suffix, options = await _receive_upload(request, ctype, cap, Path(tmpdir))
            except TimeoutError:
                raise HTTPException(408, f"the upload did not arrive within {settings.body_timeout_s:g} s") from None
            if options is None:
                options = RefineOptions(
                    fps=fps, height_m=height_m, participant_id=participant_id, reset=reset, store=store
                )
            elif query_camera or any(v is not None for v in (fps, height_m, participant_id)):
                raise HTTPException(
                    422, "give the options either in the multipart 'options' part or as query parameters, not both"
                )

            def job() -> tuple[list[bytes] | Path, bytes, int]:
                return _refine_job(settings, storage, principal, path, suffix, options, query_camera)

            assert ctx.refine_slots is not None and ctx.refine_executor is not None
            async with ctx.refine_slots:  # parse, refine and encode one job at a time (memory and CPU)
                body, tail, n_frames = await asyncio.get_running_loop().run_in_executor(ctx.refine_executor, job)
        except BaseException as exc:
            if isinstance(exc, HTTPException):
                metrics.REFINES.labels(str(exc.status_code)).inc()
            shutil.rmtree(tmpdir, ignore_errors=True)
            raise
        finally:
            ctx.refines_pending -= 1
        metrics.REFINES.labels("200").inc()
        log.info("refined %d frames for tenant %s in %.2f s", n_frames, principal.tenant, time.perf_counter() - t_start)
        size = (body.stat().st_size if isinstance(body, Path) else sum(len(p) for p in body)) + len(tail)

        async def content() -> AsyncIterator[bytes]:
            try:
                if isinstance(body, Path):  # a child's output file, read a piece at a time off the event loop
                    with open(body, "rb") as fh:
                        while piece := await anyio.to_thread.run_sync(fh.read, _UPLOAD_CHUNK):
                            yield piece
                else:
                    for piece in body:
                        yield piece
                yield tail
            finally:
                shutil.rmtree(tmpdir, ignore_errors=True)

        return StreamingResponse(
            content(),
            media_type="application/json",
            headers={"content-length": str(size)},
            background=BackgroundTask(shutil.rmtree, tmpdir, ignore_errors=True),
        )

    # --- streaming ------------------------------------------------------------------------------------------------
    app.add_api_websocket_route("/v1/stream", stream_endpoint, name="stream")

    @app.get(
        "/v1/stream/schema",
        tags=["refinement"],
        summary="JSON Schemas of the WebSocket /v1/stream messages (for client generators)",
    )
    async def stream_schema() -> Response:
        client = {m.__name__: m.model_json_schema() for m in (StartMessage, FrameMessage, EndMessage)}
        server = {
            m.__name__: m.model_json_schema() for m in (StartedMessage, ResultMessage, ErrorMessage, EndedMessage)
        }
        return _json(
            {
                "url": "/v1/stream",
                "client_to_server": client,
                "server_to_client": server,
                "close_codes": {
                    "1000": "session ended",
                    "1003": "binary message",
                    "1007": "message is not JSON",
                    "1008": "policy: authentication, stream "
                    "limit, protocol order, idle timeout or too many rejected messages",
                    "1009": "message too big",
                    "1011": "internal error",
                },
            }
        )

    def openapi() -> dict[str, Any]:
        """FastAPI's schema plus the models that no route references directly (multipart options, WebSocket)."""
        if app.openapi_schema is None:
            spec = FastAPI.openapi(app)
            comps = spec.setdefault("components", {}).setdefault("schemas", {})
            for model in (
                RefineOptions,
                StartMessage,
                FrameMessage,
                EndMessage,
                StartedMessage,
                ResultMessage,
                ErrorMessage,
                EndedMessage,
            ):
                js = model.model_json_schema(ref_template="#/components/schemas/{model}")
                comps.update(js.pop("$defs", {}))
                comps.setdefault(model.__name__, js)
            app.openapi_schema = spec
        return app.openapi_schema

    app.openapi = openapi  # type: ignore[method-assign]
    return app


async def _receive_upload(
    request: Request, ctype: str, cap: int, tmpdir: Path
) -> tuple[Path, str, RefineOptions | None]:
    """Write the landmark file of the request to ``tmpdir`` as it arrives; returns (path, suffix, options)."""
    options: RefineOptions | None = None
    if ctype == "multipart/form-data":
        try:  # starlette spools file parts to disk; the options part is small
            form = await request.form(max_files=1, max_fields=2, max_part_size=1024 * 1024)
        except Exception as exc:  # noqa: BLE001 - starlette raises several kinds for broken multipart
            raise HTTPException(422, f"malformed multipart body: {exc}") from None
        upload = form.get("landmarks")
        if upload is None or isinstance(upload, str):
            raise HTTPException(422, "multipart body needs a 'landmarks' file part")
        name = (upload.filename or "").lower()
        suffix = (
            Path(name).suffix
            if Path(name).suffix in (".json", ".parquet", ".pq", ".csv")
            else _SUFFIX_BY_TYPE.get((upload.content_type or "").split(";")[0].strip().lower())
        )
        if suffix is None:
            raise HTTPException(415, "cannot tell the landmark file's format: name it .json, .parquet or .csv")
        path = tmpdir / f"upload{suffix}"
        size = 0
        with open(path, "wb") as fh:
            while chunk := await upload.read(_UPLOAD_CHUNK):
                size += len(chunk)
                if size > cap:
                    raise HTTPException(413, f"upload exceeds {cap} bytes")
                fh.write(chunk)
        raw_options = form.get("options")
        if raw_options is not None:
            if not isinstance(raw_options, str):
                raw_options = (await raw_options.read(1024 * 1024 + 1)).decode("utf-8", "replace")
            try:
                options = RefineOptions.model_validate_json(raw_options)
            except ValidationError as exc:
                raise HTTPException(422, f"options: {format_validation_error(exc)}") from None
    else:
        suffix = _SUFFIX_BY_TYPE[ctype]
        path = tmpdir / f"upload{suffix}"
        size = 0
        with open(path, "wb") as fh:
            async for chunk in request.stream():
                size += len(chunk)
                if size > cap:
                    raise HTTPException(413, f"upload exceeds {cap} bytes")
                fh.write(chunk)
    if size == 0:
        raise HTTPException(422, "empty upload")
    return path, suffix, options


def _refine_job(
    settings: ServiceSettings,
    storage: Storage,
    principal: Principal,
    path: Path,
    suffix: str,
    options: RefineOptions,
    query_camera: dict[str, Any],
) -> tuple[list[bytes] | Path, bytes, int]:
    """Check, refine, store and encode one upload (blocking: runs in the refine executor thread).

    Returns ``(body, tail, frames)``: ``body`` is a list of byte pieces, or the path of a file holding them (a job
    run in a child process, :mod:`physiopose.service.job`); ``tail`` is the closing part of the JSON object.
    """
    import orjson

    from physiopose.service import job

    if suffix == ".json":
        estimate = json_parse_estimate(path)
        if estimate > settings.max_parse_bytes:
            raise HTTPException(
                413,
                f"this JSON would take about {estimate >> 20} MiB to parse, more than this "
                f"server's {settings.max_parse_bytes >> 20} MiB: send Parquet or CSV, or a "
                "shorter recording",
            )
    state: dict[str, Any] | None = None
    record = None
    if options.bone_ratios is not None:
        try:
            state = options.bone_ratios.to_state().to_dict()
        except ValueError as exc:
            raise HTTPException(422, f"bone_ratios: {exc}") from None
    if options.participant_id is not None:
        record = storage.get_participant(principal.tenant_id, options.participant_id)
        if record is not None and state is None and not options.reset:
            state = record.state
    spec = {
        "max_frames": settings.max_refine_frames,
        "fps": options.fps,
        "height_m": options.height_m,
        "camera": options.camera.model_dump() if options.camera is not None else None,
        "query_camera": query_camera,
        "state": state,
    }
    t_compute = time.perf_counter()
    body: list[bytes] | Path
    if 0 < settings.refine_in_child_bytes <= path.stat().st_size:
        body, n_frames, new_state = job.run_in_child(path, suffix, spec)
    else:
        body, n_frames, new_state = job.compute(path, suffix, spec)
    metrics.REFINE_SECONDS.observe(time.perf_counter() - t_compute)
    stored = False
    if options.participant_id is not None and options.store:
        base = record.frames_total if (record is not None and not options.reset and options.bone_ratios is None) else 0
        storage.put_participant(
            principal.tenant_id, options.participant_id, new_state, base + n_frames, new_session=True
        )
        stored = True
    tail = b"," + orjson.dumps({"participant_id": options.participant_id, "stored": stored})[1:]
    return body, tail, n_frames


def _read_upload(path: Path, suffix: str, max_frames: int) -> Any:
    """Parse an uploaded landmark file with physiopose.io's readers (the same ones the CLI uses)."""
    from physiopose import io

    try:
        return io.read_landmarks(path, max_frames=max_frames)
    except io.LandmarkLimitError as exc:
        raise HTTPException(413, str(exc).replace(str(path), "upload")) from None
    except (ValueError, KeyError, TypeError, UnicodeDecodeError, RecursionError) as exc:
        raise HTTPException(422, str(exc).replace(str(path), "upload")) from None
    except Exception as exc:  # noqa: BLE001 - pyarrow/pandas parser errors of a corrupt file
        raise HTTPException(
            422, f"cannot read the upload as {suffix[1:]}: {str(exc).replace(str(path), 'upload')}"
        ) from None


def _check_ranges(seq: Any) -> None:
    """The WebSocket's limits for uploads too: |world| <= 5 m, |normalized| <= 10, visibility in [0, 1]."""
    for name, arr, limit, unit in (
        ("world", seq.world, _WORLD_LIMIT_M, " m"),
        ("normalized", seq.normalized, _NORMALIZED_LIMIT, ""),
    ):
        with np.errstate(invalid="ignore"):
            bad = np.abs(arr) > limit
        if bad.any():
            t, i, k = (int(v) for v in np.argwhere(bad)[0])
            raise HTTPException(
                422, f"frame {t} landmark {i}: {name} coordinate {arr[t, i, k]:g} outside ±{limit:g}{unit}"
            )


def _resolve_camera(spec: CameraSpec | None, query: dict[str, Any], seq: Any) -> Any:
    if spec is not None:
        return spec.to_camera()
    if query or (seq.width and seq.height):
        merged = dict(query)
        merged.setdefault("width", seq.width)
        merged.setdefault("height", seq.height)
        if merged.get("width") is None or merged.get("height") is None:
            raise HTTPException(422, "camera: give width and height (the file does not record the image size)")
        try:
            return CameraSpec(**merged).to_camera()
        except (ValidationError, ValueError) as exc:
            msg = format_validation_error(exc) if isinstance(exc, ValidationError) else str(exc)
            raise HTTPException(422, f"camera: {msg}") from None
    return None


def app_from_env() -> FastAPI:
    """uvicorn factory for worker processes: database from ``$PHYSIOPOSE_DB_URL``, limits from ``PHYSIOPOSE_*``."""
    migrate = os.environ.get("PHYSIOPOSE_MIGRATE", "1") != "0"
    return create_app(os.environ.get(ENV_DB_URL) or default_db_url(), migrate=migrate)
