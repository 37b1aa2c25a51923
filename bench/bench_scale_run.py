"""The multi-process stack at scale: ``sitl-formation run`` of vee formations of 3, 10 and 20 UAVs.

Per size, in lockstep over UDP: start-up (launch until every process is ready), the
flight's real-time factor, and the resident memory of each vehicle process (the
largest VmRSS seen while it flew). Targets (issue 5): 20 UAVs in lockstep at a
real-time factor >= 5; <= 150 MB per vehicle process; start-up <= 1.5 s.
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

from sitl_formation.scenario import scenario_text


def _rss_mb(pid: int) -> float | None:
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        return None
    return None


def _fly(toml: Path, out: Path, duration_s: float) -> dict[str, Any]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_formation", "run", str(toml), "--transport", "udp", "--duration",
         repr(duration_s), "--out", str(out), "--no-progress", "--no-twin"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )
    peak: dict[str, float] = {}
    while proc.poll() is None:
        try:
            kids = json.loads((out / "logs" / "processes.json").read_text())
        except (OSError, ValueError):
            kids = {}
        for name, pid in kids.items():
            mb = _rss_mb(pid)
            if mb is not None:
                peak[name] = max(peak.get(name, 0.0), mb)
        time.sleep(0.2)
    summary = json.loads((out / "summary.json").read_text())
    vehicles = [mb for name, mb in peak.items() if name.startswith("vehicle-")]
    return {
        "startup_s": json.loads((out / "logs" / "launch.json").read_text())["startup_s"],
        "flight_s": summary["wall_time_s"],
        "real_time_factor": duration_s / summary["wall_time_s"],
        "vehicle_rss_mb_max": max(vehicles) if vehicles else None,
        "vehicle_rss_mb_median": statistics.median(vehicles) if vehicles else None,
        "ground_rss_mb": peak.get("ground"),
    }


def run(quick: bool = False) -> list[dict[str, Any]]:
    base, _ = scenario_text("vee-10")
    duration = 10.0 if quick else 30.0
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        for wingmen in (2, 9, 19):
            toml = Path(tmp) / f"vee-{wingmen + 1}.toml"
            toml.write_text(base.replace("wingmen = 9", f"wingmen = {wingmen}", 1))
            r = _fly(toml, Path(tmp) / f"out-{wingmen}", duration)
            lines.append({"bench": "run_scale_lockstep", "transport": "udp", "vehicles": wingmen + 1,
                          "sim_duration_s": duration, **{k: (round(v, 3) if isinstance(v, float) else v)
                                                         for k, v in r.items()},
                          "target_rtf_20": 5.0, "target_rss_mb": 150.0, "target_startup_s": 1.5,
                          "cores": os.cpu_count()})
    return lines


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line))
