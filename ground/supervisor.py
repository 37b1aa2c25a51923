"""The ground's supervisor: what the ground knows of every vehicle, from what it receives.

Pure state: no I/O, no clock of its own (sim times in integer ms and wall times in
seconds are passed in; the wall time may be any monotonic clock, it is only
differenced). Every public method takes an internal lock, so the ground's
transport threads and its tick loop may call it concurrently.

Inputs
------
* :meth:`Supervisor.on_telemetry`: the ground's telemetry decoder output.
  ``ReportDecoded`` gives a vehicle's own estimate ``[V, psi, x, y]`` and its sim
  clock (the report's ``time_ms``); ``HeartbeatDecoded`` is a beat, dated by the
  sim time of that vehicle's latest report (HEARTBEAT carries no sim time; with
  no report yet, the ground's sim time of the last :meth:`advance`) and carrying
  its mode toward its leader (``custom_mode``, :data:`~sitl_formation.analysis.flightlog.MODE_CODES`);
  ``StatusDecoded`` ``"S: leader P -> MODE"`` sets its mode toward peer ``P``.
  Frames from sysids not in the scenario are only counted (``unknown_senders``).
* :meth:`Supervisor.on_done`: a vehicle's tick-done message (sim plane): true
  state, solver time and effort, what its own decoder refused, v2v counts.
* :meth:`Supervisor.on_rejected`: the ground decoder's cumulative rejection
  counts ``{(reason, sysid): n}``; they replace the previous ones (a second
  vehicle on a sysid shows there too, as ``duplicate_sysid``: see
  :mod:`sitl_formation.messages.codec`).
* :meth:`Supervisor.on_ready`: a vehicle's ``sim/ready`` message, ``(sysid, pid)``.
  Two processes claiming one sysid (a vehicle started twice with the same ``--id``)
  give, the first time, the event
  ``{"event": "duplicate_sysid", "t_s": ground sim time, "sysid": int, "pids": [first pid, second pid]}``.
  A new pid for a vehicle that is lost (see below) is a restart, not a second
  claim: it replaces the old one. Pids are per host, so two machines may happen
  to claim a sysid with the same pid; such a duplicate shows only in the
  decoders' ``duplicate_sysid`` counts.
* :meth:`Supervisor.on_link`: a link fault, applied when the ground's sim time
  reaches ``t_ms`` (by the semantics of :class:`~sitl_formation.transport.radio.RadioModel`).
  The scenario's own faults are queued by the constructor: feed only runtime ones.
  A ``hard`` kill closes the v2v session of ``src`` (every vehicle if None): all
  its links, both ways, are "closed" until a hard restore of it; the radio state
  underneath (killed / degraded) is kept.

Vehicle loss: a vehicle is lost when it is silent: nothing from it (a telemetry frame, a tick-done) has
reached the ground for more than ``lost_after_s`` of the ground's sim time (never heard: more than
``lost_after_s`` since supervision began: sim time 0, or when the ground attached to a flight under way),
and back when something of it reaches the ground again. A message is dated when it arrives by the ground's
sim time then (that of its latest :meth:`Supervisor.advance`), or by the sim time it carries if that is
later (a ground whose own loop is late, its clock about to jump ahead, does not take the vehicles it hears
for silent): so a vehicle whose messages come seconds late (a real-time fleet over its machine's capacity,
its vehicles coasting and the ground's queues behind) is late, not lost. :meth:`Supervisor.advance` returns these events::

    {"event": "vehicle_lost", "t_s": ground sim time of detection, "sysid": int,
     "last_heartbeat_s": sim time of its latest beat | None, "source": "heartbeat"}
    {"event": "vehicle_back", "t_s": sim time of what brought it back, "sysid": int,
     "lost_s": how long it was lost (sim s)}

Snapshot (:meth:`Supervisor.snapshot`, the JSON of ``sitl-formation monitor --once --json``)
-------------------------------------------------------------------------------------------
Every key is always present (a value not known yet is ``null``) unless marked
*optional*. Dict keys that are sysids are strings (JSON). Measured floats are
rounded to 3 decimals (mm, mm/s, 1e-3 deg, microseconds of solver time, ms of wall
time) and a vehicle lists only the links that differ from ``link_default``, so that
``sim/status`` over UDP fits one datagram (65,507 bytes): about 560 bytes a vehicle
(56 KB for 100, with ``json.dumps``' default separators), plus 25-60 bytes per listed
link (a hard kill of one vehicle of 100 lists 198: 5 KB)::

    t_s                 float  the ground's sim time
    real_time_factor    float  sim time over wall time, as given by the ground
    duration_s          float  the scenario's duration
    ended               bool   the flight is over (the ground's last snapshots say true)
    overruns            int    optional: the clock's late ticks so far (only if given)
    refused             dict   optional (the ground adds it): every refusal of every receiver, "ground"
                               by "plane: reason" (the sim plane's "sim: unsealed", "sim: duplicate", ...),
                               "vehicle N" as a total
    vehicles            list, one per scenario vehicle in scenario order (each row a
                        :class:`~sitl_formation.messages.sim.VehicleStatus`, its one field list):
      sysid             int
      role              "leader" | "wingman"
      follows           int | null   the sysid of the vehicle it follows (null for the leader)
      alive             bool   not lost (see above)
      lost_since_s      float | null   sim time it was declared lost (null when alive)
      mode              str | null     how it follows its leader: "comm" | "radar" | "lost" (latest
                                       of HEARTBEAT and STATUSTEXT toward its leader; null: leader / unknown)
      modes             {peer: str}    mode toward each peer named by its STATUSTEXT (and its leader
                                       from HEARTBEAT)
      position_m        [x, y] | null  its own estimate (telemetry), north / east m from home
      true_position_m   [x, y] | null  true position at t_k of its latest done tick (sim plane)
      speed_mps         float | null   estimated speed (telemetry)
      heading_deg       float | null   estimated heading, [0, 360) clockwise from north (telemetry)
      formation_error_m float | null   wingmen: distance of its true position to its slot around the
                                       leader's true state of the same tick (null for the leader)
      formation_error_t_s float | null sim time of that tick
      k                 int | null     its latest done tick
      solve_time_ms     float | null   the solver's time of that tick
      solve_time_ms_median float | null median over its last 50 done ticks
      iterations        int | null     solver iterations of that tick
      last_heard_s_ago  float | null   ground sim time minus the sim time of the last frame heard from
                                       it (null: never heard)
      last_heard_wall_s_ago float | null  the same in wall seconds
      rejected          {reason: int}  frames claiming its sysid that the ground's decoder refused
      refused_v2v       int            frames its own decoder refused (its latest done message)
      v2v               {"sent", "delivered", "dropped": int}  its v2v counts (latest done message)
      links             {peer: {"state": "up" | "killed" | "degraded" | "closed",
                                "loss": float, "latency_s": float}}  its incoming links peer -> it
                                       that differ from link_default, each with its "state" and those
                                       of "loss" and "latency_s" that differ from link_default's: the
                                       link is link_default updated with it. A peer of the scenario
                                       that is not listed has link_default (so a full mesh of links
                                       that are all up, or all killed, lists none)
      overruns          int            optional: only if the ground gives per-vehicle counts
    links_summary       {"up", "degraded", "killed", "closed", "total": int}  over every directed link
    link_default        {"state", "loss", "latency_s"}  the state most directed links are in (of equal
                                       counts, the first in sysid order); the scenario's base link
                                       state when there is no link (a single vehicle)

:meth:`Supervisor.summary` (merged into ``summary.json``)::

    lost_vehicles       [{"sysid", "lost_at_s", "back_at_s": float | null}]  every loss, in order
    rejected_by_sender  {sender: {reason: int}}  the ground decoder's refusals; sender "unknown"
                                                 for bytes that did not even name one
    refused_by_vehicle  {sysid: int}             what each vehicle's own decoder refused
    unknown_senders     {sysid: int}             valid frames from sysids not in the scenario
    duplicate_sysids    {sysid: [pid, ...]}      sysids claimed by more than one live process (on_ready),
                                                 their pids in the order seen (at most MAX_PIDS)

It imports the scenario, the radio model, the slot geometry and the decoded message types; never a transport, a process or the command line (the ground feeds it).
"""

from __future__ import annotations

import math
import re
import statistics
import threading
from collections import deque
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from sitl_formation.config.scenario import Scenario, VehicleSpec
from sitl_formation.guidance.path import slot_position
from sitl_formation.messages.codec import Decoded, HeartbeatDecoded, ReportDecoded, StatusDecoded
from sitl_formation.messages.sim import TickDone, V2VCounts, VehicleStatus
from sitl_formation.names import MODES, MODES_BY_CODE, Mode
from sitl_formation.state import IPSI, IV, IX, IY
from sitl_formation.transport.radio import RadioModel

LINK_ACTIONS = ("kill", "restore", "degrade")
SOLVE_TIME_WINDOW = 50
"""Done ticks in the running median of the solver time."""
TRUTH_WINDOW = 100
"""Ticks of true states kept per vehicle, to pair a wingman's tick with its leader's."""
MAX_PIDS = 8
"""Pids remembered per sysid (unsealed in a run without a key: a flood of made-up pids must not grow without end)."""

_STATUS_MODE = re.compile(r"^\s*(\d+): leader (\d+) -> (\w+)\s*$")


@dataclass
class _Vehicle:
    spec: VehicleSpec
    follows: int | None
    estimate: tuple[float, float, float, float] | None = None  # [V, psi, x, y], telemetry
    report_ms: int | None = None  # sim time of its latest report
    beat_ms: int | None = None  # sim clock of its latest HEARTBEAT
    heard_ms: int | None = None  # sim clock of the last frame heard
    arrived_ms: int | None = None  # when the last frame or tick-done of it arrived (see Supervisor's doc)
    heard_wall_s: float | None = None
    mode: Mode | None = None
    modes: dict[int, Mode] = field(default_factory=dict)
    lost_at_ms: int | None = None
    truth: dict[int, tuple[float, float, float, float]] = field(default_factory=dict)  # k -> true x at t_k
    k: int | None = None
    solve_time_s: float | None = None
    solve_times_s: deque[float] = field(default_factory=lambda: deque(maxlen=SOLVE_TIME_WINDOW))
    iterations: int | None = None
    refused_v2v: int = 0
    v2v: V2VCounts = field(default_factory=V2VCounts)
    pids: list[int] = field(default_factory=list)  # the live processes that said ready as this sysid


@dataclass(frozen=True)
class _LinkChange:
    t_ms: int
    action: str
    src: int | None
    dst: int | None
    loss: float
    latency_s: float
    hard: bool


class Supervisor:
    """Tracks every vehicle of ``scenario`` from telemetry, done messages and link faults (see the module doc)."""

    def __init__(self, scenario: Scenario, lost_after_s: float = 3.0) -> None:
        if not lost_after_s > 0.0:
            raise ValueError(f"lost_after_s must be > 0, got {lost_after_s}")
        self.scenario = scenario
        self.lost_after_ms = int(round(lost_after_s * 1000.0))
        self.tick_ms = int(round(scenario.ts_s * 1000.0))
        self.leader_sysid = scenario.leader.sysid
        self._v: dict[int, _Vehicle] = {}
        for spec in scenario.vehicles:
            follows = (
                None if spec.role == "leader" else (spec.follows if spec.follows is not None else self.leader_sysid)
            )
            self._v[spec.sysid] = _Vehicle(spec, follows)
        ids = list(self._v)
        self._radio = RadioModel(ids, scenario.seed, scenario.link.loss, scenario.link.latency_s)
        self._closed: set[int] = set()  # vehicles whose v2v session is closed (hard kill)
        self._pending_links: list[_LinkChange] = [
            _LinkChange(int(round(f.at_s * 1000.0)), f.action, f.from_sysid, f.to_sysid, f.loss, f.latency_s, False)
            for f in sorted(scenario.faults, key=lambda f: f.at_s)
        ]
        self._t_ms = 0
        self.since_ms = 0  # when supervision began (a ground that attached to a flight under way: then)
        self._events: list[dict[str, Any]] = []
        self._losses: list[dict[str, Any]] = []  # {"sysid", "lost_at_s", "back_at_s"}
        self._ground_rejected: dict[tuple[str, int | None], int] = {}
        self._unknown: dict[int, int] = {}
        self._duplicates: dict[int, list[int]] = {}  # sysid -> every pid that claimed it alongside another
        self._lock = threading.Lock()

    # --- inputs ---------------------------------------------------------------------------------
    def on_telemetry(self, items: Sequence[Decoded], wall_s: float) -> None:
        """Take the values the ground's telemetry decoder returned, received at wall time ``wall_s``."""
        with self._lock:
            for item in items:
                if isinstance(item, ReportDecoded):
                    sysid = item.report.sysid
                elif isinstance(item, (HeartbeatDecoded, StatusDecoded)):
                    sysid = item.sysid
                else:
                    continue  # truth or other frames: no sim clock to date them
                v = self._v.get(sysid)
                if v is None:
                    self._unknown[sysid] = self._unknown.get(sysid, 0) + 1
                    continue
                if isinstance(item, ReportDecoded):
                    r = item.report
                    if v.report_ms is None or r.time_ms >= v.report_ms:
                        v.report_ms = r.time_ms
                        x = r.x
                        v.estimate = (float(x[IV]), float(x[IPSI]), float(x[IX]), float(x[IY]))
                elif isinstance(item, HeartbeatDecoded):
                    v.beat_ms = v.report_ms if v.report_ms is not None else self._t_ms
                    mode = MODES_BY_CODE.get(item.mode_code)
                    v.mode = mode
                    if mode is not None and v.follows is not None:
                        v.modes[v.follows] = mode
                else:
                    self._status(v, item)
                v.heard_ms = v.report_ms if v.report_ms is not None else self._t_ms
                v.heard_wall_s = wall_s
                v.arrived_ms = max(self._t_ms, v.heard_ms, v.arrived_ms or 0)

    def _status(self, v: _Vehicle, item: StatusDecoded) -> None:
        m = _STATUS_MODE.match(item.text.rstrip("\x00"))
        if m is None or int(m.group(1)) != item.sysid:
            return  # some other text, or one naming another vehicle than its sender
        peer, text = int(m.group(2)), m.group(3)
        if text not in MODES:
            return
        mode = cast(Mode, text)
        v.modes[peer] = mode
        if peer == v.follows:
            v.mode = mode

    def on_done(self, msg: TickDone) -> None:
        """Take one vehicle's tick-done message (``vehicles/process.py``); unknown sysids are ignored."""
        sysid, k = msg.sysid, msg.k
        with self._lock:
            v = self._v.get(sysid)
            if v is None:
                return
            v.truth[k] = msg.x
            v.arrived_ms = max(self._t_ms, k * self.tick_ms, v.arrived_ms or 0)
            while len(v.truth) > TRUTH_WINDOW:
                del v.truth[min(v.truth)]
            if v.k is not None and k < v.k:
                return  # a late one: its true state is kept for pairing, the rest is older than what we show
            v.k = k
            v.solve_time_s = msg.solve_time_s
            v.solve_times_s.append(v.solve_time_s)
            v.iterations = msg.iterations
            v.refused_v2v = msg.rejected
            v.v2v = msg.v2v

    def on_ready(self, sysid: int, pid: int, restart: bool = False) -> dict[str, Any] | None:
        """A ``sim/ready`` of process ``pid`` as vehicle ``sysid``: the ``duplicate_sysid`` event the first
        time a second live process claims ``sysid``, else None (see the module doc). ``restart``: the
        process says it replaces the old one (a vehicle that rejoins a real-time flight).

        Unknown sysids and pids that are not positive integers are ignored (None): the sim plane is
        not signed, and nothing it carries may raise here.
        """
        if isinstance(pid, bool) or not isinstance(pid, int) or pid <= 0:
            return None
        with self._lock:
            v = self._v.get(sysid) if isinstance(sysid, int) else None
            if v is None or pid in v.pids:
                return None
            if v.lost_at_ms is not None or restart:  # a restart: the old process is gone
                v.pids = [pid]
                return None
            if len(v.pids) < MAX_PIDS:
                v.pids.append(pid)
            if not v.pids[1:]:
                return None
            dup = self._duplicates.get(sysid)
            if dup is not None:
                if pid not in dup and len(dup) < MAX_PIDS:
                    dup.append(pid)
                return None
            self._duplicates[sysid] = list(v.pids)
            return {"event": "duplicate_sysid", "t_s": self._t_ms / 1000.0, "sysid": sysid, "pids": list(v.pids)}

    def on_rejected(self, counts: Mapping[tuple[str, int | None], int]) -> None:
        """Take the ground decoder's cumulative rejection counts ``{(reason, sysid): n}``."""
        with self._lock:
            self._ground_rejected = {(str(r), s): int(n) for (r, s), n in counts.items() if n}

    def on_link(
        self,
        t_ms: int,
        action: str,
        src: int | None,
        dst: int | None,
        loss: float = 0.0,
        latency_s: float = 0.0,
        hard: bool = False,
    ) -> None:
        """A link fault at sim time ``t_ms`` on the directed links ``src -> dst`` (None: every vehicle).

        ``hard``: ``kill`` / ``restore`` of the v2v session of ``src`` (``dst`` is not used).
        Raises ValueError for a bad action, loss or latency.
        """
        if action not in LINK_ACTIONS:
            raise ValueError(f"unknown link action {action!r} ({', '.join(LINK_ACTIONS)})")
        if hard and action == "degrade":
            raise ValueError("a hard fault is a kill or a restore")
        loss, latency_s = float(loss or 0.0), float(latency_s or 0.0)
        if action == "degrade":
            if not 0.0 <= loss <= 1.0:
                raise ValueError(f"loss must be in [0, 1], got {loss}")
            if not latency_s >= 0.0:
                raise ValueError(f"latency_s must be >= 0, got {latency_s}")
        with self._lock:
            self._pending_links.append(_LinkChange(int(t_ms), action, src, dst, loss, latency_s, bool(hard)))
            self._pending_links.sort(key=lambda c: c.t_ms)  # stable: same-time faults keep their order

    # --- time -------------------------------------------------------------------------------------
    def advance(self, t_ms: int, wall_s: float) -> list[dict[str, Any]]:
        """Bring the state to the ground's sim time ``t_ms``; the events since the last call."""
        with self._lock:
            self._update(int(t_ms))
            out, self._events = self._events, []
            return out

    def _update(self, t_ms: int) -> None:
        self._t_ms = max(self._t_ms, t_ms)
        t_ms = self._t_ms
        while self._pending_links and self._pending_links[0].t_ms <= t_ms:
            self._apply_link(self._pending_links.pop(0))
        for sysid, v in self._v.items():
            ref = v.arrived_ms if v.arrived_ms is not None else self.since_ms
            fresh = t_ms - ref <= self.lost_after_ms
            if v.lost_at_ms is None and not fresh:
                v.lost_at_ms = t_ms
                self._losses.append({"sysid": sysid, "lost_at_s": t_ms / 1000.0, "back_at_s": None})
                self._events.append(
                    {
                        "event": "vehicle_lost",
                        "t_s": t_ms / 1000.0,
                        "sysid": sysid,
                        "last_heartbeat_s": None if v.beat_ms is None else v.beat_ms / 1000.0,
                        "source": "heartbeat",
                    }
                )
            elif v.lost_at_ms is not None and fresh and v.arrived_ms is not None:
                back_ms = max(ref, v.lost_at_ms)
                for loss in reversed(self._losses):
                    if loss["sysid"] == sysid and loss["back_at_s"] is None:
                        loss["back_at_s"] = back_ms / 1000.0
                        break
                self._events.append(
                    {
                        "event": "vehicle_back",
                        "t_s": back_ms / 1000.0,
                        "sysid": sysid,
                        "lost_s": (back_ms - v.lost_at_ms) / 1000.0,
                    }
                )
                v.lost_at_ms = None

    def _apply_link(self, c: _LinkChange) -> None:
        if c.hard:
            targets = set(self._v) if c.src is None else {c.src}
            if c.action == "kill":
                self._closed |= targets
            else:
                self._closed -= targets
        else:
            self._radio.apply(c.action, c.src, c.dst, c.loss, c.latency_s)

    def _link(self, src: int, dst: int) -> dict[str, Any]:
        s = self._radio.state(src, dst)
        if src in self._closed or dst in self._closed:
            state = "closed"
        elif not s.up:
            state = "killed"
        elif s.loss > 0.0 or s.latency_s > 0.0:
            state = "degraded"
        else:
            state = "up"
        return {"state": state, "loss": float(s.loss), "latency_s": float(s.latency_s)}

    # --- outputs ----------------------------------------------------------------------------------
    def estimate_of(self, sysid: int) -> tuple[float, float, float, float] | None:
        """Vehicle ``sysid``'s latest own estimate ``(V, psi, x, y)`` from its telemetry, or None (none yet, or
        not a vehicle of the flight)."""
        with self._lock:
            v = self._v.get(sysid)
            return None if v is None else v.estimate

    def snapshot(
        self,
        t_ms: int,
        rtf: float,
        wall_s: float,
        *,
        ended: bool = False,
        overruns: int | None = None,
        vehicle_overruns: Mapping[int, int] | None = None,
    ) -> dict[str, Any]:
        """The state at the ground's sim time ``t_ms`` as JSON-able values (keys: the module doc).

        Events this raises (a loss noticed here first) are returned by the next :meth:`advance`.
        """
        with self._lock:
            self._update(int(t_ms))
            now = self._t_ms
            links = {(src, dst): self._link(src, dst) for src, dst in self._radio.links()}
            summary = {"up": 0, "degraded": 0, "killed": 0, "closed": 0, "total": 0}
            counts: dict[tuple[str, float, float], int] = {}
            for link in links.values():
                summary[link["state"]] += 1
                summary["total"] += 1
                key = (link["state"], link["loss"], link["latency_s"])
                counts[key] = counts.get(key, 0) + 1
            if counts:
                state, loss, latency_s = max(counts, key=counts.__getitem__)  # the first of equal counts
                default = {"state": state, "loss": loss, "latency_s": latency_s}
            else:
                base = self.scenario.link
                degraded = base.loss > 0.0 or base.latency_s > 0.0
                default = {
                    "state": "degraded" if degraded else "up",
                    "loss": float(base.loss),
                    "latency_s": float(base.latency_s),
                }
            vehicles = [self._vehicle_row(v, now, wall_s, vehicle_overruns, links, default) for v in self._v.values()]
            snap: dict[str, Any] = {
                "t_s": now / 1000.0,
                "real_time_factor": _num(rtf),
                "duration_s": float(self.scenario.duration_s),
                "ended": bool(ended),
            }
            if overruns is not None:
                snap["overruns"] = int(overruns)
            snap["vehicles"] = vehicles
            snap["links_summary"] = summary
            snap["link_default"] = default
            return snap

    def _vehicle_row(
        self,
        v: _Vehicle,
        now: int,
        wall_s: float,
        vehicle_overruns: Mapping[int, int] | None,
        links: Mapping[tuple[int, int], dict[str, Any]],
        default: Mapping[str, Any],
    ) -> dict[str, Any]:
        sysid = v.spec.sysid
        est = v.estimate
        true_x = v.truth.get(v.k) if v.k is not None else None
        err, err_k = self._formation_error(v)
        rejected: dict[str, int] = {}
        for (reason, s), n in sorted(self._ground_rejected.items(), key=lambda kv: kv[0][0]):
            if s == sysid:
                rejected[reason] = rejected.get(reason, 0) + n
        row = VehicleStatus(
            sysid=sysid,
            role=v.spec.role,
            follows=v.follows,
            alive=v.lost_at_ms is None,
            lost_since_s=None if v.lost_at_ms is None else v.lost_at_ms / 1000.0,
            mode=v.mode,
            modes={str(p): m for p, m in sorted(v.modes.items())},
            position_m=None if est is None else (_r3(est[2]), _r3(est[3])),
            true_position_m=None if true_x is None else (_r3(true_x[2]), _r3(true_x[3])),
            speed_mps=None if est is None else _r3(est[0]),
            heading_deg=None if est is None else _r3(math.degrees(est[1]) % 360.0) % 360.0,
            formation_error_m=None if err is None else _r3(err),
            formation_error_t_s=None if err_k is None else err_k * self.tick_ms / 1000.0,
            k=v.k,
            solve_time_ms=None if v.solve_time_s is None else _r3(v.solve_time_s * 1000.0),
            solve_time_ms_median=_r3(statistics.median(v.solve_times_s) * 1000.0) if v.solve_times_s else None,
            iterations=v.iterations,
            last_heard_s_ago=None if v.heard_ms is None else max(0, now - v.heard_ms) / 1000.0,
            last_heard_wall_s_ago=None if v.heard_wall_s is None else _r3(max(0.0, wall_s - v.heard_wall_s)),
            rejected=rejected,
            refused_v2v=v.refused_v2v,
            v2v=v.v2v,
            links={
                str(p): _diff(link, default) for p in self._v if p != sysid and (link := links[(p, sysid)]) != default
            },
            overruns=int(vehicle_overruns[sysid])
            if vehicle_overruns is not None and sysid in vehicle_overruns
            else None,
        )
        return row.to_json()

    def _formation_error(self, v: _Vehicle) -> tuple[float | None, int | None]:
        """Distance (m) of a wingman's true position to its slot, at the latest tick known for both."""
        if v.follows is None or v.spec.slot_m is None:
            return None, None
        lead = self._v.get(self.leader_sysid)  # the slot is in the leader's frame, whoever it follows
        if lead is None:
            return None, None
        common = v.truth.keys() & lead.truth.keys()
        if not common:
            return None, None
        k = max(common)
        slot = slot_position(np.array(lead.truth[k]), v.spec.slot_m)
        x = v.truth[k]
        return float(math.hypot(x[IX] - slot[0], x[IY] - slot[1])), k

    def summary(self) -> dict[str, Any]:
        """Losses and refused frames for ``summary.json`` (keys: the module doc)."""
        with self._lock:
            by_sender: dict[str, dict[str, int]] = {}
            for (reason, s), n in sorted(
                self._ground_rejected.items(), key=lambda kv: (kv[0][1] is None, kv[0][1] or 0, kv[0][0])
            ):
                d = by_sender.setdefault("unknown" if s is None else str(s), {})
                d[reason] = d.get(reason, 0) + n
            return {
                "lost_vehicles": [dict(loss) for loss in self._losses],
                "rejected_by_sender": by_sender,
                "refused_by_vehicle": {str(s): v.refused_v2v for s, v in self._v.items()},
                "unknown_senders": {str(s): n for s, n in sorted(self._unknown.items())},
                "duplicate_sysids": {str(s): list(pids) for s, pids in sorted(self._duplicates.items())},
            }


def _diff(link: Mapping[str, Any], default: Mapping[str, Any]) -> dict[str, Any]:
    """``link``'s state, and its loss and latency where they differ from ``default`` ."""
    return {"state": link["state"], **{k: link[k] for k in ("loss", "latency_s") if link[k] != default[k]}}


def _r3(x: float) -> float:
    """``x`` rounded to 3 decimals (a measured value: its JSON stays short)."""
    return round(float(x), 3)


def _num(x: float) -> float | None:
    """A float JSON can carry (NaN and inf become null)."""
    x = float(x)
    return x if math.isfinite(x) else None
