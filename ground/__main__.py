"""``python -m ground --scenario S --out DIR [--clock lockstep|realtime] [--transport zenoh|udp] [...]``.

It parses the arguments, flies the ground (:func:`ground.process.main`) and leaves through
:func:`sitl_formation.host.tuning.exit_now`; it imports nothing of the vehicles.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from ground.process import GroundConfig, main
from sitl_formation.config.load import scenario_text
from sitl_formation.extras import missing_analysis
from sitl_formation.host.procs import add_common_args, overrides_from_args, setup_from_args
from sitl_formation.host.tuning import exit_now


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m ground", description="the ground process: clock, logger, run folder")
    add_common_args(p)
    p.add_argument("--out", type=Path, required=True, help="run folder")
    p.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep")
    p.add_argument("--ready-timeout", type=float, default=30.0, help="s to wait for every vehicle")
    p.add_argument("--lost-after", type=float, default=10.0, help="lockstep: s to wait for a silent vehicle")
    p.add_argument("--no-twin", action="store_true", help="skip the communication-based twin (no table1.md)")
    p.add_argument("--no-figures", action="store_true", help="write no figures (summary, logs and Table I still)")
    p.add_argument("--gcs", help="forward telemetry to a ground station, e.g. udp:127.0.0.1:14550")
    p.add_argument(
        "--gcs-remote",
        action="store_true",
        help="let the GCS bridge answer a ground station on another host (it binds the interface that "
        "routes there; without this it answers on loopback only)",
    )
    p.add_argument(
        "--gcs-per-vehicle",
        type=int,
        metavar="BASE",
        help="give vehicle N its own MAVLink endpoint, a TCP server on 127.0.0.1:BASE + 10 (N - 1) "
        "(sim_vehicle.py's rule from 5760)",
    )
    p.add_argument(
        "--attach",
        action="store_true",
        help="real time: join a flight already under way (a ground restarted after a crash); logs to "
        "the next free flight-N.tlog in the run folder",
    )
    args = p.parse_args(argv)
    if args.attach and args.clock != "realtime":
        p.error("--attach: only a real-time flight flies on without its ground (use --clock realtime)")
    return args


def entry(argv: list[str] | None = None) -> int:
    args = parse(argv)
    if problem := missing_analysis("the ground process (summary figures, Table I)"):
        print(f"ground: {problem}", file=sys.stderr)
        return 2
    sc, key, spec = setup_from_args(args, "ground")
    cfg = GroundConfig(
        scenario=sc,
        bus=spec,
        out=args.out,
        clock=args.clock,
        key=key,
        solver=args.solver,
        ready_timeout_s=args.ready_timeout,
        lost_after_s=args.lost_after,
        twin=not args.no_twin,
        figures=not args.no_figures,
        scenario_toml=scenario_text(args.scenario)[0],
        overrides=overrides_from_args(args),
        gcs=args.gcs,
        gcs_remote=args.gcs_remote,
        gcs_per_vehicle=args.gcs_per_vehicle,
        attach=args.attach,
    )
    try:
        return main(cfg)
    except (ValueError, OSError) as e:  # a bad --gcs target, an endpoint's port taken
        print(f"ground: {e}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    # Everything is written and closed by then (tlog fsynced, events, run folder, the bus); what is left is
    # the interpreter's teardown of numba, matplotlib and zenoh, which the launcher would wait for.
    exit_now(entry())
