"""Wall time of ``simulate`` against the formation's size: 3 (paper), 10 (vee-10), 20, 50 (vee-50) UAVs.

Everything flies in one process (``sitl_formation.sim.simulate``), one vehicle after
the other each tick, so the cost should grow about linearly with the number of
vehicles (every brain solves its own NMPTC) plus the radar tracker banks (each
vehicle tracks every other one in range: quadratic). The 20-UAV formation is
vee-10's file with ``formation.wingmen = 19``.

``python -m bench.bench_scale [--quick]``: one JSON object per line. Quick flies
20 s of each scenario; the full run flies each scenario's own duration.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from typing import Any

import numpy as np

from sitl_formation.brain.warmup import warmup
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import Scenario
from sitl_formation.sim.simulate import simulate

QUICK_DURATION_S = 20.0

SIZES: list[tuple[str, str, dict[str, object]]] = [
    # (label, packaged scenario, overrides)
    ("paper", "paper", {}),
    ("vee-10", "vee-10", {}),
    ("vee-20", "vee-10", {"formation.wingmen": 19}),
    ("vee-50", "vee-50", {}),
]


def _scenario(name: str, overrides: dict[str, object], quick: bool) -> Scenario:
    over = dict(overrides)
    if quick:
        over["duration_s"] = QUICK_DURATION_S
    return load_scenario(name, overrides=over)


def run(quick: bool = False) -> list[dict[str, Any]]:
    warmup()
    lines: list[dict[str, Any]] = []
    for label, name, overrides in SIZES:
        sc = _scenario(name, overrides, quick)
        n_vehicles = len(sc.vehicles)
        reps = 1 if quick or n_vehicles > 10 else 3
        walls: list[float] = []
        solve_s = 0.0
        solves = 0
        iterations = 0
        for _ in range(reps):
            t0 = time.perf_counter()
            record = simulate(sc)
            walls.append(time.perf_counter() - t0)
            solve_s = sum(float(np.sum(tr.solve_time_s)) for tr in record.vehicles.values())
            solves = sum(tr.solve_time_s.size for tr in record.vehicles.values())
            iterations = sum(int(np.sum(tr.iterations)) for tr in record.vehicles.values())
        wall = statistics.median(walls)
        ticks = sc.n_steps
        lines.append(
            {
                "bench": "simulate_scale",
                "scenario": label,
                "source": sc.source + (f" {overrides}" if overrides else ""),
                "vehicles": n_vehicles,
                "sim_duration_s": sc.duration_s,
                "ticks": ticks,
                "runs": reps,
                "wall_s_median": round(wall, 3),
                "wall_s_min": round(min(walls), 3),
                "real_time_factor": round(sc.duration_s / wall, 2),
                "tick_ms_per_vehicle": round(1000.0 * wall / (ticks * n_vehicles), 4),
                "solve_ms_per_vehicle_tick": round(1000.0 * solve_s / solves, 4),
                "solver_share_of_wall": round(solve_s / wall, 3),
                "iterations_per_solve": round(iterations / solves, 2),
                "cores": os.cpu_count(),
            }
        )
    return lines


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line), flush=True)
