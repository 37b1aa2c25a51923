"""Guidance: the leader's reference path, formation slots, desired outputs over the horizon.

Everything here is a pure function of arrays (paper Sec. IV.A). Frames as in
:mod:`sitl_formation.plant.model`: positions [x north, y east] in metres, headings
clockwise from north in radians.

* The leader flies a reference path made of segments of constant speed and
  constant turn rate (0 = level flight; the paper: level flight, a steady turn,
  level flight). The last segment extends for ever.
* A wingman's slot is ``(forward, right)`` metres in the leader's frame; its
  desired output ``y_d`` over the horizon is the slot around the leader's
  predicted trajectory.
* A peer's predicted trajectory comes either from its shared estimate and plan
  (communication-based, Sec. IV.B, :func:`predict_from_plan`) or from the
  tracker's estimate flown on at constant speed and heading (sensor-based,
  Sec. IV.C step 4, :func:`sitl_formation.estimation.ekf.predict_constant`).

It imports numpy, the model and :mod:`.state` (and its kernels on first use): nothing that does I/O, and
nothing of transport, analysis or the command line.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from numpy.typing import NDArray

from sitl_formation._jit import kernel_array
from sitl_formation.plant.model import rollout
from sitl_formation.state import IPSI, IX, IY, NU, STRAIGHT_RATE_RAD_S, FloatArray


def path_pose(
    t_s: FloatArray,
    speed_mps: float,
    heading0_rad: float,
    start_m: tuple[float, float],
    segments: Sequence[tuple[float, float]],
) -> tuple[FloatArray, FloatArray]:
    """Position (n, 2) and heading (n,) of the reference path at times ``t_s`` (n,).

    ``segments`` are ``(duration_s, turn_rate_rad_s)``; the path starts at
    ``start_m`` with heading ``heading0_rad`` at t = 0 and flies at ``speed_mps``.
    A steady turn at rate ``w`` follows the arc of radius ``speed / |w|``: from the
    pose ``(p0, h0)`` at a segment's start, after ``tau`` seconds, ``h = h0 + w tau``
    and ``p = p0 + (V/w) [sin h - sin h0, -(cos h - cos h0)]`` (``p0 + V tau [cos h0,
    sin h0]`` for ``w = 0``). A time belongs to the first segment it falls before
    the end of; the last segment extends for ever. (The arithmetic runs in the
    numba kernel :func:`sitl_formation.guidance._path_kernels.path_pose`, imported on
    first use so that importing this module does not load numba.)
    """
    from sitl_formation.guidance import _path_kernels as gk

    t = kernel_array(np.reshape(t_s, -1))
    segs = kernel_array(np.reshape(np.asarray(segments, dtype=np.float64), (-1, 2)))
    x0, y0 = start_m
    pos: FloatArray
    hdg: FloatArray
    pos, hdg = gk.path_pose(t, float(speed_mps), float(heading0_rad), float(x0), float(y0), segs)
    return pos, hdg


def path_pose_many(
    t_s: FloatArray,
    speed_mps: float,
    heading0_rad: float,
    start_m: tuple[float, float],
    segments: Sequence[tuple[float, float]],
) -> tuple[FloatArray, FloatArray]:
    """:func:`path_pose` in numpy, a segment at a time over all times: for a whole flight's times at once.

    The same arithmetic (equal to rounding, tested); it needs no numba, so a process that only writes a
    flight's report (the ground) never starts numba's compiler for it (~0.45 s of CPU in the middle of a
    flight). The brain, at 51 times a tick, calls :func:`path_pose`.
    """
    t = np.asarray(t_s, dtype=np.float64).reshape(-1)
    pos = np.empty((t.size, 2))
    hdg = np.empty(t.size)
    seg_t0 = 0.0
    px, py = (float(v) for v in start_m)
    h0 = float(heading0_rad)
    v = float(speed_mps)
    remaining = np.ones(t.size, dtype=bool)

    def arc(tau: FloatArray, rate: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        h = h0 + rate * tau
        if abs(rate) < STRAIGHT_RATE_RAD_S:
            dx, dy = v * tau * np.cos(h0), v * tau * np.sin(h0)
        else:
            r = v / rate
            dx, dy = r * (np.sin(h) - np.sin(h0)), -r * (np.cos(h) - np.cos(h0))
        return px + dx, py + dy, h

    for i, (dur, rate) in enumerate(segments):
        mask = remaining & ((t < seg_t0 + dur) | (i == len(segments) - 1))
        pos[mask, 0], pos[mask, 1], hdg[mask] = arc(t[mask] - seg_t0, float(rate))
        remaining &= ~mask
        ex, ey, eh = arc(np.array([float(dur)]), float(rate))
        px, py, h0 = float(ex[0]), float(ey[0]), float(eh[0])
        seg_t0 += dur
    return pos, hdg


def horizon_times(t0_s: float, horizon: int, ts: float) -> FloatArray:
    """Times t0 + k Ts for k = 0..N, shape (N+1,)."""
    return t0_s + ts * np.arange(horizon + 1, dtype=np.float64)


def slot_positions(leader_traj: FloatArray, slot_m: tuple[float, float]) -> FloatArray:
    """Desired wingman positions (n, 2) for a leader trajectory (n, 4) and slot (forward, right) m.

    ``p_d = p_L + forward * [cos psi_L, sin psi_L] + right * [-sin psi_L, cos psi_L]``.
    """
    fwd, right = slot_m
    c = np.cos(leader_traj[:, IPSI])
    s = np.sin(leader_traj[:, IPSI])
    out = np.empty((leader_traj.shape[0], 2))
    out[:, 0] = leader_traj[:, IX] + fwd * c - right * s
    out[:, 1] = leader_traj[:, IY] + fwd * s + right * c
    return out


def slots_positions(leader_traj: FloatArray, slots_m: FloatArray) -> FloatArray:
    """Positions (n, 2) of slot ``slots_m[i]`` (forward, right) in the frame of ``leader_traj[i]`` (n, 4): the
    slot of each instant (:func:`slot_positions` with one slot for all)."""
    lead = np.asarray(leader_traj, dtype=np.float64)
    s = np.asarray(slots_m, dtype=np.float64)
    c, sn = np.cos(lead[:, IPSI]), np.sin(lead[:, IPSI])
    out = np.empty((lead.shape[0], 2))
    out[:, 0] = lead[:, IX] + s[:, 0] * c - s[:, 1] * sn
    out[:, 1] = lead[:, IY] + s[:, 0] * sn + s[:, 1] * c
    return out


def slot_position(leader_state: FloatArray, slot_m: tuple[float, float]) -> FloatArray:
    """The slot (2,) around one leader state (4,)."""
    out: FloatArray = slot_positions(leader_state[None, :], slot_m)[0]
    return out


def predict_from_plan(x_msg: FloatArray, u_plan: FloatArray, age_steps: int, horizon: int, ts: float) -> FloatArray:
    """A peer's predicted states (N+1, 4) from now on, from its shared estimate and plan.

    ``x_msg`` (4,) is the peer's estimate at the time it sent its message and
    ``u_plan`` (M, 2) the inputs it planned from then on; ``age_steps`` >= 0 is
    how many samples ago that was. The design model f_d is rolled forward from
    the message; past the plan's end its last input is held, so a steady turn
    stays a turn.
    """
    total = age_steps + horizon
    m = u_plan.shape[0]
    u = np.empty((total, NU))
    take = min(m, total)
    u[:take] = u_plan[:take]
    u[take:] = u_plan[m - 1] if m else 0.0
    return rollout(np.asarray(x_msg, dtype=float), u, ts)[age_steps:]


def predict_from_plans(
    x_msgs: Sequence[NDArray[np.floating[Any]]],
    u_plans: Sequence[NDArray[np.floating[Any]]],
    age_steps: Sequence[int],
    horizon: int,
    ts: float,
) -> FloatArray:
    """:func:`predict_from_plan` of several peers in one kernel call: (M, N+1, 4), equal to theirs to the bit.

    A wingman predicts every peer it hears each tick; one call instead of M saves the Python of M.
    """
    from sitl_formation.plant import _model_kernels as mk

    m = len(x_msgs)
    sizes = [p.shape[0] for p in u_plans]
    if m and min(sizes) == max(sizes) > 0:  # the usual case: every plan over the same horizon
        plans = np.array(u_plans, dtype=np.float64)
    else:
        plans = np.zeros((m, max(max(sizes, default=0), 1), NU))
        for i, p in enumerate(u_plans):
            plans[i, : p.shape[0]] = p
    x0s = np.array(x_msgs, dtype=np.float64).reshape(m, 4)
    lengths = np.array(sizes, dtype=np.int64)
    ages = np.array(age_steps, dtype=np.int64)
    if (ages < 0).any():
        raise ValueError(f"age_steps must be >= 0, got {list(age_steps)}")
    out: FloatArray = mk.predict_plans(x0s, plans, lengths, ages, int(horizon), float(ts))
    return out
