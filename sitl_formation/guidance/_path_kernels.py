"""numba kernel of the leader's reference path (:func:`sitl_formation.guidance.path.path_pose`).

The same arithmetic as the numpy formulation, operation for operation: the path
is a chain of segments ``(duration_s, turn_rate_rad_s)`` flown at speed ``v``;
from the pose ``(p0, h0)`` at a segment's start, after ``tau`` seconds::

    h = h0 + rate tau
    rate = 0 (|rate| < 1e-12):  p = p0 + (v tau) [cos h0, sin h0]
    otherwise, r = v / rate:    p = p0 + [r (sin h - sin h0), -r (cos h - cos h0)]

A time belongs to the first segment it falls before the end of; the last segment
extends for ever.

Imports numba (through :mod:`._jit`) and :mod:`.state` only: not :mod:`.guidance`, which imports this module lazily.
"""

from __future__ import annotations

import math

import numpy as np

from sitl_formation._jit import jit_numpy_errors as jit
from sitl_formation.state import STRAIGHT_RATE_RAD_S


@jit
def _arc(px, py, h0, v, rate, tau):  # type: ignore[no-untyped-def]
    """Pose ``(x, y, heading)`` after flying ``tau`` s from ``(px, py, h0)`` at ``v`` and turn rate ``rate``."""
    h = h0 + rate * tau
    if abs(rate) < STRAIGHT_RATE_RAD_S:
        dx = v * tau * math.cos(h0)
        dy = v * tau * math.sin(h0)
    else:
        r = v / rate
        dx = r * (math.sin(h) - math.sin(h0))
        dy = -r * (math.cos(h) - math.cos(h0))
    return px + dx, py + dy, h


@jit
def path_pose(t, speed, heading0, start_x, start_y, segments):  # type: ignore[no-untyped-def]
    """Positions (n, 2) and headings (n,) of the path at times ``t`` (n,); ``segments`` (S, 2)."""
    n = t.shape[0]
    pos = np.empty((n, 2))
    hdg = np.empty(n)
    remaining = np.ones(n, dtype=np.bool_)
    seg_t0 = 0.0
    px, py, h0 = start_x, start_y, heading0
    n_seg = segments.shape[0]
    for i in range(n_seg):
        dur = segments[i, 0]
        rate = segments[i, 1]
        last = i == n_seg - 1
        for j in range(n):
            if remaining[j] and (t[j] < seg_t0 + dur or last):
                pos[j, 0], pos[j, 1], hdg[j] = _arc(px, py, h0, speed, rate, t[j] - seg_t0)
                remaining[j] = False
        px, py, h0 = _arc(px, py, h0, speed, rate, dur)
        seg_t0 += dur
    return pos, hdg
