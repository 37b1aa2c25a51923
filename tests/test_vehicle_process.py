"""The UAV process's tick gate, without a network: which inputs tick k waits for, in lockstep and real time."""

from __future__ import annotations

import json
import threading
import time
from typing import Any

import pytest

from sitl_formation.procs import BusSpec
from sitl_formation.scenario import initial_state, load_scenario
from vehicles.process import VehicleConfig, VehicleProcess

SYSIDS = [1, 2, 3]


@pytest.fixture(scope="module")
def scenario() -> Any:
    return load_scenario("paper", overrides={"duration_s": 10.0})


def vehicle(scenario: Any, lockstep: bool) -> VehicleProcess:
    spec = BusSpec("udp", "unit", SYSIDS, udp_base_port=40_000)  # never opened here
    return VehicleProcess(VehicleConfig(scenario, 2, spec, None, lockstep_wait_s=5.0 if lockstep else 0.0))


def tick(v: VehicleProcess, k: int, live: list[int] = SYSIDS) -> None:
    v.on_tick(json.dumps({"k": k, "t_ms": 100 * k, "live": live, "faults": []}).encode())


def done(v: VehicleProcess, sysid: int, k: int, y: float, published: bool = True) -> None:
    msg = {"sysid": sysid, "k": k, "x": [25.0, 0.0, 0.0, y], "x_next": [25.0, 0.0, 0.0, y],
           "x_est": [25.0, 0.0, 0.0, y], "u": [0.0, 0.0], "u_solver": [0.0, 0.0], "solve_time_s": 1e-4,
           "iterations": 3, "mode": "comm", "mode_changes": [], "published": published, "delivered": 2,
           "rejected": 0, "v2v": {"sent": 2, "delivered": 2, "dropped": 0}, "lockstep_timeouts": 0, "bad_ticks": 0}
    v.on_peer_done(json.dumps(msg).encode())
    assert v.bad_ticks == 0


def test_tick_zero_sees_every_peer_at_its_initial_state(scenario):
    v = vehicle(scenario, lockstep=True)
    tick(v, 0)
    got = v._next_tick(0, 1.0)
    assert got is not None
    t, truth, published = got
    assert t["k"] == 0 and published == {1: False, 3: False}
    assert truth == {p: [float(x) for x in initial_state(scenario, p)] for p in (1, 3)}


def test_lockstep_tick_waits_for_every_live_peer_to_finish_the_one_before(scenario):
    v = vehicle(scenario, lockstep=True)
    tick(v, 5)
    assert v._next_tick(5, 0.05) is None  # no peer has finished tick 4
    done(v, 1, 4, 10.0)
    done(v, 3, 3, 99.0)  # an older tick of peer 3 is not enough
    assert v._next_tick(5, 0.05) is None
    assert v._next_tick(4, 0.05) is None  # and tick 4 itself has not come from the ground
    done(v, 3, 4, 30.0, published=False)
    t, truth, published = v._next_tick(5, 0.05)  # type: ignore[misc]
    assert t["k"] == 5 and truth == {1: [25.0, 0.0, 0.0, 10.0], 3: [25.0, 0.0, 0.0, 30.0]}
    assert published == {1: True, 3: False}


def test_lockstep_wait_ends_when_the_ground_reissues_the_tick_without_a_lost_peer(scenario):
    v = vehicle(scenario, lockstep=True)
    tick(v, 7)
    done(v, 1, 6, 10.0)
    result: list[Any] = []
    waiter = threading.Thread(target=lambda: result.append(v._next_tick(7, 5.0)))
    waiter.start()
    time.sleep(0.05)
    assert not result  # still waiting for peer 3
    tick(v, 7, live=[1, 2])  # the ground gave up on 3
    waiter.join(2.0)
    assert result and result[0] is not None
    assert set(result[0][1]) == {1}


def test_lockstep_wait_ends_on_stop(scenario):
    v = vehicle(scenario, lockstep=True)
    tick(v, 3)
    v.on_tick(b'{"k": -1, "stop": true}')
    assert v._next_tick(3, 5.0) is None and v.inbox.stop


def test_real_time_takes_the_next_tick_and_each_peers_latest_state(scenario):
    v = vehicle(scenario, lockstep=False)
    tick(v, 3)  # a tick from the past (a replay): never flown again
    tick(v, 9)
    tick(v, 8)
    done(v, 1, 5, 10.0)
    done(v, 1, 6, 11.0)
    t, truth, _ = v._next_tick(7, 0.05)  # type: ignore[misc]
    assert t["k"] == 8
    assert truth[1] == [25.0, 0.0, 0.0, 11.0]
    assert truth[3] == [float(x) for x in initial_state(scenario, 3)]  # never heard of: where it started
    v._forget_before(8)
    assert list(v.inbox.ticks) == [9] and list(v.inbox.states[1]) == [6]


def test_lockstep_forgets_what_no_later_tick_needs(scenario):
    v = vehicle(scenario, lockstep=True)
    for k in (4, 5, 6):
        tick(v, k)
        done(v, 1, k - 1, float(k))
        done(v, 3, k - 1, float(k))
    v._forget_before(5)
    assert sorted(v.inbox.ticks) == [6]
    assert sorted(v.inbox.states[1]) == [4, 5] and sorted(v.inbox.states[3]) == [4, 5]


def test_real_time_flies_on_its_own_clock_when_the_ground_falls_silent(scenario):
    from vehicles.process import SELF_PACE_GRACE_S

    v = vehicle(scenario, lockstep=False)
    assert v._next_tick(0, 0.05) is None  # before the flight starts, only the ground starts it
    v.t0 = time.monotonic() - 5 * v.ts  # tick 5 is due now
    v.live = [1, 2]
    t0 = time.monotonic()
    got = v._next_tick(5, 2.0)
    assert got is not None and time.monotonic() - t0 >= SELF_PACE_GRACE_S * 0.9
    tick_, truth, _ = got
    assert tick_ == {"k": 5, "t_ms": 500, "live": [1, 2], "faults": []} and set(truth) == {1}
    assert v.self_paced == 1


def test_real_time_ground_tick_that_came_too_late_brings_its_faults_to_the_next(scenario):
    v = vehicle(scenario, lockstep=False)
    fault = {"action": "kill", "from": None, "to": None}
    v.on_tick(json.dumps({"k": 3, "t_ms": 300, "live": SYSIDS, "faults": [fault]}).encode())
    v._forget_before(4)  # tick 4 was flown on the own clock first
    assert v.late_faults == [fault] and not v.inbox.ticks
    lock = vehicle(scenario, lockstep=True)  # in lockstep an old tick is a repeat of one flown: nothing carried
    lock.on_tick(json.dumps({"k": 3, "t_ms": 300, "live": SYSIDS, "faults": [fault]}).encode())
    lock._forget_before(4)
    assert lock.late_faults == []


def test_a_rejoin_answer_is_taken_only_by_the_process_that_asked(scenario):
    import os

    v = vehicle(scenario, lockstep=False)
    x = [25.0, 0.0, 10.0, 20.0]
    for bad in ({"rejoin": 2, "pid": os.getpid(), "k": 5, "x_next": [1, 2, 3]},
                {"rejoin": 2, "pid": os.getpid(), "k": 5, "x_next": [float("nan"), 0, 0, 0]},
                {"rejoin": 2, "pid": "me", "k": 5, "x_next": x},
                {"rejoin": 2, "pid": os.getpid(), "k": scenario.n_steps, "x_next": x}):
        v.on_tick(json.dumps(bad).encode())
    assert v.bad_ticks == 4 and v.inbox.rejoin is None
    v.on_tick(json.dumps({"rejoin": 2, "pid": os.getpid() + 1, "k": 5, "x_next": x}).encode())  # another's
    v.on_tick(json.dumps({"rejoin": 3, "pid": os.getpid(), "k": 5, "x_next": x}).encode())
    assert v.bad_ticks == 4 and v.inbox.rejoin is None
    v.on_tick(json.dumps({"rejoin": 2, "pid": os.getpid(), "k": 5, "x_next": x}).encode())
    assert v.inbox.rejoin == (5, x)


class _Recorder:
    """A bus that keeps what is published on it."""

    def __init__(self) -> None:
        self.sent: list[tuple[str, bytes]] = []

    def publish(self, plane: str, data: bytes) -> None:
        self.sent.append((plane, data))


def test_ready_only_once_every_peer_is_heard_on_v2v_and_on_the_sim_plane(scenario, capsys):
    """The peers' tick-done messages cross the sim plane vehicle to vehicle: its links must be up too."""
    from sitl_formation.messages.codec import Encoder

    v = vehicle(scenario, lockstep=True)
    v.bus, v.v2v = _Recorder(), _Recorder()  # type: ignore[assignment]
    ready = b'{"sysid": 2}'
    last_ready, last_beat = v._before_the_flight(ready, 0.0, 0.0)
    planes = [p for p, _ in v.bus.sent]  # type: ignore[attr-defined]
    assert planes == ["sim/done"] and json.loads(v.bus.sent[0][1]) == {"sysid": 2, "hello": True}  # type: ignore[attr-defined]
    for peer in (1, 3):  # every v2v beat is in, but no sim-plane hello: not ready
        v.on_v2v(Encoder(peer, 1, None).heartbeat(0))
    v._before_the_flight(ready, last_ready, 0.0)
    assert ("sim/ready", ready) not in v.bus.sent  # type: ignore[attr-defined]
    v.on_peer_done(json.dumps({"sysid": 1, "hello": True}).encode())
    v.on_peer_done(json.dumps({"sysid": 9, "hello": True}).encode())  # no such peer: refused, counted
    v.on_peer_done(json.dumps({"sysid": 3, "hello": True, "k": 4}).encode())  # not a hello: refused, counted
    assert v.heard_sim == {1} and v.bad_ticks == 2
    v._before_the_flight(ready, last_ready, 0.0)
    assert ("sim/ready", ready) not in v.bus.sent  # type: ignore[attr-defined]
    v.on_peer_done(json.dumps({"sysid": 3, "hello": True}).encode())
    v._before_the_flight(ready, last_ready, 0.0)
    assert ("sim/ready", ready) in v.bus.sent and v.bad_ticks == 2  # type: ignore[attr-defined]
    assert "READY" in capsys.readouterr().out
