"""The numba kernels of the tick (EKFs, plant, rollout, reference path) against their numpy formulations.

Each ``_ref_*`` below is the numpy formulation the kernel replaced, kept verbatim: the
public functions that now call the kernels must agree with it to rounding (1e-12
relative) on random inputs, angle-wrap cases included. Then: the fused class paths
equal the pure functions bit for bit, importing compiles nothing, and after the
warm-up a flight compiles nothing either.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from collections.abc import Sequence
from pathlib import Path

import numpy as np
import pytest

from sitl_formation import state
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
    predict_constant,
    process_noise_cov,
    wrap_angles,
)
from sitl_formation.guidance.path import path_pose, path_pose_many
from sitl_formation.plant import model
from sitl_formation.plant.model import IPSI, IU1, IU2, IV, IX, IY, NX
from sitl_formation.plant.sensors import radar_measurement_matrix

ROOT = Path(__file__).resolve().parents[1]
TS = 0.1
H_RADAR = radar_measurement_matrix()
RTOL = 1e-12

# --------------------------------------------------------------------------- the numpy formulations


def _ref_sym(p: np.ndarray) -> np.ndarray:
    return 0.5 * (p + np.swapaxes(p, -1, -2))


def _ref_ekf_predict(x, P, u, ts, Q, fx=model.f_d):  # type: ignore[no-untyped-def]
    a, _ = model.jac_f_d(x, u, ts)
    xn = np.array(fx(x, u, ts), dtype=np.float64)
    xn[IPSI] = wrap_angles(xn[IPSI])
    return xn, _ref_sym(a @ P @ a.T + Q)


def _ref_ekf_update(x, P, z, H, R, angle_rows=()):  # type: ignore[no-untyped-def]
    y = z - H @ x
    rows = list(angle_rows)
    if rows:
        y[rows] = wrap_angles(y[rows])
    pht = P @ H.T
    s = H @ pht + R
    k = np.linalg.solve(s, pht.T).T
    xn = x + k @ y
    xn[IPSI] = wrap_angles(xn[IPSI])
    ikh = np.eye(x.shape[0]) - k @ H
    pn = _ref_sym(ikh @ P @ ikh.T + k @ R @ k.T)
    nis = float(y @ np.linalg.solve(s, y))
    return xn, pn, nis


def _ref_ekf_predict_batch(x, P, u, ts, Q):  # type: ignore[no-untyped-def]
    v = x[:, IV]
    c, s = np.cos(x[:, IPSI]), np.sin(x[:, IPSI])
    xn = x.copy()
    xn[:, IX] += ts * (v * c)
    xn[:, IY] += ts * (v * s)
    a = np.broadcast_to(np.eye(NX), (x.shape[0], NX, NX)).copy()
    a[:, IX, IV] = ts * c
    a[:, IX, IPSI] = -ts * v * s
    a[:, IY, IV] = ts * s
    a[:, IY, IPSI] = ts * v * c
    if u is not None:
        xn[:, IV] += ts * u[:, IU1]
        xn[:, IPSI] += ts * (u[:, IU2] / v)
        a[:, IPSI, IV] = -ts * u[:, IU2] / (v * v)
    xn[:, IPSI] = wrap_angles(xn[:, IPSI])
    return xn, _ref_sym(a @ P @ np.swapaxes(a, 1, 2) + Q)


def _ref_ekf_update_batch(x, P, z, H, R, angle_rows=()):  # type: ignore[no-untyped-def]
    y = z - x @ H.T
    rows = list(angle_rows)
    if rows:
        y[:, rows] = wrap_angles(y[:, rows])
    pht = P @ H.T
    s = H @ pht + R
    sol = np.linalg.solve(s, np.concatenate([np.swapaxes(pht, 1, 2), y[:, :, None]], axis=2))
    k = np.swapaxes(sol[:, :, :-1], 1, 2)
    xn = x + (k @ y[:, :, None])[:, :, 0]
    xn[:, IPSI] = wrap_angles(xn[:, IPSI])
    ikh = np.eye(x.shape[1]) - k @ H
    pn = _ref_sym(ikh @ P @ np.swapaxes(ikh, 1, 2) + k @ R @ np.swapaxes(k, 1, 2))
    nis = np.einsum("ki,ki->k", y, sol[:, :, -1])
    return xn, pn, nis


def _ref_predict_constant(x: np.ndarray, n_steps: int, ts: float) -> np.ndarray:
    tk = ts * np.arange(n_steps + 1, dtype=np.float64)
    out = np.repeat(x[..., None, :], n_steps + 1, axis=-2)
    v = x[..., IV, None]
    out[..., IX] += tk * (v * np.cos(x[..., IPSI, None]))
    out[..., IY] += tk * (v * np.sin(x[..., IPSI, None]))
    return out


def _ref_rollout(x0: np.ndarray, u: np.ndarray, ts: float) -> np.ndarray:
    n = u.shape[0]
    xs = np.empty((n + 1, NX))
    xs[:, IV] = x0[IV]
    xs[1:, IV] += np.cumsum(ts * u[:, IU1])
    xs[:, IPSI] = x0[IPSI]
    xs[1:, IPSI] += np.cumsum(ts * u[:, IU2] / xs[:-1, IV])
    v, psi = xs[:-1, IV], xs[:-1, IPSI]
    xs[:, IX] = x0[IX]
    xs[1:, IX] += np.cumsum(ts * v * np.cos(psi))
    xs[:, IY] = x0[IY]
    xs[1:, IY] += np.cumsum(ts * v * np.sin(psi))
    return xs


def _ref_plant_step(x, u, ts, w_std, rng, substeps=4):  # type: ignore[no-untyped-def]
    w = w_std * rng.standard_normal(NX)
    h = ts / substeps
    xn = x
    for _ in range(substeps):
        xn = model.rk4_step(xn, u, h, w)
    xn = xn.copy()
    xn[IPSI] = model.wrap_angle(float(xn[IPSI]))
    return xn


# --------------------------------------------------------------------------- helpers


def _close(a: np.ndarray, b: np.ndarray, scale: float | None = None) -> None:
    """Equal to rounding: 1e-12 relative to the entry, or to ``scale`` (the size of the data) near 0."""
    b = np.asarray(b)
    s = float(np.max(np.abs(b), initial=0.0)) if scale is None else scale
    np.testing.assert_allclose(a, b, rtol=RTOL, atol=RTOL * max(s, 1.0))


def _angle_close(a: np.ndarray, b: np.ndarray) -> None:
    """Headings equal to rounding, modulo 2 pi (pi and -pi are both on the seam)."""
    np.testing.assert_allclose(wrap_angles(np.asarray(a) - np.asarray(b)), 0.0, atol=1e-12)


def _random_spd(rng: np.random.Generator, n: int = 4, scale: float = 1.0) -> np.ndarray:
    a = rng.standard_normal((n, n))
    return scale * (a @ a.T + n * np.eye(n))


def _random_state(rng: np.random.Generator, near_seam: bool) -> np.ndarray:
    psi = rng.choice([np.pi, -np.pi]) + rng.uniform(-0.02, 0.02) if near_seam else rng.uniform(-np.pi, np.pi)
    return np.array([rng.uniform(3.0, 40.0), psi, rng.normal(0.0, 2000.0), rng.normal(0.0, 2000.0)])


def _check_state(a: np.ndarray, b: np.ndarray) -> None:
    _close(a[..., [IV, IX, IY]], b[..., [IV, IX, IY]])
    _angle_close(a[..., IPSI], b[..., IPSI])
    assert np.all((-np.pi < a[..., IPSI]) & (a[..., IPSI] <= np.pi))


# --------------------------------------------------------------------------- angle wrap


SEAM = [
    np.pi,
    -np.pi,
    3 * np.pi,
    -3 * np.pi,
    0.0,
    -0.0,
    2 * np.pi,
    -2 * np.pi,
    np.nextafter(np.pi, 4.0),
    np.nextafter(-np.pi, -4.0),
    np.nextafter(np.pi, 0.0),
    1e-300,
    1e6 + 0.5,
    -7.5,
]


def test_the_kernels_angle_wrap_is_numpys_bit_for_bit() -> None:
    from sitl_formation._state_kernels import wrap_angle

    rng = np.random.default_rng(1)
    a = np.concatenate([SEAM, rng.uniform(-40.0, 40.0, 2000)])
    got = np.array([wrap_angle(v) for v in a])
    # (bit for bit, also where the formula itself lands on the seam: the float just above pi maps to -pi)
    np.testing.assert_array_equal(got, np.pi - np.mod(np.pi - a, 2.0 * np.pi))
    np.testing.assert_array_equal(got, state.wrap_angles(a))  # and so the numpy definition's


# --------------------------------------------------------------------------- pure EKF functions


@pytest.mark.parametrize("near_seam", [False, True], ids=["any heading", "heading at the seam"])
@pytest.mark.parametrize("mean", ["f_d", "rk4_step"])
def test_ekf_predict_equals_the_numpy_formulation(mean: str, near_seam: bool) -> None:
    rng = np.random.default_rng(2)
    fx = getattr(model, mean)
    for _ in range(200):
        x, p, q = _random_state(rng, near_seam), _random_spd(rng, scale=rng.uniform(0.1, 100.0)), _random_spd(rng)
        u = rng.uniform(-10.0, 10.0, 2)
        xn, pn = ekf_predict(x, p, u, TS, q, fx)
        xr, pr = _ref_ekf_predict(x, p, u, TS, q, fx)
        _check_state(xn, xr)
        _close(pn, pr)
        np.testing.assert_array_equal(pn, pn.T)


def test_ekf_predict_with_another_mean_step_uses_it() -> None:
    rng = np.random.default_rng(3)
    x, p, q, u = _random_state(rng, True), _random_spd(rng), _random_spd(rng), np.array([0.3, 4.0])

    def half_euler(xx: np.ndarray, uu: np.ndarray, ts: float) -> np.ndarray:
        out: np.ndarray = model.f_d(xx, uu, 0.5 * ts)
        return out

    xn, pn = ekf_predict(x, p, u, TS, q, half_euler)
    xr, pr = _ref_ekf_predict(x, p, u, TS, q, half_euler)
    _check_state(xn, xr)
    _close(pn, pr)


@pytest.mark.parametrize("near_seam", [False, True], ids=["any heading", "heading at the seam"])
def test_ekf_update_equals_the_numpy_formulation(near_seam: bool) -> None:
    rng = np.random.default_rng(4)
    for _ in range(200):
        x = _random_state(rng, near_seam)
        p = _random_spd(rng, scale=rng.uniform(0.1, 100.0))
        # the own sensors (H = I, heading wrapped) and the radar (position only)
        r_own = np.diag(rng.uniform(0.01, 30.0, 4) ** 2)
        z_own = x + rng.normal(0.0, 1.0, 4) * np.sqrt(np.diag(r_own))
        z_own[IPSI] = model.wrap_angle(float(z_own[IPSI]))  # across the seam from x when near it
        for h, r, z, rows in [
            (np.eye(4), r_own, z_own, (IPSI,)),
            (H_RADAR, 100.0 * np.eye(2), x[[IX, IY]] + rng.normal(0.0, 10.0, 2), ()),
            (H_RADAR, _random_spd(rng, 2), x[[IX, IY]] + rng.normal(0.0, 10.0, 2), ()),
        ]:
            xn, pn, nis = ekf_update(x, p, z, h, r, rows)
            xr, pr, nisr = _ref_ekf_update(x, p, z, h, r, rows)
            _check_state(xn, xr)
            _close(pn, pr)
            assert nis == pytest.approx(nisr, rel=1e-11)
            np.testing.assert_array_equal(pn, pn.T)


def test_ekf_update_wraps_an_innovation_of_almost_2_pi() -> None:
    x = np.array([20.0, np.pi - 1e-3, 0.0, 0.0])
    z = np.array([20.0, -np.pi + 1e-3, 0.0, 0.0])
    xn, _, nis = ekf_update(x, np.eye(4), z, np.eye(4), np.eye(4), (IPSI,))
    xr, _, nisr = _ref_ekf_update(x, np.eye(4), z, np.eye(4), np.eye(4), (IPSI,))
    _check_state(xn, xr)
    assert nis == pytest.approx(nisr, rel=1e-11) and nis == pytest.approx(2e-6, rel=1e-6)


def test_ekf_update_of_a_singular_s_raises_as_numpy_does() -> None:
    with pytest.raises(np.linalg.LinAlgError):
        _ref_ekf_update(np.zeros(4), np.zeros((4, 4)), np.ones(2), H_RADAR, np.zeros((2, 2)))
    with pytest.raises(np.linalg.LinAlgError):
        ekf_update(np.zeros(4), np.zeros((4, 4)), np.ones(2), H_RADAR, np.zeros((2, 2)))
    with pytest.raises(np.linalg.LinAlgError):
        ekf_update_batch(np.zeros((1, 4)), np.zeros((1, 4, 4)), np.ones((1, 2)), H_RADAR, np.zeros((2, 2)))


def test_bad_shapes_raise_value_errors_not_garbage() -> None:
    x, p, q, u = np.zeros(4) + 10.0, np.eye(4), np.eye(4), np.zeros(2)
    with pytest.raises(ValueError, match="P"):
        ekf_predict(x, np.eye(3), u, TS, q)
    with pytest.raises(ValueError, match="u"):
        ekf_predict(x, p, np.zeros(3), TS, q)
    with pytest.raises(ValueError, match="H"):
        ekf_update(x, p, np.zeros(2), np.zeros((2, 3)), np.eye(2))
    with pytest.raises(ValueError, match="R"):
        ekf_update(x, p, np.zeros(2), H_RADAR, np.eye(3))
    with pytest.raises(ValueError, match="Q"):
        ekf_predict_batch(np.zeros((3, 4)), np.zeros((3, 4, 4)), None, TS, np.zeros((2, 4, 4)))
    with pytest.raises(ValueError, match="z"):
        ekf_update_batch(np.zeros((3, 4)), np.zeros((3, 4, 4)), np.zeros((2, 2)), H_RADAR, np.eye(2))


@pytest.mark.parametrize("near_seam", [False, True], ids=["any heading", "heading at the seam"])
@pytest.mark.parametrize("m", [0, 1, 7, 49])
def test_batched_predict_and_update_equal_the_numpy_formulation(m: int, near_seam: bool) -> None:
    rng = np.random.default_rng(5 + m)
    x = np.array([_random_state(rng, near_seam) for _ in range(m)]).reshape(m, 4)
    p = np.array([_random_spd(rng, scale=rng.uniform(0.1, 100.0)) for _ in range(m)]).reshape(m, 4, 4)
    u = rng.uniform(-5.0, 5.0, (m, 2))
    q = process_noise_cov(DEFAULT_TARGET_Q_STD, TS)
    q_each = np.array([_random_spd(rng) for _ in range(m)]).reshape(m, 4, 4)
    for uu in (u, None):
        for qq in (q, q_each):
            xn, pn = ekf_predict_batch(x, p, uu, TS, qq)
            xr, pr = _ref_ekf_predict_batch(x, p, uu, TS, qq)
            _check_state(xn, xr)
            _close(pn, pr)
    z = x[:, [IX, IY]] + rng.normal(0.0, 10.0, (m, 2))
    r_each = np.array([_random_spd(rng, 2) for _ in range(m)]).reshape(m, 2, 2)
    for rr in (100.0 * np.eye(2), r_each):
        xn, pn, nis = ekf_update_batch(x, p, z, H_RADAR, rr)
        xr, pr, nisr = _ref_ekf_update_batch(x, p, z, H_RADAR, rr)
        _check_state(xn, xr)
        _close(pn, pr)
        np.testing.assert_allclose(nis, nisr, rtol=1e-11)
    # the own sensors batched, with the heading row wrapped
    z4 = x + rng.normal(0.0, 0.05, (m, 4))
    z4[:, IPSI] = wrap_angles(z4[:, IPSI])
    xn, pn, nis = ekf_update_batch(x, p, z4, np.eye(4), np.diag([0.25, 4e-4, 25.0, 25.0]), (IPSI,))
    xr, pr, nisr = _ref_ekf_update_batch(x, p, z4, np.eye(4), np.diag([0.25, 4e-4, 25.0, 25.0]), (IPSI,))
    _check_state(xn, xr)
    _close(pn, pr)
    np.testing.assert_allclose(nis, nisr, rtol=1e-11)


def test_predict_constant_equals_the_numpy_formulation() -> None:
    rng = np.random.default_rng(6)
    for shape in [(), (1,), (5,), (3, 2)]:
        x = np.array([_random_state(rng, near_seam=bool(i % 2)) for i in range(int(np.prod(shape)))])
        x = x.reshape(shape + (4,))
        for n_steps in (0, 1, 50):
            got = predict_constant(x, n_steps, TS)
            ref = _ref_predict_constant(x, n_steps, TS)
            assert got.shape == ref.shape == shape + (n_steps + 1, 4)
            _close(got, ref)


# --------------------------------------------------------------------------- the fused class paths


def _own_run(rng: np.random.Generator, n: int, psi0: float) -> tuple[list[np.ndarray], list[np.ndarray]]:
    w_std = np.array([0.2, 0.02, 0.5, 0.5])
    std = np.array([0.5, 0.02, 5.0, 5.0])
    x = np.array([22.0, psi0, 100.0, -300.0])
    zs, us = [], []
    u = np.zeros(2)
    for k in range(n):
        z = x + std * rng.standard_normal(4)
        z[IPSI] = model.wrap_angle(float(z[IPSI]))
        zs.append(z)
        us.append(u)
        u = np.array([0.5 * np.sin(0.05 * k), 3.0 * np.sin(0.02 * k)])
        x = _ref_plant_step(x, u, TS, w_std, rng)
    return zs, us


@pytest.mark.parametrize("mean", ["rk4_step", "f_d"])
def test_own_ekf_fused_step_equals_the_pure_functions_and_the_numpy_formulation(mean: str) -> None:
    """A turning vehicle that crosses the heading seam: bit for bit the pure functions, 1e-12 numpy's."""
    rng = np.random.default_rng(7)
    fx = getattr(model, mean)
    q = process_noise_cov(np.array([0.2, 0.02, 0.5, 0.5]), TS)
    r = np.diag([0.5, 0.02, 5.0, 5.0]) ** 2
    zs, us = _own_run(rng, 300, np.pi - 0.3)
    ekf = OwnStateEKF(TS, q, r, 10.0, fx)
    xp, pp = init_own(zs[0], zs[1], TS, 10.0, us[1])
    xr, pr = xp.copy(), pp.copy()
    ekf.step(zs[0], us[0])
    ekf.step(zs[1], us[1])
    crossed = 0
    for z, u in zip(zs[2:], us[2:], strict=True):
        ekf.step(z, u)
        xp, pp = ekf_predict(xp, pp, u, TS, q, fx)
        xp, pp, nis = ekf_update(xp, pp, z, np.eye(4), r, (IPSI,))
        x0 = xr[IPSI]
        xr, pr = _ref_ekf_predict(xr, pr, u, TS, q, fx)
        xr, pr, nisr = _ref_ekf_update(xr, pr, z, np.eye(4), r, (IPSI,))
        crossed += int(np.sign(x0) != np.sign(xr[IPSI]) and abs(x0) > 3.0)
        np.testing.assert_array_equal(ekf.x, xp)
        np.testing.assert_array_equal(ekf.P, pp)
        assert ekf.nis == nis
        _check_state(ekf.x, xr)
        _close(ekf.P, pr)
        assert ekf.nis == pytest.approx(nisr, rel=1e-9)
    assert crossed > 0, "the run crossed the heading seam"


class _RefBank:
    """TrackerBank's steady state (every target measured every scan) on the numpy formulations."""

    def __init__(self, ids: np.ndarray, x: np.ndarray, p: np.ndarray) -> None:
        self.ids, self.x, self.p = ids, x, p
        self.q = process_noise_cov(DEFAULT_TARGET_Q_STD, TS)
        self.r = 100.0 * np.eye(2)
        self.flips = 0

    def step(self, ids: np.ndarray, z: np.ndarray) -> None:
        self.x, self.p = _ref_ekf_predict_batch(self.x, self.p, None, TS, self.q)
        order = np.argsort(ids)
        idx = np.searchsorted(self.ids, ids[order])
        xu, pu, _ = _ref_ekf_update_batch(self.x[idx], self.p[idx], z[order], H_RADAR, self.r)
        self.flips += int(np.count_nonzero(xu[:, IV] < 0.0))
        self.x[idx], self.p[idx] = flip_negative_speed(xu, pu)


@pytest.mark.parametrize("m", [2, 9, 49])
def test_tracker_bank_step_equals_the_numpy_formulation(m: int) -> None:
    rng = np.random.default_rng(8 + m)
    ids = np.arange(2, 2 + m, dtype=np.int64)
    truth = np.array([_random_state(rng, near_seam=i % 3 == 0) for i in range(m)])
    truth[:2, IV] = 0.3  # slow: their speed estimates go negative now and then (the flip)
    bank = TrackerBank(TS, r_std=10.0)
    ref: _RefBank | None = None
    for k in range(200):
        perm = rng.permutation(m)  # the radar's order is not the bank's
        z = truth[perm][:, [IX, IY]] + rng.normal(0.0, 10.0, (m, 2))
        bank.step(k * TS, ids[perm], z)
        if ref is None:
            if k == 1:  # both tracks start here, from init_target
                got_ids, x0, p0 = bank.states()
                ref = _RefBank(got_ids, x0, p0)
            truth[:, IX] += TS * truth[:, IV] * np.cos(truth[:, IPSI])
            truth[:, IY] += TS * truth[:, IV] * np.sin(truth[:, IPSI])
            continue
        ref.step(ids[perm], z)
        got_ids, xg, pg = bank.states()
        np.testing.assert_array_equal(got_ids, ref.ids)
        _check_state(xg, ref.x)
        _close(pg, ref.p, scale=float(np.max(np.abs(ref.p))))
        truth[:, IX] += TS * truth[:, IV] * np.cos(truth[:, IPSI])
        truth[:, IY] += TS * truth[:, IV] * np.sin(truth[:, IPSI])
    assert ref is not None and ref.flips > 0, "the negative-speed flip was exercised"


def test_a_target_standing_still_is_tracked_as_numpy_tracked_it() -> None:
    """Two identical returns start a track with V = 0 exactly; the target model never divides by V."""
    bank = TrackerBank(TS, r_std=10.0)
    ids = np.array([4], dtype=np.int64)
    z = np.array([[120.0, -40.0]])
    for k in range(2):
        bank.step(k * TS, ids, z)
    _, x, p = bank.states()
    assert x[0, IV] == 0.0
    ref = _RefBank(ids, x, p)
    for k in range(2, 30):
        bank.step(k * TS, ids, z)
        ref.step(ids, z)
        _, xg, pg = bank.states()
        assert np.all(np.isfinite(xg)) and np.all(np.isfinite(pg))
        _check_state(xg, ref.x)
        _close(pg, ref.p)
    xb, pb = ekf_predict_batch(np.zeros((1, 4)), np.eye(4)[None], None, TS, np.eye(4))
    np.testing.assert_array_equal(xb, np.zeros((1, 4)))


# --------------------------------------------------------------------------- model and guidance


@pytest.mark.parametrize("substeps", [1, 4])
def test_plant_step_equals_the_numpy_formulation(substeps: int) -> None:
    rng = np.random.default_rng(9)
    for i in range(300):
        x = _random_state(rng, near_seam=i % 2 == 0)
        u = rng.uniform(-10.0, 10.0, 2)
        w_std = rng.uniform(0.0, 1.0, 4)
        seed = int(rng.integers(1 << 30))
        got = model.plant_step(x, u, TS, w_std, np.random.default_rng(seed), substeps)
        ref = _ref_plant_step(x, u, TS, w_std, np.random.default_rng(seed), substeps)
        _check_state(got, ref)


def test_plant_step_draws_the_same_noise_as_before() -> None:
    a, b = np.random.default_rng(10), np.random.default_rng(10)
    x = np.array([25.0, 0.0, 0.0, 0.0])
    model.plant_step(x, np.zeros(2), TS, np.ones(4), a)
    _ref_plant_step(x, np.zeros(2), TS, np.ones(4), b)
    assert a.standard_normal() == b.standard_normal()


def test_rollout_equals_the_numpy_formulation() -> None:
    rng = np.random.default_rng(11)
    for n in (0, 1, 50, 200):
        for i in range(20):
            x0 = _random_state(rng, near_seam=i % 2 == 0)
            u = rng.normal(0.0, 2.0, (n, 2))
            _close(model.rollout(x0, u, TS), _ref_rollout(x0, u, TS))


@pytest.mark.parametrize(
    "segments",
    [
        [(40.0, 0.0)],
        [(40.0, 0.0), (40.0, np.deg2rad(3.0)), (70.0, 0.0)],
        [(10.0, np.deg2rad(-6.0)), (5.0, 5e-13), (20.0, np.deg2rad(2.0)), (1.0, 0.0)],
    ],
    ids=["level", "paper", "turns and a near-zero rate"],
)
def test_path_pose_equals_the_numpy_formulation(segments: Sequence[tuple[float, float]]) -> None:
    rng = np.random.default_rng(12)
    total = sum(d for d, _ in segments)
    t = np.concatenate([[0.0, 10.0, 40.0, 80.0, total, total + 100.0], rng.uniform(0.0, total + 50.0, 200)])
    for heading in (0.0, np.pi, -2.0):
        pos, hdg = path_pose(t, 25.0, heading, (100.0, -50.0), segments)
        pr, hr = path_pose_many(t, 25.0, heading, (100.0, -50.0), segments)
        _close(pos, pr)
        _close(hdg, hr)


# --------------------------------------------------------------------------- compilation


def _run(code: str) -> str:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    res = subprocess.run(
        [sys.executable, "-W", "error", "-c", code], env=env, capture_output=True, text=True, timeout=600, check=False
    )
    assert res.returncode == 0, res.stderr
    return res.stdout.strip().splitlines()[-1]


@pytest.mark.integration  # a process of its own
def test_importing_the_numerics_compiles_nothing_and_model_and_guidance_do_not_load_numba() -> None:
    code = (
        "import sys, json\n"
        "import sitl_formation.plant.model, sitl_formation.guidance.path, sitl_formation.config.scenario, sitl_formation.plant.sensors\n"
        "light = 'numba' not in sys.modules\n"
        "import sitl_formation.estimation.ekf, sitl_formation.brain.warmup\n"
        "from sitl_formation.estimation import _ekf_kernels\n"
        "from sitl_formation.plant import _model_kernels\n"
        "from sitl_formation.guidance import _path_kernels as _guidance_kernels\n"
        "n = sum(len(f.signatures) for m in (_ekf_kernels, _model_kernels, _guidance_kernels)\n"
        "        for f in vars(m).values() if hasattr(f, 'signatures'))\n"
        "print(json.dumps([light, n]))\n"
    )
    assert json.loads(_run(code)) == [True, 0]


@pytest.mark.integration  # a process of its own
def test_after_the_warmup_a_flight_compiles_nothing() -> None:
    """Every kernel a tick calls is loaded by ``warmup()``, in the specialization the flight uses.

    The paper's first 40 s (on the links, then on radar after the kill at 30 s) and vee-10 with the
    separation term: the number of compiled signatures of every kernel is the same before and after.
    """
    code = (
        "import json\n"
        "from sitl_formation.control import _kernels as kn\n"
        "from sitl_formation.brain.warmup import warmup\n"
        "from sitl_formation.estimation import _ekf_kernels\n"
        "from sitl_formation.plant import _model_kernels\n"
        "from sitl_formation.guidance import _path_kernels as _guidance_kernels\n"
        "from sitl_formation.config.load import load_scenario\n"
        "from sitl_formation.sim.simulate import simulate\n"
        "mods = (kn, _ekf_kernels, _model_kernels, _guidance_kernels)\n"
        "def count():\n"
        "    return {m.__name__ + '.' + k: len(f.signatures) for m in mods for k, f in vars(m).items()\n"
        "            if hasattr(f, 'signatures')}\n"
        "warmup()\n"
        "before = count()\n"
        "simulate(load_scenario('paper', overrides={'duration_s': 40.0}))\n"
        "simulate(load_scenario('vee-10', overrides={'duration_s': 3.0}))\n"
        "after = count()\n"
        "print(json.dumps({k: [before[k], after[k]] for k in after if after[k] != before[k]}))\n"
    )
    assert json.loads(_run(code)) == {}


def test_read_only_and_strided_inputs_reuse_the_compiled_kernels() -> None:
    """A read-only or Fortran-ordered array is copied, not compiled for (numba specializes on both)."""
    from sitl_formation.estimation import _ekf_kernels
    from sitl_formation.plant import _model_kernels

    ekf = OwnStateEKF(TS, 1e-3 * np.eye(4), np.eye(4), 10.0)
    x = np.array([20.0, 0.1, 0.0, 0.0])
    u = np.array([0.5, 1.0])
    for _ in range(3):
        ekf.step(x, u)
    model.plant_step(x, u, TS, np.zeros(4), np.random.default_rng(0))
    n_own, n_plant = len(_ekf_kernels.own_step.signatures), len(_model_kernels.plant_step.signatures)
    ro = x.copy()
    ro.setflags(write=False)
    strided = np.repeat(x, 2)[::2]
    for z in (ro, strided):
        ekf.step(z, u)
        model.plant_step(z, u, TS, np.zeros(4), np.random.default_rng(0))
    assert len(_ekf_kernels.own_step.signatures) == n_own
    assert len(_model_kernels.plant_step.signatures) == n_plant
