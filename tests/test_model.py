"""The point-mass model of eq. (1)-(2): Jacobians, rollout, plant integration."""

import numpy as np
import pytest

from sitl_formation.plant import model


def _fd_jac(fun, z, eps=1e-6):
    f0 = fun(z)
    out = np.empty((f0.size, z.size))
    for i in range(z.size):
        dz = np.zeros_like(z)
        dz[i] = eps
        out[:, i] = (fun(z + dz) - fun(z - dz)) / (2 * eps)
    return out


@pytest.mark.parametrize("seed", range(5))
def test_jacobians_match_finite_differences(seed):
    rng = np.random.default_rng(seed)
    x = np.array([rng.uniform(15, 40), rng.uniform(-np.pi, np.pi), rng.normal(0, 100), rng.normal(0, 100)])
    u = rng.uniform(-5, 5, 2)
    ts = 0.1
    a, b = model.jac_f_d(x, u, ts)
    np.testing.assert_allclose(a, _fd_jac(lambda z: model.f_d(z, u, ts), x), atol=1e-7)
    np.testing.assert_allclose(b, _fd_jac(lambda z: model.f_d(x, z, ts), u), atol=1e-7)


def test_frames_heading_north_and_east():
    # psi = 0 flies north (+x), psi = pi/2 flies east (+y); positive u2 turns right (psi grows).
    xd = model.f_c(np.array([20.0, 0.0, 0.0, 0.0]), np.array([0.0, 2.0]))
    assert xd[model.IX] == pytest.approx(20.0) and xd[model.IY] == pytest.approx(0.0)
    assert xd[model.IPSI] == pytest.approx(0.1)
    xd = model.f_c(np.array([20.0, np.pi / 2, 0.0, 0.0]), np.zeros(2))
    assert xd[model.IX] == pytest.approx(0.0, abs=1e-12) and xd[model.IY] == pytest.approx(20.0)


def test_vectorized_rollout_equals_iterating_f_d():
    rng = np.random.default_rng(3)
    x0 = np.array([25.0, 0.4, 10.0, -20.0])
    u = rng.normal(0, 2, (50, 2))
    xs = model.rollout(x0, u, 0.1)
    x = x0.copy()
    for k in range(50):
        x = model.f_d(x, u[k], 0.1)
        np.testing.assert_allclose(xs[k + 1], x, rtol=1e-12, atol=1e-9)


def test_rk4_plant_flies_a_circle_without_noise():
    # A steady turn: V = 20, u2 = V^2 / R with R = 200 m; after one full period the UAV is back.
    v, r = 20.0, 200.0
    x = np.array([v, 0.0, 0.0, 0.0])
    u = np.array([0.0, v * v / r])
    period = 2 * np.pi * r / v
    n = int(round(period / 0.1))
    rng = np.random.default_rng(0)
    for _ in range(n):
        x = model.plant_step(x, u, 0.1, np.zeros(4), rng, substeps=1)
    # n * 0.1 differs from the period by < 0.05 s: that is < 1 m along the arc.
    assert np.hypot(x[model.IX], x[model.IY]) < 1.0


def test_plant_noise_is_seeded_and_scaled():
    x0 = np.array([25.0, 0.0, 0.0, 0.0])
    w = np.array([0.2, 0.01, 0.5, 0.5])
    a = [model.plant_step(x0, np.zeros(2), 0.1, w, np.random.default_rng(7)) for _ in range(2)]
    np.testing.assert_array_equal(a[0], a[1])
    rng = np.random.default_rng(1)
    dv = np.array([model.plant_step(x0, np.zeros(2), 0.1, w, rng)[model.IV] - 25.0 for _ in range(4000)])
    assert np.std(dv) == pytest.approx(0.1 * 0.2, rel=0.06)  # w_k = Ts w(t)


@pytest.mark.parametrize("a,expected", [(np.pi, np.pi), (-np.pi, np.pi), (3 * np.pi / 2, -np.pi / 2), (0.3, 0.3)])
def test_wrap_angle(a, expected):
    assert model.wrap_angle(a) == pytest.approx(expected)
