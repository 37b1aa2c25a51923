"""The vehicle's tick gate: what the sim plane brings it, and which tick it flies next with which inputs.

:meth:`TickGate.on_tick` is the handler of ``sim/tick`` (it runs on the transport's thread): it keeps the
ground's ticks until the tick that uses them, the stop, and the ground's answer to a rejoin, and counts
what this flight cannot use. :meth:`TickGate.next_tick` is what the main loop waits on: in lockstep exactly
tick ``k``; in real time the next tick from ``k`` on, or the newest once it is more than
:data:`SKIP_AFTER_TICKS` ahead (a vehicle that fell behind skips to it, and the ticks it skips are coasted:
:func:`~vehicles.step.coast_tick`), or, once the flight is on and the ground is late past
:data:`SELF_PACE_GRACE_S`, the tick due on the vehicle's own clock (the newest, past the same lag) (the ground's faults of
a tick skipped or come too late go into the next one flown). The wall clock is the caller's (``now``, monotonic seconds), so a test
drives it.

It imports the sim messages (and their error) and the standard library only: no transport, no codec, no
brain, no plant, no other part of the vehicle.
"""

from __future__ import annotations

import os
import threading
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

from sitl_formation.errors import MessageError
from sitl_formation.messages.sim import LinkCommand, RejoinReply, Stop, Tick, TickOrder, decode_tick_plane

SELF_PACE_GRACE_S = 0.05
"""Real time: how late past its time a tick may be before the vehicle flies it without the ground."""

SKIP_AFTER_TICKS = 20
"""Real time: a vehicle more than this many ticks behind (2 s at 10 Hz) skips to the newest tick and coasts the
ones between; less behind, it flies the next one and catches up (a solve takes a millisecond or two), so a busy
machine's hiccups cost no control: with 5 (half a second), a loaded CI's lags made wingmen coast and drift
34-43 m from their slots in a test where they keep within 30."""

TickInputs = tuple[Tick, dict[int, list[float]], dict[int, bool]]
"""A tick to fly, each live peer's true state at ``t_k`` (what the radar sees), and (lockstep) whether
that peer sent v2v at ``k - 1``."""


@dataclass
class Inbox:
    """What the sim plane brought, under one lock: the main loop waits on it for a tick.

    Ticks are kept until the tick that uses them. (The v2v plane has no part here: the main loop
    reads it through its bus's inlet, a tick's N - 1 bundles in one go, with no thread woken and no
    handoff a datagram.)
    """

    lock: threading.Condition = field(default_factory=threading.Condition)
    ticks: dict[int, Tick] = field(default_factory=dict)  # k -> the ground's latest tick k
    stop: bool = False
    rejoin: tuple[int, list[float]] | None = None  # the ground's answer to a rejoin: (last tick done, x after it)


class TickGate:
    """One vehicle's side of the tick exchange: ``sysid`` of the flight's ``sysids``, ``n_steps`` ticks of
    ``ts_s``; ``lockstep`` or real time; ``now`` the monotonic clock; ``halt`` set when the process stops."""

    def __init__(
        self,
        sysid: int,
        sysids: Sequence[int],
        n_steps: int,
        ts_s: float,
        lockstep: bool,
        now: Callable[[], float],
        halt: threading.Event | None = None,
        pid: int | None = None,
    ) -> None:
        self.sysid = sysid
        self.sysids = frozenset(int(s) for s in sysids)
        self.n_steps = n_steps
        self.ts = ts_s
        self.tick_ms = int(round(ts_s * 1000.0))
        self.lockstep = lockstep
        self.now = now
        self.halt = halt if halt is not None else threading.Event()
        self.pid = os.getpid() if pid is None else pid  # a rejoin answer is for the process that asked
        self.inbox = Inbox()
        self.bad_ticks = 0  # sim messages refused
        self.t0: float | None = None  # real time: when tick 0 was due (monotonic s), set by the first tick
        self.live = [int(s) for s in sysids]  # the live vehicles of the latest tick
        self.late_faults: list[LinkCommand] = []  # real time: faults of ground ticks that came too late
        self.late_orders: list[TickOrder] = []  # real time: and their orders (the leader takes each id once)
        self.self_paced = 0  # real time: ticks flown on the own clock, the ground's tick not (yet) here

    @property
    def stopped(self) -> bool:
        """The ground said the flight is over, or the process is stopping."""
        return self.inbox.stop or self.halt.is_set()

    def on_tick(self, data: bytes) -> None:
        """Take what came on ``sim/tick``: a tick, the stop, or the ground's answer to a rejoin. Anything this
        flight cannot use (malformed, a tick past the end, a truth row of a vehicle not in it) is counted."""
        try:
            msg = decode_tick_plane(data)
        except MessageError:
            self.bad_ticks += 1
            return
        if isinstance(msg, RejoinReply):  # the ground's answer to a vehicle that rejoins
            if msg.k >= self.n_steps:
                self.bad_ticks += 1
            elif msg.sysid == self.sysid and msg.pid == self.pid:
                with self.inbox.lock:
                    self.inbox.rejoin = (msg.k, list(msg.x_next))
                    self.inbox.lock.notify_all()
            return
        if isinstance(msg, Tick) and not (msg.k < self.n_steps and all(r.sysid in self.sysids for r in msg.truth)):
            self.bad_ticks += 1
            return
        with self.inbox.lock:
            if isinstance(msg, Stop):
                self.inbox.stop = True
            else:  # a repeat replaces it: the ground may re-issue a tick with a vehicle it gave up on left out
                self.inbox.ticks[msg.k] = msg
            self.inbox.lock.notify_all()

    def next_tick(self, k: int, wait_s: float) -> TickInputs | None:
        """Tick ``k``'s inputs once here: the tick, each live peer's true state at ``t_k`` and (lockstep)
        whether it sent v2v at ``k - 1``, both relayed by the tick. None after ``wait_s`` without a tick, or
        when the flight stops.

        Lockstep: exactly tick ``k``. Real time: the newest tick from ``k`` on (a vehicle late by several ticks
        skips to the latest, the caller coasts the rest); once the flight is on, a ground that is silent past
        the tick's time (plus :data:`SELF_PACE_GRACE_S`) does not stop it: the vehicle flies the newest tick
        due on its own clock with the last live set and no truth, and a new ground can attach later.
        """
        deadline = self.now() + wait_s
        box = self.inbox
        with box.lock:
            while not self.stopped:
                ahead = [j for j in box.ticks if j >= k]
                # real time: the next one, or the newest once it is SKIP_AFTER_TICKS ahead and the flight is on
                # (before, the first the ground sent: the flight's)
                newest = (max(ahead) if self.t0 is not None else min(ahead)) if ahead else 0
                nxt = newest if newest - k > SKIP_AFTER_TICKS else min(ahead) if ahead else 0
                tick = box.ticks.get(k) if self.lockstep else box.ticks[nxt] if ahead else None
                due = None if self.lockstep or self.t0 is None else self.t0 + k * self.ts + SELF_PACE_GRACE_S
                if tick is None and due is not None and self.now() >= due:
                    newest = min(self.n_steps - 1, k + int((self.now() - due) / self.ts))
                    newest = newest if newest - k > SKIP_AFTER_TICKS else k
                    tick = Tick(newest, newest * self.tick_ms, tuple(self.live))
                    self.self_paced += 1
                if tick is not None:
                    live = set(tick.live)
                    rows = [r for r in tick.truth if r.sysid in live and r.sysid != self.sysid]
                    return (
                        tick,
                        {r.sysid: list(r.x) for r in rows},
                        {r.sysid: self.lockstep and r.published for r in rows},
                    )
                now = self.now()
                if now >= deadline and (due is None or now < due):
                    return None
                box.lock.wait(max((deadline if due is None else min(deadline, due)) - now, 0.0))
        return None

    def begin(self, tick: Tick) -> Tick:
        """Tick ``tick`` is the one to fly: the flight's clock starts with the first, the live set is the
        tick's, the ticks up to it are forgotten, and faults and orders of ground ticks that came too late
        join it."""
        if self.t0 is None:
            self.t0 = self.now() - tick.k * self.ts
        self.live = list(tick.live)
        self.forget_before(tick.k)
        if self.late_faults:
            tick = replace(tick, faults=(*self.late_faults, *tick.faults))
            self.late_faults = []
        if self.late_orders:
            tick = replace(tick, orders=(*self.late_orders, *tick.orders))
            self.late_orders = []
        return tick

    def forget_before(self, k: int) -> None:
        """Drop ticks up to ``k``.

        In real time a ground tick older than ``k`` was never flown (it came after the vehicle flew that tick
        on its own clock): its faults go into the next tick. In lockstep it is a repeat of one flown.
        """
        with self.inbox.lock:
            if not self.lockstep:
                for j in sorted(j for j in self.inbox.ticks if j < k):
                    self.late_faults += self.inbox.ticks[j].faults
                    self.late_orders += self.inbox.ticks[j].orders
            self.inbox.ticks = {j: t for j, t in self.inbox.ticks.items() if j > k}

    def await_rejoin(self, ask: Callable[[], None], timeout_s: float) -> tuple[int, list[float], int] | None:
        """Ask the ground (``ask``, every 0.2 s) for this vehicle's place in the flight until its answer and a
        tick are both here: (the last tick it finished, its true state after it, the first tick to fly).
        None after ``timeout_s``, or when the flight stops."""
        deadline = self.now() + timeout_s
        box = self.inbox
        with box.lock:
            while box.rejoin is None or not box.ticks:
                if self.now() > deadline or self.stopped:
                    return None
                box.lock.release()
                try:
                    ask()
                finally:
                    box.lock.acquire()
                box.lock.wait(0.2)
            k_last, x = box.rejoin
            return k_last, x, max(k_last + 1, max(box.ticks))

    def wait_for_stop(self, timeout_s: float) -> None:
        """The last tick is flown: stay until the ground says the flight is over (at most ``timeout_s``)."""
        end = self.now() + timeout_s
        with self.inbox.lock:
            while not self.stopped and self.now() < end:
                self.inbox.lock.wait(0.2)
