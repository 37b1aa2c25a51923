"""Compile the numba kernels once, before anything that flies needs them.

Every process of a flight (the vehicles, and the ground for its communication-based
twin) loads the same numba kernels. From a warm on-disk cache that is a load; from a
cold one (a fresh clone, a new numba, an edited kernel) every process would compile
them all at once, on a machine with fewer cores than processes, while the launcher
counts the time against its ready timeout. So ``run``, ``simulate`` and ``compare``
first ask :func:`is_warm`, and where the cache is cold :func:`compile_kernels`
compiles every kernel once, in :data:`GROUPS` spread over the cores (a process per
group, ``python -m sitl_formation.launch.precompile --group NAME``), then checks the whole set
loads in one process, and leaves a stamp beside numba's cache. The stamp names what
numba's cache depends on (:func:`fingerprint`: the sources that define or feed
kernels, by modification time and size as numba's own index checks them, numba's and
Python's versions, the machine), so an edited kernel or a new numba makes the cache
cold again, and an edited command line does not.

Where the stamp lives follows numba's own choice of cache directory
(:func:`cache_dir`): ``$NUMBA_CACHE_DIR``, else the package's ``__pycache__`` when it
is writable, else the user's cache directory. With no writable place at all numba
compiles in memory in every process, and :func:`is_warm` says so (``None``).

This module imports no kernel at import time (only a ``--group`` process does), and
no numerics module imports it.
"""

from __future__ import annotations

import argparse
import fcntl
import hashlib
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from importlib import metadata
from pathlib import Path
from types import MappingProxyType

PACKAGE_DIR = Path(__file__).resolve().parent

STAMP_PREFIX = "sitl_formation-kernels-"
"""The stamp file's name: this prefix and the :func:`fingerprint`."""


def _group_tick() -> None:
    from sitl_formation.brain.warmup import warmup_tick

    warmup_tick()


def _group_newton() -> None:
    from sitl_formation.control.solver import warmup

    warmup(solvers=("newton",), helpers=False)


def _group_costate() -> None:
    from sitl_formation.control.solver import warmup

    warmup(solvers=("costate",), helpers=True)  # the paper's solver, and the test/bench helpers


def _group_all() -> None:
    """What ``simulate`` loads, which is all a vehicle or the ground loads: the final check of a compile."""
    from sitl_formation.brain.warmup import warmup

    warmup()


GROUPS: Mapping[str, Callable[[], None]] = MappingProxyType(
    {"newton": _group_newton, "tick": _group_tick, "costate": _group_costate}
)
"""The kernels in parts that compile independently, the longest first (they are started in this order):
the default solver's, a vehicle's tick outside the solver (EKFs, plant, guidance), and the paper's solver
with the helpers that only tests and benchmarks call on their own."""

CHECK = "all"
"""The group run last, alone: every kernel loaded in one process, so that whatever a part missed (two parts
saving the same kernel's cache index at once) is compiled there once, not in every process of a flight."""


class WarmupError(RuntimeError):
    """A compile process failed; the message names the group and shows the end of its output."""


def cache_dir() -> Path | None:
    """The directory numba keeps this package's cache in (and the stamp beside it), by numba's own rule; None
    where nothing is writable (numba then compiles in memory, in every process)."""
    env = os.environ.get("NUMBA_CACHE_DIR")
    if env:
        candidates = [Path(env)]
    else:
        xdg = os.environ.get("XDG_CACHE_HOME") or str(Path.home() / ".cache")
        candidates = [PACKAGE_DIR / "__pycache__", Path(xdg) / "numba"]
    for d in candidates:
        try:
            d.mkdir(parents=True, exist_ok=True)
            tempfile.TemporaryFile(dir=d).close()
        except OSError:
            continue
        return d
    return None


KERNEL_MARK = "_jit import"
"""What a source file holds when it defines numba kernels or hands them their arrays (it imports from
:mod:`sitl_formation._jit`): the files whose edits make numba's cache of the package cold."""


def kernel_sources(package_dir: Path = PACKAGE_DIR) -> list[Path]:
    """The source files under ``package_dir`` that hold :data:`KERNEL_MARK`, sorted."""
    return sorted(p for p in package_dir.rglob("*.py") if KERNEL_MARK in p.read_text(errors="replace"))


def fingerprint(package_dir: Path = PACKAGE_DIR) -> str:
    """A digest of what numba's cache of this package depends on: the path, modification time and size of
    every :func:`kernel_sources` file under ``package_dir`` (numba's index checks the same of each kernel's
    file), numba's, llvmlite's and Python's versions, and the machine."""
    h = hashlib.sha256()
    for name in ("numba", "llvmlite", "numpy"):
        try:
            h.update(f"{name}={metadata.version(name)};".encode())
        except metadata.PackageNotFoundError:
            h.update(f"{name}=?;".encode())
    h.update(f"{sys.version};{platform.machine()};{sys.executable};".encode())
    for path in kernel_sources(package_dir):
        st = path.stat()
        h.update(f"{path}:{st.st_mtime_ns}:{st.st_size};".encode())
    return h.hexdigest()[:24]


def stamp_path() -> Path | None:
    d = cache_dir()
    return None if d is None else d / f"{STAMP_PREFIX}{fingerprint()}"


def is_warm() -> bool | None:
    """True when the kernels were compiled into numba's cache for these sources; None when numba has no
    writable cache directory (every process compiles for itself, nothing to do about it here)."""
    stamp = stamp_path()
    return None if stamp is None else stamp.exists()


@dataclass(frozen=True)
class GroupDone:
    name: str
    wall_s: float


def compile_kernels(
    jobs: int | None = None,
    on_done: Callable[[GroupDone], None] | None = None,
    groups: Sequence[str] = tuple(GROUPS),
) -> float:
    """Compile every kernel into numba's cache, ``jobs`` processes at a time (default: the usable cores), then
    run the :data:`CHECK` group and write the stamp. ``on_done`` hears of each group as it ends. Returns the
    wall time, s. Another process compiling the same cache meanwhile is waited for (a lock beside the stamp),
    and nothing is compiled twice. ``WarmupError`` if a group fails."""
    t0 = time.monotonic()
    stamp = stamp_path()
    lock_dir = stamp.parent if stamp is not None else Path(tempfile.gettempdir())
    with open(lock_dir / f"{STAMP_PREFIX}lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        if stamp is not None and stamp.exists():  # done by another run while this one waited
            return time.monotonic() - t0
        _run_groups(list(groups), jobs or _usable_cores(), on_done)
        _run_groups([CHECK], 1, on_done)
        if stamp is not None:
            for old in stamp.parent.glob(f"{STAMP_PREFIX}*"):
                if old.name != stamp.name and not old.name.endswith("lock"):
                    old.unlink(missing_ok=True)
            stamp.write_text(f"compiled in {time.monotonic() - t0:.1f} s\n")
    return time.monotonic() - t0


def _usable_cores() -> int:
    try:
        return max(1, len(os.sched_getaffinity(0)))
    except AttributeError:  # not on Linux
        return max(1, os.cpu_count() or 1)


def _run_groups(names: list[str], jobs: int, on_done: Callable[[GroupDone], None] | None) -> None:
    pending = list(names)
    running: dict[str, tuple[subprocess.Popen[bytes], float, Path]] = {}
    try:
        while pending or running:
            while pending and len(running) < jobs:
                name = pending.pop(0)
                out = Path(tempfile.mkstemp(prefix=f"sitl-formation-warmup-{name}-", suffix=".log")[1])
                with open(out, "wb") as f:
                    proc = subprocess.Popen(
                        [sys.executable, "-m", "sitl_formation.launch.precompile", "--group", name],
                        stdin=subprocess.DEVNULL,
                        stdout=f,
                        stderr=subprocess.STDOUT,
                    )
                running[name] = (proc, time.monotonic(), out)
            time.sleep(0.05)
            for name, (proc, started, out) in list(running.items()):
                if proc.poll() is None:
                    continue
                del running[name]
                text = out.read_text(errors="replace")
                out.unlink(missing_ok=True)
                if proc.returncode != 0:
                    tail = "\n".join("    " + line for line in text.splitlines()[-10:]) or "    (no output)"
                    raise WarmupError(f"compiling the {name} kernels failed (exit {proc.returncode}):\n{tail}")
                if on_done is not None:
                    on_done(GroupDone(name, time.monotonic() - started))
    finally:
        for proc, _, out in running.values():
            proc.kill()
            proc.wait()
            out.unlink(missing_ok=True)


def main(argv: Sequence[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m sitl_formation.launch.precompile",
        description="compile sitl-formation's numba kernels into numba's cache",
    )
    p.add_argument(
        "--group",
        choices=(*GROUPS, CHECK),
        help="compile one group in this process (what "
        "compile_kernels runs); default: every group, spread over the cores, then the stamp",
    )
    args = p.parse_args(argv)
    if args.group is not None:
        (_group_all if args.group == CHECK else GROUPS[args.group])()
        return 0
    warm = is_warm()
    if warm is None:
        print("numba has no writable cache directory (set NUMBA_CACHE_DIR): nothing to compile into", file=sys.stderr)
        return 1
    if warm:
        print(f"the kernels are compiled already, in {cache_dir()}")
        return 0
    try:
        wall = compile_kernels(on_done=lambda g: print(f"{g.name}: {g.wall_s:.1f} s", flush=True))
    except WarmupError as e:
        print(e, file=sys.stderr)
        return 1
    print(f"compiled in {wall:.1f} s into {cache_dir()}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
