"""numba kernels of the IMM radar tracker of :mod:`sitl_formation.estimation.imm`.

Two models of one target, ``x = [V, psi, omega, x, y]`` each (the coordinated-turn state of
:mod:`~sitl_formation.estimation._turn_kernels`): model 0 flies straight (``omega`` held at 0, no turn-rate
noise), model 1 is the coordinated turn. One cycle of a track, with ``T[i, j]`` the probability of going
from model ``i`` to ``j`` in a sample and ``mu`` the model probabilities (Bar-Shalom, Li and Kirubarajan,
*Estimation with Applications to Tracking and Navigation*, Sec. 11.6.6)::

    mix:      c_j = sum_i T[i, j] mu_i,   w_ij = T[i, j] mu_i / c_j,
              x0_j = x_j + sum_i w_ij (x_i - x_j),   P0_j = sum_i w_ij (P_i + d_ij d_ij^T),  d_ij = x_i - x0_j
              (heading differences wrapped); model 0 then gets omega = 0 and no omega variance
    filter:   each model predicts and updates as the turn tracker does (its own Q)
    weigh:    mu_j = c_j L_j / sum_k c_k L_k,   L_j = N(y_j; 0, S_j)   (c_j without a return)
    combine:  x = sum_j mu_j x_j,  P = sum_j mu_j (P_j + e_j e_j^T),  e_j = x_j - x   (what the guidance reads)

The NIS of a return is taken against the moment-matched prediction of both models (the predicted position
``sum_j c_j H x_j^-`` and its ``S``), the quantity a consistency test of an IMM checks.

It imports numba (through :mod:`sitl_formation._jit`) and the kernels of the turn tracker and the paper's
trackers it is made of.
"""

from __future__ import annotations

import math

import numpy as np

from sitl_formation._jit import jit_numpy_errors as jit
from sitl_formation._state_kernels import wrap_angle
from sitl_formation.estimation._ekf_kernels import _cov_predict, _flip_negative_speed, count_stale
from sitl_formation.estimation._turn_kernels import _mean_jac, _update

_NT = 5
_JPSI, _JOMEGA, _JX, _JY = 1, 2, 3, 4
_LOG_2PI = math.log(2.0 * math.pi)


@jit
def _moment_match(xm, pm, w, ref, x, p, d):  # type: ignore[no-untyped-def]
    """``x`` (5,), ``p`` (5, 5): the models ``xm`` (n, 5), ``pm`` (n, 5, 5) weighed by ``w`` (n,), moment-matched,
    heading differences wrapped about model ``ref``'s; ``d`` (5,) scratch. The mixing step and the output of
    the module doc are both this, with other weights."""
    nm = w.shape[0]
    for k in range(_NT):
        x[k] = xm[ref, k]
    for i in range(nm):
        for k in range(_NT):
            dk = xm[i, k] - xm[ref, k]
            if k == _JPSI:
                dk = wrap_angle(dk)
            x[k] += w[i] * dk
    x[_JPSI] = wrap_angle(x[_JPSI])
    p[:, :] = 0.0
    for i in range(nm):
        for k in range(_NT):
            dk = xm[i, k] - x[k]
            d[k] = wrap_angle(dk) if k == _JPSI else dk
        for a in range(_NT):
            for b in range(_NT):
                p[a, b] += w[i] * (pm[i, a, b] + d[a] * d[b])


@jit
def _mix(xm, pm, mu, trans, out_x, out_p, c, w, d):  # type: ignore[no-untyped-def]
    """The mixing step of one track: ``out_x`` (n, 5), ``out_p`` (n, 5, 5) from the n models ``xm``, ``pm``
    and their probabilities ``mu`` (n,); ``c`` (n,) gets the predicted model probabilities; ``w`` (n,) and
    ``d`` (5,) scratch."""
    nm = mu.shape[0]
    for j in range(nm):
        cj = 0.0
        for i in range(nm):
            cj += trans[i, j] * mu[i]
        c[j] = cj
    for j in range(nm):
        for i in range(nm):
            w[i] = trans[i, j] * mu[i] / c[j]
        _moment_match(xm, pm, w, j, out_x[j], out_p[j], d)


@jit
def imm_bank_step(  # type: ignore[no-untyped-def]
    ids, x, p, xm, pm, mu, t_meas, meas_ids, z, t_s, ts, q, trans, r, drop_s, found, nis
):
    """Steps 1, 2 and the drop test of ``IMMTrackerBank.step`` on all M tracks at once, in place.

    ``ids`` (M,) ascending; per track the n models ``xm`` (M, n, 5), ``pm`` (M, n, 5, 5), their
    probabilities ``mu`` (M, n) and the combined estimate ``x`` (M, 5), ``p`` (M, 5, 5); ``t_meas`` (M,).
    ``q`` (n, 5, 5) the models' process noise (model 0 is the straight one), ``trans`` (n, n) the switching
    probabilities per sample, ``r`` (2, 2).
    ``meas_ids`` (K,) distinct, ``z`` (K, 2): the radar returns at ``t_s``. Every track is mixed and
    predicted; a track measured now is updated in both models, reweighed, flipped where a model's speed
    went negative and stamped ``t_meas = t_s``; every track is then combined into ``x``, ``p``. ``found``
    (K,) says which returns belong to a track and ``nis`` (K,) gets their NIS (NaN for the others). Returns
    the number of tracks with ``t_s - t_meas >= drop_s``, or -1 if some ``S`` was singular.
    """
    m = x.shape[0]
    nm = q.shape[0]
    f = np.empty((_NT, _NT))
    xn = np.empty(_NT)
    work = np.empty((3, _NT, _NT))
    mx = np.empty((nm, _NT))
    mp = np.empty((nm, _NT, _NT))
    c = np.empty(nm)
    w = np.empty(nm)
    d = np.empty(_NT)
    logl = np.empty(nm)
    row = np.full(m, -1, dtype=np.int64)  # the return of each track, if any
    for j in range(meas_ids.shape[0]):
        nis[j] = math.nan
        i = np.searchsorted(ids, meas_ids[j])
        found[j] = i < m and ids[i] == meas_ids[j]
        if found[j]:
            row[i] = j
    for i in range(m):
        _mix(xm[i], pm[i], mu[i], trans, mx, mp, c, w, d)
        mx[0, _JOMEGA] = 0.0  # the straight model: no turn, and no doubt about it
        for k in range(_NT):
            mp[0, _JOMEGA, k] = 0.0
            mp[0, k, _JOMEGA] = 0.0
        for j in range(nm):
            _mean_jac(mx[j], ts, xn, f)
            xm[i, j, :] = xn
            _cov_predict(f, mp[j], q[j], pm[i, j], work)
        jz = row[i]
        if jz < 0:
            for j in range(nm):
                mu[i, j] = c[j]
        else:
            zx, zy = z[jz, 0], z[jz, 1]
            # the NIS against the mixture's prediction (module doc)
            hx, hy = 0.0, 0.0
            for j in range(nm):
                hx += c[j] * xm[i, j, _JX]
                hy += c[j] * xm[i, j, _JY]
            s00, s01, s11 = r[0, 0], r[0, 1], r[1, 1]
            for j in range(nm):
                ex, ey = xm[i, j, _JX] - hx, xm[i, j, _JY] - hy
                s00 += c[j] * (pm[i, j, _JX, _JX] + ex * ex)
                s01 += c[j] * (pm[i, j, _JX, _JY] + ex * ey)
                s11 += c[j] * (pm[i, j, _JY, _JY] + ey * ey)
            det = s00 * s11 - s01 * s01
            if det <= 0.0 or not math.isfinite(det):
                return -1
            y0, y1 = zx - hx, zy - hy
            nis[jz] = (s11 * y0 * y0 - 2.0 * s01 * y0 * y1 + s00 * y1 * y1) / det
            top = -math.inf
            for j in range(nm):
                nj, dj, ok = _update(xm[i, j], pm[i, j], zx, zy, r, work)
                if not ok or dj <= 0.0:
                    return -1
                _flip_negative_speed(xm[i, j], pm[i, j])
                logl[j] = math.log(c[j]) - 0.5 * (nj + _LOG_2PI * 2.0 + math.log(dj)) if c[j] > 0.0 else -math.inf
                top = max(top, logl[j])
            tot = 0.0
            for j in range(nm):
                mu[i, j] = math.exp(logl[j] - top)
                tot += mu[i, j]
            for j in range(nm):
                mu[i, j] /= tot
            t_meas[i] = t_s
        _moment_match(xm[i], pm[i], mu[i], nm - 1, x[i], p[i], d)
    return count_stale(t_meas, t_s, drop_s)
