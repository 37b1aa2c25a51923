"""Linux-specific tuning of the vehicle and ground processes, in one place and behind one switch.

What a process does to start faster, use less memory and leave quickly, none of which changes a number
it computes: keep out packages numba would load for nothing (:func:`keep_out`), give back LLVM's code
pages after the start-up (:func:`release_llvm_pages`), run the start-up without the cyclic garbage
collector and freeze what it made (:func:`startup_gc`, :func:`freeze_heap`), and leave with ``os._exit``
once everything is written (:func:`exit_now`). The switch is :func:`enabled`: on Linux unless the
environment says ``SITL_FORMATION_TUNING=0``; off, every function here does nothing special (and
:func:`exit_now` leaves by ``sys.exit``). This module imports only the standard library: nothing of
the numerics, transports, processes or analysis.
"""

from __future__ import annotations

import contextlib
import gc
import os
import sys
from collections.abc import Iterator
from contextlib import contextmanager
from typing import NoReturn

SWITCH = "SITL_FORMATION_TUNING"
"""The environment variable that turns the tuning off (``0``); on by default on Linux."""


def enabled() -> bool:
    """Whether the processes tune themselves: on Linux, unless :data:`SWITCH` is ``0``."""
    return sys.platform.startswith("linux") and os.environ.get(SWITCH, "1") != "0"


#: Packages a UAV process never imports. numba loads them only to probe for optional features when its CPU
#: target comes up (the warm-up of :mod:`sitl_formation.brain.warmup`), and each probe treats ImportError as "not available":
#:
#: * ``scipy``: ``numba.np.arraymath`` imports ``scipy.linalg.cython_blas`` to offer ``np.dot``/``np.linalg`` in
#:   kernels (ours use neither), and with it scipy.linalg, numpy.testing, numpy.f2py, unittest...; numba's own
#:   ``import scipy`` is a version check.
#: * ``cffi``: numba's support for calling cffi functions from kernels (unused).
#:
#: A kernel that uses ``np.dot`` or ``np.linalg`` fails to compile here ("scipy 0.16+ is required for linear
#: algebra"): it would need scipy taken out of this list.
KEEP_OUT = ("scipy", "cffi")

#: numba's configuration file, read from the working directory with pyyaml (``yaml``) when that imports.
#: Without the file numba imports yaml for nothing; :func:`vehicle_keep_out` keeps it out then.
NUMBA_CONFIG_FILE = ".numba_config.yaml"


def vehicle_keep_out() -> tuple[str, ...]:
    """What a vehicle keeps out: :data:`KEEP_OUT`, and ``yaml`` unless numba has a :data:`NUMBA_CONFIG_FILE`
    to read with it (then it stays importable, and the file is read as before)."""
    return KEEP_OUT if os.path.isfile(NUMBA_CONFIG_FILE) else (*KEEP_OUT, "yaml")


def keep_out(names: tuple[str, ...] = KEEP_OUT) -> None:
    """Make ``names`` unimportable in this process (``import`` raises ImportError); for a process's ``__main__`` only.

    A name already imported is left alone. Process-wide and irreversible in effect (numba caches what its probes
    found), hence never done on import of this module. Nothing when tuning is off (:func:`enabled`).
    """
    if not enabled():
        return
    for name in names:
        if name not in sys.modules:
            sys.modules[name] = None  # type: ignore[assignment]  # the import system's "not importable" marker


#: The shared library whose pages :func:`release_llvm_pages` releases: LLVM, in llvmlite.
LLVM_LIBRARY = "libllvmlite"
_MADV_DONTNEED = 4  # <sys/mman.h>, Linux


def release_llvm_pages(library: str = LLVM_LIBRARY) -> float:
    """Take this process's resident pages of ``library``'s read-only file mappings out of its page tables
    (``madvise(MADV_DONTNEED)``); the MB released (0.0 where there is no ``/proc/self/smaps`` or no madvise,
    or when tuning is off).

    A large part of a vehicle's resident memory (VmRSS, what ``top`` shows) is pages of libllvmlite.so's
    code and read-only data: its static initializers when it loads, then numba compiling its runtime (NRT)
    with LLVM at the first kernel; loading kernels from numba's cache touches a few more. A tick never
    runs LLVM (the kernels are machine code by then), so those pages stay resident for nothing. They are
    shared, clean file pages: the kernel's page cache keeps them, only this process stops mapping them, and
    should LLVM run again (a kernel compiled for a new signature) they come back from the page cache as
    minor faults. A mapping is released only when read-only and without a page of its own (``Anonymous: 0``
    in smaps): a page written in it (a relocated one) would come back as the file's, so such a mapping
    (libllvmlite's RELRO) is left alone.
    """
    import ctypes

    if not enabled():
        return 0.0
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


@contextmanager
def startup_gc() -> Iterator[None]:
    """Run a process's start-up (imports, loading kernels) without the cyclic garbage collector, which
    frees nothing there; it is on again afterwards. Nothing when tuning is off."""
    if not enabled():
        yield
        return
    gc.disable()
    try:
        yield
    finally:
        gc.enable()


def freeze_heap() -> None:
    """Freeze what exists now (``gc.freeze``): the collections of the flight never scan it again, so none
    holds up a tick; and turn the collector on (also inside :func:`startup_gc`). Nothing when tuning is off."""
    if enabled():
        gc.freeze()
        gc.enable()


def exit_now(rc: int) -> NoReturn:
    """Leave the process with ``rc`` once everything is written and closed: stdio is flushed and the
    interpreter's teardown (numba, zenoh, matplotlib) skipped with ``os._exit``. With tuning off, an
    ordinary ``sys.exit``."""
    for stream in (sys.stdout, sys.stderr):
        with contextlib.suppress(OSError, ValueError):  # a reader gone: nothing to keep
            stream.flush()
    if not enabled():
        sys.exit(rc)
    os._exit(rc)
