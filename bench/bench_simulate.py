"""Wall time of ``simulate`` on the paper scenario (150 s, 3 UAVs), and of its twin pair.

Target (issue 2): the whole 150-s paper scenario in ``simulate`` <= 3 s.

``simulate_paper`` also gives ``us_per_vehicle_tick`` (the median wall time over the
1500 ticks times 3 vehicles: each vehicle's brain step, plant step and sensors, plus
the in-process bus) and ``cpu_s_median`` (this thread's CPU time, less sensitive to
other load on the machine). ``warmup_fresh_process``: a new interpreter importing
``sitl_formation.brain.warmup`` and calling ``warmup()`` with numba's cache warm, as a UAV
process does at start-up (median of 3).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import time
from typing import Any

from sitl_formation.analysis.experiment import comm_twin
from sitl_formation.brain.warmup import warmup
from sitl_formation.config.load import load_scenario
from sitl_formation.sim.simulate import simulate


def run(quick: bool = False) -> list[dict[str, Any]]:
    warmup()
    sc = load_scenario("paper")
    reps = 1 if quick else 3
    walls, cpus = [], []
    for _ in range(reps):
        t0, c0 = time.perf_counter(), time.thread_time()
        simulate(sc)
        walls.append(time.perf_counter() - t0)
        cpus.append(time.thread_time() - c0)
    twin = []
    for _ in range(reps):
        t0 = time.perf_counter()
        simulate(sc)
        simulate(comm_twin(sc))
        twin.append(time.perf_counter() - t0)
    med = statistics.median(walls)
    return [
        {
            "bench": "simulate_paper",
            "scenario": "paper",
            "sim_duration_s": sc.duration_s,
            "vehicles": len(sc.vehicles),
            "runs": reps,
            "wall_s_median": round(med, 4),
            "wall_s_min": round(min(walls), 4),
            "cpu_s_median": round(statistics.median(cpus), 4),
            "us_per_vehicle_tick": round(1e6 * med / (sc.n_steps * len(sc.vehicles)), 1),
            "real_time_factor": round(sc.duration_s / med, 1),
            "target_wall_s": 3.0,
            "cores": os.cpu_count(),
        },
        {
            "bench": "simulate_paper_with_twin",
            "note": "flight plus its communication-based twin, as `sitl-formation simulate` flies for table1.md",
            "runs": reps,
            "wall_s_median": round(statistics.median(twin), 4),
            "cores": os.cpu_count(),
        },
        _warmup_fresh_process(3),
    ]


WARMUP_CHILD = """
import json, time
t0 = time.perf_counter()
from sitl_formation.brain.warmup import warmup
t1 = time.perf_counter()
warmup()
print(json.dumps([t1 - t0, time.perf_counter() - t1]))
"""


def _warmup_fresh_process(reps: int) -> dict[str, Any]:
    """Import and ``warmup()`` times of a fresh interpreter (the cache was filled by :func:`run`'s own warmup)."""
    import sitl_formation

    root = os.path.dirname(os.path.dirname(os.path.abspath(sitl_formation.__file__)))  # the package measured
    env = dict(os.environ)
    env["PYTHONPATH"] = root + os.pathsep + env.get("PYTHONPATH", "")
    imports, warms = [], []
    for _ in range(reps):
        out = subprocess.run([sys.executable, "-c", WARMUP_CHILD], env=env, capture_output=True, text=True, check=True)
        t_import, t_warm = json.loads(out.stdout.strip().splitlines()[-1])
        imports.append(t_import)
        warms.append(t_warm)
    return {
        "bench": "warmup_fresh_process",
        "runs": reps,
        "import_s_median": round(statistics.median(imports), 4),
        "warmup_s_median": round(statistics.median(warms), 4),
        "cores": os.cpu_count(),
    }


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line))
