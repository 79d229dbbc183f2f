"""The service's HTTP and WebSocket routes, one ``APIRouter`` per resource (put together by
:func:`physiopose.service.app.create_app`):

* :mod:`.operations` — ``GET /healthz``, ``GET /metrics``;
* :mod:`.participants` — ``GET/PUT/DELETE /v1/participants/{id}``, ``GET /v1/participants``;
* :mod:`.refine` — ``POST /v1/refine``;
* :mod:`.stream` — ``WS /v1/stream`` (sessions in :mod:`physiopose.service.streams`), ``GET /v1/stream/schema``;
* :mod:`.sessions` — ``GET /v1/sessions/{id}`` and its downloads (a finished recorded stream);
* :mod:`.device_page` — ``GET /`` (the device page), ``/web/...`` and ``/vendor/...`` (its files).

Handlers get the worker's :class:`~physiopose.service.context.ServiceContext` and the caller's
:class:`~physiopose.service.db.Principal` by type, ``ContextDep`` and ``PrincipalDep`` (:mod:`physiopose.service.deps`),
and return their response models (:mod:`physiopose.service.models`).
"""
