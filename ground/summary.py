"""What the ground adds to a flight's ``summary.json``, built once at the end as a typed, frozen result.

:func:`sitl_formation.analysis.metrics.summarize` gives the figures ``simulate`` gives too (costs, errors,
solver time); the ground adds what only a multi-process flight has: the clock and transport, whether and what
completed (:func:`completion`), the stretches a vehicle did not report (:func:`gaps`), the vehicles lost, the
supervisor's account, the ticks and their overruns, every refusal, and the message counts per plane.
:class:`GroundSummary` holds them; :meth:`GroundSummary.to_json` lays them over the metrics in the keys and
order ``summary.json`` has always had. The counts the vehicles report in their tick-done messages are summed
by :func:`vehicle_totals`. Everything here is pure; it imports the flight record and the sim-plane messages,
never a transport, a process host, the supervisor or the analysis (which it is handed the output of).
"""

from __future__ import annotations

from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from sitl_formation.messages.sim import TickDone
from sitl_formation.sim.record import FlightRecord

LostVehicle = Mapping[str, Any]
"""One of the supervisor's ``lost_vehicles``: ``sysid``, ``lost_at_s`` and ``back_at_s`` (None: never back)."""


@dataclass(frozen=True)
class VehicleTotals:
    """What every vehicle's latest tick-done counts, summed or by vehicle: its v2v frames (``sent``,
    ``delivered``, ``dropped``; ``superseded`` when some were: not decoded, a newer one of the same peer with it, real time), the lockstep waits that timed out, and the ticks each refused."""

    v2v: Mapping[str, int]
    lockstep_timeouts: int
    bad_ticks: Mapping[str, int]  # str(sysid) -> ticks it refused
    coasted: Mapping[str, int]  # str(sysid) -> ticks it coasted (real time, late)


def vehicle_totals(last: Mapping[int, TickDone]) -> VehicleTotals:
    """The totals of each vehicle's latest tick-done message (``last``: sysid -> that message)."""
    v2v = {
        "sent": sum(m.v2v.sent for m in last.values()),
        "delivered": sum(m.v2v.delivered for m in last.values()),
        "dropped": sum(m.v2v.dropped for m in last.values()),
    }
    superseded = sum(m.v2v.superseded for m in last.values())
    if superseded:  # real time only: lockstep's counts are simulate's
        v2v["superseded"] = superseded
    return VehicleTotals(
        v2v=v2v,
        lockstep_timeouts=sum(m.lockstep_timeouts for m in last.values()),
        bad_ticks={str(s): m.bad_ticks for s, m in sorted(last.items())},
        coasted={str(s): m.coasted_ticks for s, m in sorted(last.items())},
    )


def completion(
    record: FlightRecord,
    ids: Iterable[int],
    first_k: int,
    stopped: bool,
    lost_vehicles: Sequence[LostVehicle],
) -> dict[str, Any]:
    """What completed, in words and figures: ``flight`` (the ground flew every tick, or where it stopped),
    ``record_s`` (the stretch of sim time the summary covers, from tick ``first_k``) and, per vehicle of
    ``ids``, ``vehicles``: "whole flight", "M of N ticks (gaps)" or "left out: lost for good at T s".
    ``stopped``: the flight was stopped (a signal, ``link stop``) before its end."""
    sc = record.scenario
    ts = sc.ts_s
    t0, t1 = first_k * ts, (first_k + record.t_s.size) * ts
    stopped = stopped or t1 < sc.duration_s - ts / 2
    vehicles: dict[str, str] = {}
    for s in ids:
        if s not in record.vehicles:
            at = [x["lost_at_s"] for x in lost_vehicles if x["sysid"] == s]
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


def gaps(record: FlightRecord, first_k: int, lost_vehicles: Sequence[LostVehicle]) -> dict[str, list[dict[str, Any]]]:
    """Per vehicle, the stretches of ticks it did not report: ``from_s``, ``to_s``, ``ticks`` and ``why``
    (silent then heard again, or to the end; and when the supervisor declared it lost, if it did then)."""
    ts = record.scenario.ts_s
    end = first_k + record.t_s.size
    out: dict[str, list[dict[str, Any]]] = {}
    for s, stretches in sorted(record.gaps.items()):
        rows = []
        for k0, k1 in stretches:
            if k1 >= end:
                why = "silent to the end (its process died or froze; lost for good)"
            else:
                why = "silent: no tick-done from it (its process stopped or froze), then heard again"
            declared = [x for x in lost_vehicles if x["sysid"] == s and k0 * ts - 1e-9 <= x["lost_at_s"] <= k1 * ts]
            if declared:
                why += f"; declared lost at {declared[0]['lost_at_s']:.1f} s"
            rows.append({"from_s": round(k0 * ts, 3), "to_s": round(k1 * ts, 3), "ticks": k1 - k0, "why": why})
        out[str(s)] = rows
    return out


@dataclass(frozen=True)
class TickCounts:
    """The ticks the ground issued, those that went out late, and (real time) how late: the latest tick's
    lateness, the ticks each vehicle coasted (skipped, late: ``coasted`` by str(sysid)), and how long after a
    tick went out its tick-done came back (``response_ms``: median, p95 and max over every tick flown by every
    vehicle; past the tick period, the vehicle is late, and ``late_share`` says how often)."""

    issued: int
    overruns: int
    worst_late_ms: float | None = None  # real time only
    coasted: Mapping[str, int] | None = None  # real time only
    response_s: Sequence[float] | None = None  # real time only: every flown tick's response time
    ts_s: float = 0.1

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {
            "issued": self.issued,
            "overruns": self.overruns,
            "overrun_share": self.overruns / max(1, self.issued),
        }
        if self.worst_late_ms is not None:
            out["worst_late_ms"] = self.worst_late_ms
        if self.coasted is not None:
            out["coasted"] = dict(self.coasted)
            vehicle_ticks = max(1, self.issued * max(1, len(self.coasted)))
            out["coasted_share"] = sum(self.coasted.values()) / vehicle_ticks
        if self.response_s is not None:
            r = np.asarray(self.response_s, dtype=float)
            if r.size:
                ms = [round(float(v) * 1000.0, 3) for v in (np.median(r), np.percentile(r, 95), np.max(r))]
                out["response_ms"] = dict(zip(("median", "p95", "max"), ms, strict=True))
                out["late_share"] = float(np.mean(r > self.ts_s))
        return out


@dataclass(frozen=True)
class GroundSummary:
    """The ground's part of ``summary.json``, one field a key (:meth:`to_json` names them)."""

    clock: str
    transport: str
    completed: bool  # the ground flew every tick and was not stopped
    completion: Mapping[str, Any]  # :func:`completion`
    gaps: Mapping[str, list[dict[str, Any]]]  # :func:`gaps`
    attached_at_s: float | None  # a ground that attached: the sim time its record starts (else None)
    lost_vehicles: Sequence[int]  # lost for good
    lockstep_timeouts: int  # > 0: a v2v bundle came late, so not ``simulate``'s flight
    supervisor: Mapping[str, Any]
    gcs: Mapping[str, Any] | None  # the GCS bridge's target and counts, if it had one
    ticks: TickCounts
    refused: Mapping[str, Any]  # every refusal of every receiver, by receiver
    v2v: Mapping[str, int]
    frames_logged: Mapping[int, int]  # telemetry frames in the tlog, by sysid
    sim_refused: Mapping[str, int]  # sim-plane messages the ground refused, by reason
    bad_ticks: Mapping[str, int]  # ticks each vehicle refused, by str(sysid)
    gcs_endpoints: Mapping[str, Any] | None = None  # each vehicle's own endpoint's port and counts, by str(sysid)

    def to_json(self, metrics: Mapping[str, Any]) -> dict[str, Any]:
        """``summary.json``: the flight's ``metrics`` (:func:`~sitl_formation.analysis.metrics.summarize`)
        with the ground's keys after them, and its ``messages`` in their place."""
        out = dict(metrics)
        out["messages"] = {
            "v2v": dict(self.v2v),
            "tlm": {"frames_logged": dict(sorted(self.frames_logged.items()))},
            "sim": {
                "rejected": sum(self.sim_refused.values()),
                "rejected_by_vehicle": dict(self.bad_ticks),
                "refused": dict(self.sim_refused),
            },
        }
        out["clock"] = self.clock
        out["transport"] = self.transport
        out["completed"] = self.completed
        out["completion"] = dict(self.completion)
        out["gaps"] = dict(self.gaps)
        if (
            self.attached_at_s is not None
        ):  # the figures are of the rest of the flight; the part before is in the earlier tlog
            out["attached_at_s"] = self.attached_at_s
        out["lost_vehicles"] = list(self.lost_vehicles)
        out["lockstep_timeouts"] = self.lockstep_timeouts
        out["supervisor"] = dict(self.supervisor)
        if self.gcs is not None:
            out["gcs"] = dict(self.gcs)
        if self.gcs_endpoints is not None:
            out["gcs_endpoints"] = dict(self.gcs_endpoints)
        out["ticks"] = self.ticks.to_json()
        out["refused"] = dict(self.refused)
        return out
