"""``physiopose serve`` and ``physiopose keys create|list|revoke`` (added to the main CLI by :func:`register`).

Nothing heavy is imported at module level: the main CLI imports this module for every command.
"""

from __future__ import annotations

import logging
import operator
import os
import socket
import sys
import tempfile
from typing import Any

import typer

from physiopose.service.settings import ENV_DB_URL

DB_HELP = (
    "SQLAlchemy database URL, e.g. sqlite:///service.sqlite3 or postgresql+psycopg://user@host/db "
    "(default: $PHYSIOPOSE_DB_URL, else ~/.local/share/physiopose/service.sqlite3)"
)


def _db(url: str | None) -> str:
    from physiopose.service.settings import default_db_url

    return url or default_db_url()


def serve(
    host: str = typer.Option("127.0.0.1", "--host", help="interface to listen on (0.0.0.0 for all)"),
    port: int = typer.Option(8000, "--port", help="TCP port"),
    db: str | None = typer.Option(None, "--db", help=DB_HELP),
    workers: int = typer.Option(0, "--workers", help="worker processes (0: one per CPU core)"),
    log_level: str = typer.Option("info", "--log-level", help="uvicorn log level"),
    max_streams_per_key: int | None = typer.Option(
        None, "--max-streams-per-key", help="concurrent streams per API key (default 32)"
    ),
    max_frame_rate: float | None = typer.Option(
        None, "--max-frame-rate", help="frames/s a stream may send (default 60)"
    ),
    store_every: int | None = typer.Option(
        None, "--store-every", help="store a participant's state every N frames (default 30)"
    ),
    ws_impl: str = typer.Option(
        "auto", "--ws", help="uvicorn WebSocket implementation (auto, websockets, websockets-sansio, wsproto)"
    ),
    ws_deflate: bool = typer.Option(
        True,
        "--ws-deflate/--no-ws-deflate",
        help="offer permessage-deflate compression (smaller messages, a little more CPU)",
    ),
    balance: str = typer.Option(
        "auto",
        "--balance",
        help=(
            "how connections reach the workers: 'least-loaded' (the supervisor accepts every connection and hands it "
            "to the worker with the fewest open connections), 'reuseport' (each worker listens on its own "
            "SO_REUSEPORT socket and the kernel spreads connections by a hash of their addresses: 36/24 splits "
            "happen), 'shared' (one socket; whichever worker accepts first takes the connection, unevenly); 'auto': "
            "least-loaded on Linux, else shared"
        ),
    ),
    prior: str | None = typer.Option(
        None,
        "--prior",
        help="posture prior of every stream and job: default (shipped), none, or a .npz of `physiopose prior train`",
    ),
) -> None:
    """Run the refinement service (WebSocket /v1/stream, REST /v1/refine, /v1/participants, /healthz, /metrics)."""
    import uvicorn

    from physiopose.service.hardening import HeaderTimeoutProtocol
    from physiopose.service.migrate import upgrade
    from physiopose.service.settings import ServiceSettings

    if prior is not None:
        from physiopose.cli import cli_errors, prior_config

        with cli_errors():  # a bad file fails here, in one line, before any worker starts
            os.environ["PHYSIOPOSE_PRIOR"] = prior_config(prior).prior
    url = _db(db)
    n_workers = workers if workers > 0 else (os.cpu_count() or 1)
    mode = balance_mode(balance)
    for name, value in (
        ("MAX_STREAMS_PER_KEY", max_streams_per_key),
        ("MAX_FRAME_RATE", max_frame_rate),
        ("STORE_EVERY", store_every),
    ):
        if value is not None:
            os.environ["PHYSIOPOSE_" + name] = str(value)
    settings = ServiceSettings.from_env()  # validates the environment before workers start
    upgrade(url)  # once, before any worker starts (workers then find the schema at head)
    os.environ[ENV_DB_URL] = url
    ws_max = max(1024 * 1024, settings.max_message_bytes * 2)
    # httptools with a deadline for request headers (uvicorn has none); connections per worker are capped
    # (HeaderTimeoutProtocol is None without httptools)
    hardening: dict[str, Any] = {
        "http": "auto" if HeaderTimeoutProtocol is None else HeaderTimeoutProtocol,
        "limit_concurrency": settings.max_connections or None,
        # the same bound on request heads for uvicorn's h11 protocol (used without httptools); HeaderTimeoutProtocol
        # applies max_header_bytes itself
        "h11_max_incomplete_event_size": settings.max_header_bytes,
    }
    typer.echo(
        f"physiopose service on http://{host}:{port} ({n_workers} worker{'s' if n_workers > 1 else ''}"
        f"{f', connections spread by {mode}' if n_workers > 1 else ''}, database {_redact(url)})",
        err=True,
    )
    if n_workers > 1:
        if not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="physiopose-metrics-")
        os.environ["PHYSIOPOSE_MIGRATE"] = "0"
        if not os.environ.get("PHYSIOPOSE_REFINE_LEDGER"):  # the workers' refine jobs share one memory budget
            ledger_dir = tempfile.mkdtemp(prefix="physiopose-serve-")
            os.environ["PHYSIOPOSE_REFINE_LEDGER"] = os.path.join(ledger_dir, "refine-jobs.json")
        if HeaderTimeoutProtocol is not None:
            # by name: a worker unpickles its config before it answers the supervisor's health checks, and a class
            # would make it import physiopose first (seconds on a loaded machine; uvicorn kills a silent worker)
            hardening["http"] = "physiopose.service.hardening:HeaderTimeoutProtocol"
        config = uvicorn.Config(
            "physiopose.service.app:app_from_env",
            factory=True,
            host=host,
            port=port,
            workers=n_workers,
            log_level=log_level,
            ws=ws_impl,
            ws_max_size=ws_max,
            ws_per_message_deflate=ws_deflate,
            timeout_graceful_shutdown=10,
            timeout_worker_healthcheck=WORKER_HEALTHCHECK_S,
            **hardening,
        )
        _run_workers(config, mode)
    else:
        from physiopose.service.app import create_app

        uvicorn.run(
            create_app(url, migrate=False, settings=settings),
            host=host,
            port=port,
            log_level=log_level,
            ws=ws_impl,
            ws_max_size=ws_max,
            ws_per_message_deflate=ws_deflate,
            timeout_graceful_shutdown=10,
            **hardening,
        )


BALANCE_MODES = ("auto", "least-loaded", "reuseport", "shared")
WORKER_HEALTHCHECK_S = 30
"""Seconds a worker may take to answer the supervisor's ping before it is killed and replaced (uvicorn's default,
5 s, killed workers still importing on a machine whose other jobs took the CPU, over and over)."""


def balance_mode(balance: str) -> str:
    """``reuseport`` or ``shared`` for ``--balance`` (``auto``: reuseport where the kernel balances it, Linux)."""
    if balance not in BALANCE_MODES:
        typer.echo(f"error: --balance must be one of {', '.join(BALANCE_MODES)}, not {balance!r}", err=True)
        raise typer.Exit(2)
    if balance == "auto":
        return "least-loaded" if sys.platform.startswith("linux") and _can_hand_off() else "shared"
    if balance == "reuseport" and not hasattr(socket, "SO_REUSEPORT"):
        typer.echo("error: --balance reuseport: this system has no SO_REUSEPORT", err=True)
        raise typer.Exit(2)
    if balance == "least-loaded" and not _can_hand_off():
        typer.echo("error: --balance least-loaded: this system cannot pass sockets between processes", err=True)
        raise typer.Exit(2)
    return balance


def _can_hand_off() -> bool:
    """Can the supervisor pass accepted sockets to its workers (Unix sockets with SCM_RIGHTS, SOCK_SEQPACKET)?"""
    return all(hasattr(socket, name) for name in ("AF_UNIX", "SCM_RIGHTS", "SOCK_SEQPACKET", "CMSG_SPACE"))


def reuseport_socket(host: str, port: int) -> socket.socket:
    """A TCP socket bound to ``(host, port)`` with ``SO_REUSEPORT`` (and ``SO_REUSEADDR``), not yet listening.

    Every process that binds the same address this way gets a listening socket of its own, and Linux hands each new
    connection to one of the group's listening sockets by a hash of its addresses and ports: an even split across
    worker processes, whichever of them is busy (with one shared socket, the worker that happens to wait in
    ``accept`` gets it, and one worker typically took 80 % of the streams). Sockets bound without
    ``SO_REUSEPORT``, or by another user, cannot join the group (``EADDRINUSE``).
    """
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
    try:
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
        sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEPORT, 1)
        sock.bind((host, port))
    except OSError:
        sock.close()
        raise
    return sock


class _Call:
    """Pickles as the call ``func(*args)``: unpickling runs it (``func`` and ``args`` must pickle by themselves)."""

    def __init__(self, func: Any, *args: Any):
        self.func, self.args = func, args

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        return (self.func, self.args)


class ReusePortListener:
    """What uvicorn's supervisor hands every worker process it starts (at start-up, on SIGHUP, SIGTTIN, or to
    replace a dead one) in place of its one shared socket: unpickled in the new process, it becomes a socket of that
    process's own, bound with ``SO_REUSEPORT`` to the same address and not yet listening. uvicorn listens on it once
    the worker's start-up (the engine's warm-up included) is done, and closes it on shutdown.

    It pickles as a recipe of standard-library calls only (``socket.socket``, then ``setsockopt`` and ``bind`` on
    that same socket through ``operator.methodcaller``), so that the worker imports nothing heavy before it answers
    the supervisor's first health check: importing physiopose takes several seconds on a loaded machine, and uvicorn
    kills a worker that has not answered within 5 s.

    The supervisor keeps :attr:`sock`, bound the same way but never listening: it reserves the port (a port in use
    fails here, before any worker starts), turns port 0 into a real one, and receives no connection.
    """

    def __init__(self, host: str, port: int):
        self.sock = reuseport_socket(host, port)
        self.host = host
        self.family = self.sock.family
        self.port: int = self.sock.getsockname()[1]

    def __reduce__(self) -> tuple[Any, tuple[Any, ...]]:
        sock = _Call(socket.socket, self.family, socket.SOCK_STREAM, socket.IPPROTO_TCP)
        steps = (
            sock,  # the same object below: pickle's memo makes the calls act on the socket just created
            _Call(operator.methodcaller("setsockopt", socket.SOL_SOCKET, socket.SO_REUSEADDR, 1), sock),
            _Call(operator.methodcaller("setsockopt", socket.SOL_SOCKET, socket.SO_REUSEPORT, 1), sock),
            _Call(operator.methodcaller("bind", (self.host, self.port)), sock),
        )
        return (operator.itemgetter(0), (steps,))

    def close(self) -> None:
        self.sock.close()


def _run_workers(config: Any, mode: str) -> None:
    """uvicorn's multi-worker supervisor (graceful SIGINT/SIGTERM, SIGHUP restarts, SIGTTIN/SIGTTOU, dead workers
    replaced), with connections handed to the least-loaded worker by the supervisor (``least-loaded``,
    :mod:`physiopose.service.handoff`), each worker on its own ``SO_REUSEPORT`` socket (``reuseport``) or all on one
    (``shared``)."""
    from uvicorn.supervisors import Multiprocess

    log = logging.getLogger("uvicorn.error")
    if mode == "least-loaded":
        from physiopose.service.handoff import run_supervisor

        listener = config.bind_socket()  # bound now (a port in use fails here), listening once the workers are ready
        listener.set_inheritable(False)
        with tempfile.TemporaryDirectory(prefix="physiopose-handoff-") as registry:
            run_supervisor(config, listener, registry)
        return
    if mode == "shared":
        sockets = [config.bind_socket()]
        listener = None
    else:
        try:
            listener = ReusePortListener(config.host, config.port)
        except OSError as exc:
            from uvicorn.config import STARTUP_FAILURE

            log.error("cannot bind %s:%d: %s", config.host, config.port, exc)
            raise SystemExit(STARTUP_FAILURE) from exc
        sockets = [listener]  # type: ignore[list-item]  # each worker unpickles it into a socket of its own
        log.info(
            "Uvicorn running on http://%s:%d, one SO_REUSEPORT socket per worker (Press CTRL+C to quit)",
            config.host,
            listener.port,
        )
    try:
        Multiprocess(config, sockets=sockets).run()
    except KeyboardInterrupt:  # pragma: no cover - the supervisor handles SIGINT itself
        pass
    finally:
        if listener is not None:
            listener.close()
        for s in sockets:
            if isinstance(s, socket.socket):
                s.close()


def _redact(url: str) -> str:
    try:
        from sqlalchemy.engine import make_url

        return make_url(url).render_as_string(hide_password=True)
    except Exception:  # noqa: BLE001
        return url


keys_app = typer.Typer(help="Manage API keys (hashed at rest; a key is shown only when created).", no_args_is_help=True)


@keys_app.command("create")
def keys_create(
    tenant: str = typer.Option(..., "--tenant", help="tenant the key belongs to (created if new)"),
    db: str | None = typer.Option(None, "--db", help=DB_HELP),
    label: str | None = typer.Option(None, "--label", help="a note stored with the key"),
) -> None:
    """Create an API key for TENANT and print it (it cannot be shown again)."""
    from physiopose.service.auth import create_api_key
    from physiopose.service.db import Storage
    from physiopose.service.migrate import upgrade

    url = _db(db)
    upgrade(url)
    storage = Storage(url)
    try:
        key = create_api_key(storage, tenant, label)
    except ValueError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    finally:
        storage.close()
    typer.echo(key)
    if sys.stderr.isatty():
        typer.echo(f"(key for tenant {tenant!r}; store it now, only its hash is kept)", err=True)


@keys_app.command("list")
def keys_list(
    tenant: str | None = typer.Option(None, "--tenant", help="only this tenant's keys"),
    db: str | None = typer.Option(None, "--db", help=DB_HELP),
) -> None:
    """List key ids (never the keys themselves)."""
    from physiopose.service.db import Storage
    from physiopose.service.migrate import upgrade

    url = _db(db)
    upgrade(url)
    storage = Storage(url)
    try:
        for k in storage.tenants.list_keys(tenant):
            state = f"revoked {k['revoked_at']}" if k["revoked_at"] else "active"
            typer.echo(f"{k['key_id']}\t{k['tenant']}\t{state}\t{k['created_at']}\t{k['label'] or ''}")
    finally:
        storage.close()


@keys_app.command("revoke")
def keys_revoke(
    key_id: str = typer.Argument(..., help="the key id (the 12 hex digits after 'ppk_')"),
    db: str | None = typer.Option(None, "--db", help=DB_HELP),
) -> None:
    """Revoke a key (running workers refuse it and end its open streams within 10 s, their heartbeat)."""
    from physiopose.service.db import Storage
    from physiopose.service.migrate import upgrade

    url = _db(db)
    upgrade(url)
    storage = Storage(url)
    try:
        if not storage.tenants.revoke_key(key_id):
            typer.echo(f"error: no active key {key_id!r}", err=True)
            raise typer.Exit(1)
    finally:
        storage.close()
    typer.echo(f"revoked {key_id}")


tenants_app = typer.Typer(
    help="List or delete tenants (a tenant's deletion erases all its keys and participants).", no_args_is_help=True
)


@tenants_app.command("list")
def tenants_list(db: str | None = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """List tenants with their numbers of keys and participants."""
    from physiopose.service.db import Storage
    from physiopose.service.migrate import upgrade

    url = _db(db)
    upgrade(url)
    storage = Storage(url)
    try:
        for t in storage.tenants.list_all():
            typer.echo(f"{t['tenant']}\t{t['keys']} keys\t{t['participants']} participants\t{t['created_at']}")
    finally:
        storage.close()


@tenants_app.command("delete")
def tenants_delete(
    tenant: str = typer.Argument(..., help="the tenant's name"),
    db: str | None = typer.Option(None, "--db", help=DB_HELP),
    yes: bool = typer.Option(False, "--yes", help="do not ask for confirmation"),
) -> None:
    """Delete TENANT with all its API keys and participants' data (running workers end its streams and refuse its
    keys within their heartbeat, 10 s)."""
    from physiopose.service.db import Storage
    from physiopose.service.migrate import upgrade

    if not yes and not typer.confirm(f"delete tenant {tenant!r} and all its keys and participants?"):
        raise typer.Exit(1)
    url = _db(db)
    upgrade(url)
    storage = Storage(url)
    try:
        counts = storage.tenants.delete(tenant)
    finally:
        storage.close()
    if counts is None:
        typer.echo(f"error: no tenant {tenant!r}", err=True)
        raise typer.Exit(1)
    typer.echo(f"deleted tenant {tenant}: {counts['keys']} keys, {counts['participants']} participants")


db_app = typer.Typer(
    help="The service's database schema (Alembic migrations bundled with physiopose).", no_args_is_help=True
)


@db_app.command("upgrade")
def db_upgrade(
    db: str | None = typer.Option(None, "--db", help=DB_HELP),
    revision: str = typer.Option("head", "--revision", help="schema revision to migrate to"),
) -> None:
    """Create or upgrade the schema (run it once per release, before starting the new servers; safe to repeat,
    and on PostgreSQL servers migrating at once wait for each other)."""
    from physiopose.service.migrate import current_revision, upgrade

    url = _db(db)
    before = current_revision(url)
    upgrade(url, revision)
    after = current_revision(url)
    typer.echo(f"schema {before or 'empty'} -> {after}" if before != after else f"schema at {after}, nothing to do")


@db_app.command("current")
def db_current(db: str | None = typer.Option(None, "--db", help=DB_HELP)) -> None:
    """Print the database's schema revision and the newest one this physiopose knows (exit 1 if behind)."""
    from physiopose.service.migrate import current_revision, head_revision

    url = _db(db)
    rev, head = current_revision(url), head_revision()
    typer.echo(f"{rev or 'empty'} (head {head})")
    if rev != head:
        raise typer.Exit(1)


def register(app: typer.Typer) -> None:
    """Add ``serve``, ``keys``, ``tenants`` and ``db`` to the main ``physiopose`` command."""
    app.command("serve")(serve)
    app.add_typer(keys_app, name="keys")
    app.add_typer(tenants_app, name="tenants")
    app.add_typer(db_app, name="db")
