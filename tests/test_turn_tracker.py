"""The coordinated-turn radar tracker (estimation.turn): kernels against numpy, the Jacobian against finite
differences, the bank's bookkeeping, filter consistency (NEES / NIS within chi-square bounds on seeded runs
of a turning target), and the predicted arc of a turning leader against the truth."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sitl_formation.estimation import _turn_kernels as tk
from sitl_formation.estimation.ekf import TrackerBank, init_target, predict_constant
from sitl_formation.estimation.turn import (
    DEFAULT_TURN_Q_STD,
    JOMEGA,
    JPSI,
    JV,
    JX,
    JY,
    NT,
    TurnTrackerBank,
    ct_jacobian,
    ct_predict_update,
    ct_step,
    predict_turn,
    to_state,
)
from sitl_formation.state import IPSI, IV, IX, IY, wrap_angles

TS = 0.1
R_STD = 10.0


def _states(rng: np.random.Generator, n: int) -> np.ndarray:
    """Random CT states: speeds 15-40 m/s, any heading, turn rates from straight (0, 1e-9) to 0.4 rad/s."""
    x = np.empty((n, NT))
    x[:, JV] = rng.uniform(15.0, 40.0, n)
    x[:, JPSI] = rng.uniform(-np.pi, np.pi, n)
    x[:, JOMEGA] = rng.uniform(-0.4, 0.4, n)
    x[:, JX], x[:, JY] = rng.normal(0.0, 500.0, n), rng.normal(0.0, 500.0, n)
    x[0, JOMEGA], x[1, JOMEGA], x[2, JOMEGA] = 0.0, 1e-9, -2e-3  # straight, the series, just past it
    return x


def _spd(rng: np.random.Generator) -> np.ndarray:
    a = rng.normal(0.0, 1.0, (NT, NT))
    return a @ a.T + NT * np.eye(NT)


# --------------------------------------------------------------------------- the model


def test_the_mean_step_and_jacobian_kernel_equal_the_numpy_formulation() -> None:
    rng = np.random.default_rng(1)
    for x in _states(rng, 40):
        xn, f = tk.ct_mean_jac(x, TS)
        np.testing.assert_allclose(xn, ct_step(x, TS), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(f, ct_jacobian(x, TS), rtol=1e-12, atol=1e-12)


def test_the_jacobian_matches_central_finite_differences() -> None:
    rng = np.random.default_rng(2)
    for x in _states(rng, 20):
        f = ct_jacobian(x, TS)
        fd = np.empty((NT, NT))
        for j in range(NT):
            h = 1e-6 * max(1.0, abs(x[j]))
            e = np.zeros(NT)
            e[j] = h
            d = ct_step(x + e, TS) - ct_step(x - e, TS)
            d[JPSI] = wrap_angles(d[JPSI])
            fd[:, j] = d / (2.0 * h)
        np.testing.assert_allclose(f, fd, rtol=1e-6, atol=1e-7)


def test_a_constant_turn_is_flown_on_its_circle() -> None:
    """The mean step is exact for constant V and omega: every point lies on the circle of radius V / omega."""
    x = np.array([25.0, 0.3, np.deg2rad(3.0), 100.0, -50.0])
    radius = x[JV] / x[JOMEGA]
    # centre to the right of the velocity (a right turn, y east): heading + 90 deg
    centre = x[[JX, JY]] + radius * np.array([np.cos(x[JPSI] + np.pi / 2), np.sin(x[JPSI] + np.pi / 2)])
    traj = predict_turn(x, 600, TS)
    np.testing.assert_allclose(np.hypot(*(traj[:, IX : IY + 1] - centre).T), radius, rtol=1e-10)
    step = x
    for k in range(1, 51):
        step = ct_step(step, TS)
        np.testing.assert_allclose(traj[k, IX : IY + 1], step[[JX, JY]], rtol=0, atol=1e-9)
        assert traj[k, IPSI] == pytest.approx(float(step[JPSI]), abs=1e-12)
    assert traj[10, IPSI] == pytest.approx(float(wrap_angles(x[JPSI] + 10 * TS * x[JOMEGA])), abs=1e-12)


def test_predict_turn_kernel_equals_the_closed_form_and_straight_is_predict_constant() -> None:
    rng = np.random.default_rng(3)
    xs = _states(rng, 30)
    got = predict_turn(xs, 50, TS)
    assert got.shape == (30, 51, 4)
    k = np.arange(51) * TS
    for x, g in zip(xs, got, strict=True):
        a = 0.5 * x[JOMEGA] * k
        sinc = np.sinc(a / np.pi)  # numpy's sinc is sin(pi t) / (pi t)
        np.testing.assert_allclose(g[:, IX], x[JX] + x[JV] * k * np.cos(x[JPSI] + a) * sinc, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(g[:, IY], x[JY] + x[JV] * k * np.sin(x[JPSI] + a) * sinc, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(g[:, IPSI], wrap_angles(x[JPSI] + x[JOMEGA] * k), atol=1e-12)
        np.testing.assert_array_equal(g[:, IV], x[JV])
    straight = xs[0]
    np.testing.assert_allclose(predict_turn(straight, 50, TS), predict_constant(to_state(straight), 50, TS), atol=1e-9)
    with pytest.raises(ValueError, match="shape"):
        predict_turn(np.zeros(4), 5, TS)


# --------------------------------------------------------------------------- the bank


def test_the_bank_step_kernel_equals_the_numpy_filter() -> None:
    """Three targets tracked 200 samples, one missing every 7th scan: every track as ct_predict_update says."""
    rng = np.random.default_rng(4)
    q = np.diag((TS * np.asarray(DEFAULT_TURN_Q_STD)) ** 2)
    r = R_STD**2 * np.eye(2)
    bank = TurnTrackerBank(TS, r_std=R_STD, drop_after_s=2.0)
    truth = _states(rng, 3)
    truth[:, JOMEGA] = [0.0, 0.05, -0.1]
    p0 = np.diag([2 * R_STD**2 / TS**2, np.pi**2, 0.1**2, R_STD**2, R_STD**2])
    ref: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # the numpy filter of each live track
    first: dict[int, np.ndarray] = {}  # ids seen once
    for k in range(200):
        truth = np.array([ct_step(x, TS) for x in truth])
        ids = np.array([s for s in (5, 6, 7) if not (s == 6 and k % 7 == 3)], dtype=np.int64)
        z = np.array([truth[s - 5, [JX, JY]] + rng.normal(0.0, R_STD, 2) for s in ids])
        bank.step(k * TS, ids, z)
        returns = dict(zip(ids.tolist(), z, strict=True))
        for s, (x, p) in list(ref.items()):  # live tracks: predict, update if measured
            x, p, nis = ct_predict_update(x, p, returns.get(s), TS, q, r)
            if s in returns and x[JV] < 0.0:  # the bank's flip: the same velocity with V > 0
                j = np.diag([-1.0, 1.0, 1.0, 1.0, 1.0])
                x, p = j @ x, j @ p @ j
                x[JPSI] = wrap_angles(x[JPSI] + np.pi)
            ref[s] = (x, p)
            if s in returns:
                assert bank.nis[ids.tolist().index(s)] == pytest.approx(nis, rel=1e-9)
        for s, zs in returns.items():  # the second return of an id starts its track (eq. 10, omega = 0)
            if s in first:
                x4, _ = init_target(first.pop(s), zs, TS, 1.0)
                ref[s] = (np.array([x4[IV], x4[IPSI], 0.0, x4[IX], x4[IY]]), p0.copy())
            elif s not in ref:
                first[s] = zs
        for s, (x, p) in ref.items():
            est = bank.estimate(s)
            assert est is not None
            np.testing.assert_allclose(est[0], x, rtol=1e-12, atol=1e-9)
            np.testing.assert_allclose(est[1], p, rtol=1e-9, atol=1e-9)
    assert bank.ids.tolist() == [5, 6, 7]


def test_a_track_starts_at_the_second_return_with_eq_10_and_no_turn_and_is_dropped() -> None:
    bank = TurnTrackerBank(TS, r_std=R_STD, drop_after_s=0.5)
    bank.step(0.0, np.array([3]), np.array([[0.0, 0.0]]))
    assert bank.estimate(3) is None
    bank.step(TS, np.array([3]), np.array([[2.0, 2.0]]))
    est = bank.estimate(3)
    assert est is not None
    x, p = est
    assert x.shape == (5,) and p.shape == (5, 5)
    assert x[JV] == pytest.approx(np.hypot(2.0, 2.0) / TS) and x[JPSI] == pytest.approx(np.pi / 4)
    assert x[JOMEGA] == 0.0 and (x[JX], x[JY]) == (2.0, 2.0)
    np.testing.assert_allclose(np.diag(p), [2 * R_STD**2 / TS**2, np.pi**2, 0.1**2, R_STD**2, R_STD**2])
    for k in range(2, 7):  # no returns: coasts, then dropped 0.5 s after its last one
        bank.step(k * TS, np.empty(0, dtype=np.int64), np.empty((0, 2)))
    assert bank.estimate(3) is None and bank.ids.size == 0


def test_the_bank_rejects_bad_settings() -> None:
    with pytest.raises(ValueError, match="TurnTrackerBank.q_std must be 5"):
        TurnTrackerBank(TS, q_std=DEFAULT_TURN_Q_STD[:4])
    with pytest.raises(ValueError, match="TurnTrackerBank.p0_lambda"):
        TurnTrackerBank(TS, p0_lambda=np.ones(4))
    with pytest.raises(ValueError, match="TrackerBank.q_std must be 4"):
        TrackerBank(TS, q_std=DEFAULT_TURN_Q_STD)


# --------------------------------------------------------------------------- consistency


def _turning_runs(
    seed: int, runs: int, steps: int, q_truth: np.ndarray, q_filter: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """NEES (runs, steps) and NIS (runs, steps) of a bank with process noise ``q_filter`` on targets that fly
    the CT model with process noise ``q_truth``, starting in a 3 deg/s right turn; NaN before the track exists."""
    rng = np.random.default_rng(seed)
    nees = np.full((runs, steps), np.nan)
    nis = np.full((runs, steps), np.nan)
    for i in range(runs):
        x = np.array([25.0, rng.uniform(-np.pi, np.pi), np.deg2rad(3.0), 0.0, 0.0])
        bank = TurnTrackerBank(TS, q_filter, R_STD)
        for k in range(steps):
            x = ct_step(x, TS) + rng.normal(0.0, 1.0, NT) * (TS * q_truth)
            bank.step(k * TS, np.array([1]), (x[[JX, JY]] + rng.normal(0.0, R_STD, 2))[None])
            est = bank.estimate(1)
            if est is None:
                continue
            e = est[0] - x
            e[JPSI] = wrap_angles(e[JPSI])
            nees[i, k] = e @ np.linalg.solve(est[1], e)
            nis[i, k] = bank.nis[0]
    return nees, nis


def test_nees_and_nis_lie_within_their_chi_square_bounds_on_a_turning_target() -> None:
    """Monte Carlo consistency (Bar-Shalom et al., Sec. 5.4): on targets flying the filter's model, the
    run-averaged NEES of the samples after the start-up and the settling of the heading (20 s) lies in the
    two-sided 95 % interval of chi2(5 runs) / runs for at least 85 % of the samples, and the NIS likewise with
    2 dof; over all those samples both averages are within 10 % of their dof. (The EKF's NEES runs about 6 %
    above its 5 dof here: the linearization; an overconfident filter is far outside, see the next test.)"""
    runs, steps = 25, 450
    q = np.asarray(DEFAULT_TURN_Q_STD)
    nees, nis = _turning_runs(7, runs, steps, q, q)
    for vals, dof in ((nees[:, 200:], NT), (nis[:, 200:], 2)):
        avg = vals.mean(axis=0)
        lo, hi = stats.chi2.ppf([0.025, 0.975], dof * runs) / runs
        inside = np.mean((avg >= lo) & (avg <= hi))
        assert inside >= 0.85, (dof, inside, avg.mean())
        assert abs(vals.mean() / dof - 1.0) < 0.1, (dof, vals.mean())


def test_an_overconfident_tracker_fails_the_same_nees_test() -> None:
    """The check above can fail: the same kind of targets tracked with a tenth of the turn-rate noise they
    fly with give a NEES far above its 5 dof."""
    runs, steps = 10, 450
    q = np.asarray(DEFAULT_TURN_Q_STD)
    q_low = q.copy()
    q_low[JOMEGA] *= 0.1
    nees, _ = _turning_runs(8, runs, steps, q, q_low)
    lo, hi = stats.chi2.ppf([0.025, 0.975], NT * runs) / runs
    assert np.mean(nees[:, 200:]) > 1.5 * NT
    assert np.mean(nees[:, 200:].mean(axis=0) <= hi) < 0.5


# --------------------------------------------------------------------------- the predicted arc


def test_a_turning_leaders_predicted_arc_stays_near_the_truth_over_the_horizon() -> None:
    """A leader in the paper's steady 3 deg/s turn at 25 m/s, seen by the paper's 10 m radar at 10 Hz: after
    20 s of tracking, the 5-s prediction along the estimated arc is within 10 m of the true arc at its worst
    point (mean over the next 20 s of ticks and 10 seeds; about 6 m measured), and within 25 m at the 99th
    percentile; the paper's constant model, predicting straight on, is off by more than 15 m on average (the
    arc leaves the tangent by V omega T^2 / 2 = 16 m in 5 s) and by several times the turn model's."""
    horizon = 50
    worst_turn, worst_const = [], []
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        x0 = np.array([25.0, rng.uniform(-np.pi, np.pi), np.deg2rad(3.0), 0.0, 0.0])
        truth = predict_turn(x0, 450, TS)  # (451, 4), the exact arc
        turn, const = TurnTrackerBank(TS, r_std=R_STD), TrackerBank(TS, r_std=R_STD)
        for k in range(400):
            z = (truth[k, IX : IY + 1] + rng.normal(0.0, R_STD, 2))[None]
            turn.step(k * TS, np.array([1]), z)
            const.step(k * TS, np.array([1]), z)
            if k < 200:
                continue
            fut = truth[k : k + horizon + 1, IX : IY + 1]
            et, ec = turn.estimate(1), const.estimate(1)
            assert et is not None and ec is not None
            pt = predict_turn(et[0], horizon, TS)[:, IX : IY + 1]
            pc = predict_constant(ec[0], horizon, TS)[:, IX : IY + 1]
            worst_turn.append(float(np.max(np.hypot(*(pt - fut).T))))
            worst_const.append(float(np.max(np.hypot(*(pc - fut).T))))
    assert np.mean(worst_turn) < 10.0, np.mean(worst_turn)
    assert np.percentile(worst_turn, 99) < 25.0, np.percentile(worst_turn, 99)
    assert np.mean(worst_const) > max(15.0, 3.0 * np.mean(worst_turn)), (np.mean(worst_const), np.mean(worst_turn))
