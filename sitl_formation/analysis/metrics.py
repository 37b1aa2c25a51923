"""Closed-loop figures of a flight: costs, formation errors, solver effort; the summary.json.

All of it is judged on true states. The closed-loop cost of a vehicle is the sum
over the flight of the stage cost of eq. (3), ``L = 1/2 ytil' Q ytil + 1/2 u' R u``,
with ``ytil`` the gap between where it should have been (the leader: its reference
path; a wingman: its slot around the true leader) and where it truly was, and
``u`` the command applied. The formation error of a wingman is the distance from
its true position to its slot around the true leader; its figures are taken over
``t >= join_up_s`` (after the join-up from random starts) and split by the mode
the wingman was in toward its leader.

The join-up and the failure split the cost (:func:`cost_phases`). The join-up
ends at the first tick at which every wingman is within :data:`JOIN_UP_TOL_M`
(5 m, the GPS noise's 1 sigma per axis) of its slot, on true states; a flight in
which that never happens has no end of join-up (``None``: all of it is join-up).
The cost of the join-up is the fleet's stage cost over the ticks before its end.
The failure is the flight's first link kill (of any link, soft or hard), or a
time the caller gives (the communication-based twin has no failure of its own:
it is split at its sensor-based flight's); the cost from the failure on is the
fleet's over the ticks at or after it.

It imports the record, the names and the state module (numpy only); never numba, a transport, a process or the command line.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from sitl_formation.names import COMM, RADAR
from sitl_formation.sim.record import FlightRecord, desired_positions
from sitl_formation.state import IX, IY, FloatArray

JOIN_UP_S = 20.0
JOIN_UP_TOL_M = 5.0
"""The join-up ends when every wingman is first this close to its slot (m)."""


def stage_costs(record: FlightRecord, sysid: int) -> FloatArray:
    """Stage cost of eq. (3) per tick (n,) for ``sysid``, on true states and applied inputs."""
    tr = record.vehicles[sysid]
    c = record.scenario.control
    n = record.t_s.size
    ytil = desired_positions(record, sysid) - tr.x_true[:n, IX : IY + 1]
    q = np.asarray(c.q, dtype=float)
    r = np.asarray(c.r, dtype=float)
    out: FloatArray = 0.5 * (ytil**2 @ q) + 0.5 * (tr.u**2 @ r)
    return out


def formation_errors(record: FlightRecord, sysid: int) -> FloatArray:
    """Distance (n,) from a wingman's true position to its slot around the true leader, m."""
    tr = record.vehicles[sysid]
    n = record.t_s.size
    out: FloatArray = np.linalg.norm(desired_positions(record, sysid) - tr.x_true[:n, IX : IY + 1], axis=1)
    return out


def fleet_stage_costs(record: FlightRecord) -> FloatArray:
    """The fleet's stage cost of eq. (3) per tick (n,): the sum over vehicles, a gap's ticks (NaN) counting 0."""
    if not record.vehicles:  # every vehicle lost for good before it was heard: a fleet of none costs nothing
        return np.zeros(record.t_s.size)
    per = np.stack([stage_costs(record, s) for s in sorted(record.vehicles)])
    out: FloatArray = np.sum(np.where(np.isnan(per), 0.0, per), axis=0)
    return out


def join_up_end_s(record: FlightRecord, tol_m: float = JOIN_UP_TOL_M) -> float | None:
    """The first tick's time (s) at which every wingman is within ``tol_m`` of its slot; None if never (or no
    wingman: then there is nothing to join, and the join-up ends at 0)."""
    wingmen = [s for s, tr in sorted(record.vehicles.items()) if tr.role == "wingman"]
    if not wingmen:
        return 0.0
    err = np.stack([formation_errors(record, s) for s in wingmen])
    joined = np.all(err < tol_m, axis=0)  # a NaN (a gap) is not joined
    if not np.any(joined):
        return None
    return float(record.t_s[int(np.argmax(joined))])


def first_kill_s(record: FlightRecord) -> float | None:
    """The time (s) of the flight's first link kill (soft or hard, of any link), or None."""
    kills = [e.time_ms for e in record.link_events if e.action.startswith("kill")]
    return min(kills) / 1000.0 if kills else None


def cost_phases(record: FlightRecord, failure_s: float | None = None) -> dict[str, Any]:
    """The fleet's cost split by the join-up and by the failure (module docstring).

    ``failure_s``: where to split (None: the flight's own first kill). Keys: ``join_up_end_s`` (None: never
    joined), ``join_up_cost``, ``total_cost``, ``failure_s`` (None: no split), ``cost_before_failure``,
    ``cost_from_failure`` (None without a split).
    """
    costs = fleet_stage_costs(record)
    t = record.t_s
    end = join_up_end_s(record)
    t_fail = first_kill_s(record) if failure_s is None else failure_s
    join_cost = float(np.sum(costs)) if end is None else float(np.sum(costs[t < end - 1e-9]))
    before = after = None
    if t_fail is not None:
        at = t >= t_fail - 1e-9
        before, after = float(np.sum(costs[~at])), float(np.sum(costs[at]))
    return {
        "join_up_end_s": end,
        "join_up_tol_m": JOIN_UP_TOL_M,
        "join_up_cost": join_cost,
        "total_cost": float(np.sum(costs)),
        "failure_s": t_fail,
        "cost_before_failure": before,
        "cost_from_failure": after,
    }


def all_links_killed(record: FlightRecord) -> np.ndarray:
    """(n,) bool: ticks at which every v2v link was killed (by a kill of all links not yet restored)."""
    n = record.t_s.size
    tick_ms = int(round(record.scenario.ts_s * 1000.0))
    out = np.zeros(n, dtype=bool)
    killed = False
    events = sorted(
        (e for e in record.link_events if e.from_sysid is None and e.to_sysid is None), key=lambda e: e.time_ms
    )
    i = 0
    for k in range(n):
        while i < len(events) and events[i].time_ms <= k * tick_ms:
            if events[i].action.startswith("kill"):
                killed = True
            elif events[i].action.startswith("restore"):
                killed = False
            i += 1
        out[k] = killed
    return out


def _rms(a: FloatArray) -> float | None:
    a = a[~np.isnan(a)]  # the ticks of a gap in the record (a vehicle that was silent) count for nothing
    return float(np.sqrt(np.mean(a**2))) if a.size else None


def _max(a: FloatArray) -> float | None:
    a = a[~np.isnan(a)]
    return float(np.max(a)) if a.size else None


def _flown(a: FloatArray) -> FloatArray:
    """The rows of ``a`` (n, ...) at the ticks the vehicle flew: a gap's rows (NaN) left out."""
    bad = np.isnan(a).reshape(a.shape[0], -1).any(axis=1) if a.size else np.zeros(a.shape[0], dtype=bool)
    out: FloatArray = a[~bad]
    return out


def vehicle_summary(record: FlightRecord, sysid: int, join_up_s: float = JOIN_UP_S) -> dict[str, Any]:
    tr = record.vehicles[sysid]
    c = record.scenario.control
    st = _flown(tr.solve_time_s)
    u, u_solver = _flown(tr.u), _flown(tr.u_solver)
    costs = _flown(stage_costs(record, sysid))  # also leaves out a wingman's ticks its leader did not report
    out: dict[str, Any] = {
        "sysid": sysid,
        "role": tr.role,
        "total_cost": float(np.sum(costs)),
        "u_abs_max": [float(v) for v in np.max(np.abs(u), axis=0)],
        "u_max": [float(v) for v in c.u_max_mps2],
        "u_solver_abs_max": [float(v) for v in np.max(np.abs(u_solver), axis=0)],
        "clipped_steps": int(np.sum(np.any(np.abs(u_solver) > np.asarray(c.u_max_mps2), axis=1))),
        "solve_time_s": {
            "total": float(np.sum(st)),
            "median": float(np.median(st)),
            "p95": float(np.percentile(st, 95)),
        },
        "iterations_total": int(np.sum(tr.iterations)),
        "v2v_delivered": int(np.sum(tr.delivered)),
        "v2v_delivered_while_all_killed": int(np.sum(tr.delivered[all_links_killed(record)])),
        "mode_changes": [{"t_s": m.time_ms / 1000.0, "peer": m.peer, "mode": m.mode} for m in tr.mode_changes],
    }
    if tr.role == "wingman":
        assert tr.slot_m is not None
        err = formation_errors(record, sysid)
        after = record.t_s >= join_up_s - 1e-9
        modes = np.array([m or "none" for m in tr.mode])
        out["slot_m"] = [float(v) for v in tr.slot_m]
        out["follows"] = tr.follows
        out["formation_error_rms_m"] = _rms(err[after])
        out["formation_error_max_m"] = _max(err[after])
        out["formation_error_rms_by_mode_m"] = {m: _rms(err[after & (modes == m)]) for m in (COMM, RADAR)}
        out["formation_error_max_by_mode_m"] = {m: _max(err[after & (modes == m)]) for m in (COMM, RADAR)}
    return out


def summarize(
    record: FlightRecord, seed: int | None = None, join_up_s: float = JOIN_UP_S, failure_s: float | None = None
) -> dict[str, Any]:
    """The ``summary.json`` of a flight; ``failure_s``: where its ``cost_phases`` split the cost (None: at the
    flight's own first kill, see :func:`cost_phases`)."""
    sc = record.scenario
    vehicles = [vehicle_summary(record, s, join_up_s) for s in sorted(record.vehicles)]
    return {
        "scenario": sc.name,
        "seed": sc.seed if seed is None else seed,
        "duration_s": float(record.t_s.size * sc.ts_s),
        "ts_s": sc.ts_s,
        "solver": record.solver,
        "horizon": sc.control.horizon,
        "link_timeout_s": sc.estimation.link_timeout_s,
        "join_up_s": join_up_s,
        "vehicles": vehicles,
        "total_cost": float(sum(v["total_cost"] for v in vehicles)),
        "total_solve_time_s": float(sum(v["solve_time_s"]["total"] for v in vehicles)),
        "total_iterations": int(sum(v["iterations_total"] for v in vehicles)),
        "cost_phases": cost_phases(record, failure_s),
        "link_events": [
            {
                "t_s": e.time_ms / 1000.0,
                "action": e.action,
                "from": e.from_sysid,
                "to": e.to_sysid,
                "loss": e.loss,
                "latency_s": e.latency_s,
            }
            for e in record.link_events
        ],
        "messages": {"v2v": dict(record.v2v)},
        "wall_time_s": record.wall_time_s,
    }


def input_at_bound_share(record: FlightRecord, sysid: int, axis: int = 0, after_s: float = 0.0) -> float | None:
    """The share of ticks at ``t >= after_s`` at which input ``axis`` (0: u1, 1: u2) was applied at its bound
    ``u_max`` (within 1e-6 m/s^2): how much a vehicle's input chatters bang-bang. None without such ticks."""
    tr = record.vehicles[sysid]
    n = record.t_s.size
    u = tr.u[:n, axis]
    keep = (record.t_s >= after_s - 1e-9) & ~np.isnan(u)
    if not keep.any():
        return None
    bound = float(record.scenario.control.u_max_mps2[axis])
    return float(np.mean(np.abs(u[keep]) >= bound - 1e-6))
