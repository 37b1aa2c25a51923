"""What a flight leaves: the record of every vehicle's ticks, and the reference it is judged against.

Plain data and numpy, no numba: ``simulate`` and the ground (from the vehicles' tick-done messages) both
build a :class:`FlightRecord`, and the metrics, the report and the log reader read one, so a process that
only records and reports a flight never loads the controller's kernels.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from .guidance import path_pose_many, slot_positions
from .messages.types import ModeChange
from .model import FloatArray
from .scenario import Scenario


@dataclass
class VehicleTrace:
    """What one vehicle did, tick by tick (n ticks, n + 1 true states)."""

    sysid: int
    role: str
    slot_m: tuple[float, float] | None
    follows: int | None
    x_true: FloatArray  # (n+1, 4)
    x_est: FloatArray  # (n, 4)
    u: FloatArray  # (n, 2) applied
    u_solver: FloatArray  # (n, 2) the solver's first input, before clipping
    solve_time_s: FloatArray  # (n,)
    iterations: np.ndarray  # (n,) int
    mode: list[str | None]  # (n,) toward its leader
    delivered: np.ndarray  # (n,) int: v2v reports the radio delivered to the brain at each tick
    mode_changes: list[ModeChange] = field(default_factory=list)


@dataclass
class LinkEvent:
    time_ms: int
    action: str
    from_sysid: int | None
    to_sysid: int | None
    loss: float
    latency_s: float


@dataclass
class FlightRecord:
    """A whole flight: the scenario, the time base, every vehicle's trace, the v2v plane's counts."""

    scenario: Scenario
    solver: str
    t_s: FloatArray  # (n,)
    vehicles: dict[int, VehicleTrace]
    v2v: dict[str, int]
    link_events: list[LinkEvent]
    wall_time_s: float = 0.0


def leader_reference(scenario: Scenario, t_s: FloatArray) -> FloatArray:
    """The leader's reference positions (n, 2) at times ``t_s`` (for the metrics: without numba)."""
    lp = scenario.leader_path
    pos, _ = path_pose_many(t_s, lp.speed_mps, float(np.deg2rad(lp.heading_deg)), lp.start_m, lp.segments_rad())
    return pos


def desired_positions(record: FlightRecord, sysid: int) -> FloatArray:
    """Where ``sysid`` should have been (n, 2), judged on true states.

    The leader: its reference path. A wingman: its slot around the true leader.
    """
    tr = record.vehicles[sysid]
    n = record.t_s.size
    if tr.role == "leader":
        return leader_reference(record.scenario, record.t_s)
    assert tr.follows is not None and tr.slot_m is not None
    return slot_positions(record.vehicles[tr.follows].x_true[:n], tr.slot_m)
