"""The radio model of the v2v plane: per directed link, kill / restore / loss / latency.

Deterministic for a seed: each directed link ``src -> dst`` draws from its own
generator ``default_rng([seed, 4, src, dst])``, one uniform number per frame sent
on it, so what one link drops never depends on traffic elsewhere or on the order
in which a host hands frames over. Times are sim time in integer milliseconds.

A frame is *admitted* when it is sent (the link must be up and the loss draw must
pass) and *delivered* at the first tick strictly after its send time and no
earlier than ``send + latency``; a link killed in between drops it in flight.
:class:`RadioQueue` holds the frames in flight between the two: the one queue that
the in-memory bus (``simulate``) and the vehicle process both use, so that a
lockstep flight delivers what ``simulate`` delivers, in the same order. This
module imports numpy and :mod:`sitl_formation.limits`, nothing of any bus.
"""

from __future__ import annotations

import heapq
import math
from collections.abc import Iterable
from dataclasses import dataclass, field
from typing import Generic, TypeVar

import numpy as np

from sitl_formation.limits import LOSS_MAX, MAX_LATENCY_S

T = TypeVar("T")


@dataclass(frozen=True)
class LinkState:
    """The state of one directed link."""

    up: bool = True
    loss: float = 0.0
    latency_s: float = 0.0


class RadioModel:
    """Per-directed-link radio state for a fleet of ``sysids`` and its seeded loss draws."""

    def __init__(self, sysids: Iterable[int], seed: int, loss: float = 0.0, latency_s: float = 0.0) -> None:
        self.sysids = tuple(sorted(int(s) for s in sysids))
        self._state: dict[tuple[int, int], LinkState] = {}
        self._rng: dict[tuple[int, int], np.random.Generator] = {}
        for a in self.sysids:
            for b in self.sysids:
                if a != b:
                    self._state[(a, b)] = LinkState(True, loss, latency_s)
                    self._rng[(a, b)] = np.random.default_rng([seed, 4, a, b])

    def links(self, src: int | None = None, dst: int | None = None) -> list[tuple[int, int]]:
        """The directed links matching ``src`` and ``dst`` (None matches every vehicle)."""
        return [k for k in self._state if (src is None or k[0] == src) and (dst is None or k[1] == dst)]

    def state(self, src: int, dst: int) -> LinkState:
        return self._state[(src, dst)]

    def kill(self, src: int | None = None, dst: int | None = None) -> None:
        for k in self.links(src, dst):
            s = self._state[k]
            self._state[k] = LinkState(False, s.loss, s.latency_s)

    def restore(self, src: int | None = None, dst: int | None = None) -> None:
        """Bring links back up; loss and latency return to none."""
        for k in self.links(src, dst):
            self._state[k] = LinkState(True, 0.0, 0.0)

    def degrade(self, src: int | None, dst: int | None, loss: float, latency_s: float) -> None:
        if not 0.0 <= loss <= LOSS_MAX:
            raise ValueError(f"loss must be in [0, {LOSS_MAX:g}], got {loss}")
        if not 0.0 <= latency_s <= MAX_LATENCY_S:
            raise ValueError(f"latency_s must be in [0, {MAX_LATENCY_S:g}] s, got {latency_s}")
        for k in self.links(src, dst):
            self._state[k] = LinkState(self._state[k].up, loss, latency_s)

    def apply(self, action: str, src: int | None, dst: int | None, loss: float = 0.0, latency_s: float = 0.0) -> None:
        """Apply a link fault: ``action`` is "kill", "restore" or "degrade"."""
        if action == "kill":
            self.kill(src, dst)
        elif action == "restore":
            self.restore(src, dst)
        elif action == "degrade":
            self.degrade(src, dst, loss, latency_s)
        else:
            raise ValueError(f"unknown link action {action!r} (kill, restore, degrade)")

    def admit(self, src: int, dst: int, send_ms: int, tick_ms: int) -> int | None:
        """Delivery time (ms) of a frame sent now on ``src -> dst``, or None if the radio drops it."""
        key = (src, dst)
        s = self._state[key]
        draw = float(self._rng[key].random())  # drawn for every frame: keeps the stream aligned
        if not s.up or draw < s.loss:
            return None
        ready = send_ms + int(round(s.latency_s * 1000.0))
        ticks = max(1, math.ceil((ready - send_ms) / tick_ms))
        return send_ms + ticks * tick_ms

    def is_up(self, src: int, dst: int) -> bool:
        return self._state[(src, dst)].up


@dataclass(order=True)
class _InFlight(Generic[T]):
    deliver_ms: int
    seq: int
    src: int = field(compare=False)
    dst: int = field(compare=False)
    payload: T = field(compare=False)


class RadioQueue(Generic[T]):
    """The frames a :class:`RadioModel` admitted, in flight until the tick that delivers them."""

    def __init__(self, radio: RadioModel, tick_ms: int) -> None:
        self.radio = radio
        self.tick_ms = tick_ms
        self._queue: list[_InFlight[T]] = []
        self._seq = 0

    def __len__(self) -> int:
        """The frames in flight."""
        return len(self._queue)

    def send(self, src: int, dst: int, payload: T, send_ms: int) -> bool:
        """Offer ``payload`` sent at ``send_ms`` to the link ``src -> dst``; False if the radio drops it now."""
        at = self.radio.admit(src, dst, send_ms, self.tick_ms)
        if at is None:
            return False
        self._seq += 1
        heapq.heappush(self._queue, _InFlight(at, self._seq, src, dst, payload))
        return True

    def deliver(self, now_ms: int) -> tuple[list[tuple[int, T]], int]:
        """``([(dst, payload), ...], dropped)``: the frames due by ``now_ms`` in delivery-time then send order,
        and how many of those due were dropped because their link is down now."""
        out: list[tuple[int, T]] = []
        dropped = 0
        while self._queue and self._queue[0].deliver_ms <= now_ms:
            f = heapq.heappop(self._queue)
            if self.radio.is_up(f.src, f.dst):
                out.append((f.dst, f.payload))
            else:
                dropped += 1
        return out, dropped
