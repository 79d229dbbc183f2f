"""The compiled L-BFGS as the engine runs it: the frame problem, starting point and preconditioner of a real frame
(``production_frame``), the configuration's defaults (``solve()``'s own defaults), against SciPy's L-BFGS-B."""

from __future__ import annotations

import numpy as np
import pytest

from physiopose.engine import pipeline
from physiopose.engine.config import DEFAULT_CONFIG
from physiopose.engine.cost import cost_grad
from physiopose.engine.skeleton import JOINTS
from physiopose.engine.solver import solve, solve_scipy
from physiopose.engine.step import fixed_bone_sum_joints, preconditioner


def _cost(x, problem):
    return cost_grad(x, np.empty_like(x), problem)


@pytest.fixture()
def production_frame(short_recording):
    """The 10th frame as the engine solves it: (problem, x0, basis) and the engine's own refined joints (12, 3)."""
    rec = short_recording
    a, b = pipeline.Refiner(rec.camera, rec.fps), pipeline.Refiner(rec.camera, rec.fps)
    for t in range(9):
        for r in (a, b):
            r.step(rec.normalized[t], rec.world[t], rec.visibility[t])
    n, w, v = rec.normalized[9], rec.world[9], rec.visibility[9]
    problem, x0 = a.setup(n, w, v)
    basis = preconditioner(x0, problem, a.options(np.ascontiguousarray(n[:, :2]), w))
    refined = b.step(n, w, v).camera_frame[JOINTS]
    return problem, x0, basis, refined


def test_solves_defaults_are_the_engines():
    ours = solve.__defaults__[:4]
    assert ours == (DEFAULT_CONFIG.history, DEFAULT_CONFIG.max_iterations, DEFAULT_CONFIG.gtol, DEFAULT_CONFIG.ftol)


def test_the_engines_frame_is_solve_with_its_defaults(production_frame):
    """What Refiner.step writes is solve()'s solution, scaled to S = S_target (the gauge, step 6)."""
    problem, x0, basis, refined = production_frame
    res = solve(x0, problem, basis=basis)
    assert res.status in (0, 1)
    joints = res.x.reshape(12, 3)
    joints = joints * (problem.s_target / fixed_bone_sum_joints(joints))
    np.testing.assert_allclose(joints, refined, rtol=0, atol=1e-12)


def test_the_engines_solve_reaches_scipy_lbfgsb_cost(production_frame):
    """From a perturbed start, the preconditioned solve with the engine's settings (ftol 1e-6, which stops earlier
    than SciPy's default) ends within 1e-4 of the decrease SciPy's L-BFGS-B achieves run to its gradient test
    (measured: 3e-6)."""
    problem, x0, basis, _ = production_frame
    start = x0 + np.random.default_rng(2).normal(0, 0.04, x0.shape)
    ours = solve(start, problem, basis=basis)
    ref = solve_scipy(start, problem, analytic_gradient=True, max_iterations=2000, ftol=0.0)
    assert ours.status in (0, 1) and ours.iterations < DEFAULT_CONFIG.max_iterations
    assert ours.cost - ref.cost <= 1e-4 * (_cost(start, problem) - ref.cost)


def test_finite_difference_reference_reaches_the_same_cost(production_frame):
    problem, x0, basis, _ = production_frame
    start = x0 + np.random.default_rng(3).normal(0, 0.02, x0.shape)
    ours = solve(start, problem, basis=basis)
    fd = solve_scipy(start, problem, analytic_gradient=False)
    assert ours.cost - fd.cost <= 1e-4 * (_cost(start, problem) - fd.cost)


def test_solution_is_a_stationary_point(production_frame):
    """Run to the gradient test alone (ftol 0), the preconditioned solve ends where the gradient is below 1e-4 of the
    start's (measured: 4e-6)."""
    problem, x0, basis, _ = production_frame
    start = x0 + 0.01
    g0 = np.empty(36)
    cost_grad(start, g0, problem)
    res = solve(start, problem, basis=basis, max_iterations=5000, ftol=0.0)
    assert res.status in (0, 1)
    g = np.empty(36)
    cost_grad(res.x, g, problem)
    assert np.abs(g).max() < 1e-4 * np.abs(g0).max()
