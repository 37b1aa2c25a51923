"""The defaults of the NMPTC problem (eq. (3)-(6)) and its solvers, defined once.

The scenario's ``ControlConfig`` (what a TOML file may set) and ``control.problem.NMPTCProblem`` (what the
solver reads) both take their defaults from here, so that a brain built from a scenario that sets nothing
solves the same problem as ``NMPTCProblem()``. Units are in the names where the scenario's fields carry
them. This module imports only :mod:`sitl_formation.names`: the scenario reads it without loading the
solver (and numba).
"""

from __future__ import annotations

from typing import Final

from sitl_formation.names import Solver

SOLVER: Final[Solver] = "newton"
HORIZON: Final = 50
"""Prediction horizon N, samples."""
TS_S: Final = 0.1
"""Sample time Ts, s (the scenario's ``ts_s``)."""
Q: Final = (1.0, 1.0)
"""Output (position) tracking weights."""
R: Final = (0.1, 0.1)
"""Input weights (> 0)."""
P: Final = (10.0, 10.0)
"""Terminal output weights."""
U_MAX_MPS2: Final = (5.0, 10.0)
"""Input bounds |u1|, |u2|, m/s^2."""
V_BOUNDS_MPS: Final = (15.0, 40.0)
"""Speed bounds, m/s."""
V_PENALTY: Final = 100.0
"""Weight of the penalty on speeds outside the bounds."""
TOL: Final = 1e-6
"""Newton: stop on the projected gradient's inf-norm."""
MAX_ITER: Final = 100
"""Newton: iteration cap."""
COSTATE_EPSILON: Final = 1e-10
"""Costate: stop on the relative cost decrease."""
COSTATE_MAX_ITER: Final = 20000
"""Costate: cap on the gradient iterations."""
SEP_MIN_M: Final = 15.0
"""Separation: the documented minimum distance d_min, m."""
SEP_WEIGHT: Final = 100.0
"""Separation: the penalty's weight (0 = off)."""
SEP_MARGIN: Final = 1.5
"""Separation: the penalty starts at ``SEP_MARGIN * SEP_MIN_M``."""
