"""One UAV as an OS process: its plant, sensors, brain, links and clock.

The process only wires library pieces together: the plant (:mod:`~sitl_formation.plant.model`),
the sensors, the same :class:`~sitl_formation.brain.vehicle.VehicleBrain` that
``simulate`` runs, the MAVLink codec, two buses (the v2v plane on its own, so a
hard outage can close it; the sim and telemetry planes on the other) and the
ground's ticks.

Tick ``k`` starts when the ground's ``sim/tick`` message ``k`` is here. It names the
live vehicles, carries any runtime link faults, and relays every live vehicle's
true state at ``t_k`` from its ``sim/done`` message of tick ``k - 1`` (what this
vehicle's radar sees; the sim plane is never faulted) with whether it sent v2v
then. In lockstep the ground issues tick ``k`` only once every live vehicle has
finished tick ``k - 1``, so those are exactly the states after ``k - 1``. Then:

1. in lockstep, wait until the v2v bundles of tick ``k - 1`` from every peer that
   sent one have arrived (bounded), and put them through this vehicle's side of
   the radio model (the links ``peer -> self``) in the order they were sent;
2. apply the link faults due at ``t_k``; hand the brain what the radio delivers;
3. read the own sensors and the radar, step the brain, send the report on v2v
   (plus HEARTBEAT at 1 Hz of sim time and STATUSTEXT on a mode change), step the
   plant, publish ``sim/done`` (true state after the tick, and the figures of the
   record) to the ground, then the same frames on telemetry.

In real time nobody waits: the ground paces the ticks by the wall clock, and the
radar sees each peer's latest true state the ground had when it issued the tick.
A vehicle whose ground falls silent flies on by itself (``SELF_PACE_GRACE_S``);
its radar sees nobody until a ground ticks again, as no simulator relays the truth.

The sim plane carries nothing from vehicle to vehicle: each vehicle hears only the
ground there, whatever the size of the fleet (with N vehicles, one tick message a
tick instead of N - 1 peer messages).

The random streams are those of ``simulate`` (``default_rng([seed, purpose,
sysid])``) and the radio model is the same, so a lockstep flight is the same
flight as ``simulate``'s, to the bit.

It imports the brain, the vehicle's simulated body, the codec, the sim messages, the transports and the host plumbing; never the ground, analysis or the command line.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace
from typing import Any

import numpy as np

from sitl_formation.brain.vehicle import VehicleBrain, brain_config
from sitl_formation.config.scenario import Scenario
from sitl_formation.errors import MessageError
from sitl_formation.host.procs import BusSpec, emit, ready_line
from sitl_formation.host.procs import open_bus as _open_spec_bus
from sitl_formation.messages.codec import PEER_IDS, Decoder, Encoder, HeartbeatDecoded, ReportDecoded
from sitl_formation.messages.signing import PURPOSE_MAVLINK, PURPOSE_SIM, run_key
from sitl_formation.messages.sim import (
    MAX_REFUSAL_KEYS,
    LinkCommand,
    Ready,
    RejoinReply,
    RejoinRequest,
    Stop,
    Tick,
    TickDone,
    V2VCounts,
    as_input,
    as_state,
    decode_tick_plane,
)
from sitl_formation.messages.types import PeerReport
from sitl_formation.names import MODE_CODES, Mode
from sitl_formation.plant.model import plant_step
from sitl_formation.sim.vehicle_sim import VehicleSim
from sitl_formation.state import IX, IY
from sitl_formation.transport.bus import Bus, Inlet
from sitl_formation.transport.radio import RadioModel, RadioQueue
from sitl_formation.transport.sealed import SealedBus
from sitl_formation.transport.udp_bus import bus_refusals

SELF_PACE_GRACE_S = 0.05
"""Real time: how late past its time a tick may be before the vehicle flies it without the ground."""
REJOIN_TIMEOUT_S = 30.0
"""Real time: how long a rejoining vehicle asks the ground for its place in the flight."""
END_WAIT_S = 10.0
"""Real time: how long after its last tick a vehicle waits for the ground's word that the flight is over."""
V2V_RETRY_TICKS = 10
"""Ticks between two tries to reopen a v2v transport that would not open (a port taken, say)."""


@dataclass(frozen=True)
class VehicleConfig:
    scenario: Scenario
    sysid: int
    bus: BusSpec
    key: bytes | None  # the fleet key: every key of the run is derived from it and the run id
    solver: str | None = None
    lockstep_wait_s: float = 5.0
    rejoin: bool = False  # real time: join the flight under way (a restart), from the ground's record of it


@dataclass
class _Inbox:
    """What the sim plane brought, under one lock: the main loop waits on it for a tick.

    Ticks are kept until the tick that uses them. (The v2v plane has no part here: the main loop
    reads it through its bus's inlet, a tick's N - 1 bundles in one go, with no thread woken and no
    handoff a datagram.)
    """

    lock: threading.Condition = field(default_factory=threading.Condition)
    ticks: dict[int, Tick] = field(default_factory=dict)  # k -> the ground's latest tick k
    stop: bool = False
    rejoin: tuple[int, list[float]] | None = None  # the ground's answer to a rejoin: (last tick done, x after it)


BusOpener = Callable[[int, tuple[str, ...], tuple[str, ...]], Bus]
"""Opens a bus for ``(sysid, planes, inlets)``: the configured transport's, or an in-memory one in tests."""


class VehicleProcess:
    """One vehicle's host: the sim-plane handler (:meth:`on_tick`), the tick gate (:meth:`next_tick`), one
    tick (:meth:`step`) and the loop around them (:meth:`run`). ``open_bus`` and ``now`` (monotonic
    seconds) are the transport and the wall clock it uses: in tests, an in-memory bus and a clock of theirs."""

    def __init__(
        self, cfg: VehicleConfig, open_bus: BusOpener | None = None, now: Callable[[], float] = time.monotonic
    ) -> None:
        self.cfg = cfg
        self.open_bus: BusOpener = open_bus or (lambda sysid, planes, inlets: _open_bus(cfg.bus, sysid, planes, inlets))
        self.now = now
        sc = cfg.scenario
        self.sysid = cfg.sysid
        self.ts = sc.ts_s
        self.tick_ms = int(round(sc.ts_s * 1000.0))
        self.ids = np.array([v.sysid for v in sc.vehicles], dtype=int)
        self.peers = [int(s) for s in self.ids if s != cfg.sysid]
        self.peer_set = frozenset(self.peers)
        self.brain = VehicleBrain(brain_config(sc, cfg.sysid, cfg.solver), time.perf_counter)
        self.sim = VehicleSim(sc, cfg.sysid)  # the plant and sensors, with simulate's random streams
        self.radio = RadioModel(self.ids.tolist(), sc.seed, sc.link.loss, sc.link.latency_s)
        self.faults = sorted(sc.faults, key=lambda f: f.at_s)
        self.next_fault = 0
        run_id = cfg.bus.run_id
        mav_key = run_key(cfg.key, run_id, PURPOSE_MAVLINK) if cfg.key is not None else None
        self.sim_key = run_key(cfg.key, run_id, PURPOSE_SIM) if cfg.key is not None else None
        self.encoder = Encoder(cfg.sysid, 1, mav_key, link_id=cfg.sysid % 256)
        self.decoder = Decoder(mav_key, own_sysid=cfg.sysid, only=PEER_IDS)  # the frames it reads
        self.inbox = _Inbox()
        # Decoded v2v, the main loop's alone: reports kept until the tick that admits them to the radio model.
        self.pending: list[PeerReport] = []
        self.seen: set[tuple[int, int]] = set()  # (sysid, time_ms) of the reports here or admitted last tick
        self.in_flight: RadioQueue[PeerReport] = RadioQueue(self.radio, self.tick_ms)  # admitted, not yet due
        self.sysids = frozenset(int(s) for s in self.ids)
        self.lockstep = cfg.lockstep_wait_s > 0
        self.t0: float | None = None  # real time: when tick 0 was due (monotonic s), set by the first tick
        self.live = [int(s) for s in self.ids]  # the live vehicles of the latest tick
        self.late_faults: list[LinkCommand] = []  # real time: faults of ground ticks that came too late
        self.self_paced = 0  # real time: ticks flown on the own clock, the ground's tick not (yet) here
        self.tlm_frames = b""  # the last tick's telemetry
        self.v2v: Bus | None = None
        self.v2v_in: Inlet | None = None  # the v2v bus's inlet: what the peers sent, decoded by the main loop
        self.v2v_overflow = 0  # v2v datagrams lost to a full inlet, of the v2v buses closed so far
        self.bus: Bus | None = None
        self.stop = threading.Event()
        self.bad_ticks = 0
        self.v2v_counts = {"sent": 0, "delivered": 0, "dropped": 0}
        self.lockstep_timeouts = 0
        self.heard: set[int] = set()  # peers whose v2v HEARTBEAT reached us (the v2v mesh is up)
        self.v2v_wanted = True  # False from a hard kill to its restore
        self.v2v_fault: str | None = None  # why the v2v transport is not open though wanted (it retries)
        self.v2v_retry_k = 0  # the tick of the next try
        self.bus_refusals: dict[str, int] = {}  # of the v2v buses closed so far: "plane: reason" -> n

    # --- what the network brought: v2v read by the main loop, ticks on the transport's thread ---
    def _take_v2v(self, timeout_s: float = 0.0) -> None:
        """Decode the v2v datagrams here so far (waiting up to ``timeout_s`` if none): peers' reports go to
        ``pending``, their HEARTBEATs to ``heard``."""
        if self.v2v_in is None:
            return
        peers = self.peer_set
        for data in self.v2v_in.take(timeout_s):
            for d in self.decoder.feed(data):
                if isinstance(d, ReportDecoded):
                    r = d.report
                    if r.sysid in peers:
                        self.pending.append(r)
                        self.seen.add((r.sysid, r.time_ms))
                elif isinstance(d, HeartbeatDecoded) and d.sysid in peers:
                    self.heard.add(d.sysid)

    def on_tick(self, data: bytes) -> None:
        """Take what came on ``sim/tick``: a tick, the stop, or the ground's answer to a rejoin. Anything this
        flight cannot use (malformed, a tick past the end, a truth row of a vehicle not in it) is counted."""
        try:
            msg = decode_tick_plane(data)
        except MessageError:
            self.bad_ticks += 1
            return
        if isinstance(msg, RejoinReply):  # the ground's answer to a vehicle that rejoins
            if msg.k >= self.cfg.scenario.n_steps:
                self.bad_ticks += 1
            elif msg.sysid == self.sysid and msg.pid == os.getpid():
                with self.inbox.lock:
                    self.inbox.rejoin = (msg.k, list(msg.x_next))
                    self.inbox.lock.notify_all()
            return
        if isinstance(msg, Tick) and not (
            msg.k < self.cfg.scenario.n_steps and all(r.sysid in self.sysids for r in msg.truth)
        ):
            self.bad_ticks += 1
            return
        with self.inbox.lock:
            if isinstance(msg, Stop):
                self.inbox.stop = True
            else:  # a repeat replaces it: the ground may re-issue a tick with a vehicle it gave up on left out
                self.inbox.ticks[msg.k] = msg
            self.inbox.lock.notify_all()

    # --- v2v plane ------------------------------------------------------------------------
    def open_v2v(self) -> None:
        if self.v2v is None:
            self.v2v = self.open_bus(self.sysid, ("v2v",), ("v2v",))
            self.v2v_in = self.v2v.inlet("v2v")

    def close_v2v(self) -> None:
        if self.v2v_in is not None:
            self._take_v2v()  # what came before the outage is still read
            self.v2v_overflow += self.v2v_in.dropped
            self.v2v_in = None
        if self.v2v is not None:
            for key, n in bus_refusals(self.v2v).items():
                self.bus_refusals[key] = self.bus_refusals.get(key, 0) + n
            self.v2v.close()
            self.v2v = None

    def reopen_v2v(self, k: int) -> None:
        """Open the v2v transport again (a hard restore, or a retry at tick ``k``); if it will not open (its
        port taken by another process meanwhile, say), say why once, fly on without it, and try again
        :data:`V2V_RETRY_TICKS` later: a fault of the transport never ends the flight."""
        self.v2v_wanted = True
        if self.v2v is not None:
            return
        try:
            self.open_v2v()
        except (OSError, ValueError, RuntimeError) as e:  # EADDRINUSE, a Zenoh session that will not open
            fault = f"v2v transport will not open: {e}"[:200]
            if fault != self.v2v_fault:
                print(f"vehicle {self.sysid}: {fault}; retrying every {V2V_RETRY_TICKS} ticks", file=sys.stderr)
            self.v2v_fault = fault
            self.v2v_retry_k = k + V2V_RETRY_TICKS
            return
        if self.v2v_fault is not None:
            print(f"vehicle {self.sysid}: v2v transport open again at tick {k}", file=sys.stderr, flush=True)
        self.v2v_fault = None

    def refusals(self) -> dict[str, int]:
        """Every refusal of this vehicle's receivers so far, by ``"plane: reason"``: its v2v decoder's
        (``v2v: unsigned``, ...), the sim messages it refused (``sim: bad tick``), and what its buses dropped
        before a message was read (``udp sim: unknown source``, ...)."""
        out: dict[str, int] = {}
        for (reason, _), n in self.decoder.rejected.items():
            out[f"v2v: {reason}"] = out.get(f"v2v: {reason}", 0) + n
        if self.bad_ticks:
            out["sim: bad tick"] = self.bad_ticks
        overflow = self.v2v_overflow + (self.v2v_in.dropped if self.v2v_in else 0)
        if overflow:
            out["v2v: inlet full"] = overflow
        buses = [b for b in (self.bus, self.v2v) if b is not None]
        for key, n in [*self.bus_refusals.items(), *(kv for b in buses for kv in bus_refusals(b).items())]:
            out[key] = out.get(key, 0) + n
        return out

    # --- one tick ---------------------------------------------------------------------------
    def _admit_previous(self, k: int, published: dict[int, bool]) -> None:
        """Wait (lockstep) for the bundles of tick k-1, then admit the reports sent before tick k, in send order."""
        t_ms = k * self.tick_ms
        t_prev = t_ms - self.tick_ms
        self._take_v2v()
        if k > 0 and self.v2v is not None and self.lockstep:
            want = [p for p, sent in published.items() if sent]
            deadline = self.now() + self.cfg.lockstep_wait_s
            while not all((p, t_prev) in self.seen for p in want) and not (self.stop.is_set() or self.inbox.stop):
                left = deadline - self.now()
                if left <= 0:  # the flight goes on, but it is no longer simulate's flight: say so
                    self.lockstep_timeouts += 1
                    break
                self._take_v2v(min(left, 0.1))
        # Only reports sent before this tick: a faster peer's report of tick k may already be here, and it
        # must meet the radio as it is after this tick's faults, i.e. at the next tick.
        held = sorted((r for r in self.pending if r.time_ms < t_ms), key=lambda r: (r.time_ms, r.sysid))
        self.pending = [r for r in self.pending if r.time_ms >= t_ms]
        self.seen = {s for s in self.seen if s[1] >= t_prev}
        for r in held:
            if not self.in_flight.send(r.sysid, self.sysid, r, r.time_ms):
                self.v2v_counts["dropped"] += 1

    def _deliver(self, t_ms: int) -> list[PeerReport]:
        due, dropped = self.in_flight.deliver(t_ms)
        self.v2v_counts["delivered"] += len(due)
        self.v2v_counts["dropped"] += dropped
        return [r for _, r in due]

    def _apply_faults(self, t_ms: int, runtime: Sequence[LinkCommand]) -> None:
        while self.next_fault < len(self.faults) and int(round(self.faults[self.next_fault].at_s * 1000.0)) <= t_ms:
            f = self.faults[self.next_fault]
            self.radio.apply(f.action, f.from_sysid, f.to_sysid, f.loss, f.latency_s)
            self.next_fault += 1
        for cmd in runtime:
            try:
                if cmd.hard:
                    if cmd.sysids is None or self.sysid in cmd.sysids:
                        if cmd.action == "kill":
                            self.v2v_wanted = False
                            self.v2v_fault = None
                            self.close_v2v()
                        else:
                            self.reopen_v2v(t_ms // self.tick_ms)
                else:
                    self.radio.apply(cmd.action, cmd.src, cmd.dst, cmd.loss or 0.0, cmd.latency_s or 0.0)
            except (TypeError, ValueError) as e:  # a bad command changes nothing
                self.bad_ticks += 1
                print(f"vehicle {self.sysid}: link command {cmd!r} ignored: {e}", file=sys.stderr, flush=True)

    def next_tick(self, k: int, wait_s: float) -> tuple[Tick, dict[int, list[float]], dict[int, bool]] | None:
        """Tick ``k``'s inputs once here: the tick, each live peer's true state at ``t_k`` and (lockstep)
        whether it sent v2v at ``k - 1``, both relayed by the tick. None after ``wait_s`` without a tick, or
        when the flight stops.

        Lockstep: exactly tick ``k``. Real time: the first tick from ``k`` on; once the flight is on, a ground
        that is silent past the tick's time (plus :data:`SELF_PACE_GRACE_S`) does not stop it: the vehicle
        flies tick ``k`` on its own clock with the last live set and no truth, and a new ground can attach later.
        """
        deadline = self.now() + wait_s
        box = self.inbox
        with box.lock:
            while not (box.stop or self.stop.is_set()):
                ahead = [j for j in box.ticks if j >= k]
                tick = box.ticks.get(k) if self.lockstep else box.ticks[min(ahead)] if ahead else None
                due = None if self.lockstep or self.t0 is None else self.t0 + k * self.ts + SELF_PACE_GRACE_S
                if tick is None and due is not None and self.now() >= due:
                    tick = Tick(k, k * self.tick_ms, tuple(self.live))
                    self.self_paced += 1
                if tick is not None:
                    live = set(tick.live)
                    rows = [r for r in tick.truth if r.sysid in live and r.sysid != self.sysid]
                    return (
                        tick,
                        {r.sysid: list(r.x) for r in rows},
                        {r.sysid: self.lockstep and r.published for r in rows},
                    )
                now = self.now()
                if now >= deadline and (due is None or now < due):
                    return None
                box.lock.wait(max((deadline if due is None else min(deadline, due)) - now, 0.0))
        return None

    def forget_before(self, k: int) -> None:
        """Drop ticks up to ``k``.

        In real time a ground tick older than ``k`` was never flown (it came after the vehicle flew that tick
        on its own clock): its faults go into the next tick. In lockstep it is a repeat of one flown.
        """
        with self.inbox.lock:
            if not self.lockstep:
                for j in sorted(j for j in self.inbox.ticks if j < k):
                    self.late_faults += self.inbox.ticks[j].faults
            self.inbox.ticks = {j: t for j, t in self.inbox.ticks.items() if j > k}

    def step(self, tick: Tick, truth: dict[int, list[float]], published: dict[int, bool]) -> TickDone:
        """Fly tick ``k``: ``truth`` holds the live peers' true states at ``t_k`` (what the radar sees)."""
        k = tick.k
        t_ms = k * self.tick_ms
        self._admit_previous(k, published)
        self._apply_faults(t_ms, tick.faults)
        if self.v2v_wanted and self.v2v is None and k >= self.v2v_retry_k:
            self.reopen_v2v(k)
        inbox = self._deliver(t_ms)
        others = sorted(truth)
        pos = np.array([truth[p][IX : IY + 1] for p in others], dtype=float).reshape(-1, 2)
        res = self.brain.step(t_ms, self.sim.readings(np.array(others, dtype=int), pos), inbox)
        frames = b"".join(self.encoder.report(rep) for rep in res.outbox)
        if k % max(1, int(round(1.0 / self.ts))) == 0:
            frames += self.encoder.heartbeat(MODE_CODES.get(res.mode, 0))
        for m in res.mode_changes:
            frames += self.encoder.statustext(m.text())
        sent = self.v2v is not None
        if self.v2v is not None:
            self.v2v.publish("v2v", frames)
            self.v2v_counts["sent"] += len(self.peers)
        self.tlm_frames = frames  # sent after the tick-done message, which the peers wait for
        x_before = self.sim.x
        x_next = self.sim.advance(res.command)
        return self._counted(
            TickDone(
                sysid=self.sysid,
                k=k,
                x=as_state(x_before),
                x_next=as_state(x_next),
                x_est=as_state(res.estimate),
                u=as_input(res.command),
                u_solver=as_input(res.solution.u[0]),
                solve_time_s=float(res.solve_time_s),
                iterations=int(res.solution.iterations),
                mode=res.mode,
                mode_changes=tuple(res.mode_changes),
                published=sent,
                delivered=len(inbox),
            )
        )

    def _counted(self, done: TickDone) -> TickDone:
        """``done`` with this process's counters so far."""
        in_inlet = self.v2v_in.dropped if self.v2v_in else 0
        return replace(
            done,
            rejected=sum(self.decoder.rejected.values()) + self.v2v_overflow + in_inlet,
            v2v=V2VCounts(**self.v2v_counts),
            lockstep_timeouts=self.lockstep_timeouts,
            bad_ticks=self.bad_ticks + (self.bus.refused_total if isinstance(self.bus, SealedBus) else 0),
            self_paced=self.self_paced,
            refused=tuple(sorted(self.refusals().items()))[:MAX_REFUSAL_KEYS],
            v2v_fault=self.v2v_fault,
        )

    def before_the_flight(self, ready: bytes, last_ready: float, last_beat: float) -> tuple[float, float]:
        """Until the first tick: beat on v2v, and tell the ground we are ready once every peer's beat reached us.

        Then, when the ground has every vehicle's ready, every v2v link is up in both directions, and no
        report of the first ticks is lost to a mesh still forming (Zenoh peers find each other through the
        rendezvous, asynchronously). Everyone beats until the flight starts, so a beat lost while a link
        was forming is sent again. Beats go around the radio model, which only ever sees reports. (On the
        sim plane a vehicle hears only the ground, whose ticks are sent again until they are answered.)
        """
        now = self.now()
        if now - last_beat >= 0.1 and self.v2v is not None:
            self.v2v.publish("v2v", self.encoder.heartbeat(0))
            last_beat = now
        self._take_v2v()
        mesh = self.peer_set <= self.heard
        if mesh and now - last_ready >= 0.5 and self.bus is not None:
            if last_ready == 0.0:
                emit(ready_line("vehicle", self.sysid))  # for the launcher
            self.bus.publish("sim/ready", ready)
            last_ready = now
        return last_ready, last_beat

    def _rejoin(self, timeout_s: float = REJOIN_TIMEOUT_S) -> int | None:
        """Join a real-time flight under way: the first tick to fly, or None when no answer came.

        Ask the ground (``sim/ready`` with ``rejoin``) for the last tick this vehicle finished and its true
        state after it; its airframe flew on without control while the process was down, so the plant
        starts from that state flown straight at constant speed (u = 0, no noise) to the ground's current
        tick. Those ticks go to the ground as tick-done messages in mode ``lost`` (estimate = truth: there
        was none), so the log has no gap. The brain starts afresh (its EKF from the next two measurements).
        """
        assert self.bus is not None
        ask = RejoinRequest(self.sysid, os.getpid()).encode()
        deadline = self.now() + timeout_s
        with self.inbox.lock:
            while self.inbox.rejoin is None or not self.inbox.ticks:
                if self.now() > deadline or self.stop.is_set() or self.inbox.stop:
                    return None
                self.inbox.lock.release()
                try:
                    self.bus.publish("sim/ready", ask)
                finally:
                    self.inbox.lock.acquire()
                self.inbox.lock.wait(0.2)
            k_last, x = self.inbox.rejoin
            k_now = max(k_last + 1, max(self.inbox.ticks))
        emit(ready_line("vehicle", self.sysid))
        x_arr = np.asarray(x, dtype=float)
        rng = np.random.default_rng(0)  # unused: no noise
        mode: Mode | None = "lost" if self.brain.config.role == "wingman" else None
        for k in range(k_last + 1, k_now):  # the stretch it was down, flown straight on, and logged
            x_next = plant_step(x_arr, np.zeros(2), self.ts, np.zeros(4), rng)
            done = TickDone(
                sysid=self.sysid,
                k=k,
                x=as_state(x_arr),
                x_next=as_state(x_next),
                x_est=as_state(x_arr),
                u=(0.0, 0.0),
                u_solver=(0.0, 0.0),
                solve_time_s=0.0,
                iterations=0,
                mode=mode,
            )
            self.bus.publish("sim/done", self._counted(done).encode())
            x_arr = x_next
        self.sim.x = x_arr
        self.t0 = self.now() - k_now * self.ts
        return k_now

    def connect(self) -> None:
        """Open the sim and telemetry planes (ticks go to :meth:`on_tick`) and the v2v plane."""
        bus = self.open_bus(self.sysid, ("sim/tick", "sim/done", "sim/ready", "tlm", "cmd"), ())
        self.bus = SealedBus(bus, self.sim_key, self.sysid) if self.sim_key is not None else bus
        self.bus.subscribe("sim/tick", self.on_tick)
        self.open_v2v()

    def run(self) -> int:
        from sitl_formation.brain.warmup import warmup

        warmup(solvers=(self.brain.config.problem.solver,), helpers=False)  # the kernels this vehicle flies
        self.connect()
        assert self.bus is not None
        ready = Ready(self.sysid, os.getpid()).encode()
        last_ready = last_beat = 0.0
        started = False
        k = 0
        try:
            if self.cfg.rejoin:
                first = self._rejoin()
                if first is None:
                    print(
                        f"vehicle {self.sysid}: --rejoin: no answer from a ground flying this flight after "
                        f"{REJOIN_TIMEOUT_S:.0f} s",
                        file=sys.stderr,
                        flush=True,
                    )
                    return 3
                started, k = True, first
            while not self.stop.is_set() and k < self.cfg.scenario.n_steps:
                got = self.next_tick(k, 0.05 if not started else 0.2)
                if got is None:
                    if self.inbox.stop:
                        break
                    if not started:
                        last_ready, last_beat = self.before_the_flight(ready, last_ready, last_beat)
                    continue
                started = True
                tick, truth, published = got
                k = tick.k
                if self.t0 is None:
                    self.t0 = self.now() - k * self.ts
                self.live = list(tick.live)
                self.forget_before(k)
                if self.late_faults:
                    tick = replace(tick, faults=(*self.late_faults, *tick.faults))
                    self.late_faults = []
                if self.sysid in tick.live:  # else: not (or no longer) part of this flight
                    done = self.step(tick, truth, published)
                    self.bus.publish("sim/done", done.encode())
                    self.bus.publish("tlm", self.tlm_frames)
                k += 1
            end = self.now() + (float("inf") if self.lockstep else END_WAIT_S)
            with self.inbox.lock:  # the last tick is flown: stay until the ground says the flight is over
                while not (self.inbox.stop or self.stop.is_set()) and self.now() < end:
                    self.inbox.lock.wait(0.2)
        finally:
            self.close_v2v()
            self.bus.close()
        return 0


def _open_bus(spec: BusSpec, sysid: int, planes: tuple[str, ...], inlets: tuple[str, ...]) -> Bus:
    return _open_spec_bus(spec, sysid, planes=planes, inlets=inlets)


def main(cfg: VehicleConfig) -> int:
    proc = VehicleProcess(cfg)

    def on_signal(signum: int, frame: Any) -> None:
        proc.stop.set()

    signal.signal(signal.SIGTERM, on_signal)
    signal.signal(signal.SIGINT, on_signal)
    signal.signal(signal.SIGHUP, on_signal)
    try:
        return proc.run()
    except Exception as e:  # report, never a traceback storm
        print(f"vehicle {cfg.sysid}: {type(e).__name__}: {e}", file=sys.stderr, flush=True)
        raise
