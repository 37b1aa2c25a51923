"""Extended Kalman filters: each vehicle's own state and a bank of radar target trackers.

The paper (Sec. IV.C-D) gives every UAV one EKF for its own state and, once the
links are down, one more EKF per vehicle in radar range. All of them run on the
model of eq. (1)-(2) (:mod:`sitl_formation.plant.model`, state ``x = [V, psi, x, y]``:
m/s, rad clockwise from north, metres north, metres east)::

    x_{k+1} = f_d(x_k, u_k) + w_k,   w_k = Ts w(t) ~ N(0, Q),  Q = diag((Ts w_std)^2)
    z_k     = H x_k + v_k,           v_k ~ N(0, R)

Every sensor we have is linear in the state (:mod:`sitl_formation.plant.sensors`), so the
update takes a matrix ``H``; only the prediction is linearized,
``A_k = df_d/dx (x_k, u_k)`` (:func:`sitl_formation.plant.model.jac_f_d`).

Predict (time update)::

    x^-_{k+1} = fx(x_k, u_k),   P^-_{k+1} = A_k P_k A_k^T + Q

where the mean step ``fx`` is the Euler ``f_d`` itself for the radar targets
(with ``u = 0`` it is exact: a straight line at constant speed) and, by default,
one RK4 step of eq. (1) for the own state, which turns (see :class:`OwnStateEKF`).

Update (measurement update, Joseph form)::

    y = z - H x^-  (angle rows wrapped to (-pi, pi]),   S = H P^- H^T + R
    K = P^- H^T S^-1,   x = x^- + K y,   P = (I - K H) P^- (I - K H)^T + K R K^T
    NIS = y^T S^-1 y  (chi-square with dim(z) degrees of freedom if the filter is consistent)

Start-up, eq. (7)-(10): the filter waits for two measurements ``z(0)``, ``z(1)``
taken ``Ts`` apart and starts from their midpoint (eq. (9), own state) or from their
difference (eq. (10), a radar target), with ``P(0) = lambda I``. The midpoint is an
estimate of the state at the middle time ``(t0 + t1)/2``; the functions here advance
it half a sample with the design model so that **the initialized estimate refers to
t1**, the time of the second measurement, and the next call is an ordinary
predict-then-update to ``t1 + Ts``.

Everything here is pure numerics: no I/O, no clock (time is passed in), no randomness.
The filters exist as pure functions (``ekf_predict``, ``ekf_update`` and their
batched forms over a leading target axis) and as thin classes holding state
(:class:`OwnStateEKF`, :class:`TrackerBank`). The arithmetic on the 4-vectors and
4x4 covariances runs in the numba kernels of :mod:`sitl_formation.estimation._ekf_kernels`
(the same equations, written as loops: numpy's per-call overhead on arrays this
small was most of a vehicle's tick); the pure functions call them too, so the
classes and the pure functions agree to the last bit.

It imports numpy, the model and its kernels and :mod:`.state`: nothing that does I/O, reads a clock or logs,
and nothing of transport, analysis or the command line.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import numpy as np
from numpy.typing import NDArray

from sitl_formation._jit import kernel_array
from sitl_formation.estimation import _ekf_kernels as _ek
from sitl_formation.estimation import defaults as D
from sitl_formation.plant.model import f_d, rk4_step
from sitl_formation.state import IPSI, IU1, IU2, IV, IX, IY, NX, FloatArray, IntArray
from sitl_formation.state import wrap_angles as wrap_angles

StepFn = Callable[[FloatArray, FloatArray, float], FloatArray]
"""Mean propagation over one sample, ``x_{k+1} = fx(x_k, u_k, Ts)`` (like ``model.f_d``)."""

DEFAULT_TARGET_Q_STD = D.CONSTANT_Q_STD
"""Default target process-noise std ``q_std`` = [m/s^2, rad/s, m/s, m/s] for the
constant-speed, constant-heading target model (u = 0), with the paper's 10 m radar
at 10 Hz. A manoeuvre the model leaves out shows up as a lag: a steady 3 deg/s turn
at 20 m/s is a 1 m/s^2 lateral acceleration, and with ``q_std = [1, 0.06, ...]`` the
position then lags by about 10 m (no better than the raw radar). With these values a
1 m/s^2 acceleration or a 3 deg/s turn is tracked to about 4-5 m position RMS, a
straight line to about 3.5 m, and the NEES stays near its 4-dof mean (2 on a straight
line, where the model's noise is pessimistic; 4-5 in the manoeuvres). Position
noise (the last two) barely matters; heading noise acts as ``V q_psi`` lateral
acceleration, so it should grow for slower targets."""

_TIME_TOL_S = 1e-6
"""Slack on sim-time comparisons (sample times are multiples of Ts in float)."""


def _f64(a: object) -> FloatArray:
    """``a`` as a C-contiguous, writeable float64 array (no copy if it is one): what the kernels take."""
    return kernel_array(a)


def _rows(angle_rows: Sequence[int]) -> IntArray:
    return np.array(angle_rows, dtype=np.int64).reshape(-1)


def _check_shapes(**arrays: tuple[FloatArray, tuple[int | None, ...]]) -> None:
    """Raise ValueError unless every array has its shape (None: any length on that axis)."""
    for name, (arr, shape) in arrays.items():
        if arr.shape == shape:
            continue
        if arr.ndim != len(shape) or any(n is not None and d != n for d, n in zip(arr.shape, shape, strict=True)):
            want = "(" + ", ".join("*" if n is None else str(n) for n in shape) + ")"
            raise ValueError(f"{name} must have shape {want}, got {arr.shape}")


def _singular() -> np.linalg.LinAlgError:
    return np.linalg.LinAlgError("Singular matrix: the innovation covariance S = H P H^T + R")


def initial_cov(p0_lambda: float | FloatArray) -> FloatArray:
    """``P(0)``: ``lambda I`` (after eq. (10)) for a scalar, ``diag(p0)`` for shape (4,).

    Units are those of the state squared ((m/s)^2, rad^2, m^2, m^2). Every entry must
    be finite and > 0 so that ``P(0)`` is positive-definite.
    """
    p0 = np.asarray(p0_lambda, dtype=np.float64)
    if p0.shape not in ((), (NX,)):
        raise ValueError(f"p0_lambda must be a scalar or have shape (4,), got {p0.shape}")
    if not (np.all(np.isfinite(p0)) and np.all(p0 > 0.0)):
        raise ValueError(f"p0_lambda must be finite and > 0, got {p0_lambda!r}")
    return np.diag(np.broadcast_to(p0, (NX,)).astype(np.float64))


def process_noise_cov(w_std: FloatArray | Sequence[float], ts: float) -> FloatArray:
    """``Q = diag((Ts w_std)^2)``, shape (4, 4), since ``w_k = Ts w(t)`` (eq. (2)).

    ``w_std`` (4,) is the std of the continuous-time noise ``w(t)`` of eq. (1), held
    over a sample: [m/s^2, rad/s, m/s, m/s]; ``Q`` is in the state units squared.
    """
    w = np.asarray(w_std, dtype=np.float64)
    if w.shape != (NX,):
        raise ValueError(f"w_std must have shape (4,), got {w.shape}")
    if not (np.all(np.isfinite(w)) and np.all(w >= 0.0)):
        raise ValueError(f"w_std must be finite and >= 0, got {w_std!r}")
    if not ts > 0.0:
        raise ValueError(f"ts must be > 0, got {ts!r}")
    return np.diag((ts * w) ** 2)


# --------------------------------------------------------------------------- pure EKF


def ekf_predict(
    x: FloatArray,
    P: FloatArray,
    u: FloatArray,
    ts: float,
    Q: FloatArray,
    fx: StepFn = f_d,
) -> tuple[FloatArray, FloatArray]:
    """EKF time update on the design model of eq. (2).

    ``x^- = fx(x, u, Ts)`` (heading wrapped to (-pi, pi]) and
    ``P^- = A P A^T + Q`` with ``A = df_d/dx (x, u)`` (:func:`model.jac_f_d`).
    ``fx`` propagates the mean: the Euler design model ``f_d`` of eq. (2) by default,
    or :func:`model.rk4_step` to integrate eq. (1) over the sample as the plant does
    (see :class:`OwnStateEKF` for why the own filter uses that). Shapes: ``x`` (4,),
    ``P`` (4, 4), ``u`` (2,) = [u1 m/s^2, u2 m/s^2], ``Q`` (4, 4); ``ts`` in seconds.
    """
    xa, pa, ua, qa = _f64(x), _f64(P), _f64(u), _f64(Q)
    _check_shapes(x=(xa, (NX,)), P=(pa, (NX, NX)), u=(ua, (2,)), Q=(qa, (NX, NX)))
    xn, pn = _ek.ekf_predict(xa, pa, ua, float(ts), qa, fx is rk4_step)
    if fx is not f_d and fx is not rk4_step:  # another mean step: its mean, the same covariance
        xn = np.array(fx(x, u, ts), dtype=np.float64)
        xn[IPSI] = wrap_angles(xn[IPSI])
    return xn, pn


def ekf_update(
    x: FloatArray,
    P: FloatArray,
    z: FloatArray,
    H: FloatArray,
    R: FloatArray,
    angle_rows: Sequence[int] = (),
) -> tuple[FloatArray, FloatArray, float]:
    """EKF measurement update for a linear measurement ``z = H x + v``, Joseph form.

    Returns ``(x, P, nis)``. The innovation ``y = z - H x`` is wrapped to (-pi, pi] on
    the rows ``angle_rows`` (e.g. ``(IPSI,)`` for the own heading) and the updated
    heading is wrapped too. ``nis = y^T S^-1 y`` with ``S = H P H^T + R``.
    Shapes: ``x`` (4,), ``P`` (4, 4), ``z`` (m,), ``H`` (m, 4), ``R`` (m, m).
    """
    xa, pa, za, ha, ra = _f64(x), _f64(P), _f64(z), _f64(H), _f64(R)
    m = za.shape[0]
    _check_shapes(x=(xa, (NX,)), P=(pa, (NX, NX)), z=(za, (None,)), H=(ha, (m, NX)), R=(ra, (m, m)))
    xn, pn, nis, ok = _ek.ekf_update(xa, pa, za, ha, ra, _rows(angle_rows))
    if not ok:
        raise _singular()
    return xn, pn, float(nis)


def ekf_predict_batch(
    x: FloatArray, P: FloatArray, u: FloatArray | None, ts: float, Q: FloatArray
) -> tuple[FloatArray, FloatArray]:
    """:func:`ekf_predict` for M filters at once, one numpy pass.

    ``x`` (M, 4), ``P`` (M, 4, 4), ``u`` (M, 2) or ``None`` for ``u = 0`` (the
    constant-speed, constant-heading target model; it never divides by ``V``),
    ``Q`` (4, 4) shared or (M, 4, 4). Same equations as :func:`ekf_predict`.
    """
    xa, pa = _f64(x), _f64(P)
    m = xa.shape[0]
    qa = _f64(Q)
    q3 = qa[None] if qa.ndim == 2 else qa
    _check_shapes(x=(xa, (None, NX)), P=(pa, (m, NX, NX)), Q=(q3, (m if q3.shape[0] != 1 else 1, NX, NX)))
    if u is None:
        return _ek.ekf_predict_batch(xa, pa, None, float(ts), q3)  # type: ignore[no-any-return]
    ua = _f64(u)
    _check_shapes(u=(ua, (m, 2)))
    return _ek.ekf_predict_batch(xa, pa, ua, float(ts), q3)  # type: ignore[no-any-return]


def ekf_update_batch(
    x: FloatArray,
    P: FloatArray,
    z: FloatArray,
    H: FloatArray,
    R: FloatArray,
    angle_rows: Sequence[int] = (),
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """:func:`ekf_update` for K filters at once, one numpy pass.

    ``x`` (K, 4), ``P`` (K, 4, 4), ``z`` (K, m), ``H`` (m, 4) shared,
    ``R`` (m, m) shared or (K, m, m). Returns ``(x, P, nis (K,))``.
    """
    xa, pa, za, ha, ra = _f64(x), _f64(P), _f64(z), _f64(H), _f64(R)
    k, m = xa.shape[0], ha.shape[0]
    r3 = ra[None] if ra.ndim == 2 else ra
    _check_shapes(
        x=(xa, (None, NX)),
        P=(pa, (k, NX, NX)),
        z=(za, (k, m)),
        H=(ha, (m, NX)),
        R=(r3, (k if r3.shape[0] != 1 else 1, m, m)),
    )
    xn, pn, nis, ok = _ek.ekf_update_batch(xa, pa, za, ha, r3, _rows(angle_rows))
    if not ok:
        raise _singular()
    return xn, pn, nis


def flip_negative_speed(x: FloatArray, P: FloatArray) -> tuple[FloatArray, FloatArray]:
    """Map estimates with ``V < 0`` to the same motion with ``V > 0``.

    ``(V, psi) -> (-V, psi + pi)`` describes the same velocity vector; its Jacobian is
    ``J = diag(-1, 1, 1, 1)``, so ``P -> J P J^T`` (the signs of the V row and column
    flip). Works on (4,)/(4, 4) and batched (M, 4)/(M, 4, 4); rows with ``V >= 0``
    are returned unchanged. A target tracker can drift to ``V < 0`` only for a very
    slow target; the own filter measures ``V`` and does not need this.
    """
    neg = x[..., IV] < 0.0
    if not np.any(neg):
        return x, P
    xn, pn = x.copy(), P.copy()
    sign = np.where(neg, -1.0, 1.0)
    xn[..., IV] = sign * x[..., IV]
    xn[..., IPSI] = np.where(neg, wrap_angles(x[..., IPSI] + np.pi), x[..., IPSI])
    pn[..., IV, :] *= sign[..., None]
    pn[..., :, IV] *= sign[..., None]
    return xn, pn


# --------------------------------------------------------------------------- start-up


def init_own(
    z0: FloatArray,
    z1: FloatArray,
    ts: float,
    p0_lambda: float | FloatArray,
    u: FloatArray | None = None,
) -> tuple[FloatArray, FloatArray]:
    """Own-state start-up from two full measurements, eq. (9), valid at ``t1``.

    ``z0``, ``z1`` (4,) = [V, psi, x, y] measured at ``t0`` and ``t1 = t0 + Ts``.
    Eq. (9) takes the midpoint ``x_m = (z(0) + z(1))/2`` (the heading by circular mean,
    ``psi_m = atan2(sin psi0 + sin psi1, cos psi0 + cos psi1)``, so that 179 deg and
    -179 deg average to 180 deg, not 0), which estimates the state at
    ``(t0 + t1)/2``. It is advanced half a sample with the design model,
    ``x(t1) = x_m + (Ts/2) f_c(x_m, u)``, where ``u`` (2,) is the input held over
    ``[t0, t1]`` (``None``: zero). The returned estimate therefore refers to ``t1``.
    ``P(0) = lambda I`` (``p0_lambda`` scalar) or ``diag(p0_lambda)`` (shape (4,)).
    """
    z0 = np.asarray(z0, dtype=np.float64)
    z1 = np.asarray(z1, dtype=np.float64)
    if z0.shape != (NX,) or z1.shape != (NX,):
        raise ValueError(f"z0 and z1 must have shape (4,), got {z0.shape} and {z1.shape}")
    if not ts > 0.0:
        raise ValueError(f"ts must be > 0, got {ts!r}")
    p = initial_cov(p0_lambda)
    v = 0.5 * (z0[IV] + z1[IV])
    psi = float(np.arctan2(np.sin(z0[IPSI]) + np.sin(z1[IPSI]), np.cos(z0[IPSI]) + np.cos(z1[IPSI])))
    h = 0.5 * ts
    x = np.empty(NX)
    x[IV] = v
    x[IPSI] = psi
    x[IX] = 0.5 * (z0[IX] + z1[IX]) + h * v * np.cos(psi)
    x[IY] = 0.5 * (z0[IY] + z1[IY]) + h * v * np.sin(psi)
    if u is not None:
        x[IV] += h * u[IU1]
        x[IPSI] += h * u[IU2] / v
    x[IPSI] = wrap_angles(x[IPSI])
    return x, p


def init_target(
    z0: FloatArray, z1: FloatArray, ts: float | FloatArray, p0_lambda: float | FloatArray
) -> tuple[FloatArray, FloatArray]:
    """Target start-up from two radar positions, eq. (10), valid at ``t1``.

    ``z0``, ``z1``: positions [x, y] (north, east, m) at ``t0`` and ``t1 = t0 + Ts``,
    shape (2,) or batched (K, 2) (then ``ts`` may be (K,) too). With ``dz = z1 - z0``::

        V   = |dz| / Ts
        psi = atan2(dz_y, dz_x)     (eq. (10) prints arccos(dz_x/|dz|), which loses the
                                     sign of the heading; atan2 keeps all four quadrants)
        [x, y] = (z0 + z1)/2 + (Ts/2) V [cos psi, sin psi] = z1

    Eq. (10) takes the midpoint, the position at ``(t0 + t1)/2``; advancing it half a
    sample along the estimated velocity makes the estimate refer to ``t1``, and that
    lands exactly on ``z1``. ``dz = 0`` gives ``V = 0, psi = 0``.
    Returns ``x`` (4,) or (K, 4) and ``P = lambda I`` (or ``diag(p0_lambda)``),
    (4, 4) or (K, 4, 4).
    """
    z0 = np.asarray(z0, dtype=np.float64)
    z1 = np.asarray(z1, dtype=np.float64)
    if z0.shape != z1.shape or z0.shape[-1:] != (2,) or z0.ndim > 2:
        raise ValueError(f"z0 and z1 must both have shape (2,) or (K, 2), got {z0.shape}, {z1.shape}")
    dt = np.asarray(ts, dtype=np.float64)
    if not np.all(dt > 0.0):
        raise ValueError(f"ts must be > 0, got {ts!r}")
    p = initial_cov(p0_lambda)
    dz = z1 - z0
    x = np.empty(z0.shape[:-1] + (NX,))
    x[..., IV] = np.hypot(dz[..., 0], dz[..., 1]) / dt
    x[..., IPSI] = np.arctan2(dz[..., 1], dz[..., 0])
    x[..., IX] = z1[..., 0]
    x[..., IY] = z1[..., 1]
    return x, np.broadcast_to(p, z0.shape[:-1] + (NX, NX)).copy()


# --------------------------------------------------------------------------- prediction


def predict_constant(x: FloatArray, n_steps: int, ts: float) -> FloatArray:
    """Future of a tracked target under ``u = 0``, paper Sec. IV.C step 4.

    The design model of eq. (2) with ``u = 0`` keeps ``V`` and ``psi`` and moves the
    position on a straight line: ``x_k = x_0 + k Ts V [cos psi, sin psi]``, the same
    states as ``model.rollout(x, zeros((n_steps, 2)), ts)``. ``x`` (4,) gives
    (n_steps + 1, 4); a batch (M, 4) gives (M, n_steps + 1, 4). Row 0 is ``x``.
    """
    x = np.asarray(x, dtype=np.float64)
    if x.shape[-1:] != (NX,) or n_steps < 0:
        raise ValueError(f"x must have shape (..., 4) and n_steps >= 0, got {x.shape}, {n_steps}")
    out: FloatArray = _ek.predict_constant(_f64(x.reshape(-1, NX)), int(n_steps), float(ts))
    return out.reshape(x.shape[:-1] + (n_steps + 1, NX))


# --------------------------------------------------------------------------- classes


class OwnStateEKF:
    """A vehicle's own-state EKF on GPS, speed and heading (``H = I``, eq. (2), (7)-(9)).

    ``ts`` sample time (s); ``Q`` (4, 4) process noise (see :func:`process_noise_cov`);
    ``R`` (4, 4) measurement noise (``sensors.own_measurement_cov``); ``p0_lambda``
    the ``lambda`` of ``P(0) = lambda I`` (or a (4,) diagonal).

    Call :meth:`step` once per sample with the measurement ``z_k`` and the input
    ``u_{k-1}`` applied over the sample that just ended. The first call only stores
    ``z(0)``; the second initializes from ``z(0), z(1)`` (:func:`init_own`, estimate
    at ``t1``); later calls predict with ``u_{k-1}`` and update with ``z_k``. After
    each call ``x``, ``P`` refer to the time of the last measurement.

    ``fx`` propagates the mean over a sample (:func:`ekf_predict`). The default,
    :func:`model.rk4_step`, integrates eq. (1) with the held input, as the plant does;
    the covariance still uses the Jacobian of eq. (2), which the paper derives "only
    for controller design". The Euler mean ``f_d`` misplaces a turning vehicle by
    about ``Ts^2 V psi_dot / 2`` every sample (1.6 cm at 25 m/s and 3 deg/s); with GPS
    at 5 m the filtered position is good to well under a metre, so that bias alone
    makes the position errors 10-25 % larger (in variance) than ``P`` claims in the
    paper's 3 deg/s turn, 30-55 % at 6 deg/s. Pass ``fx=model.f_d`` for the paper's
    design model as printed.
    """

    def __init__(
        self,
        ts: float,
        Q: FloatArray,
        R: FloatArray,
        p0_lambda: float | FloatArray,
        fx: StepFn = rk4_step,
    ) -> None:
        if not ts > 0.0:
            raise ValueError(f"OwnStateEKF.ts must be > 0, got {ts!r}")
        initial_cov(p0_lambda)  # validates
        self._ts = float(ts)
        self._q = np.array(Q, dtype=np.float64)
        self._r = np.array(R, dtype=np.float64)
        if self._q.shape != (NX, NX) or self._r.shape != (NX, NX):
            raise ValueError(f"Q and R must have shape (4, 4), got {self._q.shape}, {self._r.shape}")
        self._p0 = p0_lambda
        self._fx = fx
        self._h = np.eye(NX)
        self._angle_rows = _rows((IPSI,))
        self._z0: FloatArray | None = None
        self._x: FloatArray | None = None
        self._p: FloatArray | None = None
        self.nis: float | None = None
        """NIS of the last update (chi-square, 4 dof, if consistent); None before one."""

    @property
    def ready(self) -> bool:
        """True once two measurements have initialized the filter."""
        return self._x is not None

    @property
    def x(self) -> FloatArray:
        """Estimate ``[V, psi, x, y]`` (4,), a copy. Raises RuntimeError before ready."""
        if self._x is None:
            raise RuntimeError("OwnStateEKF is not initialized: it needs two measurements")
        return self._x.copy()

    @property
    def P(self) -> FloatArray:
        """Error covariance (4, 4), a copy. Raises RuntimeError before ready."""
        if self._p is None:
            raise RuntimeError("OwnStateEKF is not initialized: it needs two measurements")
        return self._p.copy()

    def step(self, z: FloatArray, u_prev: FloatArray) -> bool:
        """Take measurement ``z`` (4,) after input ``u_prev`` (2,); return :attr:`ready`."""
        z = _f64(z)
        u = _f64(u_prev)
        if self._x is None or self._p is None:
            if self._z0 is None:
                self._z0 = z.copy()
                return False
            self._x, self._p = init_own(self._z0, z, self._ts, self._p0, u)
            self._z0 = None
            return True
        if self._fx is rk4_step or self._fx is f_d:  # predict and update in one kernel call
            if z.shape != (NX,) or u.shape != (2,):
                raise ValueError(f"z must have shape (4,) and u_prev (2,), got {z.shape}, {u.shape}")
            xn, pn, nis, ok = _ek.own_step(
                self._x, self._p, z, u, self._ts, self._q, self._h, self._r, self._angle_rows, self._fx is rk4_step
            )
            if not ok:
                raise _singular()
            self._x, self._p, self.nis = xn, pn, float(nis)
            return True
        x, p = ekf_predict(self._x, self._p, u, self._ts, self._q, self._fx)
        self._x, self._p, self.nis = ekf_update(x, p, z, self._h, self._r, (IPSI,))
        return True

    def predict(self, u_prev: FloatArray) -> bool:
        """One sample without a measurement (the vehicle did not fly it: real time, late): the mean and
        covariance predicted with the input held over it; afterwards ``x``, ``P`` refer to the end of that
        sample, and the next :meth:`step` predicts on from there. False (nothing done) before :attr:`ready`:
        the start-up waits for its two measurements."""
        if self._x is None or self._p is None:
            return False
        self._x, self._p = ekf_predict(self._x, self._p, _f64(u_prev), self._ts, self._q, self._fx)
        return True


class TrackerBank:
    """One EKF per radar target, batched over targets (paper Sec. IV.C).

    Each target runs the design model with ``u = 0`` (constant speed and heading)
    and ``Q_t = diag((ts q_std)^2)``, ``q_std`` = [m/s^2, rad/s, m/s, m/s]
    (default :data:`DEFAULT_TARGET_Q_STD`); measurements are radar positions,
    ``H = [[0,0,1,0],[0,0,0,1]]``, ``R = r_std^2 I_2`` (``r_std`` in m).
    ``p0_lambda``: ``P(0) = lambda I`` (eq. after (10)) or a (4,) diagonal; the speed
    from a two-point start has std about ``sqrt(2) r_std / ts`` (141 m/s for 10 m at
    10 Hz) and the heading is then barely known, so the default is that diagonal:
    ``[2 r^2/ts^2, pi^2, r^2, r^2]``. Measured on a 25 m/s target with 10 m radar,
    the default keeps the position error at about 11 m RMS over the first 2-10 s of
    a track, where ``lambda = 10`` (far too sure of the speed) gives about 30 m; both
    reach 3.5-4.5 m after 15 s. Whatever ``P(0)``, the heading of a new track takes
    5-10 s to settle (radar noise ``r`` is much more than the ``V ts`` a target moves
    in a sample) and the NEES is high meanwhile.

    Call :meth:`step` once per sample ``t_s = k ts`` with the radar returns. All the
    filter arithmetic is one kernel pass over the (M, 4) / (M, 4, 4) arrays
    (:func:`sitl_formation.estimation._ekf_kernels.bank_step`), whatever the number of targets. A track starts at the second measurement of an id
    (:func:`init_target`, with the real interval between the two if a scan was
    missed) and is dropped once ``drop_after_s`` seconds pass without one.
    """

    def __init__(
        self,
        ts: float,
        q_std: FloatArray | Sequence[float] = DEFAULT_TARGET_Q_STD,
        r_std: float = 10.0,
        p0_lambda: float | FloatArray | None = None,
        drop_after_s: float = 1.0,
    ) -> None:
        if not ts > 0.0:
            raise ValueError(f"TrackerBank.ts must be > 0, got {ts!r}")
        if not r_std > 0.0:
            raise ValueError(f"TrackerBank.r_std must be > 0, got {r_std!r}")
        if not drop_after_s > 0.0:
            raise ValueError(f"TrackerBank.drop_after_s must be > 0, got {drop_after_s!r}")
        n = self._nstate
        name = type(self).__name__
        q = np.asarray(q_std, dtype=np.float64)
        if q.shape != (n,) or not (np.all(np.isfinite(q)) and np.all(q >= 0.0)):
            raise ValueError(f"{name}.q_std must be {n} finite values >= 0, got {q_std!r}")
        self._ts = float(ts)
        self._q = np.diag((self._ts * q) ** 2)  # process_noise_cov, for this bank's state size
        self._r = (r_std**2) * np.eye(2)
        if p0_lambda is None:
            p0_lambda = self._default_p0(r_std, self._ts)
        self._check_p0(p0_lambda)
        self._p0 = p0_lambda
        self._drop = float(drop_after_s)
        self._h = np.zeros((2, NX))
        self._h[0, IX] = 1.0
        self._h[1, IY] = 1.0
        # live tracks, sorted by id
        self._ids: IntArray = np.empty(0, dtype=np.int64)
        self._x: FloatArray = np.empty((0, n))
        self._p: FloatArray = np.empty((0, n, n))
        self._t_meas: FloatArray = np.empty(0)
        # ids seen once, waiting for a second measurement, sorted by id
        self._pend_ids: IntArray = np.empty(0, dtype=np.int64)
        self._pend_z: FloatArray = np.empty((0, 2))
        self._pend_t: FloatArray = np.empty(0)
        self._t: float | None = None

    @property
    def ids(self) -> IntArray:
        """Ids of the live tracks, ascending, shape (M,)."""
        return self._ids.copy()

    def estimate(self, sysid: int) -> tuple[FloatArray, FloatArray] | None:
        """``(x (4,), P (4, 4))`` of target ``sysid`` at the last step's time, or None."""
        i = self._row(sysid)
        return None if i is None else (self._x[i].copy(), self._p[i].copy())

    def _row(self, sysid: int) -> int | None:
        """The row of target ``sysid`` in the per-track arrays (:attr:`_per_track`), or None."""
        i = int(np.searchsorted(self._ids, sysid))
        return i if i < self._ids.shape[0] and self._ids[i] == sysid else None

    def states(self) -> tuple[IntArray, FloatArray, FloatArray]:
        """All live tracks at once: ``(ids (M,), x (M, 4), P (M, 4, 4))``, copies."""
        return self._ids.copy(), self._x.copy(), self._p.copy()

    def step(self, t_s: float, ids: IntArray, z: FloatArray) -> None:
        """Advance the bank to sim time ``t_s`` with radar returns ``ids`` (K,), ``z`` (K, 2).

        1. predict every live track one sample (``u = 0``);
        2. update the tracks measured now (Joseph form, batched);
        3. start a track for each id measured now and once before (within
           ``drop_after_s``), from those two measurements; remember ids seen once;
        4. drop tracks (and single sightings) older than ``drop_after_s``.
        """
        ids = kernel_array(ids, np.int64)
        z = _f64(z)
        k = ids.shape[0]
        if ids.ndim != 1 or z.shape != (k, 2):
            raise ValueError(f"ids must be (K,) and z (K, 2), got {ids.shape}, {z.shape}")
        if k > 1 and len(set(ids.tolist())) != k:
            raise ValueError("ids must not repeat within one step")
        if self._t is not None and not t_s > self._t:
            raise ValueError(f"t_s must increase: {t_s!r} after {self._t!r}")
        self._t = float(t_s)

        # 1. predict every track (the target model), 2. update (Joseph form) and flip the live tracks measured
        # now, in place, in one pass; count the tracks not measured for drop_after_s
        live = np.empty(k, dtype=np.bool_)
        n_stale = self._kernel_step(ids, z, live)
        if n_stale < 0:
            raise _singular()

        # 4a. drop live tracks not measured for drop_after_s
        if n_stale:
            keep = (t_s - self._t_meas) < self._drop - _TIME_TOL_S
            for name in self._per_track:
                setattr(self, name, getattr(self, name)[keep])

        # 3. start tracks from two measurements
        if self._pend_ids.shape[0] == 0 and bool(live.all()):
            return  # nothing new and nothing waiting: the usual steady state
        new_ids, new_z = ids[~live], z[~live]
        seen, pidx = _lookup(self._pend_ids, new_ids)
        fresh = np.zeros_like(seen)
        fresh[seen] = (t_s - self._pend_t[pidx]) < self._drop - _TIME_TOL_S
        if np.any(fresh):
            pi = pidx[fresh[seen]]
            started = self._start(self._pend_z[pi], new_z[fresh], t_s - self._pend_t[pi])
            n_new = started[0].shape[0]
            rows = (new_ids[fresh], np.full(n_new, float(t_s)), *started)  # in the order of _per_track
            order = np.argsort(np.concatenate([self._ids, rows[0]]), kind="stable")
            for name, new in zip(self._per_track, rows, strict=True):
                setattr(self, name, np.concatenate([getattr(self, name), new])[order])

        # 4b. single sightings: drop the used and the stale, add / refresh the rest
        used = np.zeros(self._pend_ids.shape[0], dtype=bool)
        used[pidx] = True  # used for a track or superseded by a newer sighting
        stale = (t_s - self._pend_t) >= self._drop - _TIME_TOL_S
        kp = ~(used | stale)
        ids_p = np.concatenate([self._pend_ids[kp], new_ids[~fresh]])
        order = np.argsort(ids_p, kind="stable")
        self._pend_ids = ids_p[order]
        self._pend_z = np.concatenate([self._pend_z[kp], new_z[~fresh]])[order]
        self._pend_t = np.concatenate([self._pend_t[kp], np.full(int(np.count_nonzero(~fresh)), float(t_s))])[order]

    # the target model: what a subclass with another state replaces (see estimation.turn.TurnTrackerBank)
    _nstate = NX
    """Size of a track's state."""
    _per_track: tuple[str, ...] = ("_ids", "_t_meas", "_x", "_p")
    """The arrays with a row per live track, kept in the order of ``_ids``: the id, the time of its last
    return, then what :meth:`_start` returns for a new track, in that order (a subclass may add more)."""

    @staticmethod
    def _default_p0(r_std: float, ts: float) -> FloatArray:
        """``P(0)``'s diagonal for a two-point radar start (the class docstring)."""
        return np.array([2.0 * r_std**2 / ts**2, np.pi**2, r_std**2, r_std**2])

    @staticmethod
    def _check_p0(p0_lambda: float | FloatArray) -> None:
        initial_cov(p0_lambda)  # validates

    def _start(self, z0: FloatArray, z1: FloatArray, dt: FloatArray) -> tuple[FloatArray, ...]:
        """New tracks ``x`` (K, n), ``P`` (K, n, n) (and a subclass's further rows, :attr:`_per_track`) from two
        radar positions each, ``dt`` (K,) apart (eq. (10))."""
        return init_target(z0, z1, dt, self._p0)

    def _kernel_step(self, ids: IntArray, z: FloatArray, live: NDArray[np.bool_]) -> int:
        """Predict every track, update those measured now (``live`` (K,) marks which returns had a track);
        the number of tracks to drop, or -1 for a singular ``S``."""
        drop = self._drop - _TIME_TOL_S
        return int(_ek.bank_step(*self._tracks(), ids, z, self._t, self._ts, self._q, self._h, self._r, drop, live))

    def _tracks(self) -> tuple[IntArray, FloatArray, FloatArray, FloatArray]:
        """The live tracks as the kernels take them, updated in place: ``(ids, x, P, t_meas)``."""
        return self._ids, self._x, self._p, self._t_meas


def _lookup(sorted_ids: IntArray, query: IntArray) -> tuple[NDArray[np.bool_], IntArray]:
    """``(found (K,), index (n_found,))`` of ``query`` ids in the ascending ``sorted_ids``."""
    pos = np.searchsorted(sorted_ids, query)
    inb = pos < sorted_ids.shape[0]
    found = np.zeros(query.shape[0], dtype=bool)
    found[inb] = sorted_ids[pos[inb]] == query[inb]
    return found, pos[found].astype(np.int64)
