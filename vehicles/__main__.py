"""``python -m vehicles --scenario S --id N [--transport zenoh|udp] [--connect ENDPOINT] [--run-id ID]``.

Run as a program, the process first makes :data:`~sitl_formation.host.tuning.KEEP_OUT` unimportable
(:func:`~sitl_formation.host.tuning.keep_out`): what numba would load for features the kernels never use.
Its start-up then loads the numba kernels (:func:`warm_up`) and lets go of the pages of LLVM's code
that only the start-up ran (:func:`~sitl_formation.host.tuning.release_llvm_pages`), before the flight.
That tuning is Linux's, in :mod:`sitl_formation.host.tuning` behind its one switch. This module parses
and starts; it imports no analysis.
"""

from __future__ import annotations

import argparse
import signal
import sys
from collections.abc import Callable

from sitl_formation.host.procs import add_common_args, setup_from_args
from sitl_formation.host.tuning import exit_now, freeze_heap, keep_out, release_llvm_pages, startup_gc, vehicle_keep_out


def warm_up(solver: str) -> None:
    """Load (or compile) every kernel of a vehicle flying ``solver`` (:func:`sitl_formation.brain.warmup.warmup`), releasing LLVM's
    pages as it goes.

    In two parts, each followed by :func:`~sitl_formation.host.tuning.release_llvm_pages`: the tick's kernels
    first (numba compiles its runtime there), then the solver's, so the start-up's peak memory stays lower
    than with one release after the whole warm-up. ``VehicleProcess.run`` calls the same warm-up again
    for the same kernels: all loaded, that is quick.
    """
    from sitl_formation.brain.warmup import warmup_tick
    from sitl_formation.control.solver import warmup

    warmup_tick()
    release_llvm_pages()
    warmup(solvers=(solver,), helpers=False)
    release_llvm_pages()


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m vehicles", description="one UAV of a formation, as a process")
    add_common_args(p)
    p.add_argument("--id", type=int, required=True, help="this vehicle's sysid")
    p.add_argument(
        "--lockstep-wait",
        type=float,
        default=5.0,
        help="lockstep: longest wait for a peer's v2v bundle, s (0 = real time: never wait)",
    )
    p.add_argument(
        "--rejoin",
        action="store_true",
        help="real time: join the flight under way as this vehicle (a restart after a crash)",
    )
    args = p.parse_args(argv)
    if args.rejoin and args.lockstep_wait > 0:
        p.error("--rejoin: only a real-time flight flies on without a vehicle (use --lockstep-wait 0)")
    return args


def entry(argv: list[str] | None = None, on_flown: Callable[[int], None] | None = None) -> int:
    """Parse, warm up and fly; ``on_flown(rc)`` is called once the vehicle has flown (see :func:`flown`).

    The start-up runs without Python's cyclic garbage collector (:func:`~sitl_formation.host.tuning.startup_gc`:
    importing and loading numba's kernels made many collections that freed nothing). Before the flight what
    the start-up made is frozen (:func:`~sitl_formation.host.tuning.freeze_heap`) and the collector is on again.
    """
    with startup_gc():
        return _entry(argv, on_flown)


def _entry(argv: list[str] | None, on_flown: Callable[[int], None] | None) -> int:
    args = parse(argv)
    from vehicles.process import VehicleConfig, main  # numba, after keep_out (and not for --help)

    release_llvm_pages()  # what loading libllvmlite touched (its static initializers)
    sc, key, spec = setup_from_args(args, f"vehicle {args.id}")
    if args.id not in {v.sysid for v in sc.vehicles}:
        print(f"vehicle: --id: no vehicle with sysid {args.id} in {sc.source}", file=sys.stderr)
        return 2

    def stop_early(signum: int, frame: object) -> None:  # nothing is open yet: just go (main() replaces this)
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, stop_early)
    signal.signal(signal.SIGINT, stop_early)
    warm_up(args.solver or sc.control.solver)
    freeze_heap()  # and the collector on for the flight
    rc = main(VehicleConfig(sc, args.id, spec, key, args.solver, args.lockstep_wait, rejoin=args.rejoin))
    if on_flown is not None:
        on_flown(rc)
    return rc


def flown(rc: int) -> None:
    """Leave after a flight: the buses are closed by now (``VehicleProcess.run``'s finally) and nothing is
    buffered but stdio; the interpreter's teardown of numba and zenoh would share the cores with the
    ground's run-folder writing (:func:`~sitl_formation.host.tuning.exit_now`)."""
    exit_now(rc)


if __name__ == "__main__":
    keep_out(vehicle_keep_out())
    sys.exit(entry(on_flown=flown))
