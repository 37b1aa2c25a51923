"""The first command a user runs: ``sitl-formation run`` with its default flags, cold and warm.

Cold: numba's cache empty (a fresh ``NUMBA_CACHE_DIR``), as on a fresh clone, so the run
first compiles the kernels (:mod:`sitl_formation.launch.precompile`) and then flies the paper
scenario with its communication-based twin. Warm: the same command again with the cache
the cold run left. ``compile_s`` is what the run itself said compiling took. Target:
the cold first run completes in at most 60 s on 2 cores.
"""

from __future__ import annotations

import json
import os
import re
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any


def _run(out: Path, env: dict[str, str]) -> tuple[float, str]:
    t0 = time.perf_counter()
    done = subprocess.run(
        [sys.executable, "-m", "sitl_formation", "run", "--out", str(out), "--no-progress"],
        capture_output=True,
        text=True,
        timeout=900,
        env=env,
        start_new_session=True,
    )
    wall = time.perf_counter() - t0
    if done.returncode != 0:
        raise RuntimeError(f"sitl-formation run exited {done.returncode}:\n{done.stderr[-2000:]}")
    return wall, done.stderr


def run(quick: bool = False) -> list[dict[str, Any]]:
    with tempfile.TemporaryDirectory() as tmp:
        env = {**os.environ, "NUMBA_CACHE_DIR": str(Path(tmp) / "numba-cache")}
        cold_s, cold_err = _run(Path(tmp) / "cold", env)
        warm_s, warm_err = _run(Path(tmp) / "warm", env)
    m = re.search(r"kernels compiled in (\d+(?:\.\d+)?) s", cold_err)
    return [
        {
            "bench": "run_cold_start",
            "scenario": "paper",
            "flags": "defaults (lockstep, zenoh, twin)",
            "cold_wall_s": round(cold_s, 3),
            "warm_wall_s": round(warm_s, 3),
            "compile_s": float(m.group(1)) if m else None,
            "cold_said_compiling": "compiling the numba kernels" in cold_err,
            "warm_said_compiling": "compiling the numba kernels" in warm_err,
            "cold_over_warm": round(cold_s / warm_s, 3),
            "target_cold_wall_s": 60.0,
            "cores": os.cpu_count(),
        }
    ]


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line))
