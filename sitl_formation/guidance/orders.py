"""A leader's orders, and the mission it flies: what a ground station (or a scenario's ``[[commands]]``) tells the
leader, and where each order wants it over the horizon.

An :class:`Order` is one of

* ``path``: the scenario's scripted path, where it is now (the default, and the paper's);
* ``guided``: fly to ``(x_m, y_m)`` and orbit it clockwise at ``loiter_radius_m`` (MAVLink
  SET_POSITION_TARGET_GLOBAL_INT, MAV_CMD_DO_REPOSITION, mode GUIDED);
* ``loiter``: orbit clockwise at ``loiter_radius_m`` where it is, the circle starting on its course (mode
  LOITER);
* ``mission``: fly ``items`` from item ``start`` (the MAVLink mission protocol, mode AUTO);
* ``formation``: the leader broadcasts ``slots`` (each wingman's ``(sysid, forward, right)``) with its reports
  from now on; a wingman that hears it flies its slot in it (``sitl-formation formation set``, PARAM_SET of the
  leader's FORM_PATTERN / FORM_SPACING);
* ``slot``: to a wingman, the one order it takes: fly ``slot_m`` (forward, right of the leader, m) from now on
  (PARAM_SET of its FORM_SLOT_FWD / FORM_SLOT_RGT).

A mission is a tuple of :class:`MissionItem`: ``waypoint`` (flown through: reached within ``radius_m``, or
once past the line across the leg at the waypoint, as ArduPlane's), ``loiter_unlim`` (orbit for ever),
``loiter_time`` (orbit for ``time_s`` once on the circle) and ``jump`` (to item ``jump_to``, ``repeat`` times;
-1 for ever: MAV_CMD_DO_JUMP). After its last item the leader orbits the last point it flew to. Where it is in
its mission is a :class:`Progress`, advanced by :func:`mission_advance`; :func:`mission_positions` is the
reference the NMPTC tracks, the same flight rolled out over the horizon (the items it would reach on the way
are taken as it reaches them).

Pure functions and frozen values; positions [x north, y east] m, courses clockwise from north (rad). It imports
numpy, :mod:`sitl_formation.names`, :mod:`sitl_formation.state` and :mod:`.orbit`.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from dataclasses import dataclass

import numpy as np

from sitl_formation.guidance.orbit import fly_courses, orbit_course
from sitl_formation.names import MISSION_KINDS, MissionKind, OrderKind
from sitl_formation.state import FloatArray

LOITER_RADIUS_M = 200.0
"""The radius of an orbit (guided target, loiter, mission loiter) unless the order says another."""
WAYPOINT_RADIUS_M = 50.0
"""A waypoint is reached within this distance unless its item says another (MAVLink NAV_WAYPOINT param2)."""
LOITER_ARRIVED = 1.1
"""A ``loiter_time`` item's time counts from when the leader is within this many radii of its centre."""
MAX_MISSION_ITEMS = 100
"""The longest mission a leader takes (what one tick carries in one datagram)."""


@dataclass(frozen=True)
class MissionItem:
    """One item of a mission (module doc): a point and what to do there, or a jump."""

    kind: MissionKind
    x_m: float = 0.0
    y_m: float = 0.0
    radius_m: float = 0.0
    """A waypoint's acceptance radius (0: :data:`WAYPOINT_RADIUS_M`); a loiter's orbit (0: :data:`LOITER_RADIUS_M`)."""
    time_s: float = 0.0
    jump_to: int = 0
    repeat: int = 0

    @property
    def nav(self) -> bool:
        """Whether it is a place to fly to (every kind but ``jump``)."""
        return self.kind != "jump"

    @property
    def radius(self) -> float:
        """The radius it is flown with (its own, or the kind's default)."""
        if self.radius_m > 0.0:
            return self.radius_m
        return WAYPOINT_RADIUS_M if self.kind == "waypoint" else LOITER_RADIUS_M


@dataclass(frozen=True)
class Order:
    """An order to a vehicle (module doc). ``loiter_radius_m`` serves ``guided`` and ``loiter``; ``items`` and
    ``start`` a ``mission``; ``slot_m`` a ``slot``; ``slots`` a ``formation``."""

    command: OrderKind
    x_m: float = 0.0
    y_m: float = 0.0
    loiter_radius_m: float = LOITER_RADIUS_M
    items: tuple[MissionItem, ...] = ()
    start: int = 0
    slot_m: tuple[float, float] = (0.0, 0.0)
    slots: tuple[tuple[int, float, float], ...] = ()


def least_radius(v_low_mps: float, u2_max_mps2: float) -> float:
    """The smallest orbit a vehicle can hold: at its lowest speed, ``v_low^2 / R`` within the lateral bound."""
    return v_low_mps * v_low_mps / u2_max_mps2


def order_problem(order: Order, v_low_mps: float, u2_max_mps2: float, pos_max_m: float) -> tuple[str, str] | None:
    """The first thing wrong with ``order`` for a leader of lowest speed ``v_low_mps`` and lateral bound
    ``u2_max_mps2``, positions within ``pos_max_m`` of home: (the field, the problem in words), or None."""
    least = least_radius(v_low_mps, u2_max_mps2)
    if order.command == "slot":
        fwd, right = order.slot_m
        if not all(math.isfinite(v) and abs(v) <= pos_max_m for v in order.slot_m):
            return "slot_m", f"must be finite and within +-{pos_max_m:g} m, got ({fwd:g}, {right:g})"
        if (fwd, right) == (0.0, 0.0):
            return "slot_m", "(0, 0) is the leader's own position"
        return None
    if order.command == "formation":
        if not order.slots:
            return "slots", "a formation gives each wingman its slot, got none"
        seen: set[int] = set()
        for i, (sysid, fwd, right) in enumerate(order.slots):
            if sysid in seen:
                return f"slots[{i}]", f"a second slot for wingman {sysid}"
            seen.add(sysid)
            if not all(math.isfinite(v) and abs(v) <= pos_max_m for v in (fwd, right)) or (fwd, right) == (0.0, 0.0):
                return f"slots[{i}]", f"({fwd:g}, {right:g}) is no slot"
        return None
    if order.command in ("guided", "loiter"):
        if order.command == "guided":
            for key, value in (("x_m", order.x_m), ("y_m", order.y_m)):
                if not (math.isfinite(value) and abs(value) <= pos_max_m):
                    return key, f"must be within +-{pos_max_m:g} m of home, got {value:g}"
        if not (math.isfinite(order.loiter_radius_m) and order.loiter_radius_m >= least):
            return "loiter_radius_m", (
                f"must be at least v_bounds_mps[0]^2 / u_max_mps2[1] = {least:g} m (an orbit at the lowest speed "
                f"within the lateral bound), got {order.loiter_radius_m:g}"
            )
        return None
    if order.command != "mission":
        return None
    items = order.items
    if not items or len(items) > MAX_MISSION_ITEMS:
        return "items", f"a mission has 1 to {MAX_MISSION_ITEMS} items, got {len(items)}"
    if not any(it.nav for it in items):
        return "items", "a mission needs a place to fly to (a waypoint or a loiter), not only jumps"
    if not 0 <= order.start < len(items):
        return "start", f"must be an item of the mission, 0 to {len(items) - 1}, got {order.start}"
    for i, it in enumerate(items):
        problem = item_problem(it, len(items), items, least, pos_max_m)
        if problem is not None:
            return f"items[{i}].{problem[0]}", problem[1]
    return None


def item_problem(
    item: MissionItem, n: int, items: Sequence[MissionItem], least_m: float, pos_max_m: float
) -> tuple[str, str] | None:
    """The first thing wrong with one item of a mission of ``n`` ``items``: (its field, the problem), or None."""
    if item.kind not in MISSION_KINDS:
        return "kind", f"must be one of {' | '.join(repr(k) for k in MISSION_KINDS)}, got {item.kind!r}"
    if item.kind == "jump":
        if not 0 <= item.jump_to < n:
            return "jump_to", f"must be an item of the mission, 0 to {n - 1}, got {item.jump_to}"
        if not items[item.jump_to].nav:
            return "jump_to", f"item {item.jump_to} is a jump: a jump goes to a place to fly to"
        if item.repeat < -1:
            return "repeat", f"must be -1 (for ever) or a count >= 0, got {item.repeat}"
        return None
    for key, value in (("x_m", item.x_m), ("y_m", item.y_m)):
        if not (math.isfinite(value) and abs(value) <= pos_max_m):
            return key, f"must be within +-{pos_max_m:g} m of home, got {value:g}"
    if not (math.isfinite(item.radius_m) and item.radius_m >= 0.0):
        return "radius_m", f"must be >= 0 (0: the default), got {item.radius_m:g}"
    if item.kind != "waypoint" and item.radius < least_m:
        return "radius_m", f"an orbit must be at least {least_m:g} m (v_low^2 / u2 max), got {item.radius:g}"
    if item.kind == "loiter_time" and not (math.isfinite(item.time_s) and item.time_s >= 0.0):
        return "time_s", f"must be >= 0 s, got {item.time_s:g}"
    return None


# --------------------------------------------------------------------------- the mission flown


@dataclass(frozen=True)
class Progress:
    """Where a leader is in its mission: the item flown to (``seq``, a place; ``len(items)`` once done), where
    the leg to it began, the jumps each item has made, and since when (sim s) it orbits a ``loiter_time``."""

    seq: int
    leg_from: tuple[float, float]
    jumps: tuple[int, ...]
    loiter_since_s: float | None = None

    def done(self, items: Sequence[MissionItem]) -> bool:
        return self.seq >= len(items)


def _resolve(items: Sequence[MissionItem], seq: int, jumps: tuple[int, ...]) -> tuple[int, tuple[int, ...]]:
    """From item ``seq`` to the next place to fly to, taking the jumps on the way (each at most once a call: a
    jump goes to a place)."""
    counts = list(jumps)
    while seq < len(items) and not items[seq].nav:
        it = items[seq]
        if it.repeat < 0 or counts[seq] < it.repeat:
            counts[seq] += 1
            seq = it.jump_to
        else:
            seq += 1
    return seq, tuple(counts)


def mission_start(items: Sequence[MissionItem], start: int, position_m: FloatArray) -> Progress:
    """The progress of a mission begun at item ``start`` from ``position_m``."""
    seq, jumps = _resolve(items, start, (0,) * len(items))
    return Progress(seq, (float(position_m[0]), float(position_m[1])), jumps)


def _last_place(items: Sequence[MissionItem], progress: Progress) -> MissionItem:
    """The place a finished mission orbits: its last place flown to (the last place of the list, if none)."""
    flown = [it for it in items[: progress.seq] if it.nav] or [it for it in items if it.nav]
    return flown[-1]


def _reached(item: MissionItem, leg_from: tuple[float, float], p: FloatArray) -> bool:
    dx, dy = float(p[0]) - item.x_m, float(p[1]) - item.y_m
    if dx * dx + dy * dy <= item.radius * item.radius:
        return True
    lx, ly = item.x_m - leg_from[0], item.y_m - leg_from[1]
    return (lx != 0.0 or ly != 0.0) and dx * lx + dy * ly > 0.0  # past the line across the leg at the waypoint


def mission_advance(
    items: Sequence[MissionItem], progress: Progress, position_m: FloatArray, t_s: float
) -> tuple[Progress, tuple[int, ...]]:
    """The progress once the leader is at ``position_m`` at sim time ``t_s``, and the items it completed there
    (a waypoint passed, a ``loiter_time`` flown; in order)."""
    done: list[int] = []
    p = np.asarray(position_m, dtype=np.float64)
    for _ in range(len(items) + 1):  # each round completes one item (an item passed at once: a waypoint on it)
        if progress.done(items):
            break
        it = items[progress.seq]
        if it.kind == "waypoint":
            if not _reached(it, progress.leg_from, p):
                break
        elif it.kind == "loiter_time":
            since = progress.loiter_since_s
            if since is None:
                if math.hypot(float(p[0]) - it.x_m, float(p[1]) - it.y_m) > LOITER_ARRIVED * it.radius:
                    break
                progress = Progress(progress.seq, progress.leg_from, progress.jumps, t_s)
                since = t_s
            if t_s - since < it.time_s:
                break
        else:  # loiter_unlim: for ever
            break
        done.append(progress.seq)
        seq, jumps = _resolve(items, progress.seq + 1, progress.jumps)
        progress = Progress(seq, (it.x_m, it.y_m), jumps)
    return progress, tuple(done)


def mission_target(items: Sequence[MissionItem], progress: Progress) -> tuple[bool, FloatArray, float]:
    """What the leader flies now: (whether it orbits, the point, the radius). A waypoint is flown straight at;
    a loiter item, and a finished mission's last place, orbited."""
    if progress.done(items):
        it = _last_place(items, progress)
        radius = it.radius if it.kind != "waypoint" else LOITER_RADIUS_M
        return True, np.array([it.x_m, it.y_m]), radius
    it = items[progress.seq]
    return it.kind != "waypoint", np.array([it.x_m, it.y_m]), it.radius


def mission_speed_radius(items: Sequence[MissionItem]) -> float:
    """The tightest orbit a mission flies (its speed is set for it: :func:`~.orbit.guided_motion`)."""
    orbits = [it.radius for it in items if it.nav and it.kind != "waypoint"]
    return min([LOITER_RADIUS_M, *orbits])


def mission_positions(
    items: Sequence[MissionItem],
    progress: Progress,
    position_m: FloatArray,
    course_rad: float,
    speed_mps: float,
    rate_max_rad_s: float,
    horizon: int,
    ts: float,
    t_s: float,
) -> FloatArray:
    """Desired positions (N+1, 2) of a leader at ``position_m`` on ``course_rad`` at sim time ``t_s`` flying
    its mission from ``progress``: at a waypoint straight (the course turning at most at ``rate_max_rad_s``),
    about a loiter clockwise on the orbit's field (:func:`~.orbit.orbit_course`); the items it reaches on
    the way are taken there (:func:`mission_advance`) as the leader would take them."""
    state = [progress]

    def want(k: int, p: FloatArray, chi: float) -> float:
        if k > 0:
            state[0], _ = mission_advance(items, state[0], p, t_s + k * ts)
        orbit, centre, radius = mission_target(items, state[0])
        if orbit:
            return orbit_course(centre, radius, p, chi)
        return math.atan2(float(centre[1] - p[1]), float(centre[0] - p[0]))

    return fly_courses(want, position_m, course_rad, speed_mps, rate_max_rad_s, horizon, ts)


def loiter_centre(position_m: FloatArray, course_rad: float, radius_m: float) -> FloatArray:
    """The centre of a clockwise orbit of ``radius_m`` that a vehicle at ``position_m`` on ``course_rad`` is on
    already (on its right)."""
    p = np.asarray(position_m, dtype=np.float64)
    return np.array([p[0] - radius_m * math.sin(course_rad), p[1] + radius_m * math.cos(course_rad)])


def assign_slots(
    current: Mapping[int, tuple[float, float]], slots: Sequence[tuple[float, float]]
) -> tuple[tuple[int, float, float], ...]:
    """The ``slots`` of a new formation given to the wingmen of ``current`` (sysid -> slot), each the one that
    moves them least in all (the assignment of least summed squared distance, :func:`least_cost_assignment`): a
    change of shape, not a reshuffle. In sysid order. ValueError if the numbers differ."""
    ids = sorted(current)
    if len(slots) != len(ids):
        raise ValueError(f"{len(slots)} slots for {len(ids)} wingmen")
    old = np.array([current[s] for s in ids], dtype=np.float64).reshape(-1, 2)
    new = np.array(slots, dtype=np.float64).reshape(-1, 2)
    cols = least_cost_assignment(((old[:, None, :] - new[None, :, :]) ** 2).sum(axis=2))
    return tuple((ids[r], float(new[c, 0]), float(new[c, 1])) for r, c in enumerate(cols))


def least_cost_assignment(cost: FloatArray) -> list[int]:
    """The column of each row of the square ``cost`` (n, n) that makes the summed cost least: the Hungarian
    method with potentials, O(n^3) (Kuhn-Munkres as Jonker and Volgenant write it; what scipy's
    ``linear_sum_assignment`` returns, without scipy, which a vehicle process does not load)."""
    c = np.asarray(cost, dtype=np.float64)
    n = c.shape[0]
    u, v = np.zeros(n + 1), np.zeros(n + 1)
    p = [0] * (n + 1)  # p[j]: the row matched to column j (1-based; 0: none)
    way = [0] * (n + 1)
    for i in range(1, n + 1):
        p[0], j0 = i, 0
        minv = np.full(n + 1, np.inf)
        used = np.zeros(n + 1, dtype=bool)
        while True:
            used[j0] = True
            i0 = p[j0]
            free = ~used[1:]
            cur = c[i0 - 1] - u[i0] - v[1:]
            better = free & (cur < minv[1:])
            minv[1:][better] = cur[better]
            for j in np.nonzero(better)[0].tolist():
                way[j + 1] = j0
            masked = np.where(free, minv[1:], np.inf)
            j1 = int(np.argmin(masked)) + 1
            delta = masked[j1 - 1]
            for j in range(n + 1):
                if used[j]:
                    u[p[j]] += delta
                    v[j] -= delta
                else:
                    minv[j] -= delta
            j0 = j1
            if p[j0] == 0:
                break
        while j0:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
    out = [0] * n
    for j in range(1, n + 1):
        out[p[j] - 1] = j - 1
    return out
