"""The request handlers' dependencies, as ``Annotated`` aliases (the FastAPI full-stack template's ``deps.py``).

A handler declares what it needs by type, never by repeating ``Depends(...)``::

    @router.get("/v1/participants")
    async def list_participants(principal: PrincipalDep, ctx: ContextDep) -> ParticipantList: ...

* :data:`ContextDep` — the worker's :class:`~physiopose.service.context.ServiceContext` (``app.state.ctx``);
* :data:`PrincipalDep` — the tenant and API key of the request (bearer token or ``X-API-Key``), else 401, or 429
  for an address with too many failed attempts (:meth:`ServiceContext.authenticate
  <physiopose.service.context.ServiceContext.authenticate>`).

FastAPI resolves a dependency once per request, so a handler and its other dependencies share one principal.
The WebSocket ``/v1/stream`` authenticates in :mod:`physiopose.service.streams` instead (its key may also come in
the query string, and its failures are close codes, not HTTP statuses).
"""

from __future__ import annotations

import math
from typing import Annotated

from fastapi import Depends, HTTPException, Request, status
from fastapi.security import APIKeyHeader, HTTPAuthorizationCredentials, HTTPBearer

from physiopose.service import metrics
from physiopose.service.context import AuthThrottled, ServiceContext
from physiopose.service.db import Principal

__all__ = ["ContextDep", "PrincipalDep", "get_context", "require_principal"]

bearer_scheme = HTTPBearer(auto_error=False, description="API key as a bearer token: 'Authorization: Bearer ppk_...'")
header_scheme = APIKeyHeader(name="X-API-Key", auto_error=False, description="API key in the X-API-Key header")


def get_context(request: Request) -> ServiceContext:
    """The application's :class:`ServiceContext`."""
    ctx: ServiceContext = request.app.state.ctx
    return ctx


ContextDep = Annotated[ServiceContext, Depends(get_context)]
"""The worker's :class:`ServiceContext`."""


async def require_principal(
    request: Request,
    bearer: Annotated[HTTPAuthorizationCredentials | None, Depends(bearer_scheme)],
    header_key: Annotated[str | None, Depends(header_scheme)],
    ctx: ContextDep,
) -> Principal:
    """The tenant and key of the request's API key (bearer token, else ``X-API-Key``); 401 or 429 otherwise."""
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


PrincipalDep = Annotated[Principal, Depends(require_principal)]
"""Who the request is (401/429 before the handler runs otherwise)."""
