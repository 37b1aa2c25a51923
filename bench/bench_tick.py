"""Where a lockstep tick goes: the CPU each process of the paper flight spends a tick, against the wall time.

    python -m bench --only bench_tick [--quick]      (or: python bench/bench_tick.py [--quick])

One ``sitl-formation run paper`` (lockstep, no twin) per transport and repetition; the processes' CPU
(``/proc/PID/stat``: user + system, every thread: the flight loop, the receive threads, Zenoh's worker) is read
when the ground's ``events.jsonl`` says ``start`` and again at ``end``, so that start-up and the run folder are
left out. A line per transport, medians over the repetitions:

* ``wall_ms_per_tick``: the flight's wall time over its 1500 ticks;
* ``cpu_ms_per_tick``: each process's CPU a tick (``ground``, ``vehicle-N``), and ``cpu_ms_per_tick_total``;
* ``busy_share``: that total over the wall time and the machine's cores: near 1, the flight is CPU-bound (a cut
  of CPU is a cut of wall time); well below, it waits on hops and wake-ups;
* ``simulate_ms_per_tick``: ``simulate`` of the same flight in this process (the numerics alone, one core),
  measured just before each flight; ``crossing_cpu_ms_per_tick``: the total less that, what crossing processes
  costs a tick (messages encoded, sealed, sent, received, opened, decoded, logged).

Same-window comparisons only: this machine drifts by up to 2x within the hour.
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

TICKS = 1500
"""The paper flight's ticks (150 s at 10 Hz)."""


def _cpu_s(pids: dict[str, int]) -> dict[str, float]:
    tck = os.sysconf("SC_CLK_TCK")
    out = {}
    for name, pid in pids.items():
        try:
            fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        out[name] = (int(fields[11]) + int(fields[12])) / tck
    return out


def _events(out: Path) -> list[str]:
    try:
        return [json.loads(line)["event"] for line in (out / "events.jsonl").read_text().splitlines()]
    except (OSError, ValueError, KeyError):
        return []  # not written yet, or a line being written


def _until(out: Path, event: str, proc: subprocess.Popen[bytes], timeout_s: float = 300.0) -> None:
    deadline = time.monotonic() + timeout_s
    while event not in _events(out):
        if proc.poll() is not None or time.monotonic() > deadline:
            raise RuntimeError(f"the flight ended (or hung) before its {event!r} event (rc {proc.returncode})")
        time.sleep(0.01)


def _fly(out: Path, transport: str) -> dict[str, Any]:
    cmd = [sys.executable, "-m", "sitl_formation", "run", "paper", "--transport", transport]
    cmd += ["--no-twin", "--no-figures", "--no-progress", "--out", str(out)]
    proc = subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, start_new_session=True)
    try:
        _until(out, "start", proc)
        pids = {k: v for k, v in json.loads((out / "logs" / "processes.json").read_text()).items() if k != "router"}
        cpu0, wall0 = _cpu_s(pids), time.monotonic()
        _until(out, "end", proc)
        cpu1, wall1 = _cpu_s(pids), time.monotonic()
    finally:
        proc.wait(timeout=120)
    per = {k: (cpu1[k] - cpu0[k]) / TICKS * 1e3 for k in cpu1 if k in cpu0}
    return {"wall": (wall1 - wall0) / TICKS * 1e3, "cpu": per}


def _simulate_ms(sc: Any) -> float:
    from sitl_formation.sim.simulate import simulate

    t0 = time.perf_counter()
    simulate(sc)
    return (time.perf_counter() - t0) / TICKS * 1e3


def run(quick: bool = False) -> list[dict[str, Any]]:
    from sitl_formation.brain.warmup import warmup
    from sitl_formation.config.load import load_scenario

    warmup()
    sc = load_scenario("paper")
    reps = 1 if quick else 3
    cores = os.cpu_count() or 1
    lines = []
    with tempfile.TemporaryDirectory() as tmp:
        for transport in ("zenoh", "udp"):
            flights, refs = [], []
            for i in range(reps):
                refs.append(_simulate_ms(sc))
                flights.append(_fly(Path(tmp) / f"{transport}-{i}", transport))
            names = sorted(flights[0]["cpu"], key=lambda n: (n != "ground", len(n), n))
            cpu = {n: round(statistics.median(f["cpu"][n] for f in flights), 3) for n in names}
            total = statistics.median(sum(f["cpu"].values()) for f in flights)
            wall = statistics.median(f["wall"] for f in flights)
            ref = statistics.median(refs)
            lines.append(
                {
                    "bench": "tick_cpu",
                    "transport": transport,
                    "runs": reps,
                    "wall_ms_per_tick": round(wall, 3),
                    "cpu_ms_per_tick": cpu,
                    "cpu_ms_per_tick_total": round(total, 3),
                    "busy_share": round(total / (wall * cores), 3),
                    "simulate_ms_per_tick": round(ref, 3),
                    "crossing_cpu_ms_per_tick": round(total - ref, 3),
                    "cores": cores,
                }
            )
    return lines


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line))
