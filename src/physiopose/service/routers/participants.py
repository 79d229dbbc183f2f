"""``/v1/participants``: the learnt bone ratios of a tenant's participants (every query filtered by tenant)."""

from __future__ import annotations

import re
from typing import Annotated

import anyio
from fastapi import APIRouter, Depends, HTTPException, Response

from physiopose.service.db import ParticipantRecord, TenantGone, iso
from physiopose.service.deps import ContextDep, PrincipalDep
from physiopose.service.models import (
    PARTICIPANT_ID_PATTERN,
    BoneRatios,
    ParticipantList,
    ParticipantOut,
    ParticipantPut,
)

router = APIRouter(prefix="/v1/participants", tags=["participants"])


def participant_id_path(participant_id: str) -> str:
    """The path's participant id, checked (a dependency: one 422 message for every route)."""
    # fullmatch: with re.match the pattern's "$" also matched before a final newline ("p01\n" was stored)
    if not re.fullmatch(PARTICIPANT_ID_PATTERN, participant_id):
        raise HTTPException(
            422,
            "participant id must be 1-128 characters: letters, digits and . _ : @ - (starting with a letter or digit)",
        )
    return participant_id


ParticipantIdDep = Annotated[str, Depends(participant_id_path)]
"""The path's participant id (422 before the handler runs if it is none)."""


def participant_out(rec: ParticipantRecord) -> ParticipantOut:
    """The response body of a stored participant."""
    return ParticipantOut(
        participant_id=rec.participant_id,
        bone_ratios=BoneRatios.model_validate(rec.state),
        frames_total=rec.frames_total,
        sessions=rec.sessions,
        created_at=iso(rec.created_at),
        updated_at=iso(rec.updated_at),
    )


@router.get("", summary="Participant ids of your tenant")
async def list_participants(principal: PrincipalDep, ctx: ContextDep) -> ParticipantList:
    ids = await anyio.to_thread.run_sync(ctx.storage.participants.list_ids, principal.tenant_id)
    return ParticipantList(participants=ids)


@router.get(
    "/{participant_id}",
    summary="A participant's learnt bone ratios",
    responses={404: {"description": "no such participant"}},
)
async def get_participant(principal: PrincipalDep, participant_id: ParticipantIdDep, ctx: ContextDep) -> ParticipantOut:
    rec = await anyio.to_thread.run_sync(ctx.storage.participants.get, principal.tenant_id, participant_id)
    if rec is None:
        raise HTTPException(404, f"no participant {participant_id!r}")
    return participant_out(rec)


@router.put(
    "/{participant_id}",
    summary="Set a participant's bone ratios (creates the participant)",
    responses={201: {"model": ParticipantOut, "description": "created"}},
)
async def put_participant(
    body: ParticipantPut,
    principal: PrincipalDep,
    participant_id: ParticipantIdDep,
    ctx: ContextDep,
    response: Response,
) -> ParticipantOut:
    try:
        state = body.bone_ratios.to_state().to_dict()
    except ValueError as exc:
        raise HTTPException(422, f"bone_ratios: {exc}") from None
    try:
        rec, created = await anyio.to_thread.run_sync(
            ctx.storage.participants.put, principal.tenant_id, participant_id, state
        )
    except TenantGone:  # deleted since this worker verified the key (its cache, at most auth_cache_s)
        raise HTTPException(401, "the tenant of this API key was deleted") from None
    response.status_code = 201 if created else 200
    return participant_out(rec)


@router.delete(
    "/{participant_id}",
    status_code=204,
    summary="Forget a participant",
    responses={404: {"description": "no such participant"}},
)
async def delete_participant(principal: PrincipalDep, participant_id: ParticipantIdDep, ctx: ContextDep) -> Response:
    ok = await anyio.to_thread.run_sync(ctx.storage.participants.delete, principal.tenant_id, participant_id)
    if not ok:
        raise HTTPException(404, f"no participant {participant_id!r}")
    return Response(status_code=204)
