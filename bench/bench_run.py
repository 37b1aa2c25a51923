"""The multi-process stack: ``sitl-formation run`` on the paper scenario.

* lockstep over Zenoh and over UDP: wall time of the whole 150-s flight with start-up
  (launch to exit, run folder included, no twin), and start-up alone (launch until
  every process said it is ready, from the run's logs/launch.json);
* real time over Zenoh: overrun share and the worst lateness of a tick.

Targets (issue 3): lockstep paper scenario <= 6 s wall, start-up <= 1.5 s, real
time <= 1 % overruns.

The reference, measured in the same run: before each flight, ``simulate`` flies the
same scenario in this process (one core, no I/O; ``reference_simulate_s_median``), and
``wall_over_reference`` is the median of each flight's wall time over the reference
just before it. This machine's speed drifts by up to 1.5x within an hour; the ratio
moves much less than either time, so it is what to compare across sessions, as long as
``simulate`` itself (the vehicle's brain it shares with the stack) did not get faster or
slower between them.
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _run(out: Path, *args: str) -> float:
    t0 = time.perf_counter()
    subprocess.run(
        [sys.executable, "-m", "sitl_formation", "run", *args, "--out", str(out), "--no-progress", "--no-twin"],
        check=True,
        capture_output=True,
        timeout=600,
        start_new_session=True,
    )
    return time.perf_counter() - t0


def _reference_s(sc: Any) -> float:
    from sitl_formation.sim.simulate import simulate

    t0 = time.perf_counter()
    simulate(sc)
    return time.perf_counter() - t0


def run(quick: bool = False) -> list[dict[str, Any]]:
    from sitl_formation.brain.warmup import warmup
    from sitl_formation.config.load import load_scenario

    warmup()
    sc = load_scenario("paper")
    lines = []
    reps = 1 if quick else 3
    with tempfile.TemporaryDirectory() as tmp:
        for transport in ("zenoh", "udp"):
            walls, startups, flights, refs = [], [], [], []
            for i in range(reps):
                out = Path(tmp) / f"{transport}-{i}"
                refs.append(_reference_s(sc))
                walls.append(_run(out, "paper", "--transport", transport))
                startups.append(json.loads((out / "logs" / "launch.json").read_text())["startup_s"])
                flights.append(json.loads((out / "summary.json").read_text())["wall_time_s"])
            lines.append(
                {
                    "bench": "run_paper_lockstep",
                    "transport": transport,
                    "sim_duration_s": 150.0,
                    "runs": reps,
                    "wall_s_median": round(statistics.median(walls), 3),
                    "startup_s_median": round(statistics.median(startups), 3),
                    "flight_s_median": round(statistics.median(flights), 3),
                    "reference_simulate_s_median": round(statistics.median(refs), 3),
                    "wall_over_reference": round(statistics.median(w / r for w, r in zip(walls, refs, strict=True)), 3),
                    "target_wall_s": 6.0,
                    "target_startup_s": 1.5,
                    "cores": os.cpu_count(),
                }
            )
        duration = "20" if quick else "60"
        out = Path(tmp) / "realtime"
        _run(out, "paper", "--clock", "realtime", "--duration", duration)
        s = json.loads((out / "summary.json").read_text())
        lines.append(
            {
                "bench": "run_paper_realtime",
                "transport": "zenoh",
                "sim_duration_s": float(duration),
                "ticks": s["ticks"]["issued"],
                "overruns": s["ticks"]["overruns"],
                "overrun_share": round(s["ticks"]["overrun_share"], 4),
                "worst_late_ms": s["ticks"].get("worst_late_ms"),
                "target_overrun_share": 0.01,
                "cores": os.cpu_count(),
            }
        )
    return lines


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line))
