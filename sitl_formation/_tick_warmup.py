"""Load (or compile) the numba kernels of a vehicle's tick outside the solver: EKFs, plant, guidance.

Called by :func:`sitl_formation.control.warmup` at process start-up. Each kernel is
reached through the public function a tick calls, on tiny inputs of the same types
(C-contiguous float64 / int64 arrays, Python floats), so that the specialization
the flight needs is the one loaded here; with numba's disk cache warm that is a
load, not a compile.

It imports the numerics it warms up (estimation, guidance, model), nothing above them.
"""

from __future__ import annotations

import numpy as np

from sitl_formation.estimation import OwnStateEKF, TrackerBank, predict_constant
from sitl_formation.guidance import path_pose, predict_from_plan, predict_from_plans
from sitl_formation.model import plant_step


def warmup_tick() -> None:
    """One call of every kernel of a vehicle's tick apart from the solver's."""
    ts = 0.1
    rng = np.random.default_rng(0)
    x = np.array([20.0, 0.1, 0.0, 0.0])
    u = np.array([0.5, 1.0])
    x = plant_step(x, u, ts, np.full(4, 0.1), rng)
    ekf = OwnStateEKF(ts, 1e-3 * np.eye(4), np.eye(4), 10.0)
    for _ in range(3):  # store z(0), initialize, then predict + update
        ekf.step(x, u)
    bank = TrackerBank(ts)
    ids = np.array([2], dtype=np.int64)
    for k in range(3):  # a sighting, a track, then predict + update
        bank.step(k * ts, ids, np.array([[100.0 + 2.0 * k, 50.0]]))
    predict_constant(ekf.x, 3, ts)
    predict_from_plan(x, np.zeros((3, 2)), 1, 3, ts)
    predict_from_plans([x, x], [np.zeros((3, 2)), np.zeros((2, 2))], [0, 1], 3, ts)
    path_pose(np.array([0.0, 1.0]), 20.0, 0.0, (0.0, 0.0), ((0.5, 0.0), (1.0, 0.1)))
