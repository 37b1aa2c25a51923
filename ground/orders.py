"""The ground's desk of leader orders: what ground stations ordered (through the GCS bridge), waiting for a tick.

An order is taken from any thread (:meth:`OrderDesk.offer`, the bridge's), checked against the scenario
(:func:`~sitl_formation.guidance.orders.order_problem`: a refusal is a reason in words, for the ground station's
COMMAND_ACK), and at most :data:`MAX_WAITING` wait. Each tick (:meth:`OrderDesk.take`, the flight's thread)
numbers the waiting ones from 1 and dates them at the tick's time, as a scenario's ``[[commands]]`` are, so
that the flight's record holds them as commands (:attr:`OrderDesk.commands`) and ``report`` flies them again;
the tick carries every order of the last :data:`REPEAT_TICKS` ticks (a real-time vehicle may miss a tick) and
the leader takes each id once. It imports the scenario, the orders and the sim messages; never a transport.
"""

from __future__ import annotations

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


class OrderDesk:
    """Orders to the leaders of ``scenario``, from ground stations to the ticks."""

    def __init__(self, scenario: Scenario) -> None:
        self.scenario = scenario
        self._lock = threading.Lock()
        self._waiting: deque[tuple[int, Order]] = deque()
        self._recent: deque[tuple[int, TickOrder]] = deque()  # (tick issued, order), the latest last
        self._next_id = 1
        self.commands: list[LeaderCommand] = []
        """The orders relayed, as the scenario's commands they are (dated at their tick)."""
        self.refused = 0

    def problem(self, sysid: int, order: Order) -> str | None:
        """Why ``order`` to vehicle ``sysid`` cannot be taken (in words), or None."""
        if sysid != self.scenario.leader.sysid:
            return f"vehicle {sysid} is a wingman: only the leader (vehicle {self.scenario.leader.sysid}) takes orders"
        c = self.scenario.control
        found = order_problem(order, c.v_bounds_mps[0], c.u_max_mps2[1], POS_MAX_M)
        return None if found is None else f"{found[0]} {found[1]}"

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
        return None

    def take(self, k: int) -> tuple[list[TickOrder], tuple[TickOrder, ...]]:
        """Tick ``k``: the orders new in it (numbered, dated, kept in :attr:`commands`), and every order the tick
        carries (the new ones and those of the :data:`REPEAT_TICKS` ticks before; at most
        :data:`~sitl_formation.messages.sim.MAX_ORDERS_PER_TICK`, the newest)."""
        new: list[TickOrder] = []
        with self._lock:
            while self._waiting and len(new) < MAX_ORDERS_PER_TICK:
                sysid, order = self._waiting.popleft()
                new.append(TickOrder(self._next_id, sysid, order))
                self._next_id += 1
        at_s = k * self.scenario.ts_s
        for o in new:
            self.commands.append(LeaderCommand(at_s, o.order))
            self._recent.append((k, o))
        while self._recent and self._recent[0][0] < k - REPEAT_TICKS:
            self._recent.popleft()
        carried = tuple(o for _, o in self._recent)[-MAX_ORDERS_PER_TICK:]
        return new, carried
