"""``sitl-formation run``: the ground and one process per UAV on localhost.

The launcher validates the scenario, makes a run id and (unless the environment
names one) a random fleet key that it hands to the children in their
environment, never on a command line, and writes the run's sim key (derived from
it, :mod:`~sitl_formation.host.keys`) to a 0600 file beside the registry entry for the
run's own tools (``link``, ``monitor``), removed with the entry; picks free ports; starts the ground, then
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
runs on cold caches; pinning makes lockstep flights faster (the README's
performance notes have the figures). The start-up is left to the OS: pinned from
the start it took longer (the processes' start-up costs differ, a core's share of
them did not). The plan is in ``logs/launch.json``
(``cpus``); a ground started later (``--attach``) gets the ground's core.

Over Zenoh a fleet of :data:`ROUTED_FROM_VEHICLES` or more is routed (:func:`zenoh_routed`): the launcher
first starts a Zenoh router in a process of its own (``router``,
:mod:`~sitl_formation.transport.zenoh_router`, left where the OS puts it), and the
ground and the vehicles connect to it as clients; a smaller fleet meshes, the
ground's bus being the rendezvous (``--zenoh-topology`` chooses; see the
topologies in :mod:`~sitl_formation.transport.zenoh_bus`).

A registry file per live run (``runs_dir()/RUN_ID.json``: transport, endpoints,
run folder, scenario, clock, every process's pid, and the sim time of the ground's
latest ``PROGRESS`` line) lets ``sitl-formation link``, ``monitor``, ``ps`` and
``stop`` find a flight (:func:`list_runs`, :func:`find_run`: with several alive, a
tool must be told which). The registry is the user's alone (:func:`private_dir`: 0700,
owned by the user, else refused); an entry that is not a regular file of the user's,
names another run, or whose launcher is not a live process of the user's is ignored. The launcher holds a lock on its run folder for the
flight's life (:func:`claim_run_folder`), so two flights never write one folder,
and a folder that holds an earlier flight is never appended to.

It imports the host plumbing and the scenario; never the brain, the simulator or analysis (the processes it starts do their own imports).
"""

from __future__ import annotations

import contextlib
import fcntl
import json
import math
import os
import secrets
import signal
import socket
import stat
import subprocess
import sys
import threading
import time
from collections import deque
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, Any

from sitl_formation.host.procs import KEY_ENV, READY

MAX_GROUND_RESTARTS = 3
"""Real time: how many times ``run`` starts a new ground after one died of a signal."""

READY_TIMEOUT_BASE_S = 30.0
READY_TIMEOUT_PER_VEHICLE_S = 3.0
"""The default ready timeout: :data:`READY_TIMEOUT_BASE_S` plus this many CPU seconds per vehicle, shared by the
cores. Every process starts at once and a vehicle's start-up (imports, numba's cache, the bus, the v2v mesh) is
CPU-bound, so the time a fleet needs to be ready grows with the fleet over the cores (``bench/bench_scale_run.py``
measures it)."""


ROUTED_FROM_VEHICLES = 10
"""Over Zenoh, ``run`` routes fleets of this many vehicles or more through a router (:func:`zenoh_routed`):
from about this size the router's two hops cost less than a mesh whose links grow with the square of the
fleet (the README's performance notes have the A/B figures)."""

ZENOH_TOPOLOGIES = ("auto", "mesh", "routed")

VEHICLE_NICE = 10
"""The least scheduling niceness of the vehicle processes of a real-time fleet of :data:`NICE_FROM_VEHICLES` or
more (:func:`vehicle_nice`): the ground (the clock, the world's truth, the log) and the router (the network) come
first (in lockstep every tick waits for every process anyway: there they are left alike). Each process the
launcher starts leads a session of its own, and where Linux groups the scheduling by session
(``sched_autogroup``) every session gets a share of the CPU by its weight, whatever its threads want: 50 vehicles
left the ground 4 % of a core in a real-time flight, too little to take the fleet's tick-done messages and
telemetry, so every vehicle was given up within 3 s (the README's performance notes). :func:`deprioritize` sets
the session's niceness and the process's."""

NICE_FROM_VEHICLES = 10
"""Real-time fleets of this many vehicles or more are niced (:func:`vehicle_nice`): a small fleet leaves the
ground its share anyway, and niced vehicles lose the CPU to everything else on the machine (on CI, the other
tests: the paper's wingmen then fell back to radar for want of their leader's reports)."""

GROUND_SHARE = 0.6
"""The share of its core the ground's session is to have against the vehicles' sessions there, when all of
them want the CPU (:func:`vehicle_nice`)."""

NICE_WEIGHTS = {10: 110, 11: 87, 12: 70, 13: 56, 14: 45, 15: 36, 16: 29, 17: 23, 18: 18, 19: 15}
"""Linux's scheduling weight of each niceness from 10 (``sched_prio_to_weight``; niceness 0 weighs 1024)."""


def vehicle_nice(n_vehicles: int, cores: int) -> int:
    """The niceness of the vehicles of a real-time fleet of ``n_vehicles`` on a host of ``cores``: 0 below
    :data:`NICE_FROM_VEHICLES`; else the least from :data:`VEHICLE_NICE` on whose weight ``w`` leaves the
    ground (weight 1024) :data:`GROUND_SHARE` of its core against the ``n / cores`` vehicles there,
    ``1024 / (1024 + w n / cores) >= GROUND_SHARE``, and 19 if none does. The ground takes only what it
    needs (about 3 ms of CPU a vehicle-second, 15-30 % of a core at 50 UAVs); the vehicles share the rest.
    Measured at 50 UAVs on 2 cores (niceness 17 here): with niceness 10 the ground got 21-27 % of a core, its
    tick-done messages queued 9-12 s deep (median) and the record ended where the last of them did; with 17,
    1.7-2.2 s (the vehicles' own lag), the ground's ticks at most 47-139 ms late."""
    if n_vehicles < NICE_FROM_VEHICLES:
        return 0
    most = 1024.0 * (1.0 / GROUND_SHARE - 1.0) * max(1, cores) / n_vehicles  # the largest weight that does
    return next((nice for nice, w in sorted(NICE_WEIGHTS.items()) if nice >= VEHICLE_NICE and w <= most), 19)


def deprioritize(pid: int, nice: int = VEHICLE_NICE) -> bool:
    """Give process ``pid`` (just started, the leader of its own session) the niceness ``nice``: its scheduling
    group's (``/proc/PID/autogroup``, where the kernel groups by session) and its own (inherited by the threads
    it starts later). False when neither could be set (not Linux, or the process is gone): it then runs at the
    default priority."""
    done = False
    with contextlib.suppress(OSError):
        Path(f"/proc/{pid}/autogroup").write_text(str(nice))
        done = True
    with contextlib.suppress(OSError, AttributeError):
        os.setpriority(os.PRIO_PROCESS, pid, nice)
        done = True
    return done


def zenoh_routed(topology: str, n_vehicles: int, zenoh_config: str | None) -> bool:
    """Whether a Zenoh run of ``n_vehicles`` is routed: ``topology`` "routed" or "mesh" says so; "auto" routes
    fleets of :data:`ROUTED_FROM_VEHICLES` or more, unless a Zenoh configuration file is given (it describes the
    processes' own sessions, not a router's, so such a run meshes). ``ValueError`` for an unknown topology or
    "routed" with a configuration file (run a router of your own and ``--connect`` the processes to it)."""
    if topology not in ZENOH_TOPOLOGIES:
        raise ValueError(f"zenoh topology {topology!r}: expected one of {', '.join(ZENOH_TOPOLOGIES)}")
    if topology == "routed" and zenoh_config:
        raise ValueError(
            "--zenoh-topology routed cannot be combined with a zenoh configuration file "
            f"({zenoh_config}): the launcher's router would not follow it"
        )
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
tick the ground takes every vehicle's tick-done message and telemetry, about twice a vehicle's own CPU a
tick, and the tick ends when the busier core is done: round robin put the ground and 10 vehicles on one of
2 cores and 10 on the other; with the ground as 2, 9 and 11 (the README's performance notes have the A/B)."""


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


JOIN_TIMEOUT_S = 600.0
"""The default ready timeout of a flight some of whose vehicles fly on other hosts (``run --vehicles``): the
user starts ``sitl-formation join`` on each of them once ``run`` said what to type there."""


def parse_vehicles(text: str, sysids: Sequence[int]) -> tuple[int, ...]:
    """The sysids a ``--vehicles`` text names, ascending: sysids and ranges ``A-B`` separated by commas (``26-50``,
    ``2,4-6``), each one of ``sysids``. ``ValueError`` naming the part that is not."""
    known = set(sysids)
    out: set[int] = set()
    for part in text.split(","):
        a, dash, b = part.strip().partition("-")
        try:
            lo, hi = int(a), int(b) if dash else int(a)
        except ValueError:
            raise ValueError(f"--vehicles {text!r}: {part.strip()!r} is not a sysid or a range A-B") from None
        if lo > hi:
            raise ValueError(f"--vehicles {text!r}: the range {part.strip()!r} is empty")
        unknown = sorted(set(range(lo, hi + 1)) - known)
        if unknown:
            raise ValueError(
                f"--vehicles {text!r}: no vehicle with sysid {unknown[0]} in the scenario (its sysids: "
                f"{format_sysids(sorted(known))})"
            )
        out.update(range(lo, hi + 1))
    return tuple(sorted(out))


def format_sysids(sysids: Sequence[int]) -> str:
    """``2-3,5``: ascending sysids with their runs as ranges (what :func:`parse_vehicles` reads)."""
    parts: list[str] = []
    for s in sorted(sysids):
        if parts and parts[-1].rsplit("-", 1)[-1] == str(s - 1):
            parts[-1] = f"{parts[-1].split('-')[0]}-{s}"
        else:
            parts.append(str(s))
    return ",".join(parts)


class LaunchError(RuntimeError):
    """A process did not come up, or died; the message names it and shows its last lines."""


class RunFolderError(LaunchError):
    """The run folder is in use by a live flight, or holds an earlier one; the message names it (bad input)."""


class AmbiguousRunError(LookupError):
    """Several flights are alive and none was named: ``runs`` are their registry entries, oldest first."""

    def __init__(self, runs: Sequence[dict[str, Any]], how: str = "--run-id ID") -> None:
        self.runs = list(runs)
        super().__init__(self.message(how))

    def message(self, how: str) -> str:
        """One line listing the flights (:func:`format_run_brief`) and saying how to name one (``how``)."""
        listed = "; ".join(format_run_brief(r) for r in self.runs)
        return f"{len(self.runs)} flights are running; name one ({how}): {listed}"


def new_run_id() -> str:
    """A fresh run id: 8 random hex digits (it names the flight on the bus, in the registry, in its keys)."""
    return secrets.token_hex(4)


def runs_dir() -> Path:
    """Where the run registry lives: ``$XDG_RUNTIME_DIR/sitl-formation-runs``, else
    ``/tmp/sitl-formation-UID/sitl-formation-runs``. Only a path: :func:`private_dir` makes and checks it."""
    base = os.environ.get("XDG_RUNTIME_DIR") or f"/tmp/sitl-formation-{os.getuid()}"
    return Path(base) / "sitl-formation-runs"


class RegistryError(OSError):
    """The run registry's directory is not the user's own (another owner, a symlink, open to others)."""


def private_dir(path: Path, create: bool = True) -> bool:
    """Make sure ``path`` is a directory only this user can use: created 0700 (its parent too, when that is
    the ``/tmp`` fallback of :func:`runs_dir`), owned by this user, not a symlink; a directory of its own
    that others may read or write is closed to them (0700). False when it does not exist and ``create`` is
    False. :class:`RegistryError` (one line) when it, or the ``/tmp`` fallback above it, belongs to someone
    else or is no directory: nothing is written there, nothing read."""
    chain = [path]
    if not os.environ.get("XDG_RUNTIME_DIR"):
        chain.insert(0, path.parent)  # /tmp/sitl-formation-UID: anyone could have made it first
    for d in chain:
        try:
            st = os.lstat(d)
        except FileNotFoundError:
            if not create:
                return False
            if not d.parent.exists():
                d.parent.mkdir(parents=True, exist_ok=True)
            with contextlib.suppress(FileExistsError):
                os.mkdir(d, 0o700)
            st = os.lstat(d)
        if not stat.S_ISDIR(st.st_mode):
            raise RegistryError(f"run registry: {d} is not a directory (a symlink or a file): remove it")
        if st.st_uid != os.getuid():
            raise RegistryError(
                f"run registry: {d} belongs to uid {st.st_uid}, not to you (uid {os.getuid()}): remove it, "
                "or set XDG_RUNTIME_DIR"
            )
        if stat.S_IMODE(st.st_mode) & 0o077:
            os.chmod(d, 0o700)
    return True


def _entry_problem(p: Path) -> str | None:
    """Why the registry file ``p`` is no entry of this user's (another owner, a link, writable by others), or None."""
    try:
        st = os.lstat(p)
    except OSError as e:
        return str(e.strerror)
    if not stat.S_ISREG(st.st_mode):
        return "not a regular file"
    if st.st_uid != os.getuid():
        return f"owned by uid {st.st_uid}, not by you"
    if stat.S_IMODE(st.st_mode) & 0o022:
        return "writable by others"
    return None


MAX_ENTRY_BYTES = 1 << 20
"""A registry entry is read up to this size (a few hundred bytes a process): a bigger one is no entry."""

LOCK_FILE = ".run.lock"
"""The lock file in a run folder, held (``fcntl.flock``) by the launcher flying into it; it names the holder."""

EARLIER_FLIGHT_FILES = ("events.jsonl", "flight.tlog", "summary.json", "logs/processes.json")
"""A run folder holding any of these has had a flight (or a launch) already: it is never flown into again."""


@dataclass
class RunFolderLock:
    """A run folder claimed for one flight (:func:`claim_run_folder`): ``path``, and the open lock file."""

    path: Path
    fd: int

    def set_owner(self, run_id: str, pid: int | None = None) -> None:
        """Write who holds the folder into the lock file (read by a refused second launch's message)."""
        if self.fd < 0:
            return
        data = json.dumps({"run_id": run_id, "pid": os.getpid() if pid is None else pid}).encode()
        os.ftruncate(self.fd, 0)
        os.pwrite(self.fd, data, 0)

    def release(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)  # closing the only descriptor drops the flock
            self.fd = -1


def earlier_flight(folder: Path) -> str | None:
    """What in ``folder`` shows an earlier flight (its first file of :data:`EARLIER_FLIGHT_FILES`), or None."""
    for name in EARLIER_FLIGHT_FILES:
        if (folder / name).exists():
            return name
    return None


def _lock_holder(folder: Path) -> str:
    try:
        info = json.loads((folder / LOCK_FILE).read_text())
        return f"run {info['run_id']} (launcher pid {int(info['pid'])})"
    except (OSError, ValueError, KeyError, TypeError):
        return "another flight"


def _folder_run_id(folder: Path) -> str | None:
    try:
        rid = json.loads((folder / "logs" / "launch.json").read_text()).get("run_id")
        return str(rid) if rid else None
    except (OSError, ValueError, AttributeError):
        return None


def claim_run_folder(out: Path, next_free: bool = False) -> RunFolderLock:
    """Claim ``out`` for a flight: create it, lock its :data:`LOCK_FILE` (held until :meth:`RunFolderLock.release`
    or this process's exit) and check it holds no earlier flight (:func:`earlier_flight`).

    A folder in use by a live flight, or holding an earlier one, raises :class:`RunFolderError` naming it; with
    ``next_free`` (``run`` without ``--out``) the next free name is taken instead: ``out-2``, ``out-3``, ...
    (the lock's :attr:`~RunFolderLock.path` says which).
    """
    for i in range(1, 10_000):
        folder = out if i == 1 else out.with_name(f"{out.name}-{i}")
        mark = None if (folder / LOCK_FILE).exists() else earlier_flight(folder)
        if mark is not None:  # an earlier flight's folder (made before the lock file was): not even locked
            if next_free:
                continue
            raise _earlier(folder, mark)
        try:
            folder.mkdir(parents=True, exist_ok=True)
            fd = os.open(folder / LOCK_FILE, os.O_RDWR | os.O_CREAT, 0o644)
        except OSError as e:
            raise RunFolderError(f"{folder}: cannot use it as a run folder ({e.strerror or e})") from None
        try:
            fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except OSError:
            os.close(fd)
            if next_free:
                continue
            raise RunFolderError(f"{folder}: in use by {_lock_holder(folder)}; give another --out") from None
        lock = RunFolderLock(folder, fd)
        mark = earlier_flight(folder)
        if mark is None:
            return lock
        lock.release()
        if not next_free:
            raise _earlier(folder, mark)
    raise RunFolderError(f"{out}: no free run folder name after {out.name}-9999")


def _earlier(folder: Path, mark: str) -> RunFolderError:
    rid = _folder_run_id(folder)
    which = f"the flight of run {rid}" if rid else "an earlier flight"
    return RunFolderError(f"{folder}: holds {which} ({mark}); give another --out, or remove the folder")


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
        try:
            on_line(child.name, line)
        except Exception as e:  # noqa: BLE001  the pipe is read to its end whatever a line does (else the child blocks)
            print(
                f"sitl-formation run: a line of {child.name} not taken ({type(e).__name__}: {e}): {line[:200]}",
                file=sys.stderr,
                flush=True,
            )
    log.close()


@dataclass(frozen=True)
class FlightProgress:
    """One ``PROGRESS k n t_s rtf [duration_s]`` line of the ground: tick ``k`` of ``n`` issued at sim time
    ``t_s``, at a real-time factor ``rtf`` (sim s per wall s) since the flight started, of ``duration_s``."""

    k: int
    n: int
    t_s: float
    real_time_factor: float
    duration_s: float

    @property
    def fraction(self) -> float:
        """How much of the flight is flown, 0..1, in sim time."""
        return progress_fraction(self.t_s, self.duration_s)


def progress_fraction(t_s: float, duration_s: float) -> float:
    """``t_s / duration_s`` clipped to [0, 1] (0 for a duration that is not positive and finite)."""
    if not (math.isfinite(t_s) and math.isfinite(duration_s)) or duration_s <= 0.0:
        return 0.0
    return min(1.0, max(0.0, t_s / duration_s))


def parse_progress(line: str) -> FlightProgress | None:
    """The ground's ``PROGRESS`` line, or None for any other line or a malformed one. A line without the
    duration (an older ground's) gives ``n`` ticks of ``t_s / k`` each."""
    parts = line.split()
    if len(parts) not in (5, 6) or parts[0] != "PROGRESS":
        return None
    try:
        k, n = int(parts[1]), int(parts[2])
        t_s, rtf = float(parts[3]), float(parts[4])
        duration_s = float(parts[5]) if len(parts) == 6 else (t_s / k * n if k > 0 else math.nan)
    except (ValueError, ZeroDivisionError):
        return None
    if not (0 <= k <= n and math.isfinite(t_s) and t_s >= 0.0):
        return None
    return FlightProgress(k, n, t_s, rtf, duration_s)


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
    figures: bool = True  # False: the ground writes no figures (``--no-figures``)
    gcs: str | None = None
    gcs_remote: bool = False  # the GCS bridge may answer a ground station on another host
    gcs_per_vehicle: int | None = None  # each vehicle's own TCP endpoint from this port (ground.gcs_endpoint)
    pin: bool = True  # each process on one core (cpu_plan); False: where the OS puts them
    zenoh_topology: str = "auto"  # "mesh", "routed", or by the fleet's size (zenoh_routed)
    overrides: tuple[str, ...] = ()  # the command line's --set KEY=VALUE texts, handed to every process as given
    scenario_name: str = ""  # for the registry (ps); default: the scenario argument's file stem
    run_id: str | None = None  # None: a random one (the launcher's run_id)
    here: tuple[int, ...] | None = None  # the vehicles started on this host; None: every one (the rest join)
    router: str | None = None  # a Zenoh router elsewhere that every process connects to (none is started)
    router_listen: str | None = None  # start the run's router listening here (other hosts connect to it)


class Launcher:
    def __init__(self, cfg: LaunchConfig, sysids: Sequence[int], on_line: Callable[[str, str], None]) -> None:
        self.cfg = cfg
        self.sysids = list(sysids)
        self.on_line = on_line
        self.children: list[Child] = []
        self.run_id = cfg.run_id or new_run_id()
        self.here = list(cfg.here) if cfg.here is not None else list(self.sysids)
        self.remote = [s for s in self.sysids if s not in self.here]  # the vehicles other hosts fly (join)
        default_timeout = default_ready_timeout(len(self.here))
        self.ready_timeout_s = (
            cfg.ready_timeout_s
            if cfg.ready_timeout_s is not None
            else max(default_timeout, JOIN_TIMEOUT_S)
            if self.remote
            else default_timeout
        )
        self.registry: Path | None = None
        self.key_file: Path | None = None  # the run's sim key, for its tools (removed at the teardown)
        self.env = dict(os.environ)
        if not self.env.get(KEY_ENV):
            self.env[KEY_ENV] = secrets.token_hex(32)
        self.env["PYTHONUNBUFFERED"] = "1"
        try:
            usable = sorted(os.sched_getaffinity(0)) if cfg.pin else []
        except AttributeError:  # not on Linux: no affinity to set
            usable = []
        self.cores = cpu_plan(1 + len(self.here), usable)  # the ground's, then each vehicle's here by sysid
        self.routed = cfg.transport == "zenoh" and (
            cfg.router is not None
            or cfg.router_listen is not None
            or zenoh_routed(cfg.zenoh_topology, len(self.sysids), cfg.zenoh_config)
        )
        self.cpus: dict[str, int] = {}  # name -> the core it was put on
        self.folder_lock: RunFolderLock | None = None  # claimed by launch() unless given; released by teardown()
        self.progress: FlightProgress | None = None  # the ground's latest PROGRESS line
        self._registry_info: dict[str, Any] = {}
        self._registry_lock = threading.Lock()

    def common_args(self) -> list[str]:
        c = self.cfg
        a = ["--scenario", c.scenario, "--run-id", self.run_id, "--transport", c.transport]
        if c.zenoh_config:
            a += ["--zenoh-config", c.zenoh_config]
        return a + self.flight_args()

    def flight_args(self) -> list[str]:
        """What makes the flight this one on every command line that flies it (the processes', a ``join``'s):
        ``--seed``, ``--duration``, ``--solver`` and each ``--set``."""
        c = self.cfg
        a: list[str] = []
        if c.seed is not None:
            a += ["--seed", str(c.seed)]
        if c.duration_s is not None:
            a += ["--duration", repr(c.duration_s)]
        if c.solver:
            a += ["--solver", c.solver]
        a += [f"--set={text}" for text in c.overrides]  # one form, whatever the text starts with
        return a

    def start(self, name: str, argv: list[str], nice: int = 0) -> Child:
        logs = self.cfg.out / "logs"
        logs.mkdir(parents=True, exist_ok=True)
        log_path = logs / f"{name}.log"
        log = open(log_path, "w")  # noqa: SIM115 - the child's log, held by its pump thread, closed when it ends
        proc = subprocess.Popen(
            [sys.executable, *argv],
            stdout=subprocess.PIPE,
            stderr=log,
            stdin=subprocess.DEVNULL,
            text=True,
            env=self.env,
            start_new_session=True,
        )
        if nice:
            deprioritize(proc.pid, nice)
        child = Child(name, proc, log_path)
        self.children.append(child)
        (logs / "processes.json").write_text(json.dumps({ch.name: ch.proc.pid for ch in self.children}))
        self._update_registry(pids=self._pids())
        threading.Thread(target=_pump, args=(child, log, self._on_child_line), daemon=True).start()
        return child

    def _pids(self) -> dict[str, int]:
        return {"launcher": os.getpid(), **{ch.name: ch.proc.pid for ch in self.children}}

    def _on_child_line(self, name: str, line: str) -> None:
        if name.startswith("ground") and line.startswith("PROGRESS "):
            p = parse_progress(line)
            if p is not None:
                self.progress = p
                self._update_registry(
                    t_s=p.t_s,
                    duration_s=p.duration_s if math.isfinite(p.duration_s) else None,
                    real_time_factor=p.real_time_factor if math.isfinite(p.real_time_factor) else None,
                )
        self.on_line(name, line)

    def pin(self, child: Child, core: int | None) -> None:
        """Put every thread of ``child`` on ``core`` (threads it makes later inherit it from theirs). A child
        gone, a thread ended meanwhile, a core taken away since: that part runs where the OS puts it."""
        if core is None:
            return
        pinned = False
        done: set[int] = set()
        for _ in range(20):  # again until a look finds no thread not yet moved: one made meanwhile by a thread
            try:  # not yet moved (the ground starts one as its flight begins) is moved too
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
                    raise LaunchError(
                        f"{ch.name} exited with code {ch.proc.returncode} before it was ready:\n{ch.tail()}"
                    )
                if time.monotonic() > deadline:
                    raise LaunchError(
                        f"{ch.name} was not ready after {self.ready_timeout_s:.0f} s (a slow machine: "
                        f"give it longer with --ready-timeout S):\n{ch.tail()}"
                    )

    def launch(self) -> int:
        """Start everything and fly; returns the ground's exit code."""
        c = self.cfg
        t0 = time.monotonic()
        if self.folder_lock is None:
            self.folder_lock = claim_run_folder(c.out)
        self.folder_lock.set_owner(self.run_id)
        bus_args: list[str]
        endpoint = None
        routers: list[Child] = []  # the router of a routed run, ready before the rest
        if c.transport == "zenoh":
            endpoint = c.router or c.router_listen or f"tcp/127.0.0.1:{free_tcp_port()}"
            if self.routed:
                if c.router is None:  # the run's own router (on the address other hosts reach, if given)
                    routers.append(
                        self.start("router", ["-m", "sitl_formation.transport.zenoh_router", "--listen", endpoint])
                    )
                ground_bus = bus_args = ["--connect", endpoint, "--zenoh-mode", "client"]
            else:
                ground_bus = ["--listen", endpoint]
                bus_args = ["--connect", endpoint]
        else:
            base = free_udp_base(self.sysids)
            ground_bus = bus_args = ["--udp-base-port", str(base)]
        self._register(endpoint, None if c.transport == "zenoh" else int(bus_args[1]))
        (c.out / "logs").mkdir(parents=True, exist_ok=True)
        info = {
            "run_id": self.run_id,
            "zenoh_config": c.zenoh_config,
            "ready_timeout_s": self.ready_timeout_s,
            "zenoh_topology": ("routed" if self.routed else "mesh") if c.transport == "zenoh" else None,
        }
        (c.out / "logs" / "launch.json").write_text(json.dumps(info))
        ground_argv = [
            "-m",
            "ground",
            *self.common_args(),
            *ground_bus,
            "--out",
            str(c.out),
            "--clock",
            c.clock,
            "--ready-timeout",
            repr(self.ready_timeout_s),
        ]
        if not c.twin:
            ground_argv.append("--no-twin")
        if not c.figures:
            ground_argv.append("--no-figures")
        if c.gcs:
            ground_argv += ["--gcs", c.gcs]
            if c.gcs_remote:
                ground_argv.append("--gcs-remote")
        if c.gcs_per_vehicle is not None:
            ground_argv += ["--gcs-per-vehicle", str(c.gcs_per_vehicle)]
        # Everything starts at once: a vehicle's imports and JIT warm-up take longer than the ground needs to
        # listen, and a vehicle that connects early retries until the ground answers (or its timeout).
        ground = self.start("ground", ground_argv)
        vehicles = self.start_vehicles(bus_args)
        if self.remote:
            assert endpoint is not None
            print(
                f"sitl-formation run: vehicles {format_sysids(self.remote)} fly on other hosts; on each, with the "
                f"same ${KEY_ENV}: {self.join_command(endpoint)}  (the ground waits {self.ready_timeout_s:.0f} s "
                "for them)",
                file=sys.stderr,
                flush=True,
            )
        self.wait_ready([*routers, ground, *vehicles])
        self.ready_s = time.monotonic() - t0
        self._update_registry(state="flying")
        for child, core in zip([ground, *vehicles], self.cores, strict=False):
            self.pin(child, core)
        (c.out / "logs" / "launch.json").write_text(json.dumps({"startup_s": self.ready_s, **info, "cpus": self.cpus}))
        rc = ground.proc.wait()
        restarts = 0
        while (
            rc < 0
            and c.clock == "realtime"
            and restarts < MAX_GROUND_RESTARTS
            and any(v.proc.poll() is None for v in vehicles)
        ):
            # the ground died of a signal (a crash, SIGKILL): the vehicles fly on in real time; a new ground
            # attaches to the flight and logs to the next flight-N.tlog
            restarts += 1
            print(
                f"sitl-formation run: the ground died (signal {-rc}); starting a new one, which attaches to the flight",
                file=sys.stderr,
                flush=True,
            )
            ground = self.start(f"ground-{restarts + 1}", [*ground_argv, "--attach"])
            self.pin(ground, self.cores[0])
            rc = ground.proc.wait()
        deadline = time.monotonic() + 5.0  # they stop on the ground's last tick; give them a moment together
        for v in vehicles:
            with contextlib.suppress(subprocess.TimeoutExpired):
                v.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        for v in vehicles:  # the flight went on without it; the ground's summary records the loss
            if v.proc.returncode not in (0, None):
                print(
                    f"sitl-formation run: {v.name} ended with exit code {v.proc.returncode} during the flight:\n"
                    f"{v.tail()}",
                    file=sys.stderr,
                    flush=True,
                )
        return rc

    def start_vehicles(self, bus_args: Sequence[str]) -> list[Child]:
        """Start the vehicles of this host (:attr:`here`), every one at once."""
        lockstep_wait = "5.0" if self.cfg.clock == "lockstep" else "0"
        return [
            self.start(
                f"vehicle-{s}",
                ["-m", "vehicles", *self.common_args(), *bus_args, "--id", str(s), "--lockstep-wait", lockstep_wait],
                nice=vehicle_nice(len(self.sysids), os.cpu_count() or 1) if self.cfg.clock == "realtime" else 0,
            )
            for s in self.here
        ]

    def join_command(self, endpoint: str) -> str:
        """The ``sitl-formation join`` line that flies the remote vehicles of this flight on another host: its
        router, run id, scenario, overrides, clock and Zenoh configuration (its path here: the file, with its
        certificates, must be at that path on the other host too, or the line edited to where it is)."""
        import shlex

        c = self.cfg
        argv = ["sitl-formation", "join", endpoint, c.scenario, "--run-id", self.run_id]
        argv += ["--vehicles", format_sysids(self.remote), "--clock", c.clock, *self.flight_args()]
        if c.zenoh_config:
            argv += ["--zenoh-config", c.zenoh_config]
        return shlex.join(argv)

    def join(self, endpoint: str) -> int:
        """Fly this host's vehicles (:attr:`here`) in a flight whose ground and router are elsewhere: each connects
        to the router ``endpoint`` as a client (``sitl-formation join``). Waits until each is ready, then until
        each has ended; 0 when every one ended with 0, else the first other exit code. The ground supervises
        them as it does its own host's: it sees only the bus."""
        c = self.cfg
        if self.folder_lock is None:
            self.folder_lock = claim_run_folder(c.out)
        self.folder_lock.set_owner(self.run_id)
        (c.out / "logs").mkdir(parents=True, exist_ok=True)
        info = {
            "run_id": self.run_id,
            "router": endpoint,
            "vehicles": self.here,
            "ready_timeout_s": self.ready_timeout_s,
        }
        (c.out / "logs" / "launch.json").write_text(json.dumps(info))
        vehicles = self.start_vehicles(["--connect", endpoint, "--zenoh-mode", "client"])
        self.wait_ready(vehicles)
        rcs = [v.proc.wait() for v in vehicles]
        for v, rc in zip(vehicles, rcs, strict=True):
            if rc != 0:
                print(
                    f"sitl-formation join: {v.name} ended with exit code {rc}:\n{v.tail()}", file=sys.stderr, flush=True
                )
        return next((rc for rc in rcs if rc != 0), 0)

    def _register(self, endpoint: str | None, udp_base: int | None) -> None:
        from sitl_formation.host.keys import private_dir

        d = runs_dir()
        try:
            private_dir(d)
        except OSError as e:  # the flight does not depend on it; ps, link, monitor and stop will not find it
            print(f"sitl-formation run: {e}; this flight is not registered", file=sys.stderr, flush=True)
            return
        self.registry = d / f"{self.run_id}.json"
        info: dict[str, Any] = {
            "run_id": self.run_id,
            "transport": self.cfg.transport,
            "connect": [endpoint] if endpoint else [],
            "zenoh_mode": "client" if self.routed else "peer",
            "udp_base_port": udp_base,
            "sysids": self.sysids,
            "out": str(self.cfg.out.resolve()),
            "launcher_pid": os.getpid(),
            "started": time.time(),
            "clock": self.cfg.clock,
            "scenario": self.cfg.scenario_name or Path(self.cfg.scenario).stem,
            "state": "starting",
            "t_s": None,
            "duration_s": None,
            "real_time_factor": None,
            "pids": self._pids(),
        }
        with self._registry_lock:
            self._registry_info = info
        self._update_registry()
        self.write_run_key_file()

    def write_run_key_file(self) -> None:
        """The run's sim key, where its tools look for it (:func:`~sitl_formation.host.keys.client_sim_key`)."""
        from sitl_formation.host.keys import sim_key_path, write_key_file
        from sitl_formation.messages.signing import PURPOSE_SIM, parse_key, run_key

        path = sim_key_path(runs_dir(), self.run_id)
        for stale in path.parent.glob("*.key"):  # of launchers killed before their teardown: no entry left
            if not stale.with_suffix(".json").exists():
                stale.unlink(missing_ok=True)
        try:
            fleet = parse_key(self.env[KEY_ENV].encode(), f"environment variable {KEY_ENV}")
            path.unlink(missing_ok=True)  # a run id is fresh: a file of that name is stale (or planted)
            write_key_file(path, run_key(fleet, self.run_id, PURPOSE_SIM))
        except ValueError as e:
            raise LaunchError(str(e)) from None
        except OSError as e:
            raise LaunchError(f"the run's key file {path}: {e.strerror or e}") from None
        self.key_file = path

    def _update_registry(self, **fields: Any) -> None:
        """Rewrite the registry entry with ``fields`` changed; atomically (a reader sees the old or the new)."""
        with self._registry_lock:
            if self.registry is None or not self._registry_info:
                return
            self._registry_info.update(fields)
            tmp = self.registry.with_name(self.registry.name + ".tmp")
            try:
                tmp.unlink(missing_ok=True)
                fd = os.open(tmp, os.O_WRONLY | os.O_CREAT | os.O_EXCL | os.O_NOFOLLOW, 0o600)
                with os.fdopen(fd, "w") as f:
                    f.write(json.dumps(self._registry_info))
                os.replace(tmp, self.registry)
            except OSError as e:  # the flight does not depend on it; ps and link would miss an update
                print(f"sitl-formation run: registry {self.registry}: {e}", file=sys.stderr, flush=True)

    def interrupt(self) -> None:
        """Ask the ground to end the flight (it still writes the run folder)."""
        self._update_registry(state="stopping")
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
            with contextlib.suppress(subprocess.TimeoutExpired):
                ch.proc.wait(timeout=max(0.0, deadline - time.monotonic()))
        for ch in self.children:  # the group too: anything a child started
            _killpg(ch.proc.pid, signal.SIGKILL)
            with contextlib.suppress(subprocess.TimeoutExpired):
                ch.proc.wait(timeout=2.0)
        if self.registry is not None:
            with self._registry_lock:
                self._registry_info = {}  # no pump thread writes it again
                self.registry.unlink(missing_ok=True)
        if self.key_file is not None:
            self.key_file.unlink(missing_ok=True)
            self.key_file = None
        if self.folder_lock is not None:
            self.folder_lock.release()


def _killpg(pgid: int, sig: int) -> None:
    with contextlib.suppress(ProcessLookupError, PermissionError):
        os.killpg(pgid, sig)


def launcher_alive(info: dict[str, Any]) -> bool:
    """Whether the launcher of registry entry ``info`` still runs: its pid is alive, not a zombie, and (where
    ``/proc`` says when it started) started no later than the entry was written, so a pid the system gave to
    another process since a launcher was killed is not taken for it."""
    try:
        pid = int(info["launcher_pid"])
        if pid <= 0:
            return False
        os.kill(pid, 0)
    except (OSError, KeyError, ValueError, TypeError, OverflowError):
        return False
    try:
        if os.stat(f"/proc/{pid}").st_uid != os.getuid():  # another user's process: no launcher of ours
            return False
        with open(f"/proc/{pid}/stat") as f:
            fields = f.read().rsplit(")", 1)[-1].split()
        if fields[0] == "Z":  # exited, not yet reaped: flies nothing
            return False
        with open("/proc/stat") as f:
            btime = next(float(line.split()[1]) for line in f if line.startswith("btime "))
        started_s = btime + int(fields[19]) / os.sysconf("SC_CLK_TCK")
        return started_s <= _num(info.get("started")) + 2.0  # btime is whole seconds
    except (OSError, IndexError, ValueError, StopIteration):
        return True  # no /proc: kill(0) said it is there


def list_runs() -> list[dict[str, Any]]:
    """The registry entries of the flights alive on this machine (their launcher is running), oldest first."""
    d = runs_dir()
    try:
        exists = private_dir(d, create=False)
    except RegistryError as e:
        print(f"sitl-formation: {e}; no registered flight is read from it", file=sys.stderr)
        return []
    entries = []
    for p in d.glob("*.json") if exists else []:
        problem = _entry_problem(p)
        if problem is not None:
            print(f"sitl-formation: registry entry {p} ignored: {problem}", file=sys.stderr)
            continue
        try:
            with open(p, encoding="utf-8") as f:
                info = json.loads(f.read(MAX_ENTRY_BYTES))
        except (OSError, ValueError, RecursionError):
            continue
        if not (isinstance(info, dict) and "run_id" in info and launcher_alive(info)):
            continue
        if info.get("run_id") != p.stem:
            print(f"sitl-formation: registry entry {p} ignored: it names run {info.get('run_id')!r}", file=sys.stderr)
            continue
        entries.append(info)
    return sorted(entries, key=lambda e: (_num(e.get("started")), str(e.get("run_id"))))


def _num(x: Any) -> float:
    try:
        return float(x)
    except (TypeError, ValueError):
        return 0.0


def find_run(run_id: str | None, how: str = "--run-id ID") -> dict[str, Any]:
    """The registry entry of a live run: the one whose run id (or run folder) is ``run_id``; given None, the only
    one alive. :class:`LookupError` when there is none, :class:`AmbiguousRunError` (a LookupError) when
    ``run_id`` is None and several are alive: a tool never guesses which flight a command is for (``how``, in
    that error's message, says how to name one)."""
    d = runs_dir()
    entries = list_runs()
    if run_id is None:
        if not entries:
            raise LookupError(f"no flight is running at all (looked in {d})")
        if len(entries) > 1:
            raise AmbiguousRunError(entries, how)
        return entries[0]
    found = [e for e in entries if e.get("run_id") == run_id]
    if not found:
        try:
            folder = str(Path(run_id).resolve())
        except (OSError, RuntimeError, ValueError):
            folder = None
        found = [e for e in entries if folder is not None and e.get("out") == folder]
    if not found:
        alive = f" (running: {', '.join(str(e['run_id']) for e in entries)})" if entries else ""
        raise LookupError(f"no flight is running with run id {run_id}{alive}")
    return found[-1]


def format_run_brief(info: dict[str, Any]) -> str:
    """``RUN_ID (scenario, clock, folder)`` of a registry entry: how tools name a flight in one line."""
    return (
        f"{info.get('run_id', '?')} ({info.get('scenario', '?')}, {info.get('clock', '?')}, "
        f"{short_path(str(info.get('out', '?')))})"
    )


def short_path(path: str) -> str:
    """``path`` relative to the working directory when it is inside it, else as it is."""
    try:
        return str(Path(path).relative_to(Path.cwd()))
    except (ValueError, OSError):
        return path


def run_id_of(folder: Path) -> str | None:
    """The run id of the flight a run folder holds (``logs/launch.json``, else the start event of
    ``events.jsonl``); None for a folder no launcher made (``simulate``, a twin)."""
    rid = _folder_run_id(folder)
    if rid is not None:
        return rid
    try:
        with open(folder / "events.jsonl") as f:
            for line in f:
                try:
                    e = json.loads(line)
                except ValueError:
                    continue
                if isinstance(e, dict) and e.get("event") in ("start", "attach") and e.get("run_id"):
                    return str(e["run_id"])
    except OSError:
        pass
    return None
