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

The sim planes' JSON messages are the typed values of :mod:`sitl_formation.messages.sim`.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Protocol

PLANES = ("v2v", "tlm", "cmd", "sim/tick", "sim/done", "sim/ready", "sim/ctl", "sim/status")
GROUND_SYSID = 255
CLI_SYSID = 254
MONITOR_SYSID = 253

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
