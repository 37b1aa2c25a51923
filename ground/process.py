"""The ground process: clock master, logger, and the run folder's author; a small loop around its parts.

It issues the ticks (lockstep: tick ``k`` once every live vehicle finished tick ``k - 1``; real time: at
10 Hz of the wall clock), each naming the live vehicles, carrying the runtime link faults from
``sitl-formation link`` (the scenario's schedule is applied by the vehicles themselves) and relaying every
live vehicle's true state from its latest tick-done message (lockstep: of tick ``k - 1``), which is what the
radars see. Relaying the truth costs each tick one hop through the ground, and saves every vehicle the
tick-done messages of all its peers: with N vehicles, the sim plane carries 2N messages a tick instead of N².

The work is done by parts that are pure or testable alone: :mod:`ground.ticks` (the tick-done messages it
takes, the window, the truth it relays or withholds), :mod:`ground.commands` (the link commands waiting for a
tick, bounded), :mod:`ground.recorder` (``flight.tlog``, ``events.jsonl``, the telemetry decoder),
:mod:`ground.supervisor` (each vehicle's state from its telemetry), :mod:`ground.gcs` (the ground stations'
bridge), :mod:`ground.summary` (what ``summary.json`` adds, built once at the end) and :mod:`ground.outputs`
(the run folder). Here are the handlers that feed them from the bus, the flight loop and the start and end of
a run. It imports the library's messages, transports, host plumbing and clock, and the ground's parts; never
the vehicles' package or the command line.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

from ground.commands import CommandQueue
from ground.config import GroundConfig
from ground.gcs import GcsBridge
from ground.gcs_endpoint import GcsEndpoint, endpoint_port, endpoint_problem
from ground.orders import OrderDesk
from ground.outputs import write_outputs
from ground.recorder import FlightLog
from ground.summary import GroundSummary, TickCounts, VehicleTotals, completion, gaps, vehicle_totals
from ground.supervisor import Supervisor
from ground.ticks import TICK_WINDOW, Event, TickExchange
from sitl_formation.analysis.flightlog import assemble_record, truth_values
from sitl_formation.config.scenario import Scenario, initial_state, scenario_digest, with_commands
from sitl_formation.errors import MessageError
from sitl_formation.host.procs import emit, ready_line
from sitl_formation.host.procs import open_bus as _open_spec_bus
from sitl_formation.host.tuning import freeze_heap
from sitl_formation.limits import GROUND_SYSID
from sitl_formation.messages.codec import Decoded
from sitl_formation.messages.signing import PURPOSE_MAVLINK, PURPOSE_SIM, run_key
from sitl_formation.messages.sim import (
    LinkCommand,
    Ready,
    RejoinReply,
    RejoinRequest,
    State,
    Status,
    Stop,
    Tick,
    TickDone,
    TruthRow,
    as_state,
    decode_ready_plane,
)
from sitl_formation.messages.tlog import TlogWriter, sim_epoch_us
from sitl_formation.sim.clock import LockstepClock, RealTimeClock
from sitl_formation.sim.record import FlightRecord, LinkEvent
from sitl_formation.transport.bus import Bus
from sitl_formation.transport.sealed import SealedBus
from sitl_formation.transport.udp_bus import bus_refusals

__all__ = ["TICK_WINDOW", "BusOpener", "Flown", "GroundConfig", "GroundProcess", "main", "progress_line", "tlog_name"]

BusOpener = Callable[[int, tuple[str, ...]], Bus]
"""Opens a bus for ``(sysid, planes)``: the configured transport's, or an in-memory one in tests."""


@dataclass(frozen=True)
class Flown:
    """What the flight loop leaves: its clock (ticks issued, overruns), its wall time, the sim time it flew
    to, and whether it was stopped before its end."""

    clock: LockstepClock | RealTimeClock
    wall_s: float
    t_ms: int
    stopped: bool


END_GRACE_S = 60.0
"""Real time: how long after its last tick the ground waits at most for the last tick-done of late vehicles
(while their tick-dones still come: see :meth:`GroundProcess._await_stragglers`)."""
STRAGGLER_SILENCE_S = 3.0
"""Real time, after the last tick: the ground stops waiting for late vehicles once none of their tick-dones
came for this long (they are silent, not late)."""


class GroundProcess:
    """The ground's host: the sim-plane handlers (:meth:`on_ready`, :meth:`on_done`, :meth:`on_ctl`,
    :meth:`on_tlm`), the flight loop (:meth:`fly`) and the run folder (:meth:`write_outputs`). ``open_bus``
    and ``now`` (monotonic seconds) are the transport and the wall clock it uses: in tests, an in-memory bus
    and a clock of theirs. Its parts are public: ``ticks`` (:class:`~ground.ticks.TickExchange`),
    ``commands`` (:class:`~ground.commands.CommandQueue`), ``log`` (:class:`~ground.recorder.FlightLog`),
    ``sup`` (:class:`~ground.supervisor.Supervisor`)."""

    def __init__(
        self, cfg: GroundConfig, open_bus: BusOpener | None = None, now: Callable[[], float] = time.monotonic
    ) -> None:
        self.cfg = cfg
        self.open_bus: BusOpener = open_bus or (lambda sysid, planes: _open_spec_bus(cfg.bus, sysid, planes=planes))
        self.now = now
        sc = self.sc = cfg.scenario
        self.ids = [v.sysid for v in sc.vehicles]
        self.n = sc.n_steps
        self.tick_ms = int(round(sc.ts_s * 1000.0))
        self.stop = threading.Event()
        self.bus: Bus | None = None
        run_id = cfg.bus.run_id
        mav_key = run_key(cfg.key, run_id, PURPOSE_MAVLINK) if cfg.key is not None else None
        self.sim_key = run_key(cfg.key, run_id, PURPOSE_SIM) if cfg.key is not None else None
        self.ticks = TickExchange(
            self.ids,
            self.n,
            sc.ts_s,
            self._initial,
            now,
            realtime=cfg.clock == "realtime",
            attach=cfg.attach,
            # real time: a vehicle whose latest tick-done is this many ticks old is silent (dead or frozen), and
            # its truth is no longer relayed: radars see nobody where it was
            silent_ticks=max(1, int(round(cfg.heartbeat_lost_s / sc.ts_s))),
        )
        self.commands = CommandQueue()
        self.orders = OrderDesk(sc)
        self.slots: dict[int, tuple[float, float]] = {v.sysid: v.slot_m for v in sc.vehicles if v.slot_m is not None}
        """Each wingman's slot as its latest tick-done says (a new one is said in events.jsonl)."""
        self.issued_ms = 0  # the sim time of the latest tick issued
        self.log = FlightLog(self.ids, sc.home, mav_key, sim_stamps=cfg.clock == "lockstep")
        self.sup = Supervisor(sc, lost_after_s=cfg.heartbeat_lost_s)
        self.gcs = (
            GcsBridge(
                cfg.gcs,
                sc,
                remote=cfg.gcs_remote,
                orders=self.orders,
                on_event=self.event,
                leader_at=self.sup.estimate_of,
                log_frames=lambda f: self.log.frames(f, self.issued_ms),
            )  # fmt: skip
            if cfg.gcs
            else None
        )
        self.endpoints: list[GcsEndpoint] = []
        if cfg.gcs_per_vehicle is not None:
            problem = endpoint_problem(self.ids, cfg.gcs_per_vehicle)
            if problem is not None:
                raise ValueError(problem)
            self.endpoints = [
                GcsEndpoint(
                    "127.0.0.1",
                    endpoint_port(s, cfg.gcs_per_vehicle),
                    sc,
                    s,
                    orders=self.orders,
                    on_event=self.event,
                    leader_at=self.sup.estimate_of,
                    log_frames=lambda f: self.log.frames(f, self.issued_ms),
                )  # fmt: skip
                for s in self.ids
            ]
        self.issued: dict[int, Tick] = {}  # the ticks issued and not yet finished by every live vehicle
        self.issued_at: dict[int, float] = {}  # tick -> when it first went out (wall, ``now``)
        self.response_s: list[float] = []  # real time: per flown tick-done, how long after its tick went out
        self.lost: set[int] = set()  # vehicles the lockstep clock gave up on
        self.runtime_events: list[LinkEvent] = []
        self.status_unsent = 0  # status snapshots too large for the transport
        self.last_status = 0.0
        self.wall0 = self.now()  # the flight's start, reset when it starts
        self.first_k = 0  # the first tick of its record (> 0 when it attached to a flight under way)
        self.start_k = 0  # the first tick it issues
        self.flown: Flown | None = None  # the flight loop's result, once it flew
        self.digest = scenario_digest(sc)  # a vehicle's ready must carry it (on_ready)
        self.ready_refused: set[tuple[int, str]] = set()  # (sysid, why) of the readies refused, each said once
        self.out_path = str(cfg.out.resolve())  # the run folder, in status snapshots (monitors name the run)

    def _initial(self, sysid: int) -> State:
        return as_state(initial_state(self.sc, sysid))

    # --- handlers (transport threads) ---------------------------------------------------------
    def on_ready(self, data: bytes) -> None:
        try:
            msg = decode_ready_plane(data)
        except MessageError:
            self.ticks.refuse_invalid()
            return
        if isinstance(msg, RejoinRequest):
            self._answer_rejoin(msg.sysid, msg.pid)
            return
        problem = self._ready_problem(msg)
        if problem is not None:
            if (msg.sysid, problem) not in self.ready_refused and msg.sysid in self.ids:
                self.ready_refused.add((msg.sysid, problem))  # said once a vehicle and reason: it repeats its ready
                self.event("ready_refused", t_s=0.0, sysid=msg.sysid, pid=msg.pid, reason=problem)
            return
        self.ticks.take_ready(msg.sysid)
        event = self.sup.on_ready(msg.sysid, msg.pid)  # two processes on one sysid: said, and in the summary
        if event is not None:
            self._say(event)

    def _ready_problem(self, msg: Ready) -> str | None:
        """Why a vehicle's ready is not taken (another scenario or clock than the ground's), or None."""
        if msg.scenario != self.digest:
            return (
                f"it flies another scenario (digest {msg.scenario}, the ground's {self.digest}): start it with "
                "the ground's scenario file, seed and --set overrides"
            )
        if msg.clock != self.cfg.clock:
            return (
                f"it flies on the {msg.clock} clock, the ground on {self.cfg.clock}: give it --clock {self.cfg.clock}"
            )
        return None

    def _answer_rejoin(self, sysid: int, pid: int) -> None:
        """A vehicle restarted in a real-time flight asks where it was: its last tick done, the state after it."""
        if sysid not in self.ids or self.bus is None or self.cfg.clock != "realtime":
            self.ticks.refuse_invalid()
            return
        k, x, first = self.ticks.rejoin_point(sysid, pid)
        self.bus.publish("sim/tick", RejoinReply(sysid, pid, k, x).encode())
        if first:
            self.sup.on_ready(sysid, pid, restart=True)
            self.event("vehicle_rejoin", t_s=(k + 1) * self.sc.ts_s, sysid=sysid, pid=pid)

    def on_done(self, data: bytes) -> None:
        try:
            msg = TickDone.decode(data)
        except MessageError:
            self.ticks.refuse_invalid()
            return
        if not self.ticks.take_done(msg):  # taken once, and only for a tick this flight is at: never acted on
            return
        self.sup.on_done(msg)
        issued_at = self.issued_at.get(msg.k)
        if self.cfg.clock == "realtime" and issued_at is not None and not msg.coasted:
            self.response_s.append(self.now() - issued_at)  # how long after its tick went out it was done
        event = self.ticks.note_vehicle(msg)
        if event is not None:
            self._say(event)
        self.log.truth(msg, self.tick_ms)
        if msg.slot is not None and self.slots.get(msg.sysid) != msg.slot:
            if msg.sysid in self.slots:  # a slot it took in flight (the scenario's is not news)
                self.event("slot", t_s=msg.k * self.sc.ts_s, sysid=msg.sysid, slot_m=list(msg.slot))
            self.slots[msg.sysid] = msg.slot
        for m in msg.mode_changes:
            self.event("mode", t_s=m.time_ms / 1000.0, sysid=msg.sysid, peer=m.peer, mode=m.mode)

    def on_tlm(self, data: bytes) -> None:
        items, rejected = self.log.telemetry(data, self.issued_ms, self._to_ground_stations)
        self.sup.on_telemetry(items, self.now())
        self.sup.on_rejected(rejected)

    @property
    def bridges(self) -> list[GcsBridge]:
        """The fleet relay (``--gcs``) and each vehicle's own endpoint (``--gcs-per-vehicle``)."""
        return ([self.gcs] if self.gcs is not None else []) + list(self.endpoints)

    def _to_ground_stations(self, items: list[Decoded]) -> None:
        for bridge in self.bridges:
            bridge.on_telemetry(items)

    def on_ctl(self, data: bytes) -> None:
        self.commands.offer(data)  # the scenario's bounds (sitl_formation.limits), as every receiver

    # --- what the ground has taken: for the summary, monitors and tests (copies) ---------------------------
    def invalid_count(self) -> int:
        """Sim-plane messages refused as not a message this flight can use (bad JSON, fields out of bounds,
        a flood of link commands past the queue)."""
        return self.ticks.invalid() + self.commands.refused

    def queued_commands(self) -> int:
        """Link commands taken and waiting for a tick (at most :data:`~sitl_formation.limits.MAX_QUEUED_COMMANDS`)."""
        return self.commands.waiting

    def ready_vehicles(self) -> frozenset[int]:
        """The vehicles whose ready message the ground took."""
        return self.ticks.ready()

    def taken_done(self) -> dict[int, dict[int, TickDone]]:
        """The tick-done messages the ground holds, by vehicle and tick."""
        return self.ticks.done()

    def sim_refused(self) -> dict[str, int]:
        """Sim-plane messages the ground refused, by reason: the seal's (a keyless sender, another run, a
        replay, a wrong sender), ``invalid`` (not a message this flight can use) and the tick-done rules."""
        out = self.ticks.refused()
        bad = self.invalid_count()
        if bad:
            out["invalid"] = bad
        if isinstance(self.bus, SealedBus):
            for reason, n in self.bus.refused.items():
                out[reason] = out.get(reason, 0) + n
        return dict(sorted(out.items()))

    def refused(self, totals: bool = False) -> dict[str, Any]:
        """Every refusal of every receiver, by receiver: ``ground`` (its telemetry decoder's ``tlm: REASON``,
        the sim messages it refused, what its bus dropped before reading, its GCS bridge's) and ``vehicle N``
        (as its latest tick-done says). ``totals``: each vehicle as one number (for the status snapshot,
        which must fit one datagram)."""
        ground = self.log.refusals()
        ground.update({f"sim: {reason}": n for reason, n in self.sim_refused().items()})
        vehicles = self.ticks.vehicle_refusals()
        ground.update(bus_refusals(self.bus))
        if self.gcs is not None:
            ground.update({f"gcs: {k}": n for k, n in self.gcs.refusals().items()})
        out: dict[str, Any] = {"ground": dict(sorted(ground.items()))}
        for s, r in vehicles.items():
            out[f"vehicle {s}"] = sum(r.values()) if totals else r
        return out

    def truth_rows(self, k: int, live: list[int]) -> list[TruthRow]:
        """The true states the radars see in tick ``k`` (:meth:`ground.ticks.TickExchange.truth`), saying in
        ``events.jsonl`` when a silent vehicle's truth is withheld and when it is relayed again."""
        rows, events = self.ticks.truth(k, live)
        for e in events:
            self._say(e)
        return rows

    # --- logging ----------------------------------------------------------------------------------
    def event(self, kind: str, **fields: Any) -> None:
        self.log.event(kind, **fields)

    def _say(self, event: Event) -> None:
        fields = dict(event)
        self.log.event(fields.pop("event"), **fields)

    # --- the flight ---------------------------------------------------------------------------------
    def issue_tick(self, k: int) -> Tick:
        """Issue tick ``k`` on the sim plane: the supervisor advanced to it, the live vehicles, the link commands
        due, the truth the radars see. The ground then takes the vehicles' tick-done of ``k`` (and of earlier
        ticks, within :data:`TICK_WINDOW`). The flight loop's one step of issuing; tests drive the host with it."""
        t_ms = k * self.tick_ms
        self.issued_ms = t_ms
        self.issued_at.setdefault(k, self.now())
        for e in self.sup.advance(t_ms, self.now()):
            self._say(e)
        live = [s for s in self.ids if s not in self.lost]
        new, orders = self.orders.take(k)
        for o in new:
            self.event("order", t_s=t_ms / 1000.0, source="gcs", **o.to_json())
        tick = Tick(k, t_ms, tuple(live), tuple(self.drain_ctl(t_ms)), tuple(self.truth_rows(k, live)), orders)
        self.issued[k] = tick
        self.ticks.reach(k)
        assert self.bus is not None
        self.bus.publish("sim/tick", tick.encode())
        return tick

    def drain_ctl(self, t_ms: int) -> list[LinkCommand]:
        """The link commands tick ``t_ms`` relays (:meth:`ground.commands.CommandQueue.drain`): each applied to
        the supervisor and said in ``events.jsonl``; a ``stop`` stops the flight."""
        return self.commands.drain(lambda msg: self._apply(t_ms, msg))

    def _apply(self, t_ms: int, msg: LinkCommand) -> bool:
        """Act on a link command at ``t_ms``: whether the tick relays it."""
        if msg.action == "stop":
            self.stop.set()
            return False
        if msg.action == "formation":
            return self._formation(t_ms, msg)
        loss, latency_s = msg.loss or 0.0, msg.latency_s or 0.0
        try:
            if msg.hard:
                for s in msg.sysids or [None]:
                    self.sup.on_link(t_ms, msg.action, s, None, hard=True)
            else:
                self.sup.on_link(t_ms, msg.action, msg.src, msg.dst, loss, latency_s)
        except (ValueError, TypeError) as e:
            print(f"ground: link command refused: {e}", file=sys.stderr, flush=True)
            return False
        self.runtime_events.append(
            LinkEvent(t_ms, msg.action + ("-hard" if msg.hard else ""), msg.src, msg.dst, loss, latency_s)
        )
        self.event(
            "link", t_s=t_ms / 1000.0, source="runtime", **{k: v for k, v in msg.to_json().items() if v is not None}
        )
        return True

    def _formation(self, t_ms: int, msg: LinkCommand) -> bool:
        """``sitl-formation formation set``: the pattern's slots, given to the wingmen nearest them, as an order to
        the leader (relayed by this tick if taken: the command's acknowledgement)."""
        from sitl_formation.config.scenario import formation_slots
        from sitl_formation.guidance.orders import Order, assign_slots

        assert msg.pattern is not None and msg.spacing_m is not None
        current = dict(self.orders.slots)
        try:
            new = formation_slots(msg.pattern, len(current), msg.spacing_m, side=msg.side or "right")  # type: ignore[arg-type]
        except ValueError as e:
            why: str | None = str(e)
        else:
            why = self.orders.offer(self.sc.leader.sysid, Order("formation", slots=assign_slots(current, new)))
        fields = {"pattern": msg.pattern, "spacing_m": msg.spacing_m, "result": "ACCEPTED" if why is None else "DENIED"}
        self.event("formation_set", t_s=t_ms / 1000.0, **fields, **({"why": why} if why else {}))
        return why is None

    def _wait_ready(self) -> bool:
        missing = self.ticks.wait_ready(self.now() + self.cfg.ready_timeout_s, self.stop)
        if missing:
            refused = sorted({s for s, _ in self.ready_refused if s in missing})
            why = f" (refused: {refused}, see the ready_refused events)" if refused else ""
            print(
                f"ground: vehicles not ready after {self.cfg.ready_timeout_s:.0f} s: {missing}{why}",
                file=sys.stderr,
                flush=True,
            )
        return not missing

    def _wait_flying(self) -> bool:
        """Attach: wait for the vehicles' tick-done messages, then take the flight from the next tick on."""
        span = self.ticks.wait_flying(self.now() + self.cfg.ready_timeout_s, self.stop)
        if span is None:
            print(
                f"ground: --attach: no vehicle flying after {self.cfg.ready_timeout_s:.0f} s",
                file=sys.stderr,
                flush=True,
            )
            return False
        # the record starts at the first tick seen of every vehicle; the ticks, after the last one seen
        self.first_k, self.start_k = span
        self.sup.since_ms = self.first_k * self.tick_ms
        return True

    def _await_lockstep(self, j: int, clock: LockstepClock) -> None:
        """Wait until every live vehicle finished tick ``j``; give up on one after ``lost_after_s`` of wall time.

        While it waits it re-sends the ticks issued after ``j`` (a datagram lost on the way must not stall the
        flight; a vehicle takes each tick once) and keeps the monitors fed. A vehicle it gives up on is left
        out of those ticks, which are sent again: the others were waiting for its state after tick ``j``.
        """
        if j < 0:
            return
        deadline = self.now() + self.cfg.lost_after_s
        last_send = self.now()
        while not self.stop.is_set():
            left = deadline - self.now()  # the count is of every sender: lost ones too
            finished, missing = self.ticks.wait_done(j, clock.live, len(clock.live), min(left, 0.25))
            for s in finished:
                clock.finished(s, j)
            if not missing:
                return
            now = self.now()
            if now >= deadline:
                for s in sorted(missing):
                    self.lost.add(s)
                    clock.forget(s)
                    self.event("vehicle_lost", t_s=j * self.sc.ts_s, sysid=s, source="lockstep")
                self._resend_after(j, live=sorted(clock.live))
                return
            if now - last_send >= 0.25:
                self._resend_after(j)
                last_send = now
            if now - self.last_status >= 0.25:
                self.publish_status(j * self.tick_ms, clock)

    def _pace(self, j: int, clock: RealTimeClock) -> None:
        """Real time: wait until tick ``j + 1`` is due by the wall clock, noting who finished tick ``j``."""
        while not self.stop.is_set():
            for s in self.ticks.finished(j, clock.live):
                clock.finished(s, j)
            left = clock.wait_s()
            if left <= 0:
                return
            self.ticks.idle(left)  # the wall clock's time: no tick-done message ends it

    def _resend_after(self, j: int, live: list[int] | None = None) -> None:
        assert self.bus is not None
        for k in sorted(k for k in self.issued if k > j):
            if live is not None:
                self.issued[k] = replace(self.issued[k], live=tuple(live))
            self.bus.publish("sim/tick", self.issued[k].encode())

    def fly(self) -> int:
        """Fly from tick ``start_k`` to the end (or a stop): 0 when flown to its end, 1 when stopped."""
        sc = self.sc
        clock: LockstepClock | RealTimeClock
        clock = LockstepClock(self.ids) if self.cfg.clock == "lockstep" else RealTimeClock(self.ids, sc.ts_s, self.now)
        self.issued = {}
        for f in sc.faults:
            self.event(
                "link",
                t_s=f.at_s,
                source="scenario",
                action=f.action,
                **{k: v for k, v in (("from", f.from_sysid), ("to", f.to_sysid)) if v is not None},
            )
        wall0 = self.wall0 = self.now()
        self.ticks.fly(wall0, self.start_k)
        last_print = wall0
        for k in range(self.start_k, self.n + 1):
            # wait until tick k may go out (lockstep: every live vehicle finished k - 1, also after the last tick)
            if isinstance(clock, LockstepClock):
                self._await_lockstep(k - 1, clock)
                self.issued = {j: t for j, t in self.issued.items() if j >= k - 1}
            elif k > self.start_k:
                self._pace(k - 1, clock)
            if self.stop.is_set() or k == self.n:
                break
            self.issue_tick(k)
            t_ms = k * self.tick_ms
            clock.issue()
            now = self.now()
            if now - self.last_status >= 0.25:
                self.publish_status(t_ms, clock)
            if now - last_print >= 0.5:
                rtf = ((k - self.start_k) * sc.ts_s) / max(now - wall0, 1e-9)
                emit(progress_line(k, self.n, k * sc.ts_s, rtf, sc.duration_s))
                last_print = now
        stopped = self.stop.is_set()
        if isinstance(clock, RealTimeClock) and not stopped:
            self._await_stragglers()
        self.flown = Flown(clock, self.now() - wall0, min(k, self.n) * self.tick_ms, stopped)
        return 1 if stopped else 0

    def _await_stragglers(self) -> None:
        """Real time, the last tick issued: wait for the last tick-done of every vehicle not lost for good, so
        that a late one (coasting to catch up, or its messages queued behind a busy ground) ends its record
        with the flight's, not seconds before. It waits while their tick-dones still come: until
        :data:`STRAGGLER_SILENCE_S` passed without one, and at most :data:`END_GRACE_S`."""
        j = self.n - 1
        now = self.now()
        deadline, heard_at = now + END_GRACE_S, now
        live = [s for s in self.ids if s not in self.lost_for_good()]
        came = self.ticks.done_total()
        while not self.stop.is_set():
            _, missing = self.ticks.wait_done(j, live, len(live), 0.2)
            now, total = self.now(), self.ticks.done_total()
            if total != came:
                came, heard_at = total, now
            if not missing or now >= deadline or now - heard_at > STRAGGLER_SILENCE_S:
                return

    def publish_status(self, t_ms: int, clock: Any, ended: bool = False) -> None:
        """The supervisor's snapshot on sim/status, for monitors, with the run's names (``run_id``, ``clock``,
        ``transport``, ``scenario``, ``out``) and ``refused`` (:meth:`refused`, each vehicle as a total)."""
        now = self.now()
        snap = self.sup.snapshot(
            t_ms, (t_ms / 1000.0) / max(now - self.wall0, 1e-9), now, ended=ended, overruns=clock.overruns
        )
        snap["run_id"] = self.cfg.bus.run_id
        snap["clock"] = self.cfg.clock
        snap["transport"] = self.cfg.bus.transport
        snap["scenario"] = self.sc.name
        snap["out"] = self.out_path
        snap["refused"] = self.refused(totals=True)  # the sim plane's by reason in its ground entry
        assert self.bus is not None
        try:
            self.bus.publish("sim/status", Status.of(snap).encode())
        except ValueError as e:  # larger than the transport carries (a UDP datagram): the monitors miss it
            if not self.status_unsent:
                print(f"ground: status not sent: {e}", file=sys.stderr, flush=True)
            self.status_unsent += 1
        self.last_status = now

    # --- the end: the record and the summary, built once ----------------------------------------------
    def lost_for_good(self) -> set[int]:
        """Vehicles the lockstep clock gave up on, or whose HEARTBEAT stopped and never came back."""
        gone = {int(x["sysid"]) for x in self.sup.summary()["lost_vehicles"] if x.get("back_at_s") is None}
        return self.lost | gone

    def vehicle_totals(self) -> VehicleTotals:
        """The counts of every vehicle's latest tick-done: v2v frames, lockstep timeouts, ticks refused."""
        return self._record(self.ticks.done())[1]

    def flown_scenario(self) -> Scenario:
        """The scenario as flown: its commands and the orders ground stations gave (dated at their ticks)."""
        return with_commands(self.sc, self.orders.commands)

    def record(self) -> FlightRecord:
        """The flight as ``simulate`` would have recorded it, from the vehicles' tick-done messages."""
        return self._record(self.ticks.done())[0]

    def _record(self, done: dict[int, dict[int, TickDone]]) -> tuple[FlightRecord, VehicleTotals]:
        """The record of the tick-done messages ``done`` and the totals of each vehicle's latest one."""
        rows = {s: {k: truth_values(m) for k, m in ticks.items()} for s, ticks in done.items()}
        totals = vehicle_totals({s: ticks[max(ticks)] for s, ticks in done.items() if ticks})
        if self.cfg.attach:  # from the first tick seen of every vehicle (some were not heard yet at the attach)
            self.first_k = max([self.first_k, *(min(ticks) for ticks in rows.values() if ticks)])
        record = assemble_record(
            self.flown_scenario(),
            self.cfg.solver or self.sc.control.solver,
            rows,
            self.lost_for_good(),
            self.runtime_events,
            totals.v2v,
            self.flown.wall_s if self.flown is not None else 0.0,
            first_k=self.first_k,
        )
        return record, totals

    def summary(self, record: FlightRecord, totals: VehicleTotals) -> GroundSummary:
        """The ground's part of ``summary.json`` for the flight's ``record`` and the vehicles' ``totals`` (both
        of one look at what it took: :meth:`record`, :meth:`vehicle_totals`), once :meth:`fly` returned."""
        flown = self.flown
        assert flown is not None
        clock = flown.clock
        sup = self.sup.summary()
        lost = sup["lost_vehicles"]
        return GroundSummary(
            clock=self.cfg.clock,
            transport=self.cfg.bus.transport,
            completed=not self.stop.is_set() and record.t_s.size == self.n - self.first_k,
            completion=completion(record, self.ids, self.first_k, self.stop.is_set(), lost),
            gaps=gaps(record, self.first_k, lost),
            attached_at_s=self.first_k * self.sc.ts_s if self.cfg.attach else None,
            lost_vehicles=sorted(self.lost_for_good()),
            lockstep_timeouts=totals.lockstep_timeouts,
            supervisor=sup,
            gcs={"target": self.cfg.gcs, **self.gcs.stats()} if self.gcs is not None else None,
            gcs_endpoints={str(e.sysid): {**e.stats(), "connections": e.connections} for e in self.endpoints}
            if self.endpoints
            else None,
            ticks=TickCounts(
                clock.ticks_issued,
                clock.overruns,
                round(clock.worst_late_s * 1000.0, 3) if isinstance(clock, RealTimeClock) else None,
                totals.coasted if self.cfg.clock == "realtime" else None,
                list(self.response_s) if self.cfg.clock == "realtime" else None,
                self.sc.ts_s,
            ),
            refused=self.refused(),
            v2v=record.v2v,
            frames_logged=self.log.frames_logged(),
            sim_refused=self.sim_refused(),
            bad_ticks=totals.bad_ticks,
        )

    def write_outputs(self) -> None:
        """The run folder: ``summary.json`` (the metrics and :meth:`summary`), Table I, figures, logs."""
        from sitl_formation.analysis.metrics import summarize

        record, totals = self._record(self.ticks.done())
        summary = self.summary(record, totals).to_json(summarize(record))
        write_outputs(self.cfg, record, summary, self.log.epoch_us, self.log.tlog_path)

    # --- a run ------------------------------------------------------------------------------------------
    def connect(self) -> Bus:
        """Open the ground's bus, its handlers on the planes they read."""
        bus = self.open_bus(GROUND_SYSID, ("sim/tick", "sim/done", "sim/ready", "sim/ctl", "sim/status", "tlm"))
        self.bus = SealedBus(bus, self.sim_key, GROUND_SYSID) if self.sim_key is not None else bus
        self.bus.subscribe("sim/ready", self.on_ready)
        self.bus.subscribe("sim/done", self.on_done)
        self.bus.subscribe("tlm", self.on_tlm)
        self.bus.subscribe("sim/ctl", self.on_ctl)
        return self.bus

    def run(self) -> int:
        cfg = self.cfg
        cfg.out.mkdir(parents=True, exist_ok=True)
        tlog = TlogWriter(cfg.out / tlog_name(cfg.out) if cfg.attach else cfg.out / "flight.tlog")
        self.log.open(tlog, cfg.out / "events.jsonl")
        if self.gcs is not None:
            try:
                self.gcs.start()  # before the bus: a ground station it cannot reach leaves nothing open
            except OSError as e:  # a host that does not resolve, no socket: a bad --gcs, one line
                raise ValueError(f"--gcs {self.cfg.gcs!r}: {e.strerror or e}") from None
        for endpoint in self.endpoints:
            try:
                endpoint.start()
            except OSError as e:  # its port is taken
                for bridge in self.bridges:
                    bridge.close()
                raise ValueError(f"--gcs-per-vehicle: {e.strerror or e}") from None
        bus = self.connect()
        emit(ready_line("ground", GROUND_SYSID))
        rc = 1
        try:
            if cfg.attach:
                if not self._wait_flying():
                    return 3
                self.event(
                    "attach",
                    t_s=self.first_k * self.sc.ts_s,
                    run_id=cfg.bus.run_id,
                    clock=cfg.clock,
                    transport=cfg.bus.transport,
                    vehicles=self.ids,
                    pid=os.getpid(),
                    tlog=tlog.path.name,
                )
            elif not self._wait_ready():
                for _ in range(3):  # the flight is off: vehicles on other hosts, which no launcher here ends, stop
                    bus.publish("sim/tick", Stop().encode())
                return 3
            else:
                self.log.begin(sim_epoch_us(time.time()))
                self.event(
                    "start",
                    run_id=cfg.bus.run_id,
                    clock=cfg.clock,
                    transport=cfg.bus.transport,
                    vehicles=self.ids,
                    pid=os.getpid(),
                    solver=cfg.solver or self.sc.control.solver,
                    tlog_stamps="sim" if self.log.sim_stamps else "wall",
                    tlog_epoch_us=self.log.epoch_us,
                    scenario_source=self.sc.source,
                    scenario_toml=cfg.scenario_toml,
                    overrides=cfg.overrides,
                )
            freeze_heap()  # the start-up's objects: never scanned again by the collections of the flight
            threading.Thread(target=_preload_reporting, daemon=True).start()  # beside the flight
            rc = self.fly()
            self.ticks.end()  # what came until now is the flight's record, and its tlog's truth
            flown = self.flown
            assert flown is not None
            for _ in range(3):
                self.publish_status(flown.t_ms, flown.clock, ended=True)
                bus.publish("sim/tick", Stop().encode())
            self.event(
                "end",
                ticks=self.ticks.ticks_done(self.ids[0]),
                completed=rc == 0,
                lost=sorted(self.lost_for_good()),
            )
            self.write_outputs()
        finally:
            for bridge in self.bridges:
                bridge.close()
            bus.close()
            self.log.close()
        return rc


def progress_line(k: int, n: int, t_s: float, real_time_factor: float, duration_s: float) -> str:
    """``PROGRESS k n t_s rtf duration_s``: the line the ground prints for the launcher's progress bar and
    registry twice a second (read by :func:`sitl_formation.launch.launcher.parse_progress`)."""
    return f"PROGRESS {k} {n} {t_s:.1f} {real_time_factor:.2f} {duration_s:.1f}"


def tlog_name(out: Path) -> str:
    """The next free ``flight-N.tlog`` (N >= 2) in ``out``: where a ground that attached logs."""
    n = 2
    while (out / f"flight-{n}.tlog").exists():
        n += 1
    return f"flight-{n}.tlog"


def _preload_reporting() -> None:
    """Load what the run folder needs while the flight runs: matplotlib (~0.5 s). (The metrics need no numba:
    see :func:`sitl_formation.guidance.path.path_pose_many`.)"""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot  # noqa: F401

    import sitl_formation.analysis.report  # noqa: F401

    freeze_heap()  # modules for good: a collection in the flight need not scan them (every vehicle waits on one)


def main(cfg: GroundConfig) -> int:
    proc = GroundProcess(cfg)

    def on_signal(signum: int, frame: Any) -> None:
        proc.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGHUP, on_signal)  # in a session of its own it has no terminal; a HUP still ends it cleanly
    return proc.run()
