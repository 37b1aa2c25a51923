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
A vehicle whose ground falls silent flies on by itself (:data:`~vehicles.tickgate.SELF_PACE_GRACE_S`);
its radar sees nobody until a ground ticks again, as no simulator relays the truth.

The sim plane carries nothing from vehicle to vehicle: each vehicle hears only the
ground there, whatever the size of the fleet (with N vehicles, one tick message a
tick instead of N - 1 peer messages).

The random streams are those of ``simulate`` (``default_rng([seed, purpose,
sysid])``) and the radio model is the same, so a lockstep flight is the same
flight as ``simulate``'s, to the bit.

The host is a small loop around parts that each read, and are tested, alone: the tick gate
(:mod:`vehicles.tickgate`: the sim-plane handler and which tick to fly), the v2v exchange
(:mod:`vehicles.v2v`: its transport, decoding, this vehicle's side of the radio model), the link faults
(:mod:`vehicles.faults`), one tick flown (:mod:`vehicles.step`) and the way into a flight
(:mod:`vehicles.handshake`: ready, or a rejoin).

It imports those parts, the brain, the vehicle's simulated body, the codec, the sim messages, the transports
and the host plumbing; never the ground, analysis or the command line.
"""

from __future__ import annotations

import os
import signal
import sys
import threading
import time
from collections.abc import Callable, Sequence
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from sitl_formation.brain.vehicle import VehicleBrain, brain_config
from sitl_formation.config.scenario import Scenario, commands_due, scenario_digest
from sitl_formation.guidance.orders import order_problem
from sitl_formation.host.procs import BusSpec, emit, ready_line
from sitl_formation.host.procs import open_bus as _open_spec_bus
from sitl_formation.limits import POS_MAX_M
from sitl_formation.messages.codec import PEER_IDS, Decoder, Encoder
from sitl_formation.messages.signing import PURPOSE_MAVLINK, PURPOSE_SIM, run_key
from sitl_formation.messages.sim import MAX_REFUSAL_KEYS, Ready, RejoinRequest, Tick, TickDone, TickOrder
from sitl_formation.names import Mode
from sitl_formation.sim.vehicle_sim import VehicleSim
from sitl_formation.transport.bus import Bus
from sitl_formation.transport.radio import RadioModel
from sitl_formation.transport.sealed import SealedBus
from sitl_formation.transport.udp_bus import bus_refusals
from vehicles.faults import LinkFaults
from vehicles.handshake import Handshake, rejoin_stretch
from vehicles.step import beat_ticks, coast_tick, fly_tick
from vehicles.tickgate import Inbox, TickGate, TickInputs
from vehicles.v2v import V2VLink

REJOIN_TIMEOUT_S = 30.0
"""Real time: how long a rejoining vehicle asks the ground for its place in the flight."""
END_WAIT_S = 10.0
"""Real time: how long after its last tick a vehicle waits for the ground's word that the flight is over."""
LOSSY_RADIO_FROM_VEHICLES = 10
"""Real-time fleets of this many vehicles or more fly v2v as a lossy radio: over Zenoh it is published with
congestion control DROP and received through a channel that drops its oldest message when full
(:class:`~sitl_formation.transport.zenoh_bus.ZenohBus`'s ``drop_planes``), and each tick a vehicle decodes only
its peers' newest datagrams (:func:`vehicles.v2v.newest_of_each`). A vehicle too late to read its peers'
reports then loses the oldest, as a busy receiver does, instead of holding every sender back through the
router (with BLOCK, one starved vehicle stalled the fleet: a 50-UAV fleet on 2 cores fell 10-20 s behind)
and decoding reports a newer one supersedes. What is lost that way is not counted as refused: smaller fleets,
which no machine here overloads, keep every message and count every refusal exactly, and lockstep keeps every
plane loss-free at any size (its flight is ``simulate``'s, whose radio model is the only loss)."""


@dataclass(frozen=True)
class VehicleConfig:
    scenario: Scenario
    sysid: int
    bus: BusSpec
    key: bytes | None  # the fleet key: every key of the run is derived from it and the run id
    solver: str | None = None
    lockstep_wait_s: float = 5.0
    rejoin: bool = False  # real time: join the flight under way (a restart), from the ground's record of it


BusOpener = Callable[[int, tuple[str, ...], tuple[str, ...]], Bus]
"""Opens a bus for ``(sysid, planes, inlets)``: the configured transport's, or an in-memory one in tests."""


class VehicleProcess:
    """One vehicle's host: its parts (:attr:`gate`, :attr:`link`, :attr:`faults`), one tick (:meth:`step`)
    and the loop around them (:meth:`run`). ``open_bus`` and ``now`` (monotonic seconds) are the transport
    and the wall clock it uses: in tests, an in-memory bus and a clock of theirs."""

    def __init__(
        self, cfg: VehicleConfig, open_bus: BusOpener | None = None, now: Callable[[], float] = time.monotonic
    ) -> None:
        self.cfg = cfg
        self.lockstep = cfg.lockstep_wait_s > 0
        # a large real-time fleet's v2v is a lossy radio (LOSSY_RADIO_FROM_VEHICLES)
        self.lossy_radio = not self.lockstep and len(cfg.scenario.vehicles) >= LOSSY_RADIO_FROM_VEHICLES
        lossy = ("v2v",) if self.lossy_radio else ()
        self.open_bus: BusOpener = open_bus or (
            lambda sysid, planes, inlets: _open_bus(
                replace(cfg.bus, drop_planes=tuple(p for p in planes if p in lossy)), sysid, planes, inlets
            )
        )
        self.now = now
        sc = cfg.scenario
        self.sysid = cfg.sysid
        self.ts = sc.ts_s
        self.tick_ms = int(round(sc.ts_s * 1000.0))
        ids = [int(v.sysid) for v in sc.vehicles]
        self.peers = [s for s in ids if s != cfg.sysid]
        self.brain = VehicleBrain(brain_config(sc, cfg.sysid, cfg.solver), time.perf_counter)
        self.sim = VehicleSim(sc, cfg.sysid)  # the plant and sensors, with simulate's random streams
        radio = RadioModel(ids, sc.seed, sc.link.loss, sc.link.latency_s)
        run_id = cfg.bus.run_id
        mav_key = run_key(cfg.key, run_id, PURPOSE_MAVLINK) if cfg.key is not None else None
        self.sim_key = run_key(cfg.key, run_id, PURPOSE_SIM) if cfg.key is not None else None
        self.encoder = Encoder(cfg.sysid, 1, mav_key, link_id=cfg.sysid % 256)
        self.stop = threading.Event()
        self.gate = TickGate(cfg.sysid, ids, sc.n_steps, sc.ts_s, self.lockstep, now, self.stop)
        self.link = V2VLink(
            cfg.sysid,
            frozenset(self.peers),
            lambda: self.open_bus(self.sysid, ("v2v",), ("v2v",)),
            Decoder(mav_key, own_sysid=cfg.sysid, only=PEER_IDS),  # the frames it reads
            radio,
            self.tick_ms,
            newest_only=self.lossy_radio,
        )
        self.faults = LinkFaults(cfg.sysid, sc.faults, radio, self.tick_ms)
        self.tlm_frames = b""  # the last tick's telemetry
        self.coasted = 0  # real time: ticks skipped, coasted (coast)
        self.orders_taken = 0  # the leader: the id of the latest ground order taken (each is taken once)
        self.bad_orders = 0  # the leader: ground orders refused (past this flight's bounds)
        self.bus: Bus | None = None

    # --- the sim plane: the gate's ------------------------------------------------------------
    def on_tick(self, data: bytes) -> None:
        """The ``sim/tick`` handler (:meth:`TickGate.on_tick`)."""
        self.gate.on_tick(data)

    def next_tick(self, k: int, wait_s: float) -> TickInputs | None:
        """Tick ``k``'s inputs once here (:meth:`TickGate.next_tick`)."""
        return self.gate.next_tick(k, wait_s)

    def forget_before(self, k: int) -> None:
        self.gate.forget_before(k)

    @property
    def inbox(self) -> Inbox:
        return self.gate.inbox

    @property
    def bad_ticks(self) -> int:
        """Sim messages refused: ticks the gate could not use, link commands that changed nothing."""
        return self.gate.bad_ticks + self.faults.refused

    # --- the v2v plane: the link's ------------------------------------------------------------
    @property
    def v2v(self) -> Bus | None:
        """The v2v transport, None while closed (a hard outage, or one that would not open)."""
        return self.link.bus

    def close_v2v(self) -> None:
        self.link.close()

    def refusals(self) -> dict[str, int]:
        """Every refusal of this vehicle's receivers so far, by ``"plane: reason"``: its v2v plane's
        (``v2v: unsigned``, ...), the sim messages it refused (``sim: bad tick``), and what its main bus
        dropped before a message was read (``udp sim: unknown source``, ...)."""
        out = self.link.refusals()
        if self.bad_ticks:
            out["sim: bad tick"] = self.bad_ticks
        if self.bad_orders:
            out["sim: bad order"] = self.bad_orders
        for key, n in (bus_refusals(self.bus) if self.bus is not None else {}).items():
            out[key] = out.get(key, 0) + n
        return out

    # --- one tick ---------------------------------------------------------------------------
    def step(self, tick: Tick, truth: dict[int, list[float]], published: dict[int, bool]) -> TickDone:
        """Fly tick ``k``: ``truth`` holds the live peers' true states at ``t_k`` (what the radar sees).

        First (lockstep) the peers' reports of tick ``k - 1`` are awaited and admitted to the radio model, then
        the link faults due are applied and a v2v transport that would not open is tried again."""
        k = tick.k
        self.link.admit_previous(k, published, self.cfg.lockstep_wait_s, self.now, lambda: self.gate.stopped)
        self.faults.apply(k * self.tick_ms, tick.faults, self.link)
        self.link.retry(k)
        self.take_orders(k, tick.orders)
        done, self.tlm_frames = fly_tick(tick, truth, self.brain, self.sim, self.encoder, self.link)
        return self.counted(done)

    def coast(self, k0: int, k1: int) -> None:
        """Ticks ``k0 .. k1 - 1``, skipped (real time, late): each coasted and its tick-done sent; the last one
        speaks on v2v and telemetry for the run (:func:`~vehicles.step.coast_tick`)."""
        assert self.bus is not None
        beats = beat_ticks(self.ts)
        for j in range(k0, k1):
            self.take_orders(j)  # a coasted tick's orders hold for the next one flown
            self.coasted += 1
            last = j == k1 - 1
            beat = last and any(i % beats == 0 for i in range(k0, k1))
            done, frames = coast_tick(j, self.brain, self.sim, self.encoder, self.link, speak=last, beat=beat)
            self.bus.publish("sim/done", self.counted(done).encode())
            if frames:
                self.bus.publish("tlm", frames)

    def take_orders(self, k: int, relayed: Sequence[TickOrder] = ()) -> None:
        """Take the scenario's commands of tick ``k`` addressed to this vehicle (as ``simulate`` does, before its
        step), then the orders the tick relays to it (a ground station's) that it has not taken yet, in the
        order given. One this flight cannot fly (its bounds: :func:`~sitl_formation.guidance.orders.order_problem`,
        or an order this vehicle does not take) is refused and counted (``sim: bad order``)."""
        sc = self.cfg.scenario
        for command in commands_due(sc.commands, k, self.ts):
            if command.to(sc.leader.sysid) == self.sysid:
                self.brain.order(command.order)
        for o in sorted(relayed, key=lambda o: o.id):
            if o.sysid != self.sysid or o.id <= self.orders_taken:
                continue
            self.orders_taken = o.id
            c = sc.control
            if order_problem(o.order, c.v_bounds_mps[0], c.u_max_mps2[1], POS_MAX_M) is not None:
                self.bad_orders += 1
                continue
            try:
                self.brain.order(o.order)
            except ValueError:  # a leader's order to a wingman, a slot to the leader
                self.bad_orders += 1

    def counted(self, done: TickDone) -> TickDone:
        """``done`` with this process's counters so far."""
        return replace(
            done,
            rejected=self.link.rejected(),
            v2v=self.link.counts,
            lockstep_timeouts=self.link.lockstep_timeouts,
            bad_ticks=self.bad_ticks + (self.bus.refused_total if isinstance(self.bus, SealedBus) else 0),
            self_paced=self.gate.self_paced,
            coasted_ticks=self.coasted,
            refused=tuple(sorted(self.refusals().items()))[:MAX_REFUSAL_KEYS],
            v2v_fault=self.link.fault,
        )

    # --- into the flight ------------------------------------------------------------------------
    def before_the_flight(self, ready: bytes, last_ready: float, last_beat: float) -> tuple[float, float]:
        """Until the first tick: beat on v2v, and tell the ground we are ready once every peer's beat reached
        us (:meth:`Handshake.before_the_flight`)."""
        return Handshake(self.sysid, self.link, self.encoder, ready).before_the_flight(
            self.bus, self.now(), last_ready, last_beat
        )

    def rejoin(self, timeout_s: float = REJOIN_TIMEOUT_S) -> int | None:
        """Join a real-time flight under way: the first tick to fly, or None when no answer came.

        Ask the ground (``sim/ready`` with ``rejoin``) for the last tick this vehicle finished and its true
        state after it; the ticks it was down go to the ground as tick-done messages
        (:func:`~vehicles.handshake.rejoin_stretch`), and the plant starts where they end. The brain starts
        afresh (its EKF from the next two measurements).
        """
        bus = self.bus
        assert bus is not None
        ask = RejoinRequest(self.sysid, os.getpid()).encode()
        got = self.gate.await_rejoin(lambda: bus.publish("sim/ready", ask), timeout_s)
        if got is None:
            return None
        k_last, x, k_now = got
        emit(ready_line("vehicle", self.sysid))
        mode: Mode | None = "lost" if self.brain.config.role == "wingman" else None
        stretch, x_now = rejoin_stretch(self.sysid, k_last, np.asarray(x, dtype=float), k_now, self.ts, mode)
        for done in stretch:
            bus.publish("sim/done", self.counted(done).encode())
        self.sim.x = x_now
        self.gate.t0 = self.now() - k_now * self.ts
        return k_now

    def connect(self) -> None:
        """Open the sim and telemetry planes (ticks go to the gate) and the v2v plane."""
        bus = self.open_bus(self.sysid, ("sim/tick", "sim/done", "sim/ready", "tlm", "cmd"), ())
        self.bus = SealedBus(bus, self.sim_key, self.sysid) if self.sim_key is not None else bus
        self.bus.subscribe("sim/tick", self.gate.on_tick)
        self.link.open()

    def ready(self) -> Ready:
        """What this vehicle tells the ground once its mesh is up: who it is, which scenario on which clock."""
        clock = "lockstep" if self.lockstep else "realtime"
        return Ready(self.sysid, os.getpid(), scenario_digest(self.cfg.scenario), clock)

    def run(self) -> int:
        from sitl_formation.brain.warmup import warmup

        warmup(solvers=(self.brain.config.problem.solver,), helpers=False)  # the kernels this vehicle flies
        self.connect()
        assert self.bus is not None
        handshake = Handshake(self.sysid, self.link, self.encoder, self.ready().encode())
        last_ready = last_beat = 0.0
        started = False
        k = 0
        try:
            if self.cfg.rejoin:
                first = self.rejoin()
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
                got = self.gate.next_tick(k, 0.05 if not started else 0.2)
                if got is None:
                    if self.gate.inbox.stop:
                        break
                    if not started:
                        last_ready, last_beat = handshake.before_the_flight(self.bus, self.now(), last_ready, last_beat)
                    continue
                tick, truth, published = got
                tick = self.gate.begin(tick)
                if started and tick.k > k:  # real time, late: the ticks skipped are coasted (step.coast_tick)
                    self.coast(k, tick.k)
                started = True
                k = tick.k
                if self.sysid in tick.live:  # else: not (or no longer) part of this flight
                    done = self.step(tick, truth, published)
                    self.bus.publish("sim/done", done.encode())
                    self.bus.publish("tlm", self.tlm_frames)
                k += 1
            if not started and self.gate.inbox.stop:
                print(
                    f"vehicle {self.sysid}: the ground ended the flight before it started (its log says why: "
                    "vehicles not ready, a ready refused)",
                    file=sys.stderr,
                    flush=True,
                )
                return 3
            self.gate.wait_for_stop(float("inf") if self.lockstep else END_WAIT_S)
        finally:
            self.link.close()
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
