"""A radar tracker for a manoeuvring target: the coordinated-turn (CT) model with an estimated turn rate.

The paper's trackers (:class:`sitl_formation.estimation.ekf.TrackerBank`) fly every target on at constant
speed and heading; a leader in a steady turn is then predicted straight on, and over a 5-s horizon the
prediction of a 3 deg/s turn at 25 m/s ends 16 m off the arc. Here the target's state carries its turn rate,
``x = [V, psi, omega, x, y]`` (m/s, rad clockwise from north, rad/s positive to the right, m north, m east;
indices :data:`JV`, :data:`JPSI`, :data:`JOMEGA`, :data:`JX`, :data:`JY`), and it flies on at constant ``V``
and ``omega``, on the exact arc over a sample (Bar-Shalom, Li and Kirubarajan, *Estimation with Applications
to Tracking and Navigation*, Sec. 11.7)::

    a = omega Ts / 2,   sinc(a) = sin(a) / a
    psi_{k+1} = psi_k + omega_k Ts
    [x, y]_{k+1} = [x, y]_k + V_k Ts sinc(a) [cos(psi_k + a), sin(psi_k + a)]
    V_{k+1} = V_k,  omega_{k+1} = omega_k,   plus  w_k ~ N(0, Q),  Q = diag((Ts q_std)^2)

``q_std`` = [m/s^2, rad/s, rad/s^2, m/s, m/s] (:data:`DEFAULT_TURN_Q_STD`). The measurement is the radar
position, ``z = [x, y] + v``, ``v ~ N(0, r_std^2 I)``; the update is the Joseph form, as for the paper's
trackers. :func:`predict_turn` gives the future over the horizon along the estimated arc, as states
``[V, psi, x, y]`` that the guidance reads like any other prediction.

Start-up. Eq. (10) of the paper, unchanged (:func:`~sitl_formation.estimation.ekf.init_target`: speed and
heading from two positions ``Ts`` apart, the estimate referred to the second), and ``omega = 0`` with
variance ``omega0_std^2``: two points say nothing of a turn. The default start-up covariance is the paper
trackers' diagonal with that entry added.

The arithmetic runs in :mod:`sitl_formation.estimation._turn_kernels`; :func:`ct_step`, :func:`ct_jacobian`
and :func:`ct_predict_update` are the numpy formulations the tests hold the kernels to.

It imports numpy, :mod:`.ekf` (the bank's bookkeeping and the paper's start-up), its kernels, :mod:`.defaults` and
:mod:`sitl_formation.state`: nothing that does I/O, reads a clock or logs.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from sitl_formation._jit import kernel_array
from sitl_formation.estimation import _turn_kernels as _tk
from sitl_formation.estimation import defaults as D
from sitl_formation.estimation.ekf import _TIME_TOL_S, TrackerBank, init_target
from sitl_formation.state import IPSI, IV, IX, IY, NX, FloatArray, IntArray, wrap_angles

JV, JPSI, JOMEGA, JX, JY = 0, 1, 2, 3, 4
"""Indices of the coordinated-turn state ``[V, psi, omega, x, y]``."""
NT = 5
"""Size of the coordinated-turn state."""
TO_STATE = (JV, JPSI, JX, JY)
"""The rows of the CT state that make the paper's state ``[V, psi, x, y]``, in order."""

DEFAULT_TURN_Q_STD = D.TURN_Q_STD
"""Default CT process-noise std ``q_std`` = [m/s^2, rad/s, rad/s^2, m/s, m/s] (:mod:`.defaults`)."""
DEFAULT_OMEGA0_STD = D.OMEGA0_STD_RAD_S
"""Std (rad/s) of the turn rate of a new track, which starts at 0."""

_SMALL_A = 1e-4  # as in the kernels: below it the sinc is its series


def _sinc(a: FloatArray) -> tuple[FloatArray, FloatArray]:
    """``(sin(a) / a, d/da sin(a) / a)`` elementwise; the Taylor series for ``|a| < 1e-4``."""
    a = np.asarray(a, dtype=np.float64)
    small = np.abs(a) < _SMALL_A
    safe = np.where(small, 1.0, a)
    g = np.where(small, 1.0 - a**2 / 6.0 + a**4 / 120.0, np.sin(safe) / safe)
    dg = np.where(small, -a / 3.0 + a**3 / 30.0, (safe * np.cos(safe) - np.sin(safe)) / safe**2)
    return g, dg


def ct_step(x: FloatArray, ts: float) -> FloatArray:
    """One coordinated-turn step of ``x`` (5,) over ``ts`` s, heading wrapped (the module's equations)."""
    x = np.asarray(x, dtype=np.float64)
    a = 0.5 * x[JOMEGA] * ts
    g, _ = _sinc(a)
    out = x.copy()
    out[JPSI] = wrap_angles(x[JPSI] + x[JOMEGA] * ts)
    out[JX] = x[JX] + x[JV] * ts * np.cos(x[JPSI] + a) * g
    out[JY] = x[JY] + x[JV] * ts * np.sin(x[JPSI] + a) * g
    return out


def ct_jacobian(x: FloatArray, ts: float) -> FloatArray:
    """``F = d ct_step / dx`` (5, 5) at ``x`` (5,)."""
    x = np.asarray(x, dtype=np.float64)
    v, psi, om = x[JV], x[JPSI], x[JOMEGA]
    a = 0.5 * om * ts
    g, dg = _sinc(a)
    c, s = np.cos(psi + a), np.sin(psi + a)
    f = np.eye(NT)
    f[JPSI, JOMEGA] = ts
    f[JX, JV] = ts * c * g
    f[JX, JPSI] = -v * ts * s * g
    f[JX, JOMEGA] = v * ts * 0.5 * ts * (-s * g + c * dg)
    f[JY, JV] = ts * s * g
    f[JY, JPSI] = v * ts * c * g
    f[JY, JOMEGA] = v * ts * 0.5 * ts * (c * g + s * dg)
    return f


def ct_predict_update(
    x: FloatArray, P: FloatArray, z: FloatArray | None, ts: float, Q: FloatArray, R: FloatArray
) -> tuple[FloatArray, FloatArray, float | None]:
    """One sample of the CT filter in numpy: predict, then (if ``z`` (2,) is given) the Joseph update.

    ``x`` (5,), ``P`` (5, 5), ``Q`` (5, 5), ``R`` (2, 2). Returns ``(x, P, nis)``, ``nis`` None without
    ``z``. The reference formulation of :func:`sitl_formation.estimation._turn_kernels.bank_step`.
    """
    f = ct_jacobian(x, ts)
    xp = ct_step(x, ts)
    pp = f @ P @ f.T + Q
    pp = 0.5 * (pp + pp.T)
    if z is None:
        return xp, pp, None
    h = np.zeros((2, NT))
    h[0, JX] = h[1, JY] = 1.0
    y = np.asarray(z, dtype=np.float64) - h @ xp
    s = h @ pp @ h.T + R
    k = np.linalg.solve(s, h @ pp).T
    ikh = np.eye(NT) - k @ h
    xn = xp + k @ y
    xn[JPSI] = wrap_angles(xn[JPSI])
    pn = ikh @ pp @ ikh.T + k @ R @ k.T
    return xn, 0.5 * (pn + pn.T), float(y @ np.linalg.solve(s, y))


def to_state(x: FloatArray) -> FloatArray:
    """The paper's state ``[V, psi, x, y]`` (..., 4) of CT states ``x`` (..., 5)."""
    out: FloatArray = np.asarray(x, dtype=np.float64)[..., list(TO_STATE)]
    return out


def predict_turn(x: FloatArray, n_steps: int, ts: float) -> FloatArray:
    """Future of a tracked target along its estimated arc: states ``[V, psi, x, y]``.

    Constant ``V`` and ``omega`` from the CT state ``x`` (5,) (or a batch (M, 5)): ``psi_k = psi + omega k
    Ts`` and the position on the exact arc, ``p_k = p_0 + V k Ts sinc(a_k) [cos(psi + a_k), sin(psi + a_k)]``
    with ``a_k = omega k Ts / 2`` (``omega = 0``: the straight line of ``ekf.predict_constant``). Returns
    (n_steps + 1, 4), or (M, n_steps + 1, 4); row 0 is the estimate now.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1:] != (NT,) or n_steps < 0:
        raise ValueError(f"x must have shape (..., 5) and n_steps >= 0, got {x.shape}, {n_steps}")
    out: FloatArray = _tk.predict_turn(kernel_array(x.reshape(-1, NT)), int(n_steps), float(ts))
    return out.reshape(x.shape[:-1] + (n_steps + 1, NX))


class TurnTrackerBank(TrackerBank):
    """One coordinated-turn EKF per radar target, batched over targets (the module docstring).

    The same bookkeeping as :class:`~sitl_formation.estimation.ekf.TrackerBank` (a track starts at the
    second return of an id, eq. (10) with ``omega = 0``, and is dropped ``drop_after_s`` after its last
    return); the state is ``[V, psi, omega, x, y]`` and ``q_std`` has 5 entries
    (:data:`DEFAULT_TURN_Q_STD`). ``p0_lambda``: ``P(0)`` as ``lambda I`` or a (5,) diagonal; by default
    ``[2 r^2/ts^2, pi^2, omega0_std^2, r^2, r^2]``. :attr:`nis` holds the NIS of each return of the last
    step (NaN for a return without a track yet), for consistency checks.
    """

    _nstate = NT

    def __init__(
        self,
        ts: float,
        q_std: FloatArray | Sequence[float] = DEFAULT_TURN_Q_STD,
        r_std: float = 10.0,
        p0_lambda: float | FloatArray | None = None,
        drop_after_s: float = 1.0,
    ) -> None:
        super().__init__(ts, q_std, r_std, p0_lambda, drop_after_s)
        self.nis: FloatArray = np.empty(0)
        """NIS (K,) of the last step's returns, in their order (chi-square with 2 dof if consistent)."""

    @staticmethod
    def _default_p0(r_std: float, ts: float) -> FloatArray:
        return np.array([2.0 * r_std**2 / ts**2, np.pi**2, DEFAULT_OMEGA0_STD**2, r_std**2, r_std**2])

    @staticmethod
    def _check_p0(p0_lambda: float | FloatArray) -> None:
        p0 = np.asarray(p0_lambda, dtype=np.float64)
        if p0.shape not in ((), (NT,)) or not (np.all(np.isfinite(p0)) and np.all(p0 > 0.0)):
            raise ValueError(
                f"TurnTrackerBank.p0_lambda must be finite and > 0, a scalar or 5 values, got {p0_lambda!r}"
            )

    def _start(self, z0: FloatArray, z1: FloatArray, dt: FloatArray) -> tuple[FloatArray, ...]:
        x4, _ = init_target(z0, z1, dt, 1.0)
        x = np.zeros((x4.shape[0], NT))
        x[:, JV], x[:, JPSI], x[:, JX], x[:, JY] = x4[:, IV], x4[:, IPSI], x4[:, IX], x4[:, IY]
        p0 = np.diag(np.broadcast_to(np.asarray(self._p0, dtype=np.float64), (NT,)).astype(np.float64))
        return x, np.broadcast_to(p0, (x.shape[0], NT, NT)).copy()

    def _kernel_step(self, ids: IntArray, z: FloatArray, live: NDArray[np.bool_]) -> int:
        self.nis = np.empty(ids.shape[0])
        drop = self._drop - _TIME_TOL_S
        return int(_tk.bank_step(*self._tracks(), ids, z, self._t, self._ts, self._q, self._r, drop, live, self.nis))
