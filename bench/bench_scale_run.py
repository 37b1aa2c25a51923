"""The multi-process stack at scale: ``sitl-formation run`` of vee formations of 3, 10, 20 and 50 UAVs.

Two sweeps, each line one flight (the 20-UAV lockstep line, a target's, is the median of 3 flights by real-time
factor, every flight's factor in ``real_time_factor_runs``: one flight of it varies by up to 25 % here):

* ``run_scale_lockstep``: 3 (over UDP and over Zenoh), 10, 20 and 50 UAVs in lockstep over UDP: start-up (launch
  until every process is ready), the flight's real-time factor (simulated s / flight wall s), memory per process.
  50 UAVs are flown over Zenoh as well (the two transports at that size; see below).
* ``run_scale_realtime``: 3, 10, 20 and 50 UAVs with ``--clock realtime`` over Zenoh (the default transport): the
  ground's tick accounting from the run's summary.json (``ticks.overruns``: ticks that went out more than 20 ms
  late or before every live vehicle had finished the previous one; ``overrun_share``; ``worst_late_ms``, the
  worst lateness of a tick on the wall clock), start-up, memory per process.

The scenarios are the packaged ``vee-10`` text with ``wingmen = N - 1`` (the same path, spacing and fault; radar
range 1500 m). Memory, sampled while the run flies (every 0.1 s, every 0.5 s for 20 processes or more, so the
sampler's own reads of ``/proc`` stay small next to the flight on a 2-core machine):

* ``rss_mb``: the largest VmRSS seen (what ``top`` shows, and what the target is about). It counts every page
  mapped in the process, shared library pages included: most of a vehicle's file-backed part is numba's
  ``libllvmlite.so``, the same physical pages in every process.
* ``pss_mb``: Pss from ``/proc/PID/smaps_rollup`` at the last sample where every process of the run was alive
  (shared pages divided among the processes that map them: what the fleet really costs, per process).
* ``uss_mb``: Private_Clean + Private_Dirty at that sample (the memory only this process holds; what its exit
  would free).

Per process, then the median (and the max of RSS) over the vehicle processes.

A flight that fails gives a line with ``ok: false``, the launcher's message (``error``), how many processes said
they were ready (``ready``), the vehicles that did not, and the last line of the ground's log.

Every flight runs with the stack's own settings: no ``--zenoh-config``, no retry. Over Zenoh that means a mesh
below 10 UAVs and, from 10 on, a run routed through a router process (``ROUTED_FROM_VEHICLES`` in
``sitl_formation/launch/launcher.py``); each line says which (``zenoh_topology``) and, routed, the router's memory
(``router_rss_mb``). Two bugs found here at 50 UAVs, before the router, are fixed in the stack:

* Zenoh: with zenoh's defaults, 50 vehicles (101 sessions, a full mesh learnt by gossip) never all became ready
  on 2 cores (both peers of a pair dialled at once, handshakes outlasted the 10 s open/accept timeouts, and a
  pair left without a link was never retried). This bench used to fly such a flight once more with a workaround
  config; those settings (gossip ``to_peer: "greater-zid"``, 60 s open/accept timeouts, 1000 pending accepts) are
  now ``build_config``'s own (``MESH_SETTINGS`` in ``sitl_formation/transport/zenoh_bus.py``). Measured with
  them as defaults, 50-UAV lockstep flights over Zenoh (3 s) on the 2-core machine while other runs shared it:
  all 51 processes ready in 66 s, flight complete, no lockstep timeout; in a second flight, under more load,
  all 51 said READY at 98 s but the ground's sim/ready of vehicle 48 was still missing when its default ready
  timeout (105 s for 50 vehicles on 2 cores) ran out: exit 3. The workaround config had given 34-43 s on a
  quieter machine. The paper's 3 UAVs start as before (``startup_s`` median 1.69 s over 6 runs, 1.70 s with
  zenoh's defaults restated in a config file, interleaved). No retry: a flight that fails says why.
  A 50-UAV Zenoh flight once lost 4-11 vehicles at t = 0.1 s: their peers' first tick-done messages, which
  crossed the sim plane vehicle to vehicle, met links not yet up; waiting for those links instead made such a
  flight fail to start (some pairs of sessions never connected by gossip within the ready timeout). Now the
  ground relays the true states in its ticks and nothing needs to cross the sim plane from vehicle to vehicle:
  50 UAVs over Zenoh start (67 s on 2 cores) and fly. (A vehicle's sim session still joins the full mesh: a
  peer-mode session forwards nothing, so a Zenoh tool that subscribes to ``tlm`` hears a vehicle only over a
  link of its own to it. Keeping that session off the mesh halved the run's links, and starved such tools.)
* UDP: the ground's ``sim/status`` snapshot of 50 UAVs was 175 KB of JSON (each row repeated every incoming
  link), more than a UDP datagram, and the ground exited 2; rows now list only the links that differ from the
  snapshot's ``link_default`` (``ground/supervisor.py``): 28 KB for 50 UAVs, 56 KB for 100. Measured: a 50-UAV
  lockstep flight over UDP (3 s) now completes (exit 0, all ready in 20.5 s, no lockstep timeout).

Targets (issue 5): 20 UAVs in lockstep at a real-time factor >= 5; 50 UAVs in real time over Zenoh with <= 1 %
overrun ticks; <= 150 MB RSS per vehicle process; start-up <= 1.5 s (of one vehicle: here the whole fleet on
the machine's cores, so it is a reference, not the target's measure).
"""

from __future__ import annotations

import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path
from typing import Any

from sitl_formation.config.load import scenario_text

TARGET_RSS_MB = 150.0
TARGET_RTF_20 = 5.0
TARGET_OVERRUN_SHARE_50 = 0.01
TARGET_STARTUP_S = 1.5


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
    return {
        "rss": kb["VmRSS"] / 1024.0,
        "pss": kb["Pss"] / 1024.0,
        "uss": (kb.get("Private_Clean", 0) + kb.get("Private_Dirty", 0)) / 1024.0,
    }


def _median(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def _order(name: str) -> tuple[bool, int]:
    return name != "ground", int(name.rpartition("-")[2]) if name[-1].isdigit() else 0


def _failure(out: Path, stderr: str) -> dict[str, Any]:
    """What a failed run leaves: the launcher's message, who was ready, the ground's last word."""
    logs = out / "logs"
    said = [line for line in stderr.splitlines() if line.startswith("sitl-formation run:")]
    ready, names = [], []
    for log in sorted(logs.glob("*.log"), key=lambda p: _order(p.stem)):
        names.append(log.stem)
        try:
            if any(line.startswith("READY") for line in log.read_text(errors="replace").splitlines()):
                ready.append(log.stem)
        except OSError:
            pass
    try:
        ground_last = (logs / "ground.log").read_text(errors="replace").strip().splitlines()[-1][:300]
    except (OSError, IndexError):
        ground_last = None
    return {
        "ok": False,
        "error": said[0][len("sitl-formation run: ") :] if said else stderr.strip()[-300:],
        "ready": f"{len(ready)}/{len(names)}",
        "not_ready": [n for n in names if n not in ready and n.startswith("vehicle-")][:20],
        "ground_log_last": ground_last,
    }


def _fly(toml: Path, out: Path, duration_s: float, transport: str, clock: str) -> dict[str, Any]:
    argv = [
        sys.executable,
        "-m",
        "sitl_formation",
        "run",
        str(toml),
        "--transport",
        transport,
        "--clock",
        clock,
        "--duration",
        repr(duration_s),
        "--out",
        str(out),
        "--no-progress",
        "--no-twin",
    ]
    err_path = out.parent / f"{out.name}.stderr"
    t0 = time.monotonic()
    with open(err_path, "w") as err:
        proc = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=err, start_new_session=True)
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
            time.sleep(0.1 if len(kids) < 20 else 0.5)
    wall = time.monotonic() - t0
    stderr = err_path.read_text(errors="replace")
    try:
        launch = json.loads((out / "logs" / "launch.json").read_text())
    except (OSError, ValueError):
        launch = {}
    r: dict[str, Any] = {
        "ok": True,
        "run_exit": proc.returncode,
        "run_wall_s": wall,
        "startup_s": launch.get("startup_s"),
        "ready_timeout_s": launch.get("ready_timeout_s"),
    }
    if transport == "zenoh":
        r["zenoh_topology"] = launch.get("zenoh_topology")
    try:
        summary = json.loads((out / "summary.json").read_text())
    except (OSError, ValueError):
        summary = None
    if summary is None:
        r.update(_failure(out, stderr))
    else:
        r["flight_s"] = summary["wall_time_s"]
        r["real_time_factor"] = summary["duration_s"] / summary["wall_time_s"]
        r["completed"] = summary.get("completed")
        if not summary.get("completed"):
            r["ok"] = False
            r["sim_s_flown"] = summary["duration_s"]
        ticks = summary.get("ticks", {})
        if clock == "realtime":
            r.update(
                {
                    "ticks": ticks.get("issued"),
                    "overruns": ticks.get("overruns"),
                    "overrun_share": ticks.get("overrun_share"),
                    "worst_late_ms": ticks.get("worst_late_ms"),
                }
            )
        r["lockstep_timeouts"] = summary.get("lockstep_timeouts")
        r["lost_vehicles"] = len(summary.get("lost_vehicles", []))
    ended = [line for line in stderr.splitlines() if "ended with exit code" in line]
    if ended:  # a vehicle that failed on its way out (or during the flight): the flight may still be complete
        r["vehicles_failed_exit"] = len(ended)
        r["vehicle_exit_error"] = next(
            (
                line.strip()
                for line in stderr.splitlines()
                if line.strip().startswith(("zenoh.", "OSError", "TimeoutError"))
            ),
            None,
        )
    names = sorted(rss, key=_order)
    vehicles = [n for n in names if n.startswith("vehicle-")]
    v_rss = [rss[n] for n in vehicles]
    r.update(
        {
            "vehicle_rss_mb_max": max(v_rss) if v_rss else None,
            "vehicle_rss_mb_median": _median(v_rss),
            "vehicle_pss_mb_median": _median([shared[n]["pss"] for n in vehicles if n in shared]),
            "vehicle_uss_mb_median": _median([shared[n]["uss"] for n in vehicles if n in shared]),
            "ground_rss_mb": rss.get("ground"),
            **({"router_rss_mb": rss["router"]} if "router" in rss else {}),
            "ground_pss_mb": shared["ground"]["pss"] if "ground" in shared else None,
            "vehicle_rss_ok": bool(v_rss) and max(v_rss) <= TARGET_RSS_MB,
        }
    )
    if len(names) <= 20:  # every process by name; for 50 the medians say it
        r.update(
            {
                "rss_mb": {n: round(rss[n], 1) for n in names},
                "pss_mb": {n: round(shared[n]["pss"], 1) for n in names if n in shared},
                "uss_mb": {n: round(shared[n]["uss"], 1) for n in names if n in shared},
            }
        )
    return r


def _round(r: dict[str, Any]) -> dict[str, Any]:
    return {k: (round(v, 3) if isinstance(v, float) else v) for k, v in r.items()}


def _flights(tmp: Path, base: str, plan: list[tuple[str, int, str, float, int]]) -> Iterator[dict[str, Any]]:
    """One line a plan entry ``(clock, vehicles, transport, duration_s, runs)``: with ``runs`` > 1, the flight
    of the median real-time factor, with every flight's factor in ``real_time_factor_runs``."""
    cores = os.cpu_count()
    for clock, n, transport, duration, runs in plan:
        toml = tmp / f"vee-{n}.toml"
        toml.write_text(base.replace("wingmen = 9", f"wingmen = {n - 1}", 1))
        flown = [_fly(toml, tmp / f"{clock}-{n}-{transport}-{i}", duration, transport, clock) for i in range(runs)]
        flown.sort(key=lambda f: f.get("real_time_factor", 0.0))
        r = flown[(len(flown) - 1) // 2]  # the median flight (the lower middle one of an even count)
        line: dict[str, Any] = {
            "bench": f"run_scale_{clock}",
            "clock": clock,
            "transport": transport,
            "vehicles": n,
            "scenario": f"vee-10 with wingmen = {n - 1}",
            "sim_duration_s": duration,
            **_round(r),
        }
        if runs > 1:
            line.update(runs=runs, real_time_factor_runs=[round(f.get("real_time_factor", 0.0), 3) for f in flown])
        if clock == "lockstep":
            line["target"] = f"real_time_factor >= {TARGET_RTF_20} at 20 UAVs in lockstep"
            line["target_rtf_20"] = TARGET_RTF_20
            if n == 20:
                line["meets_target"] = bool(r.get("ok")) and r.get("real_time_factor", 0.0) >= TARGET_RTF_20
        else:
            line["target"] = f"overrun_share <= {TARGET_OVERRUN_SHARE_50} at 50 UAVs in real time over Zenoh"
            line["target_overrun_share_50"] = TARGET_OVERRUN_SHARE_50
            if n == 50:
                share = r.get("overrun_share")
                line["meets_target"] = bool(r.get("ok")) and share is not None and share <= TARGET_OVERRUN_SHARE_50
        line.update({"target_rss_mb": TARGET_RSS_MB, "target_startup_s": TARGET_STARTUP_S, "cores": cores})
        yield line


def run(quick: bool = False) -> Iterator[dict[str, Any]]:
    base, _ = scenario_text("vee-10")
    if quick:
        plan = [
            ("lockstep", 3, "udp", 10.0, 1),
            ("lockstep", 3, "zenoh", 10.0, 1),
            ("lockstep", 10, "udp", 10.0, 1),
            ("realtime", 3, "zenoh", 10.0, 1),
            ("realtime", 10, "zenoh", 10.0, 1),
        ]
    else:  # the 20-UAV lockstep flight, a target's, three times: one flight of it varies by 25 % on this machine
        plan = [
            ("lockstep", 3, "udp", 30.0, 1),
            ("lockstep", 3, "zenoh", 30.0, 1),
            ("lockstep", 10, "udp", 30.0, 1),
            ("lockstep", 20, "udp", 30.0, 3),
            ("lockstep", 50, "udp", 10.0, 1),
            ("lockstep", 50, "zenoh", 10.0, 1),
            ("realtime", 3, "zenoh", 30.0, 1),
            ("realtime", 10, "zenoh", 30.0, 1),
            ("realtime", 20, "zenoh", 30.0, 1),
            ("realtime", 50, "zenoh", 30.0, 1),
        ]
    with tempfile.TemporaryDirectory() as tmp:
        yield from _flights(Path(tmp), base, plan)


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line), flush=True)
