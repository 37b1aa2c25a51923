"""The run folder the ground leaves at the end: ``summary.json``, Table I against the twin, figures, logs.

Given the flight's record and its ``summary.json`` (built by :mod:`ground.summary`), it flies the
communication-based twin in process when the flight had a link failure before its end (and logs it on the
flight's time axis under ``twin/``), writes the run folder
(:func:`~sitl_formation.analysis.experiment.write_run_folder`) and splits the tlog by vehicle. The analysis
(matplotlib, scipy) is imported only when it writes. It imports the analysis and the tlog helpers, never a
transport, the supervisor or the flight's live parts.
"""

from __future__ import annotations

import sys
from collections.abc import Mapping
from pathlib import Path
from typing import Any

from ground.config import GroundConfig
from sitl_formation.messages.tlog import BY_VEHICLE, split_by_sysid
from sitl_formation.sim.record import FlightRecord


def write_outputs(
    cfg: GroundConfig, record: FlightRecord, summary: Mapping[str, Any], epoch_us: int | None, tlog: Path | None
) -> None:
    """Write the run folder ``cfg.out`` of a flight (``record``, ``summary``: its ``summary.json``) whose
    tlog is ``tlog`` (None: none) and whose wall-clock start is ``epoch_us``."""
    from sitl_formation.analysis.experiment import comm_twin, file_faults, fly, table1_reason, write_run_folder
    from sitl_formation.analysis.logwrite import write_flight_log

    sc = record.scenario  # the scenario as flown: a ground station's orders are among its commands
    twin = None
    no_table1 = table1_reason(record, file_faults(cfg.scenario_toml, sc.source, cfg.overrides))
    # no link failure before the end: no Table I, so no twin either
    if no_table1 is not None:
        print(f"ground: {no_table1}", flush=True)
    if cfg.twin and no_table1 is None and not cfg.attach:  # the communication-based twin, in process, with its own log
        # a flight stopped early is judged against its twin over the same stretch of time
        end_s = None if summary["completed"] else float(record.t_s[-1]) + sc.ts_s
        twin_record, twin = fly(comm_twin(sc, end_s), cfg.solver)
        write_flight_log(
            twin_record, cfg.out / "twin", cfg.scenario_toml, cfg.overrides, twin_record.solver, epoch_us=epoch_us
        )  # on the flight's time axis
    write_run_folder(cfg.out, record, dict(summary), twin, figures=cfg.figures)
    if tlog is not None:  # one log per vehicle, for the tools that take a log for one vehicle
        try:
            split_by_sysid(tlog, cfg.out / BY_VEHICLE)
        except (OSError, ValueError) as e:
            print(f"ground: {BY_VEHICLE}/ not written: {e}", file=sys.stderr, flush=True)
