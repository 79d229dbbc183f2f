"""``WS /v1/stream`` (the sessions are :mod:`physiopose.service.streams`) and ``GET /v1/stream/schema``."""

from __future__ import annotations

from fastapi import APIRouter

from physiopose.service.models import (
    EndedMessage,
    EndMessage,
    ErrorMessage,
    FrameMessage,
    ResultMessage,
    StartedMessage,
    StartMessage,
    StreamSchema,
)
from physiopose.service.streams import stream_endpoint

router = APIRouter()
router.add_api_websocket_route("/v1/stream", stream_endpoint, name="stream")

CLOSE_CODES = {
    "1000": "session ended",
    "1003": "a binary message that is not the offered frame format (magic) or uses another dtype",
    "1007": "a text message that is not JSON, or a binary message whose size does not match its header",
    "1008": "policy: authentication, stream limit, protocol order, idle timeout or too many rejected messages",
    "1009": "message too big",
    "1011": "internal error",
    "1013": "the worker is at capacity (a new stream): retry in a few seconds",
}


@router.get(
    "/v1/stream/schema",
    tags=["refinement"],
    summary="JSON Schemas of the WebSocket /v1/stream messages (for client generators)",
)
async def stream_schema() -> StreamSchema:
    client = {m.__name__: m.model_json_schema() for m in (StartMessage, FrameMessage, EndMessage)}
    server = {m.__name__: m.model_json_schema() for m in (StartedMessage, ResultMessage, ErrorMessage, EndedMessage)}
    return StreamSchema(url="/v1/stream", client_to_server=client, server_to_client=server, close_codes=CLOSE_CODES)
