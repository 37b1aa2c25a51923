"""Who follows whom: the scenario's ``follows`` tree, its generation and checks, and the brain's anchor.

A wingman's slot stays in the leader's frame; the tree says whose prediction its reference is built from
(the followed vehicle's track plus the slot difference) and how it falls back up the tree before it is lost.
Over a live link the leader's own plan comes first, so a flight with a tree equals one without it until a
link dies.
"""

from __future__ import annotations

import numpy as np
import pytest

from sitl_formation.brain.vehicle import Readings, VehicleBrain, brain_config
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import Scenario, formation_follows, formation_slots, initial_state
from sitl_formation.errors import ScenarioError
from sitl_formation.estimation.ekf import TrackerBank, predict_constant
from sitl_formation.guidance.path import slot_positions
from sitl_formation.messages.types import PeerReport
from sitl_formation.names import COMM, LOST, RADAR
from sitl_formation.state import IX, IY

# --------------------------------------------------------------------------- generation


@pytest.mark.parametrize(
    ("pattern", "wingmen", "columns", "expected"),
    [
        ("vee", 6, None, (0, 0, 1, 2, 3, 4)),  # the one ahead on its own arm
        ("echelon", 4, None, (0, 1, 2, 3)),  # the one before it
        ("line", 5, None, (0, 0, 1, 2, 3)),  # the one inside it on its side
        ("grid", 5, 2, (0, 0, 1, 2, 3)),  # the front row the leader, then the one ahead in its column
        ("grid", 7, 3, (0, 0, 0, 1, 2, 3, 5)),  # the partial last row (centred): the nearest ahead
    ],
)
def test_formation_follows_the_nearest_vehicle_ahead(
    pattern: str, wingmen: int, columns: int | None, expected: tuple[int, ...]
) -> None:
    slots = formation_slots(pattern, wingmen, 50.0, columns=columns)  # type: ignore[arg-type]
    assert formation_follows(slots) == expected


def test_formation_follows_ahead_in_the_scenario() -> None:
    sc = load_scenario("vee-10", overrides={"formation.follows": "ahead"})
    assert [(w.sysid, w.follows) for w in sc.wingmen] == [
        (2, 1),
        (3, 1),
        (4, 2),
        (5, 3),
        (6, 4),
        (7, 5),
        (8, 6),
        (9, 7),
        (10, 8),
    ]
    assert sc.follow_chain(10) == (8, 6, 4, 2, 1) and sc.follow_chain(2) == (1,) and sc.follow_chain(1) == ()
    # the default and "leader": every wingman follows the leader, as the paper's
    for over in ({}, {"formation.follows": "leader"}):
        assert all(w.follows == 1 for w in load_scenario("vee-10", overrides=over).wingmen)
    echelon = load_scenario(
        "vee-10", overrides={"formation.follows": "ahead", "formation.pattern": "echelon", "formation.wingmen": 4}
    )
    assert [w.follows for w in echelon.wingmen] == [1, 2, 3, 4]


def test_bad_follow_rule_is_one_line() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("vee-10", overrides={"formation.follows": "ahaed"})
    assert str(info.value) == (
        "packaged:vee-10 (override): formation.follows: must be one of 'ahead' | 'leader', got 'ahaed' (did you mean 'ahead'?)"
    )


# --------------------------------------------------------------------------- listed trees


def test_a_listed_wingman_may_follow_a_wingman() -> None:
    sc = load_scenario("paper", overrides={"vehicles[2].follows": 2})  # the paper lists both following 1
    assert [w.follows for w in sc.wingmen] == [1, 2] and sc.follow_chain(3) == (2, 1)
    cfg = brain_config(sc, 3)
    assert cfg.follows == 2 and cfg.chain == ((2, (-50.0, -50.0)), (1, (0.0, 0.0)))
    assert brain_config(sc, 2).chain == ((1, (0.0, 0.0)),)
    # a cycle is named in full, at the first vehicle of the file on it, and blamed on the override
    with pytest.raises(ScenarioError) as info:
        load_scenario("paper", overrides={"vehicles[1].follows": 3, "vehicles[2].follows": 2})
    assert str(info.value) == (
        "packaged:paper (override): vehicles[1].follows: a cycle of follows (2 -> 3 -> 2) that never reaches the leader (1)"
    )


# --------------------------------------------------------------------------- the brain's anchor


def _tree_scenario() -> Scenario:
    sc = load_scenario("vee-10", overrides={"formation.follows": "ahead", "formation.wingmen": 3, "duration_s": 5.0})
    assert sc.follow_chain(4) == (2, 1)
    return sc


def _truth(t_s: float, slot: tuple[float, float]) -> np.ndarray:
    """Where the vehicle of ``slot`` is at ``t_s`` in a straight flight north at 25 m/s from the origin."""
    return np.array([25.0 * t_s + slot[0], slot[1]])


def test_radar_reference_is_built_from_the_nearest_known_vehicle_up_the_tree() -> None:
    sc = _tree_scenario()
    cfg = brain_config(sc, 4)
    assert cfg.slot_m == (-100.0, 100.0)
    brain = VehicleBrain(cfg)
    twin = TrackerBank(
        cfg.ts, np.asarray(cfg.tracker_q_std, dtype=float), cfg.radar_std_m, None, cfg.tracker_drop_after_s
    )
    slots = {2: (-50.0, 50.0), 1: (0.0, 0.0)}  # the chain of 4, nearest first
    own = initial_state(sc, 4)
    drop = int(round(cfg.tracker_drop_after_s / cfg.ts))
    seen = {0: (1, 2), 10: (1,), 20 + drop: ()}  # then only the leader is seen, then nobody
    ids: tuple[int, ...] = ()
    anchors: list[int | None] = []
    last_leader: np.ndarray | None = None
    for k in range(20 + 3 * drop):
        ids = seen.get(k, ids)
        t_s = k * cfg.ts
        radar_ids = np.array(ids, dtype=np.int64)
        radar_z = np.array([_truth(t_s, slots[s]) for s in ids]).reshape(-1, 2)
        res = brain.step(k * cfg.tick_ms, Readings(own, radar_ids, radar_z), ())
        twin.step(t_s, radar_ids, radar_z)
        anchor = next((s for s in slots if twin.estimate(s) is not None), None)
        anchors.append(anchor)
        if anchor is None:
            assert res.mode == LOST
            if last_leader is not None:  # held around the leader as last known
                known = brain.leader_last_known
                assert known is not None and brain.lost_phase == "hold"
                np.testing.assert_allclose(known[1], last_leader, rtol=0, atol=1e-9)
            continue
        track = twin.estimate(anchor)
        assert track is not None
        d = (cfg.slot_m[0] - slots[anchor][0], cfg.slot_m[1] - slots[anchor][1])
        expect = slot_positions(predict_constant(track[0], cfg.problem.horizon, cfg.ts), d)
        assert res.mode == RADAR
        np.testing.assert_allclose(res.desired, expect, rtol=0, atol=1e-9)
        # the leader as last known: the anchor's track moved back by the anchor's slot (the leader's own track)
        leader = np.array(track[0])
        leader[IX : IY + 1] = slot_positions(track[0][None, :], (-slots[anchor][0], -slots[anchor][1]))[0]
        known = brain.leader_last_known
        assert known is not None and known[0] == k * cfg.tick_ms
        np.testing.assert_allclose(known[1], leader, rtol=0, atol=1e-9)
        last_leader = leader
    # the track of 2 first, then (2 dropped) the leader's, then nobody's
    assert anchors[0] is None and set(anchors[1:10]) == {2}
    assert anchors.index(1) > 10 and anchors.count(1) > 10 and anchors[-1] is None and last_leader is not None


def test_comm_uses_the_leaders_plan_first() -> None:
    """Over the link the leader's own plan is the reference, with a tree as without one; then the nearest
    fresh report down the tree."""
    sc = _tree_scenario()
    flat = load_scenario("vee-10", overrides={"formation.wingmen": 3, "duration_s": 5.0})
    tree, star = VehicleBrain(brain_config(sc, 4)), VehicleBrain(brain_config(flat, 4))
    cfg = tree.config
    own = initial_state(sc, 4)
    plan = np.zeros((cfg.problem.horizon, 2))
    none = Readings(own, np.zeros(0, dtype=np.int64), np.zeros((0, 2)))
    for k in range(3):
        t_s = k * cfg.ts
        reports = [
            PeerReport.make(s, k * cfg.tick_ms, np.array([25.0, 0.0, *_truth(t_s, sl)]), plan)
            for s, sl in ((1, (0.0, 0.0)), (2, (-50.0, 50.0)))
        ]
        a, b = tree.step(k * cfg.tick_ms, none, reports), star.step(k * cfg.tick_ms, none, reports)
        assert a.mode == b.mode == COMM
        np.testing.assert_array_equal(a.desired, b.desired)
        np.testing.assert_array_equal(a.command, b.command)
    # the leader's reports stop: the tree flies on wingman 2's plan (still "comm"), the star goes to radar / lost
    k = 3 + int(cfg.link_timeout_s / cfg.ts) + 1
    for j in range(3, k + 1):
        t_s = j * cfg.ts
        r2 = PeerReport.make(2, j * cfg.tick_ms, np.array([25.0, 0.0, *_truth(t_s, (-50.0, 50.0))]), plan)
        a = tree.step(j * cfg.tick_ms, none, [r2])
        b = star.step(j * cfg.tick_ms, none, [r2])
    assert a.mode == COMM and b.mode == LOST
    np.testing.assert_allclose(a.desired[0], _truth(k * cfg.ts, (-100.0, 100.0)), atol=1e-3)  # float32 reports
