"""One-way v2v latency between two processes on localhost, per transport (zenoh, udp).

A child process (started with subprocess, never fork) publishes ~600-byte v2v
messages at a fixed rate, each stamped with ``time.monotonic_ns()`` at send;
the parent's handler subtracts the stamp from its own ``monotonic_ns()`` on
receipt. On Linux ``CLOCK_MONOTONIC`` is one clock for the whole system, so the
difference is the one-way latency as a handler sees it (transport, thread
hand-off, GIL), with no round-trip halving.

Target: p99 <= 2 ms.
"""

from __future__ import annotations

import json
import os
import statistics
import struct
import subprocess
import sys
import threading
import time
from pathlib import Path
from typing import Any

from sitl_formation.launch.launcher import free_tcp_port, free_udp_base
from sitl_formation.transport.udp_bus import UdpBus
from sitl_formation.transport.zenoh_bus import ZenohBus

REPO = Path(__file__).resolve().parents[1]
PAYLOAD_BYTES = 600
TARGET_P99_MS = 2.0
STAMP = struct.Struct(">Qi")  # send time (monotonic ns), sequence number

CHILD = r"""
import struct, sys, time
transport, run_id, where, n, rate_hz, size = sys.argv[1], sys.argv[2], sys.argv[3], *map(int, sys.argv[4:7])
STAMP = struct.Struct(">Qi")
if transport == "zenoh":
    from sitl_formation.transport.zenoh_bus import ZenohBus
    bus = ZenohBus(run_id, 2, connect=[where], connect_timeout_s=10)
    if not bus.wait_matched("v2v", 10):
        sys.exit("no subscriber")
else:
    from sitl_formation.transport.udp_bus import UdpBus
    bus = UdpBus(run_id, 2, base_port=int(where), sysids=[1, 2], planes=["v2v"])
print("READY", flush=True)
pad = bytes(size - STAMP.size)
period = 1.0 / rate_hz
start = time.monotonic()
for i in range(n):
    delay = start + i * period - time.monotonic()
    if delay > 0:
        time.sleep(delay)  # pacing the sender, not waiting for a delivery
    bus.publish("v2v", STAMP.pack(time.monotonic_ns(), i) + pad)
sys.stdin.read()
bus.close()
"""


def _measure(transport: str, n: int, rate_hz: int) -> dict[str, Any]:
    run_id = f"bench{os.getpid()}"
    lat_ns: list[int] = []
    seqs: list[int] = []
    done = threading.Event()

    def on_v2v(data: bytes) -> None:
        now = time.monotonic_ns()
        sent, seq = STAMP.unpack_from(data)
        lat_ns.append(now - sent)
        seqs.append(seq)
        if seq == n - 1:
            done.set()

    closers: list[Any] = []
    if transport == "zenoh":
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        bus: ZenohBus | UdpBus = ZenohBus(run_id, 1, listen=[endpoint])  # the parent is the rendezvous
        where = endpoint
    else:
        base = free_udp_base([1, 2])
        bus = UdpBus(run_id, 1, base_port=base, sysids=[1, 2], planes=["v2v"])
        where = str(base)
    closers.append(bus)
    bus.subscribe("v2v", on_v2v)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(REPO), os.environ.get("PYTHONPATH", "")])}
    proc = subprocess.Popen(
        [sys.executable, "-c", CHILD, transport, run_id, where, str(n), str(rate_hz), str(PAYLOAD_BYTES)],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env=env,
        start_new_session=True,
    )
    try:
        assert proc.stdout is not None
        line = proc.stdout.readline().strip()
        if line != "READY":
            raise RuntimeError(f"{transport} child failed to start: {line!r}")
        done.wait(n / rate_hz + 30)
    finally:
        assert proc.stdin is not None
        proc.stdin.close()
        try:
            proc.wait(timeout=10)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
        proc.stdout.close()  # type: ignore[union-attr]
        for c in closers:
            c.close()
    ms = sorted(x / 1e6 for x in lat_ns)
    p99 = ms[min(len(ms) - 1, int(0.99 * len(ms)))] if ms else float("nan")
    return {
        "bench": "transport_v2v_one_way_latency",
        "transport": transport,
        "processes": 2,
        "messages": n,
        "received": len(ms),
        "in_order": seqs == sorted(seqs),
        "payload_bytes": PAYLOAD_BYTES,
        "rate_hz": rate_hz,
        "one_way_ms_median": round(statistics.median(ms), 4) if ms else None,
        "one_way_ms_p99": round(p99, 4),
        "one_way_ms_max": round(ms[-1], 4) if ms else None,
        "target_p99_ms": TARGET_P99_MS,
        "meets_target": p99 <= TARGET_P99_MS,
        "clock": "time.monotonic_ns, system-wide on Linux",
        "cores": os.cpu_count(),
    }


def run(quick: bool = False) -> list[dict[str, Any]]:
    n, rate = (300, 100) if quick else (2000, 100)
    return [_measure(t, n, rate) for t in ("zenoh", "udp")]


if __name__ == "__main__":
    for row in run("--quick" in sys.argv):
        print(json.dumps(row), flush=True)
