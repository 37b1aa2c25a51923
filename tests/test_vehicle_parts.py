"""The parts of the UAV process, each alone: the tick gate, the v2v exchange, the link faults, one tick flown
and the rejoin's stretch, over the in-process bus and a clock of the test's (no network, no process)."""

from __future__ import annotations

import errno
import os
from typing import Any

import numpy as np
import pytest
from helpers import FakeClock

from sitl_formation.brain.vehicle import VehicleBrain, brain_config
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import LinkFault, initial_state
from sitl_formation.messages.codec import PEER_IDS, Decoder, Encoder, HeartbeatDecoded
from sitl_formation.messages.sim import (
    LinkCommand,
    RejoinReply,
    Stop,
    Tick,
    TickDone,
    TruthRow,
    V2VCounts,
    as_state,
)
from sitl_formation.messages.types import PeerReport
from sitl_formation.plant.model import plant_step
from sitl_formation.sim.vehicle_sim import VehicleSim
from sitl_formation.state import IPSI, IV, IX, IY
from sitl_formation.transport.bus import Bus
from sitl_formation.transport.local_bus import LocalNetwork
from sitl_formation.transport.radio import RadioModel
from vehicles.faults import LinkFaults
from vehicles.handshake import rejoin_stretch
from vehicles.step import coast_tick, fly_tick
from vehicles.tickgate import SELF_PACE_GRACE_S, TickGate
from vehicles.v2v import V2V_RETRY_TICKS, V2VLink

SYSIDS = (1, 2, 3)
TICK_MS = 100


@pytest.fixture(scope="module")
def scenario() -> Any:
    return load_scenario("paper", overrides={"duration_s": 10.0})


def gate(lockstep: bool, clock: FakeClock, n_steps: int = 100) -> TickGate:
    return TickGate(2, SYSIDS, n_steps, TICK_MS / 1000.0, lockstep, clock, pid=4242)


def opened(opener: Any = None, seed: int = 1, newest_only: bool = False) -> tuple[LocalNetwork, RadioModel, V2VLink]:
    """Vehicle 2's v2v exchange, open on an in-process network (or on ``opener``), with its radio model."""
    net = LocalNetwork()
    radio = RadioModel(SYSIDS, seed)
    link = V2VLink(
        2,
        frozenset({1, 3}),
        opener or (lambda: net.bus(2)),
        Decoder(None, own_sysid=2, only=PEER_IDS),
        radio,
        TICK_MS,
        newest_only=newest_only,
    )
    link.open()
    return net, radio, link


def report(sysid: int, time_ms: int) -> PeerReport:
    return PeerReport.make(sysid, time_ms, np.array([25.0, 0.1, 10.0 * sysid, 5.0]), np.zeros((3, 2)))


# --- the tick gate ------------------------------------------------------------------------------------------


def test_the_gate_keeps_ticks_until_theirs_and_counts_what_the_flight_cannot_use() -> None:
    g = gate(lockstep=True, clock=FakeClock(100.0))
    g.on_tick(Tick(3, 300, SYSIDS, (), (TruthRow(1, (25.0, 0.0, 1.0, 2.0), True),)).encode())
    g.on_tick(Tick(100, 10_000, SYSIDS).encode())  # past the end
    g.on_tick(Tick(4, 400, SYSIDS, (), (TruthRow(9, (25.0, 0.0, 1.0, 2.0), True),)).encode())  # no vehicle 9
    g.on_tick(b"\xff not json")
    assert g.bad_ticks == 3 and list(g.inbox.ticks) == [3]
    assert g.next_tick(2, 0.0) is None  # lockstep: exactly its tick
    got = g.next_tick(3, 0.0)
    assert got is not None and got[1] == {1: [25.0, 0.0, 1.0, 2.0]} and got[2] == {1: True}
    g.on_tick(Stop().encode())
    assert g.stopped and g.next_tick(4, 10.0) is None


def test_a_rejoin_answer_for_another_process_is_not_taken() -> None:
    g = gate(lockstep=False, clock=FakeClock(100.0))
    x = (25.0, 0.0, 1.0, 2.0)
    g.on_tick(RejoinReply(2, 4243, 5, x).encode())  # another process on sysid 2
    g.on_tick(RejoinReply(3, 4242, 5, x).encode())  # another sysid
    assert g.inbox.rejoin is None and g.bad_ticks == 0
    g.on_tick(RejoinReply(2, 4242, 100, x).encode())  # past the flight's end
    assert g.inbox.rejoin is None and g.bad_ticks == 1
    g.on_tick(RejoinReply(2, 4242, 5, x).encode())
    assert g.inbox.rejoin == (5, list(x))


def test_a_rejoin_asks_until_the_answer_and_a_tick_are_both_in() -> None:
    g = gate(lockstep=False, clock=FakeClock(100.0))
    asked: list[int] = []

    def ask() -> None:  # the ground answers the second question, and is at tick 9 by then
        asked.append(1)
        if len(asked) == 2:
            g.on_tick(RejoinReply(2, 4242, 5, (25.0, 0.0, 1.0, 2.0)).encode())
            g.on_tick(Tick(9, 900, SYSIDS).encode())

    assert g.await_rejoin(ask, 30.0) == (5, [25.0, 0.0, 1.0, 2.0], 9) and len(asked) == 2


def test_a_rejoin_nobody_answers_gives_up_on_the_gates_clock() -> None:
    g = gate(lockstep=False, clock=FakeClock(100.0, step=1.0))  # a second of the clock at every read
    asked: list[int] = []
    assert g.await_rejoin(lambda: asked.append(1), 1.5) is None and len(asked) == 1


def test_a_real_time_tick_flown_on_the_own_clock_takes_the_late_grounds_faults_to_the_next() -> None:
    clock = FakeClock(100.0)
    g = gate(lockstep=False, clock=clock)
    first = g.next_tick(0, 0.0)
    assert first is None and g.self_paced == 0  # before the flight, only the ground starts it
    g.on_tick(Tick(4, 400, (1, 2)).encode())
    got = g.next_tick(4, 0.0)
    assert got is not None
    flown = g.begin(got[0])
    assert flown.k == 4 and g.t0 == pytest.approx(100.0 - 0.4) and g.live == [1, 2]
    clock.t = g.t0 + 0.5 + SELF_PACE_GRACE_S  # tick 5 is due, and its ground tick is not here
    got = g.next_tick(5, 0.0)
    assert got is not None and got[0] == Tick(5, 500, (1, 2)) and g.self_paced == 1
    g.begin(got[0])
    kill = LinkCommand("kill", "late")
    g.on_tick(Tick(5, 500, SYSIDS, (kill,)).encode())  # the ground's tick 5, after tick 5 was flown
    g.on_tick(Tick(6, 600, SYSIDS).encode())
    got = g.next_tick(6, 0.0)
    assert got is not None and g.begin(got[0]).faults == (kill,) and g.late_faults == []


def test_a_real_time_vehicle_behind_skips_to_the_newest_tick_and_keeps_the_skipped_ticks_faults() -> None:
    clock = FakeClock(100.0)
    g = gate(lockstep=False, clock=clock)
    g.on_tick(Tick(0, 0, SYSIDS).encode())
    got = g.next_tick(0, 0.0)
    assert got is not None and g.begin(got[0]).k == 0
    kill, degrade = LinkCommand("kill", "k6"), LinkCommand("degrade", "d7", loss=0.5)
    clock.t += 2.55  # tick 0 took 2.55 s: the ground issued ticks 1..25 meanwhile
    for k in range(1, 26):
        faults = (kill,) if k == 6 else (degrade,) if k == 25 else ()
        g.on_tick(Tick(k, 100 * k, SYSIDS, faults).encode())
    got = g.next_tick(1, 0.0)
    assert got is not None and got[0].k == 25  # the newest: ticks 1..24 are skipped (the caller coasts them)
    flown = g.begin(got[0])
    assert flown.faults == (kill, degrade) and g.inbox.ticks == {}  # tick 6's kill is not lost with its tick
    clock.t = g.t0 + 4.83 + SELF_PACE_GRACE_S  # no ground tick since; ticks 26..48 are due on the own clock
    got = g.next_tick(26, 0.0)
    assert got is not None and got[0] == Tick(48, 4800, SYSIDS) and g.self_paced == 1
    g.begin(got[0])
    clock.t = g.t0 + 5.13 + SELF_PACE_GRACE_S  # 49..51 due: 2 behind, less than SKIP_AFTER_TICKS: the next one
    got = g.next_tick(49, 0.0)
    assert got is not None and got[0].k == 49
    for k in range(50, 60):  # the ground back, 9 ticks ahead: the next one too
        g.on_tick(Tick(k, 100 * k, SYSIDS).encode())
    got = g.next_tick(50, 0.0)
    assert got is not None and got[0].k == 50
    lock = gate(lockstep=True, clock=clock)  # lockstep never skips: exactly tick k
    for k in (3, 4):
        lock.on_tick(Tick(k, 100 * k, SYSIDS).encode())
    got = lock.next_tick(3, 0.0)
    assert got is not None and got[0].k == 3
    first = gate(lockstep=False, clock=clock)  # before the flight is on: the first tick the ground sent
    for k in (0, 1, 2):
        first.on_tick(Tick(k, 100 * k, SYSIDS).encode())
    got = first.next_tick(0, 0.0)
    assert got is not None and got[0].k == 0


def test_the_end_wait_is_over_when_the_ground_says_so() -> None:
    g = gate(lockstep=True, clock=FakeClock(100.0))
    g.on_tick(Stop().encode())
    g.wait_for_stop(float("inf"))  # returns at once: the ground said the flight is over
    g2 = gate(lockstep=False, clock=FakeClock(100.0, step=5.0))
    g2.wait_for_stop(10.0)  # nobody says it: over by the gate's clock
    assert g.stopped and not g2.stopped


# --- the v2v exchange ---------------------------------------------------------------------------------------


def test_reports_wait_for_the_tick_after_theirs_and_go_through_the_radio_in_send_order() -> None:
    net, _, link = opened()
    peer1, peer3 = net.bus(1), net.bus(3)
    peer3.publish("v2v", Encoder(3).report(report(3, 0)))
    peer1.publish("v2v", Encoder(1).report(report(1, 0)) + Encoder(1).report(report(1, 100)))  # 1 is a tick ahead
    link.admit_previous(1, {1: True, 3: True}, 5.0, FakeClock(100.0), lambda: False)
    assert [(r.sysid, r.time_ms) for r in link.pending] == [(1, 100)]  # tick 1's report meets the radio at tick 2
    got = link.deliver(100)
    assert [(r.sysid, r.time_ms) for r in got] == [(1, 0), (3, 0)] and link.counts == V2VCounts(0, 2, 0)
    assert link.lockstep_timeouts == 0
    link.close()


def test_a_late_vehicle_of_a_large_real_time_fleet_decodes_only_each_peers_newest_bundle() -> None:
    # a large real-time fleet, the vehicle fell behind: three ticks of peer 1 and two of peer 3 wait in its inlet
    net, _, link = opened(newest_only=True)
    e1, e3 = Encoder(1), Encoder(3)
    for t in (0, 100, 200):
        net.bus(1).publish("v2v", e1.report(report(1, t)))
    for t in (0, 100):
        net.bus(3).publish("v2v", e3.report(report(3, t)))
    net.bus(3).publish("v2v", b"\xfd\x01garbage")  # no frame: kept for the decoder, which refuses it
    link.admit_previous(3, {}, 0.0, FakeClock(), lambda: False)
    got = link.deliver(300)
    assert sorted((r.sysid, r.time_ms) for r in got) == [(1, 200), (3, 100)]
    assert link.counts == V2VCounts(0, 2, 0, 3) and link.counts.to_json()["superseded"] == 3
    assert sum(link.decoder.rejected.values()) >= 1
    link.close()
    # otherwise (lockstep, small fleets) every datagram is read and every refusal counted
    net, _, link = opened()
    for t in (0, 100, 200):
        net.bus(1).publish("v2v", e1.report(report(1, t)))
    link.admit_previous(3, {}, 0.0, FakeClock(), lambda: False)
    assert len(link.deliver(300)) == 3 and link.counts.superseded == 0
    link.close()


def test_a_lockstep_wait_for_a_bundle_that_never_comes_is_bounded_and_counted() -> None:
    net, _, link = opened()
    link.admit_previous(3, {1: True, 3: False}, 2.0, FakeClock(100.0, step=1.0), lambda: False)
    assert link.lockstep_timeouts == 1
    link.admit_previous(4, {1: False, 3: False}, 2.0, FakeClock(100.0, step=1.0), lambda: False)  # nobody sent
    assert link.lockstep_timeouts == 1
    link.close()


def test_a_link_killed_in_flight_drops_what_it_held_and_counts_it() -> None:
    net, radio, link = opened()
    net.bus(1).publish("v2v", Encoder(1).report(report(1, 0)))
    link.admit_previous(1, {}, 0.0, FakeClock(), lambda: False)
    radio.kill(1, 2)
    assert link.deliver(100) == [] and link.counts == V2VCounts(0, 0, 1)
    net.bus(1).publish("v2v", Encoder(1).report(report(1, 100)))
    link.admit_previous(2, {}, 0.0, FakeClock(), lambda: False)  # refused at the door now
    assert link.counts == V2VCounts(0, 0, 2)
    link.close()


def test_the_mesh_is_up_once_every_peer_beat_and_strangers_do_not_count() -> None:
    net, _, link = opened()
    heard: list[bytes] = []
    net.bus(1).subscribe("v2v", heard.append)
    link.beat(Encoder(2).heartbeat(0))
    assert len(heard) == 1 and link.counts == V2VCounts()  # a beat is no report
    net.bus(1).publish("v2v", Encoder(1).heartbeat(0))
    net.bus(9).publish("v2v", Encoder(9).heartbeat(0))
    link.take()
    assert not link.mesh_up
    net.bus(3).publish("v2v", Encoder(3).heartbeat(0))
    link.take()
    assert link.mesh_up
    assert link.publish(b"frames") and link.counts.sent == 2  # one a peer
    assert [type(d) for d in Decoder().feed(heard[0])] == [HeartbeatDecoded]
    link.close()


def test_garbage_on_v2v_is_refused_and_counted_by_plane_and_reason() -> None:
    net, _, link = opened()
    net.bus(1).publish("v2v", b"\xfd" * 40)
    link.take()
    assert link.rejected() == 1 and link.refusals() == {"v2v: malformed": 1}
    link.close()
    assert link.refusals() == {"v2v: malformed": 1}  # a closed bus's refusals are kept


def test_a_transport_that_will_not_open_is_retried_and_never_fatal(capsys: pytest.CaptureFixture[str]) -> None:
    other = LocalNetwork()
    taken = [False]

    def opener() -> Bus:
        if taken[0]:
            raise OSError(errno.EADDRINUSE, "port taken")
        return other.bus(2)

    _, _, link = opened(opener)
    link.kill()
    assert link.bus is None and not link.wanted and not link.publish(b"x")
    taken[0] = True
    link.reopen(7)
    assert link.wanted and link.fault is not None and "port taken" in link.fault and link.retry_k == 7 + V2V_RETRY_TICKS
    taken[0] = False
    link.retry(7 + V2V_RETRY_TICKS - 1)
    assert link.bus is None  # not before its next try
    link.retry(7 + V2V_RETRY_TICKS)
    assert link.bus is not None and link.fault is None
    err = capsys.readouterr().err
    assert err.count("retrying every") == 1 and "open again at tick 17" in err
    link.close()


# --- the link faults ----------------------------------------------------------------------------------------


def test_scenario_faults_apply_at_their_tick_and_a_bad_command_changes_nothing() -> None:
    net, radio, link = opened()
    faults = LinkFaults(2, [LinkFault(0.5, "restore", 1, 2), LinkFault(0.3, "kill", 1, 2)], radio, TICK_MS)
    faults.apply(200, (), link)
    assert radio.is_up(1, 2)
    faults.apply(300, (), link)
    assert not radio.is_up(1, 2) and radio.is_up(3, 2)
    faults.apply(500, (LinkCommand("degrade", "d", 3, 2, 0.5, 0.2),), link)
    assert radio.is_up(1, 2) and radio.state(3, 2).loss == 0.5
    faults.apply(600, (LinkCommand("stop", "s"),), link)  # not a radio action: refused, counted
    assert faults.refused == 1 and link.bus is not None


def test_a_hard_kill_closes_only_the_named_vehicles_transport(capsys: pytest.CaptureFixture[str]) -> None:
    net, radio, link = opened()
    faults = LinkFaults(2, [], radio, TICK_MS)
    faults.apply(100, (LinkCommand("kill", "k", hard=True, sysids=(3,)),), link)
    assert link.bus is not None
    faults.apply(200, (LinkCommand("kill", "k", hard=True, sysids=(2,)),), link)
    assert link.bus is None and radio.is_up(1, 2)  # the transport, not the radio model
    faults.apply(300, (LinkCommand("restore", "r", hard=True),), link)  # every vehicle's
    assert link.bus is not None and faults.refused == 0
    link.close()


# --- one tick flown, and the rejoin's stretch ---------------------------------------------------------------


def test_one_tick_flown_answers_with_the_plants_move_and_sends_its_frames(scenario: Any) -> None:
    net, _, link = opened(seed=scenario.seed)
    sent: list[bytes] = []
    net.bus(1).subscribe("v2v", sent.append)
    brain = VehicleBrain(brain_config(scenario, 2, None))
    body = VehicleSim(scenario, 2)
    enc = Encoder(2)
    truth = {s: [float(v) for v in initial_state(scenario, s)] for s in (1, 3)}
    x0 = as_state(body.x)
    done, frames = fly_tick(Tick(0, 0, SYSIDS), truth, brain, body, enc, link)
    assert (done.sysid, done.k, done.x, done.published, done.delivered) == (2, 0, x0, True, 0)
    assert done.x_next == as_state(body.x) != x0 and sent == [frames]
    kinds = [type(d).__name__ for d in Decoder().feed(frames)]
    assert kinds.count("ReportDecoded") == 1 and kinds.count("HeartbeatDecoded") == 1  # a beat at 1 Hz: tick 0
    done1, frames1 = fly_tick(Tick(1, 100, SYSIDS), truth, brain, body, enc, link)
    assert done1.k == 1 and "HeartbeatDecoded" not in [type(d).__name__ for d in Decoder().feed(frames1)]
    link.kill()
    done2, _ = fly_tick(Tick(2, 200, SYSIDS), truth, brain, body, enc, link)
    assert not done2.published and link.counts.sent == 4 and len(sent) == 2


def test_a_coasted_tick_flies_the_plant_on_under_the_held_command_and_predicts_the_estimate(scenario: Any) -> None:
    from sitl_formation.estimation.ekf import ekf_predict
    from sitl_formation.plant.model import rk4_step

    _, _, link = opened(seed=scenario.seed)
    brain = VehicleBrain(brain_config(scenario, 2, None))
    body = VehicleSim(scenario, 2)
    truth = {s: [float(v) for v in initial_state(scenario, s)] for s in (1, 3)}
    for k in range(3):  # the EKF starts at the second measurement: it runs from tick 1 on
        flown, _ = fly_tick(Tick(k, 100 * k, SYSIDS), truth, brain, body, Encoder(2), link)
    command, x_est = np.array(flown.u), np.array(flown.x_est)
    ekf = brain._ekf
    p = ekf.P
    x_before = np.array(body.x)
    out = [coast_tick(k, brain, body, Encoder(2), link) for k in (3, 4)]
    coasted = [d for d, _ in out]
    reports = [r for _, f in out for r in Decoder().feed(f) if type(r).__name__ == "ReportDecoded"]
    assert [r.report.time_ms for r in reports] == [300, 400] and all(d.published for d in coasted)
    sent = link.counts.sent
    assert np.array(reports[0].report.u_plan[0]) == pytest.approx(command, abs=1e-5)  # the command held, reported
    assert [d.k for d in coasted] == [3, 4] and all(d.coasted and d.iterations == 0 for d in coasted)
    assert all(np.array(d.u) == pytest.approx(command) for d in coasted)  # the command held
    assert coasted[0].x == as_state(x_before) and coasted[1].x == coasted[0].x_next == as_state(coasted[1].x)
    assert np.array(body.x) == pytest.approx(np.array(coasted[1].x_next))
    want_x, want_p = x_est, p
    for d in coasted:  # the estimate predicted one sample a tick, with the command held: no measurement
        want_x, want_p = ekf_predict(want_x, want_p, command, 0.1, ekf._q, rk4_step)
        assert np.array(d.x_est) == pytest.approx(want_x, abs=1e-9)
    assert pytest.approx(want_p) == ekf.P
    assert TickDone.decode(coasted[0].encode()) == coasted[0]  # on the wire, "coasted" says what it was
    # a run of skipped ticks speaks once, at its last tick, with the HEARTBEAT of a beat it crossed
    quiet, silent = coast_tick(5, brain, body, Encoder(2), link, speak=False)
    assert silent == b"" and not quiet.published and quiet.coasted and link.counts.sent == sent
    last, frames = coast_tick(6, brain, body, Encoder(2), link, speak=True, beat=True)
    kinds = [type(d).__name__ for d in Decoder().feed(frames)]
    assert last.published and kinds.count("ReportDecoded") == 1 and "HeartbeatDecoded" in kinds
    nxt, _ = fly_tick(Tick(7, 700, SYSIDS), truth, brain, body, Encoder(2), link)
    assert not nxt.coasted and nxt.iterations > 0  # the next tick flown solves again, from the predicted estimate


def test_the_rejoin_stretch_flies_straight_on_at_constant_speed() -> None:
    x = np.array([25.0, 0.3, 100.0, -50.0])
    stretch, x_now = rejoin_stretch(2, 4, x, 9, 0.1, "lost")
    assert [d.k for d in stretch] == [5, 6, 7, 8] and all(d.mode == "lost" and d.u == (0.0, 0.0) for d in stretch)
    assert all(d.x == d.x_est for d in stretch)  # no estimate while it was down: the truth
    ref = x.copy()
    for d in stretch:
        assert d.x == as_state(ref)
        ref = plant_step(ref, np.zeros(2), 0.1, np.zeros(4), np.random.default_rng(0))
    assert np.array_equal(x_now, ref) and x_now[IV] == 25.0 and x_now[IPSI] == pytest.approx(0.3, abs=1e-12)
    assert np.hypot(x_now[IX] - 100.0, x_now[IY] + 50.0) == pytest.approx(25.0 * 0.4)
    none, x_same = rejoin_stretch(2, 4, x, 5, 0.1, None)  # down for no tick: nothing to log
    assert none == [] and np.array_equal(x_same, x)


def test_the_gate_takes_a_rejoin_answer_only_for_its_own_pid_by_default() -> None:
    g = TickGate(2, SYSIDS, 100, 0.1, False, FakeClock())
    g.on_tick(RejoinReply(2, os.getpid(), 5, (25.0, 0.0, 1.0, 2.0)).encode())
    assert g.inbox.rejoin == (5, [25.0, 0.0, 1.0, 2.0])


# --- what each part imports ---------------------------------------------------------------------------------

NEVER = {
    "tickgate": ("sitl_formation.transport", "sitl_formation.messages.codec", "sitl_formation.brain", "vehicles"),
    "v2v": ("sitl_formation.brain", "sitl_formation.plant", "vehicles", "ground", "sitl_formation.launch"),
    "faults": ("sitl_formation.brain", "sitl_formation.plant", "sitl_formation.transport.bus", "vehicles.tickgate"),
    "step": ("sitl_formation.transport", "vehicles.tickgate", "vehicles.faults", "ground", "sitl_formation.launch"),
    "handshake": ("sitl_formation.brain", "vehicles.tickgate", "vehicles.step", "ground", "sitl_formation.launch"),
}
"""What each part's first paragraph says it never imports (prefixes of module names)."""


def _imports(module: str) -> set[str]:
    import ast
    import importlib.util
    from pathlib import Path

    spec = importlib.util.find_spec(f"vehicles.{module}")
    assert spec is not None and spec.origin is not None
    tree = ast.parse(Path(spec.origin).read_text(encoding="utf-8"))
    names = {a.name for n in ast.walk(tree) if isinstance(n, ast.Import) for a in n.names}
    return names | {n.module for n in ast.walk(tree) if isinstance(n, ast.ImportFrom) and n.module}


@pytest.mark.parametrize("part", sorted(NEVER))
def test_each_part_imports_nothing_its_docstring_rules_out(part: str) -> None:
    bad = {m for m in _imports(part) for p in NEVER[part] if m == p or m.startswith(p + ".")}
    assert bad == set()


def test_the_import_reader_sees_the_hosts_imports() -> None:
    assert {"vehicles.tickgate", "vehicles.v2v", "sitl_formation.messages.codec"} <= _imports("process")
