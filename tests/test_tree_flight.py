"""A formation with a ``follows`` tree in closed loop (seeded, in process): the same flight as without one
while the links live, then every wingman on the radar track of the vehicle it follows, clear of the others."""

from __future__ import annotations

from typing import Any

import numpy as np
import pytest

from sitl_formation.analysis.metrics import summarize
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import Scenario
from sitl_formation.plant.model import IX, IY
from sitl_formation.sim.record import FlightRecord
from sitl_formation.sim.simulate import simulate

KILL_S = 25.0
MIN_SEPARATION_M = 15.0  # the NMPTC's sep_min_m


def _echelon(rule: str) -> Scenario:
    over: dict[str, object] = {
        "formation.pattern": "echelon",
        "formation.wingmen": 3,
        "formation.follows": rule,
        "duration_s": 45.0,
        "faults[0].at_s": KILL_S,
        "seed": 3,
    }
    return load_scenario("vee-10", overrides=over)


@pytest.fixture(scope="module")
def flights() -> dict[str, tuple[Scenario, FlightRecord, dict[str, Any]]]:
    out = {}
    for rule in ("leader", "ahead"):
        sc = _echelon(rule)
        rec = simulate(sc)
        out[rule] = (sc, rec, summarize(rec))
    return out


def test_the_tree_is_the_echelon_chain(flights: dict[str, tuple[Scenario, FlightRecord, dict[str, Any]]]) -> None:
    assert [w.follows for w in flights["ahead"][0].wingmen] == [1, 2, 3]
    assert [w.follows for w in flights["leader"][0].wingmen] == [1, 1, 1]


def test_on_the_link_a_tree_flies_the_flight_without_one(
    flights: dict[str, tuple[Scenario, FlightRecord, dict[str, Any]]],
) -> None:
    sc, tree, _ = flights["ahead"]
    _, star, _ = flights["leader"]
    k_kill = round(KILL_S / sc.ts_s)  # every wingman flies on the leader's plan until then
    for s in tree.vehicles:
        np.testing.assert_array_equal(tree.vehicles[s].x_true[: k_kill + 1], star.vehicles[s].x_true[: k_kill + 1])
        assert set(tree.vehicles[s].mode[1:k_kill]) <= {"comm", None}  # tick 0: nothing heard yet
    # after the kill the references differ (wingman 3 and 4 fly on the track of the one before them)
    assert not np.array_equal(tree.vehicles[4].x_true[-1], star.vehicles[4].x_true[-1])


def test_after_the_kill_each_wingman_flies_on_the_track_it_follows(
    flights: dict[str, tuple[Scenario, FlightRecord, dict[str, Any]]],
) -> None:
    sc, rec, s = flights["ahead"]
    for v in s["vehicles"]:
        if v["role"] != "wingman":
            continue
        last = v["mode_changes"][-1]
        assert last["mode"] == "radar" and last["peer"] == sc.vehicle(v["sysid"]).follows, v["mode_changes"]
        assert KILL_S < last["t_s"] <= KILL_S + sc.estimation.link_timeout_s + 0.1 + 1e-9
        assert rec.vehicles[v["sysid"]].mode[-1] == "radar"
        radar = v["formation_error_rms_by_mode_m"]["radar"]
        assert radar is not None and radar <= 30.0, v  # on the track of a vehicle at most 71 m away


def test_the_tree_keeps_its_separation(flights: dict[str, tuple[Scenario, FlightRecord, dict[str, Any]]]) -> None:
    _, rec, _ = flights["ahead"]
    ids = sorted(rec.vehicles)
    pos = np.stack([rec.vehicles[s].x_true[:, IX : IY + 1] for s in ids])  # (M, n+1, 2)
    i, j = np.triu_indices(len(ids), 1)
    nearest = float(np.linalg.norm(pos[i] - pos[j], axis=-1).min())
    assert nearest >= MIN_SEPARATION_M, nearest
