"""The vehicle's v2v exchange: its own transport, what the peers sent, and this vehicle's side of the radio.

:class:`V2VLink` owns the v2v bus (on its own, so that a hard outage can close it and a restore open it
again; a transport that will not open is retried every :data:`V2V_RETRY_TICKS` ticks and never ends the
flight), decodes what came on it (the peers' reports wait for the tick that admits them, their HEARTBEATs
say the mesh is up), and puts the reports through the links ``peer -> self`` of the radio model
(:class:`~sitl_formation.transport.radio.RadioQueue`, the queue ``simulate`` uses too), in the order they
were sent. In lockstep :meth:`V2VLink.admit_previous` first waits (bounded) for the bundles of tick
``k - 1`` of every peer that sent one, so a lockstep flight is ``simulate``'s flight. It counts what it
sent, delivered and dropped (:class:`~sitl_formation.messages.sim.V2VCounts`) and what its receivers refused.

It imports the codec, the sim messages' counts, the transport interface and the radio model; never the
tick gate or any other part of the vehicle, the brain, the plant, the ground or the command line.
"""

from __future__ import annotations

import sys
from collections.abc import Callable, Mapping
from dataclasses import replace

from sitl_formation.messages.codec import Decoded, Decoder, FormationDecoded, HeartbeatDecoded, ReportDecoded
from sitl_formation.messages.sim import V2VCounts
from sitl_formation.messages.types import Formation, PeerReport
from sitl_formation.transport.bus import Bus, Inlet
from sitl_formation.transport.radio import RadioModel, RadioQueue
from sitl_formation.transport.udp_bus import bus_refusals

V2V_RETRY_TICKS = 10
"""Ticks between two tries to reopen a v2v transport that would not open (a port taken, say)."""

V2VOpener = Callable[[], Bus]
"""Opens this vehicle's v2v bus (the plane ``v2v``, with an inlet on it)."""


def newest_of_each(batch: list[bytes]) -> tuple[list[bytes], int]:
    """The last datagram of each sender in ``batch`` (arrival order kept), and how many were left out.

    A vehicle sends one datagram a tick (its report, the plan it flies, a HEARTBEAT at 1 Hz) and a newer
    report supersedes an older one, so a real-time vehicle that fell behind, with several ticks of every peer
    waiting, decodes only each peer's newest: the work of catching up stays that of one tick (decoding
    every waiting bundle made a late vehicle later; at 50 UAVs on 2 cores it was most of a vehicle's CPU).
    The sender is the sysid byte of the datagram's first MAVLink 2 frame, read before the frame is checked:
    a datagram that is not one (a MAVLink 1 frame, garbage) is kept, for the decoder to refuse and count,
    and a forged datagram naming a peer can at worst hide that peer's report of this tick (it is refused
    when decoded, as it would be anyway)."""
    last: dict[int, int] = {}
    for i, data in enumerate(batch):
        if len(data) > 5 and data[0] == 0xFD:
            last[data[5]] = i
    keep = [data for i, data in enumerate(batch) if len(data) <= 5 or data[0] != 0xFD or last[data[5]] == i]
    return keep, len(batch) - len(keep)


def formations_of(items: list[Decoded]) -> dict[tuple[int, int], Formation]:
    """The formations that ride with the reports among ``items``, by (sender, sim time): each sender's newest
    version, its slots joined from every "form" frame of that version (a large formation takes several)."""
    out: dict[tuple[int, int], Formation] = {}
    for d in items:
        if isinstance(d, FormationDecoded):
            key = (d.sysid, d.time_ms)
            have = out.get(key)
            if have is None or d.version > have[0]:
                out[key] = (d.version, d.slots)
            elif d.version == have[0]:
                out[key] = (d.version, have[1] + d.slots)
    return out


class V2VLink:
    """Vehicle ``sysid``'s v2v plane toward its ``peers``: ``open_bus`` opens the transport, ``decoder``
    reads its frames (signed with the run's key, if any), ``radio`` is this vehicle's copy of the radio
    model (ticks of ``tick_ms``); ``newest_only``: each tick, decode only the newest datagram of each peer
    (a large real-time fleet, whose v2v is a lossy radio: ``vehicles.process.LOSSY_RADIO_FROM_VEHICLES``)."""

    def __init__(
        self,
        sysid: int,
        peers: frozenset[int],
        open_bus: V2VOpener,
        decoder: Decoder,
        radio: RadioModel,
        tick_ms: int,
        newest_only: bool = False,
    ) -> None:
        self.sysid = sysid
        self.newest_only = newest_only  # a large real-time fleet: decode each peer's newest datagram (take)
        self.peers = peers
        self.open_bus = open_bus
        self.decoder = decoder
        self.tick_ms = tick_ms
        self.bus: Bus | None = None
        self.inlet: Inlet | None = None  # the bus's inlet: what the peers sent, decoded by the main loop
        self.overflow = 0  # datagrams lost to a full inlet, of the buses closed so far
        self.closed_refusals: dict[str, int] = {}  # of the buses closed so far: "plane: reason" -> n
        # Decoded, the main loop's alone: reports kept until the tick that admits them to the radio model.
        self.pending: list[PeerReport] = []
        self.seen: set[tuple[int, int]] = set()  # (sysid, time_ms) of the reports here or admitted last tick
        self.in_flight: RadioQueue[PeerReport] = RadioQueue(radio, tick_ms)  # admitted, not yet due
        self.heard: set[int] = set()  # peers whose v2v HEARTBEAT reached us (the v2v mesh is up)
        self.sent = self.delivered = self.dropped = 0
        self.superseded = 0  # real time: datagrams not decoded, a later one of the same sender here (take)
        self.lockstep_timeouts = 0  # lockstep waits for a peer's bundle that ran out
        self.wanted = True  # False from a hard kill to its restore
        self.fault: str | None = None  # why the transport is not open though wanted (it retries)
        self.retry_k = 0  # the tick of the next try

    # --- the transport ------------------------------------------------------------------------
    def open(self) -> None:
        if self.bus is None:
            self.bus = self.open_bus()
            self.inlet = self.bus.inlet("v2v")

    def close(self) -> None:
        if self.inlet is not None:
            self.take()  # what came before the outage is still read
            self.overflow += self.inlet.dropped
            self.inlet = None
        if self.bus is not None:
            for key, n in bus_refusals(self.bus).items():
                self.closed_refusals[key] = self.closed_refusals.get(key, 0) + n
            self.bus.close()
            self.bus = None

    def kill(self) -> None:
        """A hard outage: the transport closed until a restore."""
        self.wanted = False
        self.fault = None
        self.close()

    def reopen(self, k: int) -> None:
        """Open the transport again (a hard restore, or a retry at tick ``k``); if it will not open (its port
        taken by another process meanwhile, say), say why once, fly on without it, and try again
        :data:`V2V_RETRY_TICKS` later: a fault of the transport never ends the flight."""
        self.wanted = True
        if self.bus is not None:
            return
        try:
            self.open()
        except (OSError, ValueError, RuntimeError) as e:  # EADDRINUSE, a Zenoh session that will not open
            fault = f"v2v transport will not open: {e}"[:200]
            if fault != self.fault:
                print(f"vehicle {self.sysid}: {fault}; retrying every {V2V_RETRY_TICKS} ticks", file=sys.stderr)
            self.fault = fault
            self.retry_k = k + V2V_RETRY_TICKS
            return
        if self.fault is not None:
            print(f"vehicle {self.sysid}: v2v transport open again at tick {k}", file=sys.stderr, flush=True)
        self.fault = None

    def retry(self, k: int) -> None:
        """At tick ``k``: try the transport again if it is wanted, not open, and its next try is due."""
        if self.wanted and self.bus is None and k >= self.retry_k:
            self.reopen(k)

    # --- what came --------------------------------------------------------------------------
    def take(self, timeout_s: float = 0.0, newest_only: bool = False) -> None:
        """Decode the datagrams here so far (waiting up to ``timeout_s`` if none): peers' reports go to
        ``pending``, their HEARTBEATs to ``heard``. ``newest_only`` (a large real-time fleet): of each sender's
        datagrams only the last one is decoded, the others counted as ``superseded`` (see :func:`newest_of_each`)."""
        if self.inlet is None:
            return
        peers = self.peers
        batch = self.inlet.take(timeout_s)
        if newest_only:
            batch, superseded = newest_of_each(batch)
            self.superseded += superseded
        for data in batch:
            items = self.decoder.feed(data)
            forms = formations_of(items)
            for d in items:
                if isinstance(d, ReportDecoded):
                    r = d.report
                    if r.sysid in peers:
                        form = forms.get((r.sysid, r.time_ms))
                        self.pending.append(r if form is None else replace(r, formation=form))
                        self.seen.add((r.sysid, r.time_ms))
                elif isinstance(d, HeartbeatDecoded) and d.sysid in peers:
                    self.heard.add(d.sysid)

    @property
    def mesh_up(self) -> bool:
        """Every peer's HEARTBEAT reached this vehicle."""
        return self.peers <= self.heard

    def admit_previous(
        self,
        k: int,
        published: Mapping[int, bool],
        wait_s: float,
        now: Callable[[], float],
        stopped: Callable[[], bool],
    ) -> None:
        """Wait (``wait_s`` > 0: lockstep) for the bundles of tick ``k - 1`` of the peers that ``published``
        then, and admit the reports sent before tick ``k`` to the radio model, in send order."""
        t_ms = k * self.tick_ms
        t_prev = t_ms - self.tick_ms
        self.take(newest_only=self.newest_only)
        if k > 0 and self.bus is not None and wait_s > 0:
            want = [p for p, sent in published.items() if sent]
            deadline = now() + wait_s
            while not all((p, t_prev) in self.seen for p in want) and not stopped():
                left = deadline - now()
                if left <= 0:  # the flight goes on, but it is no longer simulate's flight: say so
                    self.lockstep_timeouts += 1
                    break
                self.take(min(left, 0.1))
        # Only reports sent before this tick: a faster peer's report of tick k may already be here, and it
        # must meet the radio as it is after this tick's faults, i.e. at the next tick.
        held = sorted((r for r in self.pending if r.time_ms < t_ms), key=lambda r: (r.time_ms, r.sysid))
        self.pending = [r for r in self.pending if r.time_ms >= t_ms]
        self.seen = {s for s in self.seen if s[1] >= t_prev}
        for r in held:
            if not self.in_flight.send(r.sysid, self.sysid, r, r.time_ms):
                self.dropped += 1

    def deliver(self, t_ms: int) -> list[PeerReport]:
        """The reports the radio delivers by ``t_ms`` (a link now down drops what it held)."""
        due, dropped = self.in_flight.deliver(t_ms)
        self.delivered += len(due)
        self.dropped += dropped
        return [r for _, r in due]

    # --- what goes ----------------------------------------------------------------------------
    def publish(self, frames: bytes) -> bool:
        """Send a tick's frames to every peer; False (nothing sent) while the transport is not open."""
        if self.bus is None:
            return False
        self.bus.publish("v2v", frames)
        self.sent += len(self.peers)
        return True

    def beat(self, frame: bytes) -> None:
        """A HEARTBEAT before the flight, around the radio model (which only ever sees reports)."""
        if self.bus is not None:
            self.bus.publish("v2v", frame)

    # --- counters -----------------------------------------------------------------------------
    @property
    def counts(self) -> V2VCounts:
        return V2VCounts(self.sent, self.delivered, self.dropped, self.superseded)

    def rejected(self) -> int:
        """Frames the decoder refused, and datagrams lost to a full inlet."""
        in_inlet = self.inlet.dropped if self.inlet else 0
        return sum(self.decoder.rejected.values()) + self.overflow + in_inlet

    def refusals(self) -> dict[str, int]:
        """What this plane refused by ``"plane: reason"``: its decoder's (``v2v: unsigned``, ...), its full
        inlet's, and its buses' (those closed so far and the one open)."""
        out: dict[str, int] = {}
        for (reason, _), n in self.decoder.rejected.items():
            out[f"v2v: {reason}"] = out.get(f"v2v: {reason}", 0) + n
        overflow = self.overflow + (self.inlet.dropped if self.inlet else 0)
        if overflow:
            out["v2v: inlet full"] = overflow
        open_now = bus_refusals(self.bus).items() if self.bus is not None else ()
        for key, n in [*self.closed_refusals.items(), *open_now]:
            out[key] = out.get(key, 0) + n
        return out
