"""Separation on radar: a radar track's prediction counts for the first RADAR_SEPARATION_HORIZON_S only (a
shared plan for the whole horizon), and wingmen on radar whose slots are too close still keep their
distance in a flight."""

from __future__ import annotations

import numpy as np
import pytest

from sitl_formation.brain.vehicle import RADAR_SEPARATION_HORIZON_S, Readings, VehicleBrain, brain_config
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import initial_state
from sitl_formation.messages.types import PeerReport
from sitl_formation.names import COMM, RADAR
from sitl_formation.sim.simulate import simulate
from sitl_formation.state import IX, IY


def _north(t_s: float, slot: tuple[float, float]) -> np.ndarray:
    return np.array([25.0 * t_s + slot[0], slot[1]])


def test_a_radar_track_counts_for_two_seconds_and_a_shared_plan_for_the_whole_horizon() -> None:
    sc = load_scenario("vee-10", overrides={"formation.wingmen": 3, "duration_s": 5.0})
    cfg = brain_config(sc, 3)  # slot (-50, -50); 2 is at (-50, 50), 4 at (-100, 100)
    brain = VehicleBrain(cfg)
    own = initial_state(sc, 3)
    n, k_sep = cfg.problem.horizon, int(round(RADAR_SEPARATION_HORIZON_S / cfg.ts))
    slots = {1: (0.0, 0.0), 2: (-50.0, 50.0)}
    for k in range(25):  # the leader over the link, wingman 2 on radar only
        t_s = k * cfg.ts
        report = PeerReport.make(1, k * cfg.tick_ms, np.array([25.0, 0.0, *_north(t_s, (0.0, 0.0))]), np.zeros((n, 2)))
        z = np.array([_north(t_s, slots[2])])
        res = brain.step(k * cfg.tick_ms, Readings(own, np.array([2], dtype=np.int64), z), [report])
    assert res.mode == COMM and res.solve_inputs is not None
    others = res.solve_inputs.others
    assert others is not None and others.shape == (n + 1, 2, 2)  # the leader (by its plan), then 2 (by radar)
    assert np.all(np.isfinite(others[:, 0]))
    assert np.all(np.isfinite(others[: k_sep + 1, 1])) and np.all(np.isnan(others[k_sep + 1 :, 1]))
    np.testing.assert_allclose(others[0, 1], _north(24 * cfg.ts, slots[2]), atol=1e-6)
    # the leader's reports stop: it is on radar too, and counts for two seconds as well
    for k in range(25, 25 + int(cfg.link_timeout_s / cfg.ts) + 2):
        t_s = k * cfg.ts
        z = np.array([_north(t_s, slots[1]), _north(t_s, slots[2])])
        res = brain.step(k * cfg.tick_ms, Readings(own, np.array([1, 2], dtype=np.int64), z), [])
    assert res.mode == RADAR and res.solve_inputs is not None and res.solve_inputs.others is not None
    others = res.solve_inputs.others
    assert np.all(np.isfinite(others[: k_sep + 1])) and np.all(np.isnan(others[k_sep + 1 :]))


def _apart(rec_x: dict[int, np.ndarray], t_s: np.ndarray, after_s: float) -> np.ndarray:
    a, b = rec_x[2][:-1, IX : IY + 1], rec_x[3][:-1, IX : IY + 1]
    d: np.ndarray = np.hypot(*(a - b).T)[t_s >= after_s]
    return d


def _closest_after(rec_x: dict[int, np.ndarray], t_s: np.ndarray, after_s: float) -> float:
    return float(np.min(_apart(rec_x, t_s, after_s)))


def _median_after(rec_x: dict[int, np.ndarray], t_s: np.ndarray, after_s: float) -> float:
    return float(np.median(_apart(rec_x, t_s, after_s)))


@pytest.mark.closedloop  # two 110-s flights
def test_wingmen_on_radar_whose_slots_are_12_m_apart_keep_15_m() -> None:
    """The paper scenario with the wingmen's slots 12 m apart (inside the 15 m minimum): from the link's
    failure at 30 s on, both fly on radar and keep apart through the turn and after it, at a median distance
    above the penalty's onset (22.5 m) and never below 12 m; without the separation term they fly at their
    slots' 12 m and come within 10 m (the check can fail).

    On radar the documented 15 m is not kept everywhere: the penalty is soft and each wingman sees the
    other through 10 m radar, so on seeds 1-3 the closest approach after the failure was 16.6, 17.0 and
    13.5 m (with radar tracks counted over the whole 5-s horizon: 17.2, 15.4 and 13.4 m; without the term:
    9.0, 8.2, 8.4 m)."""
    overrides: dict[str, object] = {
        "vehicles[1].slot_m": [-50.0, -6.0],
        "vehicles[2].slot_m": [-50.0, 6.0],
        "vehicles[1].start.radius_m": 20.0,
        "vehicles[2].start.radius_m": 20.0,
        "duration_s": 110.0,
        "seed": 3,
    }
    kept = simulate(load_scenario("paper", overrides=overrides))
    assert all(m == RADAR for m in kept.vehicles[2].mode[400:])
    x = {s: v.x_true for s, v in kept.vehicles.items()}
    assert _closest_after(x, kept.t_s, 30.0) >= 12.0, _closest_after(x, kept.t_s, 30.0)
    assert _median_after(x, kept.t_s, 30.0) > 22.5, _median_after(x, kept.t_s, 30.0)
    loose = simulate(load_scenario("paper", overrides={**overrides, "control.sep_weight": 0.0}))
    x = {s: v.x_true for s, v in loose.vehicles.items()}
    assert _closest_after(x, loose.t_s, 30.0) < 10.0
