"""Guidance: the reference path, slots in the leader's frame, peer prediction."""

import numpy as np
import pytest

from sitl_formation.guidance import path as guidance
from sitl_formation.plant import model


@pytest.mark.parametrize("path_pose", [guidance.path_pose, guidance.path_pose_many], ids=["kernel", "numpy"])
def test_path_level_turn_level(path_pose):
    rate = np.deg2rad(3.0)
    segs = [(40.0, 0.0), (40.0, rate), (10.0, 0.0)]
    pos, hdg = path_pose(np.array([0.0, 40.0, 80.0, 100.0, 200.0]), 25.0, 0.0, (0.0, 0.0), segs)
    r = 25.0 / rate
    np.testing.assert_allclose(pos[1], [1000.0, 0.0])
    np.testing.assert_allclose(pos[2], [1000.0 + r * np.sin(2 * np.pi / 3), r * (1 - np.cos(2 * np.pi / 3))])
    np.testing.assert_allclose(hdg, np.deg2rad([0, 0, 120, 120, 120]))
    # after the turn the path is level flight at 120 deg, extended past its last segment
    d = pos[4] - pos[3]
    np.testing.assert_allclose(d, 25.0 * 100.0 * np.array([np.cos(hdg[3]), np.sin(hdg[3])]))


@pytest.mark.parametrize("path_pose", [guidance.path_pose, guidance.path_pose_many], ids=["kernel", "numpy"])
def test_path_is_continuous_and_at_speed(path_pose):
    t = np.arange(0.0, 150.0, 0.1)
    pos, _ = path_pose(t, 25.0, 0.3, (5.0, -5.0), [(40.0, 0.0), (40.0, np.deg2rad(-3)), (1.0, 0.0)])
    step = np.linalg.norm(np.diff(pos, axis=0), axis=1)
    np.testing.assert_allclose(step, 2.5, rtol=1e-4)
    np.testing.assert_allclose(pos[0], [5.0, -5.0])


@pytest.mark.parametrize("psi", [0.0, np.pi / 2, np.pi, -np.pi / 2, 0.7])
def test_slot_in_leader_frame(psi):
    lead = np.array([[25.0, psi, 100.0, 200.0]])
    behind_right = guidance.slot_positions(lead, (-50.0, 50.0))[0] - lead[0, 2:]
    fwd = np.array([np.cos(psi), np.sin(psi)])
    right = np.array([-np.sin(psi), np.cos(psi)])
    np.testing.assert_allclose(behind_right, -50 * fwd + 50 * right, atol=1e-9)
    # "right" is 90 deg clockwise from forward, seen from above (north to east)
    if psi == 0.0:
        np.testing.assert_allclose(right, [0.0, 1.0], atol=1e-12)


def test_predict_from_plans_equals_predict_from_plan_of_each_to_the_bit():
    rng = np.random.default_rng(3)
    x0s = [
        np.array([rng.uniform(15, 35), rng.uniform(-3, 3), rng.normal(0, 500), rng.normal(0, 500)]) for _ in range(6)
    ]
    plans = [rng.normal(0, 2, (m, 2)) for m in (50, 50, 7, 1, 0, 80)]  # held past the end; none: zero inputs
    ages = [0, 3, 12, 1, 2, 0]
    got = guidance.predict_from_plans(x0s, plans, ages, 50, 0.1)
    assert got.shape == (6, 51, 4)
    for i in range(6):
        assert np.array_equal(got[i], guidance.predict_from_plan(x0s[i], plans[i], ages[i], 50, 0.1)), i
    assert guidance.predict_from_plans([], [], [], 50, 0.1).shape == (0, 51, 4)
    with pytest.raises(ValueError, match="age_steps must be >= 0"):
        guidance.predict_from_plans(x0s[:1], plans[:1], [-1], 50, 0.1)


def test_predict_from_plan_skips_the_age():
    rng = np.random.default_rng(0)
    x0 = np.array([25.0, 0.2, 0.0, 0.0])
    u = rng.normal(0, 1, (50, 2))
    full = model.rollout(x0, np.vstack([u, np.repeat(u[-1:], 10, axis=0)]), 0.1)
    for age in (0, 1, 5):
        p = guidance.predict_from_plan(x0, u, age, 50, 0.1)
        assert p.shape == (51, 4)
        np.testing.assert_allclose(p, full[age : age + 51], atol=1e-9)
