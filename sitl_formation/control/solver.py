"""``solve``: one NMPTC problem (eq. (2)-(6) of the paper) by one numba kernel.

``"newton"``: Bertsekas' projected Newton (D. P. Bertsekas, "Projected Newton
methods for optimization problems with simple constraints", SIAM J. Control
Optim. 20(2), 1982) on the 2N inputs of the single-shooting problem, the box of
eq. (4) handled exactly by projection, the exact Hessian applied in O(N) by a
Riccati recursion (Gauss-Newton fallback where it is indefinite).

``"costate"``: the paper's own method (its Ref. 2): gradient descent on ``u``
with the gradient from the costates, the box of eq. (4) as the KKT penalty of
eq. (5)-(6) with heuristic weight growth, stop on the cost variation. Its
``u`` may exceed the box slightly (``Solution.box_violation``); callers clip.

The kernels compile on first use; call :func:`warmup` at process start-up to
pay the JIT cost (about a few seconds, less with the on-disk numba cache) there.
"""

from __future__ import annotations

import numpy as np

from sitl_formation.control import _kernels as kn
from sitl_formation.control.problem import FloatArray, NMPTCProblem, Solution
from sitl_formation.errors import SolverError

__all__ = ["solve", "shift_inputs", "warmup"]


def _as_array(name: str, value: object, shape: tuple[int, ...]) -> FloatArray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError) as err:
        raise SolverError(f"{name}: not a float array ({err})") from None
    if arr.shape != shape:
        raise SolverError(f"{name}: shape {arr.shape}, expected {shape}")
    if not np.isfinite(arr).all():
        raise SolverError(f"{name}: contains non-finite values")
    return arr


def solve(problem: NMPTCProblem, x0: object, y_ref: object, warm: object | None = None) -> Solution:
    """Solve the NMPTC problem from state ``x0`` (4,) for desired positions ``y_ref`` (N+1, 2).

    ``warm`` (N, 2): initial inputs (clipped into the box), zeros if None.
    Raises :class:`~sitl_formation.errors.SolverError` on wrong shapes,
    non-finite data, a non-positive speed ``x0[0]`` or a non-finite result.
    """
    n = problem.horizon
    x0a = _as_array("x0", x0, (4,))
    if x0a[0] <= 0.0:
        raise SolverError(f"x0: speed V = {x0a[0]} must be > 0")
    yr = _as_array("y_ref", y_ref, (n + 1, 2))
    umax = np.asarray(problem.u_max)
    if warm is None:
        u = np.zeros((n, 2))
    else:
        # a fresh C-contiguous copy: a Fortran-ordered or strided input would
        # otherwise make numba compile another specialization mid-flight
        u = np.ascontiguousarray(np.clip(_as_array("warm", warm, (n, 2)), -umax, umax))
    # The problem is invariant under a translation of the plane: solve it in
    # coordinates centred on the current position. Far from the origin (km)
    # this keeps ytil = y_ref - y exact to ~1e-14 m instead of ~1e-12 m, which
    # is what lets the Armijo test still see the last Newton decreases.
    origin = x0a[2:4].copy()
    x0c = x0a.copy()
    x0c[2:4] = 0.0
    yr = np.ascontiguousarray(yr - origin)
    xs = np.empty((n + 1, 4))
    info = np.empty(kn.NINFO)
    if problem.solver == "newton":
        kn.newton_solve(x0c, yr, u, problem.params, xs, info)
    else:
        kn.costate_solve(x0c, yr, u, problem.params, xs, info)
    xs[:, 2:4] += origin
    if not (np.isfinite(info[: kn.I_VIOL + 1]).all() and np.isfinite(u).all() and np.isfinite(xs).all()):
        raise SolverError(f"{problem.solver}: non-finite result")
    u.setflags(write=False)
    xs.setflags(write=False)
    return Solution(
        u=u,
        x=xs,
        cost=float(info[kn.I_COST]),
        objective=float(info[kn.I_OBJ]),
        iterations=int(info[kn.I_ITER]),
        converged=bool(info[kn.I_CONV] != 0.0),
        projected_gradient_inf=float(info[kn.I_PGINF]),
        solver=problem.solver,
        box_violation=float(info[kn.I_VIOL]),
    )


def shift_inputs(u: object) -> FloatArray:
    """Warm start for the next tick: drop ``u_0`` and repeat the last row; (N, 2) -> (N, 2)."""
    arr = np.asarray(u, dtype=np.float64)
    if arr.ndim != 2 or arr.shape[1] != 2 or arr.shape[0] < 1:
        raise SolverError(f"u: shape {arr.shape}, expected (N, 2) with N >= 1")
    out = np.empty_like(arr)
    out[:-1] = arr[1:]
    out[-1] = arr[-1]
    return out


def warmup() -> None:
    """Compile (or load from the numba cache) every kernel once on a tiny problem."""
    x0 = np.array([20.0, 0.1, 0.0, 0.0])
    for solver in ("newton", "costate"):
        prob = NMPTCProblem(horizon=3, solver=solver, max_iter=3, costate_max_iter=3)
        y_ref = np.column_stack([np.linspace(0.0, 6.0, 4), np.full(4, 1.0)])
        solve(prob, x0, y_ref, np.ones((3, 2)))
    prob = NMPTCProblem(horizon=3)
    n = prob.horizon
    u = np.zeros((n, 2))
    xs = np.empty((n + 1, 4))
    y_ref = np.zeros((n + 1, 2))
    kn.rollout(x0, u, prob.ts, xs)
    kn.objective(xs, u, y_ref, prob.params)
    lam = np.zeros((n + 1, 4))
    g = np.empty((n, 2))
    kn.gradient(xs, u, y_ref, prob.params, lam, g)
    free = np.ones((n, 2), dtype=np.bool_)
    kn.newton_direction(xs, u, lam, g, free, prob.params, True, np.empty((n, 2, 4)), np.empty((n, 2)), np.empty((n, 2)))
    kn.projected_gradient(u, g, prob.params)
    kn.box_violation(u, prob.params)
