"""``sitl-formation run``: the ground and one process per UAV on localhost.

The launcher validates the scenario, makes a run id and (unless the environment
names one) a random signing key that it hands to the children in their
environment, never on a command line; picks free ports; starts the ground, then
every vehicle in parallel, each in a process group of its own; waits for each to
say it is ready (a line on stdout) with a timeout that grows with the fleet
(:func:`default_ready_timeout`); shows progress; and at the end, or on Ctrl-C,
or when anything fails, tears every group down, so nothing
it started outlives it. Each process's output goes to ``DIR/logs/NAME.log``.
In real time the vehicles fly on when the ground dies of a signal (a crash):
the launcher starts a new ground with ``--attach`` (up to
:data:`MAX_GROUND_RESTARTS` times), which joins the flight under way and logs to
``flight-2.tlog`` (``-3``, ...); ``events.jsonl`` gets an ``attach`` event.

Once every process is ready, each one flies on one core (:func:`cpu_plan`: the
ground, then each vehicle by sysid on the core with the least work so far, the
ground counting as :data:`GROUND_WEIGHT` vehicles), unless ``--no-pin``. A fleet
has more processes than a small machine has cores, and a process whose threads
the scheduler moves from core to core at its wake-ups (a tick is a few of each)
runs on cold caches: on 2 cores, pinned, the paper scenario's lockstep flight
took 9-11 % (Zenoh) and 11-15 % (UDP) less wall time, and 20 UAVs over UDP 8 %
less (same-window A/B, medians). The start-up is
left to the OS: pinned from the start it took 0.1 s longer (the processes' start-up
costs differ, a core's share of them did not). The plan is in ``logs/launch.json``
(``cpus``); a ground started later (``--attach``) gets the ground's core.

Over Zenoh a fleet of :data:`ROUTED_FROM_VEHICLES` or more is routed (:func:`zenoh_routed`): the launcher
first starts a Zenoh router in a process of its own (``router``,
:mod:`~sitl_formation.transport.zenoh_router`, left where the OS puts it), and the
ground and the vehicles connect to it as clients; a smaller fleet meshes, the
ground's bus being the rendezvous (``--zenoh-topology`` chooses; see the
topologies in :mod:`~sitl_formation.transport.zenoh_bus`).

A registry file per live run (``runs_dir()/RUN_ID.json``: transport, endpoints,
run folder) lets ``sitl-formation link`` and the monitor find a flight.
"""

from __future__ import annotations

import json
import os
import secrets
import signal
import socket
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from .procs import KEY_ENV, READY


MAX_GROUND_RESTARTS = 3
"""Real time: how many times ``run`` starts a new ground after one died of a signal."""

READY_TIMEOUT_BASE_S = 30.0
READY_TIMEOUT_PER_VEHICLE_S = 3.0
"""The default ready timeout: :data:`READY_TIMEOUT_BASE_S` plus this many CPU seconds per vehicle, shared by the
cores. Every process starts at once and a vehicle's start-up (imports, numba's cache, the bus, the v2v mesh) is
CPU-bound, about 1.5 s of CPU each: on 2 cores 50 vehicles were ready after 22 s over UDP and 34-43 s over Zenoh
(with the mesh settings of ``bench/bench_scale_run.py``), past the fixed 30 s this replaces."""


ROUTED_FROM_VEHICLES = 10
"""Over Zenoh, ``run`` routes fleets of this many vehicles or more through a router (:func:`zenoh_routed`).
Measured on 2 cores, lockstep, mesh against routed (same window, medians): the paper's 3 vehicles flew in
3.99 against 4.14 s (6 runs each), vee-10 in 3.18 against 3.12 s (30 s, 4 runs), 20 vehicles in 9.60
against 8.37 s (30 s, 3 runs); 50 vehicles were ready after 20 s instead of 49, flew at a real-time factor
of 0.67 instead of 0.38, and their largest resident memory was 134 MB instead of 193."""

ZENOH_TOPOLOGIES = ("auto", "mesh", "routed")


def zenoh_routed(topology: str, n_vehicles: int, zenoh_config: str | None) -> bool:
    """Whether a Zenoh run of ``n_vehicles`` is routed: ``topology`` "routed" or "mesh" says so; "auto" routes
    fleets of :data:`ROUTED_FROM_VEHICLES` or more, unless a Zenoh configuration file is given (it describes the
    processes' own sessions, not a router's, so such a run meshes). ``ValueError`` for an unknown topology or
    "routed" with a configuration file (run a router of your own and ``--connect`` the processes to it)."""
    if topology not in ZENOH_TOPOLOGIES:
        raise ValueError(f"zenoh topology {topology!r}: expected one of {', '.join(ZENOH_TOPOLOGIES)}")
    if topology == "routed" and zenoh_config:
        raise ValueError("--zenoh-topology routed cannot be combined with a zenoh configuration file "
                         f"({zenoh_config}): the launcher's router would not follow it")
    if topology == "auto":
        return n_vehicles >= ROUTED_FROM_VEHICLES and not zenoh_config
    return topology == "routed"


def usable_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


GROUND_WEIGHT = 2.0
"""How many vehicles' work the ground counts as when :func:`cpu_plan` shares the cores out. In a lockstep
tick the ground takes every vehicle's tick-done message and telemetry: 3.2 ms of CPU a tick with 20
vehicles, each of which takes 1.8 ms (thread CPU, measured), and the tick ends when the busier core is
done. Round robin put the ground and 10 vehicles on one of 2 cores, 10 on the other; with the ground as 2,
9 and 11. Same-window A/Bs of vee-20 over UDP, lockstep flight medians: 6.96 to 6.32 s and 6.70 to 6.25 s
(6 and 5 runs each); as 3 vehicles (8 and 12), 6.35 s."""


def cpu_plan(n_processes: int, cpus: Sequence[int], ground_weight: float = GROUND_WEIGHT) -> list[int | None]:
    """The core of each process in start order (the ground, then the vehicles by sysid): the ground on the
    first of ``cpus``, then each vehicle on the core with the least work so far (the lowest on a tie), the
    ground counting as ``ground_weight`` vehicles; all None (unpinned) given one core or none."""
    cores = sorted(set(cpus))
    if len(cores) < 2 or n_processes < 1:
        return [None] * n_processes
    load = dict.fromkeys(cores, 0.0)
    load[cores[0]] = ground_weight
    plan: list[int | None] = [cores[0]]
    for _ in range(n_processes - 1):
        core = min(cores, key=lambda c: (load[c], c))
        plan.append(core)
        load[core] += 1.0
    return plan


def default_ready_timeout(n_vehicles: int, cores: int | None = None) -> float:
    """How long ``run`` waits for every process to be ready when no ``--ready-timeout`` is given: it grows with
    the fleet and shrinks with the cores (30 s + 3 s x vehicles / cores; 105 s for 50 vehicles on 2 cores)."""
    return READY_TIMEOUT_BASE_S + READY_TIMEOUT_PER_VEHICLE_S * n_vehicles / (cores or usable_cores())


class LaunchError(RuntimeError):
    """A process did not come up, or died; the message names it and shows its last lines."""


def runs_dir() -> Path:
    base = os.environ.get("XDG_RUNTIME_DIR") or f"/tmp/sitl-formation-{os.getuid()}"
    return Path(base) / "sitl-formation-runs"


def free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def udp_layout(base: int, sysids: Sequence[int]) -> list[int]:
    """Every UDP port the layout of :class:`~sitl_formation.transport.udp_bus.UdpBus` uses."""
    return [base, base + 1] + [p for s in sysids for p in (base + 10 + 2 * s, base + 11 + 2 * s)]


def free_udp_base(sysids: Sequence[int], tries: int = 50) -> int:
    """A base port whose whole UDP layout is free now."""
    span = 12 + 2 * max(sysids)
    for _ in range(tries):
        base = secrets.randbelow(60000 - 20000 - span) + 20000
        socks = []
        try:
            for p in udp_layout(base, sysids):
                s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
                socks.append(s)
                s.bind(("127.0.0.1", p))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise LaunchError("no free range of UDP ports found on 127.0.0.1")


@dataclass
class Child:
    name: str
    proc: subprocess.Popen[str]
    log_path: Path
    lines: deque[str] = field(default_factory=lambda: deque(maxlen=20))
    ready: threading.Event = field(default_factory=threading.Event)

    def tail(self) -> str:
        try:
            text = self.log_path.read_text(errors="replace").splitlines()[-10:]
        except OSError:
            text = list(self.lines)
        return "\n".join("    " + t for t in text) or "    (no output)"


def _pump(child: Child, log: IO[str], on_line: Callable[[str, str], None]) -> None:
    assert child.proc.stdout is not None
    for line in child.proc.stdout:
        log.write(line)
        log.flush()
        line = line.rstrip("\n")
        child.lines.append(line)
        if line.startswith(READY):
            child.ready.set()
        on_line(child.name, line)
    log.close()


@dataclass(frozen=True)
class LaunchConfig:
    scenario: str
    out: Path
    clock: str = "lockstep"
    transport: str = "zenoh"
    seed: int | None = None
    duration_s: float | None = None
    solver: str | None = None
    ready_timeout_s: float | None = None  # None: default_ready_timeout(the fleet's size)
    zenoh_config: str | None = None  # handed to every process as --zenoh-config (the CLI's, else the scenario's)
    twin: bool = True
    gcs: str | None = None
    pin: bool = True  # each process on one core (cpu_plan); False: where the OS puts them
    zenoh_topology: str = "auto"  # "mesh", "routed", or by the fleet's size (zenoh_routed)
    overrides: tuple[str, ...] = ()  # the command line's --set KEY=VALUE texts, handed to every process as given


class Launcher:
    def __init__(self, cfg: LaunchConfig, sysids: Sequence[int], on_line: Callable[[str, str], None]) -> None:
        self.cfg = cfg
        self.sysids = list(sysids)
        self.on_line = on_line
        self.children: list[Child] = []
        self.run_id = secrets.token_hex(4)
        self.ready_timeout_s = (cfg.ready_timeout_s if cfg.ready_timeout_s is not None
                                else default_ready_timeout(len(self.sysids)))
        self.registry: Path | None = None
        self.env = dict(os.environ)
        if not self.env.get(KEY_ENV):
            self.env[KEY_ENV] = secrets.token_hex(32)
        self.env["PYTHONUNBUFFERED"] = "1"
        try:
            usable = sorted(os.sched_getaffinity(0)) if cfg.pin else []
        except AttributeError:  # not on Linux: no affinity to set
            usable = []
        self.cores = cpu_plan(1 + len(self.sysids), usable)  # the ground's, then each vehicle's by sysid
        self.routed = cfg.transport == "zenoh" and zenoh_routed(cfg.zenoh_topology, len(self.sysids), cfg.zenoh_config)
        self.cpus: dict[str, int] = {}  # name -> the core it was put on

    def common_args(self) -> list[str]:
        c = self.cfg
        a = ["--scenario", c.scenario, "--run-id", self.run_id, "--transport", c.transport]
        if c.seed is not None:
            a += ["--seed", str(c.seed)]
        if c.duration_s is not None:
            a += ["--duration", repr(c.duration_s)]
        if c.solver:
            a += ["--solver", c.solver]
        if c.zenoh_config:
            a += ["--zenoh-config", c.zenoh_config]
        a += [f"--set={text}" for text in c.overrides]  # one form, whatever the text starts with
        return a

    def start(self, name: str, argv: list[str]) -> Child:
        logs = self.cfg.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log_path = logs / f"{name}.log"
        log = open(log_path, "w")
        proc = subprocess.Popen(
            [sys.executable, *argv], stdout=subprocess.PIPE, stderr=log, stdin=subprocess.DEVNULL, text=True,
            env=self.env, start_new_session=True,
        )
        child = Child(name, proc, log_path)
        self.children.append(child)
        (logs / "processes.json").write_text(json.dumps({ch.name: ch.proc.pid for ch in self.children}))
        threading.Thread(target=_pump, args=(child, log, self.on_line), daemon=True).start()
        return child

    def pin(self, child: Child, core: int | None) -> None:
        """Put every thread of ``child`` on ``core`` (threads it makes later inherit it from theirs). A child
        gone, a thread ended meanwhile, a core taken away since: that part runs where the OS puts it."""
        if core is None:
            return
        pinned = False
        done: set[int] = set()
        for _ in range(20):  # again until a look finds no thread not yet moved: one made meanwhile by a thread
            try:             # not yet moved (the ground starts one as its flight begins) is moved too
                tids = {int(t) for t in os.listdir(f"/proc/{child.proc.pid}/task")} - done
            except OSError:
                return
            if not tids:
                break
            for tid in tids:
                try:
                    os.sched_setaffinity(tid, {core})
                    pinned = True
                except OSError:
                    pass
            done |= tids
        if pinned:
            self.cpus[child.name] = core

    def wait_ready(self, children: Sequence[Child]) -> None:
        deadline = time.monotonic() + self.ready_timeout_s
        for ch in children:
            while not ch.ready.wait(0.05):
                if ch.proc.poll() is not None:
                    raise LaunchError(f"{ch.name} exited with code {ch.proc.returncode} before it was ready:\n{ch.tail()}")
                if time.monotonic() > deadline:
                    raise LaunchError(f"{ch.name} was not ready after {self.ready_timeout_s:.0f} s (a slow machine: "
                                      f"give it longer with --ready-timeout S):\n{ch.tail()}")

    def launch(self) -> int:
        """Start everything and fly; returns the ground's exit code."""
        c = self.cfg
        t0 = time.monotonic()
        c.out.mkdir(parents=True, exist_ok=True)
        bus_args: list[str]
        endpoint = None
        routers: list[Child] = []  # the router of a routed run, ready before the rest
        if c.transport == "zenoh":
            endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
            if self.routed:
                routers.append(self.start("router", ["-m", "sitl_formation.transport.zenoh_router", "--listen", endpoint]))
                ground_bus = bus_args = ["--connect", endpoint, "--zenoh-mode", "client"]
            else:
                ground_bus = ["--listen", endpoint]
                bus_args = ["--connect", endpoint]
        else:
            base = free_udp_base(self.sysids)
            ground_bus = bus_args = ["--udp-base-port", str(base)]
        self._register(endpoint, None if c.transport == "zenoh" else int(bus_args[1]))
        (c.out / "logs").mkdir(parents=True, exist_ok=True)
        info = {"run_id": self.run_id, "zenoh_config": c.zenoh_config, "ready_timeout_s": self.ready_timeout_s,
                "zenoh_topology": ("routed" if self.routed else "mesh") if c.transport == "zenoh" else None}
        (c.out / "logs" / "launch.json").write_text(json.dumps(info))
        ground_argv = ["-m", "ground", *self.common_args(), *ground_bus, "--out", str(c.out), "--clock", c.clock,
                       "--ready-timeout", repr(self.ready_timeout_s)]
        if not c.twin:
            ground_argv.append("--no-twin")
        if c.gcs:
            ground_argv += ["--gcs", c.gcs]
        # Everything starts at once: a vehicle's imports and JIT warm-up take longer than the ground needs to
        # listen, and a vehicle that connects early retries until the ground answers (or its timeout).
        ground = self.start("ground", ground_argv)
        lockstep_wait = "5.0" if c.clock == "lockstep" else "0"
        vehicles = [
            self.start(f"vehicle-{s}", ["-m", "vehicles", *self.common_args(), *bus_args, "--id", str(s),
                                        "--lockstep-wait", lockstep_wait])
            for s in self.sysids
        ]
        self.wait_ready([*routers, ground, *vehicles])
        self.ready_s = time.monotonic() - t0
        for child, core in zip([ground, *vehicles], self.cores):
            self.pin(child, core)
        (c.out / "logs" / "launch.json").write_text(json.dumps({"startup_s": self.ready_s, **info, "cpus": self.cpus}))
        rc = ground.proc.wait()
        restarts = 0
        while rc < 0 and c.clock == "realtime" and restarts < MAX_GROUND_RESTARTS and any(
                v.proc.poll() is None for v in vehicles):
            # the ground died of a signal (a crash, SIGKILL): the vehicles fly on in real time; a new ground
            # attaches to the flight and logs to the next flight-N.tlog
            restarts += 1
            print(f"sitl-formation run: the ground died (signal {-rc}); starting a new one, which attaches to "
                  f"the flight", file=sys.stderr, flush=True)
            ground = self.start(f"ground-{restarts + 1}", [*ground_argv, "--attach"])
            self.pin(ground, self.cores[0])
            rc = ground.proc.wait()
        deadline = time.monotonic() + 5.0  # they stop on the ground's last tick; give them a moment together
        for v in vehicles:
            try:
                v.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for v in vehicles:  # the flight went on without it; the ground's summary records the loss
            if v.proc.returncode not in (0, None):
                print(f"sitl-formation run: {v.name} ended with exit code {v.proc.returncode} during the flight:\n"
                      f"{v.tail()}", file=sys.stderr, flush=True)
        return rc

    def _register(self, endpoint: str | None, udp_base: int | None) -> None:
        d = runs_dir()
        d.mkdir(parents=True, exist_ok=True)
        self.registry = d / f"{self.run_id}.json"
        info: dict[str, Any] = {
            "run_id": self.run_id, "transport": self.cfg.transport, "connect": [endpoint] if endpoint else [],
            "zenoh_mode": "client" if self.routed else "peer",
            "udp_base_port": udp_base, "sysids": self.sysids, "out": str(self.cfg.out.resolve()),
            "launcher_pid": os.getpid(), "started": time.time(), "clock": self.cfg.clock,
        }
        self.registry.write_text(json.dumps(info))

    def interrupt(self) -> None:
        """Ask the ground to end the flight (it still writes the run folder)."""
        for ch in self.children:
            if ch.name.startswith("ground") and ch.proc.poll() is None:
                ch.proc.send_signal(signal.SIGINT)

    def teardown(self, grace_s: float = 3.0) -> None:
        """Every process group this launcher started: SIGTERM, then SIGKILL after ``grace_s``."""
        live = [ch for ch in self.children if ch.proc.poll() is None]
        for ch in live:
            _killpg(ch.proc.pid, signal.SIGTERM)
        deadline = time.monotonic() + grace_s
        for ch in live:
            try:
                ch.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
            except subprocess.TimeoutExpired:
                pass
        for ch in self.children:  # the group too: anything a child started
            _killpg(ch.proc.pid, signal.SIGKILL)
            try:
                ch.proc.wait(timeout=2.0)
            except subprocess.TimeoutExpired:
                pass
        if self.registry is not None:
            self.registry.unlink(missing_ok=True)


def _killpg(pgid: int, sig: int) -> None:
    try:
        os.killpg(pgid, sig)
    except (ProcessLookupError, PermissionError):
        pass


def find_run(run_id: str | None) -> dict[str, Any]:
    """The registry entry of a live run (the newest when ``run_id`` is None)."""
    d = runs_dir()
    entries = []
    for p in d.glob("*.json") if d.exists() else []:
        try:
            info = json.loads(p.read_text())
        except (OSError, ValueError):
            continue
        try:
            os.kill(int(info["launcher_pid"]), 0)
        except (OSError, KeyError, ValueError):
            continue  # its launcher is gone
        entries.append(info)
    if run_id is not None:
        entries = [e for e in entries if e.get("run_id") == run_id]
    if not entries:
        which = f"with run id {run_id}" if run_id else "at all"
        raise LookupError(f"no flight is running {which} (looked in {d})")
    return max(entries, key=lambda e: float(e.get("started", 0)))
