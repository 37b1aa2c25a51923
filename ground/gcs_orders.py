"""What a ground station's MAVLink asks of the leader, as orders: pure translation for the GCS bridge.

* flight modes (SET_MODE, MAV_CMD_DO_SET_MODE), by ArduPlane's custom-mode numbers: AUTO flies the mission
  uploaded (from the item it flew last), or the scenario's path if none is; GUIDED orbits where the leader is
  (as ArduPlane does on entering it) until a target comes; LOITER orbits where it is. :data:`FLOWN_MODES`;
* a guided target: SET_POSITION_TARGET_GLOBAL_INT, MAV_CMD_DO_REPOSITION (COMMAND_INT or COMMAND_LONG; param3
  the orbit's radius), and MISSION_ITEM(_INT) with ``current = 2`` (ArduPilot's "guided" item, which
  MAVProxy's ``guided`` sends);
* mission items (MISSION_ITEM_INT, MISSION_ITEM) to and from
  :class:`~sitl_formation.guidance.orders.MissionItem`: NAV_WAYPOINT (param2 the acceptance radius),
  NAV_LOITER_UNLIM (param3 the radius), NAV_LOITER_TIME (param1 the time, param3 the radius), DO_JUMP (param1
  the item, param2 the repeats, -1 for ever). Positions are global (latitude, longitude; the altitude is
  kept as given, and the 2-D plant does not fly it); a negative radius (an anticlockwise orbit) is refused:
  the leader orbits clockwise.

Each returns what it made, or a refusal: (the MAVLink result, the reason in words). It imports pymavlink,
the orders and the geodesy; no socket, no thread.
"""

from __future__ import annotations

import math
from typing import Any

from pymavlink.dialects.v20 import common as mavlink2

from sitl_formation.config.scenario import Home
from sitl_formation.guidance.orders import MissionItem, Order
from sitl_formation.messages.codec import PLANE_AUTO, PLANE_GUIDED, PLANE_LOITER
from sitl_formation.messages.geodesy import global_to_local, local_to_global

Refusal = tuple[int, str]
"""(MAV_RESULT or MAV_MISSION_RESULT, why in words)."""

FLOWN_MODES = {PLANE_AUTO: "AUTO", PLANE_GUIDED: "GUIDED", PLANE_LOITER: "LOITER"}
"""The ArduPlane custom modes a leader flies when a ground station sets them, by number."""

GLOBAL_FRAMES = frozenset(
    {
        mavlink2.MAV_FRAME_GLOBAL,
        mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT,
        mavlink2.MAV_FRAME_GLOBAL_INT,
        mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT,
        mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT,
        mavlink2.MAV_FRAME_GLOBAL_TERRAIN_ALT_INT,
    }
)
"""The frames a position may come in (latitude, longitude)."""

KINDS = {
    mavlink2.MAV_CMD_NAV_WAYPOINT: "waypoint",
    mavlink2.MAV_CMD_NAV_LOITER_UNLIM: "loiter_unlim",
    mavlink2.MAV_CMD_NAV_LOITER_TIME: "loiter_time",
    mavlink2.MAV_CMD_DO_JUMP: "jump",
}
"""The mission items flown, by MAV_CMD."""
COMMANDS = {kind: cmd for cmd, kind in KINDS.items()}
GUIDED_ITEM = 2
"""MISSION_ITEM(_INT).current of ArduPilot's guided target."""

_POSITION_IGNORED = mavlink2.POSITION_TARGET_TYPEMASK_X_IGNORE | mavlink2.POSITION_TARGET_TYPEMASK_Y_IGNORE


def mode_order(
    custom_mode: float, mission: tuple[MissionItem, ...], resume: int, leader_at: tuple[float, float] | None
) -> Order | Refusal:
    """The order a ground station's mode ``custom_mode`` (ArduPlane's number) gives the leader: AUTO its
    ``mission`` from item ``resume`` (the scenario's path without one), GUIDED an orbit where it is
    (``leader_at``, its latest estimate: without one, temporarily refused), LOITER an orbit where it is."""
    if not (math.isfinite(custom_mode) and custom_mode == int(custom_mode)) or int(custom_mode) not in FLOWN_MODES:
        names = ", ".join(f"{n} ({c})" for c, n in sorted(FLOWN_MODES.items()))
        return mavlink2.MAV_RESULT_DENIED, f"mode {custom_mode:g} is not flown here: {names}"
    mode = int(custom_mode)
    if mode == PLANE_AUTO:
        if not mission:
            return Order("path")
        return Order("mission", items=mission, start=resume if 0 <= resume < len(mission) else 0)
    if mode == PLANE_LOITER:
        return Order("loiter")
    if leader_at is None:
        return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED, "GUIDED: the leader's position is not known yet"
    return Order("guided", leader_at[0], leader_at[1])


def _finite_latlon(lat: float, lon: float) -> Refusal | None:
    if not (math.isfinite(lat) and math.isfinite(lon) and abs(lat) <= 90.0 and abs(lon) <= 180.0):
        return mavlink2.MAV_RESULT_DENIED, f"no position: latitude {lat:g}, longitude {lon:g}"
    return None


def guided_order(lat_deg: float, lon_deg: float, home: Home, radius_m: float = 0.0) -> Order | Refusal:
    """The guided order to a global position (an orbit of ``radius_m`` there; 0 or NaN: the default)."""
    bad = _finite_latlon(lat_deg, lon_deg)
    if bad is not None:
        return bad
    if math.isfinite(radius_m) and radius_m < 0.0:
        return (
            mavlink2.MAV_RESULT_DENIED,
            f"an orbit of radius {radius_m:g} m is anticlockwise: the leader orbits clockwise",
        )
    x, y = global_to_local(lat_deg, lon_deg, home.lat_deg, home.lon_deg)
    if math.isfinite(radius_m) and radius_m > 0.0:
        return Order("guided", x, y, loiter_radius_m=radius_m)
    return Order("guided", x, y)


def reposition_order(msg: Any, home: Home) -> Order | Refusal:
    """MAV_CMD_DO_REPOSITION (COMMAND_INT: x, y in 1e-7 degrees; COMMAND_LONG: param5, param6 in degrees)."""
    if msg.get_type() == "COMMAND_INT":
        if int(msg.frame) not in GLOBAL_FRAMES:
            return mavlink2.MAV_RESULT_DENIED, f"frame {int(msg.frame)} is not a global frame"
        lat, lon = int(msg.x) / 1e7, int(msg.y) / 1e7
    else:
        lat, lon = float(msg.param5), float(msg.param6)
    return guided_order(lat, lon, home, float(msg.param3))


def position_target_order(msg: Any, home: Home) -> Order | Refusal | None:
    """SET_POSITION_TARGET_GLOBAL_INT: a guided order, a refusal, or None when it sets no position (velocity or
    yaw only: nothing the point-mass leader takes)."""
    if int(msg.type_mask) & _POSITION_IGNORED:
        return None
    if int(msg.coordinate_frame) not in GLOBAL_FRAMES:
        return mavlink2.MAV_RESULT_DENIED, f"frame {int(msg.coordinate_frame)} is not a global frame"
    return guided_order(int(msg.lat_int) / 1e7, int(msg.lon_int) / 1e7, home)


def latlon_of(msg: Any) -> tuple[float, float]:
    """The latitude and longitude (degrees) of a MISSION_ITEM_INT (1e-7 degrees) or a MISSION_ITEM."""
    if msg.get_type() == "MISSION_ITEM_INT":
        return int(msg.x) / 1e7, int(msg.y) / 1e7
    return float(msg.x), float(msg.y)


def item_of(msg: Any, home: Home) -> MissionItem | Refusal:
    """The mission item of a MISSION_ITEM_INT or MISSION_ITEM, or (the MAV_MISSION_RESULT, why)."""
    kind = KINDS.get(int(msg.command))
    if kind is None:
        return mavlink2.MAV_MISSION_UNSUPPORTED, f"item {int(msg.seq)}: command {int(msg.command)} is not flown here"
    p1, p2, p3 = float(msg.param1), float(msg.param2), float(msg.param3)
    if kind == "jump":
        if not (math.isfinite(p1) and p1 == int(p1) and p1 >= 0):
            return mavlink2.MAV_MISSION_INVALID_PARAM1, f"item {int(msg.seq)}: DO_JUMP to {p1:g}, not an item"
        if not (math.isfinite(p2) and p2 == int(p2) and p2 >= -1):
            return mavlink2.MAV_MISSION_INVALID_PARAM2, f"item {int(msg.seq)}: DO_JUMP repeats {p2:g}, not -1 or more"
        return MissionItem("jump", jump_to=int(p1), repeat=int(p2))
    if int(msg.frame) not in GLOBAL_FRAMES:
        return mavlink2.MAV_MISSION_UNSUPPORTED_FRAME, f"item {int(msg.seq)}: frame {int(msg.frame)} is not global"
    lat, lon = latlon_of(msg)
    if _finite_latlon(lat, lon) is not None or (lat == 0.0 and lon == 0.0):
        return mavlink2.MAV_MISSION_INVALID_PARAM5_X, f"item {int(msg.seq)}: no position ({lat:g}, {lon:g})"
    radius = p2 if kind == "waypoint" else p3
    radius = radius if math.isfinite(radius) else 0.0
    if radius < 0.0:
        param = mavlink2.MAV_MISSION_INVALID_PARAM2 if kind == "waypoint" else mavlink2.MAV_MISSION_INVALID_PARAM3
        return param, f"item {int(msg.seq)}: radius {radius:g} m (an anticlockwise orbit is not flown)"
    if kind == "loiter_time" and not (math.isfinite(p1) and p1 >= 0.0):
        return mavlink2.MAV_MISSION_INVALID_PARAM1, f"item {int(msg.seq)}: loiter time {p1:g} s"
    x, y = global_to_local(lat, lon, home.lat_deg, home.lon_deg)
    return MissionItem(kind, x, y, radius_m=radius, time_s=p1 if kind == "loiter_time" else 0.0)  # type: ignore[arg-type]


def item_message(item: MissionItem, seq: int, home: Home, target: tuple[int, int], as_int: bool = True) -> Any:
    """The MISSION_ITEM_INT (or MISSION_ITEM) of ``item`` as item ``seq``, to ``target`` (system, component)."""
    cmd = COMMANDS[item.kind]
    if item.kind == "jump":
        frame, params, lat, lon = (
            mavlink2.MAV_FRAME_MISSION,
            (float(item.jump_to), float(item.repeat), 0.0, 0.0),
            0.0,
            0.0,
        )
    else:
        frame = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT if as_int else mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT
        lat, lon = local_to_global(item.x_m, item.y_m, home.lat_deg, home.lon_deg)
        if item.kind == "waypoint":
            params = (0.0, item.radius_m, 0.0, math.nan)
        else:
            params = (item.time_s, 0.0, item.radius_m, math.nan)
    if as_int:
        return mavlink2.MAVLink_mission_item_int_message(
            target[0], target[1], seq, frame, cmd, 0, 1, *params, round(lat * 1e7), round(lon * 1e7), 0.0
        )
    return mavlink2.MAVLink_mission_item_message(target[0], target[1], seq, frame, cmd, 0, 1, *params, lat, lon, 0.0)
