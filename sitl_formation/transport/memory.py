"""The in-memory v2v bus: every vehicle broadcasts to every other through the radio model.

The frames in flight are a :class:`~sitl_formation.transport.radio.RadioQueue`, the same queue the vehicle
process keeps, so that ``simulate`` and a lockstep flight deliver alike. Imports only :mod:`.radio`.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Generic, TypeVar

from sitl_formation.transport.radio import RadioModel, RadioQueue

T = TypeVar("T")


@dataclass
class PlaneCounts:
    """Frames on one plane: sent (one per destination), delivered, dropped by the radio model."""

    sent: int = 0
    delivered: int = 0
    dropped: int = 0

    def as_dict(self) -> dict[str, int]:
        return {"sent": self.sent, "delivered": self.delivered, "dropped": self.dropped}


class MemoryBus(Generic[T]):
    """Broadcast bus over a :class:`RadioModel`; ``deliver`` hands out what is due by a tick."""

    def __init__(self, radio: RadioModel, tick_ms: int) -> None:
        self.radio = radio
        self.tick_ms = tick_ms
        self.counts = PlaneCounts()
        self._in_flight: RadioQueue[T] = RadioQueue(radio, tick_ms)

    def broadcast(self, src: int, payload: T, send_ms: int) -> None:
        """Send ``payload`` from ``src`` to every other vehicle."""
        for dst in self.radio.sysids:
            if dst == src:
                continue
            self.counts.sent += 1
            if not self._in_flight.send(src, dst, payload, send_ms):
                self.counts.dropped += 1

    def deliver(self, now_ms: int) -> dict[int, list[T]]:
        """Everything due by ``now_ms``, per destination, in send order; a link now down drops it."""
        out: dict[int, list[T]] = {d: [] for d in self.radio.sysids}
        due, dropped = self._in_flight.deliver(now_ms)
        for dst, payload in due:
            out[dst].append(payload)
        self.counts.delivered += len(due)
        self.counts.dropped += dropped
        return out
