"""The GCS bridge's orders (ground/gcs.py, ground/gcs_orders.py): what a ground station's modes, guided targets and
missions become, on real UDP sockets with pymavlink as the ground station and the ground's own desk of orders
(:class:`ground.orders.OrderDesk`) behind the bridge. Every wait is a receive loop with a deadline."""

from __future__ import annotations

import math
from typing import Any

import pytest
from helpers import wait_for
from pymavlink.dialects.v20 import common as mavlink2
from test_gcs import Vehicles, gcs, mavutil, of, port_of, recv_until  # noqa: F401 - the fixtures too

from ground.gcs import CAPABILITIES, GcsBridge
from ground.gcs_orders import item_message, item_of, mode_order, position_target_order, reposition_order
from ground.orders import OrderDesk
from sitl_formation.config.load import load_scenario
from sitl_formation.guidance.orders import MissionItem, Order
from sitl_formation.messages.codec import PLANE_AUTO, PLANE_GUIDED, PLANE_LOITER
from sitl_formation.messages.geodesy import local_to_global

SC = load_scenario("paper")
HOME = SC.home
CUSTOM = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED


def _latlon_e7(x: float, y: float) -> tuple[int, int]:
    lat, lon = local_to_global(x, y, HOME.lat_deg, HOME.lon_deg)
    return round(lat * 1e7), round(lon * 1e7)


def _item(seq: int, cmd: int, x: float = 0.0, y: float = 0.0, p1=0.0, p2=0.0, p3=0.0, frame=None, target=1) -> Any:
    lat, lon = _latlon_e7(x, y) if cmd != mavlink2.MAV_CMD_DO_JUMP else (0, 0)
    if frame is None:
        frame = (
            mavlink2.MAV_FRAME_MISSION
            if cmd == mavlink2.MAV_CMD_DO_JUMP
            else mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
        )
    return mavlink2.MAVLink_mission_item_int_message(target, 1, seq, frame, cmd, 0, 1, p1, p2, p3, 0.0, lat, lon, 50.0)


# --------------------------------------------------------------------------- pure translation


def test_a_mode_is_an_order_and_an_unflown_mode_is_denied_with_the_modes_flown() -> None:
    mission = (MissionItem("waypoint", 10.0, 20.0),)
    assert mode_order(PLANE_AUTO, (), 0, None) == Order("path")  # AUTO without a mission: the scenario's path
    assert mode_order(PLANE_AUTO, mission, 0, None) == Order("mission", items=mission)
    assert mode_order(PLANE_AUTO, mission, 5, None) == Order("mission", items=mission)  # a stale item: from 0
    assert mode_order(PLANE_LOITER, (), 0, None) == Order("loiter")
    assert mode_order(PLANE_GUIDED, (), 0, (100.0, -50.0)) == Order("guided", 100.0, -50.0)  # orbits where it is
    result, why = mode_order(PLANE_GUIDED, (), 0, None)  # type: ignore[misc]
    assert result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED and "not known" in why
    for bad in (0.0, 11.0, 15.5, math.nan):  # MANUAL, RTL, not a number
        result, why = mode_order(bad, (), 0, None)  # type: ignore[misc]
        assert result == mavlink2.MAV_RESULT_DENIED and "AUTO (10), LOITER (12), GUIDED (15)" in why


def test_a_guided_target_comes_from_every_message_that_gives_one() -> None:
    lat, lon = _latlon_e7(1500.0, -700.0)
    cmd_int = mavlink2.MAVLink_command_int_message(1, 1, 6, 192, 0, 0, -1, 1, 300.0, math.nan, lat, lon, 100.0)
    order = reposition_order(cmd_int, HOME)
    assert isinstance(order, Order) and order.command == "guided" and order.loiter_radius_m == 300.0
    assert (order.x_m, order.y_m) == pytest.approx((1500.0, -700.0), abs=0.02)
    cmd_long = mavlink2.MAVLink_command_long_message(1, 1, 192, 0, -1, 1, 0.0, 0, lat / 1e7, lon / 1e7, 100.0)
    order = reposition_order(cmd_long, HOME)
    assert isinstance(order, Order) and order.loiter_radius_m == 200.0  # param3 0: the default orbit
    assert reposition_order(mavlink2.MAVLink_command_int_message(1, 1, 1, 192, 0, 0, 0, 0, 0, 0, lat, lon, 0), HOME)[0] == mavlink2.MAV_RESULT_DENIED  # a local frame  # fmt: skip
    assert reposition_order(mavlink2.MAVLink_command_int_message(1, 1, 6, 192, 0, 0, 0, 0, -50.0, 0, lat, lon, 0), HOME)[0] == mavlink2.MAV_RESULT_DENIED  # anticlockwise  # fmt: skip
    target = mavlink2.MAVLink_set_position_target_global_int_message(
        0, 1, 1, 6, 0b110111111000, lat, lon, 100.0, *[0.0] * 8
    )
    order = position_target_order(target, HOME)
    assert isinstance(order, Order) and (order.x_m, order.y_m) == pytest.approx((1500.0, -700.0), abs=0.02)
    velocity_only = mavlink2.MAVLink_set_position_target_global_int_message(
        0, 1, 1, 6, 0b110111000111, 0, 0, 0, *[0.0] * 8
    )
    assert position_target_order(velocity_only, HOME) is None  # nothing the point-mass leader takes


def test_mission_items_go_both_ways_and_an_item_not_flown_is_refused_by_its_param() -> None:
    wp = item_of(_item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, 400.0, 300.0, p2=80.0), HOME)
    assert isinstance(wp, MissionItem) and wp.kind == "waypoint" and wp.radius_m == 80.0
    assert (wp.x_m, wp.y_m) == pytest.approx((400.0, 300.0), abs=0.02)
    lt = item_of(_item(1, mavlink2.MAV_CMD_NAV_LOITER_TIME, 0.0, 900.0, p1=30.0, p3=150.0), HOME)
    assert isinstance(lt, MissionItem) and (lt.kind, lt.time_s, lt.radius_m) == ("loiter_time", 30.0, 150.0)
    jump = item_of(_item(2, mavlink2.MAV_CMD_DO_JUMP, p1=0.0, p2=-1.0), HOME)
    assert jump == MissionItem("jump", jump_to=0, repeat=-1)
    for item in (wp, lt, jump):
        back = item_of(item_message(item, 0, HOME, (255, 190)), HOME)
        assert isinstance(back, MissionItem) and back.kind == item.kind
        assert (back.x_m, back.y_m, back.radius_m, back.time_s, back.jump_to, back.repeat) == pytest.approx(
            (item.x_m, item.y_m, item.radius_m, item.time_s, item.jump_to, item.repeat), abs=0.02
        )
    for msg, result in (
        (_item(0, mavlink2.MAV_CMD_NAV_TAKEOFF, 1.0, 1.0), mavlink2.MAV_MISSION_UNSUPPORTED),
        (
            _item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, 1.0, 1.0, frame=mavlink2.MAV_FRAME_LOCAL_NED),
            mavlink2.MAV_MISSION_UNSUPPORTED_FRAME,
        ),
        (_item(0, mavlink2.MAV_CMD_NAV_LOITER_UNLIM, 1.0, 1.0, p3=-100.0), mavlink2.MAV_MISSION_INVALID_PARAM3),
        (_item(0, mavlink2.MAV_CMD_DO_JUMP, p1=1.5), mavlink2.MAV_MISSION_INVALID_PARAM1),
        (_item(0, mavlink2.MAV_CMD_DO_JUMP, p2=-3.0), mavlink2.MAV_MISSION_INVALID_PARAM2),
        (_item(0, mavlink2.MAV_CMD_NAV_LOITER_TIME, 1.0, 1.0, p1=-1.0), mavlink2.MAV_MISSION_INVALID_PARAM1),
    ):
        got = item_of(msg, HOME)
        assert isinstance(got, tuple) and got[0] == result, (msg, got)


# --------------------------------------------------------------------------- the bridge, on sockets


@pytest.fixture
def ordering(gcs) -> Any:  # noqa: F811 - test_gcs's fixture
    desk = OrderDesk(SC)
    said: list[tuple[str, dict[str, Any]]] = []
    bridge = GcsBridge(
        f"udp:127.0.0.1:{port_of(gcs)}", SC, orders=desk, on_event=lambda kind, **f: said.append((kind, f))
    )
    bridge.start()
    tlm = Vehicles()
    recv_until(gcs, lambda ms: of(ms, "HEARTBEAT", 1), between=lambda: bridge.on_telemetry(tlm.items(1, 100)))
    try:
        yield gcs, bridge, desk, said
    finally:
        bridge.close()


def _ack(gs: Any, send, kind: str = "COMMAND_ACK", text_from: int | None = None) -> tuple[Any, list[Any]]:
    """Send, and what came until the answer ``kind`` (and, with ``text_from``, that vehicle's STATUSTEXT)."""
    send()
    msgs = recv_until(gs, lambda ms: of(ms, kind) and (text_from is None or of(ms, "STATUSTEXT", text_from)),
                      types=[kind, "STATUSTEXT"])  # fmt: skip
    return of(msgs, kind)[0], msgs


def test_modes_and_targets_become_the_leaders_orders_and_a_wingman_is_denied(ordering) -> None:
    gs, bridge, desk, said = ordering
    mav = gs.mav
    assert CAPABILITIES & mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
    ack, _ = _ack(gs, lambda: mav.set_mode_send(1, CUSTOM, PLANE_LOITER))
    assert ack.command == mavlink2.MAVLINK_MSG_ID_SET_MODE and ack.result == mavlink2.MAV_RESULT_ACCEPTED
    ack, _ = _ack(
        gs, lambda: mav.command_long_send(1, 1, mavlink2.MAV_CMD_DO_SET_MODE, 0, CUSTOM, PLANE_GUIDED, 0, 0, 0, 0, 0)
    )
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED  # GUIDED: an orbit where the leader's report has it
    lat, lon = _latlon_e7(2000.0, 0.0)
    ack, _ = _ack(
        gs, lambda: mav.command_int_send(1, 1, 6, mavlink2.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, 0, lat, lon, 50.0)
    )
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    mav.set_position_target_global_int_send(0, 1, 1, 6, 0b110111111000, lat, lon, 50.0, *[0.0] * 8)  # no ACK in it
    ack, msgs = _ack(gs, lambda: mav.command_int_send(2, 1, 6, mavlink2.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, 0, lat, lon, 50.0), text_from=2)  # fmt: skip
    assert ack.result == mavlink2.MAV_RESULT_DENIED and ack.get_srcSystem() == 2
    assert any("only the leader" in m.text for m in of(msgs, "STATUSTEXT", 2))
    ack, msgs = _ack(gs, lambda: mav.set_mode_send(1, CUSTOM, 0), text_from=1)  # MANUAL
    assert ack.result == mavlink2.MAV_RESULT_DENIED and "not flown here" in of(msgs, "STATUSTEXT", 1)[0].text
    ack, _ = _ack(gs, lambda: mav.command_long_send(1, 1, mavlink2.MAV_CMD_MISSION_START, 0, 0, 0, 0, 0, 0, 0, 0))
    assert ack.result == mavlink2.MAV_RESULT_DENIED  # no mission uploaded
    new, _ = desk.take(10)
    assert [o.order.command for o in new] == ["loiter", "guided", "guided", "guided"]
    assert (new[2].order.x_m, new[2].order.y_m) == pytest.approx((2000.0, 0.0), abs=0.02)
    assert bridge.orders_taken == {
        "SET_MODE": 1,
        "DO_SET_MODE": 1,
        "DO_REPOSITION": 1,
        "SET_POSITION_TARGET_GLOBAL_INT": 1,
    }
    assert bridge.orders_refused == {"DO_REPOSITION: DENIED": 1, "SET_MODE: DENIED": 1, "MISSION_START: DENIED": 1}
    wait_for("the bridge's events", lambda: len(said) >= 2, 5.0)
    kinds = [(k, f["request"], f["result"]) for k, f in said]
    assert kinds[:2] == [("gcs_order", "SET_MODE", "ACCEPTED"), ("gcs_order", "DO_SET_MODE", "ACCEPTED")]
    assert bridge.errors == {}


def test_a_mission_is_uploaded_read_back_and_started_and_a_bad_one_is_refused(ordering) -> None:
    gs, bridge, desk, said = ordering
    mav = gs.mav
    items = [
        _item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, 500.0, 0.0),
        _item(1, mavlink2.MAV_CMD_NAV_LOITER_TIME, 500.0, 500.0, p1=10.0, p3=150.0),
        _item(2, mavlink2.MAV_CMD_DO_JUMP, p1=0.0, p2=1.0),
        _item(3, mavlink2.MAV_CMD_NAV_LOITER_UNLIM, 0.0, 0.0),
    ]

    def upload(target: int, msgs: list[Any]) -> Any:
        mav.mission_count_send(target, 1, len(msgs), 0)
        while True:
            got = recv_until(gs, lambda ms: bool(ms), types=["MISSION_REQUEST_INT", "MISSION_ACK"])
            if got[0].get_type() == "MISSION_ACK":
                return got[0]
            mav.send(msgs[got[0].seq])

    assert upload(1, items).type == mavlink2.MAV_MISSION_ACCEPTED
    mav.mission_request_list_send(1, 1, 0)
    (count,) = recv_until(gs, lambda ms: bool(ms), types="MISSION_COUNT")
    assert count.count == 4
    mav.mission_request_int_send(1, 1, 1, 0)
    (back,) = recv_until(gs, lambda ms: bool(ms), types="MISSION_ITEM_INT")
    assert (
        back.seq == 1
        and back.command == mavlink2.MAV_CMD_NAV_LOITER_TIME
        and (back.param1, back.param3) == (10.0, 150.0)
    )
    ack, _ = _ack(gs, lambda: mav.command_long_send(1, 1, mavlink2.MAV_CMD_MISSION_START, 0, 1, 0, 0, 0, 0, 0, 0))
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    (new,), _ = desk.take(3)
    assert new.order.command == "mission" and new.order.start == 1 and len(new.order.items) == 4
    # a bad item: refused at that item, and the mission kept is the one before
    bad = [*items[:2], _item(2, mavlink2.MAV_CMD_NAV_TAKEOFF, 1.0, 1.0)]
    assert upload(1, bad).type == mavlink2.MAV_MISSION_UNSUPPORTED
    # a mission that jumps to a jump: refused whole, with the reason
    loop = [items[0], _item(1, mavlink2.MAV_CMD_DO_JUMP, p1=1.0)]
    assert upload(1, loop).type == mavlink2.MAV_MISSION_INVALID
    assert upload(2, items).type == mavlink2.MAV_MISSION_DENIED  # a wingman flies no mission
    mav.mission_request_list_send(1, 1, 0)
    (count,) = recv_until(gs, lambda ms: bool(ms), types="MISSION_COUNT")
    assert count.count == 4
    # MAVProxy's ``guided``: a MISSION_ITEM_INT with current = 2
    guided = _item(0, mavlink2.MAV_CMD_NAV_WAYPOINT, 900.0, 900.0)
    guided.current = 2
    ack, _ = _ack(gs, lambda: mav.send(guided), "MISSION_ACK")
    assert ack.type == mavlink2.MAV_MISSION_ACCEPTED
    (new,), _ = desk.take(4)
    assert new.order.command == "guided" and (new.order.x_m, new.order.y_m) == pytest.approx((900.0, 900.0), abs=0.02)
    assert bridge.orders_refused == {"MISSION_ITEM: MAV_MISSION_UNSUPPORTED": 1, "MISSION_ITEM: MAV_MISSION_INVALID": 1,
                                     "MISSION_COUNT: MAV_MISSION_DENIED": 1}  # fmt: skip
    # ArduPilot clears with MISSION_CLEAR_ALL: then AUTO is the scenario's path again
    ack, _ = _ack(gs, lambda: mav.mission_clear_all_send(1, 1, 0), "MISSION_ACK")
    assert ack.type == mavlink2.MAV_MISSION_ACCEPTED
    ack, _ = _ack(gs, lambda: mav.set_mode_send(1, CUSTOM, PLANE_AUTO))
    (new,), _ = desk.take(5)
    assert new.order == Order("path")
    assert bridge.errors == {}


def test_a_taken_endpoint_port_is_one_line_naming_the_vehicle_and_exit_2(capsys) -> None:
    import socket

    from sitl_formation.launch import cli

    squatter = socket.socket()
    squatter.bind(("127.0.0.1", 0))
    squatter.listen(1)
    port = squatter.getsockname()[1]
    try:
        assert cli.main(["run", "--gcs-per-vehicle", str(port - 10), "--out", "/nonexistent/never-made"]) == 2
    finally:
        squatter.close()
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(
        f"sitl-formation run: --gcs-per-vehicle {port - 10}: vehicle 2's port {port}"
    )


def test_a_wingmans_slot_is_written_by_param_set_and_a_bad_one_is_refused_with_the_value_kept(ordering) -> None:
    gs, bridge, desk, said = ordering
    mav = gs.mav

    def param_set(sysid: int, name: str, value: float, refused: bool = True) -> tuple[Any, list[Any]]:
        mav.param_set_send(sysid, 1, name.encode(), value, mavlink2.MAV_PARAM_TYPE_REAL32)

        def done(ms: list[Any]) -> bool:  # a reason's last chunk is the one under 50 characters
            return bool(of(ms, "PARAM_VALUE", sysid)) and (
                not refused or any(len(m.text) < 50 for m in of(ms, "STATUSTEXT", sysid))
            )

        msgs = recv_until(gs, done, types=["PARAM_VALUE", "STATUSTEXT"])
        return of(msgs, "PARAM_VALUE", sysid)[0], msgs

    pv, msgs = param_set(2, "FORM_SLOT_RGT", 0.0, refused=False)  # from (-50, -50) to (-50, 0): behind the leader
    assert pv.param_id == "FORM_SLOT_RGT" and pv.param_value == 0.0 and not of(msgs, "STATUSTEXT")
    (o,), _ = desk.take(50)
    assert (o.sysid, o.order.command, o.order.slot_m) == (2, "slot", (-50.0, 0.0))
    mav.param_request_read_send(2, 1, b"FORM_SLOT_RGT", -1)
    (back,) = recv_until(gs, lambda ms: bool(ms), types="PARAM_VALUE")
    assert back.param_value == 0.0  # the parameter list says the slot it now flies
    pv, msgs = param_set(3, "FORM_SLOT_RGT", 5.0)  # 5 m from 2's new slot: refused, the value kept
    text = "".join(m.text for m in of(msgs, "STATUSTEXT", 3))  # chunks of 50 characters, one id
    assert pv.param_value == 50.0 and "under 2 sep_min_m = 30 m" in text, text
    pv, msgs = param_set(1, "FORM_SLOT_FWD", -30.0)  # the leader has no slot
    assert pv.param_value == 0.0 and "no slot" in of(msgs, "STATUSTEXT", 1)[0].text
    pv, _ = param_set(2, "NMPC_HORIZON", 20.0)  # read-only
    assert pv.param_value == 50.0
    assert desk.take(51)[0] == []
    assert bridge.orders_taken["PARAM_SET"] == 1
    assert bridge.orders_refused == {"PARAM_SET: DENIED": 2, "PARAM_SET: read-only": 1}

    def results() -> list[str]:
        return [f["result"] for k, f in said if f.get("request") == "PARAM_SET"]

    wait_for("the bridge's events", lambda: len(results()) == 4, 5.0)  # said just after the reply goes out
    assert results() == ["ACCEPTED", "DENIED", "DENIED", "DENIED"]


def test_the_leaders_form_pattern_and_spacing_give_the_wingmen_a_formation(ordering) -> None:
    gs, bridge, desk, said = ordering
    mav = gs.mav

    def param_set(sysid: int, name: str, value: float, ptype: int) -> list[Any]:
        mav.param_set_send(sysid, 1, name.encode(), value, ptype)
        return recv_until(gs, lambda ms: of(ms, "PARAM_VALUE", sysid), types=["PARAM_VALUE", "STATUSTEXT"])

    msgs = param_set(1, "FORM_PATTERN", 2.0, mavlink2.MAV_PARAM_TYPE_INT32)  # line abreast, the default 50 m
    (pv,) = of(msgs, "PARAM_VALUE", 1)
    assert pv.param_id == "FORM_PATTERN" and pv.param_value == 2.0
    (o,), _ = desk.take(70)
    assert (o.sysid, o.order.command, o.order.slots) == (1, "formation", ((2, 0.0, -50.0), (3, 0.0, 50.0)))
    msgs = param_set(1, "FORM_SPACING", 70.0, mavlink2.MAV_PARAM_TYPE_REAL32)  # the same line, wider
    (o,), _ = desk.take(71)
    assert o.order.slots == ((2, 0.0, -70.0), (3, 0.0, 70.0))
    msgs = param_set(1, "FORM_SPACING", 10.0, mavlink2.MAV_PARAM_TYPE_REAL32)  # 10 m from the leader: refused
    (pv,) = of(msgs, "PARAM_VALUE", 1)
    assert pv.param_value == 70.0 and desk.take(72)[0] == []
    msgs = param_set(2, "FORM_PATTERN", 0.0, mavlink2.MAV_PARAM_TYPE_INT32)  # the leader's, not a wingman's
    (pv,) = of(msgs, "PARAM_VALUE", 2)
    assert pv.param_value == -1.0  # the paper's slots are its own, no pattern
    assert bridge.orders_taken["PARAM_SET"] == 2 and bridge.orders_refused["PARAM_SET: DENIED"] == 2, (
        bridge.orders_refused
    )
