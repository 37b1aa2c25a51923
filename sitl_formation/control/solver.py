"""``solve``: one NMPTC problem (eq. (2)-(6) of the paper) by one numba kernel.

``"newton"``: Bertsekas' projected Newton (D. P. Bertsekas, "Projected Newton
methods for optimization problems with simple constraints", SIAM J. Control
Optim. 20(2), 1982) on the 2N inputs of the single-shooting problem, the box of
eq. (4) handled exactly by projection, the exact Hessian applied in O(N) by a
Riccati recursion (Gauss-Newton fallback where it is indefinite).

``"costate"``: the paper's own method (its Ref. 2): gradient descent on ``u``
with the gradient from the costates, the box of eq. (4) as the KKT penalty of
eq. (5)-(6) with heuristic weight growth, stop on the cost variation. The
penalty leaves ``u`` slightly outside the box (up to about ``kkt_tol``), so a
final projection clips it in: the answer meets eq. (4) exactly
(``Solution.box_violation`` is 0) and its states and costs are those of the
clipped inputs; ``Solution.box_violation_raw`` reports the violation before it.

Both take the optional predicted positions of other vehicles (``others``) and
then add the separation penalty (:mod:`~sitl_formation.control.problem`)
to the objective, its exact gradient to the costates and, for ``"newton"``, its
exact 2x2 Hessian blocks to the Riccati recursion (its Gauss-Newton part in the
fallback); the cost is O(N M) per evaluation. Without ``others`` (or with
``sep_weight = 0``, M = 0, or no prediction at all) the kernels are the ones
without the term, exactly as fast as before it existed.

The kernels compile on first use; call :func:`warmup` at process start-up to
pay the JIT cost (about a few seconds, less with the on-disk numba cache) there.

It imports the problem, its kernels and :mod:`sitl_formation.state`: no estimation, guidance, transport or I/O
(the rest of a tick's kernels are warmed up by :mod:`sitl_formation.brain.warmup`, above it).
"""

from __future__ import annotations

import math

import numpy as np

from sitl_formation._jit import kernel_array
from sitl_formation.control import _kernels as kn
from sitl_formation.control.problem import NMPTCProblem, Solution
from sitl_formation.errors import SolverError
from sitl_formation.names import SOLVERS
from sitl_formation.state import FloatArray

__all__ = ["solve", "shift_inputs", "warmup"]


def _as_array(name: str, value: object, shape: tuple[int, ...]) -> FloatArray:
    """``value`` as a C-contiguous, writeable float64 array of ``shape`` (finiteness: the caller checks)."""
    try:
        arr = kernel_array(value)
    except (TypeError, ValueError) as err:
        raise SolverError(f"{name}: not a float array ({err})") from None
    if arr.shape != shape:
        raise SolverError(f"{name}: shape {arr.shape}, expected {shape}")
    return arr


def _as_others(value: object, n: int) -> FloatArray:
    try:
        arr = kernel_array(value)
    except (TypeError, ValueError) as err:
        raise SolverError(f"others: not a float array ({err})") from None
    if arr.ndim != 3 or arr.shape[0] != n + 1 or arr.shape[2] != 2:
        raise SolverError(f"others: shape {arr.shape}, expected ({n + 1}, M, 2)")
    return arr


def solve(
    problem: NMPTCProblem, x0: object, y_ref: object, warm: object | None = None, others: object | None = None
) -> Solution:
    """Solve the NMPTC problem from state ``x0`` (4,) for desired positions ``y_ref`` (N+1, 2).

    ``warm`` (N, 2): initial inputs (clipped into the box), zeros if None.
    ``others`` (N+1, M, 2) or None: predicted positions ``[x, y]`` of M other
    vehicles at k = 0..N, for the separation penalty (M = 0 allowed; a row
    with a NaN = no prediction of that vehicle at that k, skipped; row k = 0
    unused). The caller chooses which vehicles to pass (e.g. those within
    some radius); the cost per iteration grows as N M.
    Raises :class:`~sitl_formation.errors.SolverError` on wrong shapes,
    non-finite data (``others``: infinite values), a non-positive speed
    ``x0[0]`` or a non-finite result.
    """
    n = problem.horizon
    par = problem.params
    x0a = _as_array("x0", x0, (4,))
    x0l = x0a.tolist()
    if not all(math.isfinite(v) for v in x0l):
        raise SolverError("x0: contains non-finite values")
    if x0l[0] <= 0.0:
        raise SolverError(f"x0: speed V = {x0a[0]} must be > 0")
    yr = _as_array("y_ref", y_ref, (n + 1, 2))
    wa = np.zeros((n, 2)) if warm is None else _as_array("warm", warm, (n, 2))
    # The problem is invariant under a translation of the plane: solve it in
    # coordinates centred on the current position. Far from the origin (km)
    # this keeps ytil = y_ref - y exact to ~1e-14 m instead of ~1e-12 m, which
    # is what lets the Armijo test still see the last Newton decreases.
    # (``prepare`` also checks y_ref and warm for NaN and infinity and clips
    # the warm start into the box, into fresh C-contiguous arrays.)
    ox, oy = x0l[2], x0l[3]
    x0c = np.empty(4)
    yrc = np.empty((n + 1, 2))
    u = np.empty((n, 2))
    code = kn.prepare(x0a, yr, wa, par, x0c, yrc, u)
    if code == kn.PREP_YREF_NONFINITE:
        raise SolverError("y_ref: contains non-finite values")
    if code == kn.PREP_WARM_NONFINITE:
        raise SolverError("warm: contains non-finite values")
    oth = None
    if others is not None:
        raw = _as_others(others, n)
        oth = np.empty_like(raw)
        code = kn.prepare_others(raw, ox, oy, oth)
        if code == kn.OTHERS_INFINITE:
            raise SolverError("others: contains infinite values (NaN marks a missing prediction)")
        if code == kn.OTHERS_NONE:
            oth = None  # nothing to keep away from: the kernels without the term
    xs = np.empty((n + 1, 4))
    info = np.empty(kn.NINFO)
    try:
        if oth is not None and problem.sep_weight > 0.0:
            if problem.solver == "newton":
                kn.newton_solve_sep(x0c, yrc, u, par, xs, info, oth)
            else:
                kn.costate_solve_sep(x0c, yrc, u, par, xs, info, oth)
        else:
            if problem.solver == "newton":
                kn.newton_solve(x0c, yrc, u, par, xs, info)
            else:
                kn.costate_solve(x0c, yrc, u, par, xs, info)
            if oth is not None:  # sep_weight = 0: no term, but still report the distance
                info[kn.I_DMIN] = kn.min_separation(xs, oth)
    except ZeroDivisionError:  # eq. (2) divides by V: a plan that brakes to a standstill has no heading rate
        raise SolverError(
            f"{problem.solver}: the predicted speed reached 0 m/s (from V = {x0l[0]:.3g} m/s: a warm start or a "
            "step that brakes to a standstill)"
        ) from None
    if not kn.finish(xs, ox, oy, u, info):
        raise SolverError(f"{problem.solver}: non-finite result")
    u.setflags(write=False)
    xs.setflags(write=False)
    res = info.tolist()  # Python floats in one call (cheaper than one float() per entry)
    return Solution(
        u=u,
        x=xs,
        cost=res[kn.I_COST],
        objective=res[kn.I_OBJ],
        iterations=int(res[kn.I_ITER]),
        converged=res[kn.I_CONV] != 0.0,
        projected_gradient_inf=res[kn.I_PGINF],
        solver=problem.solver,
        box_violation=res[kn.I_VIOL],
        box_violation_raw=res[kn.I_VIOL_RAW],
        min_separation_m=res[kn.I_DMIN],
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


def warmup(separation: bool = True, solvers: tuple[str, ...] = SOLVERS, helpers: bool = True) -> None:
    """Compile (or load from the numba cache) every kernel of the solvers once on a tiny problem.

    ``separation``: also the kernels with ``others`` (the separation term;
    without a disk cache they double the compile time).
    ``solvers``: the solvers whose kernels to load; ``helpers``: also the
    kernels that only tests and benchmarks call on their own (a vehicle flies
    one solver and needs no helper, and starts faster without them).
    """
    x0 = np.array([20.0, 0.1, 0.0, 0.0])
    # one other vehicle close to the path (the separation term active), one row without a prediction
    others = np.array([[[4.0, 2.0], [np.nan, np.nan]]] * 4)
    for solver in solvers:
        prob = NMPTCProblem(horizon=3, solver=solver, max_iter=3, costate_max_iter=3)
        y_ref = np.column_stack([np.linspace(0.0, 6.0, 4), np.full(4, 1.0)])
        solve(prob, x0, y_ref, np.ones((3, 2)))
        if separation:
            solve(prob, x0, y_ref, np.ones((3, 2)), others)
    if not helpers:
        return
    prob = NMPTCProblem(horizon=3)
    n = prob.horizon
    u = np.zeros((n, 2))
    xs = np.empty((n + 1, 4))
    y_ref = np.zeros((n + 1, 2))
    kn.rollout_into(x0, u, prob.ts, xs)
    kn.objective(xs, u, y_ref, prob.params)
    lam = np.zeros((n + 1, 4))
    g = np.empty((n, 2))
    kn.gradient(xs, u, y_ref, prob.params, lam, g)
    free = np.ones((n, 2), dtype=np.bool_)
    kn.newton_direction(xs, u, lam, g, free, prob.params, True, np.empty((n, 2, 4)), np.empty((n, 2)), np.empty((n, 2)))
    kn.projected_gradient(u, g, prob.params)
    kn.box_violation(u, prob.params)
    if not separation:
        return
    kn.objective(xs, u, y_ref, prob.params, others)
    kn.gradient(xs, u, y_ref, prob.params, lam, g, others)
    kn.newton_direction(
        xs, u, lam, g, free, prob.params, True, np.empty((n, 2, 4)), np.empty((n, 2)), np.empty((n, 2)), others
    )
    kn.min_separation(xs, others)
