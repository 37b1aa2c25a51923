"""What a UAV process loads: a guard on its memory (issue 5: <= 150 MB per vehicle process).

Each test is a fresh interpreter that goes the way ``python -m vehicles`` goes (its ``__main__``, run as a
program, then the kernels' warmup and both buses, as ``VehicleProcess.run`` does), and looks at ``sys.modules``.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]

# The vehicle's own start-up, then what its run loads. --id 99 is no vehicle of paper: entry() has imported the
# process module and loaded the scenario, then returns 2.
CHILD = """
import json, runpy, sys
sys.argv = ["vehicles", "--scenario", "paper", "--id", "99"]
try:
    runpy.run_module("vehicles", run_name="__main__", alter_sys=True)
except SystemExit as e:
    assert e.code == 2, e.code
from sitl_formation.brain.warmup import warmup
warmup()
import sitl_formation.transport.udp_bus, sitl_formation.transport.zenoh_bus
print(json.dumps({name: mod is not None for name, mod in sys.modules.items()}))
"""

# Never in a UAV process: plotting and report tooling, the launcher and tools, the ground, the scipy reference
# solver, pymavlink's mavutil (environment variables and global dialect state at import).
NEVER = (
    "matplotlib",
    "rich",
    "pymavlink.mavutil",
    "ground",
    "scipy.optimize",
    "scipy.linalg",
    "numpy.testing",
    "numpy.f2py",
    "unittest",
    "sitl_formation.analysis.report",
    "sitl_formation.analysis.experiment",
    "sitl_formation.analysis.logreport",
    "sitl_formation.analysis.logread",
    "sitl_formation.analysis.logwrite",
    "sitl_formation.analysis.metrics",
    "sitl_formation.launch.monitor",
    "sitl_formation.launch.launcher",
    "sitl_formation.launch.cli",
    "sitl_formation.messages.tlog",
    "sitl_formation.control.reference",
)


def _vehicle_modules() -> dict[str, bool]:
    res = subprocess.run([sys.executable, "-c", CHILD], cwd=ROOT, capture_output=True, text=True, timeout=300)
    assert res.returncode == 0, res.stderr
    modules: dict[str, bool] = json.loads(res.stdout.strip().splitlines()[-1])
    return modules


def test_vehicle_process_imports_nothing_it_never_uses() -> None:
    from sitl_formation.host.tuning import KEEP_OUT, NUMBA_CONFIG_FILE

    assert not (ROOT / NUMBA_CONFIG_FILE).exists()  # else yaml is (rightly) imported
    modules = _vehicle_modules()
    # what it does need is there (the test is not vacuous)
    for name in (
        "vehicles.process",
        "numba",
        "sitl_formation.control._kernels",
        "sitl_formation.messages.codec",
        "sitl_formation.transport.zenoh_bus",
    ):
        assert modules.get(name), name
    loaded = {name for name, real in modules.items() if real}
    never = [name for name in loaded if any(name == n or name.startswith(n + ".") for n in NEVER)]
    assert never == []
    # kept out by vehicles.__main__ with sitl_formation.host.tuning.keep_out (numba probed for them and found
    # nothing), not merely not yet imported
    for name in (*KEEP_OUT, "yaml"):
        assert modules.get(name) is False, name
        assert not [m for m in loaded if m.startswith(name + ".")], name


def test_yaml_is_kept_out_only_without_a_numba_config_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    from sitl_formation.host.tuning import KEEP_OUT, NUMBA_CONFIG_FILE, vehicle_keep_out

    monkeypatch.chdir(tmp_path)
    assert vehicle_keep_out() == (*KEEP_OUT, "yaml")
    (tmp_path / NUMBA_CONFIG_FILE).write_text("cache_dir: /tmp/x\n")
    assert vehicle_keep_out() == KEEP_OUT


def test_keep_out_leaves_an_imported_module_alone() -> None:
    code = (
        "import sys, json; import sitl_formation.host.tuning as m; m.keep_out(('json', 'not_a_module_xyz'));"
        "assert sys.modules['json'] is json and sys.modules['not_a_module_xyz'] is None;"
        "\ntry:\n import not_a_module_xyz\nexcept ImportError: pass\nelse: raise AssertionError"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert res.returncode == 0, res.stderr


def test_release_llvm_pages_leaves_llvm_working() -> None:
    # Released pages are libllvmlite's read-only, unwritten ones: LLVM still works after (a kernel compiled in
    # memory, which runs LLVM's optimizer and code generator and their relocated vtables) and its pages come back
    # from the page cache as it runs.
    code = """
import re
def rss():
    return int(re.search(r"VmRSS:\\s+(\\d+)", open("/proc/self/status").read()).group(1)) / 1024
import sitl_formation.host.tuning as m
import llvmlite.binding
before = rss()
released = m.release_llvm_pages()
after = rss()
assert released > 10 and before - after > 10, (released, before, after)
assert m.release_llvm_pages() == 0.0  # nothing resident left to release
assert m.release_llvm_pages("not_a_library_xyz") == 0.0
from numba import njit
@njit(cache=False)
def f(x):
    return 2.0 * x + 1.0
assert f(3.0) == 7.0
m.release_llvm_pages()
@njit(cache=False)
def g(x):
    return x * x
assert g(3.0) == 9.0 and f(1.0) == 3.0
"""
    if not Path("/proc/self/smaps").exists():
        pytest.skip("no /proc/self/smaps")
    res = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
