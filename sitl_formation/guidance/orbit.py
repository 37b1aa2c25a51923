"""Orbits and guided flight: where a vehicle that flies to a point and circles it wants to be over the horizon.

Pure functions of arrays, frames as in :mod:`sitl_formation.plant.model` (positions [x north, y east] m,
courses clockwise from north in rad). :func:`orbit_course` is the vector field of a clockwise orbit about a
centre (Beard & McLain, eq. 10.13), which far from the circle points at its centre: so it both leads a vehicle
to a point and holds it on the circle there. :func:`orbit_positions` flies its streamlines from where the
vehicle is (a wingman that lost its leader orbits where it was); :func:`guided_positions` flies them with the
course turning at a bounded rate from the vehicle's heading, the leader's reference for a guided target (a
point-mass airframe cannot turn onto a course at once, and its NMPTC tracks positions it can reach).

It imports numpy and :mod:`sitl_formation.state`; nothing else of the package.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from sitl_formation.state import FloatArray, wrap_angle

ORBIT_GAIN = 4.0
"""``k`` of the orbit's vector field (:func:`orbit_course`): how sharply it turns onto the circle."""


def orbit_course(
    centre_m: FloatArray,
    radius_m: float,
    position_m: FloatArray,
    entry_course_rad: float,
    gain: float = ORBIT_GAIN,
) -> float:
    """The course (rad, from north towards east) a right-hand orbit asks for at ``position_m``.

    Away from the centre it is the vector field of Beard & McLain (*Small
    Unmanned Aircraft*, eq. 10.13) for a clockwise orbit, ``chi = b + pi/2 +
    atan(gain (d - R) / R)``, with ``b`` the bearing and ``d`` the distance of
    the position from the centre: the tangent on the circle (a right turn),
    outwards inside it, inwards outside it. That field winds ever tighter
    towards the centre, where an orbit begins (it is centred on where the
    vehicle was), so inside ``d < R / 2`` the course is blended towards
    ``entry_course_rad`` (the heading the vehicle had there) with the weight
    ``w = 3 s^2 - 2 s^3``, ``s = 2 d / R``: the vehicle flies out straight and
    turns smoothly onto the circle. Flown from the centre at speed ``V`` that
    entry turns at up to about ``2.5 V^2 / R`` (no path from the centre can join
    the circle below ``2 V^2 / R``), the circle itself at ``V^2 / R``; the gain
    of 4 and the blend out to ``R / 2`` keep the entry near that bound and on
    the circle within 1 % of ``R`` after about ``1.7 R / V`` (20 s for 300 m at 25 m/s).
    """
    dx = float(position_m[0] - centre_m[0])
    dy = float(position_m[1] - centre_m[1])
    d = float(np.hypot(dx, dy))
    field = float(np.arctan2(dy, dx)) + 0.5 * np.pi + float(np.arctan(gain * (d - radius_m) / radius_m))
    s = min(1.0, 2.0 * d / radius_m)
    w = s * s * (3.0 - 2.0 * s)
    off = wrap_angle(field - entry_course_rad)
    return entry_course_rad + w * off


def orbit_positions(
    centre_m: FloatArray,
    radius_m: float,
    position_m: FloatArray,
    speed_mps: float,
    horizon: int,
    ts: float,
    entry_course_rad: float,
    gain: float = ORBIT_GAIN,
) -> FloatArray:
    """Desired positions (N+1, 2) of a right-hand orbit, from where the vehicle is now.

    Row 0 is ``position_m`` (2,); each next row is ``speed_mps * ts`` further
    along the streamline of :func:`orbit_course` (midpoint steps), so a vehicle
    at the centre ``centre_m`` (2,) is led out onto the circle of ``radius_m``
    and one on it flies it clockwise seen from above, needing ``u2 = speed^2 /
    radius``. A pure function; the brain calls it every tick from where it is.
    """
    c = np.asarray(centre_m, dtype=np.float64)
    out = np.empty((horizon + 1, 2))
    out[0] = np.asarray(position_m, dtype=np.float64)
    step = speed_mps * ts
    for k in range(horizon):
        p = out[k]
        chi0 = orbit_course(c, radius_m, p, entry_course_rad, gain)
        mid = p + 0.5 * step * np.array([np.cos(chi0), np.sin(chi0)])
        chi = orbit_course(c, radius_m, mid, entry_course_rad, gain)
        out[k + 1, 0] = p[0] + step * np.cos(chi)
        out[k + 1, 1] = p[1] + step * np.sin(chi)
    return out


GUIDED_LATERAL_SHARE = 0.5
"""A guided leader's reference turns with at most this share of the lateral bound ``u_max_mps2[1]`` (its rate
``share u2max / V``), and orbits at a speed whose ``V^2 / R`` is within it: the rest is the NMPTC's to correct
with (the process noise, the wingmen's slots outside the turn)."""


def guided_motion(
    path_speed_mps: float, v_bounds_mps: tuple[float, float], u2_max_mps2: float, radius_m: float
) -> tuple[float, float]:
    """The speed and the largest turn rate of a guided flight to an orbit of ``radius_m``: the path's speed,
    less where the orbit's ``V^2 / R`` would pass :data:`GUIDED_LATERAL_SHARE` of the lateral bound (never
    below the lowest speed), and that share of the bound over the speed."""
    lo, hi = v_bounds_mps
    fastest = min(hi, float(np.sqrt(GUIDED_LATERAL_SHARE * u2_max_mps2 * radius_m)))
    speed = float(np.clip(path_speed_mps, lo, max(lo, fastest)))
    return speed, GUIDED_LATERAL_SHARE * u2_max_mps2 / speed


def guided_positions(
    centre_m: FloatArray,
    radius_m: float,
    position_m: FloatArray,
    course_rad: float,
    speed_mps: float,
    rate_max_rad_s: float,
    horizon: int,
    ts: float,
    gain: float = ORBIT_GAIN,
) -> FloatArray:
    """Desired positions (N+1, 2) of a vehicle at ``position_m`` on ``course_rad`` flying to ``centre_m`` and a
    clockwise orbit of ``radius_m`` about it, at ``speed_mps``.

    Row 0 is ``position_m``; each step the course turns towards :func:`orbit_course`'s at the current point
    (the entry blend at the centre uses the current course) by at most ``rate_max_rad_s * ts``, then the point
    moves ``speed_mps * ts`` along the mean of the old and new course. Far from the target that is a turn at
    the rate bound onto the bearing to it and a straight line; near, the field's turn onto the circle, whose
    rate ``V / R`` (and its entry's) the bound must allow to follow it exactly (``rate_max >= 2.5 V / R``).
    A pure function: the leader calls it every tick from its estimate.
    """
    c = np.asarray(centre_m, dtype=np.float64)
    return fly_courses(
        lambda k, p, chi: orbit_course(c, radius_m, p, chi, gain),
        position_m,
        course_rad,
        speed_mps,
        rate_max_rad_s,
        horizon,
        ts,
    )


def fly_courses(
    want: Callable[[int, FloatArray, float], float],
    position_m: FloatArray,
    course_rad: float,
    speed_mps: float,
    rate_max_rad_s: float,
    horizon: int,
    ts: float,
) -> FloatArray:
    """Positions (N+1, 2) flown from ``position_m`` on ``course_rad`` at ``speed_mps``, the course turning each
    step towards ``want(k, p, chi)`` (the course asked for at step ``k``, point ``p``, course ``chi``) by at
    most ``rate_max_rad_s * ts``, the point moving along the mean of the old and new course. Row 0 is
    ``position_m``."""
    out = np.empty((horizon + 1, 2))
    out[0] = np.asarray(position_m, dtype=np.float64)
    step, turn = speed_mps * ts, rate_max_rad_s * ts
    chi = float(course_rad)
    for k in range(horizon):
        p = out[k]
        new = chi + min(turn, max(-turn, wrap_angle(want(k, p, chi) - chi)))
        mean = chi + 0.5 * (new - chi)
        out[k + 1, 0] = p[0] + step * np.cos(mean)
        out[k + 1, 1] = p[1] + step * np.sin(mean)
        chi = new
    return out
