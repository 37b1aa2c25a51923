"""The ground's queue of link commands: what ``sitl-formation link`` sends on sim/ctl, waiting for a tick.

A command is decoded against the scenario's bounds (:mod:`sitl_formation.limits`, as every receiver checks
them) and queued, at most :data:`~sitl_formation.limits.MAX_QUEUED_COMMANDS` at once: a flood beyond that is
refused and counted, never held. A tick relays at most :data:`~sitl_formation.limits.MAX_COMMANDS_PER_TICK`
of them (the rest wait for the next ticks, so that a tick stays one datagram), and a repeat of a command
already taken (its sender had not seen its acknowledgement) is left out; the ids remembered for that are
bounded too (:data:`~sitl_formation.limits.MAX_SEEN_COMMAND_IDS`). What a command does (the supervisor, the
events, a stop) is the caller's: the queue only takes, bounds and hands out. It imports the sim-plane
messages and the limits, never a transport, the supervisor or the analysis.
"""

from __future__ import annotations

import queue
import threading
from collections.abc import Callable

from sitl_formation.errors import MessageError
from sitl_formation.limits import MAX_COMMANDS_PER_TICK, MAX_QUEUED_COMMANDS, MAX_SEEN_COMMAND_IDS
from sitl_formation.messages.sim import LinkCommand


class CommandQueue:
    """Link commands taken (:meth:`offer`, any thread) and handed to the ticks (:meth:`drain`, the flight's)."""

    def __init__(
        self,
        capacity: int = MAX_QUEUED_COMMANDS,
        per_tick: int = MAX_COMMANDS_PER_TICK,
        remembered: int = MAX_SEEN_COMMAND_IDS,
    ) -> None:
        self._queue: queue.Queue[LinkCommand] = queue.Queue(capacity)
        self._per_tick = per_tick
        self._remembered = remembered
        self._seen: dict[
            str | int | float | None, None
        ] = {}  # the latest ids taken, oldest first (the flight's thread only)
        self._refused = 0
        self._lock = threading.Lock()

    def offer(self, data: bytes) -> bool:
        """Take a sim/ctl message: False (and counted in :attr:`refused`) for one past the bounds, or when the
        queue is full."""
        try:
            msg = LinkCommand.decode(data)
        except MessageError:
            self._refuse()
            return False
        try:
            self._queue.put_nowait(msg)
        except queue.Full:  # a flood: refused and counted, never held
            self._refuse()
            return False
        return True

    def _refuse(self) -> None:
        with self._lock:
            self._refused += 1

    @property
    def refused(self) -> int:
        """Commands refused: malformed, past the bounds, or beyond the queue's capacity."""
        with self._lock:
            return self._refused

    @property
    def waiting(self) -> int:
        """Commands taken and not yet handed to a tick."""
        return self._queue.qsize()

    @property
    def remembered(self) -> int:
        """Command ids remembered to leave repeats out (bounded)."""
        return len(self._seen)

    def drain(self, accept: Callable[[LinkCommand], bool]) -> list[LinkCommand]:
        """The commands a tick relays: waiting ones in the order taken, repeats left out, each passed to
        ``accept`` (which acts on it and says whether the tick relays it), until ``per_tick`` are accepted
        or none waits."""
        out: list[LinkCommand] = []
        while len(out) < self._per_tick:
            try:
                msg = self._queue.get_nowait()
            except queue.Empty:
                return out
            if msg.id in self._seen:
                continue  # a repeat: the sender had not yet seen its acknowledgement
            self._seen[msg.id] = None
            if len(self._seen) > self._remembered:
                del self._seen[next(iter(self._seen))]
            if accept(msg):
                out.append(msg)
        return out
