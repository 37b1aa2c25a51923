"""numba kernels of the NMPTC solvers (plain float64 arrays, no Python objects).

Notation (see :mod:`sitl_formation.control.problem`): states ``x = [V, psi, x, y]``,
inputs ``u = [u1, u2]``, design model eq. (2) ``f_d(x, u) = x + Ts f_c(x, u)``,
cost eq. (3), box eq. (4), the speed band as a soft penalty on ``V_k``, k=1..N,
counted in the stage cost ``l_k(x_k)`` (k=1..N-1) and the terminal cost
``phi(x_N)``.

Costates (first-order adjoint)::

    lambda_N = dphi/dx_N,   lambda_k = dl_k/dx_k + A_k' lambda_{k+1},
    g_k = dJ/du_k = R u_k + B_k' lambda_{k+1},     A_k, B_k = df_d/dx, df_d/du at (x_k, u_k).

Newton direction (second-order adjoint as a Riccati recursion): the Hessian of
the reduced objective is that of the LQ problem with stage blocks

    Qxx_k = d2 l_k/dx2 + sum_i lambda_{k+1,i} d2 f_d,i/dx2,
    Qxu_k = sum_i lambda_{k+1,i} d2 f_d,i/dx du,   Quu_k = R,
    dx_{k+1} = A_k dx_k + B_k du_k,  dx_0 = 0,  linear term g_k' du_k,

solved by the backward DDP/LQR recursion restricted at each stage to the free
inputs, then a forward pass on the linear dynamics. Gauss-Newton = the same
with the lambda terms dropped (always positive definite since R > 0).

Separation from other vehicles (optional ``others`` (N+1, M, 2), predicted
positions ``o_k,j``; rows with a NaN are skipped): a stage cost of the
position only, for k = 1..N,

    sep_k(p) = 1/2 w sum_j max(0, d_safe - d_kj)^2,   e = p_k - o_k,j,  d = ||e||,
    d sep/dp = -w (d_safe - d) e/d,
    d2 sep/dp2 = w [e e'/d^2 - (d_safe - d)/d (I - e e'/d^2)]     (d < d_safe),

added to lambda_k (x, y entries) and to Qxx_k (a 2x2 block); Gauss-Newton keeps
only ``w e e'/d^2``. For d < SEP_D_EPS the direction e/d is replaced by the
fixed (1, 0) and only the Gauss-Newton block is used (the curvature term is
unbounded there). ``objective``, ``gradient`` and ``newton_direction`` take
``others`` as an optional last argument, the solvers come as ``newton_solve``
/ ``costate_solve`` (without) and ``newton_solve_sep`` / ``costate_solve_sep``
(with): numba prunes the ``others is not None`` branches when ``others`` is
omitted or None, so the kernels without it compile to the code without the
term.

All kernels are compiled lazily on first call (:func:`sitl_formation._jit.jit`:
``cache=True`` when numba can find a writable cache directory, silently
without a disk cache otherwise).

The rollout of the design model is the plant's (:func:`sitl_formation.plant._model_kernels.rollout_into`,
re-exported here). Imports numba (through :mod:`sitl_formation._jit`) and that kernel module
only: nothing of estimation, guidance, transport or I/O.
"""

from __future__ import annotations

import math

import numpy as np

from sitl_formation._jit import jit
from sitl_formation.plant._model_kernels import rollout_into as rollout_into

# Why packed float64 arrays and not records. A kernel's machine code is cached on disk per argument type:
# one float64 array is one type, so every problem compiles (and loads) one specialization. A tuple of 24
# fields would be a type per mix of int and float fields, and a jitclass or structref argument defeats numba's
# disk cache (its type changes every run: a new cache entry, a compile in every process). The packing lives at
# two typed edges only: the array is written by NMPTCProblem.params() (control/problem.py) and the info array
# read into SolveResult by control/solver.py; nothing else indexes them.
#
# Layout of the packed parameter array (see NMPTCProblem.params).
P_TS = 0
P_Q1 = 1
P_Q2 = 2
P_R1 = 3
P_R2 = 4
P_P1 = 5
P_P2 = 6
P_UMAX1 = 7
P_UMAX2 = 8
P_VMIN = 9
P_VMAX = 10
P_VPEN = 11
P_TOL = 12
P_MAXIT = 13
P_EPS0 = 14
P_EPSILON = 15
P_MU0 = 16
P_GROWTH = 17
P_MUMAX = 18
P_KKTTOL = 19
P_CMAXIT = 20
P_NMMEM = 21
P_DSAFE = 22  # sep_min_m * sep_margin: the separation penalty starts below this distance
P_SEPW = 23  # sep_weight
NPAR = 24

# Layout of the info array the solver kernels fill.
I_COST = 0
I_PEN = 1
I_OBJ = 2
I_ITER = 3
I_CONV = 4
I_PGINF = 5
I_VIOL = 6
I_NGN = 7  # newton: iterations that fell back to Gauss-Newton; costate: outer (KKT) rounds
I_MU1 = 8
I_MU2 = 9
I_DMIN = 10  # smallest predicted distance to another vehicle over k = 1..N (inf: none)
I_VIOL_RAW = 11  # costate: the box violation of the descent's last iterate, before the final projection
NINFO = 12

ARMIJO_SIGMA = 1e-4
ARMIJO_BETA = 0.5
MAX_BACKTRACK = 40
MAX_FLAT = 3
SEP_D_EPS = 1e-6  # below this distance (m) the separation gradient uses a fixed direction


_jit = jit


@_jit
def _sep_cost(px, py, others, k, dsafe):  # type: ignore[no-untyped-def]
    """sum_j max(0, d_safe - d_kj)^2 at position (px, py) (NaN rows skipped: d2 < . is False)."""
    dsafe2 = dsafe * dsafe
    acc = 0.0
    for j in range(others.shape[1]):
        ex = px - others[k, j, 0]
        ey = py - others[k, j, 1]
        d2 = ex * ex + ey * ey
        if d2 < dsafe2:
            gap = dsafe - math.sqrt(d2)
            acc += gap * gap
    return acc


@_jit
def _sep_grad(px, py, others, k, dsafe):  # type: ignore[no-untyped-def]
    """d/dp of 1/2 sum_j max(0, d_safe - d_kj)^2 (without the weight w)."""
    dsafe2 = dsafe * dsafe
    gx = 0.0
    gy = 0.0
    for j in range(others.shape[1]):
        ex = px - others[k, j, 0]
        ey = py - others[k, j, 1]
        d2 = ex * ex + ey * ey
        if d2 < dsafe2:
            d = math.sqrt(d2)
            gap = dsafe - d
            if d < SEP_D_EPS:
                gx -= gap
            else:
                gx -= gap * ex / d
                gy -= gap * ey / d
    return gx, gy


@_jit
def _sep_hess(px, py, others, k, dsafe, exact):  # type: ignore[no-untyped-def]
    """(hxx, hxy, hyy) of 1/2 sum_j max(0, d_safe - d_kj)^2 (without w); Gauss-Newton part if not exact."""
    dsafe2 = dsafe * dsafe
    hxx = 0.0
    hxy = 0.0
    hyy = 0.0
    for j in range(others.shape[1]):
        ex = px - others[k, j, 0]
        ey = py - others[k, j, 1]
        d2 = ex * ex + ey * ey
        if d2 < dsafe2:
            d = math.sqrt(d2)
            if d < SEP_D_EPS:
                hxx += 1.0
                continue
            nx = ex / d
            ny = ey / d
            # n n' - c (I - n n') = (1 + c) n n' - c I,  c = (d_safe - d) / d
            c = (dsafe - d) / d if exact else 0.0
            hxx += (1.0 + c) * nx * nx - c
            hxy += (1.0 + c) * nx * ny
            hyy += (1.0 + c) * ny * ny - c
    return hxx, hxy, hyy


@_jit
def min_separation(xs, others):  # type: ignore[no-untyped-def]
    """Smallest ||p_k - o_k,j|| over k = 1..N and the rows with a prediction (inf if none)."""
    best = np.inf
    for k in range(1, xs.shape[0]):
        px = xs[k, 2]
        py = xs[k, 3]
        for j in range(others.shape[1]):
            ex = px - others[k, j, 0]
            ey = py - others[k, j, 1]
            d2 = ex * ex + ey * ey
            if d2 < best:
                best = d2
    return math.sqrt(best)


@_jit
def objective(xs, u, yref, par, others=None):  # type: ignore[no-untyped-def]
    """(J of eq. (3), penalties: speed band (+ separation with ``others``)) for states xs and inputs u."""
    n = u.shape[0]
    q1 = par[P_Q1]
    q2 = par[P_Q2]
    r1 = par[P_R1]
    r2 = par[P_R2]
    vmin = par[P_VMIN]
    vmax = par[P_VMAX]
    cost = 0.0
    for k in range(n):
        ex = yref[k, 0] - xs[k, 2]
        ey = yref[k, 1] - xs[k, 3]
        cost += q1 * ex * ex + q2 * ey * ey + r1 * u[k, 0] * u[k, 0] + r2 * u[k, 1] * u[k, 1]
    ex = yref[n, 0] - xs[n, 2]
    ey = yref[n, 1] - xs[n, 3]
    cost += par[P_P1] * ex * ex + par[P_P2] * ey * ey
    pen = 0.0
    for k in range(1, n + 1):
        v = xs[k, 0]
        if v > vmax:
            pen += (v - vmax) * (v - vmax)
        elif v < vmin:
            pen += (vmin - v) * (vmin - v)
    pen = 0.5 * par[P_VPEN] * pen
    if others is not None:
        dsafe = par[P_DSAFE]
        sep = 0.0
        for k in range(1, n + 1):
            sep += _sep_cost(xs[k, 2], xs[k, 3], others, k, dsafe)
        pen += 0.5 * par[P_SEPW] * sep
    return 0.5 * cost, pen


@_jit
def _dpen(v, vmin, vmax, vpen):  # type: ignore[no-untyped-def]
    if v > vmax:
        return vpen * (v - vmax)
    if v < vmin:
        return vpen * (v - vmin)
    return 0.0


@_jit
def _d2pen(v, vmin, vmax, vpen):  # type: ignore[no-untyped-def]
    if v > vmax or v < vmin:
        return vpen
    return 0.0


@_jit
def gradient(xs, u, yref, par, lam, g, others=None):  # type: ignore[no-untyped-def]
    """Costates lam[k] = lambda_k (k = 1..N) and the gradient g (N, 2) of J + pen (+ separation)."""
    n = u.shape[0]
    ts = par[P_TS]
    q1 = par[P_Q1]
    q2 = par[P_Q2]
    r1 = par[P_R1]
    r2 = par[P_R2]
    vmin = par[P_VMIN]
    vmax = par[P_VMAX]
    vpen = par[P_VPEN]
    lv = _dpen(xs[n, 0], vmin, vmax, vpen)
    lp = 0.0
    lx = -par[P_P1] * (yref[n, 0] - xs[n, 2])
    ly = -par[P_P2] * (yref[n, 1] - xs[n, 3])
    if others is not None:
        dsafe = par[P_DSAFE]
        sepw = par[P_SEPW]
        sx, sy = _sep_grad(xs[n, 2], xs[n, 3], others, n, dsafe)
        lx += sepw * sx
        ly += sepw * sy
    lam[n, 0] = lv
    lam[n, 1] = lp
    lam[n, 2] = lx
    lam[n, 3] = ly
    for k in range(n - 1, -1, -1):
        v = xs[k, 0]
        g[k, 0] = r1 * u[k, 0] + ts * lv
        g[k, 1] = r2 * u[k, 1] + ts / v * lp
        if k == 0:
            break
        psi = xs[k, 1]
        c = math.cos(psi)
        s = math.sin(psi)
        nv = lv - ts * u[k, 1] / (v * v) * lp + ts * c * lx + ts * s * ly + _dpen(v, vmin, vmax, vpen)
        npsi = lp + ts * v * (c * ly - s * lx)
        lx = lx - q1 * (yref[k, 0] - xs[k, 2])
        ly = ly - q2 * (yref[k, 1] - xs[k, 3])
        if others is not None:
            sx, sy = _sep_grad(xs[k, 2], xs[k, 3], others, k, dsafe)
            lx += sepw * sx
            ly += sepw * sy
        lv = nv
        lp = npsi
        lam[k, 0] = lv
        lam[k, 1] = lp
        lam[k, 2] = lx
        lam[k, 3] = ly


@_jit
def newton_direction(xs, u, lam, g, free, par, exact, kgain, kff, d, others=None):  # type: ignore[no-untyped-def]
    """Newton (exact=True) or Gauss-Newton direction on the free inputs into d (N, 2).

    ``free`` (N, 2) bool; non-free components get d = 0 here. Returns False if a
    stage's reduced Quu is not positive definite (only possible when exact).
    ``others``: the separation blocks (exact, or their Gauss-Newton part) join Qxx.
    """
    n = u.shape[0]
    ts = par[P_TS]
    q1 = par[P_Q1]
    q2 = par[P_Q2]
    r1 = par[P_R1]
    r2 = par[P_R2]
    vmin = par[P_VMIN]
    vmax = par[P_VMAX]
    vpen = par[P_VPEN]
    S = np.zeros((4, 4))
    sv = np.zeros(4)
    A = np.zeros((4, 4))
    SA = np.empty((4, 4))
    Qxx = np.empty((4, 4))
    Qux = np.empty((2, 4))
    qx = np.empty(4)
    S[0, 0] = _d2pen(xs[n, 0], vmin, vmax, vpen)
    S[2, 2] = par[P_P1]
    S[3, 3] = par[P_P2]
    if others is not None:
        dsafe = par[P_DSAFE]
        sepw = par[P_SEPW]
        hxx, hxy, hyy = _sep_hess(xs[n, 2], xs[n, 3], others, n, dsafe, exact)
        S[2, 2] += sepw * hxx
        S[2, 3] += sepw * hxy
        S[3, 2] += sepw * hxy
        S[3, 3] += sepw * hyy
    for i in range(4):
        A[i, i] = 1.0
    for k in range(n - 1, -1, -1):
        v = xs[k, 0]
        psi = xs[k, 1]
        c = math.cos(psi)
        s = math.sin(psi)
        u2 = u[k, 1]
        A[1, 0] = -ts * u2 / (v * v)
        A[2, 0] = ts * c
        A[2, 1] = -ts * v * s
        A[3, 0] = ts * s
        A[3, 1] = ts * v * c
        b0 = ts
        b1 = ts / v
        # SA = S A
        for i in range(4):
            for j in range(4):
                acc = 0.0
                for m in range(4):
                    acc += S[i, m] * A[m, j]
                SA[i, j] = acc
        # Qxx = Lxx + A' S A
        for i in range(4):
            for j in range(i, 4):
                acc = 0.0
                for m in range(4):
                    acc += A[m, i] * SA[m, j]
                Qxx[i, j] = acc
        Qxx[0, 0] += _d2pen(v, vmin, vmax, vpen)
        Qxx[2, 2] += q1
        Qxx[3, 3] += q2
        if others is not None:  # (a bare `is not None` test: numba prunes it when omitted)
            if k > 0:
                hxx, hxy, hyy = _sep_hess(xs[k, 2], xs[k, 3], others, k, dsafe, exact)
                Qxx[2, 2] += sepw * hxx
                Qxx[2, 3] += sepw * hxy
                Qxx[3, 3] += sepw * hyy
        for j in range(4):
            Qux[0, j] = b0 * SA[0, j]
            Qux[1, j] = b1 * SA[1, j]
        quu00 = r1 + b0 * b0 * S[0, 0]
        quu01 = b0 * b1 * S[0, 1]
        quu11 = r2 + b1 * b1 * S[1, 1]
        if exact:
            l1 = lam[k + 1, 1]
            l2 = lam[k + 1, 2]
            l3 = lam[k + 1, 3]
            Qxx[0, 0] += l1 * 2.0 * ts * u2 / (v * v * v)
            Qxx[0, 1] += -ts * (l2 * s - l3 * c)
            Qxx[1, 1] += -ts * v * (l2 * c + l3 * s)
            Qux[1, 0] += -ts / (v * v) * l1
        for i in range(4):
            for j in range(i):
                Qxx[i, j] = Qxx[j, i]
        for i in range(4):
            acc = 0.0
            for m in range(4):
                acc += A[m, i] * sv[m]
            qx[i] = acc
        qu0 = g[k, 0] + b0 * sv[0]
        qu1 = g[k, 1] + b1 * sv[1]
        f0 = free[k, 0]
        f1 = free[k, 1]
        for j in range(4):
            kgain[k, 0, j] = 0.0
            kgain[k, 1, j] = 0.0
        kff[k, 0] = 0.0
        kff[k, 1] = 0.0
        if f0 and f1:
            det = quu00 * quu11 - quu01 * quu01
            if quu00 <= 0.0 or quu11 <= 0.0 or det <= 1e-13 * quu00 * quu11:
                return False
            i00 = quu11 / det
            i01 = -quu01 / det
            i11 = quu00 / det
            for j in range(4):
                kgain[k, 0, j] = -(i00 * Qux[0, j] + i01 * Qux[1, j])
                kgain[k, 1, j] = -(i01 * Qux[0, j] + i11 * Qux[1, j])
            kff[k, 0] = -(i00 * qu0 + i01 * qu1)
            kff[k, 1] = -(i01 * qu0 + i11 * qu1)
        elif f0:
            if quu00 <= 1e-13 * r1:
                return False
            for j in range(4):
                kgain[k, 0, j] = -Qux[0, j] / quu00
            kff[k, 0] = -qu0 / quu00
        elif f1:
            if quu11 <= 1e-13 * r2:
                return False
            for j in range(4):
                kgain[k, 1, j] = -Qux[1, j] / quu11
            kff[k, 1] = -qu1 / quu11
        if k == 0:
            break
        # S = Qxx + Qux' K,  s = qx + Qux' kff
        for i in range(4):
            for j in range(i, 4):
                val = Qxx[i, j] + Qux[0, i] * kgain[k, 0, j] + Qux[1, i] * kgain[k, 1, j]
                S[i, j] = val
            sv[i] = qx[i] + Qux[0, i] * kff[k, 0] + Qux[1, i] * kff[k, 1]
        for i in range(4):
            for j in range(i):
                S[i, j] = S[j, i]
    # forward pass on the linear dynamics, dx_0 = 0
    dx0 = 0.0
    dx1 = 0.0
    dx2 = 0.0
    dx3 = 0.0
    for k in range(n):
        du0 = kff[k, 0] + kgain[k, 0, 0] * dx0 + kgain[k, 0, 1] * dx1 + kgain[k, 0, 2] * dx2 + kgain[k, 0, 3] * dx3
        du1 = kff[k, 1] + kgain[k, 1, 0] * dx0 + kgain[k, 1, 1] * dx1 + kgain[k, 1, 2] * dx2 + kgain[k, 1, 3] * dx3
        d[k, 0] = du0
        d[k, 1] = du1
        v = xs[k, 0]
        psi = xs[k, 1]
        c = math.cos(psi)
        s = math.sin(psi)
        n0 = dx0 + ts * du0
        n1 = dx1 - ts * u[k, 1] / (v * v) * dx0 + ts / v * du1
        n2 = dx2 + ts * c * dx0 - ts * v * s * dx1
        n3 = dx3 + ts * s * dx0 + ts * v * c * dx1
        dx0 = n0
        dx1 = n1
        dx2 = n2
        dx3 = n3
    return True


@_jit
def _clip(val, lo, hi):  # type: ignore[no-untyped-def]
    if val < lo:
        return lo
    if val > hi:
        return hi
    return val


@_jit
def projected_gradient(u, g, par):  # type: ignore[no-untyped-def]
    """(||u - P(u - g)||_inf, ||u - P(u - g)||_2) on the box of eq. (4)."""
    n = u.shape[0]
    pinf = 0.0
    p2 = 0.0
    for k in range(n):
        for j in range(2):
            um = par[P_UMAX1 + j]
            w = u[k, j] - _clip(u[k, j] - g[k, j], -um, um)
            aw = abs(w)
            if aw > pinf:
                pinf = aw
            p2 += w * w
    return pinf, math.sqrt(p2)


@_jit
def box_violation(u, par):  # type: ignore[no-untyped-def]
    n = u.shape[0]
    viol = 0.0
    for k in range(n):
        for j in range(2):
            q = abs(u[k, j]) - par[P_UMAX1 + j]
            if q > viol:
                viol = q
    return viol


# --------------------------------------------------------------------------- solve's prologue and epilogue
# ``solver.solve`` works in coordinates centred on the current position (see there); these do its
# element-wise checks, the clip of the warm start and the change of origin in one pass each.

PREP_OK = 0
PREP_YREF_NONFINITE = 1
PREP_WARM_NONFINITE = 2
OTHERS_OK = 0
OTHERS_INFINITE = 1
OTHERS_NONE = 2  # M = 0 or no prediction at all in rows 1..N: nothing to keep away from


@_jit
def prepare(x0, yref, warm, par, x0c, yrc, u):  # type: ignore[no-untyped-def]
    """Centre on ``x0``'s position: ``x0c`` = x0 with x, y = 0, ``yrc = yref - (x0_x, x0_y)``;
    ``u`` = ``warm`` (N, 2) clipped into the box of eq. (4). Returns PREP_OK, or which input
    has a NaN or an infinity (``yref`` first)."""
    ox = x0[2]
    oy = x0[3]
    for k in range(yref.shape[0]):
        for j in range(2):
            if not math.isfinite(yref[k, j]):
                return PREP_YREF_NONFINITE
        yrc[k, 0] = yref[k, 0] - ox
        yrc[k, 1] = yref[k, 1] - oy
    for k in range(warm.shape[0]):
        for j in range(2):
            w = warm[k, j]
            if not math.isfinite(w):
                return PREP_WARM_NONFINITE
            um = par[P_UMAX1 + j]
            u[k, j] = min(max(w, -um), um)
    x0c[0] = x0[0]
    x0c[1] = x0[1]
    x0c[2] = 0.0
    x0c[3] = 0.0
    return PREP_OK


@_jit
def prepare_others(others, ox, oy, out):  # type: ignore[no-untyped-def]
    """``out = others - (ox, oy)`` (NaN stays NaN); OTHERS_INFINITE if some entry is infinite,
    OTHERS_NONE if there is no prediction in rows 1..N (or M = 0), else OTHERS_OK."""
    some = False
    for k in range(others.shape[0]):
        for j in range(others.shape[1]):
            a = others[k, j, 0]
            b = others[k, j, 1]
            if math.isinf(a) or math.isinf(b):
                return OTHERS_INFINITE
            out[k, j, 0] = a - ox
            out[k, j, 1] = b - oy
            if k > 0 and not (math.isnan(a) and math.isnan(b)):
                some = True
    return OTHERS_OK if some else OTHERS_NONE


@_jit
def finish(xs, ox, oy, u, info):  # type: ignore[no-untyped-def]
    """Move the states ``xs`` back to the original origin; False if ``info[:I_VIOL + 1]``, ``u`` or ``xs``
    has a NaN or an infinity."""
    ok = True
    for i in range(I_VIOL + 1):
        ok = ok and math.isfinite(info[i])
    for k in range(u.shape[0]):
        ok = ok and math.isfinite(u[k, 0]) and math.isfinite(u[k, 1])
    for k in range(xs.shape[0]):
        xs[k, 2] += ox
        xs[k, 3] += oy
        for j in range(4):
            ok = ok and math.isfinite(xs[k, j])
    return ok


@_jit
def newton_solve(x0, yref, u, par, xs, info):  # type: ignore[no-untyped-def]
    """:func:`_newton_solve` without others (the kernels without the separation term)."""
    _newton_solve(x0, yref, u, par, xs, info, None)


@_jit
def newton_solve_sep(x0, yref, u, par, xs, info, others):  # type: ignore[no-untyped-def]
    """:func:`_newton_solve` with others (N+1, M, 2)."""
    _newton_solve(x0, yref, u, par, xs, info, others)


@_jit
def _newton_solve(x0, yref, u, par, xs, info, others):  # type: ignore[no-untyped-def]
    """Bertsekas' projected Newton on the 2N inputs; u (N, 2) in: start (in the box), out: solution.

    Per iteration: gradient by costates; epsilon-active set I+ (eps = min(eps0,
    ||u - P(u - g)||_2)); direction: exact-Hessian Newton (Riccati) on the free
    inputs, Gauss-Newton if some stage's reduced Quu is not positive definite,
    -g_i / r_j on I+; projected Armijo backtracking (Bertsekas 1982, eq. (30)),
    with a slack of 8 eps_mach max(|f|, 1) for the rounding of f.
    Stops when ||u - P(u - g)||_inf <= tol (converged), after max_iter, when
    no step passes the line search, or after MAX_FLAT accepted steps in a row
    that decreased f by no more than the rounding slack (tol below what f can
    resolve; converged only if the tol test then holds). Fills xs (N+1, 4), info.
    ``others`` (N+1, M, 2): with the separation term (module docstring); None:
    without it (the branches on it are pruned at compile time).
    """
    n = u.shape[0]
    ts = par[P_TS]
    tol = par[P_TOL]
    max_iter = int(par[P_MAXIT])
    eps0 = par[P_EPS0]
    r1 = par[P_R1]
    r2 = par[P_R2]
    xs_t = np.empty((n + 1, 4))
    u_t = np.empty((n, 2))
    lam = np.zeros((n + 1, 4))
    g = np.empty((n, 2))
    d = np.empty((n, 2))
    free = np.empty((n, 2), dtype=np.bool_)
    kgain = np.empty((n, 2, 4))
    kff = np.empty((n, 2))
    rollout_into(x0, u, ts, xs)
    cost, pen = objective(xs, u, yref, par, others)
    f = cost + pen
    c_t = cost
    p_t = pen
    f_t = f
    it = 0
    n_gn = 0
    n_flat = 0
    slack = 0.0
    converged = False
    pinf = 0.0
    while True:
        gradient(xs, u, yref, par, lam, g, others)
        pinf, p2 = projected_gradient(u, g, par)
        if pinf <= tol:
            converged = True
            break
        if it >= max_iter:
            break
        eps = min(eps0, p2)
        for k in range(n):
            for j in range(2):
                um = par[P_UMAX1 + j]
                act = (u[k, j] <= -um + eps and g[k, j] > 0.0) or (u[k, j] >= um - eps and g[k, j] < 0.0)
                free[k, j] = not act
        accepted = False
        for mode in range(2):
            exact = mode == 0
            ok = newton_direction(xs, u, lam, g, free, par, exact, kgain, kff, d, others)
            if not ok:
                continue
            if not exact:
                n_gn += 1
            for k in range(n):
                if not free[k, 0]:
                    d[k, 0] = -g[k, 0] / r1
                if not free[k, 1]:
                    d[k, 1] = -g[k, 1] / r2
            alpha = 1.0
            slack = 8.0 * 2.2e-16 * max(abs(f), 1.0)
            for _ in range(MAX_BACKTRACK):
                pred = 0.0
                for k in range(n):
                    for j in range(2):
                        um = par[P_UMAX1 + j]
                        ut = _clip(u[k, j] + alpha * d[k, j], -um, um)
                        u_t[k, j] = ut
                        if free[k, j]:
                            pred -= alpha * g[k, j] * d[k, j]
                        else:
                            pred += g[k, j] * (u[k, j] - ut)
                if rollout_into(x0, u_t, ts, xs_t):
                    c_t, p_t = objective(xs_t, u_t, yref, par, others)
                    f_t = c_t + p_t
                    if f - f_t >= ARMIJO_SIGMA * pred - slack:
                        accepted = True
                        break
                alpha *= ARMIJO_BETA
            if accepted:
                break
        if not accepted:
            break
        # at the rounding floor of f no decrease is measurable any more: stop
        # after MAX_FLAT such iterations instead of spinning to max_iter
        if f - f_t <= slack:
            n_flat += 1
        else:
            n_flat = 0
        for k in range(n):
            u[k, 0] = u_t[k, 0]
            u[k, 1] = u_t[k, 1]
        for k in range(n + 1):
            for i in range(4):
                xs[k, i] = xs_t[k, i]
        cost = c_t
        pen = p_t
        f = f_t
        it += 1
        if n_flat >= MAX_FLAT:
            gradient(xs, u, yref, par, lam, g, others)
            pinf, p2 = projected_gradient(u, g, par)
            converged = pinf <= tol
            break
    info[I_COST] = cost
    info[I_PEN] = pen
    info[I_OBJ] = f
    info[I_ITER] = it
    info[I_CONV] = 1.0 if converged else 0.0
    info[I_PGINF] = pinf
    info[I_VIOL] = 0.0
    info[I_VIOL_RAW] = 0.0
    info[I_NGN] = n_gn
    info[I_MU1] = 0.0
    info[I_MU2] = 0.0
    info[I_DMIN] = np.inf
    if others is not None:
        info[I_DMIN] = min_separation(xs, others)


@_jit
def _kkt_objective(u, mu1, mu2, par):  # type: ignore[no-untyped-def]
    """sum_k sum_j mu_j Qc(q_j) q_j^2, q_j = |u_kj| - u_max_j (eq. (5)-(6))."""
    n = u.shape[0]
    um1 = par[P_UMAX1]
    um2 = par[P_UMAX2]
    acc = 0.0
    for k in range(n):
        q = abs(u[k, 0]) - um1
        if q > 0.0:
            acc += mu1 * q * q
        q = abs(u[k, 1]) - um2
        if q > 0.0:
            acc += mu2 * q * q
    return acc


@_jit
def _kkt_gradient(u, mu1, mu2, par, g):  # type: ignore[no-untyped-def]
    """Add the gradient of the KKT penalty of eq. (5) to g."""
    n = u.shape[0]
    for j in range(2):
        um = par[P_UMAX1 + j]
        mu = mu1 if j == 0 else mu2
        for k in range(n):
            q = abs(u[k, j]) - um
            if q > 0.0:
                sgn = 1.0 if u[k, j] > 0.0 else -1.0
                g[k, j] += 2.0 * mu * q * sgn


@_jit
def costate_solve(x0, yref, u, par, xs, info):  # type: ignore[no-untyped-def]
    """:func:`_costate_solve` without others (the kernels without the separation term)."""
    _costate_solve(x0, yref, u, par, xs, info, None)


@_jit
def costate_solve_sep(x0, yref, u, par, xs, info, others):  # type: ignore[no-untyped-def]
    """:func:`_costate_solve` with others (N+1, M, 2)."""
    _costate_solve(x0, yref, u, par, xs, info, others)


@_jit
def _costate_solve(x0, yref, u, par, xs, info, others):  # type: ignore[no-untyped-def]
    """The paper's costate gradient method (its Ref. 2) with the KKT penalty of eq. (5)-(6).

    Minimizes J_a = J + pen + sum mu_j Qc q_j^2 by steepest descent on u with
    the gradient from the costates, a Barzilai-Borwein (BB1) trial step and an
    Armijo backtracking on J_a against the largest J_a of the last
    costate_memory iterates (GLL nonmonotone; 1 = monotone). Inner stop: J_a
    decreased in one iteration by 0 <= dJ_a < epsilon * max(|J_a|, 1) (relative
    for |J_a| >= 1, absolute below), or no step passes the line search, or the
    iteration cap. Then, while some input exceeds its
    bound by more than kkt_tol, mu_j *= kkt_growth (up to kkt_mu_max) and the
    descent resumes from the current u. Finally u is projected (clipped) into the box, so that the
    answer meets eq. (4) exactly, and xs and the costs are those of the projected u; info[I_VIOL_RAW]
    keeps the violation before the projection (at most about kkt_tol when converged). Fills xs, info;
    u in/out.
    ``others`` (N+1, M, 2): with the separation term (module docstring); None:
    without it.
    """
    n = u.shape[0]
    ts = par[P_TS]
    epsilon = par[P_EPSILON]
    growth = par[P_GROWTH]
    mu_max = par[P_MUMAX]
    kkt_tol = par[P_KKTTOL]
    max_iter = int(par[P_CMAXIT])
    mu1 = par[P_MU0]
    mu2 = par[P_MU0]
    nm_mem = max(1, int(par[P_NMMEM]))
    fhist = np.empty(nm_mem)
    xs_t = np.empty((n + 1, 4))
    u_t = np.empty((n, 2))
    u_prev = np.empty((n, 2))
    lam = np.zeros((n + 1, 4))
    g = np.empty((n, 2))
    g_prev = np.empty((n, 2))
    rollout_into(x0, u, ts, xs)
    cost, pen = objective(xs, u, yref, par, others)
    c_t = cost
    p_t = pen
    it = 0
    rounds = 0
    inner_done = False
    alpha_min = 1e-10
    alpha_max = 1e4
    while True:
        rounds += 1
        f = cost + pen + _kkt_objective(u, mu1, mu2, par)
        gradient(xs, u, yref, par, lam, g, others)
        _kkt_gradient(u, mu1, mu2, par, g)
        alpha = 1e-2
        have_prev = False
        inner_done = False
        for i in range(nm_mem):
            fhist[i] = f
        ih = 0
        while it < max_iter:
            if have_prev:
                sy = 0.0
                ss = 0.0
                for k in range(n):
                    for j in range(2):
                        sk = u[k, j] - u_prev[k, j]
                        yk = g[k, j] - g_prev[k, j]
                        sy += sk * yk
                        ss += sk * sk
                if sy > 0.0:
                    alpha = ss / sy
                else:
                    alpha = alpha * 2.0
                alpha = min(max(alpha, alpha_min), alpha_max)
            gg = 0.0
            for k in range(n):
                gg += g[k, 0] * g[k, 0] + g[k, 1] * g[k, 1]
            if gg == 0.0:
                inner_done = True
                break
            accepted = False
            f_t = f
            f_ref = fhist[0]
            for i in range(1, nm_mem):
                f_ref = max(f_ref, fhist[i])
            for _ in range(60):
                for k in range(n):
                    u_t[k, 0] = u[k, 0] - alpha * g[k, 0]
                    u_t[k, 1] = u[k, 1] - alpha * g[k, 1]
                if rollout_into(x0, u_t, ts, xs_t):
                    c_t, p_t = objective(xs_t, u_t, yref, par, others)
                    f_t = c_t + p_t + _kkt_objective(u_t, mu1, mu2, par)
                    if f_t <= f_ref - ARMIJO_SIGMA * alpha * gg:
                        accepted = True
                        break
                alpha *= ARMIJO_BETA
            it += 1
            if not accepted:
                inner_done = True  # no decrease possible at working precision
                break
            for k in range(n):
                u_prev[k, 0] = u[k, 0]
                u_prev[k, 1] = u[k, 1]
                g_prev[k, 0] = g[k, 0]
                g_prev[k, 1] = g[k, 1]
                u[k, 0] = u_t[k, 0]
                u[k, 1] = u_t[k, 1]
            for k in range(n + 1):
                for i in range(4):
                    xs[k, i] = xs_t[k, i]
            have_prev = True
            decrease = f - f_t
            f = f_t
            ih = (ih + 1) % nm_mem
            fhist[ih] = f
            cost = c_t
            pen = p_t
            gradient(xs, u, yref, par, lam, g, others)
            _kkt_gradient(u, mu1, mu2, par, g)
            if 0.0 <= decrease < epsilon * max(abs(f), 1.0):
                inner_done = True
                break
        # KKT weight growth while the box is still violated at convergence
        grew = False
        v1 = 0.0
        v2 = 0.0
        for k in range(n):
            v1 = max(v1, abs(u[k, 0]) - par[P_UMAX1])
            v2 = max(v2, abs(u[k, 1]) - par[P_UMAX2])
        if v1 > kkt_tol and mu1 < mu_max:
            mu1 = min(mu1 * growth, mu_max)
            grew = True
        if v2 > kkt_tol and mu2 < mu_max:
            mu2 = min(mu2 * growth, mu_max)
            grew = True
        if not grew or it >= max_iter:
            break
    viol = box_violation(u, par)
    if viol > 0.0:
        # the final projection: the penalty leaves u up to about kkt_tol outside the box; clip it in and
        # report the states and costs of the inputs returned, so that the box of eq. (4) holds exactly
        for k in range(n):
            u[k, 0] = _clip(u[k, 0], -par[P_UMAX1], par[P_UMAX1])
            u[k, 1] = _clip(u[k, 1], -par[P_UMAX2], par[P_UMAX2])
        rollout_into(x0, u, ts, xs)
        cost, pen = objective(xs, u, yref, par, others)
    # the box-KKT residual of the true problem (without the KKT penalty)
    gradient(xs, u, yref, par, lam, g, others)
    pinf, _p2 = projected_gradient(u, g, par)
    kkt = _kkt_objective(u, mu1, mu2, par)
    info[I_COST] = cost
    info[I_PEN] = pen
    info[I_OBJ] = cost + pen + kkt
    info[I_ITER] = it
    info[I_CONV] = 1.0 if (inner_done and viol <= kkt_tol) else 0.0
    info[I_PGINF] = pinf
    info[I_VIOL] = box_violation(u, par)
    info[I_VIOL_RAW] = max(viol, 0.0)
    info[I_NGN] = rounds
    info[I_MU1] = mu1
    info[I_MU2] = mu2
    info[I_DMIN] = np.inf
    if others is not None:
        info[I_DMIN] = min_separation(xs, others)
