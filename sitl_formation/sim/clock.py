"""Clocks: lockstep and real time behind one small interface.

Inside the brain there is only sim time ``t_k = k Ts``. The ground process is the
clock master and decides when tick ``k`` may go out:

* :class:`LockstepClock`: as soon as every live vehicle has finished tick
  ``k - lead`` (the ground calls :meth:`~LockstepClock.finished`); a lockstep flight
  is deterministic and as fast as the slowest vehicle.
* :class:`RealTimeClock`: at ``t0 + k Ts`` of the wall clock; a tick that goes
  out late, or before every vehicle finished the last one, is an *overrun*.

Neither reads a clock of its own: the wall clock is passed in (``time.monotonic``
in the processes, a fake in tests), after trio's ``Clock``/``MockClock``.

It imports nothing of ``sitl_formation``, and no clock of its own: the wall clock is passed in.
"""

from __future__ import annotations

from collections.abc import Callable, Iterable
from typing import Protocol


class Clock(Protocol):
    """When may tick ``k`` go out? ``wait_s`` is how long to wait before asking again (0 = now)."""

    ticks_issued: int
    overruns: int

    def finished(self, sysid: int, k: int) -> None: ...

    def forget(self, sysid: int) -> None: ...

    def wait_s(self) -> float: ...

    def issue(self) -> int: ...


class LockstepClock:
    """Tick ``k`` goes out when every live vehicle has finished tick ``k - lead``.

    ``lead = 1`` is the plain lockstep, the ground's: tick ``k`` relays every vehicle's
    true state after tick ``k - 1``. A larger lead hands ticks out ahead; it suits a
    host whose vehicles get each other's states some other way.
    """

    def __init__(self, sysids: Iterable[int], lead: int = 1) -> None:
        if lead < 1:
            raise ValueError(f"lead must be >= 1, got {lead}")
        self.lead = lead
        self.live = set(sysids)
        self._done: dict[int, int] = {s: -1 for s in self.live}
        self.ticks_issued = 0
        self.overruns = 0

    def finished(self, sysid: int, k: int) -> None:
        if sysid in self._done and k > self._done[sysid]:
            self._done[sysid] = k

    def forget(self, sysid: int) -> None:
        """Stop waiting for a vehicle (it was lost)."""
        self.live.discard(sysid)

    def pending(self) -> set[int]:
        """Live vehicles that have not finished tick ``ticks_issued - lead`` (the next tick waits for them)."""
        last = self.ticks_issued - self.lead
        return {s for s in self.live if self._done[s] < last}

    def wait_s(self) -> float:
        return 0.0 if not self.pending() else float("inf")

    def issue(self) -> int:
        k = self.ticks_issued
        self.ticks_issued += 1
        return k


class RealTimeClock:
    """Tick ``k`` goes out at ``t0 + k ts`` on the wall clock ``now`` (monotonic seconds)."""

    def __init__(
        self, sysids: Iterable[int], ts: float, now: Callable[[], float], late_tolerance_s: float = 0.02
    ) -> None:
        self._lock = LockstepClock(sysids)
        self.ts = ts
        self._now = now
        self._t0: float | None = None
        self.late_tolerance_s = late_tolerance_s
        self.ticks_issued = 0
        self.overruns = 0
        self.worst_late_s = 0.0

    @property
    def live(self) -> set[int]:
        return self._lock.live

    def finished(self, sysid: int, k: int) -> None:
        self._lock.finished(sysid, k)

    def forget(self, sysid: int) -> None:
        self._lock.forget(sysid)

    def pending(self) -> set[int]:
        return self._lock.pending()

    def wait_s(self) -> float:
        if self._t0 is None:
            return 0.0
        return max(0.0, self._t0 + self.ticks_issued * self.ts - self._now())

    def issue(self) -> int:
        now = self._now()
        if self._t0 is None:
            self._t0 = now
        late = now - (self._t0 + self.ticks_issued * self.ts)
        self.worst_late_s = max(self.worst_late_s, late)
        if self.ticks_issued > 0 and (late > self.late_tolerance_s or self._lock.pending()):
            self.overruns += 1
        k = self._lock.issue()
        self.ticks_issued = self._lock.ticks_issued
        return k
