"""``python -m vehicles --scenario S --id N [--transport zenoh|udp] [--connect ENDPOINT] [--run-id ID]``.

Run as a program, the process first makes :data:`KEEP_OUT` unimportable (see
:func:`keep_out`): what numba would load for features the kernels never use. Its start-up then
loads the numba kernels (:func:`warm_up`) and lets go of the pages of LLVM's code that only the
start-up ran (:func:`release_llvm_pages`), before the flight.
"""

from __future__ import annotations

import argparse
import gc
import os
import signal
import sys
from collections.abc import Callable

from sitl_formation.procs import add_common_args, setup_from_args

#: Packages a UAV process never imports. numba loads them only to probe for optional features when its CPU
#: target comes up (``control.warmup``), and each probe treats ImportError as "not available":
#:
#: * ``scipy``: ``numba.np.arraymath`` imports ``scipy.linalg.cython_blas`` to offer ``np.dot``/``np.linalg`` in
#:   kernels (ours use neither), and with it scipy.linalg, numpy.testing, numpy.f2py, unittest...: a large share
#:   of the process's resident memory; numba's own ``import scipy`` (a version check) some more.
#: * ``cffi``: numba's support for calling cffi functions from kernels (unused).
#:
#: A kernel that uses ``np.dot`` or ``np.linalg`` fails to compile here ("scipy 0.16+ is required for linear
#: algebra"): it would need scipy taken out of this list, and the memory back.
KEEP_OUT = ("scipy", "cffi")

#: numba's configuration file, read from the working directory with pyyaml (``yaml``) when that imports.
#: Without the file numba imports yaml for nothing (18 modules), kept out by :func:`vehicle_keep_out`.
NUMBA_CONFIG_FILE = ".numba_config.yaml"


def vehicle_keep_out() -> tuple[str, ...]:
    """What a vehicle keeps out: :data:`KEEP_OUT`, and ``yaml`` unless numba has a :data:`NUMBA_CONFIG_FILE`
    to read with it (then it stays importable, and the file is read as before)."""
    return KEEP_OUT if os.path.isfile(NUMBA_CONFIG_FILE) else (*KEEP_OUT, "yaml")


def keep_out(names: tuple[str, ...] = KEEP_OUT) -> None:
    """Make ``names`` unimportable in this process (``import`` raises ImportError); for a process's ``__main__`` only.

    A name already imported is left alone. Process-wide and irreversible in effect (numba caches what its probes
    found), hence never done on import of this module.
    """
    for name in names:
        if name not in sys.modules:
            sys.modules[name] = None  # type: ignore[assignment]  # the import system's "not importable" marker


#: The shared library whose pages :func:`release_llvm_pages` releases: LLVM, in llvmlite.
LLVM_LIBRARY = "libllvmlite"
_MADV_DONTNEED = 4  # <sys/mman.h>, Linux


def release_llvm_pages(library: str = LLVM_LIBRARY) -> float:
    """Take this process's resident pages of ``library``'s read-only file mappings out of its page tables
    (``madvise(MADV_DONTNEED)``); the MB released (0.0 where there is no ``/proc/self/smaps`` or no madvise).

    Much of a vehicle's resident memory (VmRSS, what ``top`` shows; the README's performance notes have the
    figures) is pages of libllvmlite.so's code and read-only data: its static initializers when it loads, then
    numba compiling its runtime (NRT) with LLVM at the first kernel; loading kernels from numba's cache touches
    some more. A tick never runs LLVM (the kernels are machine code by then), so those pages stay resident
    for nothing. They are shared, clean file pages: the kernel's page cache keeps them, only this process stops
    mapping them, and should LLVM run again (a kernel compiled for a new signature) they come back from the page
    cache as minor faults. A mapping is released only when read-only and without a page of its own
    (``Anonymous: 0`` in smaps): a page written in it (a relocated one) would come back as the file's, so such a
    mapping (libllvmlite's RELRO) is left alone.
    """
    import ctypes

    try:
        libc = ctypes.CDLL(None, use_errno=True)
        madvise = libc.madvise
    except (OSError, AttributeError):
        return 0.0
    madvise.argtypes = (ctypes.c_void_p, ctypes.c_size_t, ctypes.c_int)
    madvise.restype = ctypes.c_int
    maps: list[list[int]] = []  # [start, end, Rss kB, Anonymous kB] of the read-only mappings of library
    cur: list[int] | None = None
    try:
        with open("/proc/self/smaps") as f:
            for line in f:
                key, _, rest = line.partition(" ")
                if not key.endswith(":"):  # a mapping's first line: "start-end perms offset dev inode [path]"
                    fields = line.split(None, 5)
                    cur = None
                    if len(fields) > 5 and library in os.path.basename(fields[5].strip()) and fields[1][1] != "w":
                        lo, _, hi = fields[0].partition("-")
                        cur = [int(lo, 16), int(hi, 16), 0, -1]
                        maps.append(cur)
                elif cur is not None and key in ("Rss:", "Anonymous:"):
                    cur[2 if key == "Rss:" else 3] = int(rest.split()[0])
    except (OSError, ValueError, IndexError):
        return 0.0
    released = 0
    for start, end, rss_kb, anon_kb in maps:
        if anon_kb == 0 and rss_kb > 0 and madvise(start, end - start, _MADV_DONTNEED) == 0:
            released += rss_kb
    return released / 1024.0


def warm_up(solver: str) -> None:
    """Load (or compile) every kernel of a vehicle flying ``solver`` (``control.warmup``), releasing LLVM's
    pages as it goes.

    In two parts, each followed by :func:`release_llvm_pages`: the tick's kernels first (numba compiles its
    runtime there), then the solver's. The peak of the start-up is then 137 MB, not 162 (a release after the
    whole warmup) or 143 (after loading libllvmlite and after the whole warmup). ``VehicleProcess.run``
    calls ``control.warmup`` again for the same kernels: all loaded, that takes about a millisecond.
    """
    from sitl_formation._tick_warmup import warmup_tick
    from sitl_formation.control import warmup

    warmup_tick()
    release_llvm_pages()
    warmup(tick=False, solvers=(solver,), helpers=False)
    release_llvm_pages()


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


def entry(argv: list[str] | None = None, on_flown: Callable[[int], None] | None = None) -> int:
    """Parse, warm up and fly; ``on_flown(rc)`` is called once the vehicle has flown (see :func:`flown`).

    The start-up runs without Python's cyclic garbage collector: importing and loading numba's kernels made
    ~250 collections, 0.1 s of a vehicle's ~0.9 s start-up, that freed nothing measurable (the same RSS).
    Before the flight what the start-up made is frozen (``gc.freeze``: never scanned again) and the collector
    is on again; a flight's ticks make no collection at all.
    """
    gc.disable()
    try:
        return _entry(argv, on_flown)
    finally:
        gc.enable()


def _entry(argv: list[str] | None, on_flown: Callable[[int], None] | None) -> int:
    args = parse(argv)
    from .process import VehicleConfig, main  # numba, after keep_out (and not for --help)

    release_llvm_pages()  # what loading libllvmlite touched (its static initializers): 34 MB
    sc, key, spec = setup_from_args(args, f"vehicle {args.id}")
    if args.id not in {v.sysid for v in sc.vehicles}:
        print(f"vehicle: --id: no vehicle with sysid {args.id} in {sc.source}", file=sys.stderr)
        return 2
    def stop_early(signum: int, frame: object) -> None:  # nothing is open yet: just go (main() replaces this)
        raise SystemExit(0)

    signal.signal(signal.SIGTERM, stop_early)
    signal.signal(signal.SIGINT, stop_early)
    warm_up(args.solver or sc.control.solver)
    gc.freeze()
    gc.enable()
    rc = main(VehicleConfig(sc, args.id, spec, key, args.solver, args.lockstep_wait, rejoin=args.rejoin))
    if on_flown is not None:
        on_flown(rc)
    return rc


def flown(rc: int) -> None:
    """Leave after a flight: the buses are closed by now (``VehicleProcess.run``'s finally) and nothing is
    buffered but stdio; what is left is the interpreter's teardown of numba and zenoh, ~0.25 s of CPU a vehicle
    that the ground's run-folder writing (its figures) would share the cores with, at the end of every flight."""
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(rc)


if __name__ == "__main__":
    keep_out(vehicle_keep_out())
    sys.exit(entry(on_flown=flown))
