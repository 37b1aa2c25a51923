"""The ``sitl-formation`` command.

::

    sitl-formation simulate [SCENARIO] [--seed N] [--duration S] [--solver NAME] [--out DIR]
    sitl-formation compare  [SCENARIO] --seeds K [--first-seed N] [--solver NAME] [--out DIR]
    sitl-formation run      [SCENARIO] [--clock lockstep|realtime] [--transport zenoh|udp] [--seed N] [--duration S] [--out DIR]
    sitl-formation link     kill|restore|degrade [--from N] [--to M] [--loss P] [--latency S] [--hard] [--run-id ID]
    sitl-formation monitor  [--run-id ID] [--connect ENDPOINT] [--once] [--json]
    sitl-formation ps       [--json]
    sitl-formation stop     [RUN] [--timeout S]
    sitl-formation report   RUN_DIR [RUN_DIR_B] [--out DIR]
    sitl-formation scenarios

SCENARIO is a packaged name (``paper``) or a path to a TOML file. Exit codes: 0
done, 2 bad input (an invalid scenario or option: one line on stderr naming the
file, the field and the problem), 1 a failure while flying. ``run`` ended by a
signal (Ctrl-C, SIGHUP, SIGTERM, ``stop``) exits 128 + the signal's number.
"""

from __future__ import annotations

import argparse
import os
import signal
import stat
import subprocess
import sys
from collections.abc import Callable, Iterator, Mapping, Sequence
from contextlib import contextmanager
from pathlib import Path
from types import FrameType
from typing import TYPE_CHECKING, Any

from .errors import ScenarioError

if TYPE_CHECKING:
    from .launch import FlightProgress

EXIT_OK, EXIT_FAIL, EXIT_USAGE = 0, 1, 2


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="sitl-formation", description=__doc__.split("\n\n")[0])
    sub = p.add_subparsers(dest="command", required=True)

    def scenario_args(sp: argparse.ArgumentParser) -> None:
        sp.add_argument("scenario", nargs="?", default="paper", help="packaged name or TOML path (default: paper)")
        sp.add_argument("--duration", type=float, help="override duration_s")
        sp.add_argument("--solver", choices=("newton", "costate"), help="override the scenario's solver")
        sp.add_argument("--out", type=Path, help="run folder to write")
        sp.add_argument("--no-progress", action="store_true", help="no progress bar")

    s = sub.add_parser("simulate", help="fly every vehicle in one process over the in-memory link")
    scenario_args(s)
    s.add_argument("--seed", type=int, help="override the scenario's seed")
    s.add_argument("--no-twin", action="store_true", help="skip the communication-based twin (no table1.md)")

    c = sub.add_parser("compare", help="Table I: communication- vs sensor-based over several seeds")
    scenario_args(c)
    c.add_argument("--seeds", type=int, required=True, help="number of seeds")
    c.add_argument("--first-seed", type=int, default=1, help="first seed (default 1)")

    r = sub.add_parser("run", help="fly the scenario as real processes (ground + one per UAV) on localhost")
    scenario_args(r)
    r.add_argument("--seed", type=int, help="override the scenario's seed")
    r.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    r.add_argument("--transport", choices=("zenoh", "udp"), default="zenoh")
    r.add_argument("--ready-timeout", type=float, default=None,
                   help="s to wait for every process to be ready (default: 30 s + 3 s x vehicles / cores)")
    r.add_argument("--zenoh-config", help="a zenoh JSON5 configuration file handed to every process ({sysid} in the "
                   "path: each process's sysid); default: the scenario's [transport] zenoh_config")
    r.add_argument("--no-twin", action="store_true", help="skip the communication-based twin (no table1.md)")
    r.add_argument("--gcs", help="forward telemetry to a ground station: udp:HOST:PORT (MAVProxy, QGroundControl)")
    r.add_argument("--zenoh-topology", choices=("auto", "mesh", "routed"), default="auto",
                   help="mesh: every process links to every other; routed: all through a router process "
                        "the launcher starts; auto (default): routed from 10 vehicles on, unless --zenoh-config")
    r.add_argument("--no-pin", action="store_true",
                   help="let the OS place the processes (default: each on one core, the work evened out over the cores)")

    lk = sub.add_parser("link", help="kill, restore or degrade v2v links of a running flight")
    lk.add_argument("action", choices=("kill", "restore", "degrade"))
    lk.add_argument("--from", dest="src", type=int, help="sender sysid (default: every vehicle)")
    lk.add_argument("--to", dest="dst", type=int, help="receiver sysid (default: every vehicle)")
    lk.add_argument("--loss", type=float, default=0.0, help="degrade: loss probability 0..1")
    lk.add_argument("--latency", type=float, default=0.0, help="degrade: latency, s")
    lk.add_argument("--hard", action="store_true",
                    help="a real outage: the v2v transport of the --from vehicle (default all) is closed / reopened")
    lk.add_argument("--run-id", help="the flight: its run id or run folder (default: the only one running)")
    lk.add_argument("--timeout", type=float, default=5.0, help="s to wait for the ground to take the command")
    lk.add_argument("--zenoh-config", help="the zenoh configuration of a secured run (see docs/zenoh-security.md)")

    rp = sub.add_parser("report", help="rebuild a run's summary, Table I and figures from its logs, or compare two runs")
    rp.add_argument("run_dir", type=Path, help="a run folder (flight.tlog, events.jsonl)")
    rp.add_argument("run_dir_b", type=Path, nargs="?",
                    help="a second run folder: Table I with RUN_DIR communication-based and this one sensor-based")
    rp.add_argument("--out", type=Path, help="folder to write (default RUN_DIR/report, or RUN_DIR_B/report-vs-NAME)")

    mo = sub.add_parser("monitor", help="watch a running flight: a live table per vehicle")
    mo.add_argument("--run-id", help="the flight: its run id or run folder (default: the only one running)")
    mo.add_argument("--connect", help="a zenoh endpoint of the flight (another machine); needs --run-id")
    mo.add_argument("--once", action="store_true", help="print one snapshot and exit")
    mo.add_argument("--json", action="store_true", help="as JSON (with --once: one object; else one per line)")
    mo.add_argument("--zenoh-config", help="the zenoh configuration of a secured run (see docs/zenoh-security.md)")

    pl = sub.add_parser("ps", help="list the flights running on this machine")
    pl.add_argument("--json", action="store_true", help="as JSON: a list of their registry entries")

    st = sub.add_parser("stop", help="end a running flight as Ctrl-C does (the partial summary is written)")
    st.add_argument("run", nargs="?", help="its run id or run folder (default: the only one running)")
    st.add_argument("--timeout", type=float, default=60.0, help="s to wait for the flight to end (default 60)")

    sub.add_parser("scenarios", help="list the packaged scenarios")
    return p


@contextmanager
def _progress(enabled: bool, label: str) -> Iterator[Callable[[int, int], None]]:
    if not enabled:
        yield lambda k, n: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn(label), BarColumn(), TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(),
        console=Console(stderr=True), transient=True,
    ) as bar:
        task = bar.add_task(label, total=1.0)

        def update(k: int, n: int) -> None:
            if k == n or k % 25 == 0:
                bar.update(task, completed=k / n)

        yield update


def format_progress(run_id: str, progress: FlightProgress | None) -> str:
    """The progress bar's text: ``run ID  t = 12.3 / 150.0 s  real-time factor 2.45`` (``starting`` before the
    ground's first status)."""
    if progress is None:
        return f"run {run_id}  starting"
    return (f"run {run_id}  t = {progress.t_s:.1f} / {progress.duration_s:.1f} s  "
            f"real-time factor {progress.real_time_factor:.2f}")


@contextmanager
def _run_progress(enabled: bool, run_id: str) -> Iterator[Callable[[FlightProgress], None]]:
    """``run``'s bar: moved by every status of the ground (:class:`~sitl_formation.launch.FlightProgress`), in
    sim time, with the run id, t / duration and the real-time factor (:func:`format_progress`)."""
    if not enabled:
        yield lambda p: None
        return
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(
        TextColumn("{task.description}"), BarColumn(), TextColumn("{task.percentage:>3.0f}%"), TimeElapsedColumn(),
        console=Console(stderr=True), transient=True,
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
    try:
        print(line, file=sys.stderr, flush=True)
    except (OSError, ValueError):
        pass


def _load(args: argparse.Namespace, extra: dict[str, Any] | None = None) -> Any:
    from .scenario import load_scenario

    overrides: dict[str, Any] = dict(extra or {})
    if args.duration is not None:
        overrides["duration_s"] = args.duration
    return load_scenario(args.scenario, overrides=overrides or None)


def format_flight(summary: dict[str, Any]) -> str:
    """A few lines on a flight, for the terminal."""
    lines = [
        f"{summary['scenario']}: seed {summary['seed']}, {summary['duration_s']:.1f} s, solver {summary['solver']}, "
        f"wall {summary['wall_time_s']:.2f} s"
    ]
    for v in summary["vehicles"]:
        st = v["solve_time_s"]
        line = f"  {v['role']:7s} {v['sysid']:3d}: cost {v['total_cost']:12.1f}  solve median {st['median'] * 1e3:6.3f} ms"
        if v["role"] == "wingman":
            by = v["formation_error_rms_by_mode_m"]

            def fmt(x: float | None) -> str:
                return "  -  " if x is None else f"{x:5.2f}"

            line += (
                f"  formation rms {fmt(v['formation_error_rms_m'])} m (comm {fmt(by['comm'])}, radar {fmt(by['radar'])})"
                f"  modes " + ", ".join(f"{m['mode']}@{m['t_s']:.1f}s" for m in v["mode_changes"])
            )
        lines.append(line)
    return "\n".join(lines)


def cmd_simulate(args: argparse.Namespace) -> int:
    from .experiment import comm_twin, fly, write_run_folder

    sc = _load(args, {"seed": args.seed} if args.seed is not None else None)
    out = args.out or Path("runs") / f"simulate-{sc.name}-seed{sc.seed}"
    with _progress(not args.no_progress, "flying") as prog:
        record, summary = fly(sc, args.solver, prog)
    twin = None
    if sc.faults and not args.no_twin:
        with _progress(not args.no_progress, "communication-based twin") as prog:
            _, twin = fly(comm_twin(sc), args.solver, prog)
    t1 = write_run_folder(out, record, summary, twin)
    print(format_flight(summary))
    if t1 is not None:
        from .report import format_table1

        print(format_table1(t1))
    print(f"run folder: {out}")
    return EXIT_OK


def cmd_compare(args: argparse.Namespace) -> int:
    from .experiment import compare, write_json
    from .report import format_table1

    if args.seeds < 1:
        print("sitl-formation compare: --seeds: must be at least 1", file=sys.stderr)
        return EXIT_USAGE
    sc = _load(args)
    seeds = list(range(args.first_seed, args.first_seed + args.seeds))
    with _progress(not args.no_progress, f"{2 * len(seeds)} flights") as prog:
        try:
            t1 = compare(sc, seeds, args.solver, prog)
        except ValueError as e:
            print(f"sitl-formation compare: {e}", file=sys.stderr)
            return EXIT_USAGE
    out = args.out or Path("runs") / f"compare-{sc.name}"
    out.mkdir(parents=True, exist_ok=True)
    text = format_table1(t1)
    (out / "table1.md").write_text(text)
    write_json(out / "table1.json", t1)
    print(text)
    print(f"written: {out / 'table1.md'}, {out / 'table1.json'}")
    return EXIT_OK


def cmd_run(args: argparse.Namespace) -> int:
    from .launch import (LaunchConfig, LaunchError, Launcher, RunFolderError, claim_run_folder, new_run_id,
                         parse_progress)

    sc = _load(args, {"seed": args.seed} if args.seed is not None else None)  # validate before anything starts
    asked = args.out or Path("runs") / f"run-{sc.name}-seed{sc.seed}"
    zenoh_config = args.zenoh_config or sc.transport.zenoh_config  # the command line wins
    if args.zenoh_config is not None and args.transport == "zenoh":
        from .procs import zenoh_config_problem
        from .transport.bus import GROUND_SYSID

        problem = zenoh_config_problem(args.zenoh_config, [GROUND_SYSID, *(v.sysid for v in sc.vehicles)])
        if problem is not None:
            print(f"sitl-formation run: --zenoh-config: {problem}", file=sys.stderr)
            return EXIT_USAGE
    if args.transport == "zenoh":
        from .launch import zenoh_routed

        try:
            zenoh_routed(args.zenoh_topology, len(sc.vehicles), zenoh_config)
        except ValueError as e:
            print(f"sitl-formation run: {e}", file=sys.stderr)
            return EXIT_USAGE
    if args.gcs:
        from ground.gcs import parse_target

        try:
            parse_target(args.gcs)
        except ValueError as e:
            print(f"sitl-formation run: {e}", file=sys.stderr)
            return EXIT_USAGE
    # The folder is the flight's: locked for its life; the default one's next free name if it holds a flight
    try:
        lock = claim_run_folder(asked, next_free=args.out is None)
    except RunFolderError as e:
        print(f"sitl-formation run: {e}", file=sys.stderr)
        return EXIT_USAGE
    out = lock.path
    run_id = new_run_id()
    lock.set_owner(run_id)
    cfg = LaunchConfig(scenario=args.scenario, out=out, clock=args.clock, transport=args.transport, seed=args.seed,
                       duration_s=args.duration, solver=args.solver, ready_timeout_s=args.ready_timeout,
                       zenoh_config=zenoh_config, twin=not args.no_twin, gcs=args.gcs, pin=not args.no_pin,
                       zenoh_topology=args.zenoh_topology, scenario_name=sc.name, run_id=run_id)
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
            written = "partial summary " + str(out / "summary.json") if (out / "summary.json").exists() \
                else f"run folder: {out}"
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
    print(f"run folder: {out}")
    return EXIT_OK if summary.get("completed") else EXIT_FAIL


def cmd_link(args: argparse.Namespace) -> int:
    from .control_link import send_link_command

    try:
        msg = send_link_command(args.run_id, args.action, args.src, args.dst, args.loss, args.latency, args.hard,
                                args.timeout, args.zenoh_config)
    except (LookupError, TimeoutError, ValueError) as e:
        print(f"sitl-formation link: {e}", file=sys.stderr)
        return EXIT_FAIL if isinstance(e, TimeoutError) else EXIT_USAGE
    print(msg)
    return EXIT_OK


def format_runs(runs: Sequence[Mapping[str, Any]]) -> str:
    """The flights of ``runs`` (registry entries, see :func:`~sitl_formation.launch.list_runs`) as an aligned
    table: run id, scenario, clock, transport, sim time t / duration, state, folder, every process's pid."""
    from .launch import short_path

    def t_cell(r: Mapping[str, Any]) -> str:
        t, d = r.get("t_s"), r.get("duration_s")
        if t is None:
            return "-"
        return f"{float(t):.1f}" + ("" if d is None else f" / {float(d):.1f}") + " s"

    rows = [["run id", "scenario", "clock", "transport", "t", "state", "folder", "pids"]]
    for r in runs:
        pids: Mapping[str, Any] = r.get("pids") or {"launcher": r.get("launcher_pid")}
        rows.append([str(r.get("run_id", "?")), str(r.get("scenario", "?")), str(r.get("clock", "?")),
                     str(r.get("transport", "?")), t_cell(r), str(r.get("state", "?")),
                     short_path(str(r.get("out", "?"))), ", ".join(f"{name} {pid}" for name, pid in pids.items())])
    widths = [max(len(row[i]) for row in rows) for i in range(len(rows[0]))]
    return "\n".join("  ".join(c.ljust(w) for c, w in zip(row, widths)).rstrip() for row in rows)


def cmd_ps(args: argparse.Namespace) -> int:
    import json

    from .launch import list_runs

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

    from .launch import find_run, format_run_brief, launcher_alive, short_path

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
        print(f"sitl-formation stop: run {name}: not allowed to signal its launcher "
              f"(pid {info['launcher_pid']})", file=sys.stderr)
        return EXIT_FAIL
    deadline = time.monotonic() + args.timeout
    while launcher_alive(info):
        if time.monotonic() > deadline:
            print(f"sitl-formation stop: run {name} did not end within {args.timeout:g} s", file=sys.stderr)
            return EXIT_FAIL
        time.sleep(0.1)
    summary = Path(str(info["out"])) / "summary.json"
    written = f"partial summary {short_path(str(summary))}" if summary.exists() \
        else "no summary (the flight had not started)"
    print(f"run {name}: stopped; {written}")
    return EXIT_OK


def _which_run(folder: Path) -> str:
    from .launch import run_id_of

    rid = run_id_of(folder)
    return f"{folder}: run {rid}" if rid else f"{folder}: no run id (not a flight of `run`)"


def cmd_report(args: argparse.Namespace) -> int:
    from .logreport import LogError, report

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
    import json
    import queue

    from .launch import AmbiguousRunError, find_run
    from .monitor import run_monitor
    from .procs import BusSpec, bus_spec_from_registry, open_bus
    from .transport.bus import MONITOR_SYSID

    if args.connect:
        if not args.run_id:
            print("sitl-formation monitor: --connect: give the flight's --run-id too", file=sys.stderr)
            return EXIT_USAGE
        spec = BusSpec("zenoh", args.run_id, (), connect=(args.connect,), connect_timeout_s=3.0,
                       zenoh_config=args.zenoh_config)
    else:
        try:
            info = find_run(args.run_id)
        except LookupError as e:  # none: 1 (as when it stopped); several, none named: 2, a bad invocation
            print(f"sitl-formation monitor: {e}", file=sys.stderr)
            return EXIT_USAGE if isinstance(e, AmbiguousRunError) else EXIT_FAIL
        spec = bus_spec_from_registry(info, connect_timeout_s=3.0, zenoh_config=args.zenoh_config)
    snaps: queue.Queue[bytes] = queue.Queue()
    try:
        bus = open_bus(spec, MONITOR_SYSID, planes=("sim/status",))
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
            snap = json.loads(data)
            return snap if isinstance(snap, dict) else None
        except (queue.Empty, ValueError):
            return None

    try:
        return run_monitor(get_snapshot, once=args.once, as_json=args.json)
    finally:
        bus.close()


def cmd_scenarios(args: argparse.Namespace) -> int:
    from .scenario import packaged_scenarios

    for name in packaged_scenarios():
        print(name)
    return EXIT_OK


def main(argv: Sequence[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    handlers = {"simulate": cmd_simulate, "compare": cmd_compare, "run": cmd_run, "link": cmd_link,
                "report": cmd_report, "monitor": cmd_monitor, "ps": cmd_ps, "stop": cmd_stop,
                "scenarios": cmd_scenarios}
    try:
        return handlers[args.command](args)
    except ScenarioError as e:
        print(str(e), file=sys.stderr)
        return EXIT_USAGE
    except KeyboardInterrupt:
        print("sitl-formation: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
