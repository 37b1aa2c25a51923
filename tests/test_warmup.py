"""The numba kernels compiled once before a flight (``sitl_formation.launch.precompile``), and a cold first ``run``.

The cold test is the user's first command on a fresh machine: ``sitl-formation run`` with an empty
``NUMBA_CACHE_DIR`` and the default ready timeout must say it is compiling, compile, and fly the paper
scenario to the end; the next run loads the cache and says nothing of compiling.
"""

from __future__ import annotations

import os
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import pytest
from helpers import SHORT, Flight

from sitl_formation.launch import precompile as warmup


def test_fingerprint_follows_a_source_file_like_numbas_index(tmp_path: Path) -> None:
    src = tmp_path / "kernels.py"
    src.write_text("from ._jit import jit\nx = 1\n")
    other = tmp_path / "cli.py"
    other.write_text("y = 1\n")
    before = warmup.fingerprint(tmp_path)
    other.write_text("y = 2\n")  # no kernel in it: numba's cache stays warm
    assert warmup.fingerprint(tmp_path) == before
    assert warmup.fingerprint(tmp_path) == before
    os.utime(src, ns=(src.stat().st_atime_ns, src.stat().st_mtime_ns + 1_000_000_000))  # touched: numba recompiles
    touched = warmup.fingerprint(tmp_path)
    assert touched != before
    src.write_text("from ._jit import jit\nx = 22\n")
    assert warmup.fingerprint(tmp_path) not in (before, touched)


def test_the_stamp_lives_in_numbas_cache_dir(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path / "cache"))
    assert warmup.cache_dir() == tmp_path / "cache"
    stamp = warmup.stamp_path()
    assert stamp is not None and stamp.parent == tmp_path / "cache"
    assert warmup.is_warm() is False
    stamp.write_text("")
    assert warmup.is_warm() is True


def test_no_writable_cache_dir_is_said(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    blocker = tmp_path / "a-file"
    blocker.write_text("")
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(blocker / "cache"))  # under a file: cannot be made
    assert warmup.cache_dir() is None
    assert warmup.is_warm() is None


def test_a_failing_part_names_itself_and_leaves_no_stamp(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("NUMBA_CACHE_DIR", str(tmp_path))
    with pytest.raises(warmup.WarmupError, match=r"compiling the no-such-part kernels failed \(exit 2\)"):
        warmup.compile_kernels(groups=("no-such-part",))
    assert warmup.is_warm() is False


def test_warmup_command_compiles_then_says_it_is_done(tmp_path: Path) -> None:
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path)}
    blocker = tmp_path / "file"
    blocker.write_text("")
    env_bad = {**env, "NUMBA_CACHE_DIR": str(blocker / "cache")}  # nowhere to compile into: said, exit 0
    done = subprocess.run(
        [sys.executable, "-m", "sitl_formation", "warmup"], capture_output=True, text=True, env=env_bad, timeout=60
    )
    assert done.returncode == 0 and "no writable cache directory" in done.stderr
    stamp = tmp_path / f"{warmup.STAMP_PREFIX}{warmup.fingerprint()}"
    stamp.write_text("")  # as a finished compile leaves it
    done = subprocess.run(
        [sys.executable, "-m", "sitl_formation", "warmup"], capture_output=True, text=True, env=env, timeout=60
    )
    assert done.returncode == 0 and "compiled already" in done.stdout


def test_a_cold_first_run_compiles_once_says_so_and_flies(tmp_path: Path, run_flight: Callable[..., Flight]) -> None:
    env = {"NUMBA_CACHE_DIR": str(tmp_path / "numba-cache")}
    # the README's first command, every default (the ready timeout too) but the flight's length: the kill at
    # 30 s and a Table I stay in it (bench_cold_start times the whole 150 s flight)
    cold = run_flight("--duration", "32", name="cold", env=env)
    rc, text = cold.wait(400)
    assert rc == 0, text[-3000:]
    assert "compiling the numba kernels, first run only" in text
    assert "kernels compiled in" in text
    assert cold.summary()["completed"] is True
    assert (cold.out / "table1.md").exists()
    assert any(
        p.name.startswith(warmup.STAMP_PREFIX) and not p.name.endswith("lock")
        for p in (tmp_path / "numba-cache").iterdir()
    )
    warm = run_flight(str(SHORT), "--transport", "udp", "--no-twin", name="warm", env=env)
    rc, text = warm.wait(400)
    assert rc == 0, text[-3000:]
    assert "compiling" not in text
