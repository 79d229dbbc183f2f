"""Service limits and defaults, overridable by keyword (``create_app(db_url, **limits)``) or ``PHYSIOPOSE_*``
environment variables."""

from __future__ import annotations

import os
from dataclasses import dataclass, fields, replace
from pathlib import Path
from typing import Any

ENV_DB_URL = "PHYSIOPOSE_DB_URL"
"""Environment variable holding the database URL (``physiopose serve --db`` sets it for the worker processes)."""


def default_db_url() -> str:
    """``$PHYSIOPOSE_DB_URL``, else a SQLite file in the user's data directory (created on first use)."""
    url = os.environ.get(ENV_DB_URL)
    if url:
        return url
    base = Path(os.environ.get("XDG_DATA_HOME") or Path.home() / ".local" / "share") / "physiopose"
    return f"sqlite:///{base / 'service.sqlite3'}"


@dataclass(frozen=True)
class ServiceSettings:
    """Limits of the service. Every field can be set by ``PHYSIOPOSE_<FIELD NAME IN CAPITALS>``."""

    max_message_bytes: int = 64 * 1024
    """Largest WebSocket message accepted (a frame message is about 6 KiB); larger ones close the stream (1009)."""
    max_frame_rate: float = 60.0
    """Frames per second a stream may send (token bucket); excess frames are rejected (``rate_limited``)."""
    rate_burst_s: float = 2.0
    """Seconds of ``max_frame_rate`` a stream may send at once (network jitter, a server catching up)."""
    max_fps: float = 120.0
    """Largest declared frame rate of a stream (``fps`` in the start message)."""
    max_streams_per_key: int = 32
    """Concurrent streams per API key, across all worker processes."""
    store_every: int = 30
    """Store a streaming participant's bone-ratio state every this many frames (and when the session ends)."""
    idle_timeout_s: float = 60.0
    """A stream that sends nothing for this long is closed (1008)."""
    start_timeout_s: float = 15.0
    """Time allowed between connecting and the start message."""
    max_consecutive_errors: int = 50
    """A stream whose last this-many messages were all rejected is closed (1008)."""
    max_upload_bytes: int = 64 * 1024 * 1024
    """Largest ``POST /v1/refine`` body."""
    max_refine_frames: int = 36_000
    """Longest recording ``POST /v1/refine`` accepts (20 minutes at 30 frames/s)."""
    max_concurrent_refines: int = 1
    """``POST /v1/refine`` jobs running at once per worker process (the others wait), so streams keep the CPU."""
    max_queued_refines: int = 4
    """``POST /v1/refine`` requests per worker process waiting for a slot; more get 503 (their bodies wait on disk)."""
    refine_memory_bytes: int = 1024 * 1024 * 1024
    """Memory the running ``POST /v1/refine`` jobs of all the server's workers may take together, as priced before
    they start from their rows and frames (physiopose.service.budget: a 36,000-frame Parquet job ~0.8 GiB, one of
    3,000 frames ~0.4 GiB, so one maximum job runs at a time, or two smaller ones). A job that does not fit waits
    (``refine_queue_timeout_s``); one priced above the whole budget gets 413; 0: no budget."""
    refine_queue_timeout_s: float = 600.0
    """How long a priced job waits for the memory it needs before it gets 503 with ``Retry-After``."""
    refine_ledger: str = ""
    """File in which the workers of one server share their running jobs' prices (``physiopose serve`` sets it for
    its workers); empty: this process only."""
    max_body_bytes: int = 1024 * 1024
    """Largest body of every other request (a participant's state is ~1 KiB); read before authentication, so small."""
    max_parse_bytes: int = 384 * 1024 * 1024
    """Memory a JSON upload may take once parsed (estimated from its structure before parsing; 413 beyond)."""
    refine_in_child_bytes: int = 1024 * 1024
    """Uploads at least this large are parsed and refined in a child process (in the worker, the parsers and a
    long refinement would hold the interpreter lock its streams need; see physiopose.service.job); 0: never."""
    body_timeout_s: float = 120.0
    """Time allowed for receiving a ``POST /v1/refine`` body (408 beyond: a slow upload cannot hold a slot)."""
    header_timeout_s: float = 10.0
    """Time allowed for a request's headers after the connection opens (slowloris); the connection is then closed."""
    worker_busy_share: float = 0.8
    """Share of its core a worker's event-loop thread may spend on its streams' messages before it refuses new
    streams (close 1013), as it does while their turns wait; 0 turns off the fair shares between tenants as well
    (each stream's pace, the tenants' turns: physiopose.service.fairness)."""
    max_header_bytes: int = 32 * 1024
    """Largest request head (request line and headers) a connection may send; beyond, 431 and the connection is
    closed. uvicorn's httptools parser has no bound: 16 connections sending endless header lines took 1 GiB."""
    max_connections: int = 512
    """Open connections per worker process (uvicorn's ``limit_concurrency``); beyond, requests get 503."""
    auth_failures_per_minute: int = 30
    """Failed authentications one client address may make per minute per worker (then 429 / close 1008); 0: no
    limit."""
    stream_heartbeat_s: float = 10.0
    """How often a worker marks its open streams alive in the database (for the per-key stream limit) and ends
    the streams of revoked or deleted keys."""
    stream_stale_s: float = 45.0
    """A stream not marked alive for this long (its worker died) no longer counts against the limit."""
    auth_cache_s: float = 30.0
    """How long a worker trusts a verified API key before hashing it again (also the revocation delay)."""
    db_pool_size: int = 5
    """Database connections each worker process keeps open (PostgreSQL; SQLAlchemy's ``pool_size``). Servers ×
    workers × (``db_pool_size`` + ``db_max_overflow``) must stay below the database's ``max_connections``."""
    db_max_overflow: int = 5
    """Connections a worker may open beyond ``db_pool_size`` at a peak (closed again when returned)."""
    warmup: bool = True
    """Compile/load the engine at startup so the first stream does not wait for numba."""
    prior: str = "default"
    """The posture prior every stream and refine job uses (``physiopose serve --prior``): ``default`` (shipped),
    ``none`` (the engine without it) or a prior file (:mod:`physiopose.prior`)."""
    docs: bool = True
    """Serve the interactive API documentation ``/docs`` and ``/redoc`` (their scripts come from a CDN, see
    docs/SERVICE.md); ``/openapi.json`` is always served."""

    @classmethod
    def from_env(cls, **overrides: object) -> ServiceSettings:
        values: dict[str, Any] = {}  # field name -> value of that field's type
        for f in fields(cls):
            raw = os.environ.get("PHYSIOPOSE_" + f.name.upper())
            if raw is None:
                continue
            typ = type(getattr(cls, f.name))
            if typ is bool:
                values[f.name] = raw.strip().lower() in ("1", "true", "yes", "on")
            else:
                try:
                    values[f.name] = typ(raw)
                except ValueError:
                    raise ValueError(f"PHYSIOPOSE_{f.name.upper()}={raw!r} is not a valid {typ.__name__}") from None
        values.update({k: v for k, v in overrides.items() if v is not None})
        return replace(cls(), **values)

    def limits(self) -> dict[str, float | int]:
        """The limits a client needs to know (sent in the stream's ``started`` message)."""
        return {
            "max_message_bytes": self.max_message_bytes,
            "max_frame_rate": self.max_frame_rate,
            "max_fps": self.max_fps,
            "max_streams_per_key": self.max_streams_per_key,
            "store_every": self.store_every,
            "idle_timeout_s": self.idle_timeout_s,
        }
