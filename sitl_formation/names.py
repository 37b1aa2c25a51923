"""The names every layer shares, defined once: solvers, vehicle roles, follow modes and the modes' codes.

Each is a ``Literal`` (checked by mypy) with the tuple of its values beside it, so that the scenario's
validation, the command line's choices, the brain, the logs and the ground read the same list. A follow
mode travels as a small integer (HEARTBEAT ``custom_mode``, the truth frames of a tlog): :data:`MODE_CODES`
is that one mapping. This module imports nothing of ``sitl_formation``, so that everything can import it.
"""

from __future__ import annotations

from typing import Final, Literal

Solver = Literal["newton", "costate"]
"""The NMPTC solvers: projected Newton with the exact Hessian, or the paper's costate gradient method."""
SOLVERS: Final[tuple[Solver, ...]] = ("newton", "costate")

Role = Literal["leader", "wingman"]
"""A vehicle's role in the formation."""
ROLES: Final[tuple[Role, ...]] = ("leader", "wingman")

Mode = Literal["comm", "radar", "lost"]
"""How a wingman follows its leader: on the shared plan (comm), on its radar track (radar), or neither (lost)."""
COMM: Final[Mode] = "comm"
RADAR: Final[Mode] = "radar"
LOST: Final[Mode] = "lost"
MODES: Final[tuple[Mode, ...]] = (COMM, RADAR, LOST)

MODE_CODES: Final[dict[Mode | None, int]] = {None: 0, COMM: 1, RADAR: 2, LOST: 3}
"""How a vehicle follows its leader, as HEARTBEAT.custom_mode and in truth frames (0: the leader, none)."""
MODES_BY_CODE: Final[dict[int, Mode | None]] = {v: k for k, v in MODE_CODES.items()}
"""The inverse of :data:`MODE_CODES`."""

TrackerModel = Literal["imm", "turn", "constant"]
"""A wingman's radar target model: an IMM of straight flight and a coordinated turn, the coordinated turn alone
(an estimated turn rate), or the paper's constant speed and heading (``u = 0`` in the design model)."""
TRACKER_MODELS: Final[tuple[TrackerModel, ...]] = ("imm", "turn", "constant")
