import numpy as np
import pytest

from physiopose.engine.cost import CostWeights, cost_grad, cost_reference, visibility_weight
from physiopose.engine.pipeline import fixed_bone_sum_joints


def _grad(x, problem):
    g = np.empty_like(x)
    f = cost_grad(x, g, problem)
    return f, g


def test_compiled_cost_equals_the_plain_reference(frame_problem):
    problem, x0 = frame_problem
    x = x0 + np.random.default_rng(0).normal(0, 0.03, x0.shape)
    f, _ = _grad(x, problem)
    assert f == pytest.approx(cost_reference(x, problem), rel=1e-12)


def _with_weights(problem, **named):
    """The problem with some of its CostWeights changed by name."""
    return problem._replace(weights=problem.weights._replace(**named))


def _only(**named) -> CostWeights:
    """CostWeights all zero but the named ones."""
    return CostWeights(**{k: named.get(k, 0.0) for k in CostWeights._fields})


@pytest.mark.parametrize(
    "named",
    [
        {},
        {"lambda1": 0.3},  # relative inter-limb angles on
        {"w_trust": 5.0, "trust_margin": 0.05},  # trust region, most pairs beyond δ
        {"w_trust": 5.0, "trust_margin": 0.0, "lambda1": 0.1},
        {"w_rate": 5.0, "rate_margin": 0.02},  # rate band (the problem's rate targets are set below)
        {"w_prior": 3.0},  # posture prior J_P (its directions are turned away from x0's limbs below)
        {"w_prior": 0.0},  # … and without it
    ],
    ids=["default", "relative-angles", "angle-trust", "angle-trust-zero-margin", "angle-rate", "prior", "no-prior"],
)
@pytest.mark.parametrize("gain", [1.0, 2.5], ids=["gain1", "gain2.5"])
def test_analytic_gradient_matches_finite_differences(frame_problem, named, gain):
    problem, x0 = frame_problem
    problem = _with_weights(problem, **named)._replace(
        bone_gain=problem.bone_gain * gain, torso_gain=problem.torso_gain * gain
    )
    if "w_angle_rate" in named:  # targets away from x0's angles, one of them missing (NaN: skipped)
        from physiopose.engine.cost import ANGLE_LIMB_PAIRS

        targets = problem.world_angles[ANGLE_LIMB_PAIRS[:, 0], ANGLE_LIMB_PAIRS[:, 1]] + 0.3
        targets[3] = np.nan
        problem = problem._replace(rate_targets=targets)
    if named.get("w_prior"):  # prior directions 0.3 rad off the world's, unequal weights
        rng = np.random.default_rng(5)
        dirs = problem.world_dirs + rng.normal(0, 0.3, problem.world_dirs.shape)
        dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
        problem = problem._replace(prior_dirs=dirs, prior_w=rng.uniform(0.1, 1.0, len(dirs)))
    x = x0 + np.random.default_rng(1).normal(0, 0.05, x0.shape)
    f, g = _grad(x, problem)
    assert f == pytest.approx(cost_reference(x, problem), rel=1e-12)
    h = 1e-6
    fd = np.array(
        [(cost_reference(x + h * e, problem) - cost_reference(x - h * e, problem)) / (2 * h) for e in np.eye(x.size)]
    )
    assert np.allclose(g, fd, rtol=1e-5, atol=1e-6 * np.abs(g).max())


def test_cost_without_gauge_is_invariant_to_scale_about_the_camera(frame_problem):
    problem, x0 = frame_problem
    p = _with_weights(problem, w_gauge=0.0)
    f1, g1 = _grad(x0, p)
    f2, _ = _grad(1.7 * x0, p)
    assert f2 == pytest.approx(f1, rel=1e-9)
    # so the gradient is orthogonal to the scale direction
    assert abs(np.dot(g1, x0)) < 1e-8 * np.linalg.norm(g1) * np.linalg.norm(x0)


def test_gauge_penalises_only_the_summed_fixed_bones(frame_problem):
    problem, x0 = frame_problem
    x = x0 * problem.s_target / fixed_bone_sum_joints(x0.reshape(12, 3))  # S = S_target exactly
    f_free, _ = _grad(x, _with_weights(problem, w_gauge=0.0))
    f_at, _ = _grad(x, problem)
    assert f_at == pytest.approx(f_free, rel=1e-12)
    f_off, _ = _grad(1.1 * x, problem)
    assert f_off - f_free == pytest.approx(problem.weights.w_gauge * 0.1**2, rel=1e-9)


def test_angle_trust_region_is_zero_within_the_margin_and_quadratic_beyond(frame_problem):
    """J_H = Σ ω_i ω_j max(0, |Δα| − δ)²: nothing within δ; beyond, exactly w_H·(|Δα| − δ)² for the one pair."""
    from physiopose.engine.cost import ANGLE_LIMB_PAIRS, limb_vectors, pairwise_angles
    from physiopose.engine.skeleton import points_from_joints

    problem, x0 = frame_problem
    alpha = pairwise_angles(limb_vectors(points_from_joints(x0.reshape(12, 3))))
    i, j = ANGLE_LIMB_PAIRS[0]  # left upper arm – left forearm (left elbow flexion)
    world_angles = alpha.copy()  # the world agrees with x0 on every pair ...
    world_angles[i, j] = world_angles[j, i] = alpha[i, j] + 0.5  # ... but the left elbow, 0.5 rad more
    p = problem._replace(world_angles=world_angles, limb_w=np.ones_like(problem.limb_w))
    base = cost_reference(x0, _with_weights(p, w_trust=0.0, lambda1=0.0))
    within = cost_reference(x0, _with_weights(p, w_trust=7.0, trust_margin=0.6, lambda1=0.0))
    beyond = cost_reference(x0, _with_weights(p, w_trust=7.0, trust_margin=0.2, lambda1=0.0))
    assert within == pytest.approx(base, rel=1e-12)
    assert beyond - base == pytest.approx(7.0 * 0.3**2, rel=1e-9)


@pytest.mark.parametrize("theta", [1e-3, 1e-2])
def test_line_of_sight_term_is_quadratic_not_quartic_at_lambda_half(frame_problem, theta):
    """J_S with λ3·f(v) = 1/2 and one joint θ off its line of sight (same distance): (1/K)·((1 − ½cos θ)² − ¼),
    i.e. ≈ θ²/48 for K = 12 joints, a real quadratic minimum (at λ3·f = 1 it would be (1 − cos θ)²/12, quartic)."""
    problem, x0 = frame_problem
    weights = _only(w_sight=1.0)
    joints = x0.reshape(12, 3)
    dist = np.linalg.norm(joints, axis=1)
    rays = joints / dist[:, None]  # every joint on its line of sight: J_S = 0
    p = problem._replace(rays=rays, sight_a=np.full(12, 0.5), sight_rho=np.ones(12), weights=weights, s_target=1.0)
    assert cost_reference(joints.ravel(), p) == pytest.approx(0.0, abs=1e-15)
    # turn joint 0 by θ about an axis perpendicular to its ray
    r = rays[0]
    u = np.cross(r, [0.0, 1.0, 0.0])
    u /= np.linalg.norm(u)
    moved = joints.copy()
    moved[0] = dist[0] * (np.cos(theta) * r + np.sin(theta) * u)
    expected = ((1 - 0.5 * np.cos(theta)) ** 2 - 0.25) / 12
    f, g = _grad(moved.ravel(), p)
    assert f == pytest.approx(expected, rel=1e-9)
    assert cost_reference(moved.ravel(), p) == pytest.approx(expected, rel=1e-9)
    assert f == pytest.approx(theta**2 / 48, rel=theta)  # quadratic in θ
    assert np.abs(g[3:]).max() < 1e-12 * np.abs(g[:3]).max()  # only the moved joint's term changed


def test_visibility_weight_is_the_papers_f():
    assert visibility_weight(1.0, 3.0) == pytest.approx(1.0)
    assert visibility_weight(0.0, 3.0) == pytest.approx(0.5 + 0.5 * np.exp(-3.0))


def test_prior_term_by_hand(frame_problem):
    """J_P alone at a solution whose limbs all point along the prior's directions is 0; turning one limb's prior
    direction by θ gives w_P·c·[(1 − λ2 cos θ)² − (1 − λ2)²]."""
    from physiopose.engine import cost
    from physiopose.engine.skeleton import points_from_joints

    problem, x0 = frame_problem
    k = cost.limb_vectors(points_from_joints(x0.reshape(12, 3)))
    dirs = k / np.linalg.norm(k, axis=1, keepdims=True)
    w = _only(w_prior=2.0, lambda2=0.5)
    c = np.zeros(len(dirs))
    c[3] = 0.7
    p = problem._replace(weights=w, s_target=1.0, prior_dirs=dirs, prior_w=c)
    assert _grad(x0, p)[0] == pytest.approx(0.0, abs=1e-12)
    theta = 0.4
    axis = np.cross(dirs[3], [0.0, 0.0, 1.0])
    axis /= np.linalg.norm(axis)
    turned = dirs.copy()
    turned[3] = np.cos(theta) * dirs[3] + np.sin(theta) * np.cross(axis, dirs[3])
    expected = 2.0 * 0.7 * ((1 - 0.5 * np.cos(theta)) ** 2 - 0.25)
    assert _grad(x0, p._replace(prior_dirs=turned))[0] == pytest.approx(expected, rel=1e-9)
