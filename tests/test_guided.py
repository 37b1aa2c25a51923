"""The leader that takes orders: the guided reference (a pure function), the scenario's ``[[commands]]``, a guided
flight in ``simulate`` (the formation through the transit and the orbit), and a lockstep run with commands equal
to ``simulate`` over both transports."""

from __future__ import annotations

import json
import math
import tomllib

import numpy as np
import pytest
from helpers import assert_same_flight

from sitl_formation.analysis.metrics import summarize
from sitl_formation.brain.vehicle import VehicleBrain, brain_config
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import LeaderCommand, commands_due
from sitl_formation.errors import ScenarioError
from sitl_formation.guidance.orbit import guided_positions
from sitl_formation.guidance.orders import Order
from sitl_formation.guidance.path import slot_positions
from sitl_formation.sim.record import desired_positions
from sitl_formation.sim.simulate import simulate
from sitl_formation.state import wrap_angle

TS = 0.1
GUIDED = {"at_s": 20.0, "command": "guided", "x_m": 1500.0, "y_m": 1500.0}  # 1.8 km from the leader then


def _courses(p: np.ndarray) -> np.ndarray:
    d = np.diff(p, axis=0)
    return np.arctan2(d[:, 1], d[:, 0])


def test_the_guided_reference_turns_at_its_bound_then_flies_straight_at_the_target() -> None:
    target, start = np.array([0.0, 3000.0]), np.array([0.0, 0.0])  # due east, the vehicle heading north
    rate, speed = 0.2, 25.0
    p = guided_positions(target, 200.0, start, 0.0, speed, rate, 300, TS)
    assert p.shape == (301, 2) and np.array_equal(p[0], start)
    steps = np.hypot(*np.diff(p, axis=0).T)
    assert np.allclose(steps, speed * TS, rtol=1e-12)  # at its speed, every step
    turns = np.abs([wrap_angle(b - a) for a, b in zip(_courses(p)[:-1], _courses(p)[1:], strict=False)])
    assert turns.max() <= rate * TS + 1e-12  # never faster than the bound
    assert _courses(p)[0] == pytest.approx(0.5 * rate * TS)  # it starts from the heading it has
    turned = int(math.pi / 2 / rate / TS) + 5  # once turned (a quarter turn at the bound): at the target,
    far, at = _courses(p)[turned:], p[turned:-1]  # within the orbit field's small lead onto its circle
    bearing = np.arctan2(target[1] - at[:, 1], target[0] - at[:, 0])
    assert np.abs(far - bearing).max() < 0.05 and np.ptp(far) < 0.01


def test_the_guided_reference_ends_on_the_orbit_about_the_target_clockwise() -> None:
    target, radius, speed = np.array([1000.0, -800.0]), 200.0, 25.0
    p = guided_positions(target, radius, np.array([0.0, 0.0]), 2.5, speed, 0.2, 3000, TS)  # 300 s
    d = np.hypot(*(p - target).T)
    assert np.abs(d[-600:] - radius).max() < 0.01 * radius  # the last minute on the circle, within 1 %
    rel = p[-600:] - target
    turning = rel[:-1, 0] * rel[1:, 1] - rel[:-1, 1] * rel[1:, 0]  # north-east axes: clockwise seen from above is > 0
    assert (turning > 0).all()


def test_the_scenario_commands_are_checked_and_carried_in_time_order() -> None:
    sc = load_scenario("paper", overrides={"commands": [{"at_s": 40.0, "command": "path"}, GUIDED]})
    assert [c.command for c in sc.commands] == ["guided", "path"]
    assert sc.commands[0] == LeaderCommand(20.0, Order("guided", 1500.0, 1500.0))  # the loiter radius by default
    assert commands_due(sc.commands, 200, TS) == [sc.commands[0]] and commands_due(sc.commands, 201, TS) == []
    assert LeaderCommand(20.05, Order("path")).tick(TS) == 201  # the first tick at or after its time
    short = load_scenario("paper", overrides={"commands": [GUIDED], "duration_s": 10.0})
    assert short.commands == ()  # a shorter flight drops what comes after its end, as with faults
    for bad, key in (
        ({**GUIDED, "command": "land"}, "commands[0].command"),
        ({"at_s": 5.0, "command": "guided", "x_m": 1.0}, "commands[0].y_m"),
        ({"at_s": 5.0, "command": "path", "x_m": 1.0}, "commands[0].x_m"),
        ({**GUIDED, "loiter_radius_m": 10.0}, "commands[0].loiter_radius_m"),
        ({**GUIDED, "at_s": -1.0}, "commands[0].at_s"),
        ({**GUIDED, "x_m": 1e9}, "commands[0].x_m"),
        ({**GUIDED, "speed": 30.0}, "commands[0].speed"),
    ):
        with pytest.raises(ScenarioError) as err:
            load_scenario("paper", overrides={"commands": [bad]})
        assert err.value.field == key, (bad, str(err.value))


def test_only_the_leader_takes_orders() -> None:
    sc = load_scenario("paper")
    wingman = VehicleBrain(brain_config(sc, 2))
    with pytest.raises(ValueError, match="only the leader"):
        wingman.order(Order("guided", 100.0, 100.0))
    assert wingman.flight_mode is None
    leader = VehicleBrain(brain_config(sc, 1))
    assert leader.flight_mode == "path"
    leader.order(Order("guided", 100.0, 200.0, 300.0))
    assert leader.flight_mode == "guided" and leader.leader is not None
    assert leader.leader.current == Order("guided", 100.0, 200.0, 300.0)
    leader.order(Order("path"))
    assert leader.flight_mode == "path"


def test_a_guided_leader_reaches_its_target_and_the_wingmen_keep_their_slots() -> None:
    sc = load_scenario("paper", overrides={"faults": [], "commands": [GUIDED]})
    rec = simulate(sc)
    t, lead = rec.t_s, rec.vehicles[1].x_true[: rec.t_s.size]
    dist = np.hypot(lead[:, 2] - GUIDED["x_m"], lead[:, 3] - GUIDED["y_m"])
    there = float(t[np.argmax(dist < 1.1 * 200.0)])
    assert dist[: int(20 / TS)].min() > 1700.0 and there < 90.0  # 1.8 km at 25 m/s, and the turns
    assert np.abs(dist[t > there + 20.0] - 200.0).max() < 10.0  # then it orbits the target at its radius
    # the leader is judged against what it was ordered to fly, from where it was (not the path it left)
    from_ref = np.hypot(*(desired_positions(rec, 1) - lead[:, 2:4]).T)
    assert from_ref.max() < 10.0 and summarize(rec)["vehicles"][0]["total_cost"] < 1e5
    for s in (2, 3):
        tr = rec.vehicles[s]
        assert tr.slot_m is not None
        err = np.hypot(*(tr.x_true[: t.size, 2:4] - slot_positions(lead, tr.slot_m)).T)
        transit = (t >= GUIDED["at_s"]) & (t <= there)
        assert math.sqrt(float(np.mean(err[transit] ** 2))) <= 5.0  # the bound, in comm mode
        assert math.sqrt(float(np.mean(err[t > there + 20.0] ** 2))) <= 3.0


@pytest.mark.parametrize("transport", ["zenoh", "udp"])
def test_a_lockstep_run_with_commands_is_the_flight_simulate_flies(run_flight, transport) -> None:
    mission = ('{at_s = 7.0, command = "mission", items = [{kind = "waypoint", x_m = 900.0, y_m = -300.0}, '
               '{kind = "waypoint", x_m = 700.0, y_m = -500.0, radius_m = 40.0}, {kind = "jump", jump_to = 0, repeat = 1}, '
               '{kind = "loiter_unlim", x_m = 500.0, y_m = -300.0}]}')  # fmt: skip
    orders = (f'[{{at_s = 3.0, command = "guided", x_m = 600.0, y_m = -400.0}}, {mission}, '
              '{at_s = 9.0, command = "formation", pattern = "vee", spacing_m = 40.0}, '
              '{at_s = 10.0, command = "slot", sysid = 3, slot_m = [-60.0, 90.0]}, '
              '{at_s = 12.0, command = "loiter"}, {at_s = 14.0, command = "path"}]')  # fmt: skip
    sc = load_scenario("paper", overrides={"duration_s": 16.0, "commands": tomllib.loads(f"c = {orders}")["c"]})
    assert [c.command for c in sc.commands] == ["guided", "mission", "formation", "slot", "loiter", "path"]
    ln = run_flight("paper", "--duration", "16", "--set", f"commands={orders}", "--transport", transport, "--no-twin")
    rc, out = ln.wait()
    assert rc == 0, out
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["completed"]
    simulated = summarize(simulate(sc))
    assert_same_flight(s, simulated)
    straight = summarize(simulate(load_scenario("paper", overrides={"duration_s": 16.0})))
    assert s["vehicles"][0]["total_cost"] != pytest.approx(straight["vehicles"][0]["total_cost"], rel=1e-3)
