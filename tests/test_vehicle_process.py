"""The UAV process's tick gate, without a network: which inputs tick k waits for, in lockstep and real time."""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import pytest

from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import initial_state
from sitl_formation.host.procs import BusSpec
from sitl_formation.messages.sim import LinkCommand, Tick, TickDone, V2VCounts
from vehicles.process import VehicleConfig, VehicleProcess

SYSIDS = [1, 2, 3]


@pytest.fixture(scope="module")
def scenario() -> Any:
    return load_scenario("paper", overrides={"duration_s": 10.0})


def vehicle(scenario: Any, lockstep: bool) -> VehicleProcess:
    spec = BusSpec("udp", "unit", SYSIDS, udp_base_port=40_000)  # never opened here
    return VehicleProcess(VehicleConfig(scenario, 2, spec, None, lockstep_wait_s=5.0 if lockstep else 0.0))


def tick(v: VehicleProcess, k: int, live: list[int] = SYSIDS, truth: list[list[Any]] | None = None) -> None:
    rows = [[s, 25.0, 0.0, float(k), float(s), True] for s in live] if truth is None else truth
    v.on_tick(json.dumps({"k": k, "t_ms": 100 * k, "live": live, "faults": [], "truth": rows}).encode())


def test_the_tick_brings_the_live_peers_true_states_and_whether_they_sent(scenario):
    v = vehicle(scenario, lockstep=True)
    x1, x3 = [float(x) for x in initial_state(scenario, 1)], [float(x) for x in initial_state(scenario, 3)]
    tick(v, 0, truth=[[1, *x1, False], [2, 1.0, 2.0, 3.0, 4.0, False], [3, *x3, False]])
    got = v.next_tick(0, 1.0)
    assert got is not None and v.bad_ticks == 0
    t, truth, published = got
    assert t.k == 0 and truth == {1: x1, 3: x3} and published == {1: False, 3: False}  # not its own row
    tick(v, 5, truth=[[1, 25.0, 0.0, 0.0, 10.0, True], [3, 25.0, 0.0, 0.0, 30.0, False]])
    t, truth, published = v.next_tick(5, 0.05)  # type: ignore[misc]
    assert t.k == 5 and truth == {1: [25.0, 0.0, 0.0, 10.0], 3: [25.0, 0.0, 0.0, 30.0]}
    assert published == {1: True, 3: False}


def test_lockstep_waits_for_exactly_its_tick(scenario):
    v = vehicle(scenario, lockstep=True)
    tick(v, 4)
    tick(v, 6)
    assert v.next_tick(5, 0.05) is None  # neither an earlier nor a later tick will do
    result: list[Any] = []
    waiter = threading.Thread(target=lambda: result.append(v.next_tick(5, 5.0)))
    waiter.start()
    tick(v, 5)
    waiter.join(2.0)
    assert result and result[0] is not None and result[0][0].k == 5


def test_a_reissued_tick_without_a_lost_peer_replaces_the_first(scenario):
    v = vehicle(scenario, lockstep=True)
    tick(v, 7)
    tick(v, 7, live=[1, 2], truth=[[1, 25.0, 0.0, 0.0, 1.0, True], [3, 25.0, 0.0, 0.0, 3.0, True]])  # gave up on 3
    t, truth, published = v.next_tick(7, 0.05)  # type: ignore[misc]
    assert t.live == (1, 2) and set(truth) == {1} and published == {1: True}  # a row of a vehicle not live: unseen


def test_lockstep_wait_ends_on_stop(scenario):
    v = vehicle(scenario, lockstep=True)
    v.on_tick(b'{"k": -1, "stop": true}')
    assert v.next_tick(3, 5.0) is None and v.inbox.stop


def test_real_time_takes_the_newest_tick_and_waits_for_no_report(scenario):
    v = vehicle(scenario, lockstep=False)
    tick(v, 3)  # a tick from the past (a replay): never flown again
    tick(v, 8, live=[1, 2, 3], truth=[[1, 25.0, 0.0, 0.0, 11.0, True]])  # 3 not heard yet by this ground
    t, truth, published = v.next_tick(7, 0.05)  # type: ignore[misc]
    assert t.k == 8 and truth == {1: [25.0, 0.0, 0.0, 11.0]} and published == {1: False}
    v.gate.begin(t)  # the flight is on from tick 8
    for k in range(9, 36):
        tick(v, k)
    tick(v, 36, live=[1, 2])
    t, truth, published = v.next_tick(9, 0.05)  # type: ignore[misc]
    assert t.k == 36 and sorted(truth) == [1]  # 27 ticks behind: the newest, ticks 9..35 skipped (and coasted)
    v.forget_before(36)
    assert list(v.inbox.ticks) == []


def test_lockstep_forgets_the_ticks_flown(scenario):
    v = vehicle(scenario, lockstep=True)
    for k in (4, 5, 6):
        tick(v, k)
    v.forget_before(5)
    assert sorted(v.inbox.ticks) == [6]


@pytest.mark.parametrize(
    "rows",
    [
        None,
        {},
        "x",
        [[2, 1.0, 2.0, 3.0, 4.0]],
        [[2, 1.0, 2.0, 3.0, 4.0, 1]],
        [[9, 1.0, 2.0, 3.0, 4.0, True]],
        [[2.0, 1.0, 2.0, 3.0, 4.0, True]],
        [[True, 1.0, 2.0, 3.0, 4.0, True]],
        [[2, 1.0, "2", 3.0, 4.0, True]],
        [[2, 1.0, 2.0, 3.0, 1e999, True]],
        [[2, 1.0, 2.0, 3.0, True, True]],
        [[1, 1.0, 2.0, 3.0, 4.0, True]] * 2,
        [[s, 1.0, 2.0, 3.0, 4.0, True] for s in (1, 2, 3, 1)],
        [{"sysid": 1}],
        [[1, 1.0, 2.0, 3.0, 4.0, True, 0]],
    ],
)
def test_a_tick_with_a_bad_truth_is_refused_and_counted(scenario, rows):
    v = vehicle(scenario, lockstep=True)
    msg = {"k": 2, "t_ms": 200, "live": SYSIDS, "faults": []}
    if rows is not None:
        msg["truth"] = rows
    v.on_tick(json.dumps(msg).encode())
    assert v.bad_ticks == 1 and not v.inbox.ticks


def test_real_time_flies_on_its_own_clock_when_the_ground_falls_silent(scenario):
    from vehicles.tickgate import SELF_PACE_GRACE_S

    v = vehicle(scenario, lockstep=False)
    assert v.next_tick(0, 0.05) is None  # before the flight starts, only the ground starts it
    v.gate.t0 = time.monotonic() - 5 * v.ts  # tick 5 is due now
    v.gate.live = [1, 2]
    t0 = time.monotonic()
    got = v.next_tick(5, 2.0)
    assert got is not None and time.monotonic() - t0 >= SELF_PACE_GRACE_S * 0.9
    tick_, truth, _ = got
    assert tick_ == Tick(5, 500, (1, 2), faults=(), truth=()) and truth == {}  # no simulator
    assert v.gate.self_paced == 1


def test_real_time_ground_tick_that_came_too_late_brings_its_faults_to_the_next(scenario):
    v = vehicle(scenario, lockstep=False)
    fault = {"action": "kill", "from": None, "to": None}
    v.on_tick(json.dumps({"k": 3, "t_ms": 300, "live": SYSIDS, "faults": [fault], "truth": []}).encode())
    v.forget_before(4)  # tick 4 was flown on the own clock first
    assert v.gate.late_faults == [LinkCommand("kill")] and not v.inbox.ticks
    lock = vehicle(scenario, lockstep=True)  # in lockstep an old tick is a repeat of one flown: nothing carried
    lock.on_tick(json.dumps({"k": 3, "t_ms": 300, "live": SYSIDS, "faults": [fault], "truth": []}).encode())
    lock.forget_before(4)
    assert lock.gate.late_faults == []


def test_a_rejoin_answer_is_taken_only_by_the_process_that_asked(scenario):
    import os

    v = vehicle(scenario, lockstep=False)
    x = [25.0, 0.0, 10.0, 20.0]
    for bad in (
        {"rejoin": 2, "pid": os.getpid(), "k": 5, "x_next": [1, 2, 3]},
        {"rejoin": 2, "pid": os.getpid(), "k": 5, "x_next": [float("nan"), 0, 0, 0]},
        {"rejoin": 2, "pid": "me", "k": 5, "x_next": x},
        {"rejoin": 2, "pid": os.getpid(), "k": scenario.n_steps, "x_next": x},
    ):
        v.on_tick(json.dumps(bad).encode())
    assert v.bad_ticks == 4 and v.inbox.rejoin is None
    v.on_tick(json.dumps({"rejoin": 2, "pid": os.getpid() + 1, "k": 5, "x_next": x}).encode())  # another's
    v.on_tick(json.dumps({"rejoin": 3, "pid": os.getpid(), "k": 5, "x_next": x}).encode())
    assert v.bad_ticks == 4 and v.inbox.rejoin is None
    v.on_tick(json.dumps({"rejoin": 2, "pid": os.getpid(), "k": 5, "x_next": x}).encode())
    assert v.inbox.rejoin == (5, x)


def test_ready_only_once_every_peer_is_heard_on_v2v(scenario, capsys):
    from sitl_formation.messages.codec import Encoder
    from sitl_formation.transport.local_bus import LocalNetwork

    net = LocalNetwork()
    v = VehicleProcess(
        VehicleConfig(scenario, 2, BusSpec("udp", "unit", SYSIDS, udp_base_port=40_000), None),
        open_bus=lambda sysid, planes, inlets: net.bus(sysid),
    )
    v.connect()
    ground, peer1, peer3, stranger = net.bus(255), net.bus(1), net.bus(3), net.bus(9)
    readies: list[bytes] = []
    beats: list[bytes] = []
    ground.subscribe("sim/ready", readies.append)
    peer1.subscribe("v2v", beats.append)
    ready = b'{"sysid": 2}'
    last_ready, last_beat = v.before_the_flight(ready, 0.0, 0.0)
    assert not readies and len(beats) == 1  # a beat
    peer1.publish("v2v", Encoder(1, 1, None).heartbeat(0))
    stranger.publish("v2v", Encoder(9, 1, None).heartbeat(0))  # no such peer
    v.before_the_flight(ready, last_ready, 0.0)
    assert ready not in readies
    peer3.publish("v2v", Encoder(3, 1, None).heartbeat(0))
    v.before_the_flight(ready, last_ready, 0.0)
    assert ready in readies
    assert "READY" in capsys.readouterr().out
    v.close_v2v()


def _done_msg(sysid: int, k: int, y: float, published: bool = True) -> bytes:
    return TickDone(
        sysid=sysid,
        k=k,
        x=(25.0, 0.0, 0.0, y),
        x_next=(25.0, 0.0, 1.0, y),
        x_est=(25.0, 0.0, 0.0, y),
        u=(0.0, 0.0),
        u_solver=(0.0, 0.0),
        solve_time_s=1e-4,
        iterations=3,
        mode="comm",
        published=published,
        delivered=2,
        v2v=V2VCounts(2, 2, 0),
    ).encode()


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_the_ground_relays_each_vehicles_state_after_the_tick_before(scenario, tmp_path, clock):
    """Both sides of the tick's truth: the ground's rows from the tick-done messages, the vehicle's radar input."""
    from ground.process import GroundConfig, GroundProcess

    g = GroundProcess(
        GroundConfig(scenario, BusSpec("udp", "unit", SYSIDS, udp_base_port=40_000), tmp_path, clock=clock)
    )
    x0 = {s: [float(x) for x in initial_state(scenario, s)] for s in SYSIDS}
    assert [r.to_json() for r in g.truth_rows(0, SYSIDS)] == [
        [s, *x0[s], False] for s in SYSIDS
    ]  # the first tick: where they start
    assert g.truth_rows(1, SYSIDS) == []  # nobody's tick 0 is in (real time: a ground attached, not heard them yet)
    for s in SYSIDS:
        g.on_done(_done_msg(s, 4, float(s), published=s != 3))
    g.on_done(_done_msg(1, 5, 50.0))  # real time: 1's latest; lockstep: not the tick before tick 5
    assert g.invalid_count() == 0
    rows = [r.to_json() for r in g.truth_rows(5, [1, 3])]  # 2 given up on: not relayed
    if clock == "lockstep":
        assert rows == [[1, 25.0, 0.0, 1.0, 1.0, True], [3, 25.0, 0.0, 1.0, 3.0, False]]
    else:
        assert rows == [[1, 25.0, 0.0, 1.0, 50.0, True], [3, 25.0, 0.0, 1.0, 3.0, False]]
    v = vehicle(scenario, lockstep=clock == "lockstep")
    v.on_tick(json.dumps({"k": 5, "t_ms": 500, "live": [1, 2, 3], "faults": [], "truth": rows}).encode())
    _, truth, published = v.next_tick(5, 0.05)  # type: ignore[misc]
    assert truth == {1: rows[0][1:5], 3: rows[1][1:5]}
    assert published == ({1: True, 3: False} if clock == "lockstep" else {1: False, 3: False})


def test_a_v2v_port_taken_during_a_hard_outage_is_retried_and_reported_never_fatal(scenario, capsys):
    """On ``link restore --hard`` the v2v transport will not open (another process bound the port meanwhile):
    the vehicle flies on without it, says why in its tick-done messages, retries, and is back once it can."""
    import errno

    from sitl_formation.transport.local_bus import LocalNetwork
    from vehicles.v2v import V2V_RETRY_TICKS

    net = LocalNetwork()
    taken = {"v2v": False}

    def open_bus(sysid: int, planes: tuple[str, ...], inlets: tuple[str, ...]) -> Any:
        if "v2v" in planes and taken["v2v"]:
            raise OSError(errno.EADDRINUSE, "udp port 40012 (v2v of sysid 2) on 127.0.0.1 already in use")
        return net.bus(sysid)

    spec = BusSpec("udp", "unit", SYSIDS, udp_base_port=40_000)
    v = VehicleProcess(VehicleConfig(scenario, 2, spec, None, lockstep_wait_s=0.0), open_bus=open_bus)
    v.connect()
    truth = {s: [float(x) for x in initial_state(scenario, s)] for s in (1, 3)}

    def fly(k: int, *faults: LinkCommand) -> TickDone:
        return v.step(Tick(k, 100 * k, tuple(SYSIDS), faults), truth, {1: False, 3: False})

    kill = LinkCommand("kill", "k", hard=True, sysids=(2,))
    restore = LinkCommand("restore", "r", hard=True, sysids=(2,))
    assert fly(0).v2v_fault is None and fly(1, kill).v2v_fault is None and v.v2v is None
    taken["v2v"] = True  # a squatter bound the port during the outage
    done = fly(2, restore)
    assert done.v2v_fault is not None and "already in use" in done.v2v_fault and not done.published
    assert "retrying every" in capsys.readouterr().err and v.bad_ticks == 0
    for k in range(3, 2 + V2V_RETRY_TICKS - 1):
        assert fly(k).v2v_fault == done.v2v_fault  # flies on, says so every tick
    taken["v2v"] = False  # the squatter went away
    assert fly(2 + V2V_RETRY_TICKS - 1).v2v_fault is not None  # not before its next try
    back = fly(2 + V2V_RETRY_TICKS)
    assert back.v2v_fault is None and back.published and v.v2v is not None
    v.close_v2v()
