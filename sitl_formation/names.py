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

OrderKind = Literal["path", "guided", "loiter", "mission", "formation", "slot"]
"""What a vehicle is told (:class:`sitl_formation.guidance.orders.Order`): the leader to fly its scripted path,
to a guided target and its orbit, an orbit where it is, or a mission, or to give its wingmen a new formation;
a wingman to fly another slot."""
ORDER_KINDS: Final[tuple[OrderKind, ...]] = ("path", "guided", "loiter", "mission", "formation", "slot")
FLIGHT_ORDER_KINDS: Final[tuple[OrderKind, ...]] = ("path", "guided", "loiter", "mission")
"""The orders that set the leader's own flight (``formation`` it broadcasts; ``slot`` is a wingman's)."""

MissionKind = Literal["waypoint", "loiter_unlim", "loiter_time", "jump"]
"""A mission item (:class:`sitl_formation.guidance.orders.MissionItem`): MAVLink's NAV_WAYPOINT,
NAV_LOITER_UNLIM, NAV_LOITER_TIME and DO_JUMP."""
MISSION_KINDS: Final[tuple[MissionKind, ...]] = ("waypoint", "loiter_unlim", "loiter_time", "jump")

LEADER_MODE_CODES: Final[dict[str, int]] = {"path": 0, "mission": 0, "guided": 4, "loiter": 5}
"""The leader's flight mode as HEARTBEAT.custom_mode's code (:data:`MODE_CODES` goes on with them): AUTO for the
scripted path and a mission alike (a ground station's AUTO flies the stored mission, and the scenario's path is
the mission a leader has until one is uploaded), GUIDED, LOITER."""
