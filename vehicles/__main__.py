"""``python -m vehicles --scenario S --id N [--transport zenoh|udp] [--connect ENDPOINT] [--run-id ID]``."""

from __future__ import annotations

import argparse
import sys

from sitl_formation.errors import ScenarioError
from sitl_formation.procs import add_common_args, bus_spec_from_args, key_from_args, scenario_from_args

from .process import VehicleConfig, main


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m vehicles", description="one UAV of a formation, as a process")
    add_common_args(p)
    p.add_argument("--id", type=int, required=True, help="this vehicle's sysid")
    p.add_argument("--lockstep-wait", type=float, default=5.0,
                   help="lockstep: longest wait for a peer's v2v bundle, s (0 = real time: never wait)")
    return p.parse_args(argv)


def entry(argv: list[str] | None = None) -> int:
    args = parse(argv)
    try:
        sc = scenario_from_args(args)
        sc.vehicle(args.id)
    except ScenarioError as e:
        print(str(e), file=sys.stderr)
        return 2
    except KeyError:
        print(f"vehicle: --id: no vehicle with sysid {args.id} in {args.scenario}", file=sys.stderr)
        return 2
    try:
        key = key_from_args(args)
        spec = bus_spec_from_args(args, [v.sysid for v in sc.vehicles])
    except (OSError, ValueError) as e:
        print(f"vehicle {args.id}: {e}", file=sys.stderr)
        return 2
    return main(VehicleConfig(sc, args.id, spec, key, args.solver, args.lockstep_wait))


if __name__ == "__main__":
    sys.exit(entry())
