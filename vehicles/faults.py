"""The vehicle's link faults: the scenario's, due by sim time, and the runtime commands a tick carries.

:class:`LinkFaults` applies, at each tick, the scenario's faults due by then to this vehicle's copy of the
radio model (the same faults at the same ticks as every other vehicle's copy, and as ``simulate``'s), then
the tick's runtime commands: a soft one to the radio model, a hard one (``link kill --hard`` / ``restore
--hard``) of this vehicle to its v2v transport (:class:`~vehicles.v2v.V2VLink`). A command the radio
model cannot take changes nothing and is counted (:attr:`LinkFaults.refused`).

It imports the scenario's fault type, the sim messages' link command, the radio model, and the v2v
exchange it closes and opens; never a bus of its own, the tick gate, the brain or the plant.
"""

from __future__ import annotations

import sys
from collections.abc import Sequence

from sitl_formation.config.scenario import LinkFault
from sitl_formation.messages.sim import LinkCommand
from sitl_formation.transport.radio import RadioModel
from vehicles.v2v import V2VLink


class LinkFaults:
    """Vehicle ``sysid``'s faults: the scenario's ``faults`` (any order) on ``radio``, ticks of ``tick_ms``."""

    def __init__(self, sysid: int, faults: Sequence[LinkFault], radio: RadioModel, tick_ms: int) -> None:
        self.sysid = sysid
        self.radio = radio
        self.tick_ms = tick_ms
        self.schedule = sorted(faults, key=lambda f: f.at_s)
        self.next = 0  # the first of the schedule not applied yet
        self.refused = 0  # runtime commands that changed nothing

    def apply(self, t_ms: int, runtime: Sequence[LinkCommand], link: V2VLink) -> None:
        """The scenario's faults due by ``t_ms``, then the tick's ``runtime`` commands, in order."""
        while self.next < len(self.schedule) and int(round(self.schedule[self.next].at_s * 1000.0)) <= t_ms:
            f = self.schedule[self.next]
            self.radio.apply(f.action, f.from_sysid, f.to_sysid, f.loss, f.latency_s)
            self.next += 1
        for cmd in runtime:
            if cmd.action == "formation":  # the leader's (an order in the same tick): nothing of the links
                continue
            try:
                if cmd.hard:
                    if cmd.sysids is None or self.sysid in cmd.sysids:
                        if cmd.action == "kill":
                            link.kill()
                        else:
                            link.reopen(t_ms // self.tick_ms)
                else:
                    self.radio.apply(cmd.action, cmd.src, cmd.dst, cmd.loss or 0.0, cmd.latency_s or 0.0)
            except (TypeError, ValueError) as e:  # a bad command changes nothing
                self.refused += 1
                print(f"vehicle {self.sysid}: link command {cmd!r} ignored: {e}", file=sys.stderr, flush=True)
