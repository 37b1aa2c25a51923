"""The ``sitl-formation`` command.

::

    sitl-formation simulate [SCENARIO] [--seed N] [--duration S] [--solver NAME] [--out DIR]
    sitl-formation compare  [SCENARIO] --seeds K [--first-seed N] [--solver NAME] [--out DIR]
    sitl-formation run      [SCENARIO] [--clock lockstep|realtime] [--transport zenoh|udp] [--seed N] [--duration S] [--out DIR]
    sitl-formation link     kill|restore|degrade [--from N] [--to M] [--loss P] [--latency S] [--hard] [--run-id ID]
    sitl-formation monitor  [--run-id ID] [--connect ENDPOINT] [--once] [--json]
    sitl-formation report   RUN_DIR [RUN_DIR_B] [--out DIR]
    sitl-formation scenarios

SCENARIO is a packaged name (``paper``) or a path to a TOML file. Exit codes: 0
done, 2 bad input (an invalid scenario or option: one line on stderr naming the
file, the field and the problem), 1 a failure while flying.
"""

from __future__ import annotations

import argparse
import sys
from collections.abc import Callable, Iterator, Sequence
from contextlib import contextmanager
from pathlib import Path
from typing import Any

from .errors import ScenarioError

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
    lk.add_argument("--run-id", help="the flight (default: the newest running)")
    lk.add_argument("--timeout", type=float, default=5.0, help="s to wait for the ground to take the command")
    lk.add_argument("--zenoh-config", help="the zenoh configuration of a secured run (see docs/zenoh-security.md)")

    rp = sub.add_parser("report", help="rebuild a run's summary, Table I and figures from its logs, or compare two runs")
    rp.add_argument("run_dir", type=Path, help="a run folder (flight.tlog, events.jsonl)")
    rp.add_argument("run_dir_b", type=Path, nargs="?",
                    help="a second run folder: Table I with RUN_DIR communication-based and this one sensor-based")
    rp.add_argument("--out", type=Path, help="folder to write (default RUN_DIR/report, or RUN_DIR_B/report-vs-NAME)")

    mo = sub.add_parser("monitor", help="watch a running flight: a live table per vehicle")
    mo.add_argument("--run-id", help="the flight (default: the newest running on this machine)")
    mo.add_argument("--connect", help="a zenoh endpoint of the flight (another machine); needs --run-id")
    mo.add_argument("--once", action="store_true", help="print one snapshot and exit")
    mo.add_argument("--json", action="store_true", help="as JSON (with --once: one object; else one per line)")
    mo.add_argument("--zenoh-config", help="the zenoh configuration of a secured run (see docs/zenoh-security.md)")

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
    import time

    from .experiment import comm_twin, fly, write_run_folder
    from .logreport import TWIN, remove_flight_log, write_flight_log
    from .procs import overrides_from_args
    from .scenario import scenario_text
    from .tlog import sim_epoch_us

    sc = _load(args, {"seed": args.seed} if args.seed is not None else None)
    text = scenario_text(args.scenario)[0]  # for events.jsonl, as run's ground logs it: report rebuilds from it
    out = args.out or Path("runs") / f"simulate-{sc.name}-seed{sc.seed}"
    if out.exists() and not out.is_dir():  # before flying, not after
        print(f"sitl-formation simulate: --out {out}: not a folder", file=sys.stderr)
        return EXIT_USAGE
    epoch_us = sim_epoch_us(time.time())  # the logs' stamps: the flight's start plus sim time
    with _progress(not args.no_progress, "flying") as prog:
        record, summary = fly(sc, args.solver, prog)
    twin = twin_record = None
    if sc.faults and not args.no_twin:
        with _progress(not args.no_progress, "communication-based twin") as prog:
            twin_record, twin = fly(comm_twin(sc), args.solver, prog)
    t1 = write_run_folder(out, record, summary, twin)
    write_flight_log(record, out, text, overrides_from_args(args), record.solver, epoch_us=epoch_us)
    if twin_record is not None:
        write_flight_log(twin_record, out / TWIN, text, overrides_from_args(args), twin_record.solver,
                         epoch_us=epoch_us)
    else:  # a twin's log left by an earlier flight into this folder is not this flight's
        remove_flight_log(out / TWIN)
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
    from .launch import LaunchConfig, LaunchError, Launcher

    sc = _load(args, {"seed": args.seed} if args.seed is not None else None)  # validate before anything starts
    out = args.out or Path("runs") / f"run-{sc.name}-seed{sc.seed}"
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
    cfg = LaunchConfig(scenario=args.scenario, out=out, clock=args.clock, transport=args.transport, seed=args.seed,
                       duration_s=args.duration, solver=args.solver, ready_timeout_s=args.ready_timeout,
                       zenoh_config=zenoh_config, twin=not args.no_twin, gcs=args.gcs, pin=not args.no_pin,
                       zenoh_topology=args.zenoh_topology)
    if args.gcs:
        from ground.gcs import parse_target

        try:
            parse_target(args.gcs)
        except ValueError as e:
            print(f"sitl-formation run: {e}", file=sys.stderr)
            return EXIT_USAGE
    with _progress(not args.no_progress, f"{args.clock} over {args.transport}") as prog:

        def on_line(name: str, line: str) -> None:
            if name == "ground" and line.startswith("PROGRESS "):
                _, k, n, *_ = line.split()
                prog(int(k), int(n))

        launcher = Launcher(cfg, [v.sysid for v in sc.vehicles], on_line)
        try:
            rc = launcher.launch()
        except LaunchError as e:
            print(f"sitl-formation run: {e}", file=sys.stderr)
            return EXIT_FAIL
        except KeyboardInterrupt:
            launcher.interrupt()
            try:
                [ch for ch in launcher.children if ch.name.startswith("ground")][-1].proc.wait(timeout=30.0)
            except Exception:
                pass
            print(f"sitl-formation run: interrupted; run folder: {out}", file=sys.stderr)
            return 130
        finally:
            launcher.teardown()
    summary_path = out / "summary.json"
    if rc != 0 or not summary_path.exists():
        print(f"sitl-formation run: the flight did not complete (ground exit {rc}); logs in {out / 'logs'}",
              file=sys.stderr)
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


def cmd_report(args: argparse.Namespace) -> int:
    from .logreport import LogError, report

    dirs = [args.run_dir] + ([args.run_dir_b] if args.run_dir_b is not None else [])
    try:
        text = report(dirs, args.out)
    except LogError as e:
        print(f"sitl-formation report: {e}", file=sys.stderr)
        return EXIT_USAGE
    print(text)
    return EXIT_OK


def cmd_monitor(args: argparse.Namespace) -> int:
    import json
    import queue

    from .launch import find_run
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
        except LookupError as e:
            print(f"sitl-formation monitor: {e}", file=sys.stderr)
            return EXIT_FAIL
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
                "report": cmd_report, "monitor": cmd_monitor, "scenarios": cmd_scenarios}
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
