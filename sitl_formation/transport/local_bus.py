"""The in-process :class:`~sitl_formation.transport.bus.Bus`: a thread-safe twin of the real ones.

::

    net = LocalNetwork()
    a = net.bus(sysid=1)
    b = net.bus(sysid=2)
    b.subscribe("v2v", inbox.append)
    a.publish("v2v", frame)          # b's handler has run when this returns

Delivery is **synchronous**: ``publish`` calls every matching handler of every
other open bus on the network, in the publisher's thread, before it returns (in
subscription order; a handler that publishes delivers depth-first). So a unit
test needs no waiting at all, and a sender's messages arrive in send order,
across planes too. Like the real buses it drops a bus's own messages (same
sysid: a vehicle's v2v-only bus and its main bus do not hear each other),
counts per plane, and catches and counts handler exceptions (all three buses
share that part, :class:`~sitl_formation.transport.bus.BaseBus`). It imports no
other transport: the real ones do not import it either.
"""

from __future__ import annotations

import threading

from sitl_formation.transport.bus import INLET_BYTES as INLET_BYTES
from sitl_formation.transport.bus import BaseBus as BaseBus
from sitl_formation.transport.bus import Handler
from sitl_formation.transport.bus import QueueInlet as QueueInlet
from sitl_formation.transport.bus import check_plane as check_plane
from sitl_formation.transport.bus import check_run_id as check_run_id


class LocalBus(BaseBus):
    """One process's bus on a :class:`LocalNetwork`; create it with :meth:`LocalNetwork.bus`."""

    def __init__(self, network: LocalNetwork, sysid: int) -> None:
        super().__init__(sysid)
        self._network = network

    def publish(self, plane: str, data: bytes) -> None:
        """Deliver ``data`` to every other open bus subscribed to ``plane``, now, in this thread.

        After ``close()`` this is a no-op.
        """
        check_plane(plane)
        if self._closed:
            return
        payload = bytes(data)
        self._count_sent(plane)
        self._network._route(self, plane, payload)

    def subscribe(self, plane: str, handler: Handler) -> None:
        """Call ``handler(data)`` for each message others publish on ``plane`` (from their thread)."""
        self._add_handler(plane, handler)

    def close(self) -> None:
        """Leave the network; idempotent; waits for this bus's handlers running on other threads."""
        if self._close_gate():
            self._network._leave(self)


class LocalNetwork:
    """A set of :class:`LocalBus` es that hear each other; thread-safe."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._buses: tuple[LocalBus, ...] = ()

    def bus(self, sysid: int) -> LocalBus:
        """A new bus for ``sysid`` (several buses may share a sysid: they do not hear each other)."""
        b = LocalBus(self, sysid)
        with self._lock:
            self._buses = (*self._buses, b)
        return b

    def _leave(self, bus: LocalBus) -> None:
        with self._lock:
            self._buses = tuple(b for b in self._buses if b is not bus)

    def _route(self, sender: LocalBus, plane: str, data: bytes) -> None:
        with self._lock:
            buses = self._buses
        for b in buses:
            if b.sysid != sender.sysid:
                b._deliver(plane, data)
