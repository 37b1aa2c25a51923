"""A bus whose sim planes are sealed: :class:`SealedBus` wraps any :class:`~.bus.Bus` (Zenoh, UDP, memory).

Every ``sim/*`` message published goes out sealed with the run's sim key (:mod:`sitl_formation.messages.seal`);
every ``sim/*`` message received reaches the handlers only if its seal holds, it is not a replay, and its
sender may speak on that plane (:data:`PLANE_SENDERS`: ticks and status from the ground, tick-done and ready
from a vehicle, link commands from the CLI). Anything else is dropped before a handler sees it and counted
by reason (:attr:`SealedBus.refused`); it never raises. The v2v, telemetry and command planes pass through
as they are: their MAVLink 2 frames carry signatures of their own.

It imports the seal and this package's bus, nothing of processes.
"""

from __future__ import annotations

import threading
from typing import Any

from sitl_formation.limits import CLI_SYSID, GROUND_SYSID, MONITOR_SYSID
from sitl_formation.messages.seal import Opener, Sealer, SealReason
from sitl_formation.transport.bus import Bus, Handler, Inlet, QueueInlet

SEALED_PLANES = frozenset({"sim/tick", "sim/done", "sim/ready", "sim/ctl", "sim/status"})
_TOOLS = frozenset({GROUND_SYSID, CLI_SYSID, MONITOR_SYSID})
_VEHICLES = frozenset(range(1, 256)) - _TOOLS
PLANE_SENDERS: dict[str, frozenset[int]] = {
    "sim/tick": frozenset({GROUND_SYSID}),
    "sim/status": frozenset({GROUND_SYSID}),
    "sim/done": _VEHICLES,
    "sim/ready": _VEHICLES,
    "sim/ctl": frozenset({CLI_SYSID}),
}
"""Who may publish on each sealed plane (by the sender in the seal)."""


class SealedBus:
    """``inner`` with its sim planes sealed by ``key`` (the run's sim key) as sender ``inner.sysid``.

    ``refused``: messages dropped on the sealed planes, by :data:`~sitl_formation.messages.seal.SealReason`.
    Every other attribute is the inner bus's.
    """

    def __init__(self, inner: Bus, key: bytes, sysid: int, max_age_s: float = 60.0) -> None:
        self.inner = inner
        self.sysid = sysid
        self._sealer = Sealer(key, sysid)
        self._opener = Opener(key, max_age_s=max_age_s)
        self._lock = threading.Lock()
        self._publish_lock = threading.Lock()  # a sender's counters go out in the order they were drawn
        self._refused: dict[str, int] = {}

    def __repr__(self) -> str:
        return f"SealedBus({self.inner!r})"

    def __getattr__(self, name: str) -> Any:
        return getattr(self.inner, name)

    @property
    def refused(self) -> dict[str, int]:
        with self._lock:
            return dict(self._refused)

    @property
    def refused_total(self) -> int:
        with self._lock:
            return sum(self._refused.values())

    def publish(self, plane: str, data: bytes) -> None:
        if plane not in SEALED_PLANES:
            self.inner.publish(plane, data)
            return
        with self._publish_lock:
            self.inner.publish(plane, self._sealer.seal(plane, data))

    def subscribe(self, plane: str, handler: Handler) -> None:
        if plane not in SEALED_PLANES:
            self.inner.subscribe(plane, handler)
            return
        allowed = PLANE_SENDERS[plane]

        def opened(data: bytes) -> None:
            reason: SealReason | None
            reason, sender, body = self._opener.open(plane, data)
            if reason is None and sender not in allowed:
                reason = "wrong_sender"
            if reason is not None:
                with self._lock:
                    self._refused[reason] = self._refused.get(reason, 0) + 1
                return
            handler(body)

        self.inner.subscribe(plane, opened)

    def inlet(self, plane: str) -> Inlet:
        if plane not in SEALED_PLANES:
            return self.inner.inlet(plane)
        q = QueueInlet()
        self.subscribe(plane, q.put)
        return q

    def close(self) -> None:
        self.inner.close()
