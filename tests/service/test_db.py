"""Storage on both databases (SQLite file, real PostgreSQL): migrations, and several processes' engines writing the
same rows at once without lost updates (two ``Storage`` objects = two connection pools, as two servers have)."""

from __future__ import annotations

import os
import threading

import pytest

from physiopose.engine.bones import BoneRatioState
from physiopose.engine.skeleton import BONE_TYPES
from physiopose.service.db import Principal, Storage
from physiopose.service.migrate import current_revision, head_revision, upgrade


@pytest.fixture
def two_storages(db_url):
    upgrade(db_url)
    stores = [Storage(db_url), Storage(db_url)]
    yield stores
    for s in stores:
        s.close()


def test_migrations_run_on_both_databases_and_match_the_orm_models(db_url):
    from alembic.autogenerate import compare_metadata
    from alembic.migration import MigrationContext

    from physiopose.service.db import Base, make_engine

    upgrade(db_url)
    upgrade(db_url)  # idempotent
    assert current_revision(db_url) == head_revision() == "0003"
    engine = make_engine(db_url)
    with engine.connect() as conn:
        diff = compare_metadata(MigrationContext.configure(conn), Base.metadata)
    engine.dispose()
    assert diff == []


def test_migrations_from_an_older_schema_keep_the_rows(db_url):
    upgrade(db_url, "0002")
    s = Storage(db_url)
    try:
        tenant = s.get_or_create_tenant("t")
        # a row written by the 0.2.0 code, before the version column existed
        from sqlalchemy import text

        with s.engine.begin() as conn:
            conn.execute(
                text(
                    "INSERT INTO participants (tenant_id, participant_id, state, frames_total, sessions, created_at, "
                    "updated_at) VALUES (:t, 'old', :st, 7, 1, '2026-01-01 00:00:00', '2026-01-01 00:00:00')"
                ),
                {"t": tenant, "st": '{"ratios": {}, "std": {}}'},
            )
    finally:
        s.close()
    upgrade(db_url)
    s = Storage(db_url)
    try:
        rec = s.get_participant(tenant, "old")
        assert rec is not None and rec.version == 1 and rec.frames_total == 7 and rec.sessions == 1
    finally:
        s.close()


def _learn(state: dict, bone: str, step: int) -> dict:
    """The next state of a session: one more measurement of ``bone``."""
    out = BoneRatioState.from_dict(state)
    k = BONE_TYPES.index(bone)
    out.variances[k] *= 0.9
    out.ratios[k] *= 1.0 + 1e-4 * (step % 3 - 1)
    out.n_updates[k] += 1
    return out.to_dict()


def test_concurrent_sessions_on_two_engines_lose_no_update(two_storages):
    """8 sessions of one participant (4 per engine) store 15 times each, all at once: every session, frame and
    measurement is counted, whatever the interleaving (compare-and-set on the row's version)."""
    tenant = two_storages[0].get_or_create_tenant("clinic")
    two_storages[0].put_participant(tenant, "p", BoneRatioState.initial().to_dict(), frames_total=100)
    n_sessions, n_stores, frames_per_store = 8, 15, 30
    barrier = threading.Barrier(n_sessions)
    errors: list[BaseException] = []

    def session(i: int) -> None:
        try:
            storage = two_storages[i % 2]
            barrier.wait()
            rec = storage.get_participant(tenant, "p")
            assert rec is not None
            state, frames = rec.state, rec.frames_total
            since = storage.store_learnt(tenant, "p", state, frames, rec.snapshot(), new_session=True)
            for step in range(n_stores):
                state = _learn(state, BONE_TYPES[i % len(BONE_TYPES)], step)
                frames += frames_per_store
                since = storage.store_learnt(tenant, "p", state, frames, since)
        except BaseException as exc:  # noqa: BLE001 - reported below
            errors.append(exc)

    threads = [threading.Thread(target=session, args=(i,)) for i in range(n_sessions)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(120)
    assert not errors, errors
    rec = two_storages[1].get_participant(tenant, "p")
    assert rec is not None
    assert rec.sessions == n_sessions
    assert rec.frames_total == 100 + n_sessions * n_stores * frames_per_store
    assert rec.version == 1 + n_sessions * (1 + n_stores)  # every write counted once
    expected_n = {
        t: n_stores * sum(1 for i in range(n_sessions) if BONE_TYPES[i % len(BONE_TYPES)] == t) for t in BONE_TYPES
    }
    assert rec.state["n_updates"] == expected_n
    # each session's bone is more certain than the initial state: its learning was kept
    initial = BoneRatioState.initial()
    stored = BoneRatioState.from_dict(rec.state)
    assert all(stored.variances[k] < initial.variances[k] for k in range(len(BONE_TYPES)))


def test_one_session_alone_stores_its_state_exactly(two_storages):
    storage = two_storages[0]
    tenant = storage.get_or_create_tenant("clinic")
    state = BoneRatioState.initial().to_dict()
    since = storage.store_learnt(tenant, "solo", state, 0, None, new_session=True)
    for step in range(5):
        state = _learn(state, "spine", step)
        since = storage.store_learnt(tenant, "solo", state, 30 * (step + 1), since)
    rec = storage.get_participant(tenant, "solo")
    assert rec is not None and rec.state == state and rec.frames_total == 150 and rec.sessions == 1
    # a PUT in between replaces the state; the session then adds only what it learns after it
    put = BoneRatioState.initial()
    put.ratios[BONE_TYPES.index("spine")] *= 1.05
    storage.put_participant(tenant, "solo", put.to_dict())
    storage.store_learnt(tenant, "solo", state, 180, since)  # nothing learnt since its last store
    rec = storage.get_participant(tenant, "solo")
    assert rec is not None and rec.state == put.to_dict() and rec.frames_total == 180


def test_the_per_key_stream_limit_holds_for_streams_opening_at_once_on_two_engines(two_storages):
    from physiopose.service.auth import create_api_key, parse_key

    key = create_api_key(two_storages[0], "t")
    parsed = parse_key(key)
    assert parsed is not None
    found = two_storages[0].find_key(parsed[0])
    assert found is not None
    principal: Principal = found[1]
    n, limit = 10, 3
    barrier = threading.Barrier(n)
    results: list[int | None] = []
    lock = threading.Lock()

    def open_one(i: int) -> None:
        barrier.wait()
        got = two_storages[i % 2].open_stream(f"s{i}", principal, None, os.getpid(), limit, 45.0)
        with lock:
            results.append(got)

    threads = [threading.Thread(target=open_one, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(60)
    assert len(results) == n
    assert sorted(r for r in results if r is not None) == [1, 2, 3]
    assert results.count(None) == n - limit


def test_the_db_commands_migrate_and_report_the_schema(db_url):
    import subprocess
    import sys

    def run(*args: str) -> subprocess.CompletedProcess:
        return subprocess.run(
            [sys.executable, "-m", "physiopose.service", "db", *args, "--db", db_url],
            capture_output=True,
            text=True,
            timeout=120,
        )

    upgrade(db_url, "0001")
    behind = run("current")
    assert behind.returncode == 1 and behind.stdout.strip() == f"0001 (head {head_revision()})"
    out = run("upgrade")
    assert out.returncode == 0 and out.stdout.strip() == f"schema 0001 -> {head_revision()}", out.stderr
    again = run("current")  # (a repeated upgrade is test_migrations_run_on_both_databases_and_match_the_orm_models')
    assert again.returncode == 0 and again.stdout.strip() == f"{head_revision()} (head {head_revision()})"
