"""The ``sitl-formation`` command: its parser (options, help, exit codes) and one handler per subcommand.
The handlers load and validate the scenario once (file, then ``--set`` overrides, then the
``--seed`` / ``--duration`` shorthands; :func:`_load`), then fly it in process (``simulate``,
``compare``) or as real processes (``run``, which hands the same overrides to every process),
or talk to a running flight (``link``, ``monitor``, ``ps``, ``stop``), or rebuild reports from logs
(``report``).
Bad input is one line on stderr naming what is wrong and exit code 2 (:data:`EXIT_USAGE`); a
failure while flying is exit code 1; ``run`` ended by a signal (Ctrl-C, SIGHUP, SIGTERM, ``stop``)
exits 128 + the signal's number; help and errors of a subcommand show that subcommand's usage.

The top of the package: it may import anything below it (analysis and the launcher lazily, per subcommand); nothing imports it but ``__main__``.
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import stat
import subprocess
import sys
import textwrap
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager, suppress
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from sitl_formation.errors import ScenarioError
from sitl_formation.extras import missing_analysis
from sitl_formation.names import SOLVERS

if TYPE_CHECKING:
    from sitl_formation.config.scenario import Scenario
    from sitl_formation.launch.launcher import FlightProgress

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2

PROG = "sitl-formation"

DESCRIPTION = """\
Software-in-the-loop leader-follower UAV formation flight under communication
failure: each UAV flies nonlinear model predictive tracking control on extended
Kalman filters, shares its state and plan over MAVLink 2 (Zenoh or UDP), and
falls back to its radar when the links die. A ground process keeps the clock,
writes a tlog and a run folder (summary, the paper's Table I and figures), and
bridges to MAVProxy or QGroundControl."""

EPILOG = """\
SCENARIO is a packaged name (`sitl-formation scenarios` lists them) or a path to a
TOML file. On run, simulate and compare, --set KEY=VALUE changes any field of it
(repeatable; dotted TOML keys, array elements by index from 0; VALUE read as TOML,
a bare word as a string), validated like the file.

examples:
  sitl-formation run                                   the paper's flight: 3 UAVs, links killed at 30 s
  sitl-formation simulate --set noise.radar_std_m=5 --set faults.0.at_s=20
  sitl-formation run --clock realtime &  sitl-formation link kill
  sitl-formation scenarios paper                       the TOML of a scenario: every field --set can change
  sitl-formation COMMAND -h                            a command's options and defaults

exit codes:
  0    done
  1    a failure while flying (a process died, the flight did not complete), or the
       flight to talk to did not answer
  2    bad input: an invalid scenario, --set, option or run folder (one line on stderr
       naming it)
  130  interrupted (Ctrl-C; run: 128 + the signal, 129 SIGHUP, 143 SIGTERM or stop); the run
       folder has what was flown"""

SET_HELP = (
    "set a scenario field: a dotted TOML key and a TOML value (a bare word is a string), e.g. "
    "noise.radar_std_m=5, control.solver=costate, faults.0.at_s=20 (an array's element by index from 0, "
    "also faults[0].at_s), 'faults=[]'; repeatable, applied in order, then --seed and --duration "
    "(default: none, the scenario as written)"
)


class _HelpFormatter(argparse.RawDescriptionHelpFormatter):
    """Descriptions and epilogs keep their line breaks; an option's help ends with its default when it
    has one worth saying (not None, not a flag's False) and the help does not already say it."""

    def __init__(self, prog: str, **kwargs: Any) -> None:
        kwargs.setdefault("max_help_position", 28)
        super().__init__(prog, **kwargs)
        self._action_max_length = 18  # a floor: the commands' help in one column, whatever their names' lengths

    def _get_help_string(self, action: argparse.Action) -> str | None:
        text = action.help or ""
        default = action.default
        if (
            "default" in text
            or default is None
            or default is False
            or default == []
            or default is argparse.SUPPRESS
            or not (action.option_strings or action.nargs == "?")
        ):
            return text
        return text + " (default: %(default)s)"


class _SubcommandParser(argparse.ArgumentParser):
    """A subcommand's parser: arguments it does not know are its error, shown with its own usage.

    (argparse's subparsers hand unknown arguments up to the top-level parser, whose error shows the
    top-level usage: ``sitl-formation run --bogus`` would not say what ``run`` takes.)
    """

    def parse_known_args(  # type: ignore[override]
        self, args: Sequence[str] | None = None, namespace: argparse.Namespace | None = None
    ) -> tuple[argparse.Namespace, list[str]]:
        ns, extras = super().parse_known_args(args, namespace)
        if extras:
            self.error(f"unrecognized arguments: {' '.join(extras)}")
        return ns, extras


def build_parser() -> argparse.ArgumentParser:
    from sitl_formation import version

    p = argparse.ArgumentParser(prog=PROG, description=DESCRIPTION, epilog=EPILOG, formatter_class=_HelpFormatter)
    p.add_argument(
        "--version", action="version", version=f"%(prog)s {version()}", help="print the installed version and exit"
    )
    sub = p.add_subparsers(
        dest="command", required=True, title="commands", metavar="COMMAND", parser_class=_SubcommandParser
    )

    def command(name: str, summary: str, details: str = "") -> argparse.ArgumentParser:
        text = summary[0].upper() + summary[1:] + "." + (f"\n\n{textwrap.fill(details, 80)}" if details else "")
        return sub.add_parser(name, help=summary, description=text, formatter_class=_HelpFormatter)

    def scenario_args(sp: argparse.ArgumentParser, out: str, required: bool = False) -> None:
        sp.add_argument(
            "scenario",
            nargs=None if required else "?",
            default=None if required else "paper",
            metavar="SCENARIO",
            help="a packaged name (`sitl-formation scenarios` lists them) or a TOML file",
        )
        sp.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=SET_HELP)
        sp.add_argument(
            "--duration",
            type=float,
            metavar="S",
            help="fly S seconds of the scenario, its faults after that dropped "
            "(--set duration_s=S; default: the scenario's duration_s)",
        )
        sp.add_argument(
            "--solver",
            choices=SOLVERS,
            help="the NMPTC solver: newton (projected Newton, exact Hessian) or costate (the paper's "
            "gradient method) (default: the scenario's control.solver)",
        )
        sp.add_argument("--out", type=Path, metavar="DIR", help=f"run folder to write (default: {out})")
        sp.add_argument("--no-progress", action="store_true", help="no progress bar on stderr")

    def flight_output_args(sp: argparse.ArgumentParser) -> None:
        """What a flight's run folder may leave out: the twin (and so Table I), the figures."""
        sp.add_argument(
            "--no-twin",
            action="store_true",
            help="skip the communication-based twin (the same flight, links kept): no table1.md",
        )
        sp.add_argument(
            "--no-figures",
            action="store_true",
            help="skip the figures (summary.json, the logs and Table I are still written; `report` draws them later)",
        )

    def seed_arg(sp: argparse.ArgumentParser) -> None:
        sp.add_argument(
            "--seed",
            type=int,
            metavar="N",
            help="seed of every random draw (--set seed=N; default: the scenario's seed)",
        )

    s = command(
        "simulate",
        "fly every vehicle in one process over the in-memory link",
        "The same brain and radio model as `run`, without processes or a network: a lockstep `run` of "
        "the same scenario and seed gives the same flight.",
    )
    scenario_args(s, "runs/simulate-NAME-seedN")
    seed_arg(s)
    flight_output_args(s)

    c = command(
        "compare",
        "Table I: communication- vs sensor-based over several seeds",
        "Each seed is flown twice with the scenario's solver (links killed as the scenario says, and kept), "
        "and twice with the other solver for the replayed time ratio of both; the table gives the mean "
        "costs and formation errors with 95 % intervals, and what the ratios are made of.",
    )
    scenario_args(c, "runs/compare-NAME")
    c.add_argument("--seeds", type=int, required=True, metavar="K", help="number of seeds to fly (required)")
    c.add_argument("--first-seed", type=int, default=1, metavar="N", help="the first seed; then N+1 .. N+K-1")

    w = command(
        "sweep",
        "Table I and formation errors as one scenario field takes several values",
        "Each value is flown as `compare` flies a scenario (every seed sensor-based and as its "
        "communication-based twin, every solver call replayed for the time ratio); the table (sweep.md, "
        "sweep.json) and the figure (sweep.png) give the ratios and the worst wingman's formation error with "
        "95 % intervals over seeds. FIELD is a --set key; a [*] in it stands for every element of that array "
        "that has the rest (vehicles[*].start.radius_m: every wingman's start radius).",
    )
    scenario_args(w, "runs/sweep-NAME-FIELD", required=True)
    w.add_argument("field", metavar="FIELD", help="the scenario field to sweep, as --set names it (noise.radar_std_m)")
    w.add_argument("values", nargs="+", metavar="VALUE", help="its values, TOML as --set reads them")
    w.add_argument("--seeds", type=int, required=True, metavar="K", help="number of seeds per value (required)")
    w.add_argument("--first-seed", type=int, default=1, metavar="N", help="the first seed; then N+1 .. N+K-1")
    w.add_argument(
        "--repeats", type=int, default=3, metavar="R", help="times each solver call is replayed (0: no time ratio)"
    )
    w.add_argument("--no-figure", action="store_true", help="skip sweep.png")

    r = command(
        "run",
        "fly the scenario as real processes (ground + one per UAV) on localhost",
        "The ground keeps the clock, logs flight.tlog and writes the run folder; every process flies the "
        "same scenario, --set overrides included.",
    )
    scenario_args(r, "runs/run-NAME-seedN")
    seed_arg(r)
    r.add_argument(
        "--clock",
        choices=("lockstep", "realtime"),
        default="lockstep",
        help="lockstep: each tick once every vehicle finished the last, as fast as the machine goes, "
        "the same flight as simulate; realtime: 10 Hz by the wall clock (link, monitor and ground "
        "stations join it)",
    )
    r.add_argument(
        "--transport",
        choices=("zenoh", "udp"),
        default="zenoh",
        help="how the processes reach each other: zenoh (a peer mesh, or routed from 10 vehicles) or "
        "udp (plain UDP on localhost)",
    )
    r.add_argument(
        "--ready-timeout",
        type=float,
        default=None,
        metavar="S",
        help="s to wait for every process to be ready (default: 30 s + 3 s x vehicles / cores)",
    )
    r.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a zenoh JSON5 configuration file handed to every process ({sysid} in the path: each "
        "process's sysid) (default: the scenario's [transport] zenoh_config, else none)",
    )
    flight_output_args(r)
    r.add_argument(
        "--gcs",
        metavar="udp:HOST:PORT",
        help="forward telemetry to a ground station (MAVProxy, QGroundControl) (default: none)",
    )
    r.add_argument(
        "--gcs-remote",
        action="store_true",
        help="let the GCS bridge answer a ground station on another host: it binds the one interface "
        "that routes there (default: loopback only, and a remote --gcs is refused)",
    )
    r.add_argument(
        "--gcs-per-vehicle",
        type=int,
        nargs="?",
        const=5760,
        metavar="BASE",
        help="give each vehicle its own MAVLink endpoint, a TCP server a ground station connects to: vehicle N "
        "on 127.0.0.1:BASE + 10 (N - 1), as sim_vehicle.py -I N-1 (default BASE: 5760; "
        "mavproxy.py --master tcp:127.0.0.1:5760 is vehicle 1)",
    )
    r.add_argument(
        "--zenoh-topology",
        choices=("auto", "mesh", "routed"),
        default="auto",
        help="mesh: every process links to every other; routed: all through a router process "
        "the launcher starts; auto: routed from 10 vehicles on, unless --zenoh-config",
    )
    r.add_argument(
        "--no-pin",
        action="store_true",
        help="let the OS place the processes (default: each on one core, the work evened out over the cores)",
    )

    r.add_argument(
        "--vehicles",
        metavar="LIST",
        help="the vehicles this host starts, as sysids and ranges (1-25,30); the others fly on other hosts, "
        "which `sitl-formation join` (the line `run` prints) through the router (--router-listen or --router) "
        "(default: every vehicle)",
    )
    routers = r.add_mutually_exclusive_group()
    routers.add_argument(
        "--router-listen",
        metavar="ENDPOINT",
        help="route the flight through a Zenoh router the launcher starts listening on ENDPOINT "
        "(tcp/ADDRESS:PORT, an address of this host that the other hosts reach) (default: loopback)",
    )
    routers.add_argument(
        "--router",
        metavar="ENDPOINT",
        help="route the flight through the Zenoh router at ENDPOINT (`sitl-formation router`, or zenohd), "
        "started elsewhere (default: the launcher's own)",
    )

    j = command(
        "join",
        "fly some vehicles of a flight whose ground runs on another host",
        "Starts the vehicles --vehicles names, each connected to the flight's Zenoh router as a client; they fly "
        "the flight the ground keeps (lockstep or real time) and end with it. The scenario, --seed, --duration, "
        "--set and --clock must be the ground's (the ground refuses a vehicle that flies another scenario or "
        "clock), and so must $SITL_FORMATION_KEY: `run --vehicles` prints the line to type.",
    )
    j.add_argument("router", metavar="ENDPOINT", help="the flight's Zenoh router, tcp/ADDRESS:PORT")
    scenario_args(j, "runs/join-RUN_ID")
    seed_arg(j)
    j.add_argument("--run-id", required=True, metavar="ID", help="the flight's run id (`run` prints it) (required)")
    j.add_argument("--vehicles", required=True, metavar="LIST", help="sysids and ranges to fly here (26-50) (required)")
    j.add_argument(
        "--clock", choices=("lockstep", "realtime"), default="lockstep", help="the flight's clock, as `run` was given"
    )
    j.add_argument(
        "--ready-timeout",
        type=float,
        default=None,
        metavar="S",
        help="s to wait for the vehicles to be ready (every vehicle of the flight, on every host, up) (default: 600)",
    )
    j.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a zenoh JSON5 configuration file for every vehicle ({sysid} in the path: each one's), as `run` "
        "takes it (default: the scenario's [transport] zenoh_config, else none)",
    )

    ro = command(
        "router",
        "run a Zenoh router for flights spread over hosts",
        "A Zenoh session in router mode listening on ENDPOINT, until Ctrl-C: `run --router ENDPOINT` and `join "
        "ENDPOINT` connect their processes to it. Access control and TLS are Zenoh's configuration "
        "(docs/zenoh-security.md).",
    )
    ro.add_argument("listen", metavar="ENDPOINT", help="where it listens, tcp/ADDRESS:PORT")
    ro.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="a zenoh JSON5 configuration file for the router (TLS listeners, user/password, access control) "
        "(default: none)",
    )

    lk = command(
        "link",
        "kill, restore or degrade v2v links of a running flight",
        "In the radio model (the vehicles find out from stale data), or with --hard as a real outage.",
    )
    lk.add_argument(
        "action",
        choices=("kill", "restore", "degrade"),
        help="kill: cut the links; restore: bring them back; degrade: set --loss and --latency",
    )
    lk.add_argument("--from", dest="src", type=int, metavar="SYSID", help="sender sysid (default: every vehicle)")
    lk.add_argument("--to", dest="dst", type=int, metavar="SYSID", help="receiver sysid (default: every vehicle)")
    lk.add_argument("--loss", type=float, default=0.0, metavar="P", help="degrade: loss probability, 0..1")
    lk.add_argument("--latency", type=float, default=0.0, metavar="S", help="degrade: latency, s")
    lk.add_argument(
        "--hard",
        action="store_true",
        help="a real outage: the v2v transport of the --from vehicle (default all) is closed / reopened",
    )
    lk.add_argument(
        "--run-id", metavar="ID", help="the flight: its run id or run folder (default: the only one running)"
    )
    lk.add_argument(
        "--timeout",
        type=float,
        default=5.0,
        metavar="S",
        help="s to wait for the ground to take the command (exit 1 after)",
    )
    lk.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="the zenoh configuration of a secured run, see docs/zenoh-security.md (default: none)",
    )

    fm = command(
        "formation",
        "give a running flight's wingmen a new formation",
        "The leader broadcasts it with its reports: each wingman takes its slot when it hears the leader, so "
        "with the links down nobody does until they come back. The pattern's slots go to the wingmen nearest "
        "them.",
    )
    fm.add_argument("action", choices=("set",), help="set: a new formation")
    fm.add_argument("pattern", choices=("vee", "echelon", "line"), help="vee, echelon or line (abreast)")
    fm.add_argument("--spacing", type=float, required=True, metavar="M", help="the pattern's spacing, m")
    fm.add_argument("--side", choices=("right", "left"), default="right", help="echelon: its side (default right)")
    fm.add_argument(
        "--run-id", metavar="ID", help="the flight: its run id or run folder (default: the only one running)"
    )
    fm.add_argument("--timeout", type=float, default=5.0, metavar="S", help="s to wait for the ground (exit 1 after)")
    fm.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="the zenoh configuration of a secured run, see docs/zenoh-security.md (default: none)",
    )

    rp = command(
        "report",
        "rebuild a run's summary, Table I and figures from its logs, or compare two runs",
        "Reads only flight.tlog and events.jsonl (which carries the scenario and its overrides).",
    )
    rp.add_argument("run_dir", type=Path, metavar="RUN_DIR", help="a run folder (flight.tlog, events.jsonl)")
    rp.add_argument(
        "run_dir_b",
        type=Path,
        nargs="?",
        metavar="RUN_DIR_B",
        help="a second run folder: Table I with RUN_DIR communication-based and this one sensor-based "
        "(default: none, RUN_DIR alone)",
    )
    rp.add_argument(
        "--out", type=Path, metavar="DIR", help="folder to write (default: RUN_DIR/report, or RUN_DIR_B/report-vs-NAME)"
    )

    mo = command("monitor", "watch a running flight: a live table per vehicle")
    mo.add_argument(
        "--run-id", metavar="ID", help="the flight: its run id or run folder (default: the only one running)"
    )
    mo.add_argument(
        "--connect",
        metavar="ENDPOINT",
        help="a zenoh endpoint of the flight on another machine; needs --run-id (default: from the run registry)",
    )
    mo.add_argument("--once", action="store_true", help="print one snapshot and exit (exit 1: no flight runs)")
    mo.add_argument("--json", action="store_true", help="as JSON (with --once: one object; else one per line)")
    mo.add_argument(
        "--zenoh-config",
        metavar="FILE",
        help="the zenoh configuration of a secured run, see docs/zenoh-security.md (default: none)",
    )

    pl = command(
        "ps",
        "list the flights running on this machine",
        "One line each: run id, scenario, clock, transport, sim time, folder, pids.",
    )
    pl.add_argument("--json", action="store_true", help="as JSON: a list of their registry entries")

    st = command("stop", "end a running flight as Ctrl-C does (the partial summary is written)")
    st.add_argument("run", nargs="?", metavar="RUN", help="its run id or run folder (default: the only one running)")
    st.add_argument("--timeout", type=float, default=60.0, metavar="S", help="s to wait for the flight to end")

    sc = command(
        "scenarios",
        "list the packaged scenarios, or print one's TOML",
        "One line each: name, vehicles, duration, description. With a SCENARIO, its TOML text (every "
        "field, with its comments): the keys --set can change.",
    )
    sc.add_argument(
        "scenario",
        nargs="?",
        default=None,
        metavar="SCENARIO",
        help="a packaged name or a TOML file: print its text (default: list the packaged ones)",
    )

    command(
        "warmup",
        "compile the numba kernels into numba's cache now",
        "run, simulate and compare do it themselves, once, when the cache is cold (a fresh clone, a new numba, "
        "an edited kernel); this does it ahead, e.g. when building an image. Exit 1 if compiling failed.",
    )
    return p


@contextmanager
def _progress(enabled: bool, label: str) -> Iterator[Callable[[int, int], None]]:
    if not enabled:
        yield lambda k, n: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn(label),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
    ) as bar:
        task = bar.add_task(label, total=1.0)

        def update(k: int, n: int) -> None:
            if k == n or k % 25 == 0:
                bar.update(task, completed=k / n)

        yield update


def _endpoints_problem(sysids: list[int], base: int) -> str | None:
    """Why the vehicles' endpoints cannot listen from ``base`` (ports out of range, one taken), or None."""
    import socket

    from ground.gcs_endpoint import endpoint_port, endpoint_problem

    problem = endpoint_problem(sysids, base)
    if problem is not None:
        return problem
    for sysid in sysids:
        port = endpoint_port(sysid, base)
        probe = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        try:
            probe.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            probe.bind(("127.0.0.1", port))
        except OSError as e:
            return (
                f"--gcs-per-vehicle {base}: vehicle {sysid}'s port {port} is not free ({e.strerror}): give another BASE"
            )
        finally:
            probe.close()
    return None


def _kernels_ready(progress: bool) -> bool:
    """Compile the numba kernels first if numba's cache is cold (a fresh clone, a new numba, an edited kernel),
    saying so, so that no process of the flight compiles them itself (:mod:`~sitl_formation.launch.precompile`). False
    (and a line on stderr) if compiling failed."""
    from sitl_formation.launch.precompile import GROUPS, WarmupError, cache_dir, compile_kernels, is_warm

    warm = is_warm()
    if warm:
        return True
    if warm is None:
        print(
            "sitl-formation: numba has no writable cache directory (set NUMBA_CACHE_DIR to one): every "
            "process compiles the kernels for itself, which takes long",
            file=sys.stderr,
        )
        return True
    from rich.console import Console

    console = Console(stderr=True, highlight=False)
    console.print(
        f"sitl-formation: compiling the numba kernels, first run only: {len(GROUPS)} parts over the "
        f"cores, then a check; later runs load them from numba's cache in {cache_dir()}",
        soft_wrap=True,
    )
    try:
        if progress and console.is_terminal:
            from rich.progress import (
                BarColumn,
                MofNCompleteColumn,
                Progress,
                SpinnerColumn,
                TextColumn,
                TimeElapsedColumn,
            )

            with Progress(
                SpinnerColumn(),
                TextColumn("compiling the numba kernels"),
                BarColumn(),
                MofNCompleteColumn(),
                TimeElapsedColumn(),
                console=console,
                transient=True,
            ) as bar:
                task = bar.add_task("compile", total=len(GROUPS) + 1)

                def done(g: Any) -> None:
                    bar.update(task, advance=1)
                    console.print(f"  {g.name} kernels: {g.wall_s:.1f} s")

                wall = compile_kernels(on_done=done)
        else:
            wall = compile_kernels(on_done=lambda g: console.print(f"  {g.name} kernels: {g.wall_s:.1f} s"))
    except WarmupError as e:
        print(f"sitl-formation: {e}", file=sys.stderr)
        return False
    console.print(f"sitl-formation: kernels compiled in {wall:.0f} s")
    return True


def format_progress(run_id: str, progress: FlightProgress | None) -> str:
    """The progress bar's text: ``run ID  t = 12.3 / 150.0 s  real-time factor 2.45`` (``starting`` before the
    ground's first status)."""
    if progress is None:
        return f"run {run_id}  starting"
    return (
        f"run {run_id}  t = {progress.t_s:.1f} / {progress.duration_s:.1f} s  "
        f"real-time factor {progress.real_time_factor:.2f}"
    )


@contextmanager
def _run_progress(enabled: bool, run_id: str) -> Iterator[Callable[[FlightProgress], None]]:
    """``run``'s bar: moved by every status of the ground (:class:`~sitl_formation.launch.launcher.FlightProgress`), in
    sim time, with the run id, t / duration and the real-time factor (:func:`format_progress`)."""
    if not enabled:
        yield lambda p: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}"),
        BarColumn(),
        TextColumn("{task.percentage:>3.0f}%"),
        TimeElapsedColumn(),
        console=Console(stderr=True),
        transient=True,
    ) as bar:
        task = bar.add_task(format_progress(run_id, None), total=1.0)

        def update(p: FlightProgress) -> None:
            bar.update(task, completed=p.fraction, description=format_progress(run_id, p))

        yield update


class _Interrupted(KeyboardInterrupt):
    """A signal that ends ``run``'s flight as Ctrl-C does: ``signum`` says which."""

    def __init__(self, signum: int) -> None:
        super().__init__(signal.Signals(signum).name)
        self.signum = signum


def _detach_terminal() -> None:
    """The terminal hung up: point stdin, stdout and stderr that were on it (a character device other than
    /dev/null) at /dev/null, so that nothing written from now on (the bar, the last lines) fails."""
    try:
        null = os.stat(os.devnull).st_rdev
        fd_null = os.open(os.devnull, os.O_RDWR)
    except OSError:
        return
    for fd in (0, 1, 2):
        try:
            st = os.fstat(fd)
            if stat.S_ISCHR(st.st_mode) and st.st_rdev != null:
                os.dup2(fd_null, fd)
        except OSError:
            pass
    os.close(fd_null)


@contextmanager
def _signals_end_the_flight() -> Iterator[Callable[[], None]]:
    """SIGHUP (the terminal closed), SIGTERM (``stop``, ``kill``) and SIGINT (Ctrl-C) raise
    :class:`_Interrupted` in the main thread, so that each ends the flight the same way; a signal ignored from
    the start stays ignored (``nohup``: SIGHUP; a background job of a script: SIGINT). The callable yielded makes
    further signals
    no-ops (for the teardown, which nothing may cut short). The old handlers come back at the end."""
    quiet = [False]

    def on_signal(signum: int, frame: FrameType | None) -> None:
        if signum == signal.SIGHUP:
            _detach_terminal()
        if not quiet[0]:
            raise _Interrupted(signum)

    sigs = [s for s in (signal.SIGHUP, signal.SIGTERM, signal.SIGINT) if signal.getsignal(s) is not signal.SIG_IGN]
    old = {sig: signal.signal(sig, on_signal) for sig in sigs}
    try:
        yield lambda: quiet.__setitem__(0, True)
    finally:
        for sig, handler in old.items():
            signal.signal(sig, handler)


def _say(line: str) -> None:
    """A line on stderr that never fails (a reader gone, a terminal hung up)."""
    with suppress(OSError, ValueError):
        print(line, file=sys.stderr, flush=True)


def load_from_args(args: argparse.Namespace, extra: dict[str, Any] | None = None) -> Scenario:
    """The scenario of ``args``: the file, then ``--set`` in order, then ``--seed`` and ``--duration``
    (:func:`~sitl_formation.host.procs.overrides_from_args`, as every process of a run reads them), then
    ``extra``; ScenarioError (one line naming the key) if any is invalid."""
    from sitl_formation.config.load import load_scenario
    from sitl_formation.host.procs import overrides_from_args

    overrides = {**overrides_from_args(args), **(extra or {})}
    return load_scenario(args.scenario, overrides=overrides or None)


def format_flight(summary: dict[str, Any]) -> str:
    """A few lines on a flight, for the terminal (vehicles named by sysid: ``report.vehicle_name``)."""
    from sitl_formation.analysis.report import vehicle_name

    lines = [
        f"{summary['scenario']}: seed {summary['seed']}, {summary['duration_s']:.1f} s, solver {summary['solver']}, "
        f"wall {summary['wall_time_s']:.2f} s"
    ]
    for v in summary["vehicles"]:
        st = v["solve_time_s"]
        line = (
            f"  {vehicle_name(v['sysid'], v['role']):>11s}: cost {v['total_cost']:12.1f}  "
            f"solve median {st['median'] * 1e3:6.3f} ms"
        )
        if v["role"] == "wingman":
            by = v["formation_error_rms_by_mode_m"]

            def fmt(x: float | None) -> str:
                return "  -  " if x is None else f"{x:5.2f}"

            line += (
                f"  formation rms {fmt(v['formation_error_rms_m'])} m (comm {fmt(by['comm'])}, radar {fmt(by['radar'])})"
                f"  modes " + ", ".join(f"{m['mode']}@{m['t_s']:.1f}s" for m in v["mode_changes"])
            )
        lines.append(line)
    ticks = summary.get("ticks") or {}
    if summary.get("clock") == "realtime" and "coasted_share" in ticks:
        line = (
            f"  real time: {ticks['overruns']} of {ticks['issued']} ticks late ({ticks['overrun_share']:.1%}), "
            f"vehicles coasted {ticks['coasted_share']:.1%} of their ticks"
        )
        resp = ticks.get("response_ms")
        if resp:
            line += (
                f", tick done {resp['median']:.0f} ms after it went out (p95 {resp['p95']:.0f}, max "
                f"{resp['max']:.0f}; {ticks['late_share']:.1%} past the period)"
            )
        lines.append(line + f", lost for good: {len(summary.get('lost_vehicles') or [])}")
    return "\n".join(lines)


def _planned_kills(args: argparse.Namespace) -> list[tuple[float, str]]:
    """The scenario file's own faults, as (t_s, action), when ``--duration`` cut the flight (and dropped
    the faults after its end): so that "no Table I" can say which failure the flight ended before."""
    from sitl_formation.config.load import load_scenario
    from sitl_formation.host.procs import overrides_from_args

    overrides = overrides_from_args(args)
    if overrides.pop("duration_s", None) is None:
        return []
    try:  # the scenario as flown but for its duration
        return [(f.at_s, f.action) for f in load_scenario(args.scenario, overrides=overrides or None).faults]
    except ScenarioError:
        return []


def cmd_simulate(args: argparse.Namespace) -> int:
    import time

    from sitl_formation.analysis.experiment import comm_twin, fly, write_run_folder
    from sitl_formation.analysis.flightlog import TWIN
    from sitl_formation.analysis.logwrite import remove_flight_log, write_flight_log
    from sitl_formation.analysis.report import table1_unavailable
    from sitl_formation.config.load import scenario_text
    from sitl_formation.host.procs import overrides_from_args
    from sitl_formation.messages.tlog import sim_epoch_us

    sc = load_from_args(args, {"seed": args.seed} if args.seed is not None else None)
    text = scenario_text(args.scenario)[0]  # for events.jsonl, as run's ground logs it: report rebuilds from it
    if not _kernels_ready(not args.no_progress):
        return EXIT_FAIL
    out = args.out or Path("runs") / f"simulate-{sc.name}-seed{sc.seed}"
    if not _made_out("simulate", out):  # before flying, not after
        return EXIT_USAGE
    epoch_us = sim_epoch_us(time.time())  # the logs' stamps: the flight's start plus sim time
    with _progress(not args.no_progress, "flying") as prog:
        record, summary = fly(sc, args.solver, prog)
    end_s = summary["duration_s"]
    reason = table1_unavailable(
        sc, end_s, [(e["t_s"], e["action"]) for e in summary["link_events"]] + _planned_kills(args)
    )
    twin = twin_record = None
    if reason is None and not args.no_twin:
        with _progress(not args.no_progress, "communication-based twin") as prog:
            twin_record, twin = fly(comm_twin(sc), args.solver, prog)
    t1 = write_run_folder(out, record, summary, twin, figures=not args.no_figures)
    write_flight_log(record, out, text, overrides_from_args(args), record.solver, epoch_us=epoch_us)
    if twin_record is not None:
        write_flight_log(
            twin_record, out / TWIN, text, overrides_from_args(args), twin_record.solver, epoch_us=epoch_us
        )
    else:  # a twin's log left by an earlier flight into this folder is not this flight's
        remove_flight_log(out / TWIN)
    print(format_flight(summary))
    if t1 is not None:
        from sitl_formation.analysis.report import format_table1

        print(format_table1(t1))
    else:
        print(reason or "no Table I: --no-twin (the communication-based twin was not flown)")
    print(f"run folder: {out}")
    return EXIT_OK


def _made_out(cmd: str, out: Path) -> bool:
    """Make the output folder ``out`` before anything flies; False (said in one line) if it cannot be: a
    flight's results are never lost to a folder found unwritable at the end."""
    if out.exists() and not out.is_dir():
        print(f"sitl-formation {cmd}: --out {out}: not a folder", file=sys.stderr)
        return False
    try:
        out.mkdir(parents=True, exist_ok=True)
        probe = out / f".sitl-formation-{os.getpid()}"
        probe.touch()
        probe.unlink()
    except OSError as e:
        print(f"sitl-formation {cmd}: --out {out}: cannot write the results there ({e.strerror or e})", file=sys.stderr)
        return False
    return True


def cmd_compare(args: argparse.Namespace) -> int:
    from sitl_formation.analysis.experiment import compare, write_json
    from sitl_formation.analysis.report import format_table1, table1_unavailable

    if args.seeds < 1:
        print("sitl-formation compare: --seeds: must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    sc = load_from_args(args)
    reason = table1_unavailable(sc, sc.duration_s, _planned_kills(args))
    if reason is not None:
        print(f"sitl-formation compare: {sc.source}: {reason}", file=sys.stderr)
        return EXIT_USAGE
    out = args.out or Path("runs") / f"compare-{sc.name}"
    if not _made_out("compare", out):
        return EXIT_USAGE
    if not _kernels_ready(not args.no_progress):
        return EXIT_FAIL
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    with _progress(not args.no_progress, f"{len(seeds)} seeds") as prog:
        try:
            t1 = compare(sc, seeds, args.solver, prog)
        except ValueError as e:
            print(f"sitl-formation compare: {e}", file=sys.stderr)
            return EXIT_USAGE
    text = format_table1(t1)
    (out / "table1.md").write_text(text)
    write_json(out / "table1.json", t1)
    print(text)
    print(f"written: {out / 'table1.md'}, {out / 'table1.json'}")
    return EXIT_OK


def cmd_sweep(args: argparse.Namespace) -> int:
    from sitl_formation.analysis.sweep import default_folder, format_sweep, plan_sweep, run_sweep, write_sweep
    from sitl_formation.host.procs import overrides_from_args

    for name, value, low in (("--seeds", args.seeds, 1), ("--repeats", args.repeats, 0)):
        if value < low:
            print(f"sitl-formation sweep: {name}: must be at least {low}, got {value}", file=sys.stderr)
            return EXIT_USAGE
    plan = plan_sweep(args.scenario, args.field, args.values, overrides_from_args(args))
    out = args.out or default_folder(plan)
    if not _made_out("sweep", out):
        return EXIT_USAGE
    if not _kernels_ready(not args.no_progress):
        return EXIT_FAIL
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    with _progress(not args.no_progress, f"{len(plan.values)} values x {len(seeds)} seeds") as prog:
        result = run_sweep(plan, seeds, args.solver, prog, repeats=args.repeats)
    written = write_sweep(result, out, figure=not args.no_figure)
    print(format_sweep(result))
    print(f"written: {', '.join(str(p) for p in written)}")
    return EXIT_OK


def _zenoh_config_refused(where: str, path: str, sysids: Sequence[int]) -> bool:
    """Whether the Zenoh configuration ``path`` of the processes ``sysids`` is refused, said in one line
    (``sitl-formation WHERE: FILE: problem``): the files first (a FIFO would hang Zenoh's reader, /dev/zero
    fill its memory), then what Zenoh makes of them."""
    from sitl_formation.config.zenoh_files import zenoh_config_problem
    from sitl_formation.transport.zenoh_bus import zenoh_config_content_problem

    problem = zenoh_config_problem(path, sysids) or zenoh_config_content_problem(path, sysids)
    if problem is not None:
        print(f"sitl-formation {where}: {problem}", file=sys.stderr)
    return problem is not None


def cmd_run(args: argparse.Namespace) -> int:
    from sitl_formation.launch.launcher import (
        LaunchConfig,
        Launcher,
        LaunchError,
        RunFolderError,
        claim_run_folder,
        new_run_id,
        parse_progress,
    )

    sc = load_from_args(args, {"seed": args.seed} if args.seed is not None else None)  # validate before anything starts
    if args.ready_timeout is not None and not (math.isfinite(args.ready_timeout) and args.ready_timeout > 0):
        print(
            f"sitl-formation run: --ready-timeout: must be a number of seconds > 0, got {args.ready_timeout}",
            file=sys.stderr,
        )
        return EXIT_USAGE
    asked = args.out or Path("runs") / f"run-{sc.name}-seed{sc.seed}"
    zenoh_config = args.zenoh_config or sc.transport.zenoh_config  # the command line wins
    if zenoh_config and args.transport == "zenoh":
        from sitl_formation.limits import GROUND_SYSID

        where = "--zenoh-config" if args.zenoh_config else f"{sc.source}: transport.zenoh_config"
        if _zenoh_config_refused(f"run: {where}", zenoh_config, [GROUND_SYSID, *(v.sysid for v in sc.vehicles)]):
            return EXIT_USAGE
    if args.transport == "zenoh":
        from sitl_formation.launch.launcher import zenoh_routed

        try:
            zenoh_routed(args.zenoh_topology, len(sc.vehicles), zenoh_config)
        except ValueError as e:
            print(f"sitl-formation run: {e}", file=sys.stderr)
            return EXIT_USAGE
    try:
        hosts = _hosts_problem(args, sc, zenoh_config)
    except ValueError as e:
        hosts = str(e)
    if hosts is not None:
        print(f"sitl-formation run: {hosts}", file=sys.stderr)
        return EXIT_USAGE
    if args.gcs:
        from ground.gcs import parse_target, remote_problem, resolve_target

        try:
            resolve_target(*parse_target(args.gcs))  # a host that does not resolve: here, not in the ground
        except ValueError as e:
            print(f"sitl-formation run: {e}", file=sys.stderr)
            return EXIT_USAGE
        problem = None if args.gcs_remote else remote_problem(args.gcs)
        if problem is not None:
            print(f"sitl-formation run: {problem}", file=sys.stderr)
            return EXIT_USAGE
    if args.gcs_per_vehicle is not None:
        problem = _endpoints_problem([v.sysid for v in sc.vehicles], args.gcs_per_vehicle)
        if problem is not None:
            print(f"sitl-formation run: {problem}", file=sys.stderr)
            return EXIT_USAGE
    if not _kernels_ready(not args.no_progress):  # before anything starts: the ready timeout never counts it
        return EXIT_FAIL
    # The folder is the flight's: locked for its life; the default one's next free name if it holds a flight
    try:
        lock = claim_run_folder(asked, next_free=args.out is None)
    except RunFolderError as e:
        print(f"sitl-formation run: {e}", file=sys.stderr)
        return EXIT_USAGE
    out = lock.path
    run_id = new_run_id()
    lock.set_owner(run_id)
    cfg = LaunchConfig(
        scenario=args.scenario,
        out=out,
        clock=args.clock,
        transport=args.transport,
        seed=args.seed,
        duration_s=args.duration,
        solver=args.solver,
        ready_timeout_s=args.ready_timeout,
        zenoh_config=zenoh_config,
        twin=not args.no_twin,
        figures=not args.no_figures,
        gcs=args.gcs,
        gcs_remote=args.gcs_remote,
        gcs_per_vehicle=args.gcs_per_vehicle,
        pin=not args.no_pin,
        zenoh_topology=args.zenoh_topology,
        overrides=tuple(args.set),
        scenario_name=sc.name,
        run_id=run_id,
        here=_vehicles_here(args, sc),
        router=args.router,
        router_listen=args.router_listen,
    )
    bars: list[Callable[[FlightProgress], None]] = []

    def on_line(name: str, line: str) -> None:
        if name.startswith("ground") and bars:  # a ground started again (--attach) reports on
            p = parse_progress(line)
            if p is not None:
                bars[0](p)

    launcher = Launcher(cfg, [v.sysid for v in sc.vehicles], on_line)
    launcher.folder_lock = lock  # held for the flight's life
    moved = "" if out == asked else f" ({asked} holds an earlier flight)"
    _say(f"sitl-formation run: run {run_id} ({sc.name}, {args.clock} over {args.transport}), folder {out}{moved}")
    with _signals_end_the_flight() as quiet, _run_progress(not args.no_progress, run_id) as prog:
        bars.append(prog)
        try:
            rc = launcher.launch()
        except LaunchError as e:
            _say(f"sitl-formation run: {e}")
            return EXIT_FAIL
        except KeyboardInterrupt as e:
            signum = e.signum if isinstance(e, _Interrupted) else int(signal.SIGINT)
            launcher.interrupt()  # the ground ends the flight and writes the partial summary
            try:
                grounds = [ch for ch in launcher.children if ch.name.startswith("ground")]
                if grounds:
                    grounds[-1].proc.wait(timeout=30.0)
            except (KeyboardInterrupt, subprocess.TimeoutExpired):  # a second signal: wait no longer
                pass
            quiet()
            how = "interrupted" if signum == signal.SIGINT else f"stopped by {signal.Signals(signum).name}"
            t = getattr(launcher, "progress", None)
            at = "" if t is None else f" at t = {t.t_s:.1f} s"
            written = (
                "partial summary " + str(out / "summary.json")
                if (out / "summary.json").exists()
                else f"run folder: {out}"
            )
            _say(f"sitl-formation run: {how}{at}; {written}")
            return 128 + signum
        finally:
            quiet()  # nothing cuts the teardown short
            launcher.teardown()
            lock.release()  # teardown released it already; this once more costs nothing
    summary_path = out / "summary.json"
    if rc != 0 or not summary_path.exists():
        _say(f"sitl-formation run: the flight did not complete (ground exit {rc}); logs in {out / 'logs'}")
        return EXIT_FAIL
    import json

    summary = json.loads(summary_path.read_text())
    print(format_flight(summary))
    t1 = out / "table1.md"
    if t1.exists():
        print(t1.read_text())
    else:
        print(_run_table1_reason(args, sc, summary))
    print(f"run folder: {out}")
    return EXIT_OK if summary.get("completed") else EXIT_FAIL


def _vehicles_here(args: argparse.Namespace, sc: Any) -> tuple[int, ...] | None:
    """The sysids ``--vehicles`` names (None without it: every vehicle); ValueError naming a bad one."""
    from sitl_formation.launch.launcher import parse_vehicles

    return None if args.vehicles is None else parse_vehicles(args.vehicles, [v.sysid for v in sc.vehicles])


def _endpoint_problem(option: str, endpoint: str, connect: bool) -> str | None:
    from sitl_formation.transport.zenoh_bus import endpoint_problem

    problem = endpoint_problem(endpoint, connect)
    return None if problem is None else f"{option} {endpoint!r}: {problem} (expected tcp/ADDRESS:PORT)"


def _hosts_problem(args: argparse.Namespace, sc: Any, zenoh_config: str | None) -> str | None:
    """What is wrong with ``run``'s --vehicles / --router / --router-listen (a flight over several hosts), or None."""
    from sitl_formation.host.keys import KEY_ENV

    here = _vehicles_here(args, sc)
    remote = here is not None and len(here) < len(sc.vehicles)
    routed = args.router or args.router_listen
    if not (remote or routed):
        return None
    if args.transport != "zenoh":
        return (
            "--vehicles, --router and --router-listen take --transport zenoh: the UDP transport stays on one host "
            "(its ports are loopback ports)"
        )
    if args.zenoh_topology == "mesh" and routed:
        return "--router and --router-listen route the flight: not with --zenoh-topology mesh"
    if zenoh_config and args.router_listen:
        return (
            f"--router-listen starts a router that would not follow the zenoh configuration file ({zenoh_config}): "
            "run `sitl-formation router ENDPOINT --zenoh-config FILE` and give --router ENDPOINT"
        )
    if remote and not routed and not zenoh_config:  # a configuration file says itself where the others are
        return (
            "vehicles on other hosts reach the flight through a Zenoh router: give --router-listen tcp/ADDRESS:PORT "
            "(an address of this host the others reach) or --router ENDPOINT"
        )
    if remote and not os.environ.get(KEY_ENV):
        return f"vehicles on other hosts share the fleet's key: set ${KEY_ENV} (64 hex digits) alike on every host"
    if args.router:
        return _endpoint_problem("--router", args.router, connect=True)
    return _endpoint_problem("--router-listen", args.router_listen, connect=False) if args.router_listen else None


def cmd_join(args: argparse.Namespace) -> int:
    from sitl_formation.host.keys import KEY_ENV
    from sitl_formation.launch.launcher import (
        JOIN_TIMEOUT_S,
        LaunchConfig,
        Launcher,
        LaunchError,
        RunFolderError,
        claim_run_folder,
    )
    from sitl_formation.transport.bus import check_run_id

    sc = load_from_args(args, {"seed": args.seed} if args.seed is not None else None)
    try:
        check_run_id(args.run_id)
        here = _vehicles_here(args, sc)
    except ValueError as e:
        print(f"sitl-formation join: {e}", file=sys.stderr)
        return EXIT_USAGE
    problem = _endpoint_problem("ENDPOINT", args.router, connect=True)
    if problem is None and not os.environ.get(KEY_ENV):
        problem = f"a host that joins a flight signs with the fleet's key: set ${KEY_ENV} as on the ground's host"
    if (
        problem is None
        and args.ready_timeout is not None
        and not (math.isfinite(args.ready_timeout) and args.ready_timeout > 0)
    ):
        problem = f"--ready-timeout: must be a number of seconds > 0, got {args.ready_timeout}"
    if problem is not None:
        print(f"sitl-formation join: {problem}", file=sys.stderr)
        return EXIT_USAGE
    zenoh_config = args.zenoh_config or sc.transport.zenoh_config  # the command line wins
    if zenoh_config and _zenoh_config_refused("join: --zenoh-config", zenoh_config, here or []):
        return EXIT_USAGE
    if not _kernels_ready(not args.no_progress):
        return EXIT_FAIL
    asked = args.out or Path("runs") / f"join-{args.run_id}"
    try:
        lock = claim_run_folder(asked, next_free=args.out is None)
    except RunFolderError as e:
        print(f"sitl-formation join: {e}", file=sys.stderr)
        return EXIT_USAGE
    cfg = LaunchConfig(
        scenario=args.scenario,
        out=lock.path,
        clock=args.clock,
        seed=args.seed,
        duration_s=args.duration,
        solver=args.solver,
        ready_timeout_s=args.ready_timeout if args.ready_timeout is not None else JOIN_TIMEOUT_S,
        zenoh_config=zenoh_config,
        overrides=tuple(args.set),
        run_id=args.run_id,
        here=here,
        router=args.router,
    )
    launcher = Launcher(cfg, [v.sysid for v in sc.vehicles], lambda name, line: None)
    launcher.folder_lock = lock
    _say(
        f"sitl-formation join: vehicles {args.vehicles} of run {args.run_id} ({sc.name}, {args.clock}) through "
        f"{args.router}, logs in {lock.path / 'logs'}"
    )
    with _signals_end_the_flight() as quiet:
        try:
            rc = launcher.join(args.router)
        except LaunchError as e:
            _say(f"sitl-formation join: {e}")
            return EXIT_FAIL
        except KeyboardInterrupt as e:
            signum = e.signum if isinstance(e, _Interrupted) else int(signal.SIGINT)
            _say("sitl-formation join: stopped; its vehicles leave the flight (the ground records them lost)")
            return 128 + signum
        finally:
            quiet()
            launcher.teardown()
            lock.release()
    _say(f"sitl-formation join: {'every vehicle flew to the end' if rc == 0 else f'a vehicle ended with {rc}'}")
    return EXIT_OK if rc == 0 else EXIT_FAIL


def cmd_router(args: argparse.Namespace) -> int:
    problem = _endpoint_problem("ENDPOINT", args.listen, connect=False)
    if problem is not None:
        print(f"sitl-formation router: {problem}", file=sys.stderr)
        return EXIT_USAGE
    if args.zenoh_config and _zenoh_config_refused("router: --zenoh-config", args.zenoh_config, [0]):
        return EXIT_USAGE
    from sitl_formation.transport import zenoh_router

    config = ["--zenoh-config", args.zenoh_config] if args.zenoh_config else []
    return zenoh_router.main(["--listen", args.listen, *config])


def _run_table1_reason(args: argparse.Namespace, sc: Any, summary: dict[str, Any]) -> str:
    """Why the ground wrote no Table I for this run (the rule the ground applied, on its summary)."""
    from sitl_formation.analysis.report import table1_unavailable

    if args.no_twin:
        return "no Table I: --no-twin (the communication-based twin was not flown)"
    if "attached_at_s" in summary:
        return "no Table I: the ground attached to the flight under way and saw only its rest"
    end_s = float(summary["duration_s"])
    events = [(float(e["t_s"]), str(e["action"])) for e in summary.get("link_events", [])]
    reason = table1_unavailable(sc, end_s, events + _planned_kills(args))
    return reason or f"no Table I: the ground wrote none (see {args.out or 'the run folder'}/logs/ground)"


def cmd_link(args: argparse.Namespace) -> int:
    from sitl_formation.launch.link import send_link_command
    from sitl_formation.limits import CLI_SYSID

    if args.zenoh_config is not None and _zenoh_config_refused("link: --zenoh-config", args.zenoh_config, [CLI_SYSID]):
        return EXIT_USAGE
    try:
        msg = send_link_command(
            args.run_id,
            args.action,
            args.src,
            args.dst,
            args.loss,
            args.latency,
            args.hard,
            args.timeout,
            args.zenoh_config,
        )
    except (LookupError, TimeoutError, ValueError) as e:
        print(f"sitl-formation link: {e}", file=sys.stderr)
        return EXIT_FAIL if isinstance(e, TimeoutError) else EXIT_USAGE
    print(msg)
    return EXIT_OK


def cmd_formation(args: argparse.Namespace) -> int:
    from sitl_formation.launch.link import send_formation_command
    from sitl_formation.limits import CLI_SYSID

    if args.zenoh_config is not None and _zenoh_config_refused(
        "formation: --zenoh-config", args.zenoh_config, [CLI_SYSID]
    ):
        return EXIT_USAGE
    try:
        msg = send_formation_command(
            args.run_id, args.pattern, args.spacing, args.side, args.timeout, args.zenoh_config
        )
    except (LookupError, TimeoutError, ValueError) as e:
        print(f"sitl-formation formation: {e}", file=sys.stderr)
        return EXIT_FAIL if isinstance(e, TimeoutError) else EXIT_USAGE
    print(msg)
    return EXIT_OK


def format_runs(runs: Sequence[Mapping[str, Any]]) -> str:
    """The flights of ``runs`` (registry entries, see :func:`~sitl_formation.launch.launcher.list_runs`) as an aligned
    table: run id, scenario, clock, transport, sim time t / duration, state, folder, every process's pid."""
    from sitl_formation.launch.launcher import short_path

    def t_cell(r: Mapping[str, Any]) -> str:
        t, d = r.get("t_s"), r.get("duration_s")
        if t is None:
            return "-"
        return f"{float(t):.1f}" + ("" if d is None else f" / {float(d):.1f}") + " s"

    rows = [["run id", "scenario", "clock", "transport", "t", "state", "folder", "pids"]]
    for r in runs:
        pids: Mapping[str, Any] = r.get("pids") or {"launcher": r.get("launcher_pid")}
        rows.append(
            [
                str(r.get("run_id", "?")),
                str(r.get("scenario", "?")),
                str(r.get("clock", "?")),
                str(r.get("transport", "?")),
                t_cell(r),
                str(r.get("state", "?")),
                short_path(str(r.get("out", "?"))),
                ", ".join(f"{name} {pid}" for name, pid in pids.items()),
            ]
        )
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths, strict=True)).rstrip() for row in rows)


def cmd_ps(args: argparse.Namespace) -> int:
    import json

    from sitl_formation.launch.launcher import list_runs

    runs = list_runs()
    if args.json:
        print(json.dumps(runs))
    elif runs:
        print(format_runs(runs))
    else:
        print("no flight is running")
    return EXIT_OK


def cmd_stop(args: argparse.Namespace) -> int:
    import time

    from sitl_formation.launch.launcher import find_run, format_run_brief, launcher_alive, short_path

    if not args.timeout > 0:
        print(f"sitl-formation stop: --timeout: must be > 0, got {args.timeout}", file=sys.stderr)
        return EXIT_USAGE
    try:
        info = find_run(args.run, how="sitl-formation stop RUN")
    except LookupError as e:
        print(f"sitl-formation stop: {e}", file=sys.stderr)
        return EXIT_USAGE
    name = format_run_brief(info)
    try:
        os.kill(int(info["launcher_pid"]), signal.SIGTERM)  # its launcher ends it as it does on Ctrl-C
    except ProcessLookupError:
        pass  # it ended meanwhile
    except PermissionError:
        print(
            f"sitl-formation stop: run {name}: not allowed to signal its launcher (pid {info['launcher_pid']})",
            file=sys.stderr,
        )
        return EXIT_FAIL
    deadline = time.monotonic() + args.timeout
    while launcher_alive(info):
        if time.monotonic() > deadline:
            print(f"sitl-formation stop: run {name} did not end within {args.timeout:g} s", file=sys.stderr)
            return EXIT_FAIL
        time.sleep(0.1)
    summary = Path(str(info["out"])) / "summary.json"
    written = (
        f"partial summary {short_path(str(summary))}" if summary.exists() else "no summary (the flight had not started)"
    )
    print(f"run {name}: stopped; {written}")
    return EXIT_OK


def _which_run(folder: Path) -> str:
    from sitl_formation.launch.launcher import run_id_of

    rid = run_id_of(folder)
    return f"{folder}: run {rid}" if rid else f"{folder}: no run id (not a flight of `run`)"


def cmd_report(args: argparse.Namespace) -> int:
    from sitl_formation.analysis.logread import LogError
    from sitl_formation.analysis.logreport import report

    dirs = [args.run_dir] + ([args.run_dir_b] if args.run_dir_b is not None else [])
    try:
        text = report(dirs, args.out)
    except LogError as e:
        print(f"sitl-formation report: {e}", file=sys.stderr)
        return EXIT_USAGE
    print("report of " + "; ".join(_which_run(d) for d in dirs))
    print(text)
    return EXIT_OK


def cmd_monitor(args: argparse.Namespace) -> int:
    import queue

    from sitl_formation.errors import MessageError
    from sitl_formation.host.keys import client_sim_key
    from sitl_formation.host.procs import BusSpec, bus_spec_from_registry, open_sealed_bus
    from sitl_formation.launch.launcher import AmbiguousRunError, find_run, runs_dir
    from sitl_formation.launch.monitor import run_monitor
    from sitl_formation.limits import MONITOR_SYSID
    from sitl_formation.messages.sim import Status

    if args.zenoh_config is not None and _zenoh_config_refused(
        "monitor: --zenoh-config", args.zenoh_config, [MONITOR_SYSID]
    ):
        return EXIT_USAGE
    if args.connect:
        if not args.run_id:
            print("sitl-formation monitor: --connect: give the flight's --run-id too", file=sys.stderr)
            return EXIT_USAGE
        spec = BusSpec(
            "zenoh", args.run_id, (), connect=(args.connect,), connect_timeout_s=3.0, zenoh_config=args.zenoh_config
        )
    else:
        try:
            info = find_run(args.run_id)
        except LookupError as e:  # none: 1 (as when it stopped); several, none named: 2, a bad invocation
            print(f"sitl-formation monitor: {e}", file=sys.stderr)
            return EXIT_USAGE if isinstance(e, AmbiguousRunError) else EXIT_FAIL
        spec = bus_spec_from_registry(info, connect_timeout_s=3.0, zenoh_config=args.zenoh_config)
        if spec.transport == "udp":  # the status comes from the ground's port: it must be the flight's
            from sitl_formation.host.procs import check_udp_port
            from sitl_formation.transport.udp_bus import ground_ports

            try:
                check_udp_port(ground_ports(spec.udp_base_port)["sim"], info, "ground's port")
            except LookupError as e:
                print(f"sitl-formation monitor: {e}", file=sys.stderr)
                return EXIT_FAIL
    snaps: queue.Queue[bytes] = queue.Queue()
    try:
        bus = open_sealed_bus(spec, MONITOR_SYSID, ("sim/status",), client_sim_key(runs_dir(), spec.run_id))
    except TimeoutError:
        print(f"sitl-formation monitor: no flight is running (run {spec.run_id} does not answer)", file=sys.stderr)
        return EXIT_FAIL
    except (OSError, ValueError) as e:
        print(f"sitl-formation monitor: {e}", file=sys.stderr)
        return EXIT_FAIL
    bus.subscribe("sim/status", snaps.put)

    def get_snapshot(timeout_s: float) -> dict[str, Any] | None:
        try:
            data = snaps.get(timeout=timeout_s)
            while not snaps.empty():  # the newest only
                data = snaps.get_nowait()
            return dict(Status.decode(data).snapshot)
        except (queue.Empty, MessageError):
            return None

    try:
        return run_monitor(get_snapshot, once=args.once, as_json=args.json)
    finally:
        bus.close()


def format_scenarios(scenarios: Sequence[Any]) -> str:
    """One line per scenario: name, vehicles, duration, description; the columns aligned."""
    rows = [
        (
            sc.name,
            f"{len(sc.vehicles)} UAV{'s' if len(sc.vehicles) != 1 else ''}",
            f"{sc.duration_s:g} s",
            sc.description or "-",
        )
        for sc in scenarios
    ]
    widths = [max((len(row[i]) for row in rows), default=0) for i in range(3)]
    return "\n".join(f"{a:<{widths[0]}}  {b:>{widths[1]}}  {c:>{widths[2]}}  {d}" for a, b, c, d in rows)


def cmd_scenarios(args: argparse.Namespace) -> int:
    from sitl_formation.config.load import load_scenario, packaged_scenarios, scenario_text

    if args.scenario is not None:
        load_scenario(args.scenario)  # a file that is no valid scenario: one line, exit 2
        sys.stdout.write(scenario_text(args.scenario)[0])
        return EXIT_OK
    print(format_scenarios([load_scenario(name) for name in packaged_scenarios()]))
    return EXIT_OK


def cmd_warmup(args: argparse.Namespace) -> int:
    from sitl_formation.launch.precompile import cache_dir, is_warm

    if is_warm():
        print(f"sitl-formation warmup: the kernels are compiled already, in {cache_dir()}")
        return EXIT_OK
    return EXIT_OK if _kernels_ready(progress=True) else EXIT_FAIL


NEEDS_ANALYSIS = frozenset({"simulate", "compare", "sweep", "run", "report", "monitor"})
"""The subcommands that write figures, Table I or a live display: they need the ``analysis`` extra."""


def main(argv: Sequence[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    handlers = {
        "simulate": cmd_simulate,
        "compare": cmd_compare,
        "sweep": cmd_sweep,
        "run": cmd_run,
        "join": cmd_join,
        "router": cmd_router,
        "link": cmd_link,
        "formation": cmd_formation,
        "report": cmd_report,
        "monitor": cmd_monitor,
        "ps": cmd_ps,
        "stop": cmd_stop,
        "scenarios": cmd_scenarios,
        "warmup": cmd_warmup,
    }
    if args.command in NEEDS_ANALYSIS and (problem := missing_analysis(f"sitl-formation {args.command}")):
        print(problem, file=sys.stderr)
        return EXIT_USAGE
    try:
        return handlers[args.command](args)
    except ScenarioError as e:
        print(str(e), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("sitl-formation: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # `sitl-formation report RUN | head`: the reader has gone, nothing to say to it
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())  # no second error at exit's flush
        return EXIT_FAIL


if __name__ == "__main__":
    sys.exit(main())
