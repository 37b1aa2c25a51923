"""The IMM radar tracker (estimation.imm): the kernel against the numpy cycle, the bank's bookkeeping with
its extra rows, which model it believes, filter consistency on a target that switches between straight
flight and a turn, the predicted arc in a turn, and what it is for: a steadier heading in straight flight
than the coordinated-turn tracker's, and a shorter overshoot when a turn ends."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from sitl_formation.config.load import load_scenario
from sitl_formation.errors import ScenarioError
from sitl_formation.estimation.imm import (
    DEFAULT_IMM_SWITCH,
    STRAIGHT_MODEL,
    TURN_MODEL,
    IMMTrackerBank,
    imm_cycle,
    model_noise,
    switching,
)
from sitl_formation.estimation.turn import (
    DEFAULT_TURN_Q_STD,
    JOMEGA,
    JPSI,
    JX,
    JY,
    NT,
    TurnTrackerBank,
    ct_step,
    predict_turn,
)
from sitl_formation.state import IX, IY, wrap_angles

TS = 0.1
R_STD = 10.0


def _leg_path(rng: np.random.Generator, legs: tuple[tuple[int, float], ...]) -> np.ndarray:
    """True CT states (n, 5) at 25 m/s flying ``legs`` of (samples, turn rate deg/s) in order, with the
    position noise the trackers assume (0.1 m/s, ``DEFAULT_TURN_Q_STD``)."""
    x = np.array([25.0, rng.uniform(-np.pi, np.pi), 0.0, 0.0, 0.0])
    out = []
    for n, rate in legs:
        for _ in range(n):
            x[JOMEGA] = np.deg2rad(rate)
            x = ct_step(x, TS)
            x[[JX, JY]] += rng.normal(0.0, TS * DEFAULT_TURN_Q_STD[JX], 2)
            out.append(x.copy())
    return np.array(out)


def _feed(bank: IMMTrackerBank | TurnTrackerBank, truth: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Track ``truth`` (n, 5) with 10 m radar at 10 Hz; the estimates (n, 5), NaN before the track exists."""
    est = np.full_like(truth, np.nan)
    for k, x in enumerate(truth):
        bank.step(k * TS, np.array([1]), (x[[JX, JY]] + rng.normal(0.0, R_STD, 2))[None])
        e = bank.estimate(1)
        if e is not None:
            est[k] = e[0]
    return est


# --------------------------------------------------------------------------- the kernel


def test_the_bank_kernel_equals_the_numpy_cycle_through_a_turn_and_a_missed_return() -> None:
    rng = np.random.default_rng(3)
    truth = _leg_path(rng, ((150, 0.0), (200, 3.0), (150, 0.0)))
    bank = IMMTrackerBank(TS, r_std=R_STD)
    q, trans, r = model_noise(DEFAULT_TURN_Q_STD, TS), switching(DEFAULT_IMM_SWITCH), R_STD**2 * np.eye(2)
    z = truth[:, [JX, JY]] + rng.normal(0.0, R_STD, (len(truth), 2))
    bank.step(0.0, np.array([1]), z[:1])
    bank.step(TS, np.array([1]), z[1:2])
    xm, pm, mu = bank._xm[0].copy(), bank._pm[0].copy(), bank._mu[0].copy()
    for k in range(2, len(truth)):
        missed = k == 300  # one scan without this target: predict and remix only
        bank.step(k * TS, np.array([], dtype=np.int64) if missed else np.array([1]), z[k : k + 1][: 0 if missed else 1])
        xm, pm, mu = imm_cycle(xm, pm, mu, None if missed else z[k], TS, q, trans, r)
        np.testing.assert_allclose(bank._xm[0], xm, rtol=0, atol=1e-8)
        np.testing.assert_allclose(bank._pm[0], pm, rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(bank._mu[0], mu, rtol=0, atol=1e-10)
    est = bank.estimate(1)
    assert est is not None
    w = mu[:, None]
    d = xm - xm[TURN_MODEL]
    d[:, JPSI] = wrap_angles(d[:, JPSI])
    np.testing.assert_allclose(est[0][[0, 2, 3, 4]], (xm[TURN_MODEL] + (w * d).sum(axis=0))[[0, 2, 3, 4]], atol=1e-9)


def test_tracks_start_with_both_models_alike_and_the_straight_one_not_turning_and_are_dropped() -> None:
    bank = IMMTrackerBank(TS, r_std=R_STD, drop_after_s=0.5)
    ids = np.array([4, 9])
    bank.step(0.0, ids, np.array([[0.0, 0.0], [100.0, 0.0]]))
    assert bank.ids.tolist() == [] and bank.model_probabilities(4) is None
    bank.step(TS, ids, np.array([[2.5, 0.0], [100.0, 2.5]]))
    assert bank.ids.tolist() == [4, 9]
    np.testing.assert_array_equal(bank.model_probabilities(9), [0.5, 0.5])
    assert bank._xm.shape == (2, 2, NT) and bank._pm.shape == (2, 2, NT, NT)
    assert np.all(bank._xm[:, STRAIGHT_MODEL, JOMEGA] == 0.0)
    for k in range(2, 8):  # 9 goes silent: dropped after 0.5 s, 4 flies on, rows kept in step
        bank.step(k * TS, np.array([4]), np.array([[2.5 * k, 0.0]]))
    assert bank.ids.tolist() == [4]
    assert bank._xm.shape[0] == bank._pm.shape[0] == bank._mu.shape[0] == 1
    est = bank.estimate(4)
    assert est is not None and abs(est[0][0] - 25.0) < 25.0


def test_the_bank_rejects_bad_settings_and_the_scenario_names_the_key() -> None:
    for switch in ((0.0, 0.1), (0.1, 1.0), (1.5, 0.1)):
        with pytest.raises(ValueError, match="IMMTrackerBank.switch must be 2 probabilities in"):
            IMMTrackerBank(TS, switch=switch)
    with pytest.raises(ValueError, match="IMMTrackerBank.q_std must be 5"):
        IMMTrackerBank(TS, q_std=(1.0, 1.0, 1.0, 1.0))
    with pytest.raises(ScenarioError, match="estimation.tracker_imm_switch"):
        load_scenario("paper", {"estimation.tracker_imm_switch": [0.005, 1.0]})
    assert load_scenario("paper").estimation.tracker_model == "imm"


# --------------------------------------------------------------------------- what it believes


def test_it_believes_the_straight_model_on_a_straight_leg_and_the_turn_in_a_turn() -> None:
    """Mean model probabilities over the last 10 s of a 40-s straight leg and of a following 40-s 3 deg/s
    turn, over 5 seeds: the turning model above 0.8 in the turn, the straight one above 0.6 on the straight
    leg (its prior is 0.29, the quicker switch into a turn: ``DEFAULT_IMM_SWITCH``; about 0.7 measured)."""
    straight, turning = [], []
    for seed in range(5):
        rng = np.random.default_rng(20 + seed)
        truth = _leg_path(rng, ((400, 0.0), (400, 3.0)))
        bank = IMMTrackerBank(TS, r_std=R_STD)
        for k, x in enumerate(truth):
            bank.step(k * TS, np.array([1]), (x[[JX, JY]] + rng.normal(0.0, R_STD, 2))[None])
            mu = bank.model_probabilities(1)
            if mu is not None and 300 <= k < 400:
                straight.append(mu[STRAIGHT_MODEL])
            if mu is not None and k >= 700:
                turning.append(mu[TURN_MODEL])
    assert np.mean(straight) > 0.6 and np.mean(turning) > 0.8, (np.mean(straight), np.mean(turning))


# --------------------------------------------------------------------------- consistency


def test_nis_lies_within_its_chi_square_bounds_on_a_target_that_turns_and_flies_straight() -> None:
    """Monte Carlo consistency (Bar-Shalom et al., Sec. 5.4) of the IMM's NIS, against the mixture's
    prediction: on targets flying straight legs and 3 deg/s turns in turn (30 s each), the run-averaged NIS
    after the start-up lies in the two-sided 95 % interval of chi2(2 runs) / runs for at least 85 % of the
    samples, and its mean is within 10 % of 2. The mixture's NEES (5 dof) is not overconfident where the
    target keeps its model (from 15 s after a change to the next: mean at most 1.2 x 5; about 2.5 measured,
    the mixture's spread between the models makes it cautious). Where a turn begins the step of the turn
    rate is far outside either model's noise, and the NEES runs about 7 x 5 for some 10 s (the turn tracker's
    is high there too): a known limit, the reason the guidance is judged on flights, not on the NEES."""
    runs, legs = 20, ((300, 0.0), (300, 3.0), (300, 0.0), (300, -3.0))
    steps = sum(n for n, _ in legs)
    nis = np.full((runs, steps), np.nan)
    nees = np.full((runs, steps), np.nan)
    for i in range(runs):
        rng = np.random.default_rng(40 + i)
        truth = _leg_path(rng, legs)
        bank = IMMTrackerBank(TS, r_std=R_STD)
        for k, x in enumerate(truth):
            bank.step(k * TS, np.array([1]), (x[[JX, JY]] + rng.normal(0.0, R_STD, 2))[None])
            est = bank.estimate(1)
            if est is None:
                continue
            nis[i, k] = bank.nis[0]
            e = est[0] - x
            e[JPSI] = wrap_angles(e[JPSI])
            nees[i, k] = e @ np.linalg.solve(est[1], e)
    after = nis[:, 200:]
    avg = after.mean(axis=0)
    lo, hi = stats.chi2.ppf([0.025, 0.975], 2 * runs) / runs
    assert np.mean((avg >= lo) & (avg <= hi)) >= 0.85, np.mean((avg >= lo) & (avg <= hi))
    assert abs(after.mean() / 2.0 - 1.0) < 0.1, after.mean()
    steady = np.r_[150:300, 450:600, 750:900, 1050:1200]
    assert np.mean(nees[:, steady]) <= 1.2 * NT, np.mean(nees[:, steady])
    onset = np.r_[300:400, 900:1000]
    assert np.mean(nees[:, onset]) > 2.0 * NT, np.mean(nees[:, onset])  # the limit above, as measured


# --------------------------------------------------------------------------- what it is for


def test_a_turning_leaders_predicted_arc_stays_near_the_truth_over_the_horizon() -> None:
    """As the turn tracker's test: after 20 s of a steady 3 deg/s turn, the 5-s prediction along the
    mixture's arc is within 10 m of the true arc at its worst point on average over 10 seeds."""
    horizon, worst = 50, []
    for seed in range(10):
        rng = np.random.default_rng(100 + seed)
        x0 = np.array([25.0, rng.uniform(-np.pi, np.pi), np.deg2rad(3.0), 0.0, 0.0])
        truth = predict_turn(x0, 450, TS)
        bank = IMMTrackerBank(TS, r_std=R_STD)
        for k in range(400):
            bank.step(k * TS, np.array([1]), (truth[k, IX : IY + 1] + rng.normal(0.0, R_STD, 2))[None])
            if k < 200:
                continue
            est = bank.estimate(1)
            assert est is not None
            pred = predict_turn(est[0], horizon, TS)[:, IX : IY + 1]
            worst.append(float(np.max(np.hypot(*(pred - truth[k : k + horizon + 1, IX : IY + 1]).T))))
    assert np.mean(worst) < 10.0, np.mean(worst)


def test_its_heading_is_steadier_in_straight_flight_and_it_stops_turning_sooner_than_the_turn_tracker() -> None:
    """The paper's leader path in miniature (40 s straight, a 40-s 3 deg/s turn, 40 s straight), 10 seeds,
    both trackers on the same returns: over the straight legs after start-up the IMM's heading error is at
    most 0.7 of the turn tracker's (RMS; about 0.6 measured), and over the 10 s after the turn ends at most
    0.9 of it."""
    legs = ((400, 0.0), (400, 3.0), (400, 0.0))
    err: dict[str, list[np.ndarray]] = {"imm": [], "turn": []}
    for seed in range(10):
        truth = _leg_path(np.random.default_rng(200 + seed), legs)
        for name, bank in (("imm", IMMTrackerBank(TS, r_std=R_STD)), ("turn", TurnTrackerBank(TS, r_std=R_STD))):
            est = _feed(bank, truth, np.random.default_rng(300 + seed))  # the same returns for both
            err[name].append(wrap_angles(est[:, JPSI] - truth[:, JPSI]))
    e = {k: np.array(v) for k, v in err.items()}
    straight = np.r_[200:400, 900:1200]
    after_turn = np.r_[800:900]

    def rms(a: np.ndarray) -> float:
        return float(np.sqrt(np.mean(a**2)))

    assert rms(e["imm"][:, straight]) <= 0.7 * rms(e["turn"][:, straight]), (
        rms(e["imm"][:, straight]),
        rms(e["turn"][:, straight]),
    )
    assert rms(e["imm"][:, after_turn]) <= 0.9 * rms(e["turn"][:, after_turn]), (
        rms(e["imm"][:, after_turn]),
        rms(e["turn"][:, after_turn]),
    )
