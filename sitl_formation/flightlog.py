"""What a flight log holds beyond telemetry: the simulator's true-state frames.

The ground writes, for every vehicle and tick, one frame from the simulator
component (:data:`SIM_COMPID`) with the vehicle's sysid: a DEBUG_FLOAT_ARRAY
"truth" (:meth:`~sitl_formation.messages.codec.Encoder.truth`) whose float64
values are :data:`TRUTH_FIELDS`, in that order. With them and ``events.jsonl``
a flight's summary, Table I and figures can be rebuilt from the log alone.
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any

SIM_COMPID = 200
"""Component id of the simulator's frames (true states) in a tlog."""

MODE_CODES: dict[str | None, int] = {None: 0, "comm": 1, "radar": 2, "lost": 3}
"""How a vehicle follows its leader, as HEARTBEAT.custom_mode and in truth frames."""
MODES_BY_CODE = {v: k for k, v in MODE_CODES.items()}

TRUTH_FIELDS = (
    "k",  # tick
    "V", "psi", "x", "y",  # true state at t_k
    "V_next", "psi_next", "x_next", "y_next",  # true state at t_{k+1}
    "u1", "u2",  # command applied over [t_k, t_{k+1})
    "u1_solver", "u2_solver",  # the solver's first input before clipping
    "V_est", "psi_est", "x_est", "y_est",  # the brain's own estimate
    "solve_time_s", "iterations", "delivered", "mode",  # solver effort, v2v reports delivered, MODE_CODES
)


def truth_values(done: Mapping[str, Any]) -> list[float]:
    """The :data:`TRUTH_FIELDS` of one vehicle's tick-done message."""
    return [
        float(done["k"]), *map(float, done["x"]), *map(float, done["x_next"]), *map(float, done["u"]),
        *map(float, done["u_solver"]), *map(float, done["x_est"]), float(done["solve_time_s"]),
        float(done["iterations"]), float(done["delivered"]), float(MODE_CODES.get(done["mode"], 0)),
    ]
