"""The vehicle's way into a flight: ready once the v2v mesh is up, or a rejoin of a flight under way.

Before the first tick, :class:`Handshake` beats on v2v and tells the ground the vehicle is ready once every
peer's beat reached it. Then, when the ground has every vehicle's ready, every v2v link is up in both
directions, and no report of the first ticks is lost to a mesh still forming (Zenoh peers find each other
through the rendezvous, asynchronously). Everyone beats until the flight starts, so a beat lost while a link
was forming is sent again. Beats go around the radio model, which only ever sees reports. (On the sim plane a
vehicle hears only the ground, whose ticks are sent again until they are answered.)

A restarted vehicle (``--rejoin``) instead asks the ground where it was (the tick gate waits for the answer)
and :func:`rejoin_stretch` logs the ticks it was down: its airframe flew on without control while the process
was down, straight at constant speed (u = 0, no noise), in mode ``lost`` for a wingman (estimate = truth:
there was none), so the log has no gap.

It imports the plant's step, the sim messages, the codec's encoder, the host's readiness line, the bus
interface and the v2v exchange; never the brain, the tick gate, the ground or the command line.
"""

from __future__ import annotations

import numpy as np

from sitl_formation.host.procs import emit, ready_line
from sitl_formation.messages.codec import Encoder
from sitl_formation.messages.sim import TickDone, as_state
from sitl_formation.names import Mode
from sitl_formation.plant.model import plant_step
from sitl_formation.state import FloatArray
from sitl_formation.transport.bus import Bus
from vehicles.v2v import V2VLink

BEAT_EVERY_S = 0.1
"""Before the flight: wall seconds between two v2v HEARTBEATs."""
READY_EVERY_S = 0.5
"""Before the flight, once the mesh is up: wall seconds between two readies to the ground."""


class Handshake:
    """Vehicle ``sysid``'s beats on ``link`` and its ``ready`` message to the ground on ``bus``."""

    def __init__(self, sysid: int, link: V2VLink, encoder: Encoder, ready: bytes) -> None:
        self.sysid = sysid
        self.link = link
        self.encoder = encoder
        self.ready = ready

    def before_the_flight(
        self, bus: Bus | None, now: float, last_ready: float, last_beat: float
    ) -> tuple[float, float]:
        """One turn of the wait for the first tick, at wall time ``now``: a beat if one is due, and the ready
        if every peer was heard and one is due. The new (last_ready, last_beat); 0.0: never yet."""
        if now - last_beat >= BEAT_EVERY_S and self.link.bus is not None:
            self.link.beat(self.encoder.heartbeat(0))
            last_beat = now
        self.link.take()
        if self.link.mesh_up and now - last_ready >= READY_EVERY_S and bus is not None:
            if last_ready == 0.0:
                emit(ready_line("vehicle", self.sysid))  # for the launcher
            bus.publish("sim/ready", self.ready)
            last_ready = now
        return last_ready, last_beat


def rejoin_stretch(
    sysid: int, k_last: int, x_last: FloatArray, k_now: int, ts_s: float, mode: Mode | None
) -> tuple[list[TickDone], FloatArray]:
    """The ticks ``k_last + 1 .. k_now - 1`` a vehicle was down, flown straight on from ``x_last`` (its true
    state after tick ``k_last``) with u = 0 and no noise, as tick-done messages in ``mode``; and the state
    after the last of them, where the plant starts again."""
    x = np.asarray(x_last, dtype=float)
    rng = np.random.default_rng(0)  # unused: no noise
    out: list[TickDone] = []
    for k in range(k_last + 1, k_now):
        x_next = plant_step(x, np.zeros(2), ts_s, np.zeros(4), rng)
        out.append(
            TickDone(
                sysid=sysid,
                k=k,
                x=as_state(x),
                x_next=as_state(x_next),
                x_est=as_state(x),
                u=(0.0, 0.0),
                u_solver=(0.0, 0.0),
                solve_time_s=0.0,
                iterations=0,
                mode=mode,
            )
        )
        x = x_next
    return out, x
