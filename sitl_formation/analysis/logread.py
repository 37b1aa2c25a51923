"""Reading a flight log back: the record and summary of a run from ``flight.tlog`` + ``events.jsonl`` alone.

A run folder written by the ground (``sitl-formation run``) holds every telemetry
frame and, per vehicle per tick, one simulator "truth" frame (component
:data:`~sitl_formation.analysis.flightlog.SIM_COMPID`, the float64 values of
:data:`~sitl_formation.analysis.flightlog.TRUTH_FIELDS`); ``events.jsonl``'s start event
carries the scenario's full TOML text and the overrides it was flown with. From
these :func:`record_from_log` rebuilds the :class:`~sitl_formation.sim.record.FlightRecord`
the ground built (``GroundProcess.record``; both assemble it with
:func:`~sitl_formation.analysis.flightlog.assemble_record` from the same per-tick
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

It imports the codec, the tlog, the record and the scenario; never a transport, a process host or the command line.
"""

from __future__ import annotations

import json
import tomllib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from sitl_formation.analysis.flightlog import (
    EVENTS,
    LEGACY_TRUTH_FIELDS,
    SIM_COMPID,
    TLOG,
    TRUTH_FIELDS,
    assemble_record,
    from_legacy_truth,
)
from sitl_formation.config.load import scenario_from_dict
from sitl_formation.config.scenario import LeaderCommand, Scenario, with_commands
from sitl_formation.errors import MessageError, ScenarioError
from sitl_formation.messages.codec import Decoder, TruthDecoded
from sitl_formation.messages.sim import TickOrder
from sitl_formation.messages.tlog import read_tlog
from sitl_formation.sim.record import FlightRecord, LinkEvent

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


def scenario_of_run(run_dir: Path) -> Scenario:
    """The scenario a run flies (its overrides applied), from its ``events.jsonl``'s start event alone: what a
    tool needs of a flight under way (its tlog is still being written); :class:`LogError` if unreadable."""
    events = _read_events(Path(run_dir) / EVENTS)
    start = next((e for e in events if e.get("event") == "start"), None)
    if start is None or not isinstance(start.get("scenario_toml"), str):
        raise LogError(Path(run_dir) / EVENTS, "no start event with the scenario (has the flight started?)")
    return _scenario(FlightLog(Path(run_dir), start, events, {}, {}))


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
            if len(got) != 1 or len(got[0].values) not in (len(TRUTH_FIELDS), len(LEGACY_TRUTH_FIELDS)):
                bad += 1
                first_bad = i if first_bad is None else first_bad
                continue
            values = got[0].values
            if len(values) == len(LEGACY_TRUTH_FIELDS):  # a log from before slots could change
                values = from_legacy_truth(values)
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


def _orders(log: FlightLog) -> list[LeaderCommand]:
    """The orders ground stations gave in flight (``order`` events), as the commands they were: at their ticks."""
    out = []
    for e in log.events:
        if e.get("event") == "order":
            try:
                o = TickOrder.from_json(
                    {k: v for k, v in e.items() if k not in ("event", "wall_time", "t_s", "source")}, ""
                )
            except MessageError as err:
                raise ValueError(f"an order event: {err}") from None
            out.append(LeaderCommand(float(e["t_s"]), o.order, o.sysid if o.order.command == "slot" else None))
    return out


def record_of(log: FlightLog) -> FlightRecord:
    """GroundProcess.record, on the truth frames instead of the vehicles' tick-done messages (both go
    through :func:`~sitl_formation.analysis.flightlog.assemble_record`)."""
    sc = _scenario(log)
    try:
        lost = _lost(log)
        sc = with_commands(sc, _orders(log))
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
        raise LogError(log.run_dir / EVENTS, f"corrupt: a link, order, vehicle_lost/back or end event: {e!r}") from None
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
    return record_of(read_flight_log(Path(run_dir)))


def summary_of(log: FlightLog, record: FlightRecord) -> dict[str, Any]:
    from sitl_formation.analysis.metrics import summarize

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
    return summary_of(log, record_of(log))
