"""Load (or compile) the numba kernels of a vehicle's tick: EKFs, plant, guidance, and the solvers'.

Called at process start-up (the vehicle process, ``simulate``, the precompile). Each kernel is
reached through the public function a tick calls, on tiny inputs of the same types
(C-contiguous float64 / int64 arrays, Python floats), so that the specialization
the flight needs is the one loaded here; with numba's disk cache warm that is a
load, not a compile.

It imports the numerics it warms up (estimation, guidance, plant, control), nothing above them.
"""

from __future__ import annotations

import numpy as np

from sitl_formation.control.solver import warmup as warmup_solvers
from sitl_formation.estimation.ekf import OwnStateEKF, TrackerBank, predict_constant
from sitl_formation.estimation.imm import IMMTrackerBank
from sitl_formation.estimation.turn import TurnTrackerBank, predict_turn
from sitl_formation.guidance.path import path_pose, predict_from_plan, predict_from_plans
from sitl_formation.names import SOLVERS
from sitl_formation.plant.model import plant_step


def warmup(separation: bool = True, solvers: tuple[str, ...] = SOLVERS, helpers: bool = True) -> None:
    """Every kernel a tick of ``solvers`` calls (:func:`warmup_tick`, then
    :func:`sitl_formation.control.solver.warmup` with the same arguments)."""
    warmup_tick()
    warmup_solvers(separation=separation, solvers=solvers, helpers=helpers)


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
    ids = np.array([2], dtype=np.int64)
    for bank in (TrackerBank(ts), TurnTrackerBank(ts), IMMTrackerBank(ts)):
        for k in range(3):  # a sighting, a track, then predict + update
            bank.step(k * ts, ids, np.array([[100.0 + 2.0 * k, 50.0]]))
    predict_turn(np.array([20.0, 0.1, 0.01, 0.0, 0.0]), 3, ts)
    predict_constant(ekf.x, 3, ts)
    predict_from_plan(x, np.zeros((3, 2)), 1, 3, ts)
    predict_from_plans([x, x], [np.zeros((3, 2)), np.zeros((2, 2))], [0, 1], 3, ts)
    path_pose(np.array([0.0, 1.0]), 20.0, 0.0, (0.0, 0.0), ((0.5, 0.0), (1.0, 0.1)))
