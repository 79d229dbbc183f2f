"""Authentication and tenant isolation."""

from __future__ import annotations

import httpx
import pytest
from websockets.exceptions import ConnectionClosed
from websockets.sync.client import connect

import physiopose
from physiopose.client import Client, ServiceError
from physiopose.service.auth import parse_key
from physiopose.service.db import make_engine


@pytest.fixture(scope="module")
def shared_server(shared_server_each_db):
    """Authentication and tenant isolation are the database's business: these tests run on SQLite and PostgreSQL."""
    return shared_server_each_db


def ws_url(srv) -> str:
    return srv.url.replace("http://", "ws://") + "/v1/stream"


def closed_with(ws) -> tuple[int, str, list]:
    """Read until the server closes; returns (close code, reason, messages received)."""
    import json

    messages = []
    try:
        while True:
            messages.append(json.loads(ws.recv(timeout=10)))
    except ConnectionClosed as exc:
        return exc.rcvd.code, exc.rcvd.reason, messages


@pytest.mark.parametrize(
    "headers,query",
    [
        ({}, ""),
        ({"Authorization": "Bearer nonsense"}, ""),
        ({"Authorization": "Bearer ppk_000000000000_" + "x" * 43}, ""),
        ({}, "?api_key=ppk_123456789abc_" + "y" * 43),
    ],
)
def test_stream_requires_a_valid_key(shared_server, headers, query):
    with connect(ws_url(shared_server) + query, additional_headers=headers) as ws:
        try:
            ws.send('{"type": "start", "fps": 30}')
        except ConnectionClosed:  # the server may have closed already
            pass
        code, reason, messages = closed_with(ws)
    assert code == 1008
    assert "unauthorized" in reason
    assert messages and messages[0]["type"] == "error" and messages[0]["code"] == "unauthorized"
    assert messages[0]["fatal"] is True


def test_rest_requires_a_valid_key(shared_server):
    key_a = shared_server.keys["A"]
    wrong_secret = key_a[: key_a.rindex("_") + 1] + "A" * 43  # the real key id with a guessed secret
    for headers in (
        {},
        {"Authorization": "Bearer nope"},
        {"X-API-Key": wrong_secret},
        {"Authorization": f"Basic {key_a}"},
    ):
        for method, path in (
            ("GET", "/v1/participants"),
            ("GET", "/v1/participants/p1"),
            ("PUT", "/v1/participants/p1"),
            ("DELETE", "/v1/participants/p1"),
            ("POST", "/v1/refine"),
        ):
            r = httpx.request(method, shared_server.url + path, headers=headers, json={})
            assert r.status_code == 401, (method, path, headers, r.status_code)
    # the key works as a bearer token, in X-API-Key and as ?api_key for the stream
    assert httpx.get(shared_server.url + "/v1/participants", headers={"X-API-Key": key_a}).status_code == 200
    with connect(ws_url(shared_server) + "?api_key=" + key_a) as ws:
        ws.send('{"type": "start", "fps": 30}')
        import json

        assert json.loads(ws.recv(timeout=10))["type"] == "started"
    # health and metrics need no key (they hold no tenant data)
    assert httpx.get(shared_server.url + "/healthz").status_code == 200


def test_keys_are_hashed_at_rest(shared_server):
    from sqlalchemy import MetaData, select

    engine = make_engine(shared_server.db_url)
    try:
        meta = MetaData()
        meta.reflect(engine)
        with engine.connect() as conn:
            rows = conn.execute(select(meta.tables["api_keys"].c.key_id, meta.tables["api_keys"].c.hash)).all()
            # every value of every row of every table
            dump = "\n".join(repr(tuple(r)) for t in meta.sorted_tables for r in conn.execute(select(t)).all())
    finally:
        engine.dispose()
    assert len(rows) >= 3
    for key in shared_server.keys.values():
        parsed = parse_key(key)  # the secret itself may contain "_": split with the key format, not on "_"
        assert parsed is not None
        key_id, secret = parsed
        assert len(secret) >= 40 and key_id in dump  # the id is stored (to find the row), the secret is not
        assert secret not in dump and key not in dump
    assert all(h.startswith("hmac-sha256$") for _, h in rows)


def test_tenant_b_cannot_read_or_overwrite_tenant_a(shared_server, svc_recording):
    rec = svc_recording
    a = Client(shared_server.url, shared_server.keys["A"])
    a2 = Client(shared_server.url, shared_server.keys["A2"])  # another key of tenant A
    b = Client(shared_server.url, shared_server.keys["B"])
    try:
        state_a = physiopose.refine_sequence(
            rec.normalized[:30], rec.world[:30], rec.visibility[:30], rec.fps, rec.camera
        ).bone_ratios
        put = a.put_participant("patient-7", state_a)
        assert put["participant_id"] == "patient-7"
        assert a2.get_participant("patient-7")["bone_ratios"] == state_a.to_dict()  # same tenant, other key
        # B guesses the id: not found, not listed
        assert b.get_participant("patient-7") is None
        assert "patient-7" not in b.list_participants()
        assert b.delete_participant("patient-7") is False
        # B's PUT with the same id creates B's own participant; A's is untouched
        b.put_participant("patient-7", physiopose.BoneRatioState.initial())
        assert a.get_participant("patient-7")["bone_ratios"] == state_a.to_dict()
        assert b.get_participant("patient-7")["bone_ratios"] == physiopose.BoneRatioState.initial().to_dict()
        # B streaming as "patient-7" neither starts from nor overwrites A's state
        s = b.open_stream(rec.fps, rec.camera, participant_id="patient-7", reset=True)
        assert not s.resumed
        for t in range(25):
            s.step(rec.normalized[t], rec.world[t], rec.visibility[t])
        s.end()
        assert a.get_participant("patient-7")["bone_ratios"] == state_a.to_dict()
        assert b.get_participant("patient-7")["frames_total"] == 25
        # B's refine with A's participant id uses and stores B's state only
        b.refine_sequence(
            rec.normalized[:20], rec.world[:20], rec.visibility[:20], rec.fps, rec.camera, participant_id="patient-7"
        )
        assert a.get_participant("patient-7")["bone_ratios"] == state_a.to_dict()
        # B deletes its own; A's remains
        assert b.delete_participant("patient-7") is True
        assert b.get_participant("patient-7") is None
        assert a.get_participant("patient-7") is not None
        assert "patient-7" in a.list_participants()
        with pytest.raises(ValueError):  # checked by the client already
            a.put_participant("patient-7", {"ratios": {"ulna": 0.1}, "std": {}})
        r = httpx.put(
            shared_server.url + "/v1/participants/patient-7",
            json={"bone_ratios": {"ratios": {"ulna": 0.1}, "std": {}}},
            headers={"Authorization": f"Bearer {shared_server.keys['A']}"},
        )
        assert r.status_code == 422
        assert a.get_participant("patient-7")["bone_ratios"] == state_a.to_dict()
        with pytest.raises(ServiceError) as exc:
            a.get_participant("bad id!")
        assert exc.value.status == 422
    finally:
        a.close()
        a2.close()
        b.close()
