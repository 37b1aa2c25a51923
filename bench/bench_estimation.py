"""Benchmark of the estimators: the own EKF step and the batched radar tracker bank.

    python bench/bench_estimation.py [--quick]

``ekf_step``: one own-state EKF predict + update on the pure functions
(``ekf_predict`` with the default RK4 mean of :class:`OwnStateEKF`, then
``ekf_update`` with ``H = I`` and the heading row wrapped), on a recorded seeded
run of the plant (RK4 with process noise) and the own sensors.

``own_ekf_class_step``: the same samples through :meth:`OwnStateEKF.step`, the path a
vehicle's tick takes (predict and update fused in one kernel call,
:func:`sitl_formation.estimation._ekf_kernels.own_step`).

``plant_step``: one :func:`model.plant_step` (4 RK4 substeps with process noise), the
host's half of a vehicle tick.

``tracker_bank_step``: one ``step`` of a radar tracker bank with ``targets`` live tracks,
every target measured (the worst case: predict all, update all); M = 2, 9 and 49
are the trackers of one vehicle in a formation of 3, 10 and 50. ``model`` says which
bank: ``constant`` (the paper's :class:`TrackerBank`), ``turn``
(:class:`TurnTrackerBank`), ``imm`` (:class:`IMMTrackerBank`, the default), each on
the same returns in the same run. The targets fly straight at 20-30 m/s; their radar
returns are drawn before timing.

Only the estimator call is timed (``time.perf_counter_ns``), one call per sample;
a warm-up pass runs first. Output: one JSON object per line with ``median_us``,
``p95_us``, ``samples`` and ``cores`` (``os.cpu_count()``).
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from typing import Any

import numpy as np

try:
    import sitl_formation  # noqa: F401
except ImportError:  # run from a checkout without installation
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from sitl_formation.brain.warmup import warmup
from sitl_formation.estimation.ekf import OwnStateEKF, TrackerBank, ekf_predict, ekf_update, init_own, process_noise_cov
from sitl_formation.estimation.imm import IMMTrackerBank
from sitl_formation.estimation.turn import JX, JY, TurnTrackerBank
from sitl_formation.plant.model import IPSI, IX, IY, plant_step, rk4_step
from sitl_formation.plant.sensors import OwnSensorNoise, own_measurement, own_measurement_cov

TS = 0.1
W_STD = np.array([0.2, 0.01, 0.5, 0.5])
RADAR_STD_M = 10.0
TARGET_COUNTS = (2, 9, 49)


def _line(bench: str, ns: list[int], **extra: Any) -> dict[str, Any]:
    us = np.asarray(ns, dtype=np.float64) / 1e3
    return {
        "bench": bench,
        **extra,
        "median_us": round(float(np.percentile(us, 50)), 2),
        "p95_us": round(float(np.percentile(us, 95)), 2),
        "samples": int(us.size),
        "cores": os.cpu_count(),
    }


def _own_samples(n: int, seed: int) -> tuple[list[np.ndarray], list[np.ndarray]]:
    rng = np.random.default_rng(seed)
    noise = OwnSensorNoise()
    x = np.array([25.0, 0.3, 0.0, 0.0])
    zs, us = [], []
    for k in range(n + 2):
        u = np.array([0.3 * np.sin(0.05 * k), 1.3 * np.sin(0.01 * k)])
        x = plant_step(x, u, TS, W_STD, rng)
        zs.append(own_measurement(x, noise, rng))
        us.append(u)
    return zs, us


def bench_ekf_step(n: int, seed: int = 0) -> dict[str, Any]:
    q, r, h = process_noise_cov(W_STD, TS), own_measurement_cov(OwnSensorNoise()), np.eye(4)
    zs, us = _own_samples(n, seed)
    xe, pe = init_own(zs[0], zs[1], TS, 10.0, us[1])
    for k in range(2, min(n + 2, 50)):  # warm-up
        xw, pw = ekf_predict(xe, pe, us[k], TS, q, rk4_step)
        ekf_update(xw, pw, zs[k], h, r, (IPSI,))
    ns = []
    for k in range(2, n + 2):
        t0 = time.perf_counter_ns()
        xe, pe = ekf_predict(xe, pe, us[k], TS, q, rk4_step)
        xe, pe, _ = ekf_update(xe, pe, zs[k], h, r, (IPSI,))
        ns.append(time.perf_counter_ns() - t0)
    return _line("ekf_step", ns)


def bench_own_ekf_class_step(n: int, seed: int = 0) -> dict[str, Any]:
    q, r = process_noise_cov(W_STD, TS), own_measurement_cov(OwnSensorNoise())
    zs, us = _own_samples(n, seed)
    warm = OwnStateEKF(TS, q, r, 10.0)
    for k in range(min(n + 2, 50)):  # warm-up
        warm.step(zs[k], us[k])
    ekf = OwnStateEKF(TS, q, r, 10.0)
    ekf.step(zs[0], us[0])
    ekf.step(zs[1], us[1])
    ns = []
    for k in range(2, n + 2):
        t0 = time.perf_counter_ns()
        ekf.step(zs[k], us[k])
        ns.append(time.perf_counter_ns() - t0)
    return _line("own_ekf_class_step", ns)


def bench_plant_step(n: int, seed: int = 0) -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    x = np.array([25.0, 0.3, 0.0, 0.0])
    us = [np.array([0.3 * np.sin(0.05 * k), 1.3 * np.sin(0.01 * k)]) for k in range(n)]
    for u in us[:50]:  # warm-up
        plant_step(x, u, TS, W_STD, rng)
    ns = []
    for u in us:
        t0 = time.perf_counter_ns()
        x = plant_step(x, u, TS, W_STD, rng)
        ns.append(time.perf_counter_ns() - t0)
    return _line("plant_step", ns)


BANKS: dict[str, type[TrackerBank]] = {"constant": TrackerBank, "turn": TurnTrackerBank, "imm": IMMTrackerBank}


def bench_tracker_bank(m: int, n: int, seed: int = 0, model: str = "constant") -> dict[str, Any]:
    rng = np.random.default_rng(seed)
    ids = np.arange(2, 2 + m, dtype=np.int64)
    v = rng.uniform(20.0, 30.0, m)
    psi = rng.uniform(-np.pi, np.pi, m)
    p0 = rng.uniform(-1000.0, 1000.0, (m, 2))
    vel = np.column_stack([v * np.cos(psi), v * np.sin(psi)])
    steps = n + 20
    truth = p0[None] + TS * np.arange(steps)[:, None, None] * vel[None]
    zs = truth + rng.normal(0.0, RADAR_STD_M, truth.shape)
    bank = BANKS[model](TS, r_std=RADAR_STD_M)
    for k in range(20):  # start the tracks, warm up
        bank.step(k * TS, ids, zs[k])
    assert bank.ids.shape == (m,)
    ns = []
    for k in range(20, steps):
        t0 = time.perf_counter_ns()
        bank.step(k * TS, ids, zs[k])
        ns.append(time.perf_counter_ns() - t0)
    pos = bank.states()[1][:, [IX, IY] if model == "constant" else [JX, JY]]
    assert np.all(np.abs(pos - truth[-1]) < 100.0)
    return _line("tracker_bank_step", ns, targets=m, model=model)


def run(quick: bool = False) -> list[dict[str, Any]]:
    """All estimation benchmarks as JSON-ready dicts (``quick``: fewer samples)."""
    n = 300 if quick else 3000
    warmup()  # loads the kernels, as a vehicle process does at start-up
    out = [bench_ekf_step(n), bench_own_ekf_class_step(n), bench_plant_step(n)]
    out += [bench_tracker_bank(m, n, model=model) for m in TARGET_COUNTS for model in BANKS]
    return out


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="fewer samples")
    args = p.parse_args(argv)
    for line in run(args.quick):
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
