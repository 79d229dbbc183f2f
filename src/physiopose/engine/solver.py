"""Per-frame minimisation of the cost (paper, "Optimization"): L-BFGS, warm-started from the previous frame.

Two solvers minimise the same :func:`physiopose.engine.cost.cost_grad`:

* :func:`solve` (default): limited-memory BFGS compiled with numba, the whole iteration loop included — the
  two-loop recursion of Nocedal & Wright (Numerical Optimization, Alg. 7.4) with memory ``m``, initial Hessian
  scaling ``γ = sᵀy / yᵀy``, and a backtracking Armijo line search (c1 = 1e-4) with quadratic interpolation;
  pairs with insufficient curvature (``sᵀy ≤ 1e-10‖s‖‖y‖``) are skipped. It stops like SciPy's L-BFGS-B:
  ``max|∇J| ≤ gtol`` or a relative decrease ``(J_k − J_{k+1}) / max(|J_k|, |J_{k+1}|, 1) ≤ ftol``. The problem
  needs no bounds (the line-of-sight term keeps joints in front of the camera), so this is L-BFGS-B with no
  active bounds. Compiling the loop removes SciPy's per-call and per-iteration Python overhead (about 150 µs
  per call and 50 µs per iteration measured on this machine with a trivial cost), which alone would cap the
  refinement below 1000 frames/s; ``benchmarks/bench_refine.py`` measures the whole refinement both ways.
* :func:`solve_scipy`: :func:`scipy.optimize.minimize` with ``method="L-BFGS-B"``, either with the analytic
  gradient or with SciPy's finite differences on :func:`physiopose.engine.cost.cost_reference` (the benchmark's
  reference and the tests' check that both reach the same cost).
"""

from __future__ import annotations

from dataclasses import dataclass

import numba
import numpy as np
from scipy.optimize import minimize

from physiopose.engine.config import DEFAULT_CONFIG
from physiopose.engine.cost import FrameProblem, cost_grad, cost_reference


@dataclass
class SolveResult:
    x: np.ndarray
    cost: float
    iterations: int
    evaluations: int
    status: int
    """0: gradient below gtol; 1: relative decrease below ftol; 2: line search failed; 3: iteration limit."""


@numba.njit(cache=True)
def _to_x(z, basis, x):
    # x_j = basis_j @ z_j for each joint j (basis: (12, 3, 3))
    for j in range(basis.shape[0]):
        for r in range(3):
            x[3 * j + r] = basis[j, r, 0] * z[3 * j] + basis[j, r, 1] * z[3 * j + 1] + basis[j, r, 2] * z[3 * j + 2]


@numba.njit(cache=True)
def _to_z_grad(gx, basis, gz):
    # dJ/dz_j = basis_jᵀ @ dJ/dx_j
    for j in range(basis.shape[0]):
        for c in range(3):
            gz[3 * j + c] = basis[j, 0, c] * gx[3 * j] + basis[j, 1, c] * gx[3 * j + 1] + basis[j, 2, c] * gx[3 * j + 2]


@numba.njit(cache=True)
def _eval(z, g, p, basis, xbuf, gbuf):
    _to_x(z, basis, xbuf)
    f = cost_grad(xbuf, gbuf, p)
    _to_z_grad(gbuf, basis, g)
    return f


@numba.njit(cache=True)
def lbfgs(  # noqa: C901
    z0: np.ndarray, p: FrameProblem, basis: np.ndarray, m: int, max_iter: int, gtol: float, ftol: float
) -> tuple[np.ndarray, float, int, int, int]:
    """L-BFGS with memory ``m`` on the frame cost in preconditioned variables ``z`` (``x_j = basis_j z_j``) from
    ``z0`` (36,): stops when ‖∇_z J‖∞ < ``gtol``, the relative decrease of J is below ``ftol``, the line search fails
    or after ``max_iter`` iterations. Returns (x (36,), J, iterations, evaluations, status) as :class:`SolveResult`."""
    n = z0.shape[0]
    xbuf = np.empty(n)
    gbuf = np.empty(n)
    x = z0.copy()
    g = np.empty(n)
    f = _eval(x, g, p, basis, xbuf, gbuf)
    nfev = 1
    s_hist = np.zeros((m, n))
    y_hist = np.zeros((m, n))
    rho = np.zeros(m)
    alpha = np.zeros(m)
    head = 0
    count = 0
    gamma = 1.0
    xn = np.empty(n)
    gn = np.empty(n)
    q = np.empty(n)
    d = np.empty(n)
    status = 3
    it = 0
    while it < max_iter:
        gmax = 0.0
        for i in range(n):
            if abs(g[i]) > gmax:
                gmax = abs(g[i])
        if gmax <= gtol:
            status = 0
            break
        # two-loop recursion: d = -H g (element loops into preallocated vectors: the array expressions allocated
        # two temporaries per stored pair, ~20 per iteration, a third of the solver's time)
        for k in range(n):
            q[k] = g[k]
        for i in range(count):
            idx = (head - 1 - i) % m
            a = rho[idx] * np.dot(s_hist[idx], q)
            alpha[i] = a
            for k in range(n):
                q[k] -= a * y_hist[idx, k]
        if count == 0:
            gamma = 1.0 / max(1.0, np.sqrt(np.dot(g, g)))
        for k in range(n):
            q[k] *= gamma
        for i in range(count - 1, -1, -1):
            idx = (head - 1 - i) % m
            c = alpha[i] - rho[idx] * np.dot(y_hist[idx], q)
            for k in range(n):
                q[k] += c * s_hist[idx, k]
        for k in range(n):
            d[k] = -q[k]
        gd = np.dot(g, d)
        if gd >= 0.0:  # not a descent direction: restart from steepest descent
            count = 0
            g_norm = max(1.0, np.sqrt(np.dot(g, g)))
            for k in range(n):
                d[k] = -g[k] / g_norm
            gd = np.dot(g, d)
        # backtracking Armijo line search with quadratic interpolation
        t = 1.0
        ok = False
        fn = f
        for _ in range(40):
            for i in range(n):
                xn[i] = x[i] + t * d[i]
            fn = _eval(xn, gn, p, basis, xbuf, gbuf)
            nfev += 1
            if np.isfinite(fn) and fn <= f + 1e-4 * t * gd:
                ok = True
                break
            if np.isfinite(fn):
                denom = 2.0 * (fn - f - gd * t)
                t_new = -gd * t * t / denom if denom > 0 else 0.5 * t
                t = min(max(t_new, 0.1 * t), 0.5 * t)
            else:
                t *= 0.1
        it += 1
        if not ok:
            status = 2
            break
        sy = 0.0
        ss = 0.0
        yy = 0.0
        for i in range(n):
            si = xn[i] - x[i]
            yi = gn[i] - g[i]
            s_hist[head, i] = si
            y_hist[head, i] = yi
            sy += si * yi
            ss += si * si
            yy += yi * yi
        if sy > 1e-10 * np.sqrt(ss * yy):
            rho[head] = 1.0 / sy
            gamma = sy / yy
            head = (head + 1) % m
            count = min(count + 1, m)
        decrease = f - fn
        scale = max(abs(f), abs(fn), 1.0)
        x[:] = xn
        g[:] = gn
        f = fn
        if decrease <= ftol * scale:
            status = 1
            break
    _to_x(x, basis, xbuf)
    return xbuf, f, it, nfev, status


@numba.njit(cache=True)
def ray_basis(rays: np.ndarray, lateral_stiffness: np.ndarray, depth_stiffness: float) -> np.ndarray:
    """Per-joint preconditioning basis: columns along the line of sight and across it, scaled by 1/√stiffness.

    In the variables ``z`` with ``x_j = B_j z_j`` the cost's curvature is roughly equal in all directions: the
    line-of-sight term is stiff across the ray (``h_lat``) and the world and bone terms set the softer curvature
    along it (``h_depth``). This changes the iterations, not the minimum.

    Args:
        rays: ``(12, 3)`` unit lines of sight.
        lateral_stiffness: ``(12,)`` curvature across each ray.
        depth_stiffness: curvature along the rays.

    Returns:
        ``(12, 3, 3)`` bases ``B_j`` (orthogonal columns).
    """
    n = rays.shape[0]
    basis = np.empty((n, 3, 3))
    for j in range(n):
        r0, r1, r2 = rays[j, 0], rays[j, 1], rays[j, 2]
        # e1 = r × helper, helper = y unless r is nearly along y
        if abs(r1) < 0.9:
            e0, e1_, e2 = -r2, 0.0, r0
        else:
            e0, e1_, e2 = 0.0, r2, -r1
        ne = np.sqrt(e0 * e0 + e1_ * e1_ + e2 * e2)
        e0, e1_, e2 = e0 / ne, e1_ / ne, e2 / ne
        f0, f1, f2 = r1 * e2 - r2 * e1_, r2 * e0 - r0 * e2, r0 * e1_ - r1 * e0
        sd = 1.0 / np.sqrt(depth_stiffness)
        sl = 1.0 / np.sqrt(lateral_stiffness[j])
        basis[j, 0, 0], basis[j, 1, 0], basis[j, 2, 0] = r0 * sd, r1 * sd, r2 * sd
        basis[j, 0, 1], basis[j, 1, 1], basis[j, 2, 1] = e0 * sl, e1_ * sl, e2 * sl
        basis[j, 0, 2], basis[j, 1, 2], basis[j, 2, 2] = f0 * sl, f1 * sl, f2 * sl
    return basis


@numba.njit(cache=True)
def to_z(x: np.ndarray, basis: np.ndarray) -> np.ndarray:
    """``x`` (36,) → preconditioned variables ``z`` (36,) of ``basis`` (12, 3, 3)."""
    # inverse of _to_x for bases with orthogonal columns: z_c = (b_c · x) / ‖b_c‖²
    z = np.empty(x.shape[0])
    for j in range(basis.shape[0]):
        for c in range(3):
            dot = 0.0
            nn = 0.0
            for r in range(3):
                dot += basis[j, r, c] * x[3 * j + r]
                nn += basis[j, r, c] * basis[j, r, c]
            z[3 * j + c] = dot / nn if nn > 0.0 else 0.0  # a zero column (infinite stiffness): no freedom
    return z


_IDENTITY = np.tile(np.eye(3), (12, 1, 1))


def solve(
    x0: np.ndarray,
    problem: FrameProblem,
    history: int = DEFAULT_CONFIG.history,
    max_iterations: int = DEFAULT_CONFIG.max_iterations,
    gtol: float = DEFAULT_CONFIG.gtol,
    ftol: float = DEFAULT_CONFIG.ftol,
    basis: np.ndarray | None = None,
) -> SolveResult:
    """Minimise the frame cost from ``x0`` (36,) with the compiled L-BFGS, by default with the settings the engine
    uses (:class:`physiopose.engine.config.RefinementConfig`'s defaults).

    Args:
        basis: optional ``(12, 3, 3)`` preconditioning bases with orthogonal columns (:func:`ray_basis`; the
            engine's are :func:`physiopose.engine.step.preconditioner`'s); the gradient test ``gtol`` applies to the
            gradient in the preconditioned variables. None: unpreconditioned.
    """
    b = _IDENTITY if basis is None else basis
    z0 = to_z(np.ascontiguousarray(x0, dtype=np.float64), b)
    x, f, it, nfev, status = lbfgs(z0, problem, b, history, max_iterations, gtol, ftol)
    return SolveResult(x, float(f), int(it), int(nfev), int(status))


def solve_scipy(
    x0: np.ndarray,
    problem: FrameProblem,
    analytic_gradient: bool = True,
    history: int = 10,
    max_iterations: int = 200,
    gtol: float = 1e-5,
    ftol: float = 2.220446049250313e-09,
) -> SolveResult:
    """Minimise the frame cost with SciPy's L-BFGS-B (analytic gradient, or finite differences on the
    plain-NumPy reference cost when ``analytic_gradient`` is False)."""
    options = {"maxcor": history, "maxiter": max_iterations, "gtol": gtol, "ftol": ftol}
    if analytic_gradient:

        def fun(x):
            g = np.empty_like(x)
            f = cost_grad(x, g, problem)
            return f, g

        r = minimize(fun, x0, jac=True, method="L-BFGS-B", options=options)
    else:
        r = minimize(cost_reference, x0, args=(problem,), jac=None, method="L-BFGS-B", options=options)
    return SolveResult(r.x, float(r.fun), int(r.nit), int(r.nfev), 0 if r.success else 2)
