"""Fixtures for the service tests: real servers (uvicorn subprocesses), real SQLite files and a real PostgreSQL
cluster, synthetic people.

``db_url`` is parametrised over both databases: a test that takes it runs once on a SQLite file and once on its
own database in the session's throw-away PostgreSQL cluster (:mod:`pg_cluster`).
"""

from __future__ import annotations

import os

import pytest

pytest.importorskip("fastapi")
pytest.importorskip("websockets")
pytest.importorskip("httpx")

from pg_cluster import ENV_REQUIRE, PostgresCluster, find_bin_dir  # noqa: E402
from service_helpers import ServerProcess, make_key  # noqa: E402

from physiopose.synthetic import synthetic_recording  # noqa: E402


@pytest.fixture(scope="session")
def svc_recording():
    """Five seconds of a synthetic person with a gap of four frames without a person."""
    rec = synthetic_recording(n_frames=150, fps=30.0, seed=11)
    rec.normalized[70:74] = float("nan")
    rec.world[70:74] = float("nan")
    rec.visibility[70:74] = float("nan")
    return rec


@pytest.fixture(scope="module")
def shared_server(tmp_path_factory):
    """One server subprocess for the tests that do not restart it; two tenants' keys."""
    tmp = tmp_path_factory.mktemp("svc")
    yield from serve_shared(f"sqlite:///{tmp / 'service.sqlite3'}", tmp)


def serve_shared(db_url: str, tmp):
    """The shared server on ``db_url`` (a generator for fixtures): three keys of two tenants."""
    keys = {"A": make_key(db_url, "tenant-a"), "B": make_key(db_url, "tenant-b"), "A2": make_key(db_url, "tenant-a")}
    srv = ServerProcess(
        db_url,
        env={
            "PHYSIOPOSE_MAX_FRAME_RATE": "5000",
            "PHYSIOPOSE_MAX_STREAMS_PER_KEY": "3",
            "PHYSIOPOSE_STORE_EVERY": "20",
            # the security tests send many bad keys on purpose (the limit has its own test)
            "PHYSIOPOSE_AUTH_FAILURES_PER_MINUTE": "1000",
        },
        log_path=tmp / "server.log",
    ).start()
    srv.keys = keys
    try:
        yield srv
    finally:
        srv.stop()


@pytest.fixture(scope="session")
def postgres():
    """The session's PostgreSQL cluster (skipped without PostgreSQL, unless $PHYSIOPOSE_REQUIRE_POSTGRES=1)."""
    bin_dir = find_bin_dir()
    reason = None
    if bin_dir is None:
        reason = (
            "PostgreSQL not found (no initdb/pg_ctl on PATH or in /usr/lib/postgresql/*/bin; "
            "apt-get install postgresql)"
        )
    else:
        try:
            import psycopg  # noqa: F401
        except ImportError:
            reason = "psycopg is not installed (pip install 'physiopose[service]')"
    if reason is not None:
        if os.environ.get(ENV_REQUIRE) == "1":
            pytest.fail(f"{reason}, and {ENV_REQUIRE}=1")
        pytest.skip(reason)
    cluster = PostgresCluster(bin_dir).start()
    try:
        yield cluster
    finally:
        cluster.stop()


def _fresh_database(request, folder):
    if request.param == "sqlite":
        yield f"sqlite:///{folder / 'service.sqlite3'}"
        return
    cluster = request.getfixturevalue("postgres")
    name = cluster.create_database()
    try:
        yield cluster.url(name)
    finally:
        cluster.drop_database(name)


@pytest.fixture(params=["sqlite", "postgresql"])
def db_url(request, tmp_path):
    """A fresh, empty database: a SQLite file, or a new database in the PostgreSQL cluster."""
    yield from _fresh_database(request, tmp_path)


@pytest.fixture(scope="module", params=["sqlite", "postgresql"])
def shared_server_each_db(request, tmp_path_factory):
    """The shared server, once on each database (for the modules whose tests are the database's business)."""
    tmp = tmp_path_factory.mktemp("svcdb")
    for url in _fresh_database(request, tmp):
        yield from serve_shared(url, tmp)
