"""The leader's orders, held from tick to tick: which reference it flies (its scripted path, a guided target, a
loiter, a mission) and where it is in its mission.

:class:`LeaderGuidance` takes an :class:`~sitl_formation.guidance.orders.Order` (:meth:`~LeaderGuidance.order`)
and gives, each step, the desired positions over the horizon from the leader's estimate
(:meth:`~LeaderGuidance.reference`), or None on the scripted path (the brain flies that one itself). The
numbers are :mod:`sitl_formation.guidance`'s pure functions; this holds only what they need between steps.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from sitl_formation.guidance.orbit import guided_motion, guided_positions
from sitl_formation.guidance.orders import (
    LOITER_RADIUS_M,
    Order,
    Progress,
    loiter_centre,
    mission_advance,
    mission_positions,
    mission_speed_radius,
    mission_start,
)
from sitl_formation.names import FLIGHT_ORDER_KINDS, OrderKind
from sitl_formation.state import IPSI, IX, IY, FloatArray


@dataclass(frozen=True)
class LeaderLimits:
    """What the orders are flown with: the path's speed, the speed bounds, the lateral bound."""

    path_speed_mps: float
    v_bounds_mps: tuple[float, float]
    u2_max_mps2: float


class LeaderGuidance:
    """One leader's standing order (the scripted path until told otherwise) and its mission's progress."""

    def __init__(self, limits: LeaderLimits) -> None:
        self.limits = limits
        self._order: Order = Order("path")
        self._centre: FloatArray | None = None  # guided / loiter: the orbit's centre (a loiter's: at its first step)
        self._progress: Progress | None = None  # mission: where it is (from its first step)
        self._motion = (limits.path_speed_mps, 0.0)

    @property
    def mode(self) -> OrderKind:
        """The order flown: ``path``, ``guided``, ``loiter`` or ``mission``."""
        return self._order.command

    @property
    def current(self) -> Order:
        return self._order

    @property
    def mission_seq(self) -> int | None:
        """The mission item flown to (its length once done), or None when not on a mission."""
        return None if self._order.command != "mission" or self._progress is None else self._progress.seq

    def order(self, order: Order) -> None:
        """Take ``order`` (one of the leader's own flight: path, guided, loiter, mission): from the next step on it
        is the reference. ValueError for another (a formation is the brain's to broadcast, a slot a wingman's)."""
        if order.command not in FLIGHT_ORDER_KINDS:
            raise ValueError(f"a {order.command!r} order sets no reference of the leader's")
        lim = self.limits
        self._order = order
        self._progress = None
        self._centre = np.array([order.x_m, order.y_m], dtype=np.float64) if order.command == "guided" else None
        radius = mission_speed_radius(order.items) if order.command == "mission" else order.loiter_radius_m
        if order.command != "path":
            self._motion = guided_motion(lim.path_speed_mps, lim.v_bounds_mps, lim.u2_max_mps2, radius)

    def reference(
        self, t_s: float, x_hat: FloatArray, horizon: int, ts: float
    ) -> tuple[FloatArray | None, tuple[int, ...]]:
        """The desired positions (N+1, 2) from the estimate ``x_hat`` at sim time ``t_s`` (None: the scripted
        path), and the mission items completed at this step."""
        order = self._order
        if order.command == "path":
            return None, ()
        p, course = x_hat[IX : IY + 1], float(x_hat[IPSI])
        speed, rate = self._motion
        if order.command == "mission":
            items = order.items
            if self._progress is None:
                self._progress = mission_start(items, order.start, p)
            self._progress, reached = mission_advance(items, self._progress, p, t_s)
            return mission_positions(items, self._progress, p, course, speed, rate, horizon, ts, t_s), reached
        if self._centre is None:  # a loiter begins on the circle, turning right from where it flies
            self._centre = loiter_centre(p, course, order.loiter_radius_m)
        return guided_positions(self._centre, order.loiter_radius_m, p, course, speed, rate, horizon, ts), ()


def ordered_flight(limits: LeaderLimits, order: Order, x: FloatArray, t_s: float, steps: int, ts: float) -> FloatArray:
    """Where ``order`` (not ``path``) takes a leader in true state ``x`` at ``t_s`` over the next ``steps``
    (positions (steps + 1, 2)): the flight its reference plans, flown out (the record's judge of an ordered
    leader)."""
    g = LeaderGuidance(limits)
    g.order(order)
    out, _ = g.reference(t_s, np.asarray(x, dtype=np.float64), steps, ts)
    assert out is not None, "the scripted path is not an ordered flight"
    return out


__all__ = ["LOITER_RADIUS_M", "LeaderGuidance", "LeaderLimits", "ordered_flight"]
