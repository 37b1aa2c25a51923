"""The leader's orders: the mission flown (a pure state machine and its rollout), the scenario's mission and loiter
commands, their wire form in a tick, the ground's desk of orders, and a mission and a loiter flown in
``simulate``."""

from __future__ import annotations

import math

import numpy as np
import pytest

from ground.orders import MAX_WAITING, REPEAT_TICKS, OrderDesk
from sitl_formation.brain.leader import LeaderGuidance, LeaderLimits
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import LeaderCommand
from sitl_formation.errors import MessageError, ScenarioError
from sitl_formation.guidance.orders import (
    LOITER_RADIUS_M,
    WAYPOINT_RADIUS_M,
    MissionItem,
    Order,
    Progress,
    loiter_centre,
    mission_advance,
    mission_positions,
    mission_start,
    mission_target,
    order_problem,
)
from sitl_formation.messages.sim import Tick, TickOrder
from sitl_formation.sim.simulate import simulate
from sitl_formation.state import wrap_angle

TS = 0.1
WP = MissionItem("waypoint", 1000.0, 0.0)
ORIGIN = np.array([0.0, 0.0])


def test_a_waypoint_is_reached_within_its_radius_or_once_past_the_line_across_its_leg() -> None:
    items = (WP, MissionItem("waypoint", 1000.0, 1000.0, radius_m=10.0))
    p = mission_start(items, 0, ORIGIN)
    assert p == Progress(0, (0.0, 0.0), (0, 0))
    same, done = mission_advance(items, p, np.array([900.0, 60.0]), 1.0)  # 100 m short, 60 m aside: not yet
    assert same == p and done == ()
    p1, done = mission_advance(items, p, np.array([1000.0 - WAYPOINT_RADIUS_M + 1.0, 0.0]), 2.0)
    assert done == (0,) and p1.seq == 1 and p1.leg_from == (1000.0, 0.0)
    # 50 m wide of the second (radius 10 m), but past the line across its leg: reached, and the mission done
    p2, done = mission_advance(items, p1, np.array([1001.0, 1050.0]), 3.0)
    assert done == (1,) and p2.done(items)
    orbit, centre, radius = mission_target(items, p2)  # done: it orbits the last place it flew to
    assert orbit and centre.tolist() == [1000.0, 1000.0] and radius == LOITER_RADIUS_M


def test_a_loiter_time_counts_from_arrival_and_a_jump_repeats_its_count() -> None:
    loiter = MissionItem("loiter_time", 0.0, 500.0, radius_m=150.0, time_s=20.0)
    items = (WP, loiter, MissionItem("jump", jump_to=0, repeat=2), MissionItem("loiter_unlim", 0.0, 0.0))
    p = mission_start(items, 0, ORIGIN)
    flown: list[int] = []
    for lap in range(3):  # the first time through, then twice again (repeat = 2)
        p, done = mission_advance(items, p, np.array([1000.0, 0.0]), 100.0 * lap)
        flown += done
        p, done = mission_advance(items, p, np.array([0.0, 800.0]), 100.0 * lap + 1.0)  # 300 m off: not there
        assert done == () and p.loiter_since_s is None
        p, done = mission_advance(items, p, np.array([0.0, 660.0]), 100.0 * lap + 2.0)  # on the circle: timed
        assert done == () and p.loiter_since_s == 100.0 * lap + 2.0
        p, done = mission_advance(items, p, np.array([150.0, 500.0]), 100.0 * lap + 21.9)
        assert done == ()
        p, done = mission_advance(items, p, np.array([150.0, 500.0]), 100.0 * lap + 22.0)
        flown += done
    assert flown == [0, 1] * 3 and p.seq == 3 and p.jumps == (0, 0, 2, 0)
    p, done = mission_advance(items, p, np.array([0.0, 200.0]), 400.0)  # loiter_unlim: never done
    assert done == () and p.seq == 3 and mission_target(items, p)[0]


def test_a_jump_for_ever_keeps_jumping() -> None:
    items = (WP, MissionItem("waypoint", 0.0, 0.0), MissionItem("jump", jump_to=0, repeat=-1))
    p = mission_start(items, 0, ORIGIN)
    for i in range(50):
        p, done = mission_advance(items, p, np.array([1000.0, 0.0]) if i % 2 == 0 else ORIGIN, float(i))
        assert done == (i % 2,) and p.seq == (i + 1) % 2
    assert p.jumps[2] == 25


def test_the_mission_reference_flies_at_its_speed_turns_within_its_bound_and_takes_the_items_on_the_way() -> None:
    items = (MissionItem("waypoint", 0.0, 300.0), MissionItem("waypoint", -300.0, 300.0))
    p = mission_start(items, 0, ORIGIN)
    speed, rate = 25.0, 0.2
    ref = mission_positions(items, p, ORIGIN, 0.0, speed, rate, 1200, TS, 0.0)  # heading north, the first due east
    assert ref.shape == (1201, 2) and np.array_equal(ref[0], ORIGIN)
    d = np.diff(ref, axis=0)
    assert np.allclose(np.hypot(*d.T), speed * TS, rtol=1e-12)
    courses = np.arctan2(d[:, 1], d[:, 0])
    turns = np.abs([wrap_angle(b - a) for a, b in zip(courses[:-1], courses[1:], strict=False)])
    assert turns.max() <= rate * TS + 1e-12
    near_first = np.hypot(*(ref - [0.0, 300.0]).T).min()
    near_second = np.hypot(*(ref - [-300.0, 300.0]).T).min()
    assert near_first < WAYPOINT_RADIUS_M and near_second < WAYPOINT_RADIUS_M  # it flies to one, then the next
    end = np.hypot(*(ref[-300:] - [-300.0, 300.0]).T)  # then orbits the last
    assert np.abs(end - LOITER_RADIUS_M).max() < 0.1 * LOITER_RADIUS_M


def test_a_loiter_begins_on_its_circle_on_the_right() -> None:
    c = loiter_centre(np.array([100.0, 0.0]), 0.0, 200.0)  # heading north: the centre is 200 m east
    assert c == pytest.approx([100.0, 200.0])
    c = loiter_centre(np.array([0.0, 0.0]), math.pi / 2, 150.0)  # heading east: 150 m south
    assert c == pytest.approx([-150.0, 0.0])
    g = LeaderGuidance(LeaderLimits(25.0, (15.0, 40.0), 10.0))
    g.order(Order("loiter", loiter_radius_m=300.0))
    ref, _ = g.reference(0.0, np.array([25.0, 0.0, 0.0, 0.0]), 600, TS)
    assert ref is not None and g.mode == "loiter"
    assert np.abs(np.hypot(*(ref - [0.0, 300.0]).T) - 300.0).max() < 3.0  # on its circle from the start


@pytest.mark.parametrize(
    ("order", "field"),
    [
        (Order("guided", 1e9, 0.0), "x_m"),
        (Order("loiter", loiter_radius_m=5.0), "loiter_radius_m"),
        (Order("mission"), "items"),
        (Order("mission", items=(MissionItem("jump", jump_to=0),)), "items"),  # nothing to fly to
        (Order("mission", items=(WP,), start=3), "start"),
        (Order("mission", items=(WP, MissionItem("jump", jump_to=1))), "items[1].jump_to"),  # a jump to a jump
        (Order("mission", items=(WP, MissionItem("jump", jump_to=7))), "items[1].jump_to"),
        (Order("mission", items=(WP, MissionItem("jump", jump_to=0, repeat=-2))), "items[1].repeat"),
        (Order("mission", items=(MissionItem("loiter_unlim", 0.0, 0.0, radius_m=10.0),)), "items[0].radius_m"),
        (Order("mission", items=(MissionItem("loiter_time", 0.0, 0.0, time_s=-1.0),)), "items[0].time_s"),
        (Order("mission", items=(MissionItem("waypoint", math.nan, 0.0),)), "items[0].x_m"),
    ],
)
def test_an_order_a_leader_cannot_fly_names_what_is_wrong(order, field) -> None:
    problem = order_problem(order, 15.0, 10.0, 1e7)
    assert problem is not None and problem[0] == field, problem


MISSION = {
    "at_s": 5.0,
    "command": "mission",
    "items": [
        {"kind": "waypoint", "x_m": 500.0, "y_m": 300.0},
        {"kind": "loiter_time", "x_m": 900.0, "y_m": 300.0, "time_s": 10.0, "radius_m": 150.0},
        {"kind": "jump", "jump_to": 0, "repeat": 1},
        {"kind": "loiter_unlim", "x_m": 500.0, "y_m": 700.0},
    ],
}


def test_the_scenario_takes_mission_and_loiter_commands_and_names_what_is_wrong() -> None:
    sc = load_scenario("paper", overrides={"commands": [MISSION, {"at_s": 1.0, "command": "loiter"}]})
    assert [c.command for c in sc.commands] == ["loiter", "mission"]
    assert sc.commands[0] == LeaderCommand(1.0, Order("loiter"))
    m = sc.commands[1].order
    assert m.items[1] == MissionItem("loiter_time", 900.0, 300.0, radius_m=150.0, time_s=10.0)
    assert m.items[2] == MissionItem("jump", jump_to=0, repeat=1) and m.start == 0
    for bad, key in (
        ({**MISSION, "items": []}, "commands[0].items"),
        ({**MISSION, "items": [{"kind": "land", "x_m": 0.0, "y_m": 0.0}]}, "commands[0].items[0].kind"),
        ({**MISSION, "items": [{"kind": "waypoint", "x_m": 1.0}]}, "commands[0].items[0].y_m"),
        ({**MISSION, "items": [{"kind": "jump", "x_m": 1.0, "jump_to": 0}]}, "commands[0].items[0].x_m"),
        (
            {**MISSION, "items": [{"kind": "waypoint", "x_m": 1.0, "y_m": 1.0, "time_s": 3.0}]},
            "commands[0].items[0].time_s",
        ),
        ({**MISSION, "start": 9}, "commands[0].start"),
        ({"at_s": 1.0, "command": "loiter", "x_m": 3.0}, "commands[0].x_m"),
        ({"at_s": 1.0, "command": "path", "items": []}, "commands[0].items"),
        ({"at_s": 1.0, "command": "mission"}, "commands[0].items"),
    ):
        with pytest.raises(ScenarioError) as err:
            load_scenario("paper", overrides={"commands": [bad]})
        assert err.value.field == key, (bad, str(err.value))


def test_a_tick_carries_orders_and_refuses_a_bad_one_by_its_field() -> None:
    mission = load_scenario("paper", overrides={"commands": [MISSION]}).commands[0].order
    tick = Tick(
        7, 700, (1, 2, 3), orders=(TickOrder(1, 1, mission), TickOrder(2, 1, Order("guided", 5.0, -6.0, 300.0)))
    )
    assert Tick.decode(tick.encode()) == tick
    assert "orders" not in Tick(1, 100, (1,)).to_json()  # a tick without orders says nothing of them
    good = tick.to_json()
    for path, value, field in (
        (("orders", 0, "command"), "land", "orders[0].command"),
        (("orders", 0, "id"), 0, "orders[0].id"),
        (("orders", 0, "to"), 0, "orders[0].to"),
        (("orders", 1, "x_m"), math.inf, "orders[1].x_m"),
        (("orders", 0, "items", 2, "kind"), "takeoff", "orders[0].items[2].kind"),
        (("orders", 0, "items", 2, "repeat"), -5, "orders[0].items[2].repeat"),
        (("orders", 0, "items"), [{}] * 101, "orders[0].items"),
    ):
        bad = Tick.from_json(good).to_json()
        node = bad
        for key in path[:-1]:
            node = node[key]
        node[path[-1]] = value
        with pytest.raises(MessageError) as err:
            Tick.from_json(bad)
        assert err.value.field == field, (path, str(err.value))


def test_the_desk_numbers_dates_repeats_and_refuses_orders() -> None:
    sc = load_scenario("paper")
    desk = OrderDesk(sc)
    assert desk.offer(2, Order("loiter")) is not None and "only the leader" in (desk.offer(3, Order("loiter")) or "")
    assert "loiter_radius_m" in (desk.offer(1, Order("loiter", loiter_radius_m=1.0)) or "")
    assert desk.refused == 3
    assert desk.offer(1, Order("guided", 100.0, 200.0)) is None
    new, carried = desk.take(40)
    assert [o.id for o in new] == [41 * 64] and carried == tuple(new)  # ids grow with the ticks
    from ground.orders import order_id

    assert order_id(100, 0) > order_id(99, MAX_WAITING - 1)  # a ground that attaches later never reuses one
    assert desk.commands == [LeaderCommand(4.0, Order("guided", 100.0, 200.0))]  # dated at its tick
    assert desk.take(40 + REPEAT_TICKS)[1] == carried  # repeated for REPEAT_TICKS ticks
    assert desk.take(41 + REPEAT_TICKS) == ([], ())
    for _ in range(MAX_WAITING):
        assert desk.offer(1, Order("loiter")) is None
    assert "wait" in (desk.offer(1, Order("loiter")) or "") and desk.refused == 4


def test_a_mission_flown_in_simulate_reaches_every_item_and_the_wingmen_keep_their_slots() -> None:
    sc = load_scenario("paper", overrides={"faults": [], "duration_s": 150.0, "commands": [MISSION]})
    rec = simulate(sc)
    t, lead = rec.t_s, rec.vehicles[1].x_true[: rec.t_s.size, 2:4]
    g = LeaderGuidance(LeaderLimits(25.0, sc.control.v_bounds_mps, sc.control.u_max_mps2[1]))
    g.order(sc.commands[0].order)
    reached: list[tuple[float, int]] = []
    for i in range(int(5.0 / TS), t.size):  # the items the true flight completes, judged as the leader judges
        _, done = g.reference(float(t[i]), np.array([25.0, 0.0, *lead[i]]), 1, TS)
        reached += [(float(t[i]), s) for s in done]
    assert [s for _, s in reached] == [0, 1, 0, 1], reached  # the jump flew the first two items twice
    wp = np.hypot(*(lead - [500.0, 300.0]).T)
    assert wp.min() < 20.0  # it flies through the waypoint, not past it
    last = np.hypot(*(lead[t > reached[-1][0] + 40.0] - [500.0, 700.0]).T)
    assert last.size and np.abs(last - LOITER_RADIUS_M).max() < 15.0  # then orbits the last item for ever
    for s in (2, 3):
        e = rec.vehicles[s]
        from sitl_formation.guidance.path import slot_positions

        assert e.slot_m is not None
        err = np.hypot(*(e.x_true[: t.size, 2:4] - slot_positions(rec.vehicles[1].x_true[: t.size], e.slot_m)).T)
        assert math.sqrt(float(np.mean(err[t > 20.0] ** 2))) < 5.0


def test_the_packaged_mission_scenario_is_a_mission_a_diversion_and_a_return_under_a_link_outage() -> None:
    sc = load_scenario("mission")
    assert [(c.at_s, c.command) for c in sc.commands] == [
        (15.0, "mission"), (100.0, "formation"), (140.0, "guided"), (185.0, "mission")]  # fmt: skip
    first, line, _, back = (c.order for c in sc.commands)
    assert line.slots == ((2, 0.0, -60.0), (3, 0.0, 60.0))
    assert [it.kind for it in first.items] == [
        "waypoint",
        "waypoint",
        "loiter_time",
        "waypoint",
        "jump",
        "loiter_unlim",
    ]
    assert back.items == first.items and back.start == 3
    assert [(f.at_s, f.action) for f in sc.faults] == [(95.0, "kill"), (135.0, "restore")]


LINE_ASTERN = [  # the vee (-50, -50), (-50, 50) into a line behind the leader: 2 at (-50, 0), 3 at (-100, 0)
    {"at_s": 30.0, "command": "slot", "sysid": 2, "slot_m": [-50.0, 0.0]},
    {"at_s": 30.0, "command": "slot", "sysid": 3, "slot_m": [-100.0, 0.0]},
]


def test_wingmen_told_new_slots_move_there_and_keep_apart_on_the_way() -> None:
    sc = load_scenario("paper", overrides={"faults": [], "duration_s": 90.0, "commands": LINE_ASTERN})
    assert sc.commands[0] == LeaderCommand(30.0, Order("slot", slot_m=(-50.0, 0.0)), sysid=2)
    rec = simulate(sc)
    t = rec.t_s
    x = {s: rec.vehicles[s].x_true[: t.size, 2:4] for s in (1, 2, 3)}
    for s, new in ((2, (-50.0, 0.0)), (3, (-100.0, 0.0))):
        slots = rec.vehicles[s].slots
        assert slots is not None and tuple(slots[int(29.9 / TS)]) == rec.vehicles[s].slot_m
        assert tuple(slots[int(30.0 / TS)]) == new  # flown from the tick of the order
        from sitl_formation.analysis.metrics import formation_errors

        err = formation_errors(rec, s)
        assert err[t > 60.0].max() < 5.0, (s, float(err[t > 60.0].max()))  # in its new slot after 30 s
    manoeuvre = t >= 30.0
    closest = min(float(np.hypot(*(x[a] - x[b]).T)[manoeuvre].min()) for a, b in ((1, 2), (1, 3), (2, 3)))
    assert closest >= sc.control.sep_min_m, closest  # the separation term keeps them apart on the way


def test_a_slot_is_a_wingmans_order_and_the_desk_keeps_slots_apart() -> None:
    from sitl_formation.brain.vehicle import VehicleBrain, brain_config

    sc = load_scenario("paper")
    wingman, leader = VehicleBrain(brain_config(sc, 2)), VehicleBrain(brain_config(sc, 1))
    wingman.order(Order("slot", slot_m=(-80.0, -20.0)))
    assert wingman.slot == (-80.0, -20.0) and leader.slot is None
    with pytest.raises(ValueError, match="the leader: it has no slot"):
        leader.order(Order("slot", slot_m=(-80.0, -20.0)))
    with pytest.raises(ValueError, match="only the leader"):
        wingman.order(Order("loiter"))
    desk = OrderDesk(sc)
    assert "2 sep_min_m" in (desk.offer(2, Order("slot", slot_m=(-50.0, 40.0))) or "")  # 10 m from 3's slot
    assert "the leader" in (desk.offer(2, Order("slot", slot_m=(-10.0, 5.0))) or "")
    assert "beyond the radar" in (desk.offer(2, Order("slot", slot_m=(-2000.0, 0.0))) or "")
    assert "has no slot" in (desk.offer(1, Order("slot", slot_m=(-50.0, 0.0))) or "")
    assert desk.offer(2, Order("slot", slot_m=(-50.0, 0.0))) is None
    assert "wingman 2's slot" in (desk.offer(3, Order("slot", slot_m=(-55.0, 10.0))) or "")  # 2's new slot counts
    (o,), _ = desk.take(100)
    assert (o.sysid, o.order.slot_m) == (2, (-50.0, 0.0))
    assert desk.commands == [LeaderCommand(10.0, Order("slot", slot_m=(-50.0, 0.0)), sysid=2)]
    with pytest.raises(ScenarioError) as err:
        load_scenario("paper", overrides={"commands": [{**LINE_ASTERN[0], "sysid": 1}]})
    assert err.value.field == "commands[0].sysid"
    with pytest.raises(ScenarioError) as err:
        load_scenario("paper", overrides={"commands": [{"at_s": 3.0, "command": "slot", "sysid": 2}]})
    assert err.value.field == "commands[0].slot_m"


def test_a_formation_rides_with_the_leaders_report_through_the_codec_in_as_many_frames_as_it_takes() -> None:
    from sitl_formation.messages.codec import Decoder, Encoder, ReportDecoded
    from sitl_formation.messages.types import PeerReport
    from vehicles.v2v import formations_of

    slots = tuple((s, -10.0 * s, 5.0 * (s % 7) - 15.0) for s in range(2, 27))  # 25 wingmen: two "form" frames
    rep = PeerReport.make(1, 4200, np.array([25.0, 0.1, 10.0, 20.0]), np.zeros((50, 2)), (3, slots))
    items = Decoder().feed(Encoder(1).report(rep))
    (got,) = [d.report for d in items if isinstance(d, ReportDecoded)]
    assert got.formation is None  # the report itself, then its formation's frames
    assert formations_of(items) == {(1, 4200): (3, slots)}
    assert PeerReport.make(1, 0, np.zeros(4), np.zeros((1, 2))).formation is None


RESTORED = [{"at_s": 30.0, "action": "kill"}, {"at_s": 60.0, "action": "restore"}]


def test_a_formation_set_while_the_links_are_down_reaches_nobody_until_they_come_back() -> None:
    line = {"at_s": 40.0, "command": "formation", "pattern": "line", "spacing_m": 60.0}
    sc = load_scenario("paper", overrides={"faults": RESTORED, "duration_s": 100.0, "commands": [line]})
    assert sc.commands[0].order.slots == ((2, 0.0, -60.0), (3, 0.0, 60.0))  # the nearest: 2 on the left
    rec = simulate(sc)
    t = rec.t_s
    for s, new in ((2, (0.0, -60.0)), (3, (0.0, 60.0))):
        slots = rec.vehicles[s].slots
        assert slots is not None
        taken = float(t[np.argmax((slots == new).all(axis=1))])
        assert (slots[t < 60.0] == rec.vehicles[s].slot_m).all()  # ordered at 40 s: nobody heard the leader
        assert 60.0 <= taken < 61.0, taken  # the first report after the restore
    from sitl_formation.analysis.metrics import formation_errors

    for s in (2, 3):
        assert formation_errors(rec, s)[t > 85.0].max() < 5.0  # abreast of the leader 25 s later


def test_the_least_cost_assignment_is_scipys() -> None:
    from scipy.optimize import linear_sum_assignment

    from sitl_formation.guidance.orders import assign_slots, least_cost_assignment

    rng = np.random.default_rng(3)
    for n in (1, 2, 3, 7, 20, 49):
        cost = rng.random((n, n)) * rng.choice([1.0, 100.0])
        mine = least_cost_assignment(cost)
        rows, cols = linear_sum_assignment(cost)
        assert sorted(mine) == list(range(n))
        assert cost[np.arange(n), mine].sum() == pytest.approx(cost[rows, cols].sum(), rel=1e-12)
    # the paper's vee into a line abreast: each wingman to the side it is on, not across the leader
    assert assign_slots({2: (-50.0, -50.0), 3: (-50.0, 50.0)}, [(0.0, 60.0), (0.0, -60.0)]) == (
        (2, 0.0, -60.0), (3, 0.0, 60.0))  # fmt: skip
