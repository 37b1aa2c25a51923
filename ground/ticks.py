"""The ground's side of the tick exchange: the ready and tick-done messages it takes, and the truth it relays.

A vehicle says it is ready on sim/ready and, after every tick it flies, sends its tick-done on sim/done. The
ground takes a tick-done once (a second one of the same tick is refused as ``duplicate``) and only for a tick
the flight has reached: at most :data:`TICK_WINDOW` ticks past the latest issued (in real time: or past the
tick the wall clock is at), else it is refused as ``out_of_window``; one of a vehicle not in the flight, or
of a tick past its end, is ``invalid``. What it takes is what the next ticks relay as the radars' truth
(:meth:`TickExchange.truth`): in lockstep every live vehicle's state after the tick before, in real time each
one's latest, except a vehicle silent on the sim plane for ``silent_ticks``: its truth is withheld (a dead or
frozen vehicle leaves the radars) until it is heard again. The flight's thread waits here for what it needs
(every vehicle ready, a tick finished by every live vehicle) while the transport's threads hand messages in;
a tick-done wakes it only when it completes what it waits for. It imports the sim-plane messages and the
limits, never a transport, the supervisor, the clock or the analysis; the wall clock is injected (``now``).
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Collection
from typing import Any

from sitl_formation.messages.sim import State, TickDone, TruthRow

TICK_WINDOW = 10
"""A tick-done message is taken for a tick at most this many ticks past the latest issued (in real time: or
past the tick the wall clock is at), so that a vehicle that flew a tick on its own clock a moment before the
ground issued it is heard; anything later is refused as ``out_of_window``."""

Event = dict[str, Any]
"""An event for ``events.jsonl``: its kind under ``"event"``, then its fields (as the supervisor gives them)."""


class TickExchange:
    """What the ground takes on sim/ready and sim/done, and the truth it relays (thread-safe).

    ``ids``: the flight's vehicles; ``n_ticks``: its ticks; ``ts_s``: the tick period; ``realtime``: whether
    the wall clock paces the ticks (``now``, monotonic seconds); ``attach``: a ground joining a flight under
    way, which takes any tick until it flies; ``silent_ticks``: real time, how old a vehicle's latest tick-done
    may be before its truth is withheld; ``initial``: a vehicle's state at the flight's first tick."""

    def __init__(
        self,
        ids: Collection[int],
        n_ticks: int,
        ts_s: float,
        initial: Callable[[int], State],
        now: Callable[[], float],
        realtime: bool = False,
        attach: bool = False,
        silent_ticks: int = 30,
    ) -> None:
        self.ids = frozenset(ids)
        self.n_ticks = n_ticks
        self.ts_s = ts_s
        self.tick_ms = int(round(ts_s * 1000.0))
        self.realtime = realtime
        self.attach = attach
        self.silent_ticks = silent_ticks
        self._initial = initial
        self._now = now
        self._cond = threading.Condition()
        self._ready: set[int] = set()
        self._done: dict[int, dict[int, TickDone]] = {}  # sysid -> k -> done message
        self._done_count: dict[int, int] = {}  # k -> vehicles whose tick-done of k is here
        self._taken = 0  # tick-done messages taken
        self._ended = False  # the flight is over: no more tick-done messages are taken (end)
        self.after_end = 0  # tick-done messages that came after the end (not taken, not refusals)
        self._latest: dict[int, int] = {}  # sysid -> its latest tick done
        self._refused: dict[str, int] = {}  # well-formed tick-done messages refused, by reason
        self._invalid = 0
        self._issued_hi = -1  # the latest tick issued
        self._wake: tuple[int, int] | None = None  # (k, n): wake once n tick-done of tick k are here; None: any
        self._flying = False
        self._wall0 = 0.0
        self._start_k = 0
        self._rejoined: set[int] = set()  # pids of vehicles that rejoined the flight
        self._withheld: dict[int, int] = {}  # real time: sysid -> since when its truth is withheld (sim ms)
        self._v2v_faults: dict[int, str | None] = {}  # sysid -> the v2v fault its latest tick-done reported
        self._vehicle_refused: dict[int, dict[str, int]] = {}  # sysid -> its receivers' refusals (latest done)

    # --- what comes in (transport threads) --------------------------------------------------------------
    def refuse_invalid(self) -> None:
        """Count a sim-plane message that is not one this flight can use."""
        with self._cond:
            self._invalid += 1

    def take_ready(self, sysid: int) -> None:
        """A vehicle of the flight said it is ready (one of another sysid changes nothing)."""
        with self._cond:
            if sysid in self.ids:
                self._ready.add(sysid)
                self._cond.notify_all()

    def take_done(self, msg: TickDone) -> bool:
        """Take a tick-done message: False (and counted) for one of no vehicle of the flight, past its end, a
        duplicate or out of the window; never acted on then."""
        sysid, k = msg.sysid, msg.k
        if sysid not in self.ids or not k < self.n_ticks:
            self.refuse_invalid()
            return False
        with self._cond:
            ticks = self._done.setdefault(sysid, {})
            if self._ended:  # an honest vehicle's, late: not a refusal of a bad message, and not recorded
                self.after_end += 1
                return False
            refusal = "duplicate" if k in ticks else self._out_of_window(k)
            if refusal is not None:
                self._refused[refusal] = self._refused.get(refusal, 0) + 1
                return False
            self._done_count[k] = self._done_count.get(k, 0) + 1
            self._taken += 1
            ticks[k] = msg
            if k > self._latest.get(sysid, -1):
                self._latest[sysid] = k
            if self._wake is None or (self._wake[0] == k and self._done_count[k] >= self._wake[1]):
                self._cond.notify_all()
        return True

    def end(self) -> None:
        """The flight is over (flown to its end, or stopped): a tick-done that comes now is not taken (counted in
        :attr:`after_end`), so that the record the ground writes and the truth its tlog holds are of the same
        ticks."""
        with self._cond:
            self._ended = True

    def _out_of_window(self, k: int) -> str | None:
        """``"out_of_window"`` for a tick the flight has not reached (with the lock held), else None."""
        if self.attach and not self._flying:
            return None  # an attaching ground takes any tick until it flies: those are its predecessor's
        hi = self._issued_hi
        if self._flying and self.realtime:
            hi = max(hi, int((self._now() - self._wall0) / self.ts_s) + self._start_k)
        return None if k <= hi + TICK_WINDOW else "out_of_window"

    def note_vehicle(self, msg: TickDone) -> Event | None:
        """Keep a taken tick-done's refusal counts and v2v fault (unless a later one is kept already); the
        ``v2v_fault`` or ``v2v_reopened`` event when its v2v transport failed to open or opened again."""
        with self._cond:
            if msg.k < self._latest.get(msg.sysid, -1):
                return None  # a late one: older than what is kept
            self._vehicle_refused[msg.sysid] = dict(msg.refused)
            before = self._v2v_faults.get(msg.sysid)
            self._v2v_faults[msg.sysid] = msg.v2v_fault
        t_s = msg.k * self.ts_s
        if msg.v2v_fault is not None and msg.v2v_fault != before:
            return {"event": "v2v_fault", "t_s": t_s, "sysid": msg.sysid, "fault": msg.v2v_fault}
        if msg.v2v_fault is None and before is not None:
            return {"event": "v2v_reopened", "t_s": t_s, "sysid": msg.sysid}
        return None

    def rejoin_point(self, sysid: int, pid: int) -> tuple[int, State, bool]:
        """Where a restarted vehicle was: its latest tick done (-1: none), the state after it (or its initial
        state), and whether this process asks for the first time."""
        with self._cond:
            ticks = self._done.get(sysid, {})
            k = max(ticks, default=-1)
            x = ticks[k].x_next if ticks else self._initial(sysid)
            first = pid not in self._rejoined
            self._rejoined.add(pid)
        return k, x, first

    # --- the flight's side ------------------------------------------------------------------------------
    def reach(self, k: int) -> None:
        """Tick ``k`` is issued: tick-done messages up to :data:`TICK_WINDOW` past it are taken."""
        with self._cond:
            self._issued_hi = max(self._issued_hi, k)

    def fly(self, wall0_s: float, start_k: int) -> None:
        """The flight starts at ``wall0_s`` (of ``now``) from tick ``start_k``: the window follows it."""
        with self._cond:
            self._wall0, self._start_k, self._flying = wall0_s, start_k, True

    def wait_ready(self, deadline_s: float, stop: threading.Event) -> list[int]:
        """Wait until every vehicle is ready, ``deadline_s`` (of ``now``) passed, or ``stop``: the vehicles
        still not ready, sorted (empty: all are)."""
        with self._cond:
            while self.ids - self._ready:
                left = deadline_s - self._now()
                if left <= 0 or stop.is_set():
                    return sorted(self.ids - self._ready)
                self._cond.wait(min(left, 0.2))
        return []

    def wait_flying(self, deadline_s: float, stop: threading.Event) -> tuple[int, int] | None:
        """Attach: wait for the vehicles' tick-done messages; ``(first_k, start_k)``, the first tick seen of
        every vehicle and the tick after the last one seen (None: none came by ``deadline_s`` or ``stop``)."""
        with self._cond:
            while not self._done:
                left = deadline_s - self._now()
                if left <= 0 or stop.is_set():
                    return None
                self._cond.wait(min(left, 0.2))
            first_k = max(min(ticks) for ticks in self._done.values())
            start_k = min(self.n_ticks, 1 + max(k for ticks in self._done.values() for k in ticks))
        return first_k, start_k

    def wait_done(self, j: int, live: Collection[int], wake_n: int, timeout_s: float) -> tuple[set[int], set[int]]:
        """Which of ``live`` finished tick ``j`` and which not; if some have not and ``timeout_s`` > 0, wait
        (once, at most ``timeout_s``) before answering, woken by a tick-done only when ``wake_n`` of tick ``j``
        are here. One hold of the lock: a tick-done cannot slip between the look and the wait."""
        with self._cond:
            finished = {s for s in live if j in self._done.get(s, {})}
            missing = set(live) - finished
            if missing and timeout_s > 0:
                self._wait((j, wake_n), timeout_s)
        return finished, missing

    def done_total(self) -> int:
        """Tick-done messages taken so far (of every vehicle)."""
        with self._cond:
            return self._taken

    def finished(self, j: int, live: Collection[int]) -> set[int]:
        """Which of ``live`` finished tick ``j``."""
        with self._cond:
            return {s for s in live if j in self._done.get(s, {})}

    def idle(self, timeout_s: float) -> None:
        """Wait ``timeout_s`` of the wall clock's time: no tick-done ends it (a ready message may)."""
        with self._cond:
            self._wait((-1, 0), timeout_s)

    def _wait(self, wake: tuple[int, int] | None, timeout_s: float) -> None:
        self._wake = wake
        try:
            self._cond.wait(max(timeout_s, 0.0))
        finally:
            self._wake = None

    def truth(self, k: int, live: Collection[int]) -> tuple[list[TruthRow], list[Event]]:
        """The true states the radars see in tick ``k``, one row per live vehicle (in ``live``'s order), from
        its tick-done of tick ``k - 1`` (lockstep; real time: its latest), ``published`` saying whether it sent
        v2v in that tick; at the flight's first tick, the initial states. A vehicle whose state the ground does
        not know has no row; nor, in real time, one whose latest tick-done is more than ``silent_ticks`` old,
        until it is heard again. The events: ``truth_withheld`` and ``truth_relayed`` when that changes."""
        rows: list[TruthRow] = []
        silent: dict[int, int] = {}  # real time: sysid -> its latest tick done, for those silent too long
        with self._cond:
            for s in live:
                j = k - 1 if not self.realtime else self._latest.get(s)
                if self.realtime and j is not None and k - 1 - j > self.silent_ticks:
                    silent[s] = j  # dead or frozen: no simulator keeps a ghost of it on the radars
                    continue
                done = self._done.get(s, {}).get(j) if j is not None else None
                if done is not None:
                    rows.append(TruthRow(s, done.x_next, done.published))
                elif k == 0:
                    rows.append(TruthRow(s, self._initial(s), False))
        return rows, (self._note_withheld(k, silent) if self.realtime else [])

    def _note_withheld(self, k: int, silent: dict[int, int]) -> list[Event]:
        t_s = k * self.tick_ms / 1000.0
        events: list[Event] = []
        for s, j in sorted(silent.items()):
            if s not in self._withheld:
                self._withheld[s] = k * self.tick_ms
                last_s = j * self.tick_ms / 1000.0
                events.append(
                    {"event": "truth_withheld", "t_s": t_s, "sysid": s, "last_tick_s": last_s, "source": "silent"}
                )
        for s in sorted(set(self._withheld) - set(silent)):
            since_ms = self._withheld.pop(s)
            events.append(
                {"event": "truth_relayed", "t_s": t_s, "sysid": s, "withheld_s": (k * self.tick_ms - since_ms) / 1000.0}
            )
        return events

    # --- what it took: copies, under the lock -------------------------------------------------------------
    def invalid(self) -> int:
        """Messages refused as not one this flight can use (bad JSON, fields out of bounds, no such vehicle)."""
        with self._cond:
            return self._invalid

    def refused(self) -> dict[str, int]:
        """Well-formed tick-done messages refused, by reason (``duplicate``, ``out_of_window``)."""
        with self._cond:
            return dict(self._refused)

    def ready(self) -> frozenset[int]:
        """The vehicles whose ready message was taken."""
        with self._cond:
            return frozenset(self._ready)

    def done(self) -> dict[int, dict[int, TickDone]]:
        """The tick-done messages taken, by vehicle and tick."""
        with self._cond:
            return {s: dict(d) for s, d in self._done.items()}

    def ticks_done(self, sysid: int) -> int:
        """How many tick-done messages of ``sysid`` were taken."""
        with self._cond:
            return len(self._done.get(sysid, {}))

    def vehicle_refusals(self) -> dict[int, dict[str, int]]:
        """Each vehicle's receivers' refusals, by sysid, as its latest tick-done reported them."""
        with self._cond:
            return {s: dict(r) for s, r in sorted(self._vehicle_refused.items())}
