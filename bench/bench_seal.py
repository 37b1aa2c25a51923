"""What sealing the sim plane costs a lockstep tick, against the paper flight's own tick in the same run.

A lockstep tick of the paper flight carries, on the sim plane, one tick from the ground to the three vehicles
and a tick-done from each back. Sealing adds, per tick: the ground seals the tick and opens three tick-done
messages; each vehicle opens the tick and seals its tick-done. ``seal_us_per_tick_median`` is all of that
done one after the other in this process (an upper bound: in the flight the vehicles' parts run in parallel
on their own processes), on messages of the sizes a paper flight sends, median of repeated batches.

The reference, in the same run: the paper lockstep flight over Zenoh (``sitl-formation run``, no twin),
whose ``wall_time_s`` over its ticks is ``flight_us_per_tick_median`` (seals included). ``slowdown_share``
is the seals over the rest of the tick: how much slower the flight is for its seals, at most, than the same
flight unsealed. Target: at most 5 %.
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

N_VEHICLES = 3


def _messages() -> tuple[bytes, bytes]:
    """A tick and a tick-done as the paper flight sends them (three truth rows, a wingman's figures)."""
    from sitl_formation.messages.sim import Tick, TickDone, TruthRow
    from sitl_formation.messages.types import ModeChange

    rows = tuple(TruthRow(s, (25.123456789, 0.0123456789, 1234.56789012, -87.6543210987), True) for s in (1, 2, 3))
    tick = Tick(1234, 123400, (1, 2, 3), (), rows).encode()
    x = (25.123456789, 0.0123456789, 1234.56789012, -87.6543210987)
    done = TickDone(
        2,
        1234,
        x,
        x,
        x,
        (0.123456789, -0.0123456789),
        (0.123456789, -0.0123456789),
        0.00123456,
        7,
        "comm",
        (ModeChange(123400, 2, 1, "comm"),),
        True,
        2,
    ).encode()
    return tick, done


def seal_us_per_tick(batches: int = 30, ticks: int = 2000) -> list[float]:
    """Per batch, the microseconds of one tick's seals and opens (see the module doc)."""
    from sitl_formation.messages.seal import Opener, Sealer
    from sitl_formation.messages.signing import PURPOSE_SIM, run_key

    key = run_key(os.urandom(32), "bench", PURPOSE_SIM)
    tick, done = _messages()
    ground = Sealer(key, 255)
    vehicles = [Sealer(key, s) for s in range(1, N_VEHICLES + 1)]
    ground_in = Opener(key)
    vehicles_in = [Opener(key) for _ in vehicles]
    out = []
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(ticks):
            sealed = ground.seal("sim/tick", tick)
            for opener, sealer in zip(vehicles_in, vehicles, strict=True):
                opener.open("sim/tick", sealed)
                ground_in.open("sim/done", sealer.seal("sim/done", done))
        out.append((time.perf_counter() - t0) / ticks * 1e6)
    return out


def _flight_us_per_tick(out: Path) -> float:
    subprocess.run(
        [sys.executable, "-m", "sitl_formation", "run", "paper", "--out", str(out), "--no-progress", "--no-twin"],
        check=True,
        capture_output=True,
        timeout=900,
        start_new_session=True,
    )
    s = json.loads((out / "summary.json").read_text())
    return float(s["wall_time_s"]) / int(s["ticks"]["issued"]) * 1e6


def run(quick: bool = False) -> list[dict[str, Any]]:
    from sitl_formation.brain.warmup import warmup

    warmup()
    reps = 1 if quick else 3
    seal = statistics.median(seal_us_per_tick(batches=10 if quick else 30))
    with tempfile.TemporaryDirectory() as tmp:
        flights = [_flight_us_per_tick(Path(tmp) / f"run-{i}") for i in range(reps)]
    flight = statistics.median(flights)
    return [
        {
            "bench": "sim_plane_seal",
            "scenario": "paper",
            "transport": "zenoh",
            "vehicles": N_VEHICLES,
            "runs": reps,
            "seal_us_per_tick_median": round(seal, 2),
            "flight_us_per_tick_median": round(flight, 1),
            "slowdown_share": round(seal / (flight - seal), 5),
            "target_slowdown_share": 0.05,
            "cores": os.cpu_count(),
        }
    ]


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line))
