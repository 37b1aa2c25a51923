"""Writing a flight log for an in-process record, as the ground writes one for a run.

:func:`write_flight_log` writes such a log for an in-process record (``simulate``'s
flight and its twin, the ground's communication-based twin): the truth frames, the
telemetry the vehicles would have sent (their reports' LOCAL_POSITION_NED and
ATTITUDE, HEARTBEAT at 1 Hz, STATUSTEXT on a mode change; not the plan, which a
record does not keep) and the ground's GLOBAL_POSITION_INT of each report, on
sim-time stamps, so that the same reader gives that record back and MAVLink
tools read it as they read a lockstep run's.

It imports the codec, the tlog, the record and the scenario; never a transport, a process host or the command line.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any

from sitl_formation.analysis.flightlog import (
    AUTOPILOT_COMPID,
    EVENTS,
    SIM_COMPID,
    TLOG,
    global_position_frame,
    position_encoder,
    truth_values,
)
from sitl_formation.config.load import scenario_from_dict
from sitl_formation.config.scenario import LinkFault, Scenario
from sitl_formation.messages.codec import Encoder
from sitl_formation.messages.sim import TickDone, as_input, as_state
from sitl_formation.messages.tlog import BY_VEHICLE, TlogWriter, sim_stamp_us, split_by_sysid, split_frames
from sitl_formation.messages.types import ModeChange, PeerReport
from sitl_formation.names import MODE_CODES
from sitl_formation.sim.record import FlightRecord, scenario_link_events

SYNTHETIC_EPOCH_US = 946_684_800_000_000
"""The default epoch of a log written by :func:`write_flight_log` (2000-01-01T00:00:00Z): its stamps are
the epoch plus sim time. ``simulate`` and the ground give the flight's own start instead."""


# --------------------------------------------------------------------------- writing


def _fault_toml(f: LinkFault) -> dict[str, Any]:
    out: dict[str, Any] = {"at_s": f.at_s, "action": f.action}
    if f.from_sysid is not None:
        out["from"] = f.from_sysid
    if f.to_sysid is not None:
        out["to"] = f.to_sysid
    if f.action == "degrade":
        out["loss"], out["latency_s"] = f.loss, f.latency_s
    return out


def _overrides_for(sc: Scenario, scenario_toml: str, overrides: Mapping[str, Any]) -> dict[str, Any]:
    """``overrides``, plus a ``faults`` override when the record flew other faults than the file's
    (the communication-based twin: none), so that the log rebuilds exactly ``sc``."""
    data = tomllib.loads(scenario_toml)
    ov = dict(overrides)
    if scenario_from_dict(data, sc.source, ov) == sc:
        return ov
    ov["faults"] = [_fault_toml(f) for f in sc.faults]
    if scenario_from_dict(data, sc.source, ov) == sc:
        return ov
    raise ValueError(
        f"{sc.source}: the record's scenario is not the one scenario_toml and overrides give "
        "(not even with its faults put in): the log would not rebuild this flight"
    )


def write_flight_log(
    record: FlightRecord,
    out_dir: Path,
    scenario_toml: str,
    overrides: Mapping[str, Any],
    solver: str,
    clock: str = "simulate",
    *,
    epoch_us: int | None = None,
) -> None:
    """Write ``out_dir/flight.tlog`` (and its split, one log per vehicle, in ``out_dir/by_vehicle/``) and
    ``out_dir/events.jsonl`` for an in-process record.

    The tlog holds, per tick and vehicle (in sysid order), the truth frame, then
    what the vehicle would have sent on telemetry (:func:`telemetry_frames`),
    then the ground's GLOBAL_POSITION_INT of its report, all stamped
    ``epoch_us`` (default :data:`SYNTHETIC_EPOCH_US`; ``simulate`` gives the
    flight's wall-clock start, :func:`~sitl_formation.messages.tlog.sim_epoch_us`) plus
    the tick's sim time, unsigned. Events are in the ground's format (start,
    link, mode, end; wall times on the same epoch), the end event also carrying
    the record's ``wall_time_s`` and ``v2v`` counts. Existing files are
    replaced. ``record_from_log(out_dir)`` gives the record back (floats to
    ~1e-14 relative; a scenario fault off the tick grid comes back at its own
    time, the ground's convention, rather than at the tick ``simulate`` applied
    it). ValueError if ``scenario_toml`` and ``overrides`` (with the record's
    faults) do not give the record's scenario, or ``solver`` is not the record's.
    """
    sc = record.scenario
    if solver != record.solver:
        raise ValueError(f"solver {solver!r}: the record was flown with {record.solver!r}")
    ov = _overrides_for(sc, scenario_toml, overrides)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    epoch = SYNTHETIC_EPOCH_US if epoch_us is None else int(epoch_us)
    tick_ms = int(round(sc.ts_s * 1000.0))
    n = record.t_s.size
    epoch_s = epoch / 1e6
    lines: list[dict[str, Any]] = [
        {
            "event": "start",
            "wall_time": epoch_s,
            "clock": clock,
            "transport": "memory",
            "vehicles": [v.sysid for v in sc.vehicles],
            "solver": solver,
            "tlog_stamps": "sim",
            "tlog_epoch_us": epoch,
            "scenario_source": sc.source,
            "scenario_toml": scenario_toml,
            "overrides": ov,
        }
    ]
    for f in sc.faults:
        lines.append(
            {
                "event": "link",
                "wall_time": epoch_s,
                "t_s": f.at_s,
                "source": "scenario",
                "action": f.action,
                **{k: v for k, v in (("from", f.from_sysid), ("to", f.to_sysid)) if v is not None},
            }
        )
    timed: list[tuple[int, int, dict[str, Any]]] = []
    from_scenario = set(scenario_link_events(sc, record))
    for i, e in enumerate(record.link_events):
        if i in from_scenario:
            continue
        action, hard = (e.action[: -len("-hard")], True) if e.action.endswith("-hard") else (e.action, None)
        fields = {
            "action": action,
            "from": e.from_sysid,
            "to": e.to_sysid,
            "loss": e.loss,
            "latency_s": e.latency_s,
            "hard": hard,
        }
        timed.append(
            (
                e.time_ms,
                0,
                {
                    "event": "link",
                    "t_s": e.time_ms / 1000.0,
                    "source": "runtime",
                    **{k: v for k, v in fields.items() if v is not None},
                },
            )
        )
    for s in sorted(record.vehicles):
        for c in record.vehicles[s].mode_changes:
            timed.append(
                (
                    c.time_ms,
                    1,
                    {"event": "mode", "t_s": c.time_ms / 1000.0, "sysid": c.sysid, "peer": c.peer, "mode": c.mode},
                )
            )
    timed.sort(key=lambda t: (t[0], t[1]))
    for t_ms, _, ev in timed:
        lines.append({"event": ev.pop("event"), "wall_time": epoch_s + t_ms / 1000.0, **ev})
    lost = sorted(
        v.sysid for v in sc.vehicles if v.sysid not in record.vehicles or record.vehicles[v.sysid].x_est.shape[0] < n
    )
    lines.append(
        {
            "event": "end",
            "wall_time": epoch_s + n * sc.ts_s,
            "ticks": n,
            "completed": n == sc.n_steps,
            "lost": lost,
            "wall_time_s": record.wall_time_s,
            "v2v": dict(record.v2v),
        }
    )

    for name in (TLOG, EVENTS):
        (out_dir / name).unlink(missing_ok=True)
    ids = sorted(record.vehicles)
    truth_enc = {s: Encoder(s, SIM_COMPID, None, link_id=s % 256) for s in ids}
    tlm_enc = {s: Encoder(s, AUTOPILOT_COMPID, None, link_id=s % 256) for s in ids}  # as the vehicle's own
    pos_enc = {s: position_encoder(s, None) for s in ids}
    changes: dict[tuple[int, int], list[ModeChange]] = {}
    for s in ids:
        for c in record.vehicles[s].mode_changes:
            changes.setdefault((s, c.time_ms), []).append(c)
    beat_every = max(1, int(round(1.0 / sc.ts_s)))
    with TlogWriter(out_dir / TLOG) as w:
        for k in range(n):
            t_ms = k * tick_ms
            frames: list[bytes] = []
            for s in ids:
                tr = record.vehicles[s]
                if k >= tr.x_est.shape[0]:
                    continue
                done = TickDone(
                    sysid=s,
                    k=k,
                    x=as_state(tr.x_true[k]),
                    x_next=as_state(tr.x_true[k + 1]),
                    u=as_input(tr.u[k]),
                    u_solver=as_input(tr.u_solver[k]),
                    x_est=as_state(tr.x_est[k]),
                    solve_time_s=float(tr.solve_time_s[k]),
                    iterations=int(tr.iterations[k]),
                    delivered=int(tr.delivered[k]),
                    mode=tr.mode[k],
                    slot=None if tr.slots is None else (float(tr.slots[k, 0]), float(tr.slots[k, 1])),
                )
                frames.append(truth_enc[s].truth(t_ms, truth_values(done)))
                report = PeerReport.make(s, t_ms, tr.x_est[k], tr.u_solver[k : k + 1])
                mode = MODE_CODES.get(tr.mode[k], 0) if k % beat_every == 0 else None
                frames += telemetry_frames(tlm_enc[s], report, mode, changes.get((s, t_ms), ()))
                frames.append(global_position_frame(pos_enc[s], report, sc.home))
            w.write_many(frames, sim_stamp_us(epoch, t_ms))
    split_by_sysid(out_dir / TLOG, out_dir / BY_VEHICLE)
    with open(out_dir / EVENTS, "w", encoding="utf-8") as fh:
        for ev in lines:
            fh.write(json.dumps(ev) + "\n")


def remove_flight_log(out_dir: Path) -> None:
    """Remove what :func:`write_flight_log` writes in ``out_dir`` (a log of an earlier flight into the same
    folder), and ``out_dir`` itself if that leaves it empty."""
    out_dir = Path(out_dir)
    for path in (out_dir / TLOG, out_dir / EVENTS, *(out_dir / BY_VEHICLE).glob(f"{Path(TLOG).stem}-sysid*.tlog")):
        path.unlink(missing_ok=True)
    for folder in (out_dir / BY_VEHICLE, out_dir):
        if folder.is_dir() and not any(folder.iterdir()):
            folder.rmdir()


def telemetry_frames(
    encoder: Encoder, report: PeerReport, heartbeat_mode: int | None, mode_changes: Sequence[ModeChange] = ()
) -> list[bytes]:
    """What a vehicle sends on telemetry in a tick (``vehicles/process.py``), without the plan: its
    report's LOCAL_POSITION_NED and ATTITUDE, a HEARTBEAT in mode ``heartbeat_mode`` (None: not in
    this tick; the vehicles beat at 1 Hz of sim time), a STATUSTEXT per mode change. ``report.u_plan``
    needs only its first input (the ATTITUDE's bank)."""
    frames = split_frames(encoder.report(report))[:2]  # LOCAL_POSITION_NED, ATTITUDE; then the plan's parts
    if heartbeat_mode is not None:
        frames.append(encoder.heartbeat(heartbeat_mode))
    frames += [encoder.statustext(c.text()) for c in mode_changes]
    return frames
