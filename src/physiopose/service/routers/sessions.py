"""``/v1/sessions/{session_id}``: a finished recorded stream (``/v1/stream?record=1``, as the device page opens
them), for the tenant that streamed it: its summary, and its refined frames as files
(:data:`physiopose.service.records.DOWNLOADS`: ``landmarks.csv`` and its ``.meta.json``, ``refined.trc``,
``angles.mot``), written by :mod:`physiopose.io`'s writers (:func:`physiopose.service.records.render_download`).

Another tenant's session gets the same 404 as a missing one.
"""

from __future__ import annotations

import anyio
from fastapi import APIRouter, HTTPException, Response

from physiopose.service import records
from physiopose.service.db import Principal
from physiopose.service.deps import PrincipalDep
from physiopose.service.models import SessionSummary

router = APIRouter(prefix="/v1/sessions", tags=["sessions"])


def _load(session_id: str, principal: Principal) -> records.FinishedRecord:
    try:
        return records.load(session_id, principal.tenant_id)
    except records.RecordError:
        raise HTTPException(
            404,
            f"no finished session {session_id!r} of your tenant: records exist only for streams opened with "
            f"?record=1, after they end, for {records.TTL_S} s",
        ) from None


@router.get(
    "/{session_id}",
    summary="A finished recorded stream's summary",
    responses={404: {"description": "no finished session of that id for your tenant"}},
)
async def session_summary(session_id: str, principal: PrincipalDep) -> SessionSummary:
    rec = await anyio.to_thread.run_sync(_load, session_id, principal)
    return SessionSummary(**rec.summary(), downloads=[f"/v1/sessions/{session_id}/{n}" for n in records.DOWNLOADS])


@router.get(
    "/{session_id}/{name}",
    summary="A finished recorded stream's refined frames: landmarks.csv (+ .meta.json), refined.trc, angles.mot",
    response_class=Response,
    responses={404: {"description": "no such session or download"}},
)
async def session_download(session_id: str, name: str, principal: PrincipalDep) -> Response:
    if name not in records.DOWNLOADS:
        raise HTTPException(404, f"no download {name!r}: one of {', '.join(records.DOWNLOADS)}")
    rec = await anyio.to_thread.run_sync(_load, session_id, principal)
    try:
        body = await anyio.to_thread.run_sync(records.render_download, rec, name)
    except ValueError as exc:
        raise HTTPException(422, str(exc)) from None
    return Response(
        body,
        media_type=records.DOWNLOADS[name],
        headers={"content-disposition": f'attachment; filename="{session_id[:8]}-{name}"'},
    )
