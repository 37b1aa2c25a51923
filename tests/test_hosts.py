"""The process hosts over the in-memory bus, with a clock of the test's: what goes in on one plane, comes out
on another, through the hosts' public handlers and typed messages (no network, no private attribute)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import pytest

from ground.process import GroundConfig, GroundProcess
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import initial_state, scenario_digest
from sitl_formation.host.procs import BusSpec
from sitl_formation.messages.sim import (
    LinkCommand,
    Ready,
    Tick,
    TickDone,
    TruthRow,
    V2VCounts,
    as_state,
    decode_tick_plane,
)
from sitl_formation.transport.bus import Bus
from sitl_formation.transport.local_bus import LocalNetwork
from vehicles.process import VehicleConfig, VehicleProcess

SYSIDS = [1, 2, 3]
SPEC = BusSpec("udp", "unit", SYSIDS, udp_base_port=40_000)  # never opened: the hosts get in-memory buses


class StepClock:
    """A monotonic clock that moves only when told."""

    def __init__(self, t_s: float = 100.0) -> None:
        self.t_s = t_s

    def __call__(self) -> float:
        return self.t_s


class Inbox:
    """What a bus heard on one plane."""

    def __init__(self, bus: Bus, plane: str) -> None:
        self.got: list[bytes] = []
        bus.subscribe(plane, self.got.append)


@pytest.fixture(scope="module")
def scenario() -> Any:
    return load_scenario("paper", overrides={"duration_s": 10.0})


@pytest.fixture
def net() -> LocalNetwork:
    return LocalNetwork()


def _done(sysid: int, k: int, y: float) -> TickDone:
    return TickDone(
        sysid=sysid,
        k=k,
        x=(25.0, 0.0, 0.0, y),
        x_next=(25.0, 0.0, 2.5, y),
        x_est=(25.0, 0.0, 0.0, y),
        u=(0.0, 0.0),
        u_solver=(0.0, 0.0),
        solve_time_s=1e-3,
        iterations=3,
        mode=None if sysid == 1 else "comm",
        published=sysid != 3,
        delivered=2,
        v2v=V2VCounts(2, 2, 0),
    )


def test_the_ground_takes_readies_dones_and_link_commands_from_the_bus(scenario, net, tmp_path: Path) -> None:
    g = GroundProcess(
        GroundConfig(scenario, SPEC, tmp_path), open_bus=lambda sysid, planes: net.bus(sysid), now=StepClock()
    )
    g.connect()
    vehicle, cli = net.bus(2), net.bus(254)
    digest = scenario_digest(scenario)
    vehicle.publish("sim/ready", Ready(2, 1000, digest, "lockstep").encode())
    vehicle.publish("sim/ready", Ready(2, 2000, digest, "lockstep").encode())  # a second process on sysid 2
    assert g.sup.summary()["duplicate_sysids"] == {"2": [1000, 2000]}
    for s in SYSIDS:
        vehicle.publish("sim/done", _done(s, 0, float(s)).encode())
    vehicle.publish("sim/done", b'{"sysid": 2, "k": 1}')  # malformed: counted, nothing else
    vehicle.publish("sim/done", _done(9, 0, 0.0).encode())  # no such vehicle in this flight
    assert g.invalid_count() == 2
    assert g.truth_rows(1, SYSIDS) == [TruthRow(s, (25.0, 0.0, 2.5, float(s)), s != 3) for s in SYSIDS]
    record = g.record()
    assert sorted(record.vehicles) == SYSIDS and record.t_s.tolist() == [0.0]
    assert record.v2v == {"sent": 6, "delivered": 6, "dropped": 0}
    kill = LinkCommand("kill", "c1", 1, 2)
    cli.publish("sim/ctl", kill.encode())
    cli.publish("sim/ctl", kill.encode())  # a repeat: the sender had not seen its acknowledgement yet
    cli.publish("sim/ctl", b'{"action": "degrade", "latency_s": 1e300}')  # beyond any latency: refused
    assert g.drain_ctl(500) == [kill] and g.invalid_count() == 3


def test_a_vehicle_flies_a_tick_from_the_bus_and_answers_on_it(scenario, net) -> None:
    clock = StepClock()
    v = VehicleProcess(
        VehicleConfig(scenario, 2, SPEC, None, lockstep_wait_s=5.0),
        open_bus=lambda sysid, planes, inlets: net.bus(sysid),
        now=clock,
    )
    v.connect()
    ground = net.bus(255)
    done_in = Inbox(ground, "sim/done")
    x = {s: as_state(initial_state(scenario, s)) for s in SYSIDS}
    tick = Tick(0, 0, tuple(SYSIDS), (), tuple(TruthRow(s, x[s], False) for s in SYSIDS))
    ground.publish("sim/tick", tick.encode())
    ground.publish("sim/tick", b'{"k": 0, "live": [1, 2, 3], "truth": [[7, 1, 2, 3, 4, true]]}')  # no vehicle 7
    got = v.next_tick(0, 1.0)
    assert got is not None
    flown, truth, published = got
    assert flown == tick and truth == {1: list(x[1]), 3: list(x[3])} and published == {1: False, 3: False}
    v.bus.publish("sim/done", v.step(flown, truth, published).encode())  # type: ignore[union-attr]
    [data] = done_in.got
    done = TickDone.decode(data)
    assert (done.sysid, done.k, done.x, done.bad_ticks) == (2, 0, x[2], 1)
    assert done.published and done.v2v.sent == 2 and done.x_next != done.x  # sent to both peers; the plant moved
    v.close_v2v()


def test_a_real_time_vehicle_flies_on_its_own_clock_when_the_ground_is_late(scenario, net) -> None:
    clock = StepClock(50.0)
    v = VehicleProcess(
        VehicleConfig(scenario, 2, SPEC, None, lockstep_wait_s=0.0),
        open_bus=lambda sysid, planes, inlets: net.bus(sysid),
        now=clock,
    )
    v.connect()
    ground = net.bus(255)
    ground.publish("sim/tick", Tick(4, 400, tuple(SYSIDS)).encode())
    got = v.next_tick(4, 0.0)
    assert got is not None and got[0].k == 4
    v.gate.t0 = clock.t_s - 4 * scenario.ts_s  # the flight is on: tick 4 was due now
    v.forget_before(4)
    clock.t_s += 3.0  # the ground falls silent for 3 s: ticks 5..33 are due on the vehicle's own clock
    got = v.next_tick(5, 0.0)  # the newest of them (the caller coasts 5..32)
    assert got is not None and got[0] == Tick(33, 3300, tuple(SYSIDS)) and v.gate.self_paced == 1
    v.close_v2v()


def test_a_rejoin_answer_comes_over_the_bus(scenario, net) -> None:
    v = VehicleProcess(
        VehicleConfig(scenario, 2, SPEC, None, lockstep_wait_s=0.0),
        open_bus=lambda sysid, planes, inlets: net.bus(sysid),
    )
    v.connect()
    ground = net.bus(255)
    ground.publish("sim/tick", b'{"rejoin": 2, "pid": 1, "k": 3, "x_next": [25.0, 0.0, 1.0, 2.0]}')  # not ours
    assert v.inbox.rejoin is None
    ground.publish("sim/tick", b'{"rejoin": 2, "pid": %d, "k": 3, "x_next": [25.0, 0.0, 1.0, 2.0]}' % os.getpid())
    assert v.inbox.rejoin == (3, [25.0, 0.0, 1.0, 2.0]) and v.bad_ticks == 0
    assert decode_tick_plane(b'{"k": -1, "stop": true}') is not None
    ground.publish("sim/tick", b'{"k": -1, "stop": true}')
    assert v.next_tick(0, 0.0) is None and v.inbox.stop
    v.close_v2v()


def test_in_real_time_a_silent_vehicle_leaves_the_radars_and_returns_when_heard(scenario, net, tmp_path: Path) -> None:
    g = GroundProcess(
        GroundConfig(scenario, SPEC, tmp_path, clock="realtime", heartbeat_lost_s=3.0),
        open_bus=lambda sysid, planes: net.bus(sysid),
        now=StepClock(),
    )
    g.connect()
    vehicle = net.bus(2)
    for k in range(40):  # the leader is dead from tick 5 on: only the wingmen go on
        g.issue_tick(k)
        for s in SYSIDS if k < 5 else (2, 3):
            vehicle.publish("sim/done", _done(s, k, float(s)).encode())
    assert [r.sysid for r in g.truth_rows(35, SYSIDS)] == SYSIDS  # 30 ticks (3 s) since it was last heard
    assert [r.sysid for r in g.truth_rows(36, SYSIDS)] == [2, 3]  # 31: silent too long, no ghost on the radars
    assert [r.sysid for r in g.truth_rows(40, SYSIDS)] == [2, 3]
    g.issue_tick(40)
    vehicle.publish("sim/done", _done(1, 40, 1.0).encode())  # back (a rejoin)
    assert [r.sysid for r in g.truth_rows(41, SYSIDS)] == SYSIDS


def test_every_refusal_of_every_receiver_reaches_the_summary_and_the_status(
    scenario, net, tmp_path: Path, capsys
) -> None:
    from dataclasses import replace

    from sitl_formation.messages.codec import Encoder
    from sitl_formation.messages.signing import PURPOSE_SIM, run_key
    from sitl_formation.transport.sealed import SealedBus

    g = GroundProcess(
        GroundConfig(scenario, SPEC, tmp_path, clock="realtime", key=b"k" * 32),
        open_bus=lambda sysid, planes: net.bus(sysid),
        now=StepClock(),
    )
    g.connect()
    g.issue_tick(0)
    g.issue_tick(1)
    vehicle = SealedBus(net.bus(2), run_key(b"k" * 32, SPEC.run_id, PURPOSE_SIM), 2)  # as a vehicle of the run
    vehicle.publish("tlm", Encoder(2, 1, None).heartbeat(1))  # unsigned, to a ground with the fleet key
    vehicle.publish("sim/done", b"{}")
    squatted = replace(_done(2, 0, 2.0), refused=(("v2v: unsigned", 4),), v2v_fault="v2v transport will not open")
    vehicle.publish("sim/done", squatted.encode())
    vehicle.publish("sim/done", replace(_done(2, 1, 2.0), refused=(("v2v: unsigned", 5),)).encode())
    refused = g.refused()
    assert refused == {"ground": {"sim: invalid": 1, "tlm: unsigned": 1}, "vehicle 2": {"v2v: unsigned": 5}}
    assert g.refused(totals=True)["vehicle 2"] == 5
    err = capsys.readouterr().err
    assert 'ground: v2v_fault {"t_s": 0.0, "sysid": 2, "fault": "v2v transport will not open"}' in err
    assert 'ground: v2v_reopened {"t_s": 0.1, "sysid": 2}' in err


def test_the_ground_refuses_a_ready_of_another_scenario_or_clock_and_says_so_once(
    scenario, net, tmp_path: Path
) -> None:
    g = GroundProcess(
        GroundConfig(scenario, SPEC, tmp_path), open_bus=lambda sysid, planes: net.bus(sysid), now=StepClock()
    )
    g.connect()
    vehicle = net.bus(2)
    other = load_scenario("paper", overrides={"duration_s": 10.0, "seed": 7})  # a host that joined with --seed 7
    assert scenario_digest(other) != scenario_digest(scenario)
    assert scenario_digest(load_scenario("paper", overrides={"duration_s": 10.0})) == scenario_digest(scenario)
    for _ in range(3):  # a vehicle repeats its ready until the flight starts
        vehicle.publish("sim/ready", Ready(2, 1000, scenario_digest(other), "lockstep").encode())
        vehicle.publish("sim/ready", Ready(3, 1001, scenario_digest(scenario), "realtime").encode())
    assert g.ticks.wait_ready(0.0, g.stop) == [1, 2, 3]  # none of them taken
    assert g.sup.summary()["duplicate_sysids"] == {}
    why = sorted((s, r.split(":")[0]) for s, r in g.ready_refused)
    assert why == [(2, f"it flies another scenario (digest {scenario_digest(other)}, the ground's {g.digest})"),
                   (3, "it flies on the realtime clock, the ground on lockstep")]  # fmt: skip
    vehicle.publish("sim/ready", Ready(2, 1000, g.digest, "lockstep").encode())
    assert g.ticks.wait_ready(0.0, g.stop) == [1, 3]
