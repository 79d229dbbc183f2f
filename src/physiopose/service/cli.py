"""``physiopose serve`` and ``physiopose keys create|list|revoke`` (added to the main CLI by :func:`register`).

Nothing heavy is imported at module level: the main CLI imports this module for every command.
"""

from __future__ import annotations

import os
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
) -> None:
    """Run the refinement service (WebSocket /v1/stream, REST /v1/refine, /v1/participants, /healthz, /metrics)."""
    import uvicorn

    from physiopose.service.hardening import HeaderTimeoutProtocol
    from physiopose.service.migrate import upgrade
    from physiopose.service.settings import ServiceSettings

    url = _db(db)
    n_workers = workers if workers > 0 else (os.cpu_count() or 1)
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
    }
    typer.echo(
        f"physiopose service on http://{host}:{port} ({n_workers} worker{'s' if n_workers > 1 else ''}, "
        f"database {_redact(url)})",
        err=True,
    )
    if n_workers > 1:
        if not os.environ.get("PROMETHEUS_MULTIPROC_DIR"):
            os.environ["PROMETHEUS_MULTIPROC_DIR"] = tempfile.mkdtemp(prefix="physiopose-metrics-")
        os.environ["PHYSIOPOSE_MIGRATE"] = "0"
        uvicorn.run(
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
            **hardening,
        )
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
        for k in storage.list_keys(tenant):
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
        if not storage.revoke_key(key_id):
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
        for t in storage.list_tenants():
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
        counts = storage.delete_tenant(tenant)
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
