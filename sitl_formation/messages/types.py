"""What vehicles say to each other, as typed values.

The brain speaks in :class:`PeerReport`: a vehicle's EKF estimate and its NMPTC
plan (the paper, Sec. IV.B: a communicating vehicle must share its future states
or control policy). Values are rounded to float32 when a report is made, which is
what the MAVLink 2 wire carries, so a report means the same number in the
in-memory simulation and after a trip through the codec. Times are sim time in
integer milliseconds (MAVLink's ``time_boot_ms``).

It imports numpy only: no codec, no pymavlink, no transport.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from sitl_formation.names import MODE_CODES as MODE_CODES  # defined once there; re-exported for the wire types
from sitl_formation.names import MODES_BY_CODE as MODES_BY_CODE
from sitl_formation.names import Mode


@dataclass(frozen=True)
class PeerReport:
    """One vehicle's shared state at sim time ``time_ms``.

    ``x`` (4,) float32 is the sender's estimate [V, psi, x, y] at ``time_ms``;
    ``u_plan`` (N, 2) float32 the inputs it planned from then on (its first row
    is the command it applied at ``time_ms``). ``formation``: the leader's, once a
    ground station changed it: ``(version, ((sysid, forward, right), ...))``, every
    wingman's slot (m, float32), broadcast with each report so that a wingman that
    hears the leader takes it, and one that does not (the links down) keeps its slot.
    """

    sysid: int
    time_ms: int
    x: NDArray[np.float32]
    u_plan: NDArray[np.float32]
    formation: Formation | None = None

    @staticmethod
    def make(
        sysid: int,
        time_ms: int,
        x: NDArray[np.float64],
        u_plan: NDArray[np.float64],
        formation: Formation | None = None,
    ) -> PeerReport:
        """A report with its values rounded to float32, read-only."""
        xf = np.array(x, dtype=np.float32)
        uf = np.array(u_plan, dtype=np.float32)
        xf.setflags(write=False)
        uf.setflags(write=False)
        return PeerReport(sysid=int(sysid), time_ms=int(time_ms), x=xf, u_plan=uf, formation=rounded(formation))


Formation = tuple[int, tuple[tuple[int, float, float], ...]]
"""A leader's formation as it broadcasts it: its version (1, 2, ... for each change) and each wingman's
``(sysid, forward, right)`` slot, m in the leader's frame."""


def rounded(formation: Formation | None) -> Formation | None:
    """``formation`` with its slots as float32 carries them (what a wingman gets over the wire and in memory)."""
    if formation is None:
        return None
    version, slots = formation
    return int(version), tuple((int(s), float(np.float32(f)), float(np.float32(r))) for s, f, r in slots)


@dataclass(frozen=True)
class ModeChange:
    """A vehicle switched how it follows ``peer``: "comm" (shared data) or "radar" (its own tracker).

    "lost" means it has neither (no fresh report and no radar track).
    """

    time_ms: int
    sysid: int
    peer: int
    mode: Mode

    def text(self) -> str:
        """The STATUSTEXT line for this change, e.g. ``"2: leader 1 -> radar"``."""
        return f"{self.sysid}: leader {self.peer} -> {self.mode}"
