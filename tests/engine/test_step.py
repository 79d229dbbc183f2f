"""physiopose.engine.step's named state: the structures the compiled step reads by name."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.engine.bones import BoneRatioEstimator
from physiopose.engine.camera import Camera
from physiopose.engine.config import DEFAULT_CONFIG
from physiopose.engine.step import (
    FIXED_SUM_PER_HEIGHT,
    STREAM_SCALARS,
    StepOptions,
    StepState,
    StreamScalars,
    frame_missing,
    step_options,
)


def test_the_scalars_protocol_names_the_records_fields_in_order():
    assert tuple(StreamScalars.__annotations__) == STREAM_SCALARS.names


def test_step_options_have_one_type_per_field_whatever_the_inputs():
    """An int or a float camera size, a height or none: the same field types (one compiled specialisation)."""
    a = step_options(DEFAULT_CONFIG, 30, Camera.from_fov(1920, 1080), None)
    cam = Camera.from_fov(1920, 1080)
    b = step_options(DEFAULT_CONFIG.with_(prior_torso="spine"), 60.0, cam, 1.8)
    assert [type(v) for v in a] == [type(v) for v in b]
    assert {type(getattr(a, f)) for f in ("swap_check", "faces_hip_ray", "inclination_only")} == {bool}
    assert type(a.history) is int and type(a.width) is float and type(a.max_relabel_frames) is float


def test_step_options_carry_the_configuration_by_name():
    cam = Camera.from_fov(1280, 720)
    o = step_options(DEFAULT_CONFIG.with_(prior_torso="spine"), 60.0, cam, 1.8)
    assert o.max_relabel_frames == pytest.approx(DEFAULT_CONFIG.max_relabel_s * 60.0)
    assert o.max_inclination == pytest.approx(np.radians(DEFAULT_CONFIG.max_inclination_deg))
    assert o.s_height == pytest.approx(FIXED_SUM_PER_HEIGHT * 1.8)
    assert step_options(DEFAULT_CONFIG, 60.0, cam, None).s_height == 0.0
    assert (o.fx, o.cx, o.width, o.height) == (cam.fx, cam.cx, 1280.0, 720.0)
    assert o.prior_torso == 1 and step_options(DEFAULT_CONFIG, 60.0, cam, None).prior_torso == 2
    assert set(StepOptions._fields) >= {"history", "gtol", "ftol", "prior_sigma"}


def test_a_new_stream_starts_its_world_scale_from_the_prior():
    state = StepState.new(DEFAULT_CONFIG, 30.0, BoneRatioEstimator())
    sc = state.scalars
    assert sc["world_sum"][0] == DEFAULT_CONFIG.world_scale_prior * DEFAULT_CONFIG.world_scale_prior_weight
    assert sc["world_w"][0] == DEFAULT_CONFIG.world_scale_prior_weight
    assert sc["has_prev"][0] == 0.0 and state.prior_buf.shape == (1, 12, 2)


def test_a_missing_frame_resets_the_streams_named_scalars_but_not_the_scale():
    state = StepState.new(DEFAULT_CONFIG, 30.0, BoneRatioEstimator(), prior_len=4)
    sc = state.scalars
    for name in STREAM_SCALARS.names:
        sc[name] = 3.0
    frame_missing(sc)
    reset = {"has_prev", "filter_started", "run_upper", "run_lower", "prior_count"}
    assert {n for n in STREAM_SCALARS.names if sc[n][0] == 0.0} == reset
    assert all(sc[n][0] == 3.0 for n in set(STREAM_SCALARS.names) - reset)  # the world scale, pairs, ring head kept


def test_rate_targets_are_angles_between_limbs(short_recording):
    """J_R's targets α' + Δ^W α are clipped to [0, π]: on the synthetic person's 10th frame the left knee's would be
    −11° (the world landmarks straighten it by more than it was bent), which pinned the knee straight at the angle's
    non-differentiable point and kept the solver from converging (tests/engine/test_solver.py)."""
    import physiopose as pp

    rec = short_recording
    refiner = pp.Refiner(rec.camera, rec.fps)
    targets = []
    for t in range(30):
        problem, _ = refiner.setup(rec.normalized[t], rec.world[t], rec.visibility[t])
        targets.append(problem.rate_targets)
        refiner.step(rec.normalized[t], rec.world[t], rec.visibility[t])
    targets = np.array(targets)
    finite = targets[np.isfinite(targets)]
    assert finite.size and finite.min() >= 0.0 and finite.max() <= np.pi
    assert targets[9, 4] == 0.0  # the left knee's (ANGLE_LIMB_PAIRS order: elbows, shoulders, knees, hips)
