"""Health, metrics, OpenAPI and the keys command (the migrations: test_db.py)."""

from __future__ import annotations

import re
import subprocess
import sys

import httpx

from physiopose.client import Client


def test_healthz_and_metrics(shared_server, svc_recording):
    rec = svc_recording
    h = httpx.get(shared_server.url + "/healthz").json()
    assert h["status"] == "ok" and h["database"] == "ok" and h["schema_revision"] == "0003"
    with Client(shared_server.url, shared_server.keys["A"]) as c:
        s = c.open_stream(rec.fps, rec.camera)
        for t in range(5):
            s.step(rec.normalized[t], rec.world[t], rec.visibility[t])
        text = httpx.get(shared_server.url + "/metrics").text
        s.end()
    assert re.search(r"^physiopose_open_streams(\{[^}]*\})? [1-9]", text, re.M), text[:2000]
    # the counter Prometheus's rate() turns into frames per second (the server publishes no rate of its own)
    frames = re.search(r'^physiopose_frames_total\{detected="true"\} ([0-9.e+]+)$', text, re.M)
    assert frames is not None and float(frames.group(1)) >= 5, text[:2000]
    assert "physiopose_frames_per_second" not in text
    assert re.search(r'^physiopose_frame_latency_seconds_bucket\{le="0.05"\} \d+', text, re.M)
    assert "physiopose_frame_latency_seconds_count" in text


def test_openapi_documents_the_api_and_has_no_image_endpoint(shared_server):
    spec = httpx.get(shared_server.url + "/openapi.json").json()
    paths = spec["paths"]
    for p in (
        "/v1/refine",
        "/v1/participants/{participant_id}",
        "/v1/participants",
        "/healthz",
        "/metrics",
        "/v1/stream/schema",
    ):
        assert p in paths, p
    assert set(paths["/v1/participants/{participant_id}"]) == {"get", "put", "delete"}
    schemas = spec["components"]["schemas"]
    for name in ("RefineResponse", "RefineOptions", "ParticipantOut", "BoneRatios", "CameraSpec"):
        assert name in schemas, name
    assert spec["components"]["securitySchemes"]
    body_types = set(paths["/v1/refine"]["post"]["requestBody"]["content"])
    assert not any(t.startswith(("image/", "video/")) for t in body_types)
    ws = httpx.get(shared_server.url + "/v1/stream/schema").json()
    assert set(ws["client_to_server"]) == {"StartMessage", "FrameMessage", "EndMessage"}
    assert "1009" in ws["close_codes"]


def test_keys_create_command_prints_a_working_key(shared_server):
    out = subprocess.run(
        [
            sys.executable,
            "-m",
            "physiopose.service",
            "keys",
            "create",
            "--tenant",
            "cli-tenant",
            "--db",
            shared_server.db_url,
        ],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    )
    key = out.stdout.strip()
    assert re.fullmatch(r"ppk_[0-9a-f]{12}_[A-Za-z0-9_-]{43}", key), out.stdout
    with Client(shared_server.url, key) as c:
        assert c.list_participants() == []
    listed = subprocess.run(
        [sys.executable, "-m", "physiopose.service", "keys", "list", "--db", shared_server.db_url],
        capture_output=True,
        text=True,
        timeout=60,
        check=True,
    ).stdout
    _, key_id, secret = key.split("_", 2)  # the secret is base64url: it may hold "_" itself
    assert key_id in listed and secret not in listed
