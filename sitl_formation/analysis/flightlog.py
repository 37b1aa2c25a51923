"""What a flight log holds beyond the vehicles' own telemetry: true states, and positions on the map.

The ground writes, for every vehicle and tick, one frame from the simulator
component (:data:`SIM_COMPID`) with the vehicle's sysid: a DEBUG_FLOAT_ARRAY
"truth" (:meth:`~sitl_formation.messages.codec.Encoder.truth`) whose float64
values are :data:`TRUTH_FIELDS`, in that order. With them and ``events.jsonl``
a flight's summary, Table I and figures can be rebuilt from the log alone.
For every report a vehicle sends it also logs a GLOBAL_POSITION_INT of it
(:func:`global_position_frame`, the one the GCS bridge sends ground stations),
as from the vehicle's autopilot (component 1) on a signing link of the
ground's own (:func:`position_encoder`), so that MAVLink tools (MAVExplorer's
map, mavlogdump) see every vehicle where it flew, about the scenario's home.

It imports the codec, the sim messages, the record and the scenario; never a transport, a process host or the command line.
"""

from __future__ import annotations

import math
from collections.abc import Collection, Mapping, Sequence
from typing import Any

import numpy as np

from sitl_formation.config.scenario import Home, Scenario
from sitl_formation.messages.codec import Encoder
from sitl_formation.messages.sim import TickDone
from sitl_formation.messages.types import ModeChange, PeerReport
from sitl_formation.names import MODE_CODES as MODE_CODES
from sitl_formation.names import MODES_BY_CODE as MODES_BY_CODE
from sitl_formation.sim.record import FlightRecord, LinkEvent, VehicleTrace

TLOG = "flight.tlog"
"""A run folder's MAVLink log (and a twin's, in its :data:`TWIN` folder)."""
EVENTS = "events.jsonl"
"""A run folder's events: the start (scenario, overrides, epoch), link events, mode changes, the end."""
TWIN = "twin"
"""The folder of the communication-based twin's log inside a run folder."""

SIM_COMPID = 200
"""Component id of the simulator's frames (true states) in a tlog."""


TRUTH_FIELDS = (
    "k",  # tick
    "V",
    "psi",
    "x",
    "y",  # true state at t_k
    "V_next",
    "psi_next",
    "x_next",
    "y_next",  # true state at t_{k+1}
    "u1",
    "u2",  # command applied over [t_k, t_{k+1})
    "u1_solver",
    "u2_solver",  # the solver's first input before clipping
    "V_est",
    "psi_est",
    "x_est",
    "y_est",  # the brain's own estimate
    "slot_fwd",
    "slot_rgt",  # a wingman's slot flown (forward, right of the leader, m; the leader: 0, 0)
    "solve_time_s",
    "iterations",
    "delivered",
    "mode",  # solver effort (solve_time_s COASTED: a tick not flown), v2v reports delivered, MODE_CODES
)
COASTED = -1.0
"""The ``solve_time_s`` of a coasted tick (real time, the vehicle late: nothing solved) in the truth values; the
record has NaN there, so that the solve-time figures leave it out (a frame carries only finite values)."""


AUTOPILOT_COMPID = 1
"""Component id of a vehicle's own frames (its autopilot), and of the positions logged for it."""
POSITION_LINK_OFFSET = 128
"""The signing link of the positions logged for vehicle ``s`` is ``(s + POSITION_LINK_OFFSET) % 256``: never
the vehicle's own (``s % 256``), so the two streams keep their own replay counters."""


def position_encoder(sysid: int, key: bytes | None) -> Encoder:
    """The encoder of the GLOBAL_POSITION_INT frames logged for vehicle ``sysid`` (signed with ``key``)."""
    return Encoder(sysid, AUTOPILOT_COMPID, key, link_id=(sysid + POSITION_LINK_OFFSET) % 256)


def global_position_frame(encoder: Encoder, report: PeerReport, home: Home, relative_alt_m: float = 0.0) -> bytes:
    """GLOBAL_POSITION_INT of a vehicle's ``report`` (its own estimate ``x = [V, psi, x north, y east]``,
    metres from ``home``), georeferenced by :func:`~sitl_formation.messages.geodesy.local_to_global`, at the
    report's sim time, ``relative_alt_m`` above home; vx, vy = V cos psi, V sin psi. ValueError for values
    a frame cannot carry (non-finite: a decoder never delivers such a report)."""
    v, psi, x, y = (float(c) for c in report.x)
    return encoder.global_position(
        report.time_ms,
        x,
        y,
        relative_alt_m,
        v * math.cos(psi),
        v * math.sin(psi),
        psi,
        home.lat_deg,
        home.lon_deg,
        home.alt_m,
    )


LEGACY_TRUTH_FIELDS = tuple(f for f in TRUTH_FIELDS if f not in ("slot_fwd", "slot_rgt"))
"""The truth frames of logs written before a wingman's slot could change (it was the scenario's throughout)."""


def from_legacy_truth(values: Sequence[float]) -> tuple[float, ...]:
    """A truth frame of :data:`LEGACY_TRUTH_FIELDS` as :data:`TRUTH_FIELDS`: the slot unknown (NaN), read as
    the scenario's."""
    i = TRUTH_FIELDS.index("slot_fwd")
    return (*values[:i], math.nan, math.nan, *values[i:])


def _slots(cols: np.ndarray, slot_m: tuple[float, float] | None) -> np.ndarray | None:
    """A wingman's slot at each tick; None for the leader. A tick that does not say it (a gap, an old log: NaN;
    a tick-done without it: (0, 0), never a wingman's slot) has the scenario's."""
    if slot_m is None:
        return None
    out = np.array(cols, dtype=float)
    unknown = np.isnan(out).any(axis=1) | (out == 0.0).all(axis=1)
    out[unknown] = slot_m
    return out


def truth_values(done: TickDone) -> list[float]:
    """The :data:`TRUTH_FIELDS` of one vehicle's tick-done message."""
    return [
        float(done.k),
        *done.x,
        *done.x_next,
        *done.u,
        *done.u_solver,
        *done.x_est,
        *(done.slot if done.slot is not None else (0.0, 0.0)),  # (0, 0): not said (the leader's, or the scenario's)
        COASTED if done.coasted else done.solve_time_s,
        float(done.iterations),
        float(done.delivered),
        float(MODE_CODES.get(done.mode, 0)),
    ]


_F = {name: i for i, name in enumerate(TRUTH_FIELDS)}


def _span(ticks: Mapping[int, Any], first_k: int = 0) -> int:
    """How many ticks from ``first_k`` to the last one here (gaps included)."""
    return max((k + 1 - first_k for k in ticks if k >= first_k), default=0)


def gaps_of(ticks: Collection[int], first_k: int, flown: int) -> list[tuple[int, int]]:
    """The stretches ``[k0, k1)`` of ticks ``first_k .. first_k + flown - 1`` missing from ``ticks``."""
    out: list[tuple[int, int]] = []
    start: int | None = None
    for k in range(first_k, first_k + flown):
        if k not in ticks:
            start = k if start is None else start
        elif start is not None:
            out.append((start, k))
            start = None
    if start is not None:
        out.append((start, first_k + flown))
    return out


def assemble_record(
    scenario: Scenario,
    solver: str,
    rows: Mapping[int, Mapping[int, Sequence[float]]],
    lost: Collection[int] = (),
    runtime_events: Sequence[LinkEvent] = (),
    v2v: Mapping[str, int] | None = None,
    wall_s: float = 0.0,
    first_k: int = 0,
) -> FlightRecord:
    """The :class:`FlightRecord` of a flight from its per-tick :data:`TRUTH_FIELDS` rows.

    ``rows[sysid][k]`` holds vehicle ``sysid``'s values of tick ``k``: what the
    ground received in its tick-done messages, or what a tlog's truth frames
    carry, so a run and its log give one record. Vehicles in ``lost`` (lost for
    good) are left out, unless the leader is among them: then every trace ends
    where the leader's does. The others share one time base, the ticks all of
    them flew. Mode changes are where a wingman's per-tick mode differs from the
    tick before (the first tick's included), as the brain reports them.
    ``first_k > 0``: the record starts at tick ``first_k`` (a ground that attached to a
    flight under way saw only the rest of it); its times are the flight's.

    The record runs to the last tick every vehicle still flying reached (a leader lost
    for good does not cut it short). Ticks a kept vehicle did not report (its process
    stopped or froze; a lost leader after its loss) are gaps: NaN in its float arrays,
    0 in its counts, mode None; ``record.gaps`` lists them per vehicle. A flight
    without a gap is exactly the record of the ticks flown.
    """
    tick_ms = int(round(scenario.ts_s * 1000.0))
    leader = scenario.leader.sysid
    keep = [v for v in scenario.vehicles if rows.get(v.sysid) and (v.sysid not in lost or v.sysid == leader)]
    ends = [_span(rows[v.sysid], first_k) for v in keep if v.sysid not in lost]
    flown = min(ends or [_span(rows[v.sysid], first_k) for v in keep] or [0])
    flown = max(0, min(flown, scenario.n_steps - first_k))
    traces: dict[int, VehicleTrace] = {}
    gaps: dict[int, list[tuple[int, int]]] = {}
    blank = [math.nan] * len(TRUTH_FIELDS)
    for v in keep:
        got = rows[v.sysid]
        missing = gaps_of(got.keys(), first_k, flown)
        if missing:
            gaps[v.sysid] = missing
        r = np.array([got.get(first_k + k, blank) for k in range(flown)], dtype=float).reshape(flown, len(TRUTH_FIELDS))
        absent = np.isnan(r[:, _F["k"]])
        r[absent, _F["iterations"]] = 0.0
        r[absent, _F["delivered"]] = 0.0

        def cols(*names: str, r: np.ndarray = r) -> np.ndarray:
            return r[:, [_F[c] for c in names]]

        modes = [None if np.isnan(c) else MODES_BY_CODE.get(int(round(c))) for c in r[:, _F["mode"]]]
        changes = []
        prev: str | None = None
        for k, mode in enumerate(modes):
            if absent[k]:
                continue  # a gap: the mode after it is a change only if it differs from the one before
            if mode != prev and v.follows is not None and mode is not None:
                changes.append(ModeChange((first_k + k) * tick_ms, v.sysid, v.follows, mode))
            prev = mode
        last_next = cols("V_next", "psi_next", "x_next", "y_next")[-1:] if flown else np.empty((0, 4))
        traces[v.sysid] = VehicleTrace(
            sysid=v.sysid,
            role=v.role,
            slot_m=v.slot_m,
            follows=v.follows,
            x_true=np.vstack([cols("V", "psi", "x", "y"), last_next]) if flown else np.empty((0, 4)),
            x_est=cols("V_est", "psi_est", "x_est", "y_est"),
            u=cols("u1", "u2"),
            u_solver=cols("u1_solver", "u2_solver"),
            solve_time_s=np.where(r[:, _F["solve_time_s"]] == COASTED, math.nan, r[:, _F["solve_time_s"]]),
            iterations=np.rint(r[:, _F["iterations"]]).astype(int),
            mode=modes,
            delivered=np.rint(r[:, _F["delivered"]]).astype(int),
            mode_changes=changes,
            slots=_slots(cols("slot_fwd", "slot_rgt"), v.slot_m),
        )
    events = [
        LinkEvent(int(round(f.at_s * 1000)), f.action, f.from_sysid, f.to_sysid, f.loss, f.latency_s)
        for f in scenario.faults
        if f.at_s * 1000 < (first_k + flown) * tick_ms
    ]
    events = sorted(events + list(runtime_events), key=lambda e: e.time_ms)
    return FlightRecord(
        scenario,
        solver,
        (first_k + np.arange(flown, dtype=np.float64)) * scenario.ts_s,
        traces,
        dict(v2v or {}),
        events,
        wall_s,
        gaps,
    )
