"""Wall time of ``simulate`` on the paper scenario (150 s, 3 UAVs), and of its twin pair.

Target (issue 2): the whole 150-s paper scenario in ``simulate`` <= 3 s.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from typing import Any

from sitl_formation.control import warmup
from sitl_formation.experiment import comm_twin
from sitl_formation.scenario import load_scenario
from sitl_formation.simulate import simulate


def run(quick: bool = False) -> list[dict[str, Any]]:
    warmup()
    sc = load_scenario("paper")
    reps = 1 if quick else 3
    walls = []
    for _ in range(reps):
        t0 = time.perf_counter()
        simulate(sc)
        walls.append(time.perf_counter() - t0)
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
    ]


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line))
