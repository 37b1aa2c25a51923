"""EKF numerics, start-up (eq. (9)-(10)), filter consistency, and the batched tracker bank."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sitl_formation.estimation.ekf import (
    DEFAULT_TARGET_Q_STD,
    OwnStateEKF,
    TrackerBank,
    ekf_predict,
    ekf_predict_batch,
    ekf_update,
    ekf_update_batch,
    flip_negative_speed,
    init_own,
    init_target,
    initial_cov,
    predict_constant,
    process_noise_cov,
    wrap_angles,
)
from sitl_formation.plant import model
from sitl_formation.plant.model import IPSI, IV, IX, IY
from sitl_formation.plant.sensors import (
    OwnSensorNoise,
    RadarConfig,
    own_measurement,
    own_measurement_cov,
    radar_measurement_matrix,
    radar_measurements,
)

TS = 0.1
H_RADAR = radar_measurement_matrix()


def _err(x_est: np.ndarray, x_true: np.ndarray) -> np.ndarray:
    e = np.asarray(x_est - x_true, dtype=np.float64)
    e[..., IPSI] = wrap_angles(e[..., IPSI])
    return e


def _random_spd(rng: np.random.Generator, n: int = 4) -> np.ndarray:
    a = rng.standard_normal((n, n))
    return a @ a.T + n * np.eye(n)


def _chi2_band_of_mean(dof: int, m: int) -> tuple[float, float]:
    """Two-sided 95 % band of the mean of m independent chi2(dof) samples."""
    return stats.chi2.ppf(0.025, dof * m) / m, stats.chi2.ppf(0.975, dof * m) / m


# --------------------------------------------------------------------------- start-up


@pytest.mark.parametrize("heading_deg", [30.0, 120.0, -120.0, -30.0, 180.0, 0.0, 90.0, -90.0])
def test_init_target_recovers_speed_and_heading_in_every_quadrant(heading_deg: float) -> None:
    psi, v = np.deg2rad(heading_deg), 23.0
    z0 = np.array([400.0, -300.0])
    z1 = z0 + TS * v * np.array([np.cos(psi), np.sin(psi)])
    x, p = init_target(z0, z1, TS, 50.0)
    assert x[IV] == pytest.approx(v, rel=1e-12)
    assert wrap_angles(x[IPSI] - psi) == pytest.approx(0.0, abs=1e-12)
    # the midpoint advanced by Ts/2 along the estimated velocity: the estimate refers to t1
    mid = 0.5 * (z0 + z1) + 0.5 * TS * x[IV] * np.array([np.cos(x[IPSI]), np.sin(x[IPSI])])
    np.testing.assert_allclose(x[[IX, IY]], mid, rtol=0, atol=1e-9)
    np.testing.assert_array_equal(x[[IX, IY]], z1)
    np.testing.assert_array_equal(p, 50.0 * np.eye(4))


def test_init_target_batched_equals_single_and_takes_a_diagonal_p0() -> None:
    rng = np.random.default_rng(10)
    z0, z1 = rng.normal(0.0, 100.0, (6, 2)), rng.normal(0.0, 100.0, (6, 2))
    dt = np.array([0.1, 0.2, 0.1, 0.3, 0.1, 0.1])
    p0 = np.array([1.0, 2.0, 3.0, 4.0])
    xb, pb = init_target(z0, z1, dt, p0)
    assert xb.shape == (6, 4) and pb.shape == (6, 4, 4)
    for i in range(6):
        x, p = init_target(z0[i], z1[i], float(dt[i]), p0)
        np.testing.assert_array_equal(xb[i], x)
        np.testing.assert_array_equal(pb[i], np.diag(p0))


def test_init_target_zero_displacement_is_finite() -> None:
    x, _ = init_target(np.array([1.0, 2.0]), np.array([1.0, 2.0]), TS, 1.0)
    np.testing.assert_array_equal(x, [0.0, 0.0, 1.0, 2.0])


def test_init_own_takes_the_midpoint_advanced_to_t1() -> None:
    z0 = np.array([20.0, 0.40, 100.0, 50.0])
    z1 = np.array([22.0, 0.50, 102.0, 51.0])
    x, p = init_own(z0, z1, TS, 10.0)
    v, psi = 21.0, 0.45
    assert x[IV] == pytest.approx(v)
    assert x[IPSI] == pytest.approx(psi, abs=1e-12)
    np.testing.assert_allclose(x[[IX, IY]], [101.0 + 0.05 * v * np.cos(psi), 50.5 + 0.05 * v * np.sin(psi)], atol=1e-12)
    np.testing.assert_array_equal(p, 10.0 * np.eye(4))
    # with the input held over [t0, t1] the speed and heading advance half a step too
    xu, _ = init_own(z0, z1, TS, 10.0, np.array([1.0, 2.1]))
    assert xu[IV] == pytest.approx(v + 0.05 * 1.0)
    assert xu[IPSI] == pytest.approx(psi + 0.05 * 2.1 / v)


@pytest.mark.parametrize(("a_deg", "b_deg", "mean_deg"), [(179.0, -179.0, 180.0), (-170.0, 176.0, -177.0)])
def test_init_own_circular_mean_across_the_seam(a_deg: float, b_deg: float, mean_deg: float) -> None:
    z0 = np.array([20.0, np.deg2rad(a_deg), 0.0, 0.0])
    z1 = np.array([20.0, np.deg2rad(b_deg), 0.0, 0.0])
    x, _ = init_own(z0, z1, TS, 1.0)
    assert -np.pi < x[IPSI] <= np.pi
    assert wrap_angles(x[IPSI] - np.deg2rad(mean_deg)) == pytest.approx(0.0, abs=1e-12)
    # the half-step advance follows the mean heading, not the arithmetic mean (~0 deg)
    assert x[IX] == pytest.approx(0.05 * 20.0 * np.cos(np.deg2rad(mean_deg)))


@pytest.mark.parametrize("bad", [0.0, -1.0, float("nan"), np.array([1.0, 1.0, 0.0, 1.0]), np.ones(3)])
def test_initial_cov_rejects_non_positive_definite(bad: float | np.ndarray) -> None:
    with pytest.raises(ValueError, match="p0_lambda"):
        initial_cov(bad)


def test_process_noise_cov_is_w_k_equals_ts_w() -> None:
    q = process_noise_cov([1.0, 0.1, 0.5, 0.5], 0.1)
    np.testing.assert_allclose(q, np.diag([0.01, 0.0001, 0.0025, 0.0025]), rtol=1e-12)
    with pytest.raises(ValueError, match="w_std"):
        process_noise_cov([1.0, -0.1, 0.5, 0.5], 0.1)
    with pytest.raises(ValueError, match="w_std"):
        process_noise_cov([1.0, 0.1, 0.5], 0.1)


# --------------------------------------------------------------------------- pure EKF


def test_ekf_predict_is_f_d_and_a_p_at_plus_q() -> None:
    rng = np.random.default_rng(11)
    x, p, q = np.array([18.0, 2.0, 5.0, -3.0]), _random_spd(rng), np.diag([0.1, 0.01, 0.2, 0.3])
    u = np.array([0.7, -1.5])
    xn, pn = ekf_predict(x, p, u, TS, q)
    a, _ = model.jac_f_d(x, u, TS)
    np.testing.assert_allclose(xn, model.f_d(x, u, TS), rtol=1e-14)
    np.testing.assert_allclose(pn, a @ p @ a.T + q, rtol=1e-13)
    np.testing.assert_array_equal(pn, pn.T)


def test_ekf_predict_can_propagate_the_mean_with_rk4() -> None:
    x, u, p = np.array([18.0, 2.0, 5.0, -3.0]), np.array([0.7, -1.5]), np.eye(4)
    xn, pn = ekf_predict(x, p, u, TS, np.zeros((4, 4)), model.rk4_step)
    np.testing.assert_allclose(xn, model.rk4_step(x, u, TS), rtol=1e-14)
    a, _ = model.jac_f_d(x, u, TS)
    np.testing.assert_allclose(pn, a @ a.T, rtol=1e-13)
    # the Euler mean misses by Ts^2/2 times the acceleration: u1 along track and
    # V psi_dot = u2 across it
    xe, _ = ekf_predict(x, p, u, TS, np.zeros((4, 4)))
    gap = np.hypot(*(xe - xn)[[IX, IY]])
    assert gap == pytest.approx(0.5 * TS**2 * np.hypot(0.7, 1.5), rel=0.02)


def test_ekf_predict_wraps_the_heading() -> None:
    x = np.array([20.0, np.pi - 0.001, 0.0, 0.0])
    xn, _ = ekf_predict(x, np.eye(4), np.array([0.0, 4.0]), TS, np.zeros((4, 4)))
    assert -np.pi < xn[IPSI] < -np.pi + 0.02


def test_ekf_update_equals_the_information_form() -> None:
    rng = np.random.default_rng(12)
    for h, r in [(H_RADAR, 4.0 * np.eye(2)), (np.eye(4), np.diag([0.25, 4e-4, 25.0, 25.0]))]:
        x, p = rng.normal(0.0, 1.0, 4), _random_spd(rng)
        z = h @ x + rng.normal(0.0, 1.0, h.shape[0])
        xn, pn, nis = ekf_update(x, p, z, h, r)
        info = np.linalg.inv(p) + h.T @ np.linalg.solve(r, h)
        p_ref = np.linalg.inv(info)
        x_ref = p_ref @ (np.linalg.solve(p, x) + h.T @ np.linalg.solve(r, z))
        np.testing.assert_allclose(pn, p_ref, rtol=1e-10, atol=1e-12)
        np.testing.assert_allclose(xn, x_ref, rtol=1e-10, atol=1e-12)
        y = z - h @ x
        assert nis == pytest.approx(float(y @ np.linalg.solve(h @ p @ h.T + r, y)), rel=1e-12)
        np.testing.assert_array_equal(pn, pn.T)


def test_ekf_update_wraps_the_angle_innovation_across_the_seam() -> None:
    x = np.array([20.0, np.pi - 0.01, 0.0, 0.0])
    z = np.array([20.0, -np.pi + 0.01, 0.0, 0.0])
    p, r = np.eye(4), np.eye(4)
    xn, _, nis = ekf_update(x, p, z, np.eye(4), r, angle_rows=(IPSI,))
    # innovation +0.02 rad (not -2 pi + 0.02); the equal-weight average is exactly pi
    assert nis == pytest.approx(0.02**2 / 2.0, rel=1e-9)
    assert wrap_angles(xn[IPSI] - np.pi) == pytest.approx(0.0, abs=1e-12)
    assert -np.pi < xn[IPSI] <= np.pi


def test_batched_predict_and_update_equal_the_single_forms() -> None:
    rng = np.random.default_rng(13)
    m = 7
    x = np.column_stack([rng.uniform(10, 30, m), rng.uniform(-np.pi, np.pi, m), rng.normal(0, 500, (m, 2))])
    p = np.array([_random_spd(rng) for _ in range(m)])
    u = rng.normal(0.0, 1.0, (m, 2))
    q = process_noise_cov(DEFAULT_TARGET_Q_STD, TS)
    r = 100.0 * np.eye(2)
    z = x[:, [IX, IY]] + rng.normal(0.0, 10.0, (m, 2))
    for uu in (u, None):
        xb, pb = ekf_predict_batch(x, p, uu, TS, q)
        for i in range(m):
            xs, ps = ekf_predict(x[i], p[i], np.zeros(2) if uu is None else uu[i], TS, q)
            np.testing.assert_allclose(xb[i], xs, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(pb[i], ps, rtol=1e-12, atol=1e-12)
    xb, pb, nisb = ekf_update_batch(x, p, z, H_RADAR, r)
    for i in range(m):
        xs, ps, nis = ekf_update(x[i], p[i], z[i], H_RADAR, r)
        np.testing.assert_allclose(xb[i], xs, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(pb[i], ps, rtol=1e-12, atol=1e-12)
        assert nisb[i] == pytest.approx(nis, rel=1e-12)


def test_flip_negative_speed_keeps_the_velocity_vector() -> None:
    rng = np.random.default_rng(14)
    x = np.array([[-5.0, 0.3, 1.0, 2.0], [5.0, 0.3, 1.0, 2.0]])
    p = np.array([_random_spd(rng), _random_spd(rng)])
    xf, pf = flip_negative_speed(x, p)
    vel = lambda s: s[..., IV, None] * np.stack([np.cos(s[..., IPSI]), np.sin(s[..., IPSI])], -1)  # noqa: E731
    np.testing.assert_allclose(vel(xf), vel(x), atol=1e-12)
    assert xf[0, IV] == 5.0 and -np.pi < xf[0, IPSI] <= np.pi
    j = np.diag([-1.0, 1.0, 1.0, 1.0])
    np.testing.assert_allclose(pf[0], j @ p[0] @ j.T, rtol=0, atol=0)
    np.testing.assert_array_equal(xf[1], x[1])
    np.testing.assert_array_equal(pf[1], p[1])


def test_predict_constant_equals_the_design_model_rollout() -> None:
    x = np.array([21.0, -2.5, 40.0, -30.0])
    traj = predict_constant(x, 50, TS)
    assert traj.shape == (51, 4)
    np.testing.assert_allclose(traj, model.rollout(x, np.zeros((50, 2)), TS), rtol=1e-12, atol=1e-9)
    xs = np.stack([x, x + 1.0])
    tb = predict_constant(xs, 5, TS)
    assert tb.shape == (2, 6, 4)
    np.testing.assert_array_equal(tb[1], predict_constant(x + 1.0, 5, TS))


# --------------------------------------------------------------------------- own EKF


W_STD = np.array([0.2, 0.02, 0.5, 0.5])
OWN_NOISE = OwnSensorNoise()


def _own_inputs(k: int) -> np.ndarray:
    return np.array([0.5 * np.sin(0.05 * k), 2.0 * np.sin(0.013 * k)])


@pytest.mark.parametrize("euler", [False, True], ids=["rk4 mean (default)", "euler f_d mean"])
def test_own_ekf_class_agrees_with_the_pure_functions(euler: bool) -> None:
    rng = np.random.default_rng(20)
    q, r = process_noise_cov(W_STD, TS), own_measurement_cov(OWN_NOISE)
    fx = model.f_d if euler else model.rk4_step
    ekf = OwnStateEKF(TS, q, r, 10.0, model.f_d) if euler else OwnStateEKF(TS, q, r, 10.0)
    x = np.array([20.0, 0.2, 0.0, 0.0])
    zs, us = [], []
    u = np.zeros(2)
    for k in range(30):
        z = own_measurement(x, OWN_NOISE, rng)
        zs.append(z)
        us.append(u)
        ready = ekf.step(z, u)
        assert ready == (k >= 1) == ekf.ready
        u = _own_inputs(k)
        x = model.plant_step(x, u, TS, W_STD, rng)
    xr, pr = init_own(zs[0], zs[1], TS, 10.0, us[1])
    nis = float("nan")
    for z, uu in zip(zs[2:], us[2:], strict=True):
        xr, pr = ekf_predict(xr, pr, uu, TS, q, fx)
        xr, pr, nis = ekf_update(xr, pr, z, np.eye(4), r, (IPSI,))
    np.testing.assert_array_equal(ekf.x, xr)
    np.testing.assert_array_equal(ekf.P, pr)
    assert ekf.nis == nis


def test_own_ekf_is_not_ready_before_two_measurements() -> None:
    ekf = OwnStateEKF(TS, process_noise_cov(W_STD, TS), own_measurement_cov(OWN_NOISE), 10.0)
    assert not ekf.ready
    with pytest.raises(RuntimeError):
        _ = ekf.x
    assert not ekf.step(np.array([20.0, 0.0, 0.0, 0.0]), np.zeros(2))
    assert ekf.step(np.array([20.0, 0.0, 2.0, 0.0]), np.zeros(2))
    assert ekf.x[IX] == pytest.approx(1.0 + 0.05 * 20.0)


def test_own_ekf_is_consistent_over_a_long_seeded_run() -> None:
    """NEES and NIS of the own EKF on the RK4 plant with process noise.

    NIS: the innovations of a consistent filter are white, so the mean over all M
    steps times M is chi2(4 M). NEES: estimation errors are strongly correlated in
    time (about 100 samples here), so the run mean of every step is not chi2(4 M)
    and a correct filter would fail that band most of the time; the NEES is sampled
    every 200 steps (correlation < 0.01), which makes those samples independent.
    """
    rng = np.random.default_rng(21)
    q, r = process_noise_cov(W_STD, TS), own_measurement_cov(OWN_NOISE)
    ekf = OwnStateEKF(TS, q, r, 10.0)
    n_steps, burn_in, stride = 20_000, 50, 200
    x = np.array([20.0, 1.0, 0.0, 0.0])
    u = np.zeros(2)
    nees, nis = [], []
    for k in range(n_steps):
        ekf.step(own_measurement(x, OWN_NOISE, rng), u)
        if k >= burn_in:
            assert ekf.nis is not None
            nis.append(ekf.nis)
            if k % stride == 0:
                e = _err(ekf.x, x)
                nees.append(float(e @ np.linalg.solve(ekf.P, e)))
        u = _own_inputs(k)
        x = model.plant_step(x, u, TS, W_STD, rng)
    lo, hi = _chi2_band_of_mean(4, len(nis))
    assert lo < np.mean(nis) < hi, (lo, np.mean(nis), hi)
    lo, hi = _chi2_band_of_mean(4, len(nees))
    assert lo < np.mean(nees) < hi, (lo, np.mean(nees), hi)


def test_own_ekf_tracks_across_the_heading_seam() -> None:
    rng = np.random.default_rng(22)
    ekf = OwnStateEKF(TS, process_noise_cov(W_STD, TS), own_measurement_cov(OWN_NOISE), 10.0)
    x = np.array([20.0, np.pi - 0.05, 0.0, 0.0])  # flying south, weaving across +-pi
    u = np.zeros(2)
    crossed, errs = 0, []
    for k in range(600):
        ekf.step(own_measurement(x, OWN_NOISE, rng), u)
        if ekf.ready:
            assert -np.pi < ekf.x[IPSI] <= np.pi
            errs.append(_err(ekf.x, x))
        u = np.array([0.0, 3.0 * np.sin(0.05 * k)])
        xn = model.plant_step(x, u, TS, W_STD, rng)
        crossed += int(np.sign(xn[IPSI]) != np.sign(x[IPSI]))
        x = xn
    e = np.array(errs[20:])
    assert crossed >= 4
    assert np.sqrt(np.mean(e[:, IPSI] ** 2)) < 0.02  # the heading sensor alone is 0.02 rad
    assert np.sqrt(np.mean(e[:, IX] ** 2 + e[:, IY] ** 2)) < 5.0


# --------------------------------------------------------------------------- tracker bank

RADAR = RadarConfig(std_m=10.0, range_m=1500.0)


def _track_one(u: np.ndarray, x0: np.ndarray, seed: int, n_steps: int = 600, burn_in: int = 150) -> tuple[float, float]:
    """Fly one target under a constant input, track it; (position RMS m, mean NEES) after burn-in."""
    rng = np.random.default_rng(seed)
    bank = TrackerBank(TS)
    x = x0.copy()
    sq, nees = [], []
    for k in range(n_steps):
        ids, z = radar_measurements(np.zeros(2), np.array([3]), x[None, [IX, IY]], RADAR, rng)
        bank.step(k * TS, ids, z)
        est = bank.estimate(3)
        if k >= burn_in:
            assert est is not None
            e = _err(est[0], x)
            sq.append(e[IX] ** 2 + e[IY] ** 2)
            nees.append(float(e @ np.linalg.solve(est[1], e)))
        x = model.plant_step(x, u, TS, np.zeros(4), rng)
    return float(np.sqrt(np.mean(sq))), float(np.mean(nees))


@pytest.mark.parametrize(
    ("name", "u", "x0"),
    [
        ("straight", np.zeros(2), np.array([20.0, 0.7, 300.0, -200.0])),
        ("turn 3 deg/s", np.array([0.0, 20.0 * np.deg2rad(3.0)]), np.array([20.0, -2.0, 300.0, -200.0])),
        ("accelerating 1 m/s^2", np.array([1.0, 0.0]), np.array([15.0, 2.5, 300.0, -200.0])),
    ],
)
def test_tracker_follows_a_target_well_below_the_radar_noise(name: str, u: np.ndarray, x0: np.ndarray) -> None:
    rms, nees = _track_one(u, x0, seed=30, n_steps=450)
    assert rms < 6.0, (name, rms)  # the radar alone: 10 m per axis, 14 m radial
    assert 0.5 < nees < 12.0, (name, nees)  # 4-dof NEES; not wildly inconsistent


def test_tracker_follows_a_target_across_the_heading_seam() -> None:
    rng = np.random.default_rng(31)
    bank = TrackerBank(TS)
    x = np.array([20.0, np.pi - 0.3, 0.0, 500.0])
    u = np.array([0.0, 20.0 * np.deg2rad(2.0)])  # turning right through south
    psi_err = []
    for k in range(300):
        ids, z = radar_measurements(np.zeros(2), np.array([4]), x[None, [IX, IY]], RADAR, rng)
        bank.step(k * TS, ids, z)
        est = bank.estimate(4)
        if est is not None:
            assert -np.pi < est[0][IPSI] <= np.pi
            if k >= 100:
                psi_err.append(_err(est[0], x)[IPSI])
        x = model.plant_step(x, u, TS, np.zeros(4), rng)
    assert x[IPSI] < 0.0 and np.max(np.abs(psi_err)) < 0.5
    assert np.sqrt(np.mean(np.square(psi_err))) < 0.2


class _LoopBank:
    """Reference: the same bank as a Python loop of the single-target functions."""

    def __init__(self, p0: np.ndarray, drop_after_s: float) -> None:
        self.q = process_noise_cov(DEFAULT_TARGET_Q_STD, TS)
        self.r = 100.0 * np.eye(2)
        self.p0, self.drop = p0, drop_after_s
        self.tracks: dict[int, tuple[np.ndarray, np.ndarray, float]] = {}
        self.pending: dict[int, tuple[np.ndarray, float]] = {}
        self.flips = 0

    def step(self, t: float, ids: np.ndarray, z: np.ndarray) -> None:
        for i, (x, p, tm) in list(self.tracks.items()):
            x, p = ekf_predict(x, p, np.zeros(2), TS, self.q)
            self.tracks[i] = (x, p, tm)
        meas = {int(i): zz for i, zz in zip(ids, z, strict=True)}
        for i, zz in meas.items():
            if i in self.tracks:
                x, p, _ = self.tracks[i]
                x, p, _ = ekf_update(x, p, zz, H_RADAR, self.r)
                self.flips += int(x[IV] < 0.0)
                x, p = flip_negative_speed(x, p)
                self.tracks[i] = (x, p, t)
        for i, (_x, _p, tm) in list(self.tracks.items()):
            if t - tm >= self.drop - 1e-6:
                del self.tracks[i]
        for i, zz in meas.items():
            if i in self.tracks:
                continue
            if i in self.pending and t - self.pending[i][1] < self.drop - 1e-6:
                z0, t0 = self.pending.pop(i)
                x, p = init_target(z0, zz, t - t0, self.p0)
                self.tracks[i] = (x, p, t)
            else:
                self.pending[i] = (zz, t)
        for i in [i for i, (_, t0) in self.pending.items() if t - t0 >= self.drop - 1e-6]:
            del self.pending[i]


def test_batched_bank_equals_a_loop_of_single_filters() -> None:
    rng = np.random.default_rng(40)
    m = 12
    truth = np.column_stack(
        [rng.uniform(3.0, 30.0, m), rng.uniform(-np.pi, np.pi, m), rng.uniform(-1000, 1000, (m, 2))]
    )
    truth[0, IV] = 0.5  # slow enough for the speed estimate to go negative now and then
    inputs = np.column_stack([rng.normal(0.0, 0.3, m), rng.normal(0.0, 1.0, m)])
    sysids = np.arange(2, 2 + m, dtype=np.int64)[rng.permutation(m)]
    p0 = np.array([2e4, np.pi**2, 100.0, 100.0])
    bank = TrackerBank(TS, DEFAULT_TARGET_Q_STD, 10.0, p0, drop_after_s=0.5)
    ref = _LoopBank(p0, drop_after_s=0.5)
    for k in range(300):
        seen = rng.uniform(size=m) < 0.85  # random missed scans; some drop and restart
        seen[sysids > 11] &= k >= 40  # a few targets appear late
        z = truth[seen][:, [IX, IY]] + rng.normal(0.0, 10.0, (int(seen.sum()), 2))
        order = rng.permutation(int(seen.sum()))
        bank.step(k * TS, sysids[seen][order], z[order])
        ref.step(k * TS, sysids[seen][order], z[order])
        np.testing.assert_array_equal(bank.ids, sorted(ref.tracks))
        for i, (xr, pr, _) in ref.tracks.items():
            est = bank.estimate(i)
            assert est is not None
            np.testing.assert_allclose(est[0], xr, rtol=1e-12, atol=1e-12)
            np.testing.assert_allclose(est[1], pr, rtol=1e-12, atol=1e-12)
        for j in range(m):
            truth[j] = model.plant_step(truth[j], inputs[j], TS, np.zeros(4), rng)
    assert ref.flips > 0, "the negative-speed branch was exercised"


def test_tracks_start_at_the_second_measurement_from_init_target() -> None:
    bank = TrackerBank(TS, p0_lambda=30.0)
    z0, z1 = np.array([[100.0, 0.0]]), np.array([[100.0, 2.0]])
    bank.step(0.0, np.array([5]), z0)
    assert bank.estimate(5) is None and bank.ids.shape == (0,)
    bank.step(0.1, np.array([5]), z1)
    est = bank.estimate(5)
    assert est is not None
    x_ref, p_ref = init_target(z0[0], z1[0], TS, 30.0)
    np.testing.assert_array_equal(est[0], x_ref)
    np.testing.assert_array_equal(est[1], p_ref)
    assert est[0][IV] == pytest.approx(20.0) and est[0][IPSI] == pytest.approx(np.pi / 2)
    np.testing.assert_array_equal(bank.ids, [5])


def test_a_missed_scan_between_the_first_two_uses_the_real_interval() -> None:
    bank = TrackerBank(TS, drop_after_s=1.0)
    bank.step(0.0, np.array([5]), np.array([[0.0, 0.0]]))
    bank.step(0.1, np.empty(0, dtype=np.int64), np.empty((0, 2)))
    bank.step(0.2, np.array([5]), np.array([[4.0, 0.0]]))
    est = bank.estimate(5)
    assert est is not None and est[0][IV] == pytest.approx(20.0)


def test_a_stale_single_sighting_does_not_start_a_track() -> None:
    bank = TrackerBank(TS, drop_after_s=0.5)
    empty_i, empty_z = np.empty(0, dtype=np.int64), np.empty((0, 2))
    bank.step(0.0, np.array([5]), np.array([[0.0, 0.0]]))
    for k in range(1, 5):
        bank.step(k * TS, empty_i, empty_z)
    bank.step(0.5, np.array([5]), np.array([[900.0, 0.0]]))
    assert bank.estimate(5) is None  # 0.5 s old: a new first sighting instead
    bank.step(0.6, np.array([5]), np.array([[902.0, 0.0]]))
    est = bank.estimate(5)
    assert est is not None and est[0][IV] == pytest.approx(20.0)


def test_tracks_are_dropped_after_drop_after_s_without_measurements() -> None:
    bank = TrackerBank(TS, drop_after_s=0.5)
    for k in range(10):
        bank.step(k * TS, np.array([5, 6]), np.array([[2.0 * k, 0.0], [0.0, 100.0 + 2.0 * k]]))
    last = 9 * TS
    for k in range(10, 16):
        bank.step(k * TS, np.array([6]), np.array([[0.0, 100.0 + 2.0 * k]]))
        coasting = k * TS - last
        assert (bank.estimate(5) is not None) == (coasting < 0.5 - 1e-9), k
        if bank.estimate(5) is not None:
            # coasting = predicted with u = 0 along the estimated velocity
            est = bank.estimate(5)
            assert est is not None and est[0][IX] == pytest.approx(2.0 * k, abs=2.0)
    np.testing.assert_array_equal(bank.ids, [6])


def test_bank_validates_its_inputs() -> None:
    bank = TrackerBank(TS)
    with pytest.raises(ValueError, match="repeat"):
        bank.step(0.0, np.array([3, 3]), np.zeros((2, 2)))
    with pytest.raises(ValueError, match=r"\(K, 2\)"):
        bank.step(0.0, np.array([3]), np.zeros((2, 2)))
    bank.step(0.0, np.array([3]), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="increase"):
        bank.step(0.0, np.array([3]), np.zeros((1, 2)))
    with pytest.raises(ValueError, match="drop_after_s"):
        TrackerBank(TS, drop_after_s=0.0)
    with pytest.raises(ValueError, match="TrackerBank.q_std"):
        TrackerBank(TS, q_std=[1.0, 1.0])


def test_bank_states_are_copies_in_id_order() -> None:
    bank = TrackerBank(TS)
    ids = np.array([9, 2, 5], dtype=np.int64)
    z = np.array([[0.0, 0.0], [10.0, 0.0], [20.0, 0.0]])
    bank.step(0.0, ids, z)
    bank.step(0.1, ids, z + 1.0)
    got_ids, x, p = bank.states()
    np.testing.assert_array_equal(got_ids, [2, 5, 9])
    np.testing.assert_array_equal(x[:, IX], [11.0, 21.0, 1.0])
    x[:] = 0.0
    est = bank.estimate(2)
    assert est is not None and est[0][IX] == 11.0
    assert p.shape == (3, 4, 4)
