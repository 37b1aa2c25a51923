"""Capacity: the CPU a vehicle and the ground need a tick, against the fleet's size, and what that says of hosts.

    python -m bench --only bench_capacity [--quick]      (or: python bench/bench_capacity.py [--quick])

A vehicle's tick costs its flight (the brain: own EKF, a radar track of every other vehicle, guidance, the
NMPTC solve with the separation term; the plant and sensors) and the v2v reports it receives, one bundle of
every other vehicle a tick: so its cost grows with the fleet, ``c(N) = flight(N) + (N - 1) (rx + decode)``,
and a fleet's with ``N c(N)``, about the square of its size. Measured here, in one process on this machine:

* ``flight_us(N)``: ``simulate`` of N UAVs (the paper's 3, vee-10, vee-10 with 19 and 49 wingmen; 20 s
  each, 10 s with ``--quick``), its wall time per vehicle and tick (one core; no transport);
* ``decode_us``: :meth:`Decoder.feed` of one signed report bundle (LOCAL_POSITION_NED, ATTITUDE, two plan
  parts), the receiver's cost of one peer's report;
* ``rx_us``: the receiving process's CPU per v2v message over Zenoh (a publisher in a child process, the
  receiver's inlet taking the messages; process CPU time over messages);
* ``ground_us``: the ground's CPU per vehicle and tick: a sealed tick-done and a signed telemetry bundle
  (the report and a HEARTBEAT) through :class:`~ground.process.GroundProcess`'s handlers (on the in-memory
  bus: what the transport costs the ground is ``rx_us`` a message more).

The line ``capacity`` derives, per fleet size (3, 10, 20, 50, 200; ``flight_us`` of 200 extrapolated by a
line through the measured sizes), the cores its vehicles need in real time at 10 Hz (``N 10 c(N)``), the
ground's core share (``N 10 (ground_us + 2 rx_us)``), the real-time factor a lockstep flight of N would
reach on this machine's cores if nothing idled (``lockstep_rtf_here``: to hold against ``bench_scale_run``'s
measured one), and how many hosts of 2, 4 and 8 cores carry the
vehicles with a third of each host's CPU left for the scheduler, the router and bursts (a join-up solves
several times longer than a tick in formation). What it leaves out: Zenoh's router (its own process, about
two messages a vehicle-tick more), Python's GIL between a process's threads, start-up.
"""

from __future__ import annotations

import json
import math
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

try:
    import sitl_formation  # noqa: F401
except ImportError:  # run from a checkout without installation
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from sitl_formation.brain.warmup import warmup
from sitl_formation.config.load import load_scenario
from sitl_formation.messages.codec import Decoder, Encoder
from sitl_formation.messages.types import PeerReport
from sitl_formation.sim.simulate import simulate

REPO = Path(__file__).resolve().parents[1]
SIZES: list[tuple[int, str, dict[str, object]]] = [
    (3, "paper", {}),
    (10, "vee-10", {}),
    (20, "vee-10", {"formation.wingmen": 19}),
    (50, "vee-50", {}),
]
FLEETS = (3, 10, 20, 50, 200)
HOST_CORES = (2, 4, 8)
HEADROOM = 2.0 / 3.0  # of a host's CPU the vehicles may take
TICK_HZ = 10.0
KEY = bytes(range(32))

CHILD = r"""
import sys, time
from sitl_formation.transport.zenoh_bus import ZenohBus
run_id, where, n, size = sys.argv[1], sys.argv[2], int(sys.argv[3]), int(sys.argv[4])
bus = ZenohBus(run_id, 7, connect=[where])
bus.wait_matched("v2v", 10.0)
payload = bytes(size)
time.sleep(0.2)
for i in range(n):
    bus.publish("v2v", payload)
    if i % 200 == 199:
        time.sleep(0.002)
time.sleep(0.5)
bus.close()
"""


def _flight_us(n: int, name: str, over: dict[str, object], duration_s: float) -> float:
    sc = load_scenario(name, overrides={**over, "duration_s": duration_s})
    t0 = time.perf_counter()
    simulate(sc)
    return (time.perf_counter() - t0) / (len(sc.vehicles) * sc.n_steps) * 1e6


def _decode_us(batches: int) -> tuple[float, int]:
    enc = Encoder(2, 1, KEY, link_id=2)
    report = PeerReport.make(2, 1000, np.array([25.0, 0.1, 100.0, -50.0]), np.full((50, 2), 0.3))
    bundle = enc.report(report)
    times = []
    for _ in range(batches):
        dec = Decoder(KEY, own_sysid=9)
        frames = [enc.report(PeerReport.make(2, 1000 + 100 * i, report.x, np.full((50, 2), 0.3))) for i in range(200)]
        t0 = time.perf_counter()
        for f in frames:
            dec.feed(f)
        times.append((time.perf_counter() - t0) / len(frames) * 1e6)
    return statistics.median(times), len(bundle)


def _rx_us(messages: int, size: int) -> float:
    from sitl_formation.launch.launcher import free_tcp_port
    from sitl_formation.transport.zenoh_bus import ZenohBus

    where = f"tcp/127.0.0.1:{free_tcp_port()}"
    bus = ZenohBus("capbench", 3, listen=[where])
    inlet = bus.inlet("v2v")
    child = subprocess.Popen([sys.executable, "-c", CHILD, "capbench", where, str(messages), str(size)], cwd=REPO)
    got = 0
    cpu0 = None
    deadline = time.monotonic() + 60.0
    try:
        while got < messages and time.monotonic() < deadline:
            batch = inlet.take(0.5)
            if batch and cpu0 is None:
                cpu0, first = time.process_time(), len(batch)
            got += len(batch)
        cpu = time.process_time() - (cpu0 or time.process_time())
    finally:
        child.wait(timeout=30)
        bus.close()
    return cpu / max(1, got - first) * 1e6 if cpu0 is not None else math.nan


def _ground_us(ticks: int) -> float:
    from ground.process import GroundConfig, GroundProcess
    from sitl_formation.host.procs import BusSpec
    from sitl_formation.messages.signing import PURPOSE_MAVLINK, PURPOSE_SIM, run_key
    from sitl_formation.messages.sim import TickDone, V2VCounts
    from sitl_formation.transport.local_bus import LocalNetwork
    from sitl_formation.transport.sealed import SealedBus

    sc = load_scenario("vee-50", overrides={"duration_s": ticks * 0.1 + 1.0})
    ids = [v.sysid for v in sc.vehicles]
    spec = BusSpec("zenoh", "capbench", tuple(ids))
    net = LocalNetwork()
    with tempfile.TemporaryDirectory() as out:
        g = GroundProcess(GroundConfig(sc, spec, Path(out), clock="realtime", key=KEY), lambda s, p: net.bus(s))
        g.log.open(None, Path(out) / "events.jsonl")
        g.connect()
        sim_key, mav_key = run_key(KEY, "capbench", PURPOSE_SIM), run_key(KEY, "capbench", PURPOSE_MAVLINK)
        sender = net.bus(254)  # one bus carries every vehicle's sealed messages: the ground's is the only other

        class Capture:
            sealed: list[tuple[str, bytes]] = []

            def publish(self, plane: str, data: bytes) -> None:
                self.sealed.append((plane, data))

        capture = Capture()
        buses = {s: SealedBus(capture, sim_key, s) for s in ids}  # type: ignore[arg-type]
        encs = {s: Encoder(s, 1, mav_key, link_id=s % 256) for s in ids}
        x = (25.0, 0.0, 0.0, 0.0)
        msgs = []
        for k in range(ticks):
            for s in ids:
                done = TickDone(s, k, x, x, x, (0.1, 0.0), (0.1, 0.0), 1e-3, 3, None if s == 1 else "radar",
                                published=True, delivered=len(ids) - 1, v2v=V2VCounts(k, k, 0))  # fmt: skip
                report = PeerReport.make(s, 100 * k, np.array(x), np.full((50, 2), 0.1))
                tlm = encs[s].report(report) + (encs[s].heartbeat(0) if k % 10 == 0 else b"")
                msgs.append((s, done.encode(), tlm))
        for s, done_bytes, tlm in msgs:
            buses[s].publish("sim/done", done_bytes)
            buses[s].publish("tlm", tlm)
        cpu0 = time.process_time()
        for plane, data in capture.sealed:
            sender.publish(plane, data)
        cpu = time.process_time() - cpu0
        g.log.close()
    return cpu / len(msgs) * 1e6


def run(quick: bool = False) -> list[dict[str, Any]]:
    warmup()
    duration = 10.0 if quick else 20.0
    flight = {n: _flight_us(n, name, over, duration) for n, name, over in SIZES}
    decode, bundle_bytes = _decode_us(3 if quick else 7)
    rx = statistics.median(_rx_us(5000 if quick else 20000, bundle_bytes) for _ in range(1 if quick else 3))
    ground = statistics.median(_ground_us(20 if quick else 40) for _ in range(1 if quick else 3))
    ns = np.array(sorted(flight), dtype=float)
    slope, intercept = np.polyfit(ns, [flight[int(n)] for n in ns], 1)
    lines: list[dict[str, Any]] = []
    for n in sorted(flight):
        lines.append({"bench": "capacity_flight", "vehicles": n, "flight_us_per_vehicle_tick": round(flight[n], 1)})
    lines.append({"bench": "capacity_v2v", "decode_us_per_bundle": round(decode, 2), "rx_us_per_message": round(rx, 2),
                  "bundle_bytes": bundle_bytes})  # fmt: skip
    lines.append({"bench": "capacity_ground", "ground_us_per_vehicle_tick": round(ground, 1)})
    from sitl_formation.launch.launcher import usable_cores

    cores_here = usable_cores()
    table = []
    for n in FLEETS:
        f = flight.get(n, intercept + slope * n)
        c_us = f + (n - 1) * (rx + decode)
        cores = n * TICK_HZ * c_us * 1e-6
        table.append(
            {
                "vehicles": n,
                "flight_us": round(f, 1),
                "extrapolated": n not in flight,
                "vehicle_tick_us": round(c_us, 1),
                "vehicle_cores": round(cores, 2),
                "vehicles_per_core": round(1e6 / (TICK_HZ * c_us), 1),
                "ground_core_share": round(n * TICK_HZ * (ground + 2 * rx) * 1e-6, 3),
                # lockstep on this machine's cores: every vehicle-tick and the ground's share of it, nothing idle
                "lockstep_rtf_here": round(cores_here / (n * TICK_HZ * (c_us + ground + 2 * rx) * 1e-6), 2),
                "hosts": {str(h): math.ceil(cores / (h * HEADROOM)) for h in HOST_CORES},
            }
        )
    lines.append({"bench": "capacity", "model": "N 10 Hz (flight(N) + (N - 1)(rx + decode))", "headroom": HEADROOM,
                  "cores_here": cores_here, "fleets": table})  # fmt: skip
    return lines


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line), flush=True)
