"""The process-level bus: one small interface over Zenoh, UDP or memory.

A *channel* is ``PLANE/SENDER`` where ``PLANE`` is one of :data:`PLANES` and
``SENDER`` the publishing process's sysid (the ground is 255). Subscribers name
a plane and receive every message published on it by anyone but themselves, as
raw bytes; the bytes say who sent them (MAVLink frames carry their sysid, sim
messages their own field).

Planes (see the README's table):

=============  ===========================  =====================================
plane          carries                      who publishes -> who subscribes
=============  ===========================  =====================================
``v2v``        MAVLink 2 frames, one        vehicles -> vehicles (the radio: can
               bundle a tick                be killed, lossy, delayed)
``tlm``        MAVLink 2 frames             vehicles -> ground
``cmd``        MAVLink 2 frames             ground -> vehicles
``sim/tick``   JSON: the clock tick, with   ground -> vehicles (never faulted)
               the true states (the
               radars' truth)
``sim/done``   JSON: a vehicle's tick done  vehicles -> ground
               (its true state after it)
``sim/ready``  JSON: a process is up        vehicles -> ground
``sim/ctl``    JSON: link faults, stop      CLI -> ground
``sim/status`` JSON: the ground's snapshot  ground -> monitors (a few times a second)
=============  ===========================  =====================================

This module also holds :class:`BaseBus`, the part all three buses (in-memory, UDP, Zenoh) share: the
handler table, the counters, handler-error containment, the close gate that guarantees no delivery after
``close()`` returns, and :meth:`BaseBus.inlet` (a plane's messages queued for a consumer thread to take).
It imports no transport, Zenoh or socket, and nothing of ``sitl_formation`` outside this package.

The sim planes' JSON messages are the typed values of :mod:`sitl_formation.messages.sim`.
"""

from __future__ import annotations

import logging
import re
import threading
from collections.abc import Callable, Iterable
from typing import Protocol

PLANES = ("v2v", "tlm", "cmd", "sim/tick", "sim/done", "sim/ready", "sim/ctl", "sim/status")

Handler = Callable[[bytes], None]


class Inlet(Protocol):
    """A plane's messages kept for one consumer thread to take, instead of handed to a handler."""

    dropped: int
    """Messages refused because the inlet was full (they are lost, as on a radio)."""

    def take(self, timeout_s: float = 0.0) -> list[bytes]:
        """The messages that came since the last call, in arrival order; if there are none yet, waits up to
        ``timeout_s`` for some (an empty list when none came, or the bus is closed)."""
        ...


class Bus(Protocol):
    """Publish bytes on a plane; receive a plane's bytes in a callback (called from any thread) or an inlet."""

    def publish(self, plane: str, data: bytes) -> None: ...

    def subscribe(self, plane: str, handler: Handler) -> None: ...

    def inlet(self, plane: str) -> Inlet: ...

    def close(self) -> None: ...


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
        raise ValueError(
            f"run id {run_id!r} must be 1-64 characters of [A-Za-z0-9_.-], starting with a letter or digit"
        )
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
