"""The ground process: clock master, logger, and the run folder's author.

It issues the ticks (lockstep: tick ``k`` once every live vehicle finished tick
``k - 1``; real time: at 10 Hz of the wall clock), each naming the live vehicles,
carrying the runtime link faults from ``sitl-formation link`` (the scenario's
schedule is applied by the vehicles themselves) and relaying every live vehicle's
true state from its latest tick-done message (lockstep: of tick ``k - 1``), which
is what the radars see. It records every telemetry frame and every vehicle's true
state to ``flight.tlog``, with a GLOBAL_POSITION_INT of every report for the map
(:func:`~sitl_formation.analysis.flightlog.global_position_frame`), link and mode events to
``events.jsonl``, and at the end writes ``summary.json`` (the same figures as
``simulate``'s), ``table1.md`` and the figures. In lockstep the tlog's record
stamps are sim time on the flight's start (see :mod:`sitl_formation.messages.tlog`): a
truth frame's is its tick's, a telemetry datagram's the sim time of the report in
it; in real time they are the wall clock's.

Relaying the truth costs each tick one hop through the ground, and saves every
vehicle the tick-done messages of all its peers: with N vehicles, the sim plane
carries 2N messages a tick instead of N².

It imports the library's messages, transports, host plumbing, clock and analysis; never the vehicles' package or the command line.
"""

from __future__ import annotations

import json
import os
import queue
import signal
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Any

from ground.gcs import GcsBridge
from ground.supervisor import Supervisor
from sitl_formation.analysis.flightlog import (
    SIM_COMPID,
    assemble_record,
    global_position_frame,
    position_encoder,
    truth_values,
)
from sitl_formation.config.scenario import Scenario, initial_state
from sitl_formation.errors import MessageError
from sitl_formation.host.procs import BusSpec, emit, ready_line
from sitl_formation.host.procs import open_bus as _open_spec_bus
from sitl_formation.host.tuning import freeze_heap
from sitl_formation.limits import (
    GROUND_SYSID,
    MAX_COMMANDS_PER_TICK,
    MAX_QUEUED_COMMANDS,
    MAX_SEEN_COMMAND_IDS,
)
from sitl_formation.messages.codec import Decoder, Encoder, ReportDecoded
from sitl_formation.messages.signing import PURPOSE_MAVLINK, PURPOSE_SIM, run_key
from sitl_formation.messages.sim import (
    LinkCommand,
    RejoinReply,
    RejoinRequest,
    Status,
    Stop,
    Tick,
    TickDone,
    TruthRow,
    as_state,
    decode_ready_plane,
)
from sitl_formation.messages.tlog import BY_VEHICLE, TlogWriter, sim_epoch_us, sim_stamp_us, split_by_sysid
from sitl_formation.sim.clock import LockstepClock, RealTimeClock
from sitl_formation.sim.record import FlightRecord, LinkEvent
from sitl_formation.transport.bus import Bus
from sitl_formation.transport.sealed import SealedBus
from sitl_formation.transport.udp_bus import bus_refusals


@dataclass(frozen=True)
class GroundConfig:
    scenario: Scenario
    bus: BusSpec
    out: Path
    clock: str = "lockstep"  # "lockstep" | "realtime"
    key: bytes | None = None  # the fleet key: every key of the run is derived from it and the run id
    solver: str | None = None
    ready_timeout_s: float = 30.0
    heartbeat_lost_s: float = 3.0  # sim time without a HEARTBEAT before a vehicle is marked lost
    gcs: str | None = None  # "udp:HOST:PORT": forward telemetry to a ground station (MAVProxy, QGroundControl)
    gcs_remote: bool = False  # the bridge may answer a ground station on another host (else: loopback only)
    lost_after_s: float = 10.0  # lockstep: wall time to wait for a vehicle before flying on without it
    twin: bool = True  # fly the communication-based twin in process for table1.md
    figures: bool = True  # write the figures into the run folder
    attach: bool = False  # real time: join a flight under way (a restart), from the first tick not yet flown
    scenario_toml: str = ""  # the scenario's text and overrides go into events.jsonl's start event,
    overrides: dict[str, Any] = field(default_factory=dict)  # so a flight can be rebuilt from its logs


@dataclass
class _Shared:
    lock: threading.Condition = field(default_factory=threading.Condition)
    ready: set[int] = field(default_factory=set)
    done: dict[int, dict[int, TickDone]] = field(default_factory=dict)  # sysid -> k -> done message
    # link commands waiting for a tick: bounded, so that a flood of them is refused (and counted), never held
    ctl: queue.Queue[LinkCommand] = field(default_factory=lambda: queue.Queue(MAX_QUEUED_COMMANDS))
    bad: int = 0
    refused: dict[str, int] = field(default_factory=dict)  # well-formed tick-done messages refused, by reason
    issued_hi: int = -1  # the latest tick issued
    # A tick-done message wakes the flight's thread only when it completes what that waits for (:meth:`wait`):
    # with N vehicles, not N wake-ups a tick.
    done_count: dict[int, int] = field(default_factory=dict)  # k -> vehicles whose tick-done of k is here
    latest: dict[int, int] = field(default_factory=dict)  # sysid -> its latest tick done
    wake: tuple[int, int] | None = None  # (k, n): wake once n tick-done messages of tick k are here; None: any

    def wait(self, wake: tuple[int, int] | None, timeout_s: float) -> None:
        """Wait (holding ``lock``) for a notify: by ``on_done`` only as ``wake`` says; others always notify."""
        self.wake = wake
        try:
            self.lock.wait(max(timeout_s, 0.0))
        finally:
            self.wake = None


TICK_WINDOW = 10
"""A tick-done message is taken for a tick at most this many ticks past the latest issued (in real time: or
past the tick the wall clock is at), so that a vehicle that flew a tick on its own clock a moment before the
ground issued it is heard; anything later is refused as ``out_of_window``."""

BusOpener = Callable[[int, tuple[str, ...]], Bus]
"""Opens a bus for ``(sysid, planes)``: the configured transport's, or an in-memory one in tests."""


class GroundProcess:
    """The ground's host: the sim-plane handlers (:meth:`on_ready`, :meth:`on_done`, :meth:`on_ctl`,
    :meth:`on_tlm`), the flight loop (:meth:`fly`) and the run folder (:meth:`write_outputs`). ``open_bus``
    and ``now`` (monotonic seconds) are the transport and the wall clock it uses: in tests, an in-memory bus
    and a clock of theirs."""

    def __init__(
        self, cfg: GroundConfig, open_bus: BusOpener | None = None, now: Callable[[], float] = time.monotonic
    ) -> None:
        self.cfg = cfg
        self.open_bus: BusOpener = open_bus or (lambda sysid, planes: _open_spec_bus(cfg.bus, sysid, planes=planes))
        self.now = now
        sc = cfg.scenario
        self.sc = sc
        self.ids = [v.sysid for v in sc.vehicles]
        self.n = sc.n_steps
        self.tick_ms = int(round(sc.ts_s * 1000.0))
        self.sh = _Shared()
        self.stop = threading.Event()
        self.bus: Bus | None = None
        self.tlog: TlogWriter | None = None
        self.events_f: Any = None
        self.tlog_lock = threading.Lock()
        run_id = cfg.bus.run_id
        mav_key = run_key(cfg.key, run_id, PURPOSE_MAVLINK) if cfg.key is not None else None
        self.sim_key = run_key(cfg.key, run_id, PURPOSE_SIM) if cfg.key is not None else None
        self.truth_enc = {s: Encoder(s, SIM_COMPID, mav_key, link_id=s % 256) for s in self.ids}
        self.position_enc = {s: position_encoder(s, mav_key) for s in self.ids}
        # the flight's wall-clock start (us, floored to the ms), set at the start event; in lockstep the tlog's
        # stamps are it + sim time, and the twin's log is stamped on it in either clock
        self.epoch_us: int | None = None
        self.sim_stamps = cfg.clock == "lockstep"
        self.issued_ms = 0  # the sim time of the latest tick issued
        self.tlm_frames: dict[int, int] = {}
        self._frames: list[bytes] = []  # the frames of the telemetry message being taken, to log
        self.lost: set[int] = set()
        self.runtime_events: list[LinkEvent] = []
        self.status_unsent = 0  # status snapshots too large for the transport
        self.ctl_seen: dict[Any, None] = {}  # the latest MAX_SEEN_COMMAND_IDS command ids taken, oldest first
        self.tlm_decoder = Decoder(mav_key, own_sysid=GROUND_SYSID, on_frame=self._log_frame)
        self.sup = Supervisor(sc, lost_after_s=cfg.heartbeat_lost_s)
        self.last_status = 0.0
        self.wall0 = self.now()  # the flight's start, reset when it starts
        self.gcs = GcsBridge(cfg.gcs, sc, remote=cfg.gcs_remote) if cfg.gcs else None
        self.lockstep_timeouts = 0
        self.bad_ticks: dict[str, int] = {}  # sim/tick messages each vehicle refused (its last done)
        self.first_k = 0  # the first tick of its record (> 0 when it attached to a flight under way)
        self.start_k = 0  # the first tick it issues
        self.rejoined: set[int] = set()  # pids of vehicles that rejoined the flight
        self.out_path = str(cfg.out.resolve())  # the run folder, in status snapshots (monitors name the run)
        self.issued: dict[int, Tick] = {}  # the ticks issued and not yet finished by every live vehicle
        self.clock_obj: LockstepClock | RealTimeClock | None = None  # the flight's clock, once it flies
        self.wall_s = 0.0  # the flight's wall time, once flown
        self.last_t_ms = 0  # the sim time it flew to
        # real time: a vehicle whose latest tick-done is this many ticks old is silent (dead or frozen), and
        # its truth is no longer relayed: radars see nobody where it was (``withheld``: since when, sim ms)
        self.silent_ticks = max(1, int(round(cfg.heartbeat_lost_s / sc.ts_s)))
        self.withheld: dict[int, int] = {}
        self.v2v_faults: dict[int, str | None] = {}  # sysid -> the v2v fault its latest tick-done reported
        self.vehicle_refused: dict[int, dict[str, int]] = {}  # sysid -> its receivers' refusals (latest done)
        self.flying = False  # set when the flight loop starts (before it, an attaching ground takes any tick)

    # --- handlers (transport threads) ---------------------------------------------------------
    def on_ready(self, data: bytes) -> None:
        try:
            msg = decode_ready_plane(data)
        except MessageError:
            self.sh.bad += 1
            return
        if isinstance(msg, RejoinRequest):
            self._answer_rejoin(msg.sysid, msg.pid)
            return
        with self.sh.lock:
            if msg.sysid in self.ids:
                self.sh.ready.add(msg.sysid)
                self.sh.lock.notify_all()
        event = self.sup.on_ready(msg.sysid, msg.pid)  # two processes on one sysid: said, and in the summary
        if event is not None:
            self.event(event.pop("event"), **event)

    def _answer_rejoin(self, sysid: int, pid: int) -> None:
        """A vehicle restarted in a real-time flight asks where it was: its last tick done, the state after it."""
        if sysid not in self.ids or self.bus is None or self.cfg.clock != "realtime":
            self.sh.bad += 1
            return
        with self.sh.lock:
            ticks = self.sh.done.get(sysid, {})
            k = max(ticks, default=-1)
            x = ticks[k].x_next if ticks else as_state(initial_state(self.sc, sysid))
            first = pid not in self.rejoined
            self.rejoined.add(pid)
        self.bus.publish("sim/tick", RejoinReply(sysid, pid, k, x).encode())
        if first:
            self.sup.on_ready(sysid, pid, restart=True)
            self.event("vehicle_rejoin", t_s=(k + 1) * self.sc.ts_s, sysid=sysid, pid=pid)

    def on_done(self, data: bytes) -> None:
        try:
            msg = TickDone.decode(data)
        except MessageError:
            self.sh.bad += 1
            return
        sysid, k = msg.sysid, msg.k
        if sysid not in self.ids or not k < self.n:
            self.sh.bad += 1
            return
        sh = self.sh
        with sh.lock:
            ticks = sh.done.setdefault(sysid, {})
            refusal = "duplicate" if k in ticks else self._out_of_window(k)
            if refusal is not None:  # taken once, and only for a tick this flight is at: never acted on
                sh.refused[refusal] = sh.refused.get(refusal, 0) + 1
                return
            sh.done_count[k] = sh.done_count.get(k, 0) + 1
            ticks[k] = msg
            if k > sh.latest.get(sysid, -1):
                sh.latest[sysid] = k
            if sh.wake is None or (sh.wake[0] == k and sh.done_count[k] >= sh.wake[1]):
                sh.lock.notify_all()
        self.sup.on_done(msg)
        self._note_vehicle(msg)
        self._log_truth(sysid, k, msg)
        for m in msg.mode_changes:
            self.event("mode", t_s=m.time_ms / 1000.0, sysid=sysid, peer=m.peer, mode=m.mode)

    def _note_vehicle(self, msg: TickDone) -> None:
        """Keep a vehicle's refusal counts, and say when its v2v transport fails to open and opens again."""
        with self.sh.lock:
            if msg.k < self.sh.latest.get(msg.sysid, -1):
                return  # a late one: older than what is kept
            self.vehicle_refused[msg.sysid] = dict(msg.refused)
            before = self.v2v_faults.get(msg.sysid)
            self.v2v_faults[msg.sysid] = msg.v2v_fault
        t_s = msg.k * self.sc.ts_s
        if msg.v2v_fault is not None and msg.v2v_fault != before:
            self.event("v2v_fault", t_s=t_s, sysid=msg.sysid, fault=msg.v2v_fault)
        elif msg.v2v_fault is None and before is not None:
            self.event("v2v_reopened", t_s=t_s, sysid=msg.sysid)

    def refused(self, totals: bool = False) -> dict[str, Any]:
        """Every refusal of every receiver, by receiver: ``ground`` (its telemetry decoder's ``tlm: REASON``,
        the sim messages it refused, what its bus dropped before reading, its GCS bridge's) and ``vehicle N``
        (as its latest tick-done says). ``totals``: each vehicle as one number (for the status snapshot,
        which must fit one datagram)."""
        ground: dict[str, int] = {}
        with self.tlog_lock:
            for (reason, _), n in self.tlm_decoder.rejected.items():
                ground[f"tlm: {reason}"] = ground.get(f"tlm: {reason}", 0) + n
        ground.update({f"sim: {reason}": n for reason, n in self.sim_refused().items()})
        with self.sh.lock:
            vehicles = {s: dict(r) for s, r in sorted(self.vehicle_refused.items())}
        ground.update(bus_refusals(self.bus))
        if self.gcs is not None:
            ground.update({f"gcs: {k}": n for k, n in self.gcs.refusals().items()})
        out: dict[str, Any] = {"ground": dict(sorted(ground.items()))}
        for s, r in vehicles.items():
            out[f"vehicle {s}"] = sum(r.values()) if totals else r
        return out

    def issue_tick(self, k: int) -> Tick:
        """Issue tick ``k`` on the sim plane: the supervisor advanced to it, the live vehicles, the link commands
        due, the truth the radars see. The ground then takes the vehicles' tick-done of ``k`` (and of earlier
        ticks, within :data:`TICK_WINDOW`). The flight loop's one step of issuing; tests drive the host with it."""
        t_ms = k * self.tick_ms
        self.issued_ms = t_ms
        for e in self.sup.advance(t_ms, self.now()):
            self.event(e.pop("event"), **e)
        live = [s for s in self.ids if s not in self.lost]
        tick = Tick(k, t_ms, tuple(live), tuple(self.drain_ctl(t_ms)), tuple(self.truth_rows(k, live)))
        self.issued[k] = tick
        with self.sh.lock:
            self.sh.issued_hi = max(self.sh.issued_hi, k)
        assert self.bus is not None
        self.bus.publish("sim/tick", tick.encode())
        return tick

    # --- what the ground has taken: for the summary, monitors and tests (copies, under the lock) ---------------

    def invalid_count(self) -> int:
        """Sim-plane messages refused as not a message this flight can use (bad JSON, fields out of bounds)."""
        with self.sh.lock:
            return self.sh.bad

    def queued_commands(self) -> int:
        """Link commands taken and waiting for a tick (at most :data:`MAX_QUEUED_COMMANDS`)."""
        return self.sh.ctl.qsize()

    def ready_vehicles(self) -> frozenset[int]:
        """The vehicles whose ready message the ground took."""
        with self.sh.lock:
            return frozenset(self.sh.ready)

    def taken_done(self) -> dict[int, dict[int, TickDone]]:
        """The tick-done messages the ground holds, by vehicle and tick."""
        with self.sh.lock:
            return {s: dict(d) for s, d in self.sh.done.items()}

    def _out_of_window(self, k: int) -> str | None:
        """``"out_of_window"`` for a tick-done of tick ``k`` the flight has not reached (:data:`TICK_WINDOW`), else
        None. An attaching ground takes any tick until it flies: those are its predecessor's."""
        if self.cfg.attach and not self.flying:
            return None
        hi = self.sh.issued_hi
        if self.flying and self.cfg.clock == "realtime":
            hi = max(hi, int((self.now() - self.wall0) / self.sc.ts_s) + self.start_k)
        return None if k <= hi + TICK_WINDOW else "out_of_window"

    def sim_refused(self) -> dict[str, int]:
        """Sim-plane messages the ground refused, by reason: the seal's (a keyless sender, another run, a
        replay, a wrong sender), ``invalid`` (not a message this flight can use) and the tick-done rules."""
        with self.sh.lock:
            out = dict(self.sh.refused)
            bad = self.sh.bad
        if bad:
            out["invalid"] = bad
        if isinstance(self.bus, SealedBus):
            for reason, n in self.bus.refused.items():
                out[reason] = out.get(reason, 0) + n
        return dict(sorted(out.items()))

    def on_tlm(self, data: bytes) -> None:
        with self.tlog_lock:  # the decoder and the tlog are shared by the transport's threads
            items = self.tlm_decoder.feed(data)  # every frame that passes its checks is kept by _log_frame
            if self.tlog is not None:  # and written here, the datagram's frames in one write (and syscall)
                t_ms = self._log_positions(items)
                self.tlog.write_many(self._frames, self._stamp(self.issued_ms if t_ms is None else t_ms))
            self._frames = []
            rejected: dict[tuple[str, int | None], int] = {key: n for key, n in self.tlm_decoder.rejected.items()}
            if self.gcs is not None:
                self.gcs.on_telemetry(items)
        self.sup.on_telemetry(items, self.now())
        self.sup.on_rejected(rejected)

    def _log_positions(self, items: list[Any]) -> int | None:
        """Queue a GLOBAL_POSITION_INT of each scenario vehicle's report among ``items`` (with ``tlog_lock``
        held); the latest sim time of those reports, None if there is none."""
        t_ms: int | None = None
        for item in items:
            if not isinstance(item, ReportDecoded) or item.report.sysid not in self.position_enc:
                continue
            r = item.report
            try:
                frame = global_position_frame(self.position_enc[r.sysid], r, self.sc.home)
            except ValueError:  # values no frame can carry: the decoder delivers none such
                continue
            self._frames.append(frame)
            self.tlm_frames[r.sysid] = self.tlm_frames.get(r.sysid, 0) + 1
            t_ms = r.time_ms if t_ms is None else max(t_ms, r.time_ms)
        return t_ms

    def _stamp(self, t_ms: int) -> int | None:
        """The tlog stamp of what happened at sim time ``t_ms``: lockstep, the epoch plus it; else None
        (the wall clock's, when it is written)."""
        if self.sim_stamps and self.epoch_us is not None:
            return sim_stamp_us(self.epoch_us, t_ms)
        return None

    def _log_frame(self, frame: bytes) -> None:
        if self.tlog is not None:
            self._frames.append(frame)
            self.tlm_frames[frame[5]] = self.tlm_frames.get(frame[5], 0) + 1

    def on_ctl(self, data: bytes) -> None:
        try:
            msg = LinkCommand.decode(data)  # the scenario's bounds (sitl_formation.limits), as every receiver
        except MessageError:
            self.sh.bad += 1
            return
        try:
            self.sh.ctl.put_nowait(msg)
        except queue.Full:  # a flood: refused and counted, never held
            self.sh.bad += 1

    # --- logging ----------------------------------------------------------------------------------
    def event(self, kind: str, **fields: Any) -> None:
        line = json.dumps({"event": kind, "wall_time": time.time(), **fields})
        with self.tlog_lock:
            if self.events_f is not None:
                self.events_f.write(line + "\n")
                self.events_f.flush()
        if kind != "mode":
            brief = {k: v for k, v in fields.items() if k != "scenario_toml"}
            print(f"ground: {kind} {json.dumps(brief)}", file=sys.stderr, flush=True)
        else:
            print(
                f"ground: {fields['sysid']}: leader {fields['peer']} -> {fields['mode']} at {fields['t_s']:.1f} s",
                file=sys.stderr,
                flush=True,
            )

    def _log_truth(self, sysid: int, k: int, msg: TickDone) -> None:
        frame = self.truth_enc[sysid].truth(k * self.tick_ms, truth_values(msg))
        with self.tlog_lock:
            if self.tlog is not None:
                self.tlog.write(frame, self._stamp(k * self.tick_ms))

    # --- the flight ---------------------------------------------------------------------------------
    def _wait_ready(self) -> bool:
        deadline = self.now() + self.cfg.ready_timeout_s
        with self.sh.lock:
            while set(self.ids) - self.sh.ready:
                left = deadline - self.now()
                if left <= 0 or self.stop.is_set():
                    missing = sorted(set(self.ids) - self.sh.ready)
                    print(
                        f"ground: vehicles not ready after {self.cfg.ready_timeout_s:.0f} s: {missing}",
                        file=sys.stderr,
                        flush=True,
                    )
                    return False
                self.sh.lock.wait(min(left, 0.2))
        return True

    def _wait_flying(self) -> bool:
        """Attach: wait for the vehicles' tick-done messages, then take the flight from the next tick on."""
        deadline = self.now() + self.cfg.ready_timeout_s
        with self.sh.lock:
            while not self.sh.done:
                left = deadline - self.now()
                if left <= 0 or self.stop.is_set():
                    print(
                        f"ground: --attach: no vehicle flying after {self.cfg.ready_timeout_s:.0f} s",
                        file=sys.stderr,
                        flush=True,
                    )
                    return False
                self.sh.lock.wait(min(left, 0.2))
            # the record starts at the first tick seen of every vehicle; the ticks, after the last one seen
            self.first_k = max(min(ticks) for ticks in self.sh.done.values())
            self.start_k = min(self.n, 1 + max(k for ticks in self.sh.done.values() for k in ticks))
        self.sup.since_ms = self.first_k * self.tick_ms
        return True

    def drain_ctl(self, t_ms: int) -> list[LinkCommand]:
        """The link commands tick ``t_ms`` relays: at most MAX_COMMANDS_PER_TICK (the rest wait for the next
        ticks, so that a tick stays small), repeats of a command taken left out."""
        out: list[LinkCommand] = []
        while len(out) < MAX_COMMANDS_PER_TICK:
            try:
                msg = self.sh.ctl.get_nowait()
            except queue.Empty:
                return out
            if msg.id in self.ctl_seen:
                continue  # a repeat: the sender had not yet seen its acknowledgement
            self.ctl_seen[msg.id] = None
            if len(self.ctl_seen) > MAX_SEEN_COMMAND_IDS:
                del self.ctl_seen[next(iter(self.ctl_seen))]
            if msg.action == "stop":
                self.stop.set()
                continue
            loss, latency_s = msg.loss or 0.0, msg.latency_s or 0.0
            try:
                if msg.hard:
                    for s in msg.sysids or [None]:
                        self.sup.on_link(t_ms, msg.action, s, None, hard=True)
                else:
                    self.sup.on_link(t_ms, msg.action, msg.src, msg.dst, loss, latency_s)
            except (ValueError, TypeError) as e:
                print(f"ground: link command refused: {e}", file=sys.stderr, flush=True)
                continue
            out.append(msg)
            self.runtime_events.append(
                LinkEvent(t_ms, msg.action + ("-hard" if msg.hard else ""), msg.src, msg.dst, loss, latency_s)
            )
            self.event(
                "link", t_s=t_ms / 1000.0, source="runtime", **{k: v for k, v in msg.to_json().items() if v is not None}
            )
        return out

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
            with self.sh.lock:
                for s in list(clock.live):
                    if j in self.sh.done.get(s, {}):
                        clock.finished(s, j)
                missing = {s for s in clock.live if j not in self.sh.done.get(s, {})}
                if missing and self.now() < deadline:  # the count is of every sender: lost ones too
                    self.sh.wait((j, len(clock.live)), min(deadline - self.now(), 0.25))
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

    def _resend_after(self, j: int, live: list[int] | None = None) -> None:
        assert self.bus is not None
        for k in sorted(k for k in self.issued if k > j):
            if live is not None:
                self.issued[k] = replace(self.issued[k], live=tuple(live))
            self.bus.publish("sim/tick", self.issued[k].encode())

    def fly(self) -> int:
        sc = self.sc
        lockstep = self.cfg.clock == "lockstep"
        clock: LockstepClock | RealTimeClock
        clock = LockstepClock(self.ids) if lockstep else RealTimeClock(self.ids, sc.ts_s, self.now)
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
        self.flying = True
        last_print = wall0
        for k in range(self.start_k, self.n + 1):
            # wait until tick k may go out (lockstep: every live vehicle finished k - 1, also after the last tick)
            if lockstep:
                assert isinstance(clock, LockstepClock)
                self._await_lockstep(k - 1, clock)
                self.issued = {j: t for j, t in self.issued.items() if j >= k - 1}
            elif k > self.start_k:
                with self.sh.lock:
                    while not self.stop.is_set():
                        for s in list(clock.live):
                            if k - 1 in self.sh.done.get(s, {}):
                                clock.finished(s, k - 1)
                        left = clock.wait_s()
                        if left <= 0:
                            break
                        self.sh.wait((-1, 0), left)  # the wall clock's time: no tick-done message ends it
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
        self.wall_s = self.now() - wall0
        self.clock_obj = clock
        self.last_t_ms = min(k, self.n) * self.tick_ms
        return 0 if not self.stop.is_set() else 1

    def truth_rows(self, k: int, live: list[int]) -> list[TruthRow]:
        """The true states the radars see in tick ``k``: ``[sysid, V, psi, x, y, published]`` per live vehicle,
        from its tick-done message of tick ``k - 1`` (lockstep; real time: its latest), ``published`` saying
        whether it sent v2v in that tick; at the flight's first tick, the scenario's initial states. A vehicle
        whose state the ground does not know (attached to a flight under way, not heard yet) has no row; nor, in
        real time, one whose latest tick-done is more than ``heartbeat_lost_s`` old (it died or froze: the
        radars lose it, as they would a vehicle that fell out of the sky), until it is heard again."""
        rows: list[TruthRow] = []
        realtime = self.cfg.clock != "lockstep"
        silent: dict[int, int] = {}  # real time: sysid -> its latest tick done, for those silent too long
        with self.sh.lock:
            for s in live:
                j = k - 1 if not realtime else self.sh.latest.get(s)
                if realtime and j is not None and k - 1 - j > self.silent_ticks:
                    silent[s] = j  # dead or frozen: no simulator keeps a ghost of it on the radars
                    continue
                done = self.sh.done.get(s, {}).get(j) if j is not None else None
                if done is not None:
                    rows.append(TruthRow(s, done.x_next, done.published))
                elif k == 0:
                    rows.append(TruthRow(s, as_state(initial_state(self.sc, s)), False))
        if realtime:
            self._note_withheld(k, silent)
        return rows

    def _note_withheld(self, k: int, silent: dict[int, int]) -> None:
        """Say when a vehicle's truth stops being relayed (``truth_withheld``) and when it is again
        (``truth_relayed``): real time, a vehicle silent on the sim plane for ``heartbeat_lost_s``."""
        t_s = k * self.tick_ms / 1000.0
        for s, j in sorted(silent.items()):
            if s not in self.withheld:
                self.withheld[s] = k * self.tick_ms
                self.event("truth_withheld", t_s=t_s, sysid=s, last_tick_s=j * self.tick_ms / 1000.0, source="silent")
        for s in sorted(set(self.withheld) - set(silent)):
            since_ms = self.withheld.pop(s)
            self.event("truth_relayed", t_s=t_s, sysid=s, withheld_s=(k * self.tick_ms - since_ms) / 1000.0)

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

    def lost_for_good(self) -> set[int]:
        """Vehicles the lockstep clock gave up on, or whose HEARTBEAT stopped and never came back."""
        gone = {int(x["sysid"]) for x in self.sup.summary()["lost_vehicles"] if x.get("back_at_s") is None}
        return self.lost | gone

    def record(self) -> FlightRecord:
        """The flight as ``simulate`` would have recorded it, from the vehicles' tick-done messages."""
        with self.sh.lock:
            rows = {s: {k: truth_values(m) for k, m in ticks.items()} for s, ticks in self.sh.done.items()}
            last = {s: ticks[max(ticks)] for s, ticks in self.sh.done.items() if ticks}
        v2v = {
            "sent": sum(m.v2v.sent for m in last.values()),
            "delivered": sum(m.v2v.delivered for m in last.values()),
            "dropped": sum(m.v2v.dropped for m in last.values()),
        }
        self.lockstep_timeouts = sum(msg.lockstep_timeouts for msg in last.values())
        self.bad_ticks = {str(s): msg.bad_ticks for s, msg in sorted(last.items())}
        if self.cfg.attach:  # from the first tick seen of every vehicle (some were not heard yet at the attach)
            self.first_k = max([self.first_k, *(min(ticks) for ticks in rows.values() if ticks)])
        return assemble_record(
            self.sc,
            self.cfg.solver or self.sc.control.solver,
            rows,
            self.lost_for_good(),
            self.runtime_events,
            v2v,
            self.wall_s,
            first_k=self.first_k,
        )

    def completion(self, record: FlightRecord) -> dict[str, Any]:
        """What completed, in words and figures: ``flight`` (the ground flew every tick, or where it stopped),
        ``record_s`` (the stretch of sim time the summary covers) and, per scenario vehicle, ``vehicles``:
        "whole flight", "M of N ticks (gaps)" or "left out: lost for good at T s"."""
        ts = self.sc.ts_s
        t0, t1 = self.first_k * ts, (self.first_k + record.t_s.size) * ts
        stopped = self.stop.is_set() or t1 < self.sc.duration_s - ts / 2
        vehicles: dict[str, str] = {}
        lost = self.sup.summary()["lost_vehicles"]
        for s in self.ids:
            if s not in record.vehicles:
                at = [x["lost_at_s"] for x in lost if x["sysid"] == s]
                vehicles[str(s)] = f"left out: lost for good at {at[-1]:.1f} s" if at else "left out: never heard"
                continue
            missing = sum(k1 - k0 for k0, k1 in record.gaps.get(s, []))
            n = record.t_s.size
            vehicles[str(s)] = "whole flight" if not missing else f"{n - missing} of {n} ticks (gaps)"
        return {
            "flight": f"stopped at t = {t1:.1f} s" if stopped else "flown to its end",
            "record_s": [round(t0, 3), round(t1, 3)],
            "vehicles": vehicles,
        }

    def gaps(self, record: FlightRecord) -> dict[str, list[dict[str, Any]]]:
        """Per vehicle, the stretches of ticks it did not report: ``from_s``, ``to_s``, ``ticks`` and ``why``."""
        ts = self.sc.ts_s
        end = self.first_k + record.t_s.size
        lost = self.sup.summary()["lost_vehicles"]
        out: dict[str, list[dict[str, Any]]] = {}
        for s, stretches in sorted(record.gaps.items()):
            rows = []
            for k0, k1 in stretches:
                if k1 >= end:
                    why = "silent to the end (its process died or froze; lost for good)"
                else:
                    why = "silent: no tick-done from it (its process stopped or froze), then heard again"
                declared = [x for x in lost if x["sysid"] == s and k0 * ts - 1e-9 <= x["lost_at_s"] <= k1 * ts]
                if declared:
                    why += f"; declared lost at {declared[0]['lost_at_s']:.1f} s"
                rows.append({"from_s": round(k0 * ts, 3), "to_s": round(k1 * ts, 3), "ticks": k1 - k0, "why": why})
            out[str(s)] = rows
        return out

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
        self.tlog = TlogWriter(cfg.out / tlog_name(cfg.out) if cfg.attach else cfg.out / "flight.tlog")
        self.events_f = open(cfg.out / "events.jsonl", "a")  # noqa: SIM115 (open for the flight; closed in run)
        if self.gcs is not None:
            try:
                self.gcs.start()  # before the bus: a ground station it cannot reach leaves nothing open
            except OSError as e:  # a host that does not resolve, no socket: a bad --gcs, one line
                raise ValueError(f"--gcs {self.cfg.gcs!r}: {e.strerror or e}") from None
        self.bus = self.connect()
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
                    tlog=self.tlog.path.name,
                )
            elif not self._wait_ready():
                return 3
            else:
                self.epoch_us = sim_epoch_us(time.time())
                self.event(
                    "start",
                    run_id=cfg.bus.run_id,
                    clock=cfg.clock,
                    transport=cfg.bus.transport,
                    vehicles=self.ids,
                    pid=os.getpid(),
                    solver=cfg.solver or self.sc.control.solver,
                    tlog_stamps="sim" if self.sim_stamps else "wall",
                    tlog_epoch_us=self.epoch_us,
                    scenario_source=self.sc.source,
                    scenario_toml=cfg.scenario_toml,
                    overrides=cfg.overrides,
                )
            freeze_heap()  # the start-up's objects: never scanned again by the collections of the flight
            threading.Thread(target=_preload_reporting, daemon=True).start()  # beside the flight
            rc = self.fly()
            clock = self.clock_obj
            assert clock is not None
            for _ in range(3):
                self.publish_status(self.last_t_ms, clock, ended=True)
                self.bus.publish("sim/tick", Stop().encode())
            self.event(
                "end",
                ticks=len(self.sh.done.get(self.ids[0], {})),
                completed=rc == 0,
                lost=sorted(self.lost_for_good()),
            )
            self.write_outputs()
        finally:
            if self.gcs is not None:
                self.gcs.close()
            self.bus.close()
            with self.tlog_lock:
                self.tlog.close()
                self.tlog = None
                self.events_f.close()
                self.events_f = None
        return rc

    def write_outputs(self) -> None:
        from sitl_formation.analysis.experiment import comm_twin, file_faults, fly, table1_reason, write_run_folder
        from sitl_formation.analysis.logwrite import write_flight_log
        from sitl_formation.analysis.metrics import summarize

        record = self.record()
        summary = summarize(record)
        clock = self.clock_obj
        assert clock is not None
        summary["clock"] = self.cfg.clock
        summary["transport"] = self.cfg.bus.transport
        summary["completed"] = not self.stop.is_set() and record.t_s.size == self.n - self.first_k
        summary["completion"] = self.completion(record)
        summary["gaps"] = self.gaps(record)
        if self.cfg.attach:  # the figures are of the rest of the flight; the part before is in the earlier tlog
            summary["attached_at_s"] = self.first_k * self.sc.ts_s
        summary["lost_vehicles"] = sorted(self.lost_for_good())
        summary["lockstep_timeouts"] = self.lockstep_timeouts  # > 0: a v2v bundle came late; not simulate's flight
        summary["supervisor"] = self.sup.summary()
        if self.gcs is not None:
            summary["gcs"] = {"target": self.cfg.gcs, **self.gcs.stats()}
        summary["ticks"] = {
            "issued": clock.ticks_issued,
            "overruns": clock.overruns,
            "overrun_share": clock.overruns / max(1, clock.ticks_issued),
        }
        if isinstance(clock, RealTimeClock):
            summary["ticks"]["worst_late_ms"] = round(clock.worst_late_s * 1000.0, 3)
        summary["refused"] = self.refused()
        refused = self.sim_refused()
        summary["messages"] = {
            "v2v": record.v2v,
            "tlm": {"frames_logged": dict(sorted(self.tlm_frames.items()))},
            "sim": {"rejected": sum(refused.values()), "rejected_by_vehicle": self.bad_ticks, "refused": refused},
        }
        twin = None
        no_table1 = table1_reason(record, file_faults(self.cfg.scenario_toml, self.sc.source, self.cfg.overrides))
        # no link failure before the end: no Table I, so no twin either
        if no_table1 is not None:
            print(f"ground: {no_table1}", flush=True)
        if (
            self.cfg.twin and no_table1 is None and not self.cfg.attach
        ):  # the communication-based twin, in process, with its own log
            # a flight stopped early is judged against its twin over the same stretch of time
            end_s = None if summary["completed"] else float(record.t_s[-1]) + self.sc.ts_s
            twin_record, twin = fly(comm_twin(self.sc, end_s), self.cfg.solver)
            write_flight_log(
                twin_record,
                self.cfg.out / "twin",
                self.cfg.scenario_toml,
                self.cfg.overrides,
                twin_record.solver,
                epoch_us=self.epoch_us,
            )  # on the flight's time axis
        write_run_folder(self.cfg.out, record, summary, twin, figures=self.cfg.figures)
        if self.tlog is not None:  # one log per vehicle, for the tools that take a log for one vehicle
            try:
                split_by_sysid(self.tlog.path, self.cfg.out / BY_VEHICLE)
            except (OSError, ValueError) as e:
                print(f"ground: {BY_VEHICLE}/ not written: {e}", file=sys.stderr, flush=True)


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
