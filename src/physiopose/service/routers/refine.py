"""``POST /v1/refine``: a whole recording (landmark JSON, Parquet or CSV, as ``physiopose.io`` reads them).

The upload is written to a private temporary folder as it arrives, then parsed, checked, refined and encoded by
:mod:`physiopose.service.job` in the worker's refine thread (or a child process for large uploads); the response is
streamed from the encoded pieces.
"""

from __future__ import annotations

import asyncio
import logging
import os
import shutil
import threading
import time
from collections.abc import AsyncIterator
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any

import anyio
from fastapi import APIRouter, Depends, HTTPException, Query, Request
from fastapi.responses import StreamingResponse
from pydantic import ValidationError
from starlette.background import BackgroundTask

from physiopose.service import metrics
from physiopose.service.budget import CHILD_BASE_BYTES, JobCost, Ledger, job_cost
from physiopose.service.context import ServiceContext, starting_state
from physiopose.service.db import Principal, Storage, TenantGone
from physiopose.service.deps import ContextDep, PrincipalDep
from physiopose.service.models import PARTICIPANT_ID_PATTERN, RefineOptions, RefineResponse, format_validation_error
from physiopose.service.response import Part, parts_size
from physiopose.service.settings import ServiceSettings
from physiopose.service.uploads import json_parse_estimate, new_upload_dir

log = logging.getLogger("physiopose.service")

router = APIRouter(tags=["refinement"])

_UPLOAD_CHUNK = 1 << 20
_ADMIT_POLL_S = 0.25
"""How often a job waiting for memory looks at the ledger again."""
_RETRY_AFTER_S = 30

_SUFFIX_BY_TYPE = {
    "application/json": ".json",
    "text/json": ".json",
    "text/csv": ".csv",
    "application/vnd.apache.parquet": ".parquet",
    "application/x-parquet": ".parquet",
    "application/parquet": ".parquet",
    "application/octet-stream": ".parquet",
}

_REQUEST_BODY = {
    "required": True,
    "content": {
        "application/json": {"schema": {"type": "object", "description": "landmark JSON (docs/FILES.md section 2)"}},
        "application/vnd.apache.parquet": {
            "schema": {"type": "string", "format": "binary", "description": "landmark table (docs/FILES.md section 1)"}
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


def lower_priority() -> None:
    """Executor thread initializer: batch jobs yield the CPU to the event loop's streams (Linux: per thread)."""
    try:
        os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), 10)
    except (AttributeError, OSError):  # pragma: no cover - not Linux
        pass


@dataclass(frozen=True)
class RefineQuery:
    """The query parameters of ``POST /v1/refine`` (the alternative to a multipart ``options`` part)."""

    fps: float | None
    participant_id: str | None
    height_m: float | None
    camera: dict[str, Any]
    """The camera parameters given (width, height, hfov_deg, fx, fy, cx, cy)."""
    reset: bool
    store: bool

    def options(self) -> RefineOptions:
        return RefineOptions(
            fps=self.fps,
            height_m=self.height_m,
            participant_id=self.participant_id,
            reset=self.reset,
            store=self.store,
        )

    @property
    def any_given(self) -> bool:
        return bool(self.camera) or any(v is not None for v in (self.fps, self.height_m, self.participant_id))


def refine_query(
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
) -> RefineQuery:
    camera = {
        k: v
        for k, v in dict(width=width, height=height, hfov_deg=hfov_deg, fx=fx, fy=fy, cx=cx, cy=cy).items()
        if v is not None
    }
    return RefineQuery(fps, participant_id, height_m, camera, reset, store)


RefineQueryDep = Annotated[RefineQuery, Depends(refine_query)]
"""The request's query parameters, checked (422 before the handler runs otherwise)."""


def _check_request(request: Request, ctx: ServiceContext) -> str:
    """Refuse what can be refused from the headers alone (size, type, a full queue); returns the content type."""
    settings = ctx.settings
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
    return ctype


@router.post(
    "/v1/refine",
    summary="Refine a whole recording",
    response_model=RefineResponse,
    responses={
        413: {"description": "upload too large or too many frames"},
        415: {"description": "unsupported content type"},
        422: {"description": "malformed landmarks or options"},
    },
    openapi_extra={"requestBody": _REQUEST_BODY},
)
async def refine(
    request: Request, principal: PrincipalDep, query: RefineQueryDep, ctx: ContextDep
) -> StreamingResponse:
    # (no docstring: FastAPI would publish it.) The response is streamed from the job's encoded pieces (it is as
    # large as the recording, so it is never one object): RefineResponse documents it, and its encoder
    # (physiopose.service.response) writes each NaN as null.
    t_start = time.perf_counter()
    ctype = _check_request(request, ctx)
    ctx.refines_pending += 1
    tmpdir = new_upload_dir()  # named after this worker: a restart removes what a crash left (purge_stale_uploads)
    try:
        body, tail, n_frames = await _receive_and_run(request, ctx, principal, query, ctype, Path(tmpdir))
    except BaseException as exc:
        if isinstance(exc, HTTPException):
            metrics.REFINES.labels(str(exc.status_code)).inc()
        shutil.rmtree(tmpdir, ignore_errors=True)
        raise
    finally:
        ctx.refines_pending -= 1
    metrics.REFINES.labels("200").inc()
    log.info("refined %d frames for tenant %s in %.2f s", n_frames, principal.tenant, time.perf_counter() - t_start)
    return _streamed(body, tail, tmpdir)


async def _receive_and_run(
    request: Request, ctx: ServiceContext, principal: Principal, query: RefineQuery, ctype: str, tmpdir: Path
) -> tuple[list[Part], bytes, int]:
    """Receive the upload (within ``body_timeout_s``), then, when a slot of this worker is free, price its job and
    wait for the memory it needs (:func:`admit`), then run it in the refine executor."""
    settings = ctx.settings
    try:
        with anyio.fail_after(settings.body_timeout_s):  # TimeoutError (Python 3.10 has no asyncio.timeout)
            path, suffix, options = await _receive_upload(request, ctype, settings.max_upload_bytes, tmpdir)
    except TimeoutError:
        raise HTTPException(408, f"the upload did not arrive within {settings.body_timeout_s:g} s") from None
    if options is None:
        options = query.options()
    elif query.any_given:
        raise HTTPException(
            422, "give the options either in the multipart 'options' part or as query parameters, not both"
        )

    assert ctx.refine_slots is not None and ctx.refine_executor is not None
    loop = asyncio.get_running_loop()
    async with ctx.refine_slots:  # parse, refine and encode one job at a time per worker (memory and CPU)
        price = await loop.run_in_executor(ctx.refine_executor, price_job, settings, path, suffix)
        job_id = f"{os.getpid()}-{tmpdir.name}"
        await admit(ctx.ledger, job_id, price.bytes, settings)

        def job() -> tuple[list[Part], bytes, int]:
            try:
                return refine_job(settings, ctx.storage, principal, path, suffix, options, query.camera, price)
            finally:  # here, not in the request: a client that goes away does not stop the running job
                ctx.ledger.release(job_id)

        try:
            future = ctx.refine_executor.submit(job)
        except BaseException:
            ctx.ledger.release(job_id)
            raise
        try:
            return await asyncio.wrap_future(future)
        except BaseException:
            if future.cancel():  # it never started, so nothing else gives its memory back
                ctx.ledger.release(job_id)
            raise


@dataclass(frozen=True)
class JobPrice:
    """What a job will cost (:mod:`physiopose.service.budget`) and where it runs."""

    cost: JobCost
    in_child: bool

    @property
    def bytes(self) -> int:
        return self.cost.bytes if self.in_child else self.cost.bytes - CHILD_BASE_BYTES


def price_job(settings: ServiceSettings, path: Path, suffix: str) -> JobPrice:
    """Price the spooled upload before anything parses it (blocking: the refine executor thread). 413 if JSON
    would take more than ``max_parse_bytes`` to parse or the job more than the whole memory budget; 422 if a
    Parquet file has no readable footer."""
    estimate = None
    if suffix == ".json":
        estimate = json_parse_estimate(path)
        if estimate > settings.max_parse_bytes:
            raise HTTPException(
                413,
                f"this JSON would take about {estimate >> 20} MiB to parse, more than this "
                f"server's {settings.max_parse_bytes >> 20} MiB: send Parquet or CSV, or a "
                "shorter recording",
            )
    try:
        cost = job_cost(path, suffix, settings.max_refine_frames, estimate)
    except ValueError as exc:
        raise HTTPException(422, f"cannot read the upload as {suffix[1:]}: {exc}") from None
    price = JobPrice(cost, 0 < settings.refine_in_child_bytes <= path.stat().st_size)
    budget = settings.refine_memory_bytes
    if budget > 0 and price.bytes > budget:
        raise HTTPException(
            413,
            f"this job would take about {price.bytes >> 20} MiB ({cost.frames} frames at most), more than this "
            f"server's refine memory of {budget >> 20} MiB: send a shorter recording",
        )
    return price


async def admit(ledger: Ledger, job_id: str, nbytes: int, settings: ServiceSettings) -> None:
    """Wait until the job's price fits in the memory the running jobs (of every worker) leave, at most
    ``refine_queue_timeout_s``; then 503 with ``Retry-After``. ``refine_memory_bytes`` 0: no budget."""
    budget = settings.refine_memory_bytes
    if budget <= 0:
        return
    deadline = time.monotonic() + settings.refine_queue_timeout_s
    while not await anyio.to_thread.run_sync(ledger.try_reserve, job_id, nbytes, budget):
        if time.monotonic() >= deadline:  # (counted in refine_requests_total by the route, as every HTTPException)
            raise HTTPException(
                503,
                f"this server's refine memory ({budget >> 20} MiB) is taken by running jobs and this job "
                f"({nbytes >> 20} MiB) waited {settings.refine_queue_timeout_s:g} s; retry later",
                headers={"Retry-After": str(_RETRY_AFTER_S)},
            )
        await asyncio.sleep(_ADMIT_POLL_S)


def _streamed(body: list[Part], tail: bytes, tmpdir: str) -> StreamingResponse:
    """The response: the job's pieces, its files read a piece at a time off the event loop."""
    size = parts_size(body) + len(tail)

    async def content() -> AsyncIterator[bytes]:
        try:
            for part in body:
                if isinstance(part, Path):
                    with open(part, "rb") as fh:
                        while piece := await anyio.to_thread.run_sync(fh.read, _UPLOAD_CHUNK):
                            yield piece
                else:
                    yield part
            yield tail
        finally:
            shutil.rmtree(tmpdir, ignore_errors=True)

    return StreamingResponse(
        content(),
        media_type="application/json",
        headers={"content-length": str(size)},
        background=BackgroundTask(shutil.rmtree, tmpdir, ignore_errors=True),
    )


async def _copy_capped(chunks: AsyncIterator[bytes], path: Path, cap: int) -> int:
    """Write ``chunks`` to ``path``; 413 beyond ``cap`` bytes. Returns the size."""
    size = 0
    with open(path, "wb") as fh:
        async for chunk in chunks:
            size += len(chunk)
            if size > cap:
                raise HTTPException(413, f"upload exceeds {cap} bytes")
            fh.write(chunk)
    return size


async def _receive_upload(
    request: Request, ctype: str, cap: int, tmpdir: Path
) -> tuple[Path, str, RefineOptions | None]:
    """Write the landmark file of the request to ``tmpdir`` as it arrives; returns (path, suffix, options)."""
    if ctype != "multipart/form-data":
        suffix = _SUFFIX_BY_TYPE[ctype]
        path = tmpdir / f"upload{suffix}"
        if await _copy_capped(request.stream(), path, cap) == 0:
            raise HTTPException(422, "empty upload")
        return path, suffix, None
    try:  # starlette spools file parts to disk; the options part is small
        form = await request.form(max_files=1, max_fields=2, max_part_size=1024 * 1024)
    except Exception as exc:  # noqa: BLE001 - starlette raises several kinds for broken multipart
        raise HTTPException(422, f"malformed multipart body: {exc}") from None
    upload = form.get("landmarks")
    if upload is None or isinstance(upload, str):
        raise HTTPException(422, "multipart body needs a 'landmarks' file part")
    name = (upload.filename or "").lower()
    part_suffix = (
        Path(name).suffix
        if Path(name).suffix in (".json", ".parquet", ".pq", ".csv")
        else _SUFFIX_BY_TYPE.get((upload.content_type or "").split(";")[0].strip().lower())
    )
    if part_suffix is None:
        raise HTTPException(415, "cannot tell the landmark file's format: name it .json, .parquet or .csv")
    suffix = part_suffix

    async def parts() -> AsyncIterator[bytes]:
        while chunk := await upload.read(_UPLOAD_CHUNK):
            yield chunk

    path = tmpdir / f"upload{suffix}"
    size = await _copy_capped(parts(), path, cap)
    options: RefineOptions | None = None
    raw_options = form.get("options")
    if raw_options is not None:
        if not isinstance(raw_options, str):
            raw_options = (await raw_options.read(1024 * 1024 + 1)).decode("utf-8", "replace")
        try:
            options = RefineOptions.model_validate_json(raw_options)
        except ValidationError as exc:
            raise HTTPException(422, f"options: {format_validation_error(exc)}") from None
    if size == 0:
        raise HTTPException(422, "empty upload")
    return path, suffix, options


def refine_job(
    settings: ServiceSettings,
    storage: Storage,
    principal: Principal,
    path: Path,
    suffix: str,
    options: RefineOptions,
    query_camera: dict[str, Any],
    price: JobPrice,
) -> tuple[list[Part], bytes, int]:
    """Check, refine, store and encode one priced upload (blocking: runs in the refine executor thread).

    Returns ``(body, tail, frames)``: ``body`` the response's pieces (bytes and files in the upload's folder,
    :mod:`physiopose.service.response`), ``tail`` the closing part of the JSON object.
    """
    import orjson

    from physiopose.service import job

    try:
        start = starting_state(storage, principal.tenant_id, options.participant_id, options.bone_ratios, options.reset)
    except ValueError as exc:
        raise HTTPException(422, f"bone_ratios: {exc}") from None
    spec = {
        "max_frames": settings.max_refine_frames,
        "prior": settings.prior,
        "fps": options.fps,
        "height_m": options.height_m,
        "camera": options.camera.model_dump() if options.camera is not None else None,
        "query_camera": query_camera,
        "state": start.state_dict(),
    }
    t_compute = time.perf_counter()
    if price.in_child:
        body, n_frames, new_state = job.run_in_child(path, suffix, spec)
    else:
        body, n_frames, new_state = job.compute(path, suffix, spec, path.parent, in_worker=True)
    metrics.REFINE_SECONDS.observe(time.perf_counter() - t_compute)
    stored = False
    if options.participant_id is not None and options.store:
        try:
            storage.participants.store_learnt(
                principal.tenant_id,
                options.participant_id,
                new_state,
                start.base_frames + n_frames,
                start.snapshot(),
                new_session=True,
            )
        except TenantGone:
            raise HTTPException(401, "the tenant of this API key was deleted during the job") from None
        stored = True
    tail = b"," + orjson.dumps({"participant_id": options.participant_id, "stored": stored})[1:]
    return body, tail, n_frames
