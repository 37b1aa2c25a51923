"""Tests of sitl_formation.control: kernels, the two NMPTC solvers, the reference, errors."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from sitl_formation.control import _kernels as kn
from sitl_formation.control.problem import NMPTCProblem, Solution
from sitl_formation.control.reference import reference_objective_and_gradient, solve_reference
from sitl_formation.control.solver import shift_inputs, solve, warmup
from sitl_formation.errors import SolverError
from sitl_formation.plant import model

ROOT = Path(__file__).resolve().parents[1]
N = 50
TS = 0.1
V_LEADER = 25.0
TURN_RATE = math.radians(3.0)


@pytest.fixture(scope="module", autouse=True)
def _jit_warm() -> None:
    warmup()


# --------------------------------------------------------------------------- helpers


def leader_track(t: np.ndarray, turn_from: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Leader flying north at 25 m/s, level until turn_from, then a right turn at 3 deg/s."""
    tl = np.minimum(t, turn_from)
    psi = TURN_RATE * np.maximum(t - turn_from, 0.0)
    rad = V_LEADER / TURN_RATE
    return V_LEADER * tl + rad * np.sin(psi), rad * (1.0 - np.cos(psi)), psi


def slot_ref(t0: float, turn_from: float, n: int = N) -> np.ndarray:
    """Slot 50 m behind, 50 m right of the leader over the horizon starting at t0, (n+1, 2)."""
    x, y, psi = leader_track(t0 + TS * np.arange(n + 1), turn_from)
    return np.column_stack([x - 50 * np.cos(psi) - 50 * np.sin(psi), y - 50 * np.sin(psi) + 50 * np.cos(psi)])


def wingman_off_slot(y_ref: np.ndarray, psi_l: float, fwd: float, right: float, v: float, dpsi: float) -> np.ndarray:
    c, s = math.cos(psi_l), math.sin(psi_l)
    return np.array([v, psi_l + dpsi, y_ref[0, 0] + fwd * c - right * s, y_ref[0, 1] + fwd * s + right * c])


def eq3_cost(prob: NMPTCProblem, x0: np.ndarray, y_ref: np.ndarray, u: np.ndarray) -> tuple[float, float]:
    """(eq. (3), speed-band penalty) computed from sitl_formation.plant.model directly."""
    xs = np.empty((u.shape[0] + 1, 4))
    xs[0] = x0
    for k in range(u.shape[0]):
        xs[k + 1] = model.f_d(xs[k], u[k], prob.ts)
    e = y_ref - xs[:, 2:4]
    q, r, p = np.diag(prob.q), np.diag(prob.r), np.diag(prob.p)
    j = 0.5 * sum(e[k] @ q @ e[k] + u[k] @ r @ u[k] for k in range(u.shape[0])) + 0.5 * e[-1] @ p @ e[-1]
    vmin, vmax = prob.v_bounds_mps
    v = xs[1:, 0]
    pen = 0.5 * prob.v_penalty * float(np.sum(np.maximum(0, v - vmax) ** 2 + np.maximum(0, vmin - v) ** 2))
    return float(j), pen


def kernel_grad(prob: NMPTCProblem, x0: np.ndarray, y_ref: np.ndarray, u: np.ndarray):  # type: ignore[no-untyped-def]
    n = u.shape[0]
    xs = np.empty((n + 1, 4))
    kn.rollout_into(x0, u, prob.ts, xs)
    lam = np.zeros((n + 1, 4))
    g = np.empty((n, 2))
    kn.gradient(xs, u, y_ref, prob.params, lam, g)
    return g, xs, lam


def kernel_f(prob: NMPTCProblem, x0: np.ndarray, y_ref: np.ndarray, u: np.ndarray) -> float:
    xs = np.empty((u.shape[0] + 1, 4))
    kn.rollout_into(x0, u, prob.ts, xs)
    c, p = kn.objective(xs, u, y_ref, prob.params)
    return float(c + p)


def random_interior_point(rng: np.random.Generator, n: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """x0, y_ref, u with the reference near the trajectory (a region where the exact Hessian is PD)."""
    x0 = np.array([rng.uniform(20, 30), rng.uniform(-np.pi, np.pi), rng.uniform(-50, 50), rng.uniform(-50, 50)])
    u_nom = rng.uniform(-1.0, 1.0, (n, 2))
    xs = model.rollout(x0, u_nom, TS)
    y_ref = xs[:, 2:4] + rng.normal(0.0, 2.0, (n + 1, 2))
    u = u_nom + rng.normal(0.0, 0.3, (n, 2))
    return x0, y_ref, u


def dense_fd_hessian(prob: NMPTCProblem, x0: np.ndarray, y_ref: np.ndarray, u: np.ndarray) -> np.ndarray:
    n = u.shape[0]
    h = 1e-5
    hess = np.empty((2 * n, 2 * n))
    for i in range(2 * n):
        e = np.zeros(2 * n)
        e[i] = h
        gp = kernel_grad(prob, x0, y_ref, u + e.reshape(n, 2))[0]
        gm = kernel_grad(prob, x0, y_ref, u - e.reshape(n, 2))[0]
        hess[:, i] = ((gp - gm) / (2 * h)).ravel()
    return 0.5 * (hess + hess.T)


# --------------------------------------------------------------------------- kernels


def test_kernel_rollout_matches_model() -> None:
    rng = np.random.default_rng(1)
    for _ in range(5):
        x0 = np.array([rng.uniform(15, 40), rng.uniform(-3, 3), rng.uniform(-100, 100), rng.uniform(-100, 100)])
        u = rng.uniform(-3, 3, (N, 2))
        xs = np.empty((N + 1, 4))
        assert kn.rollout_into(x0, u, TS, xs)
        ref = np.empty_like(xs)
        ref[0] = x0
        for k in range(N):
            ref[k + 1] = model.f_d(ref[k], u[k], TS)
        np.testing.assert_allclose(xs, ref, rtol=1e-12, atol=1e-9)
        np.testing.assert_allclose(xs, model.rollout(x0, u, TS), rtol=1e-12, atol=1e-9)


def test_kernel_objective_is_eq3_plus_speed_penalty() -> None:
    rng = np.random.default_rng(2)
    prob = NMPTCProblem(horizon=N, q=(1.0, 2.0), r=(0.1, 0.3), p=(10.0, 5.0), v_bounds_mps=(24.0, 26.0))
    x0 = np.array([25.0, 0.2, 0.0, 0.0])
    y_ref = rng.normal(0, 30, (N + 1, 2))
    u = rng.uniform(-2, 2, (N, 2))
    xs = np.empty((N + 1, 4))
    kn.rollout_into(x0, u, TS, xs)
    c, p = kn.objective(xs, u, y_ref, prob.params)
    c_ref, p_ref = eq3_cost(prob, x0, y_ref, u)
    assert p_ref > 0.0  # the speed band is active somewhere
    assert c == pytest.approx(c_ref, rel=1e-12)
    assert p == pytest.approx(p_ref, rel=1e-12)


def test_kernel_gradient_matches_reference_and_finite_differences() -> None:
    rng = np.random.default_rng(3)
    n = 20
    prob = NMPTCProblem(horizon=n, q=(1.0, 2.0), r=(0.1, 0.3), p=(10.0, 5.0), v_bounds_mps=(24.0, 26.0))
    for _ in range(3):
        x0 = np.array([25.0, rng.uniform(-3, 3), 0.0, 0.0])
        y_ref = rng.normal(0, 30, (n + 1, 2))
        u = rng.uniform(-3, 3, (n, 2))
        u[:, 0] += 1.5 * rng.choice([-1.0, 1.0])  # drift out of the speed band
        g, xs, _ = kernel_grad(prob, x0, y_ref, u)
        assert np.any(xs[1:, 0] > 26.0) or np.any(xs[1:, 0] < 24.0)
        _, _, g_ref, _ = reference_objective_and_gradient(prob, x0, y_ref, u)
        np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-10)
        h = 1e-6
        g_fd = np.empty_like(u)
        for k in range(n):
            for j in range(2):
                e = np.zeros_like(u)
                e[k, j] = h
                g_fd[k, j] = (eq3_total(prob, x0, y_ref, u + e) - eq3_total(prob, x0, y_ref, u - e)) / (2 * h)
        scale = max(1.0, float(np.max(np.abs(g))))
        np.testing.assert_allclose(g, g_fd, rtol=0, atol=1e-6 * scale)


def eq3_total(prob: NMPTCProblem, x0: np.ndarray, y_ref: np.ndarray, u: np.ndarray) -> float:
    c, p = eq3_cost(prob, x0, y_ref, u)
    return c + p


@pytest.mark.parametrize("seed", [11, 12, 13, 14])
def test_riccati_newton_direction_equals_dense_exact_hessian_direction(seed: int) -> None:
    rng = np.random.default_rng(seed)
    n = 15
    prob = NMPTCProblem(horizon=n, v_bounds_mps=(10.0, 60.0) if seed % 2 else (24.9, 25.1))
    x0, y_ref, u = random_interior_point(rng, n)
    g, xs, lam = kernel_grad(prob, x0, y_ref, u)
    hess = dense_fd_hessian(prob, x0, y_ref, u)
    assert np.linalg.eigvalsh(hess)[0] > 0.0
    kgain, kff, d = np.empty((n, 2, 4)), np.empty((n, 2)), np.empty((n, 2))
    for trial in range(2):
        free = np.ones((n, 2), dtype=np.bool_)
        if trial == 1:  # some components held: stage with one and with no free input
            free[rng.integers(0, n, 4), rng.integers(0, 2, 4)] = False
            free[rng.integers(0, n), :] = False
        assert kn.newton_direction(xs, u, lam, g, free, prob.params, True, kgain, kff, d)
        f = free.ravel()
        d_dense = np.zeros(2 * n)
        d_dense[f] = -np.linalg.solve(hess[np.ix_(f, f)], g.ravel()[f])
        np.testing.assert_allclose(d.ravel(), d_dense, rtol=0, atol=1e-5 * max(1.0, float(np.max(np.abs(d_dense)))))


def test_gauss_newton_direction_is_a_descent_direction_anywhere() -> None:
    rng = np.random.default_rng(5)
    n = 20
    prob = NMPTCProblem(horizon=n)
    for _ in range(5):
        x0 = np.array([25.0, rng.uniform(-3, 3), 0.0, 0.0])
        y_ref = rng.normal(0, 100, (n + 1, 2))
        u = rng.uniform(-3, 3, (n, 2))
        g, xs, lam = kernel_grad(prob, x0, y_ref, u)
        free = np.ones((n, 2), dtype=np.bool_)
        d = np.empty((n, 2))
        assert kn.newton_direction(xs, u, lam, g, free, prob.params, False, np.empty((n, 2, 4)), np.empty((n, 2)), d)
        assert float(np.sum(g * d)) < 0.0


# --------------------------------------------------------------------------- solvers


def _instances() -> list[tuple[str, NMPTCProblem, np.ndarray, np.ndarray]]:
    out = []
    base = NMPTCProblem(horizon=N, ts=TS)
    # a wingman 70 m off its slot (-50 m forward, +50 m right), straight line and in the turn
    y = slot_ref(0.0, turn_from=1e9)
    out.append(("straight_70m", base, wingman_off_slot(y, 0.0, -50, 50, 25.0, 0.0), y))
    y = slot_ref(30.0, turn_from=0.0)
    psi_l = TURN_RATE * 30.0
    out.append(("turn_70m", base, wingman_off_slot(y, psi_l, -50, 50, 25.0, 0.0), y))
    out.append(("turn_70m_ahead_left", base, wingman_off_slot(y, psi_l, 50, -50, 25.0, 0.1), y))
    # random starts near the slot, moderate heading errors
    rng = np.random.default_rng(7)
    for i in range(4):
        t0 = float(rng.uniform(0, 40))
        y = slot_ref(t0, turn_from=20.0)
        psi_l = TURN_RATE * max(t0 - 20.0, 0.0)
        x0 = wingman_off_slot(
            y, psi_l, rng.uniform(-60, 30), rng.uniform(-60, 60), rng.uniform(18, 32), rng.uniform(-0.5, 0.5)
        )
        out.append((f"random_{i}", base, x0, y))
    # the box active: tight inputs, and a far start
    tight = NMPTCProblem(horizon=N, ts=TS, u_max_mps2=(1.0, 2.0))
    y = slot_ref(0.0, turn_from=1e9)
    out.append(("tight_box", tight, wingman_off_slot(y, 0.0, -50, 50, 25.0, 0.2), y))
    y = slot_ref(25.0, turn_from=20.0)
    out.append(("far_150m", base, wingman_off_slot(y, TURN_RATE * 5.0, -150, 120, 22.0, -0.3), y))
    # the speed band active
    band = NMPTCProblem(horizon=N, ts=TS, v_bounds_mps=(22.0, 28.0))
    y = slot_ref(0.0, turn_from=1e9)
    out.append(("speed_band", band, wingman_off_slot(y, 0.0, -80, 20, 25.0, 0.0), y))
    return out


INSTANCES = _instances()


@pytest.fixture(scope="module")
def solved() -> dict[str, tuple[NMPTCProblem, np.ndarray, np.ndarray, Solution, Solution, Solution]]:
    out = {}
    for name, prob, x0, y in INSTANCES:
        sn = solve(prob, x0, y)
        sc = solve(dataclasses.replace(prob, solver="costate"), x0, y)
        cold = solve_reference(prob, x0, y)  # independent, from zero inputs
        polish = solve_reference(prob, x0, y, sn.u)  # L-BFGS-B started at newton's answer
        best = cold if cold.objective <= polish.objective else polish
        out[name] = (prob, x0, y, sn, sc, best)
    return out


@pytest.mark.parametrize("name", [i[0] for i in INSTANCES])
def test_newton_reaches_the_box_kkt_point_and_the_reference_optimum(name: str, solved) -> None:  # type: ignore[no-untyped-def]
    prob, x0, y, sn, _, ref = solved[name]
    assert sn.converged
    assert sn.projected_gradient_inf <= prob.tol
    umax = np.asarray(prob.u_max_mps2)
    assert np.all(np.abs(sn.u) <= umax)  # exactly, no tolerance
    assert sn.box_violation == 0.0
    gap = (sn.objective - ref.objective) / max(abs(ref.objective), 1.0)
    assert abs(gap) <= 1e-3, gap
    assert sn.objective <= ref.objective * (1 + 1e-3) + 1e-9
    # the reported numbers are those of eq. (3) and the design model
    c, p = eq3_cost(prob, x0, y, np.asarray(sn.u))
    assert sn.cost == pytest.approx(c, rel=1e-10)
    assert sn.objective == pytest.approx(c + p, rel=1e-10)
    np.testing.assert_allclose(sn.x, model.rollout(x0, np.asarray(sn.u), prob.ts), rtol=1e-12, atol=1e-8)
    # the KKT residual recomputed independently
    _, _, g, _ = reference_objective_and_gradient(prob, x0, y, np.asarray(sn.u))
    pg = np.max(np.abs(sn.u - np.clip(sn.u - g, -umax, umax)))
    assert pg <= 10 * prob.tol


def test_the_instances_cover_the_box_and_the_speed_band(solved) -> None:  # type: ignore[no-untyped-def]
    active_box = [n for n, (pr, _, _, sn, _, _) in solved.items() if np.any(np.abs(sn.u) >= np.asarray(pr.u_max_mps2))]
    active_band = [n for n, (pr, _, _, sn, _, _) in solved.items() if sn.objective > sn.cost]
    assert {"tight_box", "far_150m", "straight_70m"} <= set(active_box)
    assert "speed_band" in active_band


@pytest.mark.parametrize("name", [i[0] for i in INSTANCES])
def test_costate_within_one_percent_of_newton(name: str, solved) -> None:  # type: ignore[no-untyped-def]
    prob, x0, y, sn, sc, _ = solved[name]
    assert sc.solver == "costate"
    assert abs(sc.cost - sn.cost) <= 0.01 * max(abs(sn.cost), 1.0), (sc.cost, sn.cost)
    # honest reporting of the penalty method's box violation
    viol = float(np.max(np.abs(sc.u) - np.asarray(prob.u_max_mps2)))
    assert sc.box_violation == pytest.approx(max(viol, 0.0), abs=1e-15)
    if sc.converged:
        assert sc.box_violation <= prob.kkt_tol
    c, p = eq3_cost(prob, x0, y, np.asarray(sc.u))
    assert sc.cost == pytest.approx(c, rel=1e-10)
    assert sc.objective >= c + p - 1e-9  # objective adds the KKT penalty


def test_costate_answer_is_projected_into_the_box_exactly(solved) -> None:  # type: ignore[no-untyped-def]
    """The paper's method ends with a projection: its u meets eq. (4) with no tolerance, its states and costs
    are those of the projected u, and the penalty method's own violation is still reported."""
    raw = []
    for prob, x0, y, _, sc, _ in solved.values():
        umax = np.asarray(prob.u_max_mps2)
        assert np.all(np.abs(np.asarray(sc.u)) <= umax)  # exactly, no tolerance
        assert sc.box_violation == 0.0
        assert sc.box_violation_raw >= 0.0
        if sc.converged:
            assert sc.box_violation_raw <= prob.kkt_tol
        np.testing.assert_allclose(sc.x, model.rollout(x0, np.asarray(sc.u), prob.ts), rtol=1e-12, atol=1e-8)
        c, _ = eq3_cost(prob, x0, y, np.asarray(sc.u))
        assert sc.cost == pytest.approx(c, rel=1e-10)
        raw.append(sc.box_violation_raw)
    # the projection had something to do: the penalty alone leaves u outside the box on some instances
    assert max(raw) > 0.0


def test_newton_reports_no_violation_before_or_after() -> None:
    prob = NMPTCProblem(horizon=N, ts=TS, u_max_mps2=(1.0, 2.0))
    y = slot_ref(0.0, turn_from=1e9)
    sol = solve(prob, wingman_off_slot(y, 0.0, -50, 50, 25.0, 0.2), y)
    assert (sol.box_violation, sol.box_violation_raw) == (0.0, 0.0)
    assert np.max(np.abs(np.asarray(sol.u)[:, 0])) == 1.0  # the box is active, and met exactly


def test_warm_start_from_shift_inputs_takes_fewer_iterations_than_cold() -> None:
    prob = NMPTCProblem(horizon=N, ts=TS)
    y = slot_ref(0.0, turn_from=3.0)
    x = wingman_off_slot(y, 0.0, -50, 50, 25.0, 0.0)
    warm_it, cold_it = [], []
    warm = None
    for i in range(60):
        y = slot_ref(i * TS, turn_from=3.0)
        sw = solve(prob, x, y, warm)
        sc = solve(prob, x, y)
        assert sw.converged and sc.converged
        assert sw.objective == pytest.approx(sc.objective, rel=1e-6)
        warm_it.append(sw.iterations)
        cold_it.append(sc.iterations)
        warm = shift_inputs(sw.u)
        x = model.f_d(x, sw.u[0], TS)
    assert sum(warm_it[1:]) < sum(cold_it[1:])
    assert np.median(warm_it[1:]) < np.median(cold_it[1:])
    # and the costate method too
    pc = dataclasses.replace(prob, solver="costate")
    y = slot_ref(0.0, turn_from=3.0)
    x = wingman_off_slot(y, 0.0, -50, 50, 25.0, 0.0)
    s_prev = solve(pc, x, y)
    x1 = model.f_d(x, np.clip(s_prev.u[0], -5, 5), TS)
    y1 = slot_ref(TS, turn_from=3.0)
    assert solve(pc, x1, y1, shift_inputs(s_prev.u)).iterations < solve(pc, x1, y1).iterations


def test_translation_invariance_far_from_home() -> None:
    """The problem only depends on y_ref - position: 20 km away the answer is the same and still converges."""
    prob = NMPTCProblem(horizon=N, ts=TS)
    y = slot_ref(30.0, turn_from=0.0)
    x0 = wingman_off_slot(y, TURN_RATE * 30.0, -50, 50, 25.0, 0.0)
    shift = np.array([20_000.0, -15_000.0])
    for solver in ("newton", "costate"):
        pr = dataclasses.replace(prob, solver=solver)
        a = solve(pr, x0, y)
        xb = x0.copy()
        xb[2:4] += shift
        b = solve(pr, xb, y + shift)
        if solver == "newton":
            np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-9)
            np.testing.assert_allclose(b.x[:, 2:4], a.x[:, 2:4] + shift, rtol=0, atol=1e-6)
            assert b.cost == pytest.approx(a.cost, rel=1e-12)
            assert b.converged and a.converged
        else:
            # y + shift itself rounds at ~4e-12 m, and the cost-variation stop lands the
            # gradient method at a different point of the flat valley; only the cost agrees
            assert b.cost == pytest.approx(a.cost, rel=1e-4)


def test_newton_converges_every_tick_of_a_noisy_closed_loop() -> None:
    """Noisy state estimates make poor warm starts; the Newton solver still meets tol on every tick."""
    rng = np.random.default_rng(21)
    prob = NMPTCProblem(horizon=N, ts=TS)
    y = slot_ref(0.0, turn_from=5.0)
    x = wingman_off_slot(y, 0.0, -50, 50, 25.0, 0.0)
    warm = None
    iters = []
    for i in range(150):
        y = slot_ref(i * TS, turn_from=5.0)
        x_est = x + np.array([0.3, 0.01, 3.0, 3.0]) * rng.standard_normal(4)
        sol = solve(prob, x_est, y, warm)
        assert sol.converged, (i, sol.iterations, sol.projected_gradient_inf)
        iters.append(sol.iterations)
        warm = shift_inputs(sol.u)
        x = model.plant_step(x, np.asarray(sol.u[0]), TS, np.array([0.5, 0.01, 0.5, 0.5]), rng)
    assert max(iters) < prob.max_iter


def test_any_memory_layout_reuses_the_compiled_kernels() -> None:
    prob = NMPTCProblem(horizon=N, ts=TS)
    y = slot_ref(0.0, turn_from=1e9)
    x0 = wingman_off_slot(y, 0.0, -50, 50, 25.0, 0.0)
    ref = solve(prob, x0, y)
    before = len(kn.newton_solve.signatures)
    big = np.zeros((4, 3))
    big[:, 1] = x0
    sol = solve(prob, big[:, 1], np.asfortranarray(y), np.asfortranarray(ref.u)[::1])
    assert len(kn.newton_solve.signatures) == before
    np.testing.assert_allclose(sol.u, ref.u, rtol=0, atol=1e-9)
    sol = solve(prob, list(x0), y.tolist(), np.asfortranarray(shift_inputs(ref.u)))
    assert len(kn.newton_solve.signatures) == before


def test_shift_inputs() -> None:
    u = np.arange(10.0).reshape(5, 2)
    s = shift_inputs(u)
    np.testing.assert_array_equal(s, [[2, 3], [4, 5], [6, 7], [8, 9], [8, 9]])
    assert s.shape == u.shape
    np.testing.assert_array_equal(u, np.arange(10.0).reshape(5, 2))  # input untouched
    with pytest.raises(SolverError):
        shift_inputs(np.zeros((5, 3)))


def test_warm_start_is_clipped_into_the_box() -> None:
    prob = NMPTCProblem(horizon=10, max_iter=1)
    y = slot_ref(0.0, 1e9, n=10)
    x0 = np.array([25.0, 0.0, y[0, 0], y[0, 1]])
    sol = solve(prob, x0, y, np.full((10, 2), 100.0))
    assert np.all(np.abs(sol.u) <= np.asarray(prob.u_max_mps2))


def test_solution_is_frozen_and_read_only() -> None:
    prob = NMPTCProblem(horizon=5)
    y = slot_ref(0.0, 1e9, n=5)
    sol = solve(prob, np.array([25.0, 0.0, -60.0, 40.0]), y)
    assert sol.u.shape == (5, 2) and sol.x.shape == (6, 4)
    assert isinstance(sol.cost, float) and isinstance(sol.iterations, int) and isinstance(sol.converged, bool)
    with pytest.raises(dataclasses.FrozenInstanceError):
        sol.cost = 0.0  # type: ignore[misc]
    with pytest.raises(ValueError):
        sol.u[0, 0] = 1.0


# --------------------------------------------------------------------------- errors


@pytest.mark.parametrize("solver", ["newton", "costate"])
def test_bad_shapes_and_non_finite_inputs_raise_solver_error(solver: str) -> None:
    prob = NMPTCProblem(horizon=5, solver=solver)
    x0 = np.array([25.0, 0.0, 0.0, 0.0])
    y = np.zeros((6, 2))
    bad = [
        (x0[:3], y, None),
        (x0.reshape(2, 2), y, None),
        (x0, np.zeros((5, 2)), None),
        (x0, np.zeros((6, 3)), None),
        (x0, y, np.zeros((4, 2))),
        (x0, y, np.zeros(10)),
        (np.array([25.0, np.nan, 0.0, 0.0]), y, None),
        (np.array([np.inf, 0.0, 0.0, 0.0]), y, None),
        (x0, np.where(np.arange(12).reshape(6, 2) == 3, np.nan, 0.0), None),
        (x0, y, np.full((5, 2), np.inf)),
        (np.array([0.0, 0.0, 0.0, 0.0]), y, None),  # V = 0: f_d divides by V
        (np.array(["a", "b", "c", "d"]), y, None),
    ]
    for x_, y_, w_ in bad:
        with pytest.raises(SolverError):
            solve(prob, x_, y_, w_)


@pytest.mark.parametrize(
    ("field", "value"),
    [
        ("horizon", 0),
        ("horizon", 2.5),
        ("horizon", True),
        ("ts", 0.0),
        ("ts", -0.1),
        ("ts", float("nan")),
        ("q", (-1.0, 1.0)),
        ("q", (1.0,)),
        ("p", (1.0, -0.5)),
        ("r", (0.0, 0.1)),
        ("r", "ab"),
        ("u_max_mps2", (0.0, 1.0)),
        ("u_max_mps2", (5.0, float("inf"))),
        ("v_bounds_mps", (0.0, 10.0)),
        ("v_bounds_mps", (30.0, 20.0)),
        ("v_bounds_mps", (20.0, 20.0)),
        ("solver", "ipopt"),
        ("v_penalty", -1.0),
        ("tol", 0.0),
        ("max_iter", 0),
        ("active_eps", -1.0),
        ("costate_epsilon", 0.0),
        ("kkt_mu0", 0.0),
        ("kkt_growth", 1.0),
        ("kkt_mu_max", 1.0),
        ("kkt_tol", 0.0),
        ("costate_max_iter", 0),
        ("costate_memory", 0),
    ],
)
def test_bad_problem_fields_raise_value_error_naming_the_field(field: str, value: object) -> None:
    with pytest.raises(ValueError, match=rf"\b{field}\b"):
        NMPTCProblem(**{field: value})  # type: ignore[arg-type]


def test_problem_defaults_and_normalization() -> None:
    prob = NMPTCProblem(horizon=np.int64(20), q=[1, 2], solver="costate")  # type: ignore[arg-type]
    assert prob.horizon == 20 and isinstance(prob.horizon, int)
    assert prob.q == (1.0, 2.0)
    assert prob.params.flags.writeable is False
    assert hash(prob) == hash(dataclasses.replace(prob))
    assert prob == dataclasses.replace(prob)
    import pickle

    back = pickle.loads(pickle.dumps(prob))
    assert back == prob and back.params.flags.writeable is False
    np.testing.assert_array_equal(back.params, prob.params)
    d = dataclasses.asdict(prob)
    assert "_params" not in d and d["q"] == (1.0, 2.0) and d["horizon"] == 20


# --------------------------------------------------------------------------- numba cache


@pytest.mark.integration  # a process of its own
def test_import_and_solve_without_any_writable_numba_cache() -> None:
    """No cache locator at all (as with a read-only install and HOME): every kernel of every kernel module falls
    back to an in-memory cache at import, and one compiles and solves; no error, no warning escapes. (Compiling
    every kernel the same way adds nothing: the fallback is chosen at import, per kernel, checked here for all.)"""
    env = dict(os.environ)
    env["NUMBA_CACHE_LOCATOR_CLASSES"] = "ZipCacheLocator"  # never applies to a .py file
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    code = (
        "import importlib, json, pkgutil\n"
        "import numpy as np\n"
        "from numba.core.registry import CPUDispatcher\n"
        "import sitl_formation\n"
        "from sitl_formation.control.problem import NMPTCProblem\n"
        "from sitl_formation.control.solver import solve\n"
        "names = [m.name for m in pkgutil.walk_packages(sitl_formation.__path__, 'sitl_formation.')\n"
        "         if m.name.endswith('kernels')]\n"
        "kernels = [(n, k) for n in names for k, v in vars(importlib.import_module(n)).items()\n"
        "           if isinstance(v, CPUDispatcher) and v.__module__ == n]\n"
        "caches = {type(vars(importlib.import_module(n))[k]._cache).__name__ for n, k in kernels}\n"
        "s = solve(NMPTCProblem(horizon=5), np.array([25.0, 0, 0, 0]), np.ones((6, 2)))\n"
        "print(json.dumps([len(names), len(kernels), sorted(caches), bool(s.converged)]))\n"
    )
    res = subprocess.run(
        [sys.executable, "-W", "error", "-c", code], env=env, capture_output=True, text=True, timeout=300, check=False
    )
    assert res.returncode == 0, res.stderr
    n_modules, n_kernels, caches, converged = json.loads(res.stdout)
    assert n_modules >= 5 and n_kernels > 20, res.stdout  # every kernel module found, and its kernels
    assert caches == ["NullCache"] and converged, res.stdout
    assert "Warning" not in res.stderr


@pytest.mark.integration  # a process of its own
def test_import_does_not_compile() -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    code = (
        "import sitl_formation.control.solver as c, sitl_formation.control._kernels as kn\n"
        "print(len(kn.newton_solve.signatures), len(kn.costate_solve.signatures))\n"
    )
    res = subprocess.run(
        [sys.executable, "-W", "error", "-c", code], env=env, capture_output=True, text=True, timeout=120, check=False
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.split() == ["0", "0"]


def test_bench_instances_are_importable() -> None:
    from bench import bench_solver as mod  # the benchmark package, importable from the repository's root

    inst = mod.closed_loop_instances(3, 0)
    assert len(inst) == 3
    x0, y_ref = inst[0]
    assert x0.shape == (4,) and y_ref.shape == (N + 1, 2)
    slot = y_ref[0]
    assert math.hypot(*(x0[2:4] - slot)) == pytest.approx(math.hypot(50.0, 50.0))


# --------------------------------------------------------------------------- separation (issue 5)


def sep_penalty(prob: NMPTCProblem, xs: np.ndarray, others: np.ndarray) -> float:
    """1/2 w sum_{k=1..N} sum_j max(0, d_safe - ||p_k - o_kj||)^2, plain loops, NaN rows skipped."""
    d_safe = prob.sep_margin * prob.sep_min_m
    acc = 0.0
    for k in range(1, xs.shape[0]):
        for j in range(others.shape[1]):
            if np.isnan(others[k, j]).any():
                continue
            gap = d_safe - math.hypot(xs[k, 2] - others[k, j, 0], xs[k, 3] - others[k, j, 1])
            acc += max(gap, 0.0) ** 2
    return 0.5 * prob.sep_weight * acc


def total_with_sep(prob: NMPTCProblem, x0: np.ndarray, y_ref: np.ndarray, u: np.ndarray, others: np.ndarray) -> float:
    c, p = eq3_cost(prob, x0, y_ref, u)
    return c + p + sep_penalty(prob, model.rollout(x0, u, prob.ts), others)


def predicted_distances(xs: np.ndarray, others: np.ndarray) -> np.ndarray:
    """||p_k - o_kj|| for k = 1..N, (N, M), NaN where there is no prediction."""
    return np.hypot(xs[1:, None, 2] - others[1:, :, 0], xs[1:, None, 3] - others[1:, :, 1])


def others_around(rng: np.random.Generator, xs: np.ndarray, d_lo: float, d_hi: float) -> np.ndarray:
    """Three others per step: one at d_lo..d_hi of the predicted position (active), one far, one NaN on odd k."""
    n1 = xs.shape[0]
    ang = rng.uniform(-np.pi, np.pi, n1)
    dist = rng.uniform(d_lo, d_hi, n1)
    near = xs[:, 2:4] + dist[:, None] * np.column_stack([np.cos(ang), np.sin(ang)])
    far = xs[:, 2:4] + 500.0
    gone = np.where((np.arange(n1) % 2 == 1)[:, None], np.nan, xs[:, 2:4] + 3.0)
    return np.ascontiguousarray(np.stack([near, far, gone], axis=1))


def kernel_grad_sep(prob, x0, y_ref, u, others):  # type: ignore[no-untyped-def]
    n = u.shape[0]
    xs = np.empty((n + 1, 4))
    kn.rollout_into(x0, u, prob.ts, xs)
    lam = np.zeros((n + 1, 4))
    g = np.empty((n, 2))
    kn.gradient(xs, u, y_ref, prob.params, lam, g, others)
    return g, xs, lam


def test_separation_fields_defaults_and_validation() -> None:
    prob = NMPTCProblem()
    assert (prob.sep_min_m, prob.sep_weight, prob.sep_margin) == (15.0, 100.0, 1.5)
    assert prob.sep_safe_m == pytest.approx(22.5)
    assert prob.params[kn.P_DSAFE] == pytest.approx(22.5) and prob.params[kn.P_SEPW] == 100.0
    p2 = NMPTCProblem(sep_min_m=10, sep_weight=0, sep_margin=1)
    assert (p2.sep_min_m, p2.sep_weight, p2.sep_margin) == (10.0, 0.0, 1.0)
    assert isinstance(p2.sep_min_m, float)
    for field, value in [
        ("sep_min_m", 0.0),
        ("sep_min_m", -1.0),
        ("sep_min_m", float("nan")),
        ("sep_weight", -1.0),
        ("sep_weight", "a"),
        ("sep_margin", 0.99),
        ("sep_margin", float("inf")),
    ]:
        with pytest.raises(ValueError, match=rf"\b{field}\b"):
            NMPTCProblem(**{field: value})  # type: ignore[arg-type]


def test_separation_gradient_and_hessian_blocks_match_finite_differences() -> None:
    """The 2x2 blocks of one stage: gradient and exact Hessian (and its Gauss-Newton part) vs central differences."""
    rng = np.random.default_rng(31)
    d_safe = 22.5
    others = np.ascontiguousarray(rng.uniform(-8, 8, (1, 6, 2)))
    others[0, 4] = (100.0, 100.0)  # inactive
    others[0, 5] = np.nan  # no prediction: skipped
    h = 1e-5
    for _ in range(20):
        px, py = rng.uniform(-6, 6, 2)
        dists = np.hypot(px - others[0, :5, 0], py - others[0, :5, 1])
        if np.min(np.abs(dists - d_safe)) < 1e-3:
            continue  # the second derivative jumps at d_safe
        assert np.any(dists < d_safe)
        gx, gy = kn._sep_grad(px, py, others, 0, d_safe)
        cost = lambda a, b: 0.5 * kn._sep_cost(a, b, others, 0, d_safe)  # noqa: E731
        assert gx == pytest.approx((cost(px + h, py) - cost(px - h, py)) / (2 * h), rel=1e-6, abs=1e-6)
        assert gy == pytest.approx((cost(px, py + h) - cost(px, py - h)) / (2 * h), rel=1e-6, abs=1e-6)
        hxx, hxy, hyy = kn._sep_hess(px, py, others, 0, d_safe, True)
        gxp, gyp = kn._sep_grad(px + h, py, others, 0, d_safe)
        gxm, gym = kn._sep_grad(px - h, py, others, 0, d_safe)
        gxq, gyq = kn._sep_grad(px, py + h, others, 0, d_safe)
        gxr, gyr = kn._sep_grad(px, py - h, others, 0, d_safe)
        fd = np.array([[gxp - gxm, gxq - gxr], [gyp - gym, gyq - gyr]]) / (2 * h)
        np.testing.assert_allclose([[hxx, hxy], [hxy, hyy]], fd, rtol=1e-5, atol=1e-6)
        # Gauss-Newton part: sum_j n n' over the active ones, positive semidefinite
        gn = np.array(kn._sep_hess(px, py, others, 0, d_safe, False))
        act = dists < d_safe
        nv = np.column_stack([px - others[0, :5, 0], py - others[0, :5, 1]])[act] / dists[act, None]
        np.testing.assert_allclose(
            gn, [np.sum(nv[:, 0] ** 2), np.sum(nv[:, 0] * nv[:, 1]), np.sum(nv[:, 1] ** 2)], rtol=1e-12, atol=1e-12
        )
    # on top of another vehicle (d < 1e-6): a fixed direction, finite values
    on = np.zeros((1, 1, 2))
    assert kn._sep_grad(0.0, 0.0, on, 0, d_safe) == (-d_safe, 0.0)
    assert kn._sep_hess(0.0, 0.0, on, 0, d_safe, True) == (1.0, 0.0, 0.0)


def test_kernel_objective_and_gradient_with_separation_match_direct_reference_and_fd() -> None:
    rng = np.random.default_rng(32)
    n = 20
    prob = NMPTCProblem(horizon=n, q=(1.0, 2.0), r=(0.1, 0.3), p=(10.0, 5.0), v_bounds_mps=(24.0, 26.0))
    for _ in range(3):
        x0, y_ref, u = random_interior_point(rng, n)
        xs = model.rollout(x0, u, TS)
        others = others_around(rng, xs, 2.0, 21.0)
        g, xs_k, _ = kernel_grad_sep(prob, x0, y_ref, u, others)
        active = np.nan_to_num(predicted_distances(xs_k, others), nan=1e9) < prob.sep_safe_m
        assert active.sum() >= n // 2  # many active separation terms
        c, p = kn.objective(xs_k, u, y_ref, prob.params, others)
        c_ref, p_ref = eq3_cost(prob, x0, y_ref, u)
        assert c == pytest.approx(c_ref, rel=1e-12)  # the cost is eq. (3) alone
        assert p == pytest.approx(p_ref + sep_penalty(prob, xs_k, others), rel=1e-12)
        # without others: the same numbers as before the term existed
        assert kn.objective(xs_k, u, y_ref, prob.params) == pytest.approx((c_ref, p_ref), rel=1e-12)
        c2, p2, g_ref, _ = reference_objective_and_gradient(prob, x0, y_ref, u, others)
        assert (c2, p2) == pytest.approx((c, p), rel=1e-12)
        np.testing.assert_allclose(g, g_ref, rtol=1e-10, atol=1e-9)
        h = 1e-6
        g_fd = np.empty_like(u)
        for k in range(n):
            for j in range(2):
                e = np.zeros_like(u)
                e[k, j] = h
                g_fd[k, j] = (
                    total_with_sep(prob, x0, y_ref, u + e, others) - total_with_sep(prob, x0, y_ref, u - e, others)
                ) / (2 * h)
        scale = max(1.0, float(np.max(np.abs(g))))
        np.testing.assert_allclose(g, g_fd, rtol=0, atol=1e-6 * scale)
        assert np.max(np.abs(g - kernel_grad(prob, x0, y_ref, u)[0])) > 1e-2 * scale  # the term matters


def dense_fd_hessian_sep(prob, x0, y_ref, u, others):  # type: ignore[no-untyped-def]
    n = u.shape[0]
    h = 1e-5
    hess = np.empty((2 * n, 2 * n))
    for i in range(2 * n):
        e = np.zeros(2 * n)
        e[i] = h
        gp = kernel_grad_sep(prob, x0, y_ref, u + e.reshape(n, 2), others)[0]
        gm = kernel_grad_sep(prob, x0, y_ref, u - e.reshape(n, 2), others)[0]
        hess[:, i] = ((gp - gm) / (2 * h)).ravel()
    return 0.5 * (hess + hess.T)


@pytest.mark.parametrize("seed", [41, 42, 43, 44])
def test_riccati_direction_with_separation_equals_dense_exact_hessian_direction(seed: int) -> None:
    """Active separation terms with both Hessian parts (the radial e e'/d^2 and the negative tangential one)."""
    rng = np.random.default_rng(seed)
    n = 15
    prob = NMPTCProblem(horizon=n, sep_weight=1.0)  # keeps the exact Hessian positive definite here
    x0, y_ref, u = random_interior_point(rng, n)
    xs = model.rollout(x0, u, TS)
    others = others_around(rng, xs, 8.0, 20.0)
    dist = np.nan_to_num(predicted_distances(xs, others), nan=1e9)
    assert np.all(dist[:, 0] < prob.sep_safe_m) and np.all(np.abs(dist - prob.sep_safe_m) > 1e-2)
    g, xs, lam = kernel_grad_sep(prob, x0, y_ref, u, others)
    hess = dense_fd_hessian_sep(prob, x0, y_ref, u, others)
    assert np.linalg.eigvalsh(hess)[0] > 0.0
    # the separation curvature is a real part of this Hessian (20..55 % of its largest entry here)
    assert np.max(np.abs(hess - dense_fd_hessian(prob, x0, y_ref, u))) > 0.1 * np.max(np.abs(hess))
    kgain, kff, d = np.empty((n, 2, 4)), np.empty((n, 2)), np.empty((n, 2))
    for trial in range(2):
        free = np.ones((n, 2), dtype=np.bool_)
        if trial == 1:
            free[rng.integers(0, n, 4), rng.integers(0, 2, 4)] = False
            free[rng.integers(0, n), :] = False
        assert kn.newton_direction(xs, u, lam, g, free, prob.params, True, kgain, kff, d, others)
        f = free.ravel()
        d_dense = np.zeros(2 * n)
        d_dense[f] = -np.linalg.solve(hess[np.ix_(f, f)], g.ravel()[f])
        np.testing.assert_allclose(d.ravel(), d_dense, rtol=0, atol=1e-5 * max(1.0, float(np.max(np.abs(d_dense)))))


def test_riccati_pd_check_catches_an_indefinite_separation_hessian_and_gauss_newton_descends() -> None:
    """Deep inside d_safe the tangential term -(d_safe - d)/d makes the Hessian indefinite: the exact
    Riccati pass must refuse (its stagewise test is the positive definiteness of the reduced Hessian), and
    the Gauss-Newton one (with only w e e'/d^2) must still give a descent direction."""
    rng = np.random.default_rng(45)
    n = 15
    prob = NMPTCProblem(horizon=n)
    seen_indefinite = 0
    for _ in range(6):
        x0, y_ref, u = random_interior_point(rng, n)
        xs = model.rollout(x0, u, TS)
        others = others_around(rng, xs, 2.0, 10.0)
        g, xs, lam = kernel_grad_sep(prob, x0, y_ref, u, others)
        hess = dense_fd_hessian_sep(prob, x0, y_ref, u, others)
        lo = np.linalg.eigvalsh(hess)[0]
        free = np.ones((n, 2), dtype=np.bool_)
        buf = np.empty((n, 2, 4)), np.empty((n, 2))
        d = np.empty((n, 2))
        ok = kn.newton_direction(xs, u, lam, g, free, prob.params, True, *buf, d, others)
        if lo < -1e-3 * np.max(np.abs(hess)):
            seen_indefinite += 1
            assert not ok
        elif ok:
            assert lo > -1e-6 * np.max(np.abs(hess))
        assert kn.newton_direction(xs, u, lam, g, free, prob.params, False, *buf, d, others)
        assert float(np.sum(g * d)) < 0.0
    assert seen_indefinite >= 3


def _on_path(sol: Solution, k: int, left: float) -> np.ndarray:
    """The point ``left`` m to the left of the predicted path at step k."""
    path = np.asarray(sol.x[:, 2:4])
    t = path[k + 1] - path[k - 1]
    t = t / np.linalg.norm(t)
    return path[k] + left * np.array([-t[1], t[0]])


def _stationary(point: np.ndarray, n: int = N) -> np.ndarray:
    return np.ascontiguousarray(np.broadcast_to(point, (n + 1, 1, 2)))


def test_head_on_a_stationary_vehicle_on_the_straight_path_is_avoided() -> None:
    """A far join (190 m off the slot) whose predicted path runs over a stationary vehicle (2 m off it, at k = 35).

    Without ``others`` the path passes 2 m from it; with it every predicted position keeps at least
    0.9 sep_min_m (the penalty is soft; in fact it stays above d_min here) and the tracking cost J
    rises by under 5 % (about 1.6 %). The relative price of the detour depends on J: the same
    detour costs about 9 % of the smaller J of a 70 m join (instance head_on_70m below).
    """
    prob, x0, y = next((p, x, yy) for name, p, x, yy in INSTANCES if name == "far_150m")
    free = solve(prob, x0, y)
    others = _stationary(_on_path(free, 35, -2.0))
    assert np.nanmin(predicted_distances(np.asarray(free.x), others)) < prob.sep_min_m
    assert free.min_separation_m == math.inf  # no others given
    sol = solve(prob, x0, y, others=others)
    assert sol.converged
    dist = predicted_distances(np.asarray(sol.x), others)
    assert np.all(dist >= 0.9 * prob.sep_min_m), np.min(dist)
    assert sol.min_separation_m == pytest.approx(float(np.min(dist)), rel=1e-12)
    assert sol.cost <= 1.05 * free.cost
    assert sol.cost > free.cost  # it did swerve
    c, p = eq3_cost(prob, x0, y, np.asarray(sol.u))
    assert sol.cost == pytest.approx(c, rel=1e-10)  # cost: eq. (3) alone
    assert sol.objective == pytest.approx(c + p + sep_penalty(prob, np.asarray(sol.x), others), rel=1e-10)


def _sep_instances() -> list[tuple[str, NMPTCProblem, np.ndarray, np.ndarray, np.ndarray]]:
    inst = {name: (p, x, yy) for name, p, x, yy in INSTANCES}
    out = []
    prob, x0, y = inst["far_150m"]
    out.append(("head_on_far", prob, x0, y, _stationary(_on_path(solve(prob, x0, y), 35, -2.0))))
    prob, x0, y = inst["straight_70m"]
    free = solve(prob, x0, y)
    out.append(("head_on_70m", prob, x0, y, _stationary(_on_path(free, 35, -2.0))))
    # another vehicle flying east at 25 m/s across the predicted path, 5 m ahead of it at k = 25
    p25 = free.x[25, 2:4]
    t = TS * np.arange(N + 1)
    out.append(("crossing", prob, x0, y, np.column_stack([p25[0] + 5.0 + 0 * t, p25[1] + 25.0 * (t - 2.5)])[:, None]))
    # joining a block of 8 neighbours holding their slots 35 m apart in a turn; one unpredicted after k = 30
    y = slot_ref(30.0, turn_from=0.0)
    psi = TURN_RATE * (30.0 + TS * np.arange(N + 1))
    c, s = np.cos(psi), np.sin(psi)
    blk = [
        np.column_stack([y[:, 0] + 35 * (f * c - r * s), y[:, 1] + 35 * (f * s + r * c)])
        for f in (-1, 0, 1)
        for r in (-1, 0, 1)
        if (f, r) != (0, 0)
    ]
    nb = np.stack(blk, axis=1)
    nb[31:, 2] = np.nan
    out.append(("neighbours_8", prob, wingman_off_slot(y, TURN_RATE * 30.0, -80, 0, 25.0, 0.0), y, nb))
    return out


SEP_INSTANCES = _sep_instances()


@pytest.fixture(scope="module")
def solved_sep() -> dict[str, tuple[NMPTCProblem, np.ndarray, np.ndarray, np.ndarray, Solution, Solution, Solution]]:
    out = {}
    for name, prob, x0, y, oth in SEP_INSTANCES:
        sn = solve(prob, x0, y, others=oth)
        sc = solve(dataclasses.replace(prob, solver="costate"), x0, y, others=oth)
        cold = solve_reference(prob, x0, y, others=oth)
        polish = solve_reference(prob, x0, y, sn.u, others=oth)
        best = cold if cold.objective <= polish.objective else polish
        out[name] = (prob, x0, y, oth, sn, sc, best)
    return out


@pytest.mark.parametrize("name", [i[0] for i in SEP_INSTANCES])
def test_newton_with_others_reaches_the_reference_optimum(name: str, solved_sep):  # type: ignore[no-untyped-def]
    prob, x0, y, oth, sn, _, ref = solved_sep[name]
    assert sn.converged and sn.projected_gradient_inf <= prob.tol
    assert np.all(np.abs(sn.u) <= np.asarray(prob.u_max_mps2))
    gap = (sn.objective - ref.objective) / max(abs(ref.objective), 1.0)
    assert abs(gap) <= 1e-3, gap
    # the free path would come closer than d_min; this one keeps 0.9 d_min
    free = solve(prob, x0, y)
    assert np.nanmin(predicted_distances(np.asarray(free.x), oth)) < prob.sep_min_m
    assert sn.min_separation_m >= 0.9 * prob.sep_min_m
    for s in (sn, ref):
        closest = float(np.nanmin(predicted_distances(np.asarray(s.x), oth)))
        assert s.min_separation_m == pytest.approx(closest, rel=1e-12)
    c, p = eq3_cost(prob, x0, y, np.asarray(sn.u))
    assert sn.cost == pytest.approx(c, rel=1e-10)
    assert sn.objective == pytest.approx(c + p + sep_penalty(prob, np.asarray(sn.x), oth), rel=1e-10)
    _, _, g, _ = reference_objective_and_gradient(prob, x0, y, np.asarray(sn.u), oth)
    umax = np.asarray(prob.u_max_mps2)
    assert np.max(np.abs(sn.u - np.clip(sn.u - g, -umax, umax))) <= 10 * prob.tol


@pytest.mark.parametrize("name", [i[0] for i in SEP_INSTANCES])
def test_costate_with_others_within_one_percent_of_newton(name: str, solved_sep):  # type: ignore[no-untyped-def]
    prob, x0, y, oth, sn, sc, _ = solved_sep[name]
    assert sc.solver == "costate"
    assert abs(sc.objective - sn.objective) <= 0.01 * max(abs(sn.objective), 1.0), (sc.objective, sn.objective)
    assert sc.min_separation_m >= 0.9 * prob.sep_min_m
    c, p = eq3_cost(prob, x0, y, np.asarray(sc.u))
    assert sc.cost == pytest.approx(c, rel=1e-10)
    assert sc.objective >= c + p + sep_penalty(prob, np.asarray(sc.x), oth) - 1e-9  # + the KKT penalty


@pytest.mark.parametrize("solver", ["newton", "costate"])
def test_nan_rows_of_others_are_ignored(solver: str) -> None:
    prob, x0, y, oth = next((p, x, yy, o) for name, p, x, yy, o in SEP_INSTANCES if name == "head_on_70m")
    prob = dataclasses.replace(prob, solver=solver)
    base = solve(prob, x0, y, others=oth)
    # a vehicle never predicted, and one whose predictions beyond k = 3 (or one coordinate) are missing
    extra = np.full((N + 1, 3, 2), np.nan)
    extra[:4, 1] = oth[:4, 0] + 1.0
    extra[:, 2, 0] = oth[:, 0, 0]
    extra[1:4, 1] = np.nan  # k = 0 is never used: only k = 0 is left
    more = np.concatenate([oth, extra], axis=1)
    sol = solve(prob, x0, y, others=more)
    np.testing.assert_array_equal(sol.u, base.u)
    assert (sol.objective, sol.iterations, sol.min_separation_m) == (
        base.objective,
        base.iterations,
        base.min_separation_m,
    )
    # nothing predicted at all, or M = 0, or sep_weight = 0: the problem without the term
    plain = solve(prob, x0, y)
    for others in (np.full((N + 1, 2, 2), np.nan), np.zeros((N + 1, 0, 2))):
        s = solve(prob, x0, y, others=others)
        np.testing.assert_array_equal(s.u, plain.u)
        assert s.objective == plain.objective and s.min_separation_m == math.inf
    s = solve(dataclasses.replace(prob, sep_weight=0.0), x0, y, others=oth)
    np.testing.assert_array_equal(s.u, plain.u)
    assert s.objective == plain.objective
    assert s.min_separation_m == pytest.approx(float(np.nanmin(predicted_distances(np.asarray(plain.x), oth))))
    # the reference skips them too
    ref = reference_objective_and_gradient(prob, x0, y, np.asarray(base.u), more)
    ref0 = reference_objective_and_gradient(prob, x0, y, np.asarray(base.u), oth)
    assert ref[:2] == pytest.approx(ref0[:2], rel=1e-14)  # (numpy's pairwise sums: rounding only)
    np.testing.assert_allclose(ref[2], ref0[2], rtol=1e-13, atol=1e-12)


def test_others_on_top_of_the_vehicle_and_far_from_home_stay_finite() -> None:
    prob = NMPTCProblem(horizon=N, ts=TS)
    y = slot_ref(30.0, turn_from=0.0)
    x0 = wingman_off_slot(y, TURN_RATE * 30.0, -50, 50, 25.0, 0.0)
    free = solve(prob, x0, y)
    others = np.ascontiguousarray(np.asarray(free.x)[:, None, 2:4])  # exactly on every predicted position
    sol = solve(prob, x0, y, others=others)
    assert np.isfinite(sol.objective) and sol.objective < total_with_sep(prob, x0, y, np.asarray(free.u), others)
    # translation invariance holds with others too
    shift = np.array([20_000.0, -15_000.0])
    oth = _stationary(_on_path(free, 30, 3.0))
    a = solve(prob, x0, y, others=oth)
    xb = x0.copy()
    xb[2:4] += shift
    b = solve(prob, xb, y + shift, others=oth + shift)
    assert a.converged and b.converged
    np.testing.assert_allclose(b.u, a.u, rtol=0, atol=1e-8)
    assert b.objective == pytest.approx(a.objective, rel=1e-10)


def test_closed_loop_join_past_a_wingman_holding_its_slot_keeps_the_distance() -> None:
    """Trail formation: the joining wingman starts 150 m behind its slot, 3 m off the line, and another
    wingman holds the slot 60 m behind it, in between. Warm-started ticks on the design model: the flown
    distance never goes below 0.9 d_min, and the wingman reaches its slot."""
    prob = NMPTCProblem(horizon=N, ts=TS)

    def slot(t: np.ndarray, fwd: float) -> np.ndarray:
        return np.column_stack([V_LEADER * t + fwd, np.full_like(t, 50.0)])

    x = np.array([25.0, 0.0, -200.0, 53.0])
    warm = None
    flown = []
    for i in range(150):
        t = i * TS + TS * np.arange(N + 1)
        sol = solve(prob, x, slot(t, -50.0), warm, slot(t, -110.0)[:, None, :])
        assert sol.converged, i
        warm = shift_inputs(sol.u)
        x = model.f_d(x, sol.u[0], TS)
        flown.append(math.hypot(*(x[2:4] - slot(np.array([(i + 1) * TS]), -110.0)[0])))
    assert min(flown) >= 0.9 * prob.sep_min_m
    assert math.hypot(*(x[2:4] - slot(np.array([150 * TS]), -50.0)[0])) < 5.0


@pytest.mark.parametrize("solver", ["newton", "costate"])
def test_bad_others_raise_solver_error(solver: str) -> None:
    prob = NMPTCProblem(horizon=5, solver=solver)
    x0 = np.array([25.0, 0.0, 0.0, 0.0])
    y = np.zeros((6, 2))
    for bad in (
        np.zeros((5, 1, 2)),
        np.zeros((6, 1, 3)),
        np.zeros((6, 2)),
        np.zeros((6, 1, 2, 1)),
        np.zeros(12),
        np.full((6, 1, 2), np.inf),
        np.array([[["a", "b"]]] * 6),
        3.0,
    ):
        with pytest.raises(SolverError, match="others"):
            solve(prob, x0, y, others=bad)
    with pytest.raises(SolverError, match="others"):
        solve_reference(prob, x0, y, others=np.zeros((5, 1, 2)))


def test_bench_others_near_path() -> None:
    from bench import bench_solver as mod  # the benchmark package, importable from the repository's root

    path = np.column_stack([np.linspace(0, 1000, 400), np.zeros(400)])
    oth = mod.others_near_path(path, 9, 0)
    assert oth.shape == (N + 1, 9, 2) and oth.flags.c_contiguous
    np.testing.assert_array_equal(oth[0], oth[-1])  # stationary
    assert np.all((np.abs(oth[0, :, 1]) >= 5.0) & (np.abs(oth[0, :, 1]) <= 45.0))
    gaps = np.hypot(*(oth[0, :, None] - oth[0, None]).transpose(2, 0, 1))
    assert np.min(gaps[~np.eye(9, dtype=bool)]) >= 35.0
    np.testing.assert_array_equal(mod.others_near_path(path, 9, 0), oth)  # fixed


@pytest.mark.integration  # a process of its own
def test_warmup_compiles_the_separation_kernels_unless_told_not_to() -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    code = (
        "import sitl_formation.control.solver as c, sitl_formation.control._kernels as kn\n"
        "sigs = lambda: [len(f.signatures) for f in (kn.newton_solve, kn.newton_solve_sep, kn.costate_solve_sep)]\n"
        "c.warmup(separation=False)\n"
        "print(*sigs())\n"
        "c.warmup()\n"
        "print(*sigs())\n"
    )
    res = subprocess.run(
        [sys.executable, "-W", "error", "-c", code], env=env, capture_output=True, text=True, timeout=300, check=False
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.splitlines() == ["1 0 0", "1 1 1"]


@pytest.mark.parametrize("solver", ["newton", "costate"])
def test_a_warm_start_that_brakes_to_a_standstill_is_a_solver_error_and_a_cold_start_solves(solver: str) -> None:
    # eq. (2) divides by V: from 1 m/s, two samples of -5 m/s^2 reach exactly 0 m/s
    p = dataclasses.replace(NMPTCProblem(), solver=solver)
    n = p.horizon
    x0 = np.array([1.0, 0.0, 0.0, 0.0])
    y_ref = np.zeros((n + 1, 2))
    y_ref[:, 0] = -200.0  # behind: a plan that brakes
    braking = np.tile([-p.u_max_mps2[0], 0.0], (n, 1))
    with pytest.raises(SolverError, match="the predicted speed reached 0 m/s"):
        solve(p, x0, y_ref, warm=braking)
    sol = solve(p, x0, y_ref, warm=None)
    assert np.all(np.isfinite(sol.u)) and sol.u[0, 0] > 0.0  # from a cold start: speed up first


def test_the_brain_flies_on_when_its_warm_start_brakes_to_a_standstill() -> None:
    from sitl_formation.brain.vehicle import Readings, VehicleBrain, brain_config
    from sitl_formation.config.load import load_scenario

    brain = VehicleBrain(brain_config(load_scenario("paper"), 2, None))
    z = np.array([0.2, 0.0, -50.0, -50.0])  # nearly stopped (a slow one that coasted, braking): V clamped to 1
    none = Readings(z, np.empty(0, dtype=int), np.empty((0, 2)))
    for k in range(3):
        brain.step(100 * k, none, [])
    brain._warm = np.tile([-5.0, 0.0], (brain.config.problem.horizon, 1))
    res = brain.step(300, none, [])  # the warm start fails; solved again from a cold start
    assert brain.cold_restarts == 1 and np.all(np.isfinite(res.command))
