"""What a flight leaves: the record of every vehicle's ticks, and the reference it is judged against.

Plain data and numpy, no numba: ``simulate`` and the ground (from the vehicles' tick-done messages) both
build a :class:`FlightRecord`, and the metrics, the report and the log reader read one, so a process that
only records and reports a flight never loads the controller's kernels.

It imports the scenario's schema, the guidance and the message types: no transport, no plotting.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from sitl_formation.brain.leader import LeaderLimits, ordered_flight
from sitl_formation.config.scenario import Scenario
from sitl_formation.guidance.path import path_pose_many, slot_positions, slots_positions
from sitl_formation.messages.types import ModeChange
from sitl_formation.names import FLIGHT_ORDER_KINDS, Mode
from sitl_formation.state import IX, IY, FloatArray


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
    mode: list[Mode | None]  # (n,) toward its leader
    delivered: np.ndarray  # (n,) int: v2v reports the radio delivered to the brain at each tick
    mode_changes: list[ModeChange] = field(default_factory=list)
    slots: FloatArray | None = None  # (n, 2) a wingman's slot at each tick (None: slot_m throughout)


@dataclass
class LinkEvent:
    time_ms: int
    action: str
    from_sysid: int | None
    to_sysid: int | None
    loss: float
    latency_s: float


@dataclass(frozen=True)
class VehicleArrays:
    """One vehicle's flight as numpy arrays, one row per tick k = 0 .. n-1 (:meth:`FlightRecord.arrays`).

    States are ``[V, psi, x, y]`` (:mod:`sitl_formation.plant.model`: speed m/s,
    heading rad clockwise from north, x north m, y east m from the scenario's
    home); inputs ``[u1, u2]`` m/s^2 (forward, lateral positive to the right).

    ========================  ========  =======================================================
    field                     shape     what
    ========================  ========  =======================================================
    ``t_s``                   (n,)      sim time of tick k, ``k * ts_s``, s
    ``x_true``                (n, 4)    true state at ``t_s`` (the plant's, what the radars see)
    ``x_true_next``           (n, 4)    true state one sample later (row n-1: the flight's end)
    ``x_est``                 (n, 4)    the vehicle's own EKF estimate at ``t_s``
    ``u``                     (n, 2)    command applied over ``[t_k, t_k + ts_s)``, after clipping
    ``u_solver``              (n, 2)    the NMPTC solver's first input, before clipping
    ``mode``                  (n,)      str: ``"comm"``, ``"radar"`` or ``"lost"`` toward its
                                        leader; ``""`` for the leader
    ``solve_time_s``          (n,)      solver wall time, s
    ``iterations``            (n,)      int: solver iterations
    ``delivered``             (n,)      int: v2v reports the radio delivered at tick k
    ========================  ========  =======================================================

    ``sysid``, ``role`` (``"leader"`` / ``"wingman"``), ``follows`` and
    ``slot_m`` (forward, right, m in the leader's frame) come from the scenario.
    The arrays are copies: changing them leaves the record as it was.
    """

    sysid: int
    role: str
    follows: int | None
    slot_m: tuple[float, float] | None
    t_s: FloatArray
    x_true: FloatArray
    x_true_next: FloatArray
    x_est: FloatArray
    u: FloatArray
    u_solver: FloatArray
    mode: np.ndarray
    solve_time_s: FloatArray
    iterations: np.ndarray
    delivered: np.ndarray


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
    # ticks a vehicle did not report, [k0, k1) per vehicle: NaN in its float arrays (the ground's record of a
    # vehicle that stopped or froze, or of a leader after its loss); simulate's records have none
    gaps: dict[int, list[tuple[int, int]]] = field(default_factory=dict)

    @property
    def sysids(self) -> list[int]:
        """The vehicles' sysids, in increasing order (the leader is usually 1)."""
        return sorted(self.vehicles)

    def arrays(self, sysid: int) -> VehicleArrays:
        """Vehicle ``sysid``'s ticks as numpy arrays (see :class:`VehicleArrays` for shapes, units, frames).

        KeyError naming the sysids flown if ``sysid`` is not one of them.
        """
        tr = self.vehicles.get(sysid)
        if tr is None:
            raise KeyError(f"no vehicle {sysid!r} in this flight (sysids {self.sysids})")
        n = self.t_s.size
        return VehicleArrays(
            sysid=tr.sysid,
            role=tr.role,
            follows=tr.follows,
            slot_m=tr.slot_m,
            t_s=np.array(self.t_s, dtype=np.float64),
            x_true=np.array(tr.x_true[:n], dtype=np.float64),
            x_true_next=np.array(tr.x_true[1 : n + 1], dtype=np.float64),
            x_est=np.array(tr.x_est[:n], dtype=np.float64),
            u=np.array(tr.u[:n], dtype=np.float64),
            u_solver=np.array(tr.u_solver[:n], dtype=np.float64),
            mode=np.array(["" if m is None else m for m in tr.mode[:n]], dtype=str),
            solve_time_s=np.array(tr.solve_time_s[:n], dtype=np.float64),
            iterations=np.array(tr.iterations[:n], dtype=np.int64),
            delivered=np.array(tr.delivered[:n], dtype=np.int64),
        )


def leader_reference(scenario: Scenario, t_s: FloatArray) -> FloatArray:
    """The leader's reference positions (n, 2) at times ``t_s`` (for the metrics: without numba)."""
    lp = scenario.leader_path
    pos, _ = path_pose_many(t_s, lp.speed_mps, float(np.deg2rad(lp.heading_deg)), lp.start_m, lp.segments_rad())
    return pos


ORDER_LAG_STEPS = 100
"""How far (ticks) a leader may fall behind the flight its order asks for and still be judged on that flight's
path (:func:`leader_desired`)."""


def leader_desired(record: FlightRecord) -> FloatArray:
    """Where the leader should have been (n, 2): its reference path, except from each other order of the
    scenario's commands (a ground station's among them) to the next command. There it is judged on the path that
    order asks for, not on when: the flight the order plans from the leader's true state at the command's tick
    (:func:`~sitl_formation.brain.leader.ordered_flight`: a guided target and its orbit, a loiter, a mission) is
    a path, and the desired position at each tick is its point nearest the leader, searched forward from the
    last one (at most :data:`ORDER_LAG_STEPS` ahead of it). A guided or mission leader has no timetable: a
    leader that turns late onto a transit keeps a constant lag behind the flight planned at the order, and an
    orbit flown a little slower drifts in phase, and neither is a tracking error."""
    sc = record.scenario
    t, ts = record.t_s, sc.ts_s
    out = leader_reference(sc, t)
    lead = record.vehicles[sc.leader.sysid]
    limits = LeaderLimits(sc.leader_path.speed_mps, sc.control.v_bounds_mps, sc.control.u_max_mps2[1])
    flight = [c for c in sc.commands if c.command in FLIGHT_ORDER_KINDS]  # a formation or a slot: not the leader's path
    for j, c in enumerate(flight):
        if c.command == "path":
            continue
        i0 = int(np.searchsorted(t, c.tick(ts) * ts - 1e-9))
        i1 = t.size if j + 1 == len(flight) else int(np.searchsorted(t, flight[j + 1].tick(ts) * ts - 1e-9))
        if i0 >= i1:
            continue
        path = ordered_flight(limits, c.order, lead.x_true[i0], float(t[i0]), i1 - i0 - 1 + ORDER_LAG_STEPS, ts)
        out[i0:i1] = nearest_along(path, lead.x_true[i0:i1, IX : IY + 1], ORDER_LAG_STEPS)
    return out


def nearest_along(path: FloatArray, positions: FloatArray, window: int) -> FloatArray:
    """For each of ``positions`` (m, 2) in turn, the point of ``path`` (p, 2) nearest it among the ``window``
    points from the last one chosen on (the first: from the path's start): a path followed forward, never back."""
    out = np.empty_like(positions)
    j = 0
    for i, p in enumerate(positions):
        seg = path[j : j + window + 1]
        j += int(np.argmin(np.sum((seg - p) ** 2, axis=1)))
        out[i] = path[j]
    return out


def desired_positions(record: FlightRecord, sysid: int) -> FloatArray:
    """Where ``sysid`` should have been (n, 2), judged on true states.

    The leader: its reference path, or the flight its orders ask for (:func:`leader_desired`). A wingman: its
    slot around the true leader (whichever vehicle it follows: the slots are in the leader's frame), the slot
    it flew at each tick (a ground station may move it).
    """
    tr = record.vehicles[sysid]
    n = record.t_s.size
    if tr.role == "leader":
        return leader_desired(record)
    assert tr.slot_m is not None
    lead = record.vehicles[record.scenario.leader.sysid].x_true[:n]
    if tr.slots is None:
        return slot_positions(lead, tr.slot_m)
    return slots_positions(lead, tr.slots[:n])


def scenario_link_events(sc: Scenario, record: FlightRecord) -> list[int]:
    """Indices of ``record.link_events`` that the scenario's faults account for (the rest were runtime)."""
    tick_ms = int(round(sc.ts_s * 1000.0))
    left = list(sc.faults)
    used = []
    for i, e in enumerate(record.link_events):
        for f in left:
            at = int(round(f.at_s * 1000))
            applied = -(-at // tick_ms) * tick_ms  # the first tick at or after at_s: when simulate applies it
            if (f.action, f.from_sysid, f.to_sysid, f.loss, f.latency_s) == (
                e.action,
                e.from_sysid,
                e.to_sysid,
                e.loss,
                e.latency_s,
            ) and e.time_ms in (at, applied):
                left.remove(f)
                used.append(i)
                break
    return used
