import numpy as np
import pytest

from physiopose.cost import S_TARGET, W_GAUGE, cost_grad, cost_reference, visibility_weight
from physiopose.pipeline import fixed_bone_sum_joints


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
    """The problem with some weights changed by name (FrameProblem.weights order)."""
    from physiopose import cost

    index = {
        "w_world": cost.W_WORLD,
        "w_gauge": cost.W_GAUGE,
        "lambda1": cost.LAMBDA1,
        "s_target": cost.S_TARGET,
        "w_angle_trust": cost.W_TRUST,
        "angle_trust": cost.TRUST_MARGIN,
        "w_angle_rate": cost.W_RATE,
        "angle_rate": cost.RATE_MARGIN,
    }
    w = problem.weights.copy()
    for k, v in named.items():
        w[index[k]] = v
    return problem._replace(weights=w)


@pytest.mark.parametrize(
    "named",
    [
        {},
        {"lambda1": 0.3},  # relative inter-limb angles on
        {"w_angle_trust": 5.0, "angle_trust": 0.05},  # trust region, most pairs beyond δ
        {"w_angle_trust": 5.0, "angle_trust": 0.0, "lambda1": 0.1},
        {"w_angle_rate": 5.0, "angle_rate": 0.02},  # rate band (the problem's rate targets are set below)
    ],
    ids=["default", "relative-angles", "angle-trust", "angle-trust-zero-margin", "angle-rate"],
)
@pytest.mark.parametrize("gain", [1.0, 2.5], ids=["gain1", "gain2.5"])
def test_analytic_gradient_matches_finite_differences(frame_problem, named, gain):
    problem, x0 = frame_problem
    problem = _with_weights(problem, **named)._replace(
        bone_gain=problem.bone_gain * gain, torso_gain=problem.torso_gain * gain
    )
    if "w_angle_rate" in named:  # targets away from x0's angles, one of them missing (NaN: skipped)
        from physiopose.cost import ANGLE_LIMB_PAIRS

        targets = problem.world_angles[ANGLE_LIMB_PAIRS[:, 0], ANGLE_LIMB_PAIRS[:, 1]] + 0.3
        targets[3] = np.nan
        problem = problem._replace(rate_targets=targets)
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
    weights = problem.weights.copy()
    weights[W_GAUGE] = 0.0
    p = problem._replace(weights=weights)
    f1, g1 = _grad(x0, p)
    f2, _ = _grad(1.7 * x0, p)
    assert f2 == pytest.approx(f1, rel=1e-9)
    # so the gradient is orthogonal to the scale direction
    assert abs(np.dot(g1, x0)) < 1e-8 * np.linalg.norm(g1) * np.linalg.norm(x0)


def test_gauge_penalises_only_the_summed_fixed_bones(frame_problem):
    problem, x0 = frame_problem
    x = x0 * problem.weights[S_TARGET] / fixed_bone_sum_joints(x0.reshape(12, 3))  # S = S_target exactly
    weights = problem.weights.copy()
    weights[W_GAUGE] = 0.0
    f_free, _ = _grad(x, problem._replace(weights=weights))
    f_at, _ = _grad(x, problem)
    assert f_at == pytest.approx(f_free, rel=1e-12)
    f_off, _ = _grad(1.1 * x, problem)
    assert f_off - f_free == pytest.approx(problem.weights[W_GAUGE] * 0.1**2, rel=1e-9)


def test_angle_trust_region_is_zero_within_the_margin_and_quadratic_beyond(frame_problem):
    """J_H = Σ ω_i ω_j max(0, |Δα| − δ)²: nothing within δ; beyond, exactly w_H·(|Δα| − δ)² for the one pair."""
    from physiopose.cost import ANGLE_LIMB_PAIRS, limb_vectors, pairwise_angles
    from physiopose.skeleton import points_from_joints

    problem, x0 = frame_problem
    alpha = pairwise_angles(limb_vectors(points_from_joints(x0.reshape(12, 3))))
    i, j = ANGLE_LIMB_PAIRS[0]  # left upper arm – left forearm (left elbow flexion)
    world_angles = alpha.copy()  # the world agrees with x0 on every pair ...
    world_angles[i, j] = world_angles[j, i] = alpha[i, j] + 0.5  # ... but the left elbow, 0.5 rad more
    p = problem._replace(world_angles=world_angles, limb_w=np.ones_like(problem.limb_w))
    base = cost_reference(x0, _with_weights(p, w_angle_trust=0.0, lambda1=0.0))
    within = cost_reference(x0, _with_weights(p, w_angle_trust=7.0, angle_trust=0.6, lambda1=0.0))
    beyond = cost_reference(x0, _with_weights(p, w_angle_trust=7.0, angle_trust=0.2, lambda1=0.0))
    assert within == pytest.approx(base, rel=1e-12)
    assert beyond - base == pytest.approx(7.0 * 0.3**2, rel=1e-9)


def test_line_of_sight_term_is_quadratic_not_quartic_at_lambda_half():
    """(1 − λ cos θ)² ≈ (1−λ)² + λ(1−λ)θ²: λ = 1/2 keeps a real quadratic minimum at θ = 0."""
    theta = 1e-3
    lam = 0.5
    excess = (1 - lam * np.cos(theta)) ** 2 - (1 - lam) ** 2
    assert excess == pytest.approx(lam * (1 - lam) * theta**2, rel=1e-3)
    quartic = (1 - np.cos(theta)) ** 2
    assert quartic < 1e-5 * excess


def test_visibility_weight_is_the_papers_f():
    assert visibility_weight(1.0, 3.0) == pytest.approx(1.0)
    assert visibility_weight(0.0, 3.0) == pytest.approx(0.5 + 0.5 * np.exp(-3.0))
