"""Per-person memory: a participant's bone ratios survive a server restart and a SIGKILL mid-stream."""

from __future__ import annotations

import numpy as np
import pytest
from fake_clock import wait_for
from service_helpers import ServerProcess, make_key

import physiopose
from physiopose.client import Client

STORE_EVERY = 20


def local_state_after(rec, n_frames: int, start=None) -> dict:
    r = physiopose.Refiner(rec.camera, rec.fps, bone_ratios=start)
    for t in range(n_frames):
        r.step(rec.normalized[t], rec.world[t], rec.visibility[t])
    return r.bone_ratios.to_dict()


def assert_state_equal(stored: dict, expected: dict) -> None:
    assert stored["n_updates"] == expected["n_updates"]
    for part in ("ratios", "std"):
        for k, v in expected[part].items():
            assert stored[part][k] == pytest.approx(v, rel=1e-12, abs=0), (part, k)


def test_ratios_persist_across_restart(tmp_path, db_url, svc_recording):
    rec = svc_recording
    key = make_key(db_url, "clinic")
    env = {"PHYSIOPOSE_MAX_FRAME_RATE": "5000", "PHYSIOPOSE_STORE_EVERY": str(STORE_EVERY)}
    srv = ServerProcess(db_url, env=env, log_path=tmp_path / "server.log").start()
    try:
        with Client(srv.url, key) as c:
            frames = list(
                c.stream(
                    zip(rec.normalized[:60], rec.world[:60], rec.visibility[:60], strict=True),
                    fps=rec.fps,
                    camera=rec.camera,
                    participant_id="anna",
                )
            )
            assert len(frames) == 60
            rec_a = c.get_participant("anna")
        expected = local_state_after(rec, 60)
        assert rec_a["frames_total"] == 60 and rec_a["sessions"] == 1
        assert_state_equal(rec_a["bone_ratios"], expected)
    finally:
        srv.stop()
    assert srv.proc.returncode is not None

    srv = ServerProcess(db_url, env=env, log_path=tmp_path / "server.log").start()
    try:
        with Client(srv.url, key) as c:
            rec_b = c.get_participant("anna")
            assert rec_b["bone_ratios"] == rec_a["bone_ratios"] and rec_b["frames_total"] == 60
            # the next session starts from the stored state
            s = c.open_stream(rec.fps, rec.camera, participant_id="anna")
            assert s.resumed
            assert s.initial_bone_ratios.to_dict() == rec_a["bone_ratios"]
            start = physiopose.BoneRatioState.from_dict(rec_a["bone_ratios"])
            r = physiopose.Refiner(rec.camera, rec.fps, bone_ratios=start)
            for t in range(60, 90):
                fr = s.step(rec.normalized[t], rec.world[t], rec.visibility[t])
                np.testing.assert_allclose(
                    fr.world, r.step(rec.normalized[t], rec.world[t], rec.visibility[t]).world, rtol=0, atol=1e-12
                )
            ended = s.end()
            assert ended["stored"] and ended["frames"] == 30
            after = c.get_participant("anna")
            assert after["frames_total"] == 90 and after["sessions"] == 2
            assert_state_equal(after["bone_ratios"], r.bone_ratios.to_dict())
            # reset: start from the initial ratios even though a state is stored
            s = c.open_stream(rec.fps, rec.camera, participant_id="anna", reset=True, store=False)
            assert not s.resumed
            assert s.initial_bone_ratios.to_dict() == physiopose.BoneRatioState.initial().to_dict()
            s.end()
            assert c.get_participant("anna")["bone_ratios"] == after["bone_ratios"]
    finally:
        srv.stop()


def test_sigkill_mid_stream_loses_at_most_store_every_frames(tmp_path, db_url, svc_recording):
    rec = svc_recording
    key = make_key(db_url, "clinic")
    env = {"PHYSIOPOSE_MAX_FRAME_RATE": "5000", "PHYSIOPOSE_STORE_EVERY": str(STORE_EVERY)}
    srv = ServerProcess(db_url, env=env, log_path=tmp_path / "server.log").start()
    sent = 67
    try:
        c = Client(srv.url, key)
        s = c.open_stream(rec.fps, rec.camera, participant_id="bob")
        for t in range(sent):  # every frame answered, so the server has refined all of them
            s.step(rec.normalized[t], rec.world[t], rec.visibility[t])
        # the store scheduled after frame 60 has reached the database (not a fixed sleep: a slow machine waits)
        wait_for(lambda: (c.get_participant("bob") or {}).get("frames_total", 0) >= 60, what="the store of frame 60")
        srv.kill()  # SIGKILL mid-stream: no shutdown code runs, the session never ends
        assert srv.proc.returncode == -9
        s.close()
        c.close()
    finally:
        srv.kill()

    srv = ServerProcess(db_url, env=env, log_path=tmp_path / "server.log").start()
    try:
        with Client(srv.url, key) as c:
            stored = c.get_participant("bob")
            assert stored is not None
            k = stored["frames_total"]
            assert sent - k < STORE_EVERY, f"lost {sent - k} frames of learning (store every {STORE_EVERY})"
            assert k % STORE_EVERY == 0
            # exactly the state the engine had after those k frames
            assert_state_equal(stored["bone_ratios"], local_state_after(rec, k))
            # and the stream can go on from it after the restart
            s = c.open_stream(rec.fps, rec.camera, participant_id="bob")
            assert s.resumed and s.initial_bone_ratios.to_dict() == stored["bone_ratios"]
            s.end()
    finally:
        srv.stop()


def test_two_servers_streaming_one_participant_both_keep_what_they_learnt(tmp_path, db_url, svc_recording):
    """Two streams of one participant, one on each of two server processes sharing the database, storing in turn:
    neither overwrites the other; the stored state is both sessions' learning added (physiopose.service.sharing)."""
    from physiopose.service.sharing import merge_learnt

    rec = svc_recording
    key = make_key(db_url, "clinic")
    env = {"PHYSIOPOSE_MAX_FRAME_RATE": "5000", "PHYSIOPOSE_STORE_EVERY": str(STORE_EVERY)}
    initial = physiopose.BoneRatioState.initial()
    servers = [ServerProcess(db_url, env=env, log_path=tmp_path / f"server{i}.log").start() for i in range(2)]
    try:
        c1, c2 = Client(servers[0].url, key), Client(servers[1].url, key)
        c1.put_participant("anna", initial)
        s1 = c1.open_stream(rec.fps, rec.camera, participant_id="anna")
        s2 = c2.open_stream(rec.fps, rec.camera, participant_id="anna")
        assert s1.resumed and s2.resumed
        for t in range(60):  # interleaved: the two sessions' stores alternate
            s1.step(rec.normalized[t], rec.world[t], rec.visibility[t])
            s2.step(rec.normalized[60 + t], rec.world[60 + t], rec.visibility[60 + t])
        assert s1.end()["stored"] and s2.end()["stored"]
        stored = c2.get_participant("anna")
        c1.close()
        c2.close()
    finally:
        for srv in servers:
            srv.stop()
    a = physiopose.Refiner(rec.camera, rec.fps, bone_ratios=initial)
    b = physiopose.Refiner(rec.camera, rec.fps, bone_ratios=initial)
    for t in range(60):
        a.step(rec.normalized[t], rec.world[t], rec.visibility[t])
        b.step(rec.normalized[60 + t], rec.world[60 + t], rec.visibility[60 + t])
    sa, sb = a.bone_ratios, b.bone_ratios
    assert stored["frames_total"] == 120 and stored["sessions"] == 2
    got = physiopose.BoneRatioState.from_dict(stored["bone_ratios"])
    assert got.n_updates.tolist() == (sa.n_updates + sb.n_updates).tolist()  # every measurement of both
    expected = physiopose.BoneRatioState.from_dict(merge_learnt(sa.to_dict(), sb.to_dict(), initial.to_dict()))
    # storing in turns merges in steps, which matches one merge of the final states to about 0.1 % (the random
    # walk's noise is not additive); A and B alone differ from that merge by 2-3 %
    # With the posture prior the stepwise merge is 0.4-0.5 % from the one-shot merge (the ulna; CI and this machine,
    # 2026-12-22), so the check is relative: the merge lies much closer to the one-shot merge than the two
    # sessions' own estimates lie to each other (1.5-2 %).
    off = np.abs(got.ratios / expected.ratios - 1).max()
    apart = np.abs(sa.ratios / sb.ratios - 1).max()
    assert off < 0.4 * apart, (off, apart)
    both = (sa.n_updates > 0) & (sb.n_updates > 0)
    assert both.any()
    assert np.all(got.variances[both] < np.minimum(sa.variances, sb.variances)[both])  # more than either alone
