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
counts per plane, and catches and counts handler exceptions.

This module also holds :class:`BaseBus`, the part all three buses share: the
handler table, the counters, handler-error containment, the close gate that
guarantees no delivery after ``close()`` returns, and :meth:`BaseBus.inlet`
(a plane's messages queued for a consumer thread to take).
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Iterable

from .bus import PLANES, Handler, Inlet

log = logging.getLogger(__name__)

INLET_BYTES = 4 << 20
"""At most this many bytes wait in a :class:`QueueInlet`; more messages are dropped (and counted)."""


def check_plane(plane: str) -> str:
    """``plane`` if it is one of :data:`~sitl_formation.transport.bus.PLANES`, else ``ValueError``."""
    if plane not in PLANES:
        raise ValueError(f"unknown plane {plane!r}; the planes are {', '.join(PLANES)}")
    return plane


_RUN_ID = re.compile(r"[A-Za-z0-9][A-Za-z0-9_.-]{0,63}")


def check_run_id(run_id: str) -> str:
    """``run_id`` if it is 1-64 letters, digits, ``_``, ``.`` or ``-`` (a Zenoh key chunk and a UDP header field)."""
    if not isinstance(run_id, str) or not _RUN_ID.fullmatch(run_id):
        raise ValueError(f"run id {run_id!r} must be 1-64 characters of [A-Za-z0-9_.-], starting with a letter or digit")
    return run_id


class BaseBus:
    """Handlers, counters and the close gate shared by :class:`LocalBus`, ``ZenohBus`` and ``UdpBus``.

    Counters (snapshots, safe to read from any thread):

    * ``sent[plane]``: messages published (one per ``publish`` call, whatever the fan-out);
    * ``received[plane]``: messages handed to this bus's handlers (one per message,
      however many handlers the plane has);
    * ``handler_errors``: exceptions raised by handlers, caught and counted (the first
      one per plane is logged at WARNING with its traceback, later ones at DEBUG);
      ``last_handler_error`` keeps the latest.

    Handlers may be called from a transport thread; ``close()`` waits for the
    handlers running on *other* threads to return, so nothing is delivered after
    it returns (a handler may itself call ``close()``: it is not waited for).
    """

    def __init__(self, sysid: int) -> None:
        if not isinstance(sysid, int) or not 0 < sysid < 256:
            raise ValueError(f"sysid must be an int in 1..255, got {sysid!r}")
        self.sysid = sysid
        self._cond = threading.Condition(threading.Lock())
        self._handlers: dict[str, tuple[Handler, ...]] = {}
        self._sent = dict.fromkeys(PLANES, 0)
        self._received = dict.fromkeys(PLANES, 0)
        self._handler_errors = 0
        self._logged_planes: set[str] = set()
        self.last_handler_error: BaseException | None = None
        self._busy: dict[int, int] = {}  # thread ident -> deliveries in progress on it
        self._closed = False

    # -- counters ---------------------------------------------------------------

    @property
    def sent(self) -> dict[str, int]:
        with self._cond:
            return dict(self._sent)

    @property
    def received(self) -> dict[str, int]:
        with self._cond:
            return dict(self._received)

    @property
    def handler_errors(self) -> int:
        with self._cond:
            return self._handler_errors

    @property
    def closed(self) -> bool:
        return self._closed

    # -- for subclasses ----------------------------------------------------------

    def _add_handler(self, plane: str, handler: Handler) -> bool:
        """Register ``handler``; True if it is the plane's first (so the transport must start listening)."""
        check_plane(plane)
        if not callable(handler):
            raise TypeError(f"handler for {plane!r} is not callable: {handler!r}")
        with self._cond:
            if self._closed:
                raise RuntimeError(f"subscribe({plane!r}) on a closed bus")
            old = self._handlers.get(plane, ())
            self._handlers[plane] = (*old, handler)
            return not old

    def inlet(self, plane: str) -> Inlet:
        """The plane's messages, kept for the caller to :meth:`~QueueInlet.take` (the transport's thread only
        queues them): a consumer that wants a batch at a time does its work on its own thread, with no
        handoff a message. One per plane; the plane may have handlers too."""
        q = QueueInlet()
        self.subscribe(plane, q.put)  # type: ignore[attr-defined]  # every bus has subscribe
        return q

    def _count_sent(self, plane: str) -> None:
        with self._cond:
            self._sent[plane] += 1

    def _subscribed_planes(self) -> Iterable[str]:
        with self._cond:
            return tuple(self._handlers)

    def _deliver(self, plane: str, data: bytes) -> None:
        """Call the plane's handlers with ``data``; never raises (beyond BaseException)."""
        me = threading.get_ident()
        with self._cond:
            if self._closed:
                return
            handlers = self._handlers.get(plane)
            if not handlers:
                return
            self._received[plane] += 1
            self._busy[me] = self._busy.get(me, 0) + 1
        try:
            for handler in handlers:
                if self._closed:  # a handler closed the bus: stop here
                    break
                try:
                    handler(data)
                except Exception as exc:  # a frame from the network must never kill the process
                    self._handler_failed(plane, handler, exc)
        finally:
            with self._cond:
                n = self._busy[me] - 1
                if n:
                    self._busy[me] = n
                else:
                    del self._busy[me]
                self._cond.notify_all()

    def _handler_failed(self, plane: str, handler: Handler, exc: Exception) -> None:
        with self._cond:
            self._handler_errors += 1
            self.last_handler_error = exc
            first = plane not in self._logged_planes
            self._logged_planes.add(plane)
        level = logging.WARNING if first else logging.DEBUG
        log.log(level, "sysid %d: handler %r on %s raised", self.sysid, handler, plane, exc_info=exc)

    def _close_gate(self) -> bool:
        """Stop deliveries and wait for those running on other threads; True the first time only."""
        me = threading.get_ident()
        with self._cond:
            if self._closed:
                return False
            self._closed = True
            self._cond.wait_for(lambda: all(t == me for t in self._busy))
            return True


class QueueInlet:
    """An :class:`~sitl_formation.transport.bus.Inlet` fed by a handler (:meth:`put`) on any thread;
    it holds at most ``max_bytes`` (then drops, counting in ``dropped``)."""

    def __init__(self, max_bytes: int = INLET_BYTES) -> None:
        self._cond = threading.Condition(threading.Lock())
        self._items: list[bytes] = []
        self._bytes = 0
        self._max_bytes = max_bytes
        self.dropped = 0

    def put(self, data: bytes) -> None:
        with self._cond:
            if self._bytes + len(data) > self._max_bytes:
                self.dropped += 1
                return
            self._items.append(data)
            self._bytes += len(data)
            self._cond.notify()

    def take(self, timeout_s: float = 0.0) -> list[bytes]:
        with self._cond:
            if not self._items and timeout_s > 0:
                self._cond.wait(timeout_s)
            out, self._items, self._bytes = self._items, [], 0
        return out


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
