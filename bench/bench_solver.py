"""Benchmark of the NMPTC solvers on a closed-loop join-up (N = 50, Ts = 0.1).

    python bench/bench_solver.py [--quick] [--noisy] [--no-others]

Instances: a leader flies north at 25 m/s, level for 20 s, then a steady right
turn at 3 deg/s; a wingman's slot is 50 m behind and 50 m right of the leader
(leader frame); the wingman starts 70 m from its slot (-50 m forward, +50 m
right of the slot, leader frame), speed and heading perturbed by ``seed``, and
joins. The loop runs on the design model f_d of eq. (2) driven by the
``"newton"`` solver, warm-started tick to tick with ``shift_inputs``; each
tick's ``(x0, y_ref)`` is recorded (``y_ref`` = the slot's positions over the
horizon, from the leader's known trajectory).

Each solver then replays the recorded ticks, warm-started from its own previous
solution by ``shift_inputs`` (the first tick cold), with the JIT warmed before;
only the ``solve`` call is timed (``time.perf_counter``). Each tick is also solved
by ``solve_reference`` (L-BFGS-B to tol 1e-10, warm-started the same way from its
own previous solution, and once more from the solver's answer, the lower kept).

Then the separation term (issue 5; ``"bench": "nmptc_step_sep"``, ``"newton"``
only; ``--no-others`` skips it): M = 9 and M = 49 other vehicles at random but
fixed (seeded, stationary over the whole run) positions near the wingman's join
path (the path of the closed loop without ``others``: a point of it drawn at
random, then 5..45 m off it to either side, at least 35 m from each other, so
every gap is wider than 2 d_min), given to ``solve`` as ``others`` (N+1, M, 2)
at every tick. The closed loop is re-run with ``others`` (the wingman now
swerves), its ticks recorded and replayed as above, the newton solver timed
with ``others``. ``objective_gap_*`` are against ``solve_reference`` with the
same ``others`` on every 10th tick only (L-BFGS-B is slow with the term);
``min_separation_m`` is the smallest predicted distance to another vehicle in
any tick's solution, ``flown_min_separation_m`` that of the flown closed loop.
M = 49 is a slalom (an obstacle every ~20 m of path), a stress test rather
than a formation.

``--noisy`` adds the same measurement on a noisy closed loop (``"bench":
"nmptc_step_noisy"``): the plant of eq. (1) with process noise, the solver fed
a noisy state; warm starts are then much poorer than on the design model.

Output: one JSON object per line per solver. ``cost_gap`` of a tick is
``(J - J_ref) / max(|J_ref|, 1)`` on ``Solution.cost`` (eq. (3)), signed
(negative = below the reference; possible for ``"costate"``, whose answer may
violate the box slightly), the floor of 1 keeping the ratio meaningful while the
wingman sits on its slot and the optimal cost is near zero; ``cost_gap_median``
is the median of the signed gaps, ``cost_gap_max`` the largest absolute gap.
``objective_gap_*`` are the same on ``Solution.objective`` minus any KKT penalty
(``J`` + the speed-band penalty, the function both solvers minimize).
"""

from __future__ import annotations

import argparse
import json
import math
import os
import sys
import time
from typing import Any

import numpy as np

try:
    import sitl_formation  # noqa: F401
except ImportError:  # run from a checkout without installation
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from sitl_formation.control.problem import NMPTCProblem
from sitl_formation.control.reference import reference_objective_and_gradient, solve_reference
from sitl_formation.control.solver import shift_inputs, solve, warmup
from sitl_formation.plant.model import f_d, plant_step

HORIZON = 50
TS = 0.1
LEADER_SPEED = 25.0
LEVEL_S = 20.0
TURN_RATE = math.radians(3.0)
SLOT = (-50.0, 50.0)  # forward, right of the leader (m)
START_OFFSET = (-50.0, 50.0)  # forward, right of the slot at t = 0 (m)

W_STD = np.array([0.5, 0.01, 0.5, 0.5])  # --noisy: process noise w of eq. (1)
EST_STD = np.array([0.3, 0.01, 3.0, 3.0])  # --noisy: error of the state fed to the solver

Instance = tuple[np.ndarray, np.ndarray]


def leader_pose(t: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Leader's (x north, y east, psi) at times t: level flight north, then a steady right turn."""
    t = np.asarray(t, dtype=np.float64)
    tl = np.minimum(t, LEVEL_S)
    tt = np.maximum(t - LEVEL_S, 0.0)
    psi = TURN_RATE * tt
    rad = LEADER_SPEED / TURN_RATE
    x = LEADER_SPEED * tl + rad * np.sin(psi)
    y = rad * (1.0 - np.cos(psi))
    return x, y, psi


def slot_positions(t: np.ndarray) -> np.ndarray:
    """Desired wingman positions (len(t), 2) at times t."""
    x, y, psi = leader_pose(t)
    fwd, right = SLOT
    return np.column_stack([x + fwd * np.cos(psi) - right * np.sin(psi), y + fwd * np.sin(psi) + right * np.cos(psi)])


def problem(solver: str = "newton") -> NMPTCProblem:
    return NMPTCProblem(
        horizon=HORIZON,
        ts=TS,
        q=(1.0, 1.0),
        r=(0.1, 0.1),
        p=(10.0, 10.0),
        u_max_mps2=(5.0, 10.0),
        v_bounds_mps=(15.0, 40.0),
        solver=solver,
    )


def closed_loop_instances(
    n_steps: int, seed: int = 0, noisy: bool = False, others: np.ndarray | None = None
) -> list[Instance]:
    """The (x0, y_ref) of each tick of the closed-loop join-up (see the module docstring).

    ``noisy``: instead of the design model, the plant of eq. (1) (RK4 with the
    process noise ``w`` of std ``W_STD``) and the solver fed a noisy state
    estimate (std ``EST_STD``), a crude stand-in for the EKF's error.
    ``others`` (N+1, M, 2): passed to every ``solve`` (the separation term).
    """
    rng = np.random.default_rng(seed)
    prob = problem("newton")
    horizon_t = TS * np.arange(HORIZON + 1)
    slot0 = slot_positions(np.array([0.0]))[0]
    _, _, psi0 = leader_pose(np.array([0.0]))
    fwd, right = START_OFFSET
    c, s = math.cos(float(psi0[0])), math.sin(float(psi0[0]))
    x = np.array(
        [
            LEADER_SPEED + rng.uniform(-3.0, 3.0),
            float(psi0[0]) + math.radians(rng.uniform(-10.0, 10.0)),
            slot0[0] + fwd * c - right * s,
            slot0[1] + fwd * s + right * c,
        ]
    )
    out: list[Instance] = []
    warm = None
    for i in range(n_steps):
        y_ref = slot_positions(i * TS + horizon_t)
        out.append((x.copy(), y_ref))
        if noisy:
            x_est = x + EST_STD * rng.standard_normal(4)
            out[-1] = (x_est, y_ref)
            sol = solve(prob, x_est, y_ref, warm, others)
            x = plant_step(x, np.asarray(sol.u[0]), TS, W_STD, rng)
        else:
            sol = solve(prob, x, y_ref, warm, others)
            x = f_d(x, sol.u[0], TS)
        warm = shift_inputs(sol.u)
    return out


def _true_objective(prob: NMPTCProblem, x0: np.ndarray, y_ref: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    cost, pen, _, _ = reference_objective_and_gradient(prob, x0, y_ref, np.asarray(u))
    return cost, cost + pen


def _pct(values: list[float], q: float) -> float:
    return float(np.percentile(np.asarray(values), q))


def others_near_path(path: np.ndarray, m: int, seed: int = 0, spacing: float = 35.0) -> np.ndarray:
    """M stationary vehicles near ``path`` (K, 2), as (HORIZON+1, M, 2).

    Each at a random point of the path, 5..45 m off it to a random side, at
    least ``spacing`` from the others drawn before (redrawn otherwise), so that
    any gap between two of them is wider than 2 d_min.
    """
    rng = np.random.default_rng(1000 + seed)
    pos: list[np.ndarray] = []
    for _ in range(10000 * m):
        if len(pos) == m:
            break
        i = int(rng.integers(1, len(path) - 1))
        tang = path[i + 1] - path[i - 1]
        tang = tang / np.linalg.norm(tang)
        p = path[i] + rng.uniform(5.0, 45.0) * rng.choice([-1.0, 1.0]) * np.array([-tang[1], tang[0]])
        if all(np.hypot(*(p - q)) >= spacing for q in pos):
            pos.append(p)
    else:
        raise ValueError(f"others_near_path: no room for {m} vehicles {spacing} m apart")
    return np.ascontiguousarray(np.broadcast_to(np.array(pos), (HORIZON + 1, m, 2)))


def run_others(quick: bool = False, seed: int = 0, counts: tuple[int, ...] = (9, 49)) -> list[dict[str, Any]]:
    """The ``nmptc_step_sep`` lines (see the module docstring): newton with M others, one line per M."""
    warmup()
    n_steps = 240 if quick else 400
    free_path = np.array([x0[2:4] for x0, _ in closed_loop_instances(n_steps, seed)])
    prob = problem("newton")
    results: list[dict[str, Any]] = []
    for m in counts:
        others = others_near_path(free_path, m, seed)
        instances = closed_loop_instances(n_steps, seed, others=others)
        flown = np.array([x0[2:4] for x0, _ in instances])
        flown_min = float(np.min(np.hypot(*np.moveaxis(flown[:, None, :] - others[0][None], -1, 0))))
        if quick:
            instances = instances[:100] + instances[140:240]
        warm = None
        sols, ms = [], []
        for x0, y_ref in instances:
            t0 = time.perf_counter()
            sol = solve(prob, x0, y_ref, warm, others)
            ms.append(1e3 * (time.perf_counter() - t0))
            sols.append(sol)
            warm = shift_inputs(sol.u)
        ogaps = []
        for i in range(0, len(instances), 10):
            x0, y_ref = instances[i]
            ref_warm = shift_inputs(sols[i - 1].u) if i else None
            ref = solve_reference(prob, x0, y_ref, ref_warm, tol=1e-10, others=others)
            alt = solve_reference(prob, x0, y_ref, sols[i].u, tol=1e-10, others=others)
            ro = min(ref.objective, alt.objective)
            ogaps.append((sols[i].objective - ro) / max(abs(ro), 1.0))
        results.append(
            {
                "bench": "nmptc_step_sep",
                "solver": "newton",
                "others": m,
                "horizon": HORIZON,
                "steps": len(instances),
                "median_ms": round(_pct(ms, 50), 4),
                "p95_ms": round(_pct(ms, 95), 4),
                "max_ms": round(max(ms), 4),
                "iterations_median": float(np.median([s.iterations for s in sols])),
                "iterations_max": int(max(s.iterations for s in sols)),
                "objective_gap_median": float(np.median(ogaps)),
                "objective_gap_max": float(np.max(np.abs(ogaps))),
                "converged_fraction": float(np.mean([s.converged for s in sols])),
                "min_separation_m": round(float(min(s.min_separation_m for s in sols)), 3),
                "flown_min_separation_m": round(flown_min, 3),
                "sep_min_m": prob.sep_min_m,
                "cores": os.cpu_count(),
            }
        )
    return results


def run(quick: bool = False, seed: int = 0, noisy: bool = False) -> list[dict[str, Any]]:
    """Run the benchmark; one result dict per solver (see the module docstring)."""
    warmup()
    n_steps = 240 if quick else 400
    instances = closed_loop_instances(n_steps, seed, noisy)
    if quick:  # the join transient, then the turn coming into the horizon and its entry
        instances = instances[:100] + instances[140:240]
    ref_prob = problem("newton")
    results: list[dict[str, Any]] = []
    refs: list[tuple[float, float]] = []
    ref_warm = None
    sols: dict[str, list[Any]] = {}
    times: dict[str, list[float]] = {}
    for solver in ("newton", "costate"):
        prob = problem(solver)
        warm = None
        sols[solver] = []
        times[solver] = []
        for x0, y_ref in instances:
            t0 = time.perf_counter()
            sol = solve(prob, x0, y_ref, warm)
            times[solver].append(time.perf_counter() - t0)
            sols[solver].append(sol)
            warm = shift_inputs(sol.u)
    for i, (x0, y_ref) in enumerate(instances):
        ref = solve_reference(ref_prob, x0, y_ref, ref_warm, tol=1e-10)
        ref_warm = shift_inputs(ref.u)
        best = (ref.cost, ref.objective)
        for solver in sols:  # polish from the solvers' answers too: keeps the lowest optimum found
            alt = solve_reference(ref_prob, x0, y_ref, sols[solver][i].u, tol=1e-10)
            if alt.objective < best[1]:
                best = (alt.cost, alt.objective)
        refs.append(best)
    for solver in sols:
        gaps, ogaps = [], []
        for sol, (x0, y_ref), (rc, ro) in zip(sols[solver], instances, refs, strict=True):
            c, o = _true_objective(ref_prob, x0, y_ref, sol.u)
            gaps.append((c - rc) / max(abs(rc), 1.0))
            ogaps.append((o - ro) / max(abs(ro), 1.0))
        ms = [1e3 * t for t in times[solver]]
        results.append(
            {
                "bench": "nmptc_step_noisy" if noisy else "nmptc_step",
                "solver": solver,
                "horizon": HORIZON,
                "steps": len(instances),
                "median_ms": round(_pct(ms, 50), 4),
                "p95_ms": round(_pct(ms, 95), 4),
                "max_ms": round(max(ms), 4),
                "iterations_median": float(np.median([s.iterations for s in sols[solver]])),
                "iterations_max": int(max(s.iterations for s in sols[solver])),
                "cost_gap_median": float(np.median(gaps)),
                "cost_gap_max": float(np.max(np.abs(gaps))),
                "objective_gap_median": float(np.median(ogaps)),
                "objective_gap_max": float(np.max(np.abs(ogaps))),
                "converged_fraction": float(np.mean([s.converged for s in sols[solver]])),
                "box_violation_max": float(max(s.box_violation for s in sols[solver])),
                "cores": os.cpu_count(),
            }
        )
    return results


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="200 ticks (join transient and turn entry) instead of 400")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noisy", action="store_true", help="also the noisy closed loop (bench nmptc_step_noisy)")
    ap.add_argument("--no-others", action="store_true", help="skip newton with 9 and 49 others (nmptc_step_sep)")
    args = ap.parse_args(argv)
    rows = run(quick=args.quick, seed=args.seed)
    if not args.no_others:
        rows += run_others(quick=args.quick, seed=args.seed)
    if args.noisy:
        rows += run(quick=args.quick, seed=args.seed, noisy=True)
    for row in rows:
        print(json.dumps(row), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
