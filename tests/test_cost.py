import numpy as np
import pytest

from physiopose.pipeline import fixed_bone_sum_joints
from physiopose.cost import FrameProblem, cost_grad, cost_reference, visibility_weight


def _grad(x, problem):
    g = np.empty_like(x)
    f = cost_grad(x, g, problem)
    return f, g


def test_compiled_cost_equals_the_plain_reference(frame_problem):
    problem, x0 = frame_problem
    x = x0 + np.random.default_rng(0).normal(0, 0.03, x0.shape)
    f, _ = _grad(x, problem)
    assert f == pytest.approx(cost_reference(x, problem), rel=1e-12)


def test_analytic_gradient_matches_finite_differences(frame_problem):
    problem, x0 = frame_problem
    x = x0 + np.random.default_rng(1).normal(0, 0.05, x0.shape)
    _, g = _grad(x, problem)
    h = 1e-6
    fd = np.array([(cost_reference(x + h * e, problem) - cost_reference(x - h * e, problem)) / (2 * h)
                   for e in np.eye(x.size)])
    assert np.allclose(g, fd, rtol=1e-5, atol=1e-6 * np.abs(g).max())


def test_cost_without_gauge_is_invariant_to_scale_about_the_camera(frame_problem):
    problem, x0 = frame_problem
    weights = problem.weights.copy()
    weights[4] = 0.0  # w_G
    p = problem._replace(weights=weights)
    f1, g1 = _grad(x0, p)
    f2, _ = _grad(1.7 * x0, p)
    assert f2 == pytest.approx(f1, rel=1e-9)
    # so the gradient is orthogonal to the scale direction
    assert abs(np.dot(g1, x0)) < 1e-8 * np.linalg.norm(g1) * np.linalg.norm(x0)


def test_gauge_penalises_only_the_summed_fixed_bones(frame_problem):
    problem, x0 = frame_problem
    x = x0 * problem.weights[8] / fixed_bone_sum_joints(x0.reshape(12, 3))  # S = S_target exactly
    weights = problem.weights.copy()
    weights[4] = 0.0
    f_free, _ = _grad(x, problem._replace(weights=weights))
    f_at, _ = _grad(x, problem)
    assert f_at == pytest.approx(f_free, rel=1e-12)
    f_off, _ = _grad(1.1 * x, problem)
    assert f_off - f_free == pytest.approx(problem.weights[4] * 0.1**2, rel=1e-9)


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
