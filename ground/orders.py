"""The ground's desk of leader orders: what ground stations ordered (through the GCS bridge), waiting for a tick.

An order is taken from any thread (:meth:`OrderDesk.offer`, the bridge's), checked against the scenario
(:func:`~sitl_formation.guidance.orders.order_problem`: a refusal is a reason in words, for the ground station's
COMMAND_ACK), and at most :data:`MAX_WAITING` wait. Each tick (:meth:`OrderDesk.take`, the flight's thread)
numbers the waiting ones (:func:`order_id`) and dates them at the tick's time, as a scenario's ``[[commands]]`` are, so
that the flight's record holds them as commands (:attr:`OrderDesk.commands`) and ``report`` flies them again;
the tick carries every order of the last :data:`REPEAT_TICKS` ticks (a real-time vehicle may miss a tick) and
the leader takes each id once. It imports the scenario, the orders and the sim messages; never a transport.
"""

from __future__ import annotations

import math
import threading
from collections import deque

from sitl_formation.config.scenario import LeaderCommand, Scenario
from sitl_formation.guidance.orders import Order, order_problem
from sitl_formation.limits import POS_MAX_M
from sitl_formation.messages.sim import MAX_ORDERS_PER_TICK, TickOrder

MAX_WAITING = 16
"""Orders waiting for a tick at most; one more is refused (a ground station that floods)."""
REPEAT_TICKS = 10
"""A tick carries the orders of this many ticks before it too (1 s at 10 Hz)."""


def order_id(k: int, n: int) -> int:
    """The id of the ``n``-th order new in tick ``k``: increasing through the flight, and through a ground that
    attaches to it after a crash (its ticks come after its predecessor's), so that the leader, which takes each
    id once and the newest last, never mistakes a new order for one it took."""
    return (k + 1) * 64 + n


class OrderDesk:
    """Orders to the leaders of ``scenario``, from ground stations to the ticks."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._lock = threading.Lock()
        self._waiting: deque[tuple[int, Order]] = deque()
        self._recent: deque[tuple[int, TickOrder]] = deque()  # (tick issued, order), the latest last
        self.commands: list[LeaderCommand] = []
        """The orders relayed, as the scenario's commands they are (dated at their tick)."""
        self.refused = 0
        self.slots: dict[int, tuple[float, float]] = {
            v.sysid: v.slot_m for v in scenario.vehicles if v.slot_m is not None
        }
        """Each wingman's slot as ordered so far (the scenario's, then the slot orders taken)."""

    def problem(self, sysid: int, order: Order) -> str | None:
        """Why ``order`` to vehicle ``sysid`` cannot be taken (in words), or None."""
        leader = self.scenario.leader.sysid
        if order.command == "slot":
            if sysid not in self.slots:
                return f"vehicle {sysid} is the leader: it has no slot" if sysid == leader else f"no wingman {sysid}"
            return self.slot_problem(sysid, order.slot_m)
        if sysid != leader:
            return f"vehicle {sysid} is a wingman: only the leader (vehicle {leader}) takes orders"
        c = self.scenario.control
        found = order_problem(order, c.v_bounds_mps[0], c.u_max_mps2[1], POS_MAX_M)
        if found is not None:
            return f"{found[0]} {found[1]}"
        if order.command == "formation":
            return self.formation_problem(order.slots)
        return None

    def formation_problem(self, slots: tuple[tuple[int, float, float], ...]) -> str | None:
        """Why a formation of ``slots`` cannot be flown: not one slot for each wingman, or a slot that
        :meth:`slot_problem` refuses against the leader and the formation's other slots."""
        if sorted(s for s, _, _ in slots) != sorted(self.slots):
            return f"a formation gives each wingman ({', '.join(map(str, sorted(self.slots)))}) one slot"
        table = {s: (f, r) for s, f, r in slots}
        for sysid, place in table.items():
            why = self.slot_problem(sysid, place, table)
            if why is not None:
                return f"wingman {sysid}'s {why}"
        return None

    def slot_problem(
        self, sysid: int, slot_m: tuple[float, float], table: dict[int, tuple[float, float]] | None = None
    ) -> str | None:
        """Why wingman ``sysid`` cannot fly ``slot_m``: out of the radar's range (its fallback could not see the
        leader there), or nearer than 2 ``sep_min_m`` to the leader or another wingman's slot (of ``table``: the
        slots as ordered so far, by default)."""
        fwd, right = slot_m
        if not (math.isfinite(fwd) and math.isfinite(right)):
            return f"slot ({fwd:g}, {right:g}) is not a place"
        reach = self.scenario.noise.radar_range_m
        if math.hypot(fwd, right) >= reach:
            return f"slot ({fwd:g}, {right:g}): {math.hypot(fwd, right):.0f} m out, beyond the radar's {reach:g} m"
        near = 2.0 * self.scenario.control.sep_min_m
        slots = self.slots if table is None else table
        others = [(self.scenario.leader.sysid, (0.0, 0.0)), *((s, p) for s, p in slots.items() if s != sysid)]
        for other, place in others:
            d = math.dist(slot_m, place)
            if d < near:
                who = "the leader" if other == self.scenario.leader.sysid else f"wingman {other}'s slot"
                return f"slot ({fwd:g}, {right:g}): {d:.0f} m from {who}, under 2 sep_min_m = {near:g} m"
        return None

    def offer(self, sysid: int, order: Order) -> str | None:
        """Take ``order`` for vehicle ``sysid``: None, or why it is refused (counted in :attr:`refused`)."""
        why = self.problem(sysid, order)
        with self._lock:
            if why is None and len(self._waiting) >= MAX_WAITING:
                why = f"{MAX_WAITING} orders wait for the next tick already"
            if why is not None:
                self.refused += 1
                return why
            self._waiting.append((sysid, order))
            if order.command == "slot":
                self.slots[sysid] = order.slot_m
            elif order.command == "formation":
                self.slots.update({s: (f, r) for s, f, r in order.slots})
        return None

    def take(self, k: int) -> tuple[list[TickOrder], tuple[TickOrder, ...]]:
        """Tick ``k``: the orders new in it (numbered, dated, kept in :attr:`commands`), and every order the tick
        carries (the new ones and those of the :data:`REPEAT_TICKS` ticks before; at most
        :data:`~sitl_formation.messages.sim.MAX_ORDERS_PER_TICK`, the newest)."""
        new: list[TickOrder] = []
        with self._lock:
            while self._waiting and len(new) < MAX_ORDERS_PER_TICK:
                sysid, order = self._waiting.popleft()
                new.append(TickOrder(order_id(k, len(new)), sysid, order))
        at_s = k * self.scenario.ts_s
        for o in new:
            self.commands.append(LeaderCommand(at_s, o.order, o.sysid if o.order.command == "slot" else None))
            self._recent.append((k, o))
        while self._recent and self._recent[0][0] < k - REPEAT_TICKS:
            self._recent.popleft()
        carried = tuple(o for _, o in self._recent)[-MAX_ORDERS_PER_TICK:]
        return new, carried
