"""The multi-process stack at scale: ``sitl-formation run`` of vee formations of 3, 10 and 20 UAVs.

Per size, in lockstep over UDP (and the 3-UAV one over Zenoh as well): start-up (launch until every process is
ready), the flight's real-time factor, and the memory of each process, sampled every 0.1 s while it flew:

* ``rss_mb``: the largest VmRSS seen (what ``top`` shows, and what the target is about). It counts every page
  mapped in the process, shared library pages included: most of a vehicle's file-backed part is numba's
  ``libllvmlite.so``, the same physical pages in every process.
* ``pss_mb``: Pss from ``/proc/PID/smaps_rollup`` at the last sample where every process of the run was alive
  (shared pages divided among the processes that map them: what the fleet really costs, per process).
* ``uss_mb``: Private_Clean + Private_Dirty at that sample (the memory only this process holds; what its exit
  would free).

Per process, then the median (and the max of RSS) over the vehicle processes. Targets (issue 5): 20 UAVs in
lockstep at a real-time factor >= 5; <= 150 MB RSS per vehicle process; start-up <= 1.5 s.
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

TARGET_RSS_MB = 150.0


def _mem_mb(pid: int) -> dict[str, float] | None:
    """``rss`` (VmRSS), ``pss`` and ``uss`` (Private_Clean + Private_Dirty) of ``pid``, MB; None once it is gone."""
    try:
        status = Path(f"/proc/{pid}/status").read_text()
        rollup = Path(f"/proc/{pid}/smaps_rollup").read_text()
    except OSError:
        return None
    kb: dict[str, int] = {}
    for line in status.splitlines() + rollup.splitlines():
        key, _, rest = line.partition(":")
        if key in ("VmRSS", "Pss", "Private_Clean", "Private_Dirty") and rest.split():
            kb[key] = int(rest.split()[0])
    if "VmRSS" not in kb or "Pss" not in kb:  # a zombie: no mappings left
        return None
    return {"rss": kb["VmRSS"] / 1024.0, "pss": kb["Pss"] / 1024.0,
            "uss": (kb.get("Private_Clean", 0) + kb.get("Private_Dirty", 0)) / 1024.0}


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def _fly(toml: Path, out: Path, duration_s: float, transport: str) -> dict[str, Any]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl_formation", "run", str(toml), "--transport", transport, "--duration",
         repr(duration_s), "--out", str(out), "--no-progress", "--no-twin"],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True,
    )
    rss: dict[str, float] = {}
    shared: dict[str, dict[str, float]] = {}  # pss, uss at the last sample with every process alive
    while proc.poll() is None:
        try:
            kids = json.loads((out / "logs" / "processes.json").read_text())
        except (OSError, ValueError):
            kids = {}
        now = {name: _mem_mb(pid) for name, pid in kids.items()}
        for name, m in now.items():
            if m is not None:
                rss[name] = max(rss.get(name, 0.0), m["rss"])
        if now and all(m is not None for m in now.values()):
            shared = {name: m for name, m in now.items() if m is not None}
        time.sleep(0.1)
    summary = json.loads((out / "summary.json").read_text())
    names = sorted(rss, key=lambda n: (n != "ground", int(n.rpartition("-")[2]) if n[-1].isdigit() else 0))
    vehicles = [n for n in names if n.startswith("vehicle-")]
    v_rss = [rss[n] for n in vehicles]
    return {
        "startup_s": json.loads((out / "logs" / "launch.json").read_text())["startup_s"],
        "flight_s": summary["wall_time_s"],
        "real_time_factor": duration_s / summary["wall_time_s"],
        "vehicle_rss_mb_max": max(v_rss) if v_rss else None,
        "vehicle_rss_mb_median": _median(v_rss),
        "vehicle_pss_mb_median": _median([shared[n]["pss"] for n in vehicles if n in shared]),
        "vehicle_uss_mb_median": _median([shared[n]["uss"] for n in vehicles if n in shared]),
        "ground_rss_mb": rss.get("ground"),
        "ground_pss_mb": shared["ground"]["pss"] if "ground" in shared else None,
        "rss_mb": {n: round(rss[n], 1) for n in names},
        "pss_mb": {n: round(shared[n]["pss"], 1) for n in names if n in shared},
        "uss_mb": {n: round(shared[n]["uss"], 1) for n in names if n in shared},
        "vehicle_rss_ok": bool(v_rss) and max(v_rss) <= TARGET_RSS_MB,
    }


def run(quick: bool = False) -> list[dict[str, Any]]:
    base, _ = scenario_text("vee-10")
    duration = 10.0 if quick else 30.0
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        for wingmen, transport in ((2, "udp"), (2, "zenoh"), (9, "udp"), (19, "udp")):
            toml = Path(tmp) / f"vee-{wingmen + 1}.toml"
            toml.write_text(base.replace("wingmen = 9", f"wingmen = {wingmen}", 1))
            r = _fly(toml, Path(tmp) / f"out-{wingmen}-{transport}", duration, transport)
            lines.append({"bench": "run_scale_lockstep", "transport": transport, "vehicles": wingmen + 1,
                          "sim_duration_s": duration, **{k: (round(v, 3) if isinstance(v, float) else v)
                                                         for k, v in r.items()},
                          "target_rtf_20": 5.0, "target_rss_mb": TARGET_RSS_MB, "target_startup_s": 1.5,
                          "cores": os.cpu_count()})
    return lines


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line))
