"""A radar tracker that knows a leader flies straight most of the time: an IMM of a straight and a turning model.

The coordinated-turn tracker (:mod:`sitl_formation.estimation.turn`) lets the turn rate wander all the
time, so in straight flight its heading wanders too (2-3 deg RMS on the paper's leader with the 10 m
radar), and a slot 70 m to the side of the leader moves with it; when a turn ends it goes on turning for
seconds. Here two models of the same state ``x = [V, psi, omega, x, y]`` run side by side in an interacting
multiple model (IMM) filter (Bar-Shalom, Li and Kirubarajan, *Estimation with Applications to Tracking and
Navigation*, Sec. 11.6.6; Blom and Bar-Shalom 1988):

* model 0, *straight*: ``omega`` held at 0, without turn-rate noise (a constant-velocity target);
* model 1, *turn*: the coordinated turn with process noise ``q_std`` (by default the turn tracker's,
  :data:`~sitl_formation.estimation.turn.DEFAULT_TURN_Q_STD`);

switching between them with the probabilities ``switch`` per sample (:data:`DEFAULT_IMM_SWITCH`: into a turn
0.005, out of one 0.002, mean sojourns of 20 s and 50 s at 10 Hz). What the guidance reads is their mixture, moment-matched (:meth:`estimate`), predicted
along its arc by :func:`~sitl_formation.estimation.turn.predict_turn` like the turn tracker's. Measured on the
paper's leader path with 10 m radar, eight seeds (``bench/bench_radar.py`` has the closed loop): the
heading error in straight flight drops from 2.1 to 1.1 deg RMS, the error of a slot 70 m away in the 10 s
after a turn ends from 5.9 to 5.0 m; in the steady turn it is the same (2.6 m), in the 10 s after a turn
starts worse (4.8 -> 5.3 m): the straight model is believed a little longer.

Start-up: as the turn tracker (eq. (10), ``omega = 0``), both models alike, ``mu = (1/2, 1/2)``.
:func:`imm_cycle` is the numpy formulation of one cycle that the tests hold the kernel
(:mod:`sitl_formation.estimation._imm_kernels`) to.

It imports numpy, the turn tracker it extends, its kernels and :mod:`.defaults`: nothing that does I/O, reads
a clock or logs.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np
from numpy.typing import NDArray

from sitl_formation.estimation import _imm_kernels as _ik
from sitl_formation.estimation import defaults as D
from sitl_formation.estimation.ekf import _TIME_TOL_S
from sitl_formation.estimation.turn import (
    DEFAULT_TURN_Q_STD,
    JOMEGA,
    JPSI,
    JX,
    JY,
    NT,
    TurnTrackerBank,
    ct_predict_update,
)
from sitl_formation.state import FloatArray, IntArray, wrap_angles

DEFAULT_IMM_SWITCH = D.IMM_SWITCH
"""Probabilities per radar sample of going from straight flight into a turn and from a turn into straight
flight."""
STRAIGHT_MODEL, TURN_MODEL = 0, 1
"""Indices of the two models in :meth:`IMMTrackerBank.model_probabilities`."""


def model_noise(q_std: FloatArray | Sequence[float], ts: float) -> FloatArray:
    """The two models' process noise (2, 5, 5): ``diag((ts q_std)^2)``, the straight one without ``omega``."""
    q = np.diag((ts * np.asarray(q_std, dtype=np.float64)) ** 2)
    straight = q.copy()
    straight[JOMEGA, JOMEGA] = 0.0
    return np.stack([straight, q])


def switching(switch: tuple[float, float] | Sequence[float]) -> FloatArray:
    """``T`` (2, 2): ``T[i, j]`` the probability of model ``j`` after ``i`` one sample on, from ``switch`` =
    (straight to turn, turn to straight)."""
    into, out = (float(v) for v in switch)
    return np.array([[1.0 - into, into], [out, 1.0 - out]])


def _wrapped(d: FloatArray) -> FloatArray:
    out = np.array(d, dtype=np.float64)
    out[..., JPSI] = wrap_angles(out[..., JPSI])
    return out


def mixture(xm: FloatArray, pm: FloatArray, w: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Moment-matched ``(x (5,), P (5, 5))`` of the models ``xm`` (2, 5), ``pm`` (2, 5, 5) weighed by ``w``
    (2,), heading differences wrapped (about the turning model's heading, then wrapped)."""
    d = _wrapped(xm - xm[TURN_MODEL])
    x = xm[TURN_MODEL] + w @ d
    e = _wrapped(xm - x)
    p = np.einsum("i,iab->ab", w, pm) + np.einsum("i,ia,ib->ab", w, e, e)
    return _wrapped(x), p


def imm_cycle(
    xm: FloatArray,
    pm: FloatArray,
    mu: FloatArray,
    z: FloatArray | None,
    ts: float,
    q: FloatArray,
    trans: FloatArray,
    r: FloatArray,
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """One IMM cycle of one track in numpy (the module doc of :mod:`._imm_kernels`): mix, filter each model
    (``z`` (2,) or None), reweigh. Returns the new ``(xm (2, 5), pm (2, 5, 5), mu (2,))``."""
    c = trans.T @ mu
    xs, ps = [], []
    for j in range(2):
        w = trans[:, j] * mu / c[j]
        x0, p0 = mixture(xm, pm, w)
        if j == STRAIGHT_MODEL:
            x0[JOMEGA] = 0.0
            p0[JOMEGA, :] = 0.0
            p0[:, JOMEGA] = 0.0
        xs.append(x0)
        ps.append(p0)
    new_x, new_p, like = np.empty((2, NT)), np.empty((2, NT, NT)), np.empty(2)
    for j in range(2):
        xp, pp, _ = ct_predict_update(xs[j], ps[j], None, ts, q[j], r)
        if z is None:
            new_x[j], new_p[j] = xp, pp
            continue
        s = pp[np.ix_([JX, JY], [JX, JY])] + r
        y = np.asarray(z, dtype=np.float64) - xp[[JX, JY]]
        like[j] = np.exp(-0.5 * y @ np.linalg.solve(s, y)) / (2.0 * np.pi * np.sqrt(np.linalg.det(s)))
        xn, pn, _ = ct_predict_update(xs[j], ps[j], z, ts, q[j], r)
        if xn[0] < 0.0:  # the speed flip of every tracker
            xn[0], xn[JPSI] = -xn[0], float(wrap_angles(xn[JPSI] + np.pi))
            flip = np.eye(NT)
            flip[0, 0] = -1.0
            pn = flip @ pn @ flip
        new_x[j], new_p[j] = xn, pn
    mu_new = c if z is None else c * like / float(c @ like)
    return new_x, new_p, mu_new


class IMMTrackerBank(TurnTrackerBank):
    """One straight/turn IMM per radar target, batched over targets (the module docstring).

    The bookkeeping of :class:`~sitl_formation.estimation.ekf.TrackerBank` (a track starts at the second
    return of an id and is dropped ``drop_after_s`` after its last return); :meth:`estimate` and
    :meth:`states` give the models' mixture ``[V, psi, omega, x, y]``, as the turn tracker's. ``q_std``: the
    turning model's process noise (5 values); ``switch``: the probabilities per sample of going into a turn and
    out of one, each in (0, 1). :attr:`nis` holds the NIS of each return of the last step against the mixture's prediction.
    """

    _per_track = (*TurnTrackerBank._per_track, "_xm", "_pm", "_mu")

    def __init__(
        self,
        ts: float,
        q_std: FloatArray | Sequence[float] = DEFAULT_TURN_Q_STD,
        r_std: float = 10.0,
        p0_lambda: float | FloatArray | None = None,
        drop_after_s: float = 1.0,
        switch: tuple[float, float] = DEFAULT_IMM_SWITCH,
    ) -> None:
        super().__init__(ts, q_std, r_std, p0_lambda, drop_after_s)
        if len(switch) != 2 or not all(0.0 < v < 1.0 for v in switch):
            raise ValueError(f"IMMTrackerBank.switch must be 2 probabilities in (0, 1), got {switch!r}")
        self._qm = model_noise(q_std, self._ts)
        self._trans = switching(switch)
        self._xm: FloatArray = np.empty((0, 2, NT))
        self._pm: FloatArray = np.empty((0, 2, NT, NT))
        self._mu: FloatArray = np.empty((0, 2))

    def model_probabilities(self, sysid: int) -> FloatArray | None:
        """``mu`` (2,) of target ``sysid``: the probabilities of the straight and the turning model, or None."""
        i = self._row(sysid)
        if i is None:
            return None
        mu: FloatArray = self._mu[i].copy()
        return mu

    def _start(self, z0: FloatArray, z1: FloatArray, dt: FloatArray) -> tuple[FloatArray, ...]:
        x, p = super()._start(z0, z1, dt)  # omega = 0: the straight model's state as it is
        k, nm = x.shape[0], self._qm.shape[0]
        xm = np.repeat(x[:, None, :], nm, axis=1)
        pm = np.repeat(p[:, None, :, :], nm, axis=1)
        return x, p, xm, pm, np.full((k, nm), 1.0 / nm)

    def _kernel_step(self, ids: IntArray, z: FloatArray, live: NDArray[np.bool_]) -> int:
        self.nis = np.empty(ids.shape[0])
        drop = self._drop - _TIME_TOL_S
        return int(
            _ik.imm_bank_step(
                self._ids, self._x, self._p, self._xm, self._pm, self._mu, self._t_meas,
                ids, z, self._t, self._ts, self._qm, self._trans, self._r, drop, live, self.nis,
            )
        )  # fmt: skip
