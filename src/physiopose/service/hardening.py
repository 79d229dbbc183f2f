"""Protections around the application: security headers, API keys kept out of logs, a deadline for headers.

* :class:`BodyLimit`: ASGI middleware refusing request bodies over ``max_body_bytes`` (1 MiB) before FastAPI reads
  them (``POST /v1/refine`` has its own limit).
* :class:`SecurityHeaders`: ASGI middleware adding ``X-Content-Type-Options: nosniff``, ``Referrer-Policy:
  no-referrer``, ``X-Frame-Options: DENY`` to every HTTP response and ``Cache-Control: no-store`` to the API's
  (``/v1/...``: tenant data must not sit in a browser's or proxy's cache).
* :class:`RedactKeys`: a logging filter that replaces API keys (``ppk_<id>_<secret>`` keeps its id) and the value
  of an ``api_key=`` query parameter in log records; :func:`install_log_redaction` puts it on uvicorn's loggers
  (the access log and the WebSocket "accepted" lines print the path with its query string).
* :class:`HeaderTimeoutProtocol`: uvicorn's httptools protocol with a deadline for each request's headers
  (``PHYSIOPOSE_HEADER_TIMEOUT_S``, default 10 s): uvicorn itself waits forever for a slow client's headers
  (slowloris); and a bound on their size (``PHYSIOPOSE_MAX_HEADER_BYTES``, 32 KiB; 431 beyond): httptools
  buffers header lines without any limit.
"""

from __future__ import annotations

import asyncio
import logging
import re
from typing import Any

from physiopose.service.settings import ServiceSettings

_KEY_RE = re.compile(r"(ppk_[0-9a-fA-F]{12}_)[A-Za-z0-9_\-]+")
_QUERY_RE = re.compile(r"((?:^|[?&;\s])api_key=)[^&\s\"']*", re.IGNORECASE)


def redact(text: str) -> str:
    """``text`` with API key secrets and ``api_key=`` values replaced by ``***``."""
    return _QUERY_RE.sub(r"\1***", _KEY_RE.sub(r"\1***", text))


class RedactKeys(logging.Filter):
    """Redacts API keys in a record's message and arguments (never drops a record)."""

    def filter(self, record: logging.LogRecord) -> bool:
        if isinstance(record.msg, str) and ("ppk_" in record.msg or "api_key" in record.msg.lower()):
            record.msg = redact(record.msg)
        if record.args:
            if isinstance(record.args, tuple):
                record.args = tuple(redact(a) if isinstance(a, str) else a for a in record.args)
            elif isinstance(record.args, dict):
                record.args = {k: redact(v) if isinstance(v, str) else v for k, v in record.args.items()}
        return True


_FILTER = RedactKeys()
LOGGERS = ("uvicorn", "uvicorn.access", "uvicorn.error", "physiopose.service")


def install_log_redaction() -> None:
    """Add the filter to uvicorn's and the service's loggers (idempotent; filters survive uvicorn's dictConfig)."""
    for name in LOGGERS:
        logger = logging.getLogger(name)
        if _FILTER not in logger.filters:
            logger.addFilter(_FILTER)
        for handler in logger.handlers:  # records propagated from child loggers pass handlers, not the logger
            if _FILTER not in handler.filters:
                handler.addFilter(_FILTER)


_API_HEADERS = [(b"cache-control", b"no-store")]
_COMMON_HEADERS = [
    (b"x-content-type-options", b"nosniff"),
    (b"referrer-policy", b"no-referrer"),
    (b"x-frame-options", b"DENY"),
]


_INTERNAL_ERROR = b'{"detail":"internal server error"}'


class SecurityHeaders:
    """Pure ASGI middleware (no buffering of streamed responses, WebSockets untouched).

    It also answers a request whose handler raised (a bug) with a one-line JSON 500 carrying these headers:
    Starlette's own 500 is sent by its outermost middleware, outside this one, without them.
    """

    def __init__(self, app: Any):
        self.app = app

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http":
            await self.app(scope, receive, send)
            return
        extra = _COMMON_HEADERS + (_API_HEADERS if scope.get("path", "").startswith("/v1/") else [])
        started = False

        async def send_with_headers(message: dict) -> None:
            nonlocal started
            if message["type"] == "http.response.start":
                started = True
                present = {name.lower() for name, _ in message.get("headers", [])}
                message = dict(message)
                message["headers"] = list(message.get("headers", [])) + [h for h in extra if h[0] not in present]
            await send(message)

        try:
            await self.app(scope, receive, send_with_headers)
        except Exception:
            if started:  # too late for a status: uvicorn drops the connection
                raise
            logging.getLogger("physiopose.service").exception(
                "unhandled error in %s %s", scope.get("method"), scope.get("path")
            )
            await send_with_headers(
                {
                    "type": "http.response.start",
                    "status": 500,
                    "headers": [
                        (b"content-type", b"application/json"),
                        (b"content-length", str(len(_INTERNAL_ERROR)).encode()),
                        (b"connection", b"close"),
                    ],
                }
            )
            await send({"type": "http.response.body", "body": _INTERNAL_ERROR})


class BodyLimit:
    """Pure ASGI middleware capping request bodies at ``max_bytes`` (413), except on the paths in ``exempt``.

    FastAPI reads and parses a route's JSON body *before* its dependencies run, authentication included, and
    uvicorn sets no size limit: without this, anybody could make a worker parse a body of any size. ``POST
    /v1/refine`` reads its own body (after authentication, to disk, with its own limit) and is exempt.
    """

    def __init__(self, app: Any, max_bytes: int, exempt: tuple[str, ...] = ()):
        self.app = app
        self.max_bytes = max_bytes
        self.exempt = exempt

    async def __call__(self, scope: dict, receive: Any, send: Any) -> None:
        if scope["type"] != "http" or scope.get("path") in self.exempt:
            await self.app(scope, receive, send)
            return
        for name, value in scope.get("headers", []):
            if name == b"content-length":
                if not value.isdigit() or int(value) > self.max_bytes:
                    await self._too_large(send)
                    return
        received = 0

        async def limited_receive() -> dict:
            nonlocal received
            message = await receive()
            if message["type"] == "http.request":
                received += len(message.get("body", b""))
                if received > self.max_bytes:
                    from fastapi import HTTPException

                    raise HTTPException(413, f"request body exceeds {self.max_bytes} bytes")
            return message

        await self.app(scope, limited_receive, send)

    async def _too_large(self, send: Any) -> None:
        body = f'{{"detail":"request body exceeds {int(self.max_bytes)} bytes"}}'.encode()
        await send(
            {
                "type": "http.response.start",
                "status": 413,
                "headers": [
                    (b"content-type", b"application/json"),
                    (b"content-length", str(len(body)).encode()),
                    (b"connection", b"close"),
                ],
            }
        )
        await send({"type": "http.response.body", "body": body})


try:
    from uvicorn.protocols.http.httptools_impl import HttpToolsProtocol
except ImportError:  # pragma: no cover - httptools comes with uvicorn[standard]
    HttpToolsProtocol = None  # type: ignore[assignment,misc]

if HttpToolsProtocol is not None:

    class HeaderTimeoutProtocol(HttpToolsProtocol):  # type: ignore[misc,valid-type]
        """uvicorn's httptools protocol, closing a connection whose request headers are not complete in time.

        The deadline starts when the connection opens (or, on a kept-alive connection, when the next request's
        first byte arrives) and ends with the headers; bodies have their own limit in the endpoint that reads them.
        """

        header_timeout_s: float | None = None
        max_header_bytes: int | None = None

        def connection_made(self, transport: Any) -> None:  # type: ignore[override]
            self._header_timer: asyncio.TimerHandle | None = None
            self._head_bytes = 0  # bytes received since the current request head began
            self._in_head = True  # no request's headers are complete yet (a new connection, or after a body)
            if type(self).max_header_bytes is None:
                type(self).max_header_bytes = ServiceSettings.from_env().max_header_bytes
            super().connection_made(transport)
            self._arm_header_timer()

        def data_received(self, data: bytes) -> None:
            """Feed the parser, then refuse a request head that has grown past ``max_header_bytes`` (431).

            Counted after feeding, so that a chunk holding the end of the headers and the start of a body is not
            charged to the head; what the parser buffers stays under the bound plus one chunk (at most 256 KiB).
            """
            if self._in_head:
                self._head_bytes += len(data)
            super().data_received(data)
            limit = type(self).max_header_bytes
            if self._in_head and limit and self._head_bytes > limit and not self.transport.is_closing():
                self._refuse_head(limit)

        def _refuse_head(self, limit: int) -> None:
            self._disarm_header_timer()
            body = b'{"detail":"request headers exceed %d bytes"}' % limit
            head = [b"HTTP/1.1 431 Request Header Fields Too Large"]
            head += [name + b": " + value for name, value in _COMMON_HEADERS]
            head += [
                b"content-type: application/json",
                b"content-length: %d" % len(body),
                b"connection: close",
            ]
            self.logger.info("closing a connection whose request headers exceeded %d bytes", limit)
            self.transport.write(b"\r\n".join(head) + b"\r\n\r\n" + body)
            self.transport.close()
            self.parser = None  # type: ignore[assignment]  # what it buffered goes now, not when the peer goes

        def _arm_header_timer(self) -> None:
            if self._header_timer is None:
                cls = type(self)
                if cls.header_timeout_s is None:
                    cls.header_timeout_s = ServiceSettings.from_env().header_timeout_s
                if cls.header_timeout_s and cls.header_timeout_s > 0:
                    self._header_timer = self.loop.call_later(cls.header_timeout_s, self._header_timeout)

        def _disarm_header_timer(self) -> None:
            if self._header_timer is not None:
                self._header_timer.cancel()
                self._header_timer = None

        def _header_timeout(self) -> None:
            self._header_timer = None
            if self.transport is not None and not self.transport.is_closing():
                self.logger.info(
                    "closing a connection whose request headers did not arrive in %.0f s", type(self).header_timeout_s
                )
                self.transport.close()

        def on_message_begin(self) -> None:
            super().on_message_begin()
            self._arm_header_timer()

        def on_headers_complete(self) -> None:
            self._disarm_header_timer()
            self._in_head = False
            self._head_bytes = 0
            super().on_headers_complete()

        def on_message_complete(self) -> None:
            super().on_message_complete()
            self._in_head = True  # the next bytes on this connection are the next request's head

        def connection_lost(self, exc: Exception | None) -> None:
            self._disarm_header_timer()
            super().connection_lost(exc)
else:  # pragma: no cover
    HeaderTimeoutProtocol = None  # type: ignore[assignment,misc]
