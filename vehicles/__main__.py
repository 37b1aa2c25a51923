"""``python -m vehicles --scenario S --id N [--transport zenoh|udp] [--connect ENDPOINT] [--run-id ID]``."""

from __future__ import annotations

import argparse
import sys

from sitl_formation.procs import add_common_args, setup_from_args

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
    sc, key, spec = setup_from_args(args, f"vehicle {args.id}")
    if args.id not in {v.sysid for v in sc.vehicles}:
        print(f"vehicle: --id: no vehicle with sysid {args.id} in {sc.source}", file=sys.stderr)
        return 2
    return main(VehicleConfig(sc, args.id, spec, key, args.solver, args.lockstep_wait))


if __name__ == "__main__":
    sys.exit(entry())
