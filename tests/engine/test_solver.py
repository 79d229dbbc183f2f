import numpy as np

from physiopose.engine.cost import cost_grad
from physiopose.engine.solver import solve, solve_scipy


def _cost(x, problem):
    return cost_grad(x, np.empty_like(x), problem)


def test_compiled_lbfgs_reaches_scipy_lbfgsb_cost(frame_problem):
    problem, x0 = frame_problem
    start = x0 + np.random.default_rng(2).normal(0, 0.04, x0.shape)
    # without the pipeline's preconditioning the stiff bone terms need more than the default 200 iterations
    ours = solve(start, problem, max_iterations=2000)
    ref = solve_scipy(start, problem, analytic_gradient=True, max_iterations=2000)
    assert ours.status in (0, 1)
    # same converged cost: within 1e-4 of the decrease both achieved from the start
    assert ours.cost - ref.cost <= 1e-4 * (_cost(start, problem) - ref.cost)


def test_finite_difference_reference_reaches_the_same_cost(frame_problem):
    problem, x0 = frame_problem
    start = x0 + np.random.default_rng(3).normal(0, 0.02, x0.shape)
    ours = solve(start, problem)
    fd = solve_scipy(start, problem, analytic_gradient=False)
    assert ours.cost - fd.cost <= 1e-4 * (_cost(start, problem) - fd.cost)


def test_solution_is_a_stationary_point(frame_problem):
    problem, x0 = frame_problem
    start = x0 + 0.01
    g0 = np.empty(36)
    cost_grad(start, g0, problem)
    # unpreconditioned, the stiff bone terms need more than 200 iterations; ftol 0: stop on the gradient alone
    res = solve(start, problem, max_iterations=5000, ftol=0.0)
    assert res.status in (0, 1)
    g = np.empty(36)
    cost_grad(res.x, g, problem)
    assert np.abs(g).max() < 1e-3 * np.abs(g0).max()
