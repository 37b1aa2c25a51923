"""The documented Python API: FlightRecord.arrays, and examples/fly_from_python.py run as a user runs it."""

from __future__ import annotations

import struct
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sitl_formation.config.load import load_scenario
from sitl_formation.sim.record import FlightRecord, VehicleArrays, VehicleTrace

ROOT = Path(__file__).resolve().parents[1]
EXAMPLE = ROOT / "examples" / "fly_from_python.py"
FLIGHT_TIMEOUT_S = 900.0  # a guard against a hung child on a loaded machine, not a speed target


def _trace(sysid: int, role: str, n: int, rng: np.random.Generator) -> VehicleTrace:
    modes: list[str | None] = [None] * n if role == "leader" else ["comm"] * (n // 2) + ["radar"] * (n - n // 2)
    return VehicleTrace(
        sysid=sysid,
        role=role,
        slot_m=None if role == "leader" else (-50.0, 50.0 * (sysid - 2.5)),
        follows=None if role == "leader" else 1,
        x_true=rng.normal(size=(n + 1, 4)),
        x_est=rng.normal(size=(n, 4)),
        u=rng.normal(size=(n, 2)),
        u_solver=rng.normal(size=(n, 2)),
        solve_time_s=rng.random(n),
        iterations=rng.integers(1, 9, n),
        mode=modes,
        delivered=rng.integers(0, 3, n),
    )


def test_arrays_gives_each_vehicle_by_sysid_with_the_documented_shapes():
    rng = np.random.default_rng(5)
    n = 7
    traces = {1: _trace(1, "leader", n, rng), 3: _trace(3, "wingman", n, rng), 2: _trace(2, "wingman", n, rng)}
    rec = FlightRecord(load_scenario("paper"), "newton", np.arange(n) * 0.1, traces, {}, [])
    assert rec.sysids == [1, 2, 3]
    a = rec.arrays(3)
    assert isinstance(a, VehicleArrays) and (a.sysid, a.role, a.follows, a.slot_m) == (3, "wingman", 1, (-50.0, 25.0))
    assert a.t_s.shape == (n,) and np.array_equal(a.t_s, np.arange(n) * 0.1)
    for name, shape in [
        ("x_true", (n, 4)),
        ("x_true_next", (n, 4)),
        ("x_est", (n, 4)),
        ("u", (n, 2)),
        ("u_solver", (n, 2)),
        ("solve_time_s", (n,)),
        ("iterations", (n,)),
        ("delivered", (n,)),
    ]:
        assert getattr(a, name).shape == shape, name
    tr = traces[3]
    assert np.array_equal(a.x_true, tr.x_true[:n]) and np.array_equal(a.x_true_next, tr.x_true[1:])
    assert np.array_equal(a.x_est, tr.x_est) and np.array_equal(a.u, tr.u) and np.array_equal(a.u_solver, tr.u_solver)
    assert np.array_equal(a.iterations, tr.iterations) and a.iterations.dtype == np.int64
    assert list(a.mode) == ["comm"] * 3 + ["radar"] * 4 and a.mode.dtype.kind == "U"
    assert list(rec.arrays(1).mode) == [""] * n  # the leader follows nobody
    a.x_true[:] = 0.0  # a copy: the record stays as it was
    assert np.array_equal(rec.vehicles[3].x_true[:n], tr.x_true[:n]) and np.any(tr.x_true != 0.0)
    with pytest.raises(KeyError, match=r"no vehicle 9 in this flight \(sysids \[1, 2, 3\]\)"):
        rec.arrays(9)


def _png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n" and data[12:16] == b"IHDR", path
    width, height = struct.unpack(">II", data[16:24])
    return int(width), int(height)


def _run(*args: str) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, str(EXAMPLE), *args], cwd=ROOT, capture_output=True, text=True, timeout=FLIGHT_TIMEOUT_S
    )


def test_the_example_flies_a_short_flight_and_writes_its_figure_and_arrays(tmp_path):
    out = tmp_path / "out"
    proc = _run(str(out), "--duration", "3", "--kill-at", "1", "--seed", "4")
    assert proc.returncode == 0, proc.stderr
    png, npz = out / "trajectories.png", out / "flight.npz"
    assert f"wrote {png} and {npz}" in proc.stdout
    width, height = _png_size(png)
    assert width > 1000 and height > 400
    with np.load(npz) as f:
        arrays = dict(f)
    n = 30  # 3 s at 10 Hz
    for sysid in (1, 2, 3):
        assert arrays[f"{sysid}_t_s"].shape == (n,) and arrays[f"{sysid}_t_s"][-1] == pytest.approx(2.9)
        assert arrays[f"{sysid}_x_true"].shape == arrays[f"{sysid}_x_est"].shape == (n, 4)
        assert arrays[f"{sysid}_u"].shape == (n, 2) and np.all(np.isfinite(arrays[f"{sysid}_x_true"]))
    assert set(arrays["1_mode"]) == {""}
    for sysid in (2, 3):  # on the link until it dies at 1 s (+ the 0.5 s link timeout), then on radar
        mode, t = arrays[f"{sysid}_mode"], arrays[f"{sysid}_t_s"]
        assert set(mode[(t > 0.05) & (t < 1.0)]) == {"comm"} and set(mode[t > 1.6]) == {"radar"}, mode
    assert "wingman  2: 30 ticks (comm " in proc.stdout and "radar " in proc.stdout


def test_the_example_defaults_to_a_temporary_folder(tmp_path):
    proc = _run("--duration", "1")
    assert proc.returncode == 0, proc.stderr
    line = proc.stdout.strip().splitlines()[-1]
    png = Path(line.split()[1])
    try:
        assert png.name == "trajectories.png" and png.parent.name.startswith("fly-from-python-") and png.exists()
    finally:
        for f in png.parent.iterdir():
            f.unlink()
        png.parent.rmdir()


@pytest.mark.parametrize(
    "args, problem",
    [
        (["--duration", "-5"], "duration_s: must be > 0"),
        (["--duration", "nan"], "duration_s: must be finite"),
        (["--duration", "10", "--kill-at", "20"], "--kill-at 20 is after the flight's end (10 s)"),
        (["--seed", "-1"], "seed: must be in"),
    ],
)
def test_bad_input_is_one_line_and_exit_2_and_writes_nothing(tmp_path, args, problem):
    out = tmp_path / "out"
    proc = _run(str(out), *args)
    assert proc.returncode == 2 and proc.stdout == ""
    assert proc.stderr.count("\n") == 1 and problem in proc.stderr and "Traceback" not in proc.stderr
    assert not out.exists()
