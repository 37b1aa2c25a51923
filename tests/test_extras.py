"""The dependencies split: a UAV process needs none of the analysis extra, and what needs it says so in one line."""

from __future__ import annotations

import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

from sitl_formation.extras import ANALYSIS, missing_analysis

ROOT = Path(__file__).resolve().parents[1]

HIDE = """
import importlib.abc, sys
class Hide(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path, target=None):
        if name.split(".")[0] in {hidden!r}:
            raise ModuleNotFoundError(f"No module named {{name!r}}", name=name)
        return None
sys.meta_path.insert(0, Hide())
"""


def _hidden(code: str, hidden: tuple[str, ...] = ANALYSIS) -> subprocess.CompletedProcess[str]:
    env = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
    return subprocess.run(
        [sys.executable, "-c", HIDE.format(hidden=set(hidden)) + code],
        capture_output=True,
        text=True,
        env=env,
        timeout=120,
        check=False,
    )


def test_the_package_needs_only_what_a_vehicle_needs_and_the_test_extra_installs_everything() -> None:
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    core = {d.split(">")[0].split("=")[0].split("[")[0].strip() for d in project["dependencies"]}
    assert core == {"numpy", "numba", "pymavlink", "eclipse-zenoh"}
    extras = project["optional-dependencies"]
    assert {d.split(">")[0] for d in extras["analysis"]} == set(ANALYSIS)
    assert "sitl-formation[analysis]" in extras["test"]


def test_with_everything_installed_nothing_is_missing() -> None:
    assert missing_analysis("anything") is None


@pytest.mark.integration  # processes of their own
def test_without_the_extra_a_vehicle_starts_and_the_analysis_commands_say_what_to_install() -> None:
    vehicle = _hidden(
        "import runpy\nsys.argv = ['vehicles', '--help']\nrunpy.run_module('vehicles', run_name='__main__')\n"
    )
    assert vehicle.returncode == 0, vehicle.stderr
    assert "--id" in vehicle.stdout
    for command in (["report", "nowhere"], ["simulate"], ["run"]):
        res = _hidden(f"from sitl_formation.launch.cli import main\nsys.exit(main({command!r}))\n")
        assert res.returncode == 2, (command, res.stderr)
        line = res.stderr.strip()
        assert line.count("\n") == 0, line
        assert f"sitl-formation {command[0]} needs scipy, matplotlib, rich" in line
        assert 'pip install "sitl-formation[analysis]"' in line
    ground = _hidden(
        "import runpy\nsys.argv = ['ground', '--scenario', 'paper', '--out', '/nonexistent/x']\n"
        "runpy.run_module('ground', run_name='__main__')\n"
    )
    assert ground.returncode == 2, ground.stderr
    assert "ground: the ground process" in ground.stderr and "analysis extra" in ground.stderr
    listing = _hidden("from sitl_formation.launch.cli import main\nsys.exit(main(['scenarios']))\n")
    assert listing.returncode == 0, listing.stderr
    assert "paper" in listing.stdout
