"""A flight rebuilt from its logs alone: summary, Table I and figures from ``flight.tlog`` + ``events.jsonl``.

A run folder written by the ground (``sitl-formation run``) holds every telemetry
frame and, per vehicle per tick, one simulator "truth" frame (component
:data:`~sitl_formation.flightlog.SIM_COMPID`, the float64 values of
:data:`~sitl_formation.flightlog.TRUTH_FIELDS`); ``events.jsonl``'s start event
carries the scenario's full TOML text and the overrides it was flown with. From
these :func:`record_from_log` rebuilds the :class:`~sitl_formation.record.FlightRecord`
the ground built (``GroundProcess.record``; both assemble it with
:func:`~sitl_formation.flightlog.assemble_record` from the same per-tick
values), so the summary, Table I and the figures of any run can be made again,
or made for two runs side by side.

Trust: the report trusts its own log. Truth frames are decoded with
``Decoder(key=None)``, so MAVLink 2 signatures are not verified (the key is not
needed, and often not at hand, to read a log); a tlog is evidence of what the
ground recorded, not of who sent it.

What the log does not carry, and the rebuilt summary therefore leaves out
(listed in its ``rebuilt_from_log.not_rebuilt``): the clock's tick counts
(``ticks``: issued, overruns), the v2v plane's message counts
(``messages.v2v``; a log written by :func:`write_flight_log` carries them in its
end event), the sim plane's rejected messages (``messages.sim``) and the
supervisor's summary (``supervisor``: refusals per sender; its losses are in
the events, and in ``lost_vehicles``); nor any key the ground's summary gains
later (the report names, against the run's own ``summary.json``, every key it
could not rebuild).
``wall_time_s`` is the time between the start and end events' wall stamps,
which brackets the ground's own measure (its flying loop) closely but not
exactly. Values travel as hi/lo float32 pairs, so rebuilt floats equal the
ground's to about 1e-14 relative; integers (ticks, iterations, delivered
reports, modes) are exact.

:func:`write_flight_log` writes such a log for an in-process record (``simulate``'s
flight and its twin, the ground's communication-based twin): the truth frames, the
telemetry the vehicles would have sent (their reports' LOCAL_POSITION_NED and
ATTITUDE, HEARTBEAT at 1 Hz, STATUSTEXT on a mode change; not the plan, which a
record does not keep) and the ground's GLOBAL_POSITION_INT of each report, on
sim-time stamps, so that the same reader gives that record back and MAVLink
tools read it as they read a lockstep run's.
"""

from __future__ import annotations

import json
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, cast

from .errors import ScenarioError
from .flightlog import (
    AUTOPILOT_COMPID,
    SIM_COMPID,
    TRUTH_FIELDS,
    assemble_record,
    global_position_frame,
    position_encoder,
    truth_values,
)
from .messages.codec import Decoder, Encoder, TruthDecoded
from .messages.sim import Mode, TickDone, as_input, as_state
from .messages.types import ModeChange, PeerReport
from .names import MODE_CODES
from .record import FlightRecord, LinkEvent, scenario_link_events
from .report import vehicle_name
from .scenario import LinkFault, Scenario, scenario_from_dict
from .tlog import BY_VEHICLE, TlogWriter, read_tlog, sim_stamp_us, split_by_sysid, split_frames

TLOG = "flight.tlog"
EVENTS = "events.jsonl"
TWIN = "twin"
REPORT = "report"

SYNTHETIC_EPOCH_US = 946_684_800_000_000
"""The default epoch of a log written by :func:`write_flight_log` (2000-01-01T00:00:00Z): its stamps are
the epoch plus sim time. ``simulate`` and the ground give the flight's own start instead."""

NOT_REBUILT = ("ticks", "messages.v2v", "messages.sim", "supervisor", "completion", "gaps")
"""Summary keys the ground writes that a ground log cannot supply."""
APPROXIMATE = ("wall_time_s",)

_F = {name: i for i, name in enumerate(TRUTH_FIELDS)}


class LogError(Exception):
    """A run folder that cannot be read: ``str()`` is one line naming the file and the problem."""

    def __init__(self, path: Path, problem: str) -> None:
        super().__init__(f"{path}: {problem}")
        self.path = path
        self.problem = problem


# --------------------------------------------------------------------------- reading


@dataclass
class FlightLog:
    """What a run folder's two logs hold, parsed (not yet a record)."""

    run_dir: Path
    start: dict[str, Any]
    events: list[dict[str, Any]]
    truth: dict[int, dict[int, tuple[float, ...]]]  # sysid -> k -> TRUTH_FIELDS values (the last frame of a k wins)
    tlm_frames: dict[int, int] = field(default_factory=dict)  # telemetry frames per sysid (not truth frames)

    @property
    def end(self) -> dict[str, Any] | None:
        return next((e for e in reversed(self.events) if e.get("event") == "end"), None)


def read_flight_log(run_dir: Path) -> FlightLog:
    """Parse ``run_dir``'s ``events.jsonl`` and ``flight.tlog``; :class:`LogError` on anything unreadable."""
    run_dir = Path(run_dir)
    if not run_dir.exists():
        raise LogError(run_dir, "no such folder")
    if not run_dir.is_dir():
        raise LogError(run_dir, "not a folder (expected a run folder holding flight.tlog and events.jsonl)")
    events = _read_events(run_dir / EVENTS)
    start = next((e for e in events if e.get("event") == "start"), None)
    if start is None:
        raise LogError(run_dir / EVENTS, "corrupt: no start event")
    if not isinstance(start.get("scenario_toml"), str) or not start["scenario_toml"].strip():
        raise LogError(
            run_dir / EVENTS,
            "the start event carries no scenario_toml (a log from before logs were self-contained cannot be rebuilt)",
        )
    if not isinstance(start.get("overrides", {}), dict):
        raise LogError(run_dir / EVENTS, "corrupt: the start event's overrides is not a JSON object")
    truth, tlm = read_truth(run_dir / TLOG)
    return FlightLog(run_dir, start, events, truth, tlm)


def _read_events(path: Path) -> list[dict[str, Any]]:
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise LogError(path, "missing") from None
    except UnicodeDecodeError as e:
        raise LogError(path, f"corrupt: not UTF-8 text (byte {e.start})") from None
    except OSError as e:
        raise LogError(path, f"cannot read: {e.strerror or e}") from None
    lines = text.split("\n")
    out = []
    for i, line in enumerate(lines, 1):
        if not line.strip():
            continue
        try:
            ev = json.loads(line)
            if not isinstance(ev, dict) or not isinstance(ev.get("event"), str):
                raise ValueError("not an event object")
        except ValueError as e:
            if i == len(lines):  # an unterminated last line: the writer died mid-line; keep what is whole
                break
            raise LogError(path, f"corrupt: line {i}: {e}") from None
        out.append(ev)
    return out


def read_truth(path: Path) -> tuple[dict[int, dict[int, tuple[float, ...]]], dict[int, int]]:
    """The simulator's true states in the tlog at ``path``, ``{sysid: {tick k: values}}``, and the number of
    telemetry frames (not the simulator's) by sysid; :class:`LogError` when it is missing or corrupt."""
    decoder = Decoder(key=None)
    truth: dict[int, dict[int, tuple[float, ...]]] = {}
    tlm: dict[int, int] = {}
    bad = 0
    first_bad = None
    try:
        for i, (_, frame) in enumerate(read_tlog(path)):
            v2 = frame[0] == 0xFD
            sysid, compid = (frame[5], frame[6]) if v2 else (frame[3], frame[4])
            if compid != SIM_COMPID:
                tlm[sysid] = tlm.get(sysid, 0) + 1
                continue
            got = [d for d in decoder.feed(frame) if isinstance(d, TruthDecoded)]
            if len(got) != 1 or len(got[0].values) != len(TRUTH_FIELDS):
                bad += 1
                first_bad = i if first_bad is None else first_bad
                continue
            values = got[0].values
            truth.setdefault(got[0].sysid, {})[int(round(values[_F["k"]]))] = values
    except FileNotFoundError:
        raise LogError(path, "missing") from None
    except OSError as e:
        raise LogError(path, f"cannot read: {e.strerror or e}") from None
    except (ValueError, IndexError) as e:
        raise LogError(path, f"corrupt: {str(e).removeprefix(f'{path}: ')}") from None
    if bad:
        raise LogError(
            path, f"corrupt: {bad} truth frame(s) do not decode (bad CRC or values), the first is record {first_bad}"
        )
    if not truth:
        raise LogError(
            path,
            f"no truth frames (DEBUG_FLOAT_ARRAY 'truth' from component {SIM_COMPID}): "
            "not a log of the ground, or it stopped before the first tick",
        )
    return dict(sorted(truth.items())), dict(sorted(tlm.items()))


# --------------------------------------------------------------------------- the record


def _scenario(log: FlightLog) -> Scenario:
    st = log.start
    try:
        data = tomllib.loads(st["scenario_toml"])
        return scenario_from_dict(data, str(st.get("scenario_source", "events.jsonl")), st.get("overrides") or {})
    except tomllib.TOMLDecodeError as e:
        raise LogError(log.run_dir / EVENTS, f"the start event's scenario_toml is not TOML: {e}") from None
    except ScenarioError as e:
        raise LogError(log.run_dir / EVENTS, f"the start event's scenario does not validate: {e}") from None


def _lost(log: FlightLog) -> set[int]:
    """The vehicles the ground left out of its record (``GroundProcess.lost_for_good``): those the
    lockstep clock gave up on (the end event's ``lost``; without an end event, a crash, the lockstep's
    vehicle_lost events), and those whose HEARTBEAT stopped (a vehicle_lost event of source
    "heartbeat") and never came back (no vehicle_back after it)."""
    end = log.end
    if end is not None and isinstance(end.get("lost"), list):
        lost = {int(s) for s in end["lost"]}
    else:
        lost = {
            int(e["sysid"])
            for e in log.events
            if e.get("event") == "vehicle_lost" and e.get("source", "lockstep") == "lockstep"
        }
    gone: set[int] = set()
    for e in log.events:
        if e.get("event") == "vehicle_lost" and e.get("source") == "heartbeat":
            gone.add(int(e["sysid"]))
        elif e.get("event") == "vehicle_back":
            gone.discard(int(e["sysid"]))
    return lost | gone


def _record(log: FlightLog) -> FlightRecord:
    """GroundProcess.record, on the truth frames instead of the vehicles' tick-done messages (both go
    through :func:`~sitl_formation.flightlog.assemble_record`)."""
    sc = _scenario(log)
    try:
        lost = _lost(log)
        runtime_events = [
            LinkEvent(
                int(round(float(e["t_s"]) * 1000)),
                str(e["action"]) + ("-hard" if e.get("hard") else ""),
                e.get("from"),
                e.get("to"),
                float(e.get("loss") or 0.0),
                float(e.get("latency_s") or 0.0),
            )
            for e in log.events
            if e.get("event") == "link" and e.get("source") == "runtime"
        ]
        end = log.end
        v2v = {str(k): int(c) for k, c in ((end or {}).get("v2v") or {}).items()}  # logs of write_flight_log
    except (KeyError, TypeError, ValueError, AttributeError) as e:
        raise LogError(log.run_dir / EVENTS, f"corrupt: a link, vehicle_lost/back or end event: {e!r}") from None
    wall = 0.0
    if end is not None and isinstance(end.get("wall_time_s"), (int, float)):
        wall = float(end["wall_time_s"])
    elif (
        end is not None
        and isinstance(end.get("wall_time"), (int, float))
        and isinstance(log.start.get("wall_time"), (int, float))
    ):
        wall = float(end["wall_time"]) - float(log.start["wall_time"])
    solver = str(log.start.get("solver") or sc.control.solver)
    return assemble_record(sc, solver, log.truth, lost, runtime_events, v2v, wall)


def record_from_log(run_dir: Path) -> FlightRecord:
    """The :class:`FlightRecord` the ground built for this run, rebuilt from ``flight.tlog`` and ``events.jsonl``.

    ``v2v`` is empty for a ground log (the log has no v2v counts); ``wall_time_s``
    comes from the events' wall stamps (0 without an end event).
    """
    return _record(read_flight_log(Path(run_dir)))


def _summary(log: FlightLog, record: FlightRecord) -> dict[str, Any]:
    from .metrics import summarize

    summary = summarize(record)
    end = log.end
    summary["clock"] = log.start.get("clock")
    summary["transport"] = log.start.get("transport")
    summary["completed"] = bool(end is not None and end.get("completed")) and record.t_s.size == record.scenario.n_steps
    summary["lost_vehicles"] = sorted(_lost(log))
    messages: dict[str, Any] = {}
    not_rebuilt = list(NOT_REBUILT)
    if record.v2v:
        messages["v2v"] = summary["messages"]["v2v"]
        not_rebuilt.remove("messages.v2v")
    messages["tlm"] = {"frames_logged": dict(log.tlm_frames)}
    summary["messages"] = messages
    summary["rebuilt_from_log"] = {
        "run_dir": str(log.run_dir),
        "not_rebuilt": not_rebuilt,
        "approximate": list(APPROXIMATE),
    }
    return summary


def summary_from_log(run_dir: Path) -> dict[str, Any]:
    """``summary.json`` rebuilt from the logs: ``metrics.summarize`` of :func:`record_from_log`, plus what
    the ground adds that the log supplies (clock, transport, completed, lost_vehicles,
    messages.tlm.frames_logged). ``rebuilt_from_log`` lists the keys left out (see the module's doc)."""
    log = read_flight_log(Path(run_dir))
    return _summary(log, _record(log))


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
    flight's wall-clock start, :func:`~sitl_formation.tlog.sim_epoch_us`) plus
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
                    mode=cast("Mode | None", tr.mode[k]),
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


# --------------------------------------------------------------------------- the report


def _vehicle_figures(v: dict[str, Any]) -> dict[str, float | int | None]:
    wing = v["role"] == "wingman"
    by = v.get("formation_error_rms_by_mode_m", {})
    return {
        "total cost": v["total_cost"],
        "formation error RMS [m]": v.get("formation_error_rms_m") if wing else None,
        "formation error RMS, comm [m]": by.get("comm") if wing else None,
        "formation error RMS, radar [m]": by.get("radar") if wing else None,
        "solve time median [ms]": v["solve_time_s"]["median"] * 1e3,
        "iterations": v["iterations_total"],
    }


def _fmt(x: float | int | None) -> str:
    if x is None:
        return "-"
    if isinstance(x, int):
        return str(x)
    return f"{x:.4g}" if abs(x) < 1e3 else f"{x:.1f}"


def format_vehicles(summary: dict[str, Any]) -> str:
    """The key figures of one flight, one row per vehicle (named by sysid), as Markdown."""
    names = list(_vehicle_figures(summary["vehicles"][0]))
    lines = ["| vehicle | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for v in summary["vehicles"]:
        figs = _vehicle_figures(v)
        lines.append(f"| {vehicle_name(v['sysid'], v['role'])} | " + " | ".join(_fmt(figs[k]) for k in names) + " |")
    lines.append(
        f"| fleet | {_fmt(summary['total_cost'])} | | | | "
        f"(total {summary['total_solve_time_s'] * 1e3:.1f} ms) | {summary['total_iterations']} |"
    )
    return "\n".join(lines)


def _ratio(a: float | int | None, b: float | int | None) -> str:
    if a is None or b is None or a == 0:
        return "-"
    return f"{b / a:.4f}"


def format_side_by_side(a: dict[str, Any], b: dict[str, Any], label_a: str, label_b: str) -> str:
    """The key figures per vehicle of two flights (A communication-based, B sensor-based) and B / A, as Markdown."""
    va = {v["sysid"]: v for v in a["vehicles"]}
    vb = {v["sysid"]: v for v in b["vehicles"]}
    lines = [f"| vehicle | figure | A: {label_a} | B: {label_b} | B / A |", "|---|---|---|---|---|"]
    for s in sorted(set(va) | set(vb)):
        fa = _vehicle_figures(va[s]) if s in va else {}
        fb = _vehicle_figures(vb[s]) if s in vb else {}
        role = (va.get(s) or vb[s])["role"]
        for name in fa or fb:
            x, y = fa.get(name), fb.get(name)
            if x is None and y is None:
                continue
            lines.append(f"| {vehicle_name(s, role)} | {name} | {_fmt(x)} | {_fmt(y)} | {_ratio(x, y)} |")
    for name, key in (
        ("total cost", "total_cost"),
        ("total solve time [s]", "total_solve_time_s"),
        ("iterations", "total_iterations"),
    ):
        lines.append(f"| fleet | {name} | {_fmt(a[key])} | {_fmt(b[key])} | {_ratio(a[key], b[key])} |")
    return "\n".join(lines)


def _headline(summary: dict[str, Any], run_dir: Path) -> str:
    sc_n = summary["duration_s"]
    done = "complete" if summary.get("completed") else "NOT complete"
    lost = f", lost vehicles {summary['lost_vehicles']}" if summary.get("lost_vehicles") else ""
    return (
        f"{run_dir}: {summary['scenario']}, seed {summary['seed']}, {sc_n:.1f} s flown ({done}{lost}), "
        f"solver {summary['solver']}, {summary.get('clock')} over {summary.get('transport')}"
    )


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def _missing_keys(own: Any, rebuilt: Any, prefix: str = "") -> list[str]:
    """Dotted keys of ``own`` (top level and ``messages``) that ``rebuilt`` lacks."""
    out = []
    for k, v in own.items():
        if k not in rebuilt:
            out.append(prefix + k)
        elif k == "messages" and isinstance(v, dict) and isinstance(rebuilt[k], dict):
            out += _missing_keys(v, rebuilt[k], prefix + k + ".")
    return out


def _check_against(run_dir: Path, summary: dict[str, Any], t1: dict[str, Any] | None) -> list[str]:
    """Compare the rebuilt figures with the run's own summary.json / table1.json, if it has them."""
    out = []
    try:
        own = json.loads((run_dir / "summary.json").read_text())
        pairs = [("total_cost", own["total_cost"], summary["total_cost"])]
        ov = {v["sysid"]: v for v in own["vehicles"]}
        for v in summary["vehicles"]:
            o = ov.get(v["sysid"], {})
            for key in ("total_cost", "formation_error_rms_m", "formation_error_max_m"):
                if o.get(key) is not None and v.get(key) is not None:
                    pairs.append((f"{v['sysid']}.{key}", o[key], v[key]))
        ints = [("total_iterations", own["total_iterations"], summary["total_iterations"])]
    except (OSError, ValueError, KeyError, TypeError):
        return ["(the run folder has no readable summary.json to check against)"]
    worst = max(pairs, key=lambda p: _rel(p[1], p[2]))
    bad_ints = [name for name, x, y in ints if x != y]
    ok = _rel(worst[1], worst[2]) <= 1e-9 and not bad_ints
    out.append(
        f"check: {'agrees with' if ok else 'DIFFERS from'} the run's summary.json "
        f"(largest relative difference {_rel(worst[1], worst[2]):.1e}, in {worst[0]}"
        + (f"; differing: {', '.join(bad_ints)}" if bad_ints else "")
        + ")"
    )
    missing = _missing_keys(own, summary)
    if missing:
        out.append(f"not rebuilt from the log (in the run's summary.json only): {', '.join(missing)}")
    if t1 is not None:
        try:
            own_t1 = json.loads((run_dir / "table1.json").read_text())
            keys = ("cost_ratio", "time_ratio", "wingmen_cost_ratio", "iterations_ratio")
            diff = max(_rel(own_t1[k]["mean"], t1[k]["mean"]) for k in keys)
            out.append(
                f"check: Table I {'agrees with' if diff <= 1e-9 else 'DIFFERS from'} the run's table1.json "
                f"(largest relative difference {diff:.1e})"
            )
        except (OSError, ValueError, KeyError, TypeError):
            out.append("(the run folder has no readable table1.json to check Table I against)")
    return out


def _file_faults(log: FlightLog) -> list[tuple[float, str]]:
    """The faults of the log's scenario text at its own duration (see :func:`experiment.file_faults`)."""
    from .experiment import file_faults

    return file_faults(
        log.start["scenario_toml"],
        str(log.start.get("scenario_source", "events.jsonl")),
        log.start.get("overrides") or {},
    )


def _report_one(run_dir: Path, out: Path | None) -> str:
    from .experiment import table1_reason, write_run_folder
    from .report import format_table1

    log = read_flight_log(run_dir)
    record = _record(log)
    summary = _summary(log, record)
    twin_dir = run_dir / TWIN
    twin = summary_from_log(twin_dir) if twin_dir.exists() else None
    out = out if out is not None else run_dir / REPORT
    t1 = write_run_folder(out, record, summary, twin)
    lines = [_headline(summary, run_dir), "", format_vehicles(summary), ""]
    if t1 is not None:
        lines += [format_table1(t1), f"(communication-based: the twin's log in {twin_dir})", ""]
    elif table1_reason(record) is not None:
        lines += [str(table1_reason(record, _file_faults(log))), ""]
    else:
        lines += [
            f"no Table I: {twin_dir} holds no communication-based twin to compare with. Compare two runs "
            "instead: sitl-formation report COMM_RUN SENSOR_RUN",
            "",
        ]
    lines += _check_against(run_dir, summary, t1)
    from .figures import CONTROLS_DIR

    written = [
        "summary.json",
        *sorted(p.name for p in out.glob("fig*.png")),
        f"{CONTROLS_DIR}/ ({len(list((out / CONTROLS_DIR).glob('wingman*.png')))} wingmen)",
    ]
    if t1 is not None:
        written += ["table1.md", "table1.json"]
    lines.append(f"written to {out}: {', '.join(written)}")
    return "\n".join(lines)


def _report_pair(a_dir: Path, b_dir: Path, out: Path | None) -> str:
    from .experiment import table1_reason, write_json
    from .report import format_table1, table1

    a = summary_from_log(a_dir)
    b_log = read_flight_log(Path(b_dir))
    b_record = _record(b_log)
    b = _summary(b_log, b_record)
    out = out if out is not None else b_dir / f"report-vs-{a_dir.resolve().name}"
    out.mkdir(parents=True, exist_ok=True)
    reason = table1_reason(b_record, _file_faults(b_log))  # B must have had a link failure before its end
    t1 = table1([(a, b)]) if reason is None else None
    notes = [
        f"{key}: A {a[key]!r}, B {b[key]!r}" for key in ("scenario", "seed", "duration_s", "solver") if a[key] != b[key]
    ]
    if any(e["action"].startswith("kill") for e in a["link_events"]):
        notes.append("A had links killed: it is not a communication-based flight")
    side = format_side_by_side(a, b, str(a_dir), str(b_dir))
    if t1 is not None:
        text_t1 = format_table1(t1)
        (out / "table1.md").write_text(text_t1)
        write_json(out / "table1.json", t1)
        written = "table1.md, table1.json, compare.md, compare.json"
    else:
        text_t1 = f"{reason} (B, the sensor-based flight, is {b_dir})"
        for name in ("table1.md", "table1.json"):
            (out / name).unlink(missing_ok=True)
        written = "compare.md, compare.json"
    doc = "\n".join([f"# {b_dir} (B, sensor-based) against {a_dir} (A, communication-based)", "", side, ""])
    (out / "compare.md").write_text(doc)
    write_json(out / "compare.json", {"a": str(a_dir), "b": str(b_dir), "a_summary": a, "b_summary": b, "table1": t1})
    lines = [f"A (communication-based): {_headline(a, a_dir)}", f"B (sensor-based):        {_headline(b, b_dir)}"]
    lines += [f"note: A and B differ in {n}" for n in notes]
    lines += ["", side, "", text_t1, f"written to {out}: {written}"]
    return "\n".join(lines)


def report(run_dirs: Sequence[Path], out: Path | None = None) -> str:
    """Rebuild the report of one run (summary.json, figures, Table I against its ``twin/``) into ``out``
    (default ``RUN_DIR/report/``), or compare two runs A (communication-based) and B (sensor-based)
    into ``out`` (default ``B/report-vs-<A's name>/``). Returns the text to print; :class:`LogError`
    if a run folder cannot be read."""
    dirs = [Path(d) for d in run_dirs]
    if len(dirs) == 1:
        return _report_one(dirs[0], out)
    if len(dirs) == 2:
        return _report_pair(dirs[0], dirs[1], out)
    raise ValueError(f"report takes one or two run folders, got {len(dirs)}")


__all__ = [
    "FlightLog",
    "LogError",
    "NOT_REBUILT",
    "format_side_by_side",
    "format_vehicles",
    "read_flight_log",
    "record_from_log",
    "remove_flight_log",
    "report",
    "summary_from_log",
    "telemetry_frames",
    "write_flight_log",
]
