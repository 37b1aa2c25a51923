"""A ``follows`` tree flown as real processes in lockstep: the vehicles build it from the scenario and its
``--set`` overrides as ``simulate`` does, so the flight is the same, and the wingman on a wingman's track
says so."""

from __future__ import annotations

import json
from typing import Any

import pytest
from helpers import SHORT, assert_same_flight

from sitl_formation.analysis.metrics import summarize
from sitl_formation.config.load import load_scenario
from sitl_formation.sim.simulate import simulate

TREE = "vehicles[2].follows=2"  # wingman 3 on wingman 2's track, wingman 2 on the leader's
KILL_S = 10.0  # short.toml kills every v2v link at 10 s and restores them at 16 s


@pytest.fixture(scope="module")
def simulated() -> dict[str, Any]:
    sc = load_scenario(str(SHORT), overrides={"vehicles[2].follows": 2})
    assert sc.vehicle(3).follows == 2
    return summarize(simulate(sc))


def test_a_tree_in_lockstep_equals_simulate(run_flight: Any, simulated: dict[str, Any]) -> None:
    ln = run_flight(str(SHORT), "--transport", "udp", "--no-twin", "--set", TREE)
    rc, out = ln.wait()
    assert rc == 0, out
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["completed"] and s["clock"] == "lockstep"
    assert_same_flight(s, simulated)
    three = next(v for v in s["vehicles"] if v["sysid"] == 3)
    assert three["follows"] == 2
    radar = [m for m in three["mode_changes"] if m["mode"] == "radar"]
    assert radar and radar[0]["peer"] == 2 and KILL_S < radar[0]["t_s"] <= KILL_S + 0.6 + 1e-9
    ln.assert_all_gone()
