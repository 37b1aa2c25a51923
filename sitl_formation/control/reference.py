"""Independent reference solver for the NMPTC problem: scipy L-BFGS-B, pure numpy.

Same problem as :mod:`sitl_formation.control.problem` (eq. (3) + the speed-band
penalty (+ the separation penalty with ``others``), dynamics eq. (2) by single shooting, the box of eq. (4) as L-BFGS-B
bounds), with its own vectorized costate gradient and objective (no code shared
with the solver's kernels but the rollout, :func:`sitl_formation.plant.model.rollout`,
which the tests check against iterating f_d). Slow (tens to hundreds of
milliseconds); for tests and benchmarks only.

The Euler model has a triangular structure that makes the backward pass
cumulative sums: ``lambda_x``, ``lambda_y`` are reverse cumulative sums of
``dL/dx``, then ``lambda_psi`` and ``lambda_V`` reverse cumulative sums of terms
that only involve later costates.

It imports scipy (for tests and benchmarks only; a vehicle never imports this module), the problem, the
plant's rollout and :mod:`sitl_formation.state`.
"""

from __future__ import annotations

import math

import numpy as np
from scipy.optimize import minimize  # type: ignore[import-untyped, unused-ignore]

from sitl_formation.control.problem import NMPTCProblem, Solution
from sitl_formation.errors import SolverError
from sitl_formation.plant.model import rollout
from sitl_formation.state import FloatArray

__all__ = ["solve_reference", "reference_objective_and_gradient"]


def _rcumsum(a: FloatArray) -> FloatArray:
    out: FloatArray = np.cumsum(a[::-1])[::-1]
    return out


def _separation(problem: NMPTCProblem, pos: FloatArray, others: FloatArray) -> tuple[float, FloatArray]:
    """(separation penalty, its gradient (N, 2)) at positions p_k = pos[k - 1], k = 1..N; others (N+1, M, 2)."""
    dsafe = problem.sep_margin * problem.sep_min_m
    w = problem.sep_weight
    e = pos[:, None, :] - others[1:]  # (N, M, 2)
    with np.errstate(invalid="ignore"):
        dist = np.hypot(e[..., 0], e[..., 1])
        act = dist < dsafe  # False where NaN (no prediction)
        tiny = dist < 1e-6  # the kernels' SEP_D_EPS: a fixed direction (1, 0)
    gap = np.where(act, dsafe - np.where(act, dist, 0.0), 0.0)
    pen = 0.5 * w * float(np.sum(gap * gap))
    safe_d = np.where(act & ~tiny, dist, 1.0)
    unit = np.where(act[..., None], e, 0.0) / safe_d[..., None]
    unit[tiny] = (1.0, 0.0)
    grad = -w * np.sum(gap[..., None] * unit, axis=1)
    return pen, grad


def reference_objective_and_gradient(
    problem: NMPTCProblem, x0: FloatArray, y_ref: FloatArray, u: FloatArray, others: FloatArray | None = None
) -> tuple[float, float, FloatArray, FloatArray]:
    """(J of eq. (3), penalties, gradient (N, 2) of J + penalties, states (N+1, 4)) at ``u``.

    The penalties are the speed band's, plus the separation penalty when
    ``others`` (N+1, M, 2) is given (NaN rows skipped).
    """
    ts = problem.ts
    n = u.shape[0]
    q = np.asarray(problem.q)
    r = np.asarray(problem.r)
    p = np.asarray(problem.p)
    vmin, vmax = problem.v_bounds_mps
    xs = rollout(x0, u, ts)
    e = y_ref - xs[:, 2:4]  # ytil_k, k = 0..N
    w = np.empty((n + 1, 2))
    w[:n] = q
    w[n] = p
    cost = 0.5 * float(np.sum(w * e * e)) + 0.5 * float(np.sum(r * u * u))
    v = xs[:, 0]
    hi = np.maximum(0.0, v[1:] - vmax)
    lo = np.maximum(0.0, vmin - v[1:])
    pen = 0.5 * problem.v_penalty * float(np.sum(hi * hi + lo * lo))
    dpen = problem.v_penalty * (hi - lo)  # dpen/dV_k, k = 1..N
    # costates lambda_k, k = 1..N (index k of these arrays; index 0 unused)
    h = -w * e  # dL/d(x, y) at k (and dphi at N)
    if others is not None and problem.sep_weight > 0.0:
        sep, sep_grad = _separation(problem, xs[1:, 2:4], np.asarray(others, dtype=np.float64))
        pen += sep
        h[1:] += sep_grad
    lxy = np.zeros((n + 1, 2))
    lxy[1:] = np.column_stack([_rcumsum(h[1:, 0]), _rcumsum(h[1:, 1])])
    vk, pk, u2k = v[1:n], xs[1:n, 1], u[1:n, 1]  # k = 1..N-1
    c, s = np.cos(pk), np.sin(pk)
    lx1, ly1 = lxy[2:, 0], lxy[2:, 1]  # lambda_{k+1}
    lpsi = np.zeros(n + 1)
    lpsi[1:n] = _rcumsum(ts * vk * (c * ly1 - s * lx1))
    tv = -ts * u2k / (vk * vk) * lpsi[2:] + ts * c * lx1 + ts * s * ly1
    lv = np.zeros(n + 1)
    lv[1:] = _rcumsum(dpen)
    lv[1:n] += _rcumsum(tv)
    g = np.empty((n, 2))
    g[:, 0] = r[0] * u[:, 0] + ts * lv[1:]
    g[:, 1] = r[1] * u[:, 1] + ts / v[:-1] * lpsi[1:]
    return cost, pen, g, xs


def solve_reference(
    problem: NMPTCProblem,
    x0: object,
    y_ref: object,
    warm: object | None = None,
    *,
    tol: float = 1e-10,
    max_iter: int = 50000,
    others: object | None = None,
) -> Solution:
    """Minimize J + penalties over the box by L-BFGS-B (gtol = ``tol``, ftol = ``tol`` * 1e-3).

    ``others`` (N+1, M, 2): predicted positions of other vehicles, as for
    :func:`~sitl_formation.control.solver.solve` (the separation penalty).

    ``converged``: L-BFGS-B reported success (usually its ftol test: the objective
    is flat to working precision) or ``||u - P(u - g)||_inf <= 1e3 tol``. Its
    ``projected_gradient_inf`` is typically 1e-6..1e-4 at the end (the gradient
    is far less precise than the objective for L-BFGS-B's ftol test), the
    objective exact to about 1e-13 relative.
    """
    n = problem.horizon
    x0a = np.asarray(x0, dtype=np.float64)
    yr = np.asarray(y_ref, dtype=np.float64)
    if x0a.shape != (4,) or yr.shape != (n + 1, 2):
        raise SolverError(f"x0 {x0a.shape} / y_ref {yr.shape}: expected (4,) / ({n + 1}, 2)")
    if not (np.isfinite(x0a).all() and np.isfinite(yr).all()) or x0a[0] <= 0.0:
        raise SolverError("x0 / y_ref: non-finite values or V <= 0")
    # translation invariance: work in coordinates centred on the current position (precision)
    origin = x0a[2:4].copy()
    x0a = x0a.copy()
    x0a[2:4] = 0.0
    yr = yr - origin
    oth = None
    if others is not None:
        oth = np.asarray(others, dtype=np.float64)
        if oth.ndim != 3 or oth.shape[0] != n + 1 or oth.shape[2] != 2 or np.isinf(oth).any():
            raise SolverError(f"others: shape {oth.shape}, expected ({n + 1}, M, 2), no inf")
        oth = oth - origin
    umax = np.asarray(problem.u_max_mps2)
    u0 = np.zeros((n, 2)) if warm is None else np.clip(np.asarray(warm, dtype=np.float64), -umax, umax)
    if u0.shape != (n, 2) or not np.isfinite(u0).all():
        raise SolverError(f"warm: shape {u0.shape}, expected ({n}, 2), finite")

    def fun(z: FloatArray) -> tuple[float, FloatArray]:
        u = z.reshape(n, 2)
        # V_k > 0 over the horizon is needed by f_d; an infeasible trial is rejected
        vmin_reach = x0a[0] + problem.ts * np.concatenate([[0.0], np.cumsum(u[:-1, 0])])
        if np.min(vmin_reach) <= 1e-3:
            return 1e30, np.zeros_like(z)
        c, pn, g, _ = reference_objective_and_gradient(problem, x0a, yr, u, oth)
        return c + pn, g.ravel()

    bounds = [(-umax[j], umax[j]) for _ in range(n) for j in range(2)]
    res = minimize(
        fun,
        u0.ravel(),
        jac=True,
        method="L-BFGS-B",
        bounds=bounds,
        options={"maxiter": max_iter, "maxfun": 4 * max_iter, "ftol": tol * 1e-3, "gtol": tol, "maxcor": 30},
    )
    u = np.clip(np.asarray(res.x, dtype=np.float64).reshape(n, 2), -umax, umax)
    cost, pen, g, xs = reference_objective_and_gradient(problem, x0a, yr, u, oth)
    pg = float(np.max(np.abs(u - np.clip(u - g, -umax, umax))))
    dmin = math.inf
    if oth is not None:
        with np.errstate(invalid="ignore"):
            dist = np.hypot(*np.moveaxis(xs[1:, None, 2:4] - oth[1:], -1, 0))
        if not np.isnan(dist).all():
            dmin = float(np.nanmin(dist))
    xs[:, 2:4] += origin
    u.setflags(write=False)
    xs.setflags(write=False)
    return Solution(
        u=u,
        x=xs,
        cost=cost,
        objective=cost + pen,
        iterations=int(res.nit),
        converged=bool(res.success) or pg <= 1e3 * tol,
        projected_gradient_inf=pg,
        solver="reference",
        box_violation=0.0,
        min_separation_m=dmin,
    )
