"""The in-memory v2v bus: every vehicle broadcasts to every other through the radio model."""

from __future__ import annotations

import heapq
from dataclasses import dataclass, field
from typing import Generic, TypeVar

from .radio import RadioModel

T = TypeVar("T")


@dataclass
class PlaneCounts:
    """Frames on one plane: sent (one per destination), delivered, dropped by the radio model."""

    sent: int = 0
    delivered: int = 0
    dropped: int = 0

    def as_dict(self) -> dict[str, int]:
        return {"sent": self.sent, "delivered": self.delivered, "dropped": self.dropped}


@dataclass(order=True)
class _InFlight(Generic[T]):
    deliver_ms: int
    seq: int
    src: int = field(compare=False)
    dst: int = field(compare=False)
    payload: T = field(compare=False)


class MemoryBus(Generic[T]):
    """Broadcast bus over a :class:`RadioModel`; ``deliver`` hands out what is due by a tick."""

    def __init__(self, radio: RadioModel, tick_ms: int) -> None:
        self.radio = radio
        self.tick_ms = tick_ms
        self.counts = PlaneCounts()
        self._queue: list[_InFlight[T]] = []
        self._seq = 0

    def broadcast(self, src: int, payload: T, send_ms: int) -> None:
        """Send ``payload`` from ``src`` to every other vehicle."""
        for dst in self.radio.sysids:
            if dst == src:
                continue
            self.counts.sent += 1
            at = self.radio.admit(src, dst, send_ms, self.tick_ms)
            if at is None:
                self.counts.dropped += 1
                continue
            self._seq += 1
            heapq.heappush(self._queue, _InFlight(at, self._seq, src, dst, payload))

    def deliver(self, now_ms: int) -> dict[int, list[T]]:
        """Everything due by ``now_ms``, per destination, in send order; a link now down drops it."""
        out: dict[int, list[T]] = {d: [] for d in self.radio.sysids}
        while self._queue and self._queue[0].deliver_ms <= now_ms:
            f = heapq.heappop(self._queue)
            if self.radio.is_up(f.src, f.dst):
                self.counts.delivered += 1
                out[f.dst].append(f.payload)
            else:
                self.counts.dropped += 1
        return out
