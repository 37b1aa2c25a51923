"""Flights as experiments: a flight and its communication-based twin, seeds compared, run folders.

A run folder holds ``summary.json``, ``table1.md`` / ``table1.json`` and the
figures. Its Table I pairs the flight with its twin: the same scenario and seed
with every link fault removed (communication-based), flown in process. A flight
without a link failure before its end has no Table I (:func:`table1_reason`
says why, and the commands print it); its folder then holds no table1 files.

``compare`` (and :mod:`.sweep`) fly each seed's pair in process and split the twin's cost at the flight's
failure, and replay every solver call of both flights for the computation-time ratio (:mod:`.replay`).

It imports the simulator, the record, the scenario and the other analysis modules; never a transport, a process host or the command line.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

from sitl_formation.analysis.figures import write_all
from sitl_formation.analysis.metrics import first_kill_s, summarize
from sitl_formation.analysis.replay import DEFAULT_REPEATS, ReplayTimes, replay_table
from sitl_formation.analysis.report import format_table1, table1, table1_unavailable
from sitl_formation.config.scenario import Scenario
from sitl_formation.names import SOLVERS
from sitl_formation.sim.record import FlightRecord

if TYPE_CHECKING:
    from sitl_formation.sim.simulate import SolveCall

Progress = Callable[[int, int], None]


def comm_twin(scenario: Scenario, end_s: float | None = None) -> Scenario:
    """The same flight with the link kept for the whole flight (no faults); with ``end_s``, flown only that
    far (to the tick), so that a flight stopped before its end is judged against the same stretch of time."""
    twin = scenario.with_faults(())
    if end_s is None or end_s >= scenario.duration_s:
        return twin
    ticks = max(1, round(end_s / scenario.ts_s))
    return dataclasses.replace(twin, duration_s=ticks * scenario.ts_s)


def fly(
    scenario: Scenario,
    solver: str | None = None,
    progress: Progress | None = None,
    *,
    failure_s: float | None = None,
    solve_calls: list[SolveCall] | None = None,
) -> tuple[FlightRecord, dict[str, Any]]:
    """Fly ``scenario`` in process: its record and summary (its cost split at ``failure_s``, None: at its
    own first kill); every solver call appended to ``solve_calls`` when it is given."""
    from sitl_formation.sim.simulate import simulate  # numba: only when a flight is flown in process

    record = simulate(scenario, solver=solver, progress=progress, solve_calls=solve_calls)
    return record, summarize(record, failure_s=failure_s)


@dataclass(frozen=True)
class PairResult:
    """One seed's pair of flights: the summaries (the twin's cost split at the flight's failure), the records,
    and the replayed solver timing (None unless asked for)."""

    comm: dict[str, Any]
    sensor: dict[str, Any]
    comm_record: FlightRecord
    sensor_record: FlightRecord
    replay: ReplayTimes | None


def fly_pair(
    scenario: Scenario,
    solver: str | None = None,
    progress: Progress | None = None,
    repeats: int = 0,
) -> PairResult:
    """``scenario`` flown sensor-based (its faults) and as its communication-based twin, the twin's cost
    split at the flight's first kill; with ``repeats`` >= 1 every solver call of both replayed
    (:func:`~sitl_formation.analysis.replay.replay_pair`). ``progress(k, n)`` over both flights."""
    from sitl_formation.analysis.replay import replay_pair

    def half(base: int) -> Progress | None:
        if progress is None:
            return None
        report = progress
        return lambda k, n: report(base * n + k, 2 * n)

    comm_calls: list[SolveCall] | None = [] if repeats > 0 else None
    sensor_calls: list[SolveCall] | None = [] if repeats > 0 else None
    sensor_record, sensor = fly(scenario, solver, half(0), solve_calls=sensor_calls)
    comm_record, comm = fly(
        comm_twin(scenario), solver, half(1), failure_s=first_kill_s(sensor_record), solve_calls=comm_calls
    )
    timing = None
    if comm_calls is not None and sensor_calls is not None:
        timing = replay_pair(comm_calls, sensor_calls, repeats)
    return PairResult(comm, sensor, comm_record, sensor_record, timing)


def write_json(path: Path, data: Any) -> None:
    path.write_text(json.dumps(data, indent=2) + "\n")


def table1_reason(record: FlightRecord, planned: Sequence[tuple[float, str]] = ()) -> str | None:
    """Why ``record`` gets no Table I (one line, for the terminal), or None: see :func:`report.table1_unavailable`.

    ``planned``: the scenario file's own faults as (t_s, action) (:func:`file_faults`), so that the line
    can name the failure a shortened flight ended before.
    """
    end_s = float(record.t_s[-1]) + record.scenario.ts_s if record.t_s.size else 0.0
    runtime = [(e.time_ms / 1000.0, e.action) for e in record.link_events]
    return table1_unavailable(record.scenario, end_s, runtime + list(planned))


def file_faults(scenario_toml: str, source: str, overrides: Mapping[str, Any]) -> list[tuple[float, str]]:
    """The faults, as (t_s, action), of a scenario's text under ``overrides`` but its own duration: with those
    a shorter ``duration_s`` dropped. Empty if the text does not load."""
    import tomllib

    from sitl_formation.config.load import scenario_from_dict
    from sitl_formation.errors import ScenarioError

    try:
        sc = scenario_from_dict(
            tomllib.loads(scenario_toml), source, {k: v for k, v in overrides.items() if k != "duration_s"}
        )
    except (tomllib.TOMLDecodeError, ScenarioError, ValueError):
        return []
    return [(f.at_s, f.action) for f in sc.faults]


def write_run_folder(
    out: Path,
    record: FlightRecord,
    summary: dict[str, Any],
    twin_summary: dict[str, Any] | None,
    *,
    figures: bool = True,
) -> dict[str, Any] | None:
    """Write summary.json, the figures (unless ``figures`` is False), and Table I (when a twin is given and
    the flight had a link failure before its end, see :func:`table1_reason`). Returns Table I. A folder
    without a Table I keeps no table1.md / table1.json from an earlier flight."""
    out.mkdir(parents=True, exist_ok=True)
    write_json(out / "summary.json", summary)
    if figures:
        write_all(record, out)
    if twin_summary is None or table1_reason(record) is not None:
        for name in ("table1.md", "table1.json"):
            (out / name).unlink(missing_ok=True)
        return None
    t1 = table1([(twin_summary, summary)])
    (out / "table1.md").write_text(format_table1(t1))
    write_json(out / "table1.json", t1)
    return t1


def fly_seeds(
    scenario: Scenario,
    seeds: Sequence[int],
    solver: str | None = None,
    progress: Progress | None = None,
    *,
    timing_solvers: Sequence[str] = SOLVERS,
    repeats: int = DEFAULT_REPEATS,
) -> tuple[list[tuple[dict[str, Any], dict[str, Any]]], dict[str, Any] | None]:
    """Each seed's pair with ``solver`` (comm, sensor summaries), and the replayed timing
    (:func:`~sitl_formation.analysis.replay.replay_table`) for each of ``timing_solvers``: flown again for
    the solvers other than ``solver``; none, or ``repeats`` 0: no replay (None)."""
    reason = table1_unavailable(scenario, scenario.duration_s)
    if reason is not None:
        raise ValueError(f"{scenario.source}: {reason}")
    main = solver or scenario.control.solver
    timed = list(dict.fromkeys(timing_solvers)) if repeats > 0 else []
    flown = [main] + [s for s in timed if s != main]
    pairs = []
    replays: dict[str, list[ReplayTimes]] = {s: [] for s in timed}
    total = len(flown) * len(seeds)
    done = 0
    for seed in seeds:
        sc = dataclasses.replace(scenario, seed=int(seed))
        for sv in flown:

            def prog(k: int, n: int, base: int = done) -> None:
                if progress is not None:
                    progress(base * n + k, total * n)

            pair = fly_pair(sc, sv, prog, repeats if sv in replays else 0)
            if sv == main:
                pairs.append((pair.comm, pair.sensor))
            if pair.replay is not None:
                replays[sv].append(pair.replay)
            done += 1
    return pairs, (replay_table(replays) if replays else None)


def compare(
    scenario: Scenario, seeds: Sequence[int], solver: str | None = None, progress: Progress | None = None
) -> dict[str, Any]:
    """Table I over ``seeds``: each seed flown communication-based and sensor-based with ``solver``, and,
    for the computation-time ratio, every solver call of both flights replayed for newton and costate
    (:func:`fly_seeds`)."""
    return table1(*fly_seeds(scenario, seeds, solver, progress))
