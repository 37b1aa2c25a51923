"""The ground's parts, each on its own, and the ground flying whole flights over the in-memory bus.

The tick exchange (:mod:`ground.ticks`: once, within the window, for a tick reached; the truth relayed or
withheld), the command queue (:mod:`ground.commands`: its bounds), the summary (:mod:`ground.summary`: gaps,
completion, the keys of ``summary.json``), and :class:`~ground.process.GroundProcess` flying lockstep flights
against scripted vehicles on a :class:`~sitl_formation.transport.local_bus.LocalNetwork`, its wall clock a
:class:`helpers.FakeClock`: no process, no socket, no wall time.
"""

from __future__ import annotations

import threading
from dataclasses import replace
from pathlib import Path
from typing import Any

import pytest
from helpers import FakeClock

from ground.commands import CommandQueue
from ground.process import GroundConfig, GroundProcess
from ground.summary import GroundSummary, TickCounts, completion, gaps, vehicle_totals
from ground.ticks import TICK_WINDOW, TickExchange
from sitl_formation.analysis.flightlog import assemble_record, truth_values
from sitl_formation.config.load import load_scenario
from sitl_formation.host.procs import BusSpec
from sitl_formation.limits import MAX_COMMANDS_PER_TICK, MAX_QUEUED_COMMANDS
from sitl_formation.messages.sim import LinkCommand, State, Tick, TickDone, V2VCounts, decode_tick_plane
from sitl_formation.transport.local_bus import LocalNetwork

SYSIDS = [1, 2, 3]
SPEC = BusSpec("udp", "unit", SYSIDS, udp_base_port=40_000)  # never opened: the ground gets an in-memory bus
X0: State = (25.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def scenario() -> Any:
    return load_scenario("paper", overrides={"duration_s": 2.0})  # 20 ticks


def _done(sysid: int, k: int, y: float = 0.0, **changes: Any) -> TickDone:
    msg = TickDone(
        sysid=sysid,
        k=k,
        x=(25.0, 0.0, 2.5 * k, y),
        x_next=(25.0, 0.0, 2.5 * (k + 1), y),
        x_est=(25.0, 0.0, 2.5 * k, y),
        u=(0.0, 0.0),
        u_solver=(0.0, 0.0),
        solve_time_s=1e-3,
        iterations=3,
        mode=None if sysid == 1 else "comm",
        published=True,
        delivered=2,
        v2v=V2VCounts(2 * (k + 1), 2 * (k + 1), 0),
    )
    return replace(msg, **changes)


def _exchange(clock: FakeClock | None = None, **kw: Any) -> TickExchange:
    return TickExchange(SYSIDS, 100, 0.1, lambda s: X0, clock or FakeClock(), **kw)


# --------------------------------------------------------------------------- the tick exchange


def test_a_tick_done_is_taken_once_and_only_within_the_window_of_the_latest_tick_issued() -> None:
    ex = _exchange()
    assert ex.take_done(_done(2, TICK_WINDOW - 1))  # nothing issued yet (tick -1): up to TICK_WINDOW - 1
    assert not ex.take_done(_done(2, TICK_WINDOW - 1))  # the same tick again: a duplicate, never acted on
    assert not ex.take_done(_done(3, TICK_WINDOW))  # past the window
    ex.reach(5)
    assert ex.take_done(_done(3, 5 + TICK_WINDOW)) and not ex.take_done(_done(3, 6 + TICK_WINDOW))
    assert not ex.take_done(_done(9, 1))  # no vehicle of this flight
    assert not ex.take_done(_done(2, 100))  # past the flight's last tick
    assert ex.refused() == {"duplicate": 1, "out_of_window": 2} and ex.invalid() == 2
    assert {s: sorted(t) for s, t in ex.done().items()} == {2: [TICK_WINDOW - 1], 3: [5 + TICK_WINDOW]}


def test_in_real_time_the_window_follows_the_wall_clock() -> None:
    clock = FakeClock(t=1000.0)
    ex = _exchange(clock, realtime=True)
    ex.fly(1000.0, start_k=0)
    clock.t += 3.0  # tick 30 is due by the wall clock, though the ground issued none yet (it was late)
    assert ex.take_done(_done(2, 30 + TICK_WINDOW)) and not ex.take_done(_done(2, 31 + TICK_WINDOW))
    assert ex.refused() == {"out_of_window": 1}


def test_an_attaching_ground_takes_any_tick_until_it_flies() -> None:
    ex = _exchange(attach=True)
    assert ex.take_done(_done(2, 60)) and ex.take_done(_done(3, 57)) and ex.take_done(_done(3, 58))
    assert ex.wait_flying(deadline_s=0.0, stop=threading.Event()) == (60, 61)  # first seen of all; after the last
    ex.fly(0.0, start_k=61)
    assert not ex.take_done(_done(2, 99))


def test_waiting_answers_who_finished_a_tick() -> None:
    ex = _exchange()
    stop = threading.Event()
    assert ex.wait_ready(deadline_s=0.0, stop=stop) == SYSIDS
    ex.take_ready(2)
    ex.take_ready(7)  # no vehicle of the flight: changes nothing
    assert ex.wait_ready(deadline_s=0.0, stop=stop) == [1, 3] and ex.ready() == {2}
    ex.take_done(_done(1, 0))
    ex.take_done(_done(3, 0))
    assert ex.wait_done(0, SYSIDS, 3, timeout_s=0.0) == ({1, 3}, {2})
    assert ex.finished(0, [1, 2]) == {1} and ex.ticks_done(3) == 1


def test_lockstep_relays_each_vehicles_state_after_the_tick_before() -> None:
    ex = _exchange()
    assert [(r.sysid, r.x, r.published) for r in ex.truth(0, SYSIDS)[0]] == [(s, X0, False) for s in SYSIDS]
    for s in SYSIDS:
        ex.take_done(_done(s, 0, float(s), published=s != 3))
    ex.take_done(_done(2, 1, 2.0))
    rows, events = ex.truth(1, SYSIDS)
    assert [(r.sysid, r.x, r.published) for r in rows] == [(s, (25.0, 0.0, 2.5, float(s)), s != 3) for s in SYSIDS]
    assert events == []  # lockstep withholds nothing: it waits for every live vehicle instead
    assert [r.sysid for r in ex.truth(2, SYSIDS)[0]] == [2]  # the others have not finished tick 1: no row


def test_in_real_time_a_silent_vehicles_truth_is_withheld_and_relayed_when_it_is_heard_again() -> None:
    ex = _exchange(realtime=True, silent_ticks=3)
    for k in range(10):
        ex.reach(k)
        for s in SYSIDS if k < 2 else (2, 3):  # the leader is silent from tick 2 on
            ex.take_done(_done(s, k, float(s)))
    rows, events = ex.truth(5, SYSIDS)  # 3 ticks since its last (tick 1): still relayed, its latest state
    assert [r.sysid for r in rows] == SYSIDS and rows[0].x == (25.0, 0.0, 5.0, 1.0) and events == []
    rows, events = ex.truth(6, SYSIDS)
    assert [r.sysid for r in rows] == [2, 3]
    assert events == [{"event": "truth_withheld", "t_s": 0.6, "sysid": 1, "last_tick_s": 0.1, "source": "silent"}]
    assert ex.truth(7, SYSIDS)[1] == []  # said once
    ex.take_done(_done(1, 9, 1.0))
    rows, events = ex.truth(10, SYSIDS)
    assert [r.sysid for r in rows] == SYSIDS
    assert events == [{"event": "truth_relayed", "t_s": 1.0, "sysid": 1, "withheld_s": pytest.approx(0.4)}]


def test_a_rejoining_vehicle_is_told_its_latest_tick_and_the_state_after_it() -> None:
    ex = _exchange()
    assert ex.rejoin_point(2, pid=10) == (-1, X0, True)  # never heard: its initial state
    ex.take_done(_done(2, 0))
    ex.take_done(_done(2, 4))
    assert ex.rejoin_point(2, pid=10) == (4, (25.0, 0.0, 12.5, 0.0), False)  # the same process asks again


def test_a_vehicles_v2v_fault_is_said_when_it_starts_and_when_it_ends_and_late_messages_change_nothing() -> None:
    ex = _exchange()
    for k in (0, 1, 2):
        ex.take_done(_done(2, k))
    fault = "v2v transport will not open"
    assert ex.note_vehicle(_done(2, 2, v2v_fault=fault, refused=(("v2v: unsigned", 4),))) == {
        "event": "v2v_fault",
        "t_s": 0.2,
        "sysid": 2,
        "fault": fault,
    }
    assert ex.note_vehicle(_done(2, 1, refused=(("v2v: unsigned", 1),))) is None  # older than what is kept
    assert ex.vehicle_refusals() == {2: {"v2v: unsigned": 4}}
    ex.take_done(_done(2, 3))
    assert ex.note_vehicle(_done(2, 3)) == {"event": "v2v_reopened", "t_s": pytest.approx(0.3), "sysid": 2}


# --------------------------------------------------------------------------- the command queue


def _cmd(i: int, action: str = "restore") -> bytes:
    return LinkCommand(action, f"c{i}", 1, 2).encode()  # type: ignore[arg-type]


def test_the_defaults_are_the_limits() -> None:
    q = CommandQueue()
    for i in range(MAX_QUEUED_COMMANDS + 1):
        q.offer(_cmd(i))
    assert q.waiting == MAX_QUEUED_COMMANDS and q.refused == 1
    assert len(q.drain(lambda c: True)) == MAX_COMMANDS_PER_TICK


def test_the_command_queue_is_bounded_in_what_it_holds_relays_and_remembers() -> None:
    q = CommandQueue(capacity=5, per_tick=2, remembered=3)
    assert [q.offer(_cmd(i)) for i in range(7)] == [True] * 5 + [False] * 2
    assert not q.offer(b'{"action": "degrade", "loss": 1.5}')  # past the bounds
    assert q.waiting == 5 and q.refused == 3
    assert [c.id for c in q.drain(lambda c: True)] == ["c0", "c1"]  # in the order taken, per_tick at most
    assert [c.id for c in q.drain(lambda c: c.id != "c2")] == ["c3", "c4"]  # refused by the caller: not counted
    assert q.drain(lambda c: True) == [] and q.waiting == 0 and q.remembered == 3
    q.offer(_cmd(4))  # a repeat of a command taken: left out
    q.offer(_cmd(0))  # one forgotten (the ids remembered are bounded): taken again
    assert [c.id for c in q.drain(lambda c: True)] == ["c0"]


# --------------------------------------------------------------------------- the summary


def _record(scenario: Any, silent: dict[int, range], lost: tuple[int, ...] = ()) -> Any:
    rows = {
        s: {k: truth_values(_done(s, k)) for k in range(scenario.n_steps) if k not in silent.get(s, ())} for s in SYSIDS
    }
    return assemble_record(scenario, "newton", rows, lost, first_k=0)


def test_gaps_and_completion_say_what_each_vehicle_did_not_report(scenario) -> None:
    record = _record(scenario, {2: range(5, 8), 1: range(14, 20)}, lost=(1,))  # a leader lost for good is kept
    lost = [{"sysid": 1, "lost_at_s": 1.7, "back_at_s": None}, {"sysid": 2, "lost_at_s": 9.0, "back_at_s": 9.5}]
    assert gaps(record, 0, lost) == {
        "1": [
            {
                "from_s": 1.4,
                "to_s": 2.0,
                "ticks": 6,
                "why": "silent to the end (its process died or froze; lost for good); declared lost at 1.7 s",
            }
        ],
        "2": [
            {
                "from_s": 0.5,
                "to_s": 0.8,
                "ticks": 3,
                "why": "silent: no tick-done from it (its process stopped or froze), then heard again",
            }
        ],
    }
    assert completion(record, SYSIDS, 0, False, lost) == {
        "flight": "flown to its end",
        "record_s": [0.0, 2.0],
        "vehicles": {"1": "14 of 20 ticks (gaps)", "2": "17 of 20 ticks (gaps)", "3": "whole flight"},
    }


def test_completion_names_a_stopped_flight_and_the_vehicles_left_out(scenario) -> None:
    record = _record(scenario, {3: range(0, 20)})  # never heard
    assert completion(record, SYSIDS, 0, True, [])["flight"] == "stopped at t = 2.0 s"  # stopped by a signal
    assert completion(record, SYSIDS, 0, False, [])["vehicles"]["3"] == "left out: never heard"
    lost = [{"sysid": 3, "lost_at_s": 0.4, "back_at_s": None}]
    assert completion(record, SYSIDS, 0, False, lost)["vehicles"]["3"] == "left out: lost for good at 0.4 s"
    short = _record(scenario, {s: range(12, 20) for s in SYSIDS})  # the flight ended at 1.2 s of its 2 s
    assert completion(short, SYSIDS, 0, False, [])["flight"] == "stopped at t = 1.2 s"


def test_the_summary_keeps_the_keys_and_order_of_summary_json(scenario) -> None:
    record = _record(scenario, {})
    totals = vehicle_totals({s: _done(s, 19, bad_ticks=s) for s in SYSIDS})
    assert totals.v2v == {"sent": 120, "delivered": 120, "dropped": 0} and totals.bad_ticks == {"1": 1, "2": 2, "3": 3}
    base = GroundSummary(
        clock="lockstep",
        transport="udp",
        completed=True,
        completion=completion(record, SYSIDS, 0, False, []),
        gaps=gaps(record, 0, []),
        attached_at_s=None,
        lost_vehicles=[],
        lockstep_timeouts=totals.lockstep_timeouts,
        supervisor={"lost_vehicles": []},
        gcs=None,
        ticks=TickCounts(20, 1),
        refused={"ground": {}},
        v2v=totals.v2v,
        frames_logged={3: 5, 1: 7},
        sim_refused={"duplicate": 2, "invalid": 1},
        bad_ticks=totals.bad_ticks,
    )
    metrics = {"scenario": "paper", "messages": {"v2v": {}}, "wall_time_s": 1.0}
    out = base.to_json(metrics)
    assert list(out) == [
        "scenario",
        "messages",
        "wall_time_s",
        "clock",
        "transport",
        "completed",
        "completion",
        "gaps",
        "lost_vehicles",
        "lockstep_timeouts",
        "supervisor",
        "ticks",
        "refused",
    ]
    assert out["messages"] == {
        "v2v": {"sent": 120, "delivered": 120, "dropped": 0},
        "tlm": {"frames_logged": {1: 7, 3: 5}},
        "sim": {
            "rejected": 3,
            "rejected_by_vehicle": {"1": 1, "2": 2, "3": 3},
            "refused": {"duplicate": 2, "invalid": 1},
        },
    }
    assert out["ticks"] == {"issued": 20, "overruns": 1, "overrun_share": 0.05} and metrics["messages"] == {"v2v": {}}
    attached = replace(base, attached_at_s=4.2, gcs={"target": "udp:127.0.0.1:14550"}, ticks=TickCounts(20, 0, 3.5))
    out = attached.to_json(metrics)
    assert list(out)[8:] == [
        "attached_at_s",
        "lost_vehicles",
        "lockstep_timeouts",
        "supervisor",
        "gcs",
        "ticks",
        "refused",
    ]
    assert out["ticks"]["worst_late_ms"] == 3.5


# --------------------------------------------------------------------------- whole flights over the in-memory bus


class ScriptedVehicle:
    """A vehicle that answers every tick on its bus at once with a tick-done (its state moved 2.5 m north),
    except the ticks in ``silent``; ``twice``: it sends each answer twice."""

    def __init__(self, net: LocalNetwork, sysid: int, silent: range = range(0), twice: bool = False) -> None:
        self.sysid, self.silent, self.twice = sysid, silent, twice
        self.bus = net.bus(sysid)
        self.ticks: list[Tick] = []
        self.bus.subscribe("sim/tick", self.on_tick)

    def on_tick(self, data: bytes) -> None:
        tick = decode_tick_plane(data)
        if not isinstance(tick, Tick) or tick.k in self.silent or any(t.k == tick.k for t in self.ticks):
            return  # a tick sent again (the ground re-sends while it waits) is flown once
        self.ticks.append(tick)
        for _ in range(2 if self.twice else 1):
            self.bus.publish("sim/done", _done(self.sysid, tick.k, float(self.sysid)).encode())


def _flying_ground(scenario: Any, tmp_path: Path, net: LocalNetwork, clock: FakeClock, **cfg: Any) -> GroundProcess:
    g = GroundProcess(GroundConfig(scenario, SPEC, tmp_path, **cfg), open_bus=lambda s, planes: net.bus(s), now=clock)
    g.connect()
    return g


def test_a_lockstep_flight_relays_each_tick_the_states_after_the_one_before(scenario, tmp_path: Path) -> None:
    net = LocalNetwork()
    g = _flying_ground(scenario, tmp_path, net, FakeClock(t=100.0))
    vehicles = [ScriptedVehicle(net, s, twice=s == 2) for s in SYSIDS]
    cli = net.bus(254)
    kill = LinkCommand("kill", "k1", 1, 2)
    g.on_ctl(kill.encode())
    cli.publish("sim/ctl", kill.encode())  # a repeat: relayed once
    assert g.fly() == 0
    for v in vehicles:
        assert [t.k for t in v.ticks] == list(range(scenario.n_steps))
    ticks = vehicles[0].ticks
    assert ticks[0].faults == (kill,) and all(t.faults == () for t in ticks[1:])
    for t in ticks[1:]:
        assert [(r.sysid, r.x) for r in t.truth] == [(s, (25.0, 0.0, 2.5 * t.k, float(s))) for s in SYSIDS]
    record, totals = g.record(), g.vehicle_totals()
    assert g.sim_refused() == {"duplicate": scenario.n_steps}  # vehicle 2's second answers
    summary = g.summary(record, totals)
    assert summary.completed and summary.completion["flight"] == "flown to its end"
    assert summary.completion["vehicles"] == {str(s): "whole flight" for s in SYSIDS} and summary.gaps == {}
    assert (summary.ticks.issued, summary.ticks.overruns, summary.ticks.worst_late_ms) == (scenario.n_steps, 0, None)
    assert summary.v2v == {"sent": 3 * 2 * scenario.n_steps, "delivered": 3 * 2 * scenario.n_steps, "dropped": 0}
    assert [(e.time_ms, e.action) for e in record.link_events if e.time_ms == 0] == [(0, "kill")]


def test_lockstep_gives_up_on_a_silent_vehicle_after_lost_after_s_and_flies_on_without_it(scenario, tmp_path) -> None:
    net = LocalNetwork()
    clock = FakeClock(t=100.0, step=0.5)  # every read of the wall clock: half a second later
    g = _flying_ground(scenario, tmp_path, net, clock, lost_after_s=2.0)
    vehicles = [ScriptedVehicle(net, s, silent=range(8, 99) if s == 3 else range(0)) for s in SYSIDS]
    assert g.fly() == 0
    ticks = vehicles[0].ticks
    assert [t.k for t in ticks] == list(range(scenario.n_steps))
    assert all(t.live == tuple(SYSIDS) for t in ticks[:8])  # tick 8 went out before vehicle 3 was given up on
    assert all(t.live == (1, 2) for t in ticks[9:]) and [r.sysid for r in ticks[9].truth] == [1, 2]
    assert g.lost_for_good() == {3}
    record = g.record()
    assert sorted(record.vehicles) == [1, 2]  # a wingman lost for good is left out of the record
    summary = g.summary(record, g.vehicle_totals())
    assert summary.completed and summary.lost_vehicles == [3]
