"""``python -m vehicles --scenario S --id N [--transport zenoh|udp] [--connect ENDPOINT] [--run-id ID]``.

Run as a program, the process first makes :data:`KEEP_OUT` unimportable (see
:func:`keep_out`): what numba would load for features the kernels never use.
"""

from __future__ import annotations

import argparse
import sys

from sitl_formation.procs import add_common_args, setup_from_args

#: Packages a UAV process never imports. numba loads them only to probe for optional features when its CPU
#: target comes up (``control.warmup``), and each probe treats ImportError as "not available":
#:
#: * ``scipy``: ``numba.np.arraymath`` imports ``scipy.linalg.cython_blas`` to offer ``np.dot``/``np.linalg`` in
#:   kernels (ours use neither), and with it scipy.linalg, numpy.testing, numpy.f2py, unittest...: 16 MB of the
#:   process's resident memory; numba's own ``import scipy`` (a version check) 1 MB more.
#: * ``cffi``: numba's support for calling cffi functions from kernels (unused): 1.3 MB.
#:
#: A kernel that uses ``np.dot`` or ``np.linalg`` fails to compile here ("scipy 0.16+ is required for linear
#: algebra"): it would need scipy taken out of this list, and the memory back.
KEEP_OUT = ("scipy", "cffi")


def keep_out(names: tuple[str, ...] = KEEP_OUT) -> None:
    """Make ``names`` unimportable in this process (``import`` raises ImportError); for a process's ``__main__`` only.

    A name already imported is left alone. Process-wide and irreversible in effect (numba caches what its probes
    found), hence never done on import of this module.
    """
    for name in names:
        if name not in sys.modules:
            sys.modules[name] = None  # type: ignore[assignment]  # the import system's "not importable" marker


def parse(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(prog="python -m vehicles", description="one UAV of a formation, as a process")
    add_common_args(p)
    p.add_argument("--id", type=int, required=True, help="this vehicle's sysid")
    p.add_argument("--lockstep-wait", type=float, default=5.0,
                   help="lockstep: longest wait for a peer's v2v bundle, s (0 = real time: never wait)")
    p.add_argument("--rejoin", action="store_true",
                   help="real time: join the flight under way as this vehicle (a restart after a crash)")
    args = p.parse_args(argv)
    if args.rejoin and args.lockstep_wait > 0:
        p.error("--rejoin: only a real-time flight flies on without a vehicle (use --lockstep-wait 0)")
    return args


def entry(argv: list[str] | None = None) -> int:
    args = parse(argv)
    from .process import VehicleConfig, main  # numba, after keep_out (and not for --help)

    sc, key, spec = setup_from_args(args, f"vehicle {args.id}")
    if args.id not in {v.sysid for v in sc.vehicles}:
        print(f"vehicle: --id: no vehicle with sysid {args.id} in {sc.source}", file=sys.stderr)
        return 2
    return main(VehicleConfig(sc, args.id, spec, key, args.solver, args.lockstep_wait, rejoin=args.rejoin))


if __name__ == "__main__":
    keep_out()
    sys.exit(entry())
