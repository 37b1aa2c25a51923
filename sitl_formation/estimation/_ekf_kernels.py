"""numba kernels of the EKFs of :mod:`sitl_formation.estimation.ekf` (same equations, no numpy overhead).

For 4x4 covariances every numpy call (a matmul, ``linalg.solve``, ``eye``) costs
microseconds of dispatch; these kernels do the same arithmetic in loops. The
equations are those of :mod:`sitl_formation.estimation.ekf`, state ``x = [V, psi, x, y]``
(:mod:`sitl_formation.plant.model`)::

    predict:  x^- = fx(x, u, Ts) (heading wrapped),  P^- = sym(A P A^T + Q),  A = df_d/dx (x, u)
    update:   y = z - H x^- (angle rows wrapped),    S = H P^- H^T + R,
              [K^T | S^-1 y] = S^-1 [(P^- H^T)^T | y]  (LU with partial pivoting, as LAPACK's gesv),
              x = x^- + K y (heading wrapped),        P = sym((I - K H) P^- (I - K H)^T + K R K^T),
              NIS = y^T S^-1 y,                       sym(P) = (P + P^T) / 2

``fx`` is the Euler design model ``f_d`` of eq. (2) or one RK4 step of eq. (1)
(:func:`sitl_formation.plant._model_kernels.rk4`). The only differences from the numpy
forms are the order of the sums inside the small matrix products and the
elimination (BLAS and LAPACK order theirs differently), i.e. rounding.

Entry points: :func:`ekf_predict`, :func:`ekf_update` and their batched forms (the
public pure functions of :mod:`~sitl_formation.estimation.ekf` call them),
:func:`own_step` (one predict-then-update of ``OwnStateEKF.step``),
:func:`bank_step` (the predict and update of every track of ``TrackerBank.step``
in one pass) and :func:`predict_constant`. A singular ``S`` is reported
(``ok = False``), not hidden: the callers raise ``numpy.linalg.LinAlgError`` as
``numpy.linalg.solve`` would. Compiled with numpy's error model
(:data:`sitl_formation._jit.jit_numpy_errors`): a division by zero gives inf or
NaN, as in numpy, never ZeroDivisionError; the target model (``u = 0``) divides
by nothing, so a tracked target may stand still.

Imports numba (through :mod:`._jit`), the model's kernels and :mod:`.state` only.

It imports numba (through :mod:`sitl_formation._jit`), the state module and the plant's kernels only.
"""

from __future__ import annotations

import math

import numpy as np

from sitl_formation._jit import jit_numpy_errors as jit
from sitl_formation._state_kernels import wrap_angle
from sitl_formation.plant._model_kernels import rk4
from sitl_formation.state import IPSI, IU1, IU2, IV, IX, IY, NX


@jit
def _jac_a(x, ts, a):  # type: ignore[no-untyped-def]
    """``A = df_d/dx`` (4, 4) of eq. (2) at ``x`` (4,) under ``u = 0``, into ``a``.

    With an input the caller adds ``A[psi, V] = -Ts u2 / V^2``; without one nothing
    divides by ``V`` (a target tracker's speed may be 0).
    """
    v, psi = x[IV], x[IPSI]
    c, s = math.cos(psi), math.sin(psi)
    a[:, :] = 0.0
    for i in range(NX):
        a[i, i] = 1.0
    a[IX, IV] = ts * c
    a[IX, IPSI] = -ts * v * s
    a[IY, IV] = ts * s
    a[IY, IPSI] = ts * v * c


@jit
def _sym_into(p, out):  # type: ignore[no-untyped-def]
    """``out = (p + p^T) / 2`` for square ``p`` (exactly symmetric; the diagonal is ``p``'s)."""
    n = p.shape[0]
    for i in range(n):
        for j in range(n):
            out[i, j] = 0.5 * (p[i, j] + p[j, i])


@jit
def _cov_predict(a, p, q, out, work):  # type: ignore[no-untyped-def]
    """``out = sym(A P A^T + Q)`` for (n, n) matrices, here n = 4 (and 5 for the turn tracker's kernels;
    ``out`` may be ``p``); ``work`` (2, n, n) scratch."""
    n = p.shape[0]
    ap = work[0]
    full = work[1]
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += a[i, k] * p[k, j]
            ap[i, j] = s
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += ap[i, k] * a[j, k]
            full[i, j] = s + q[i, j]
    _sym_into(full, out)


@jit
def _predict_scratch():  # type: ignore[no-untyped-def]
    """Scratch of :func:`_predict_into` (A and two products), allocated once per batch."""
    return np.empty((3, NX, NX))


@jit
def _predict_into(x, p, u1, u2, ts, q, use_rk4, xn, pn, work):  # type: ignore[no-untyped-def]
    """One time update of ``(x (4,), p (4, 4))`` under ``u = [u1, u2]`` into ``xn``, ``pn``.

    ``use_rk4``: the mean by one RK4 step of eq. (1) (``model.rk4_step``), else by
    the Euler ``f_d`` of eq. (2) (written as ``model.f_d``: ``x + Ts f_c``).
    ``work``: :func:`_predict_scratch`.
    """
    a = work[0]
    _jac_a(x, ts, a)
    v, psi = x[IV], x[IPSI]
    a[IPSI, IV] = -ts * u2 / (v * v)
    if use_rk4:
        xn[IV], xn[IPSI], xn[IX], xn[IY] = rk4(v, psi, x[IX], x[IY], u1, u2, ts, 0.0, 0.0, 0.0, 0.0)
    else:
        xn[IV] = v + ts * u1
        xn[IPSI] = psi + ts * (u2 / v)
        xn[IX] = x[IX] + ts * (v * math.cos(psi))
        xn[IY] = x[IY] + ts * (v * math.sin(psi))
    xn[IPSI] = wrap_angle(xn[IPSI])
    _cov_predict(a, p, q, pn, work[1:])


@jit
def _solve_into(a, b):  # type: ignore[no-untyped-def]
    """Solve ``a X = b`` in place (``b`` (m, r) becomes X, ``a`` (m, m) its LU); False if singular.

    Gaussian elimination with partial pivoting (row of the largest ``|a_ik|``), as
    LAPACK's ``getrf``/``getrs`` behind ``numpy.linalg.solve``.
    """
    m = a.shape[0]
    r = b.shape[1]
    for k in range(m):
        piv = k
        big = abs(a[k, k])
        for i in range(k + 1, m):
            if abs(a[i, k]) > big:
                piv = i
                big = abs(a[i, k])
        if big == 0.0:
            return False
        if piv != k:
            for j in range(m):
                a[k, j], a[piv, j] = a[piv, j], a[k, j]
            for j in range(r):
                b[k, j], b[piv, j] = b[piv, j], b[k, j]
        for i in range(k + 1, m):
            f = a[i, k] / a[k, k]
            for j in range(k + 1, m):
                a[i, j] -= f * a[k, j]
            for j in range(r):
                b[i, j] -= f * b[k, j]
    for k in range(m - 1, -1, -1):
        for j in range(r):
            s = b[k, j]
            for i in range(k + 1, m):
                s -= a[k, i] * b[i, j]
            b[k, j] = s / a[k, k]
    return True


@jit
def _update_scratch(m):  # type: ignore[no-untyped-def]
    """Scratch of :func:`_update_into` for an m-row measurement, allocated once per batch:
    ``y``, ``P H^T``, ``S``, ``S^-1 [(P H^T)^T | y]``, ``I - K H``, ``K R``, ``(I - K H) P`` and the sum."""
    return (
        np.empty(m),
        np.empty((NX, m)),
        np.empty((m, m)),
        np.empty((m, NX + 1)),
        np.empty((NX, NX)),
        np.empty((NX, m)),
        np.empty((NX, NX)),
        np.empty((NX, NX)),
    )


@jit
def _update_into(x, p, z, h, r, angle_rows, xn, pn, scratch):  # type: ignore[no-untyped-def]
    """Joseph-form update of ``(x (4,), p (4, 4))`` with ``z (m,) = H x + v``; returns ``(nis, ok)``.

    Writes ``xn``, ``pn`` (which may be ``x``, ``p`` themselves: both are read
    before either is written). ``angle_rows``: rows of ``y`` wrapped to (-pi, pi].
    ``scratch``: :func:`_update_scratch` of ``m``.
    """
    n = NX
    m = h.shape[0]
    y, pht, smat, sol, ikh, kr, ip, full = scratch
    for i in range(m):
        s = 0.0
        for k in range(n):
            s += h[i, k] * x[k]
        y[i] = z[i] - s
    for i in angle_rows:
        y[i] = wrap_angle(y[i])
    # pht: P H^T
    for i in range(n):
        for j in range(m):
            s = 0.0
            for k in range(n):
                s += p[i, k] * h[j, k]
            pht[i, j] = s
    # smat: S = H P H^T + R
    for i in range(m):
        for j in range(m):
            s = 0.0
            for k in range(n):
                s += h[i, k] * pht[k, j]
            smat[i, j] = s + r[i, j]
    # sol: S^-1 [(P H^T)^T | y]: K^T and S^-1 y
    for i in range(m):
        for j in range(n):
            sol[i, j] = pht[j, i]
        sol[i, n] = y[i]
    if not _solve_into(smat, sol):
        return math.nan, False
    nis = 0.0
    for i in range(m):
        nis += y[i] * sol[i, n]
    # ikh: I - K H
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(m):
                s += sol[k, i] * h[k, j]
            ikh[i, j] = (1.0 if i == j else 0.0) - s
    # kr: K R
    for i in range(n):
        for j in range(m):
            s = 0.0
            for k in range(m):
                s += sol[k, i] * r[k, j]
            kr[i, j] = s
    # ip: (I - K H) P
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += ikh[i, k] * p[k, j]
            ip[i, j] = s
    # full: (I - K H) P (I - K H)^T + K R K^T
    for i in range(n):
        for j in range(n):
            s = 0.0
            for k in range(n):
                s += ip[i, k] * ikh[j, k]
            t = 0.0
            for k in range(m):
                t += kr[i, k] * sol[k, j]
            full[i, j] = s + t
    for i in range(n):
        s = 0.0
        for k in range(m):
            s += sol[k, i] * y[k]
        xn[i] = x[i] + s
    xn[IPSI] = wrap_angle(xn[IPSI])
    _sym_into(full, pn)
    return nis, True


# --------------------------------------------------------------------------- entry points


@jit
def ekf_predict(x, p, u, ts, q, use_rk4):  # type: ignore[no-untyped-def]
    """``estimation.ekf_predict`` with ``fx`` = ``model.rk4_step`` (``use_rk4``) or ``model.f_d``."""
    xn = np.empty(NX)
    pn = np.empty((NX, NX))
    _predict_into(x, p, u[IU1], u[IU2], ts, q, use_rk4, xn, pn, _predict_scratch())
    return xn, pn


@jit
def ekf_update(x, p, z, h, r, angle_rows):  # type: ignore[no-untyped-def]
    """``estimation.ekf_update``: ``(x, P, nis, ok)``."""
    xn = np.empty(NX)
    pn = np.empty((NX, NX))
    nis, ok = _update_into(x, p, z, h, r, angle_rows, xn, pn, _update_scratch(h.shape[0]))
    return xn, pn, nis, ok


@jit
def ekf_predict_batch(x, p, u, ts, q):  # type: ignore[no-untyped-def]
    """``estimation.ekf_predict_batch``: ``x`` (M, 4), ``p`` (M, 4, 4), ``u`` (M, 2) or None, ``q`` (1 or M, 4, 4).

    With ``u`` None the Euler step of ``u = 0`` (``A[psi, V] = 0``, no division by ``V``).
    """
    m = x.shape[0]
    xn = np.empty((m, NX))
    pn = np.empty((m, NX, NX))
    work = _predict_scratch()
    a = work[0]
    for i in range(m):
        qi = q[0] if q.shape[0] == 1 else q[i]
        if u is None:
            _jac_a(x[i], ts, a)
            v, psi = x[i, IV], x[i, IPSI]
            xn[i, IV] = v
            xn[i, IPSI] = wrap_angle(psi)
            xn[i, IX] = x[i, IX] + ts * (v * math.cos(psi))
            xn[i, IY] = x[i, IY] + ts * (v * math.sin(psi))
            _cov_predict(a, p[i], qi, pn[i], work[1:])
        else:
            _predict_into(x[i], p[i], u[i, IU1], u[i, IU2], ts, qi, False, xn[i], pn[i], work)
    return xn, pn


@jit
def ekf_update_batch(x, p, z, h, r, angle_rows):  # type: ignore[no-untyped-def]
    """``estimation.ekf_update_batch``: ``x`` (K, 4), ``p`` (K, 4, 4), ``z`` (K, m), ``r`` (1 or K, m, m).

    Returns ``(x, P, nis (K,), ok)``.
    """
    k = x.shape[0]
    xn = np.empty((k, NX))
    pn = np.empty((k, NX, NX))
    nis = np.empty(k)
    scratch = _update_scratch(h.shape[0])
    for i in range(k):
        ri = r[0] if r.shape[0] == 1 else r[i]
        nis[i], ok = _update_into(x[i], p[i], z[i], h, ri, angle_rows, xn[i], pn[i], scratch)
        if not ok:
            return xn, pn, nis, False
    return xn, pn, nis, True


@jit
def own_step(x, p, z, u, ts, q, h, r, angle_rows, use_rk4):  # type: ignore[no-untyped-def]
    """One ``OwnStateEKF`` sample: :func:`ekf_predict` with ``u`` then :func:`ekf_update` with ``z``.

    Returns ``(x, P, nis, ok)``.
    """
    xp = np.empty(NX)
    pp = np.empty((NX, NX))
    _predict_into(x, p, u[IU1], u[IU2], ts, q, use_rk4, xp, pp, _predict_scratch())
    xn = np.empty(NX)
    pn = np.empty((NX, NX))
    nis, ok = _update_into(xp, pp, z, h, r, angle_rows, xn, pn, _update_scratch(h.shape[0]))
    return xn, pn, nis, ok


@jit
def _flip_negative_speed(x, p):  # type: ignore[no-untyped-def]
    """``estimation.flip_negative_speed`` of one track, in place: ``V < 0`` -> ``(-V, psi + pi)``, ``J P J^T``.

    Any state that starts ``[V, psi, ...]`` (the turn tracker's too): ``J = diag(-1, 1, ..., 1)``."""
    if x[IV] < 0.0:
        x[IV] = -x[IV]
        x[IPSI] = wrap_angle(x[IPSI] + np.pi)
        n = p.shape[0]
        for j in range(n):
            p[IV, j] = -p[IV, j]
        for i in range(n):
            p[i, IV] = -p[i, IV]


@jit
def count_stale(t_meas, t_s, drop_s):  # type: ignore[no-untyped-def]
    """How many tracks, last measured at ``t_meas`` (M,), have had no return for ``drop_s`` at ``t_s``."""
    stale = 0
    for i in range(t_meas.shape[0]):
        if not t_s - t_meas[i] < drop_s:
            stale += 1
    return stale


@jit
def bank_step(ids, x, p, t_meas, meas_ids, z, t_s, ts, q, h, r, drop_s, found):  # type: ignore[no-untyped-def]
    """Steps 1, 2 and the drop test of ``TrackerBank.step``, on all M tracks at once, in place.

    ``ids`` (M,) ascending, ``x`` (M, 4), ``p`` (M, 4, 4), ``t_meas`` (M,): the
    tracks; ``meas_ids`` (K,) distinct, ``z`` (K, 2): the radar returns at
    ``t_s``. Every track is predicted one sample under ``u = 0``
    (:func:`ekf_predict_batch`), every track measured now is updated (Joseph
    form, no angle rows), flipped if its speed went negative and stamped
    ``t_meas = t_s``; ``found`` (K,) says which returns belong to a track.
    Returns the number of tracks with ``t_s - t_meas >= drop_s`` (to drop),
    or -1 if some ``S`` was singular.
    """
    m = x.shape[0]
    work = _predict_scratch()
    a = work[0]
    scratch = _update_scratch(h.shape[0])
    no_rows = np.empty(0, dtype=np.int64)
    for i in range(m):
        _jac_a(x[i], ts, a)
        v, psi = x[i, IV], x[i, IPSI]
        x[i, IPSI] = wrap_angle(psi)
        x[i, IX] = x[i, IX] + ts * (v * math.cos(psi))
        x[i, IY] = x[i, IY] + ts * (v * math.sin(psi))
        _cov_predict(a, p[i], q, p[i], work[1:])
    for j in range(meas_ids.shape[0]):
        i = np.searchsorted(ids, meas_ids[j])
        found[j] = i < m and ids[i] == meas_ids[j]
        if not found[j]:
            continue
        _, ok = _update_into(x[i], p[i], z[j], h, r, no_rows, x[i], p[i], scratch)
        if not ok:
            return -1
        _flip_negative_speed(x[i], p[i])
        t_meas[i] = t_s
    return count_stale(t_meas, t_s, drop_s)


@jit
def predict_constant(x, n_steps, ts):  # type: ignore[no-untyped-def]
    """``estimation.predict_constant`` of a batch ``x`` (M, 4): (M, n_steps + 1, 4).

    ``x_k = x_0 + (k Ts) (V cos psi, V sin psi)`` on the position, ``V`` and ``psi`` kept.
    """
    m = x.shape[0]
    out = np.empty((m, n_steps + 1, NX))
    for i in range(m):
        vc = x[i, IV] * math.cos(x[i, IPSI])
        vs = x[i, IV] * math.sin(x[i, IPSI])
        for k in range(n_steps + 1):
            tk = ts * float(k)
            out[i, k, IV] = x[i, IV]
            out[i, k, IPSI] = x[i, IPSI]
            out[i, k, IX] = x[i, IX] + tk * vc
            out[i, k, IY] = x[i, IY] + tk * vs
    return out
