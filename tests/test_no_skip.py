"""SITL_FORMATION_NO_SKIP=1 (set by .ci/run) turns a skip into a failure; without it a skip stays a skip."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

TESTS = Path(__file__).parent

SKIPPING = """
import pytest
pytest.importorskip("{module}")

def test_runs():
    pass
"""

SKIPPING_IN_TEST = """
import pytest

def test_skips():
    pytest.skip("no reason to run")

def test_passes():
    pass
"""


def _pytest(tmp_path: Path, source: str, enforce: bool) -> subprocess.CompletedProcess[str]:
    (tmp_path / "test_probe.py").write_text(source)
    (tmp_path / "test_other.py").write_text("def test_other():\n    pass\n")  # so that a run collects a test
    env = {**os.environ, "PYTHONPATH": str(TESTS)}
    env.pop("SITL_FORMATION_NO_SKIP", None)
    if enforce:
        env["SITL_FORMATION_NO_SKIP"] = "1"
    return subprocess.run(
        [sys.executable, "-m", "pytest", "-p", "no_skip", "-q", "-p", "no:cacheprovider", "--rootdir", str(tmp_path)],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=120,
    )


@pytest.mark.parametrize(
    "source", [SKIPPING.format(module="no_such_module_here"), SKIPPING_IN_TEST], ids=["collection", "test"]
)
def test_a_skip_fails_under_the_switch(tmp_path: Path, source: str) -> None:
    r = _pytest(tmp_path, source, enforce=True)
    assert r.returncode in (1, 2), r.stdout + r.stderr  # a failed test: 1; a collection error: 2
    assert "SITL_FORMATION_NO_SKIP=1 makes a skip a failure" in r.stdout


@pytest.mark.parametrize(
    "source", [SKIPPING.format(module="no_such_module_here"), SKIPPING_IN_TEST], ids=["collection", "test"]
)
def test_a_skip_stays_a_skip_without_it(tmp_path: Path, source: str) -> None:
    r = _pytest(tmp_path, source, enforce=False)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "skipped" in r.stdout


def test_nothing_skips_when_nothing_is_missing(tmp_path: Path) -> None:
    r = _pytest(tmp_path, SKIPPING.format(module="json"), enforce=True)
    assert r.returncode == 0, r.stdout + r.stderr
    assert "2 passed" in r.stdout


def test_ci_runs_pytest_with_the_switch() -> None:
    ci = (TESTS.parent / ".ci" / "run").read_text()
    assert "SITL_FORMATION_NO_SKIP=1 pytest\n" in ci
