"""The GCS bridge (ground/gcs.py): what MAVProxy / QGroundControl see and what they may send.

The ground-station side is pymavlink's ``mavutil``, connected as a ground station
connects (``udpin:``, listening; port 0 picks a free one). Nothing sleeps to wait
for data: every wait is a receive loop with a deadline.
"""

from __future__ import annotations

import math
import os
import socket
import struct
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import FakeClock
from pymavlink.dialects.v20 import common as mavlink2

from ground.gcs import (
    CAPABILITIES,
    FTP_BURST,
    HEARD_S,
    KEEPALIVE_S,
    MIN_INTERVAL_S,
    PARAM_INT32,
    PARAM_NAMES,
    PARAM_REAL32,
    GcsBridge,
    autopilot_version_frame,
    ftp_reply,
    heartbeat_frame,
    origin_frames,
    params_for,
    parse_target,
    position_frames,
)
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import Home
from sitl_formation.messages.codec import (
    MODE_CODE_UNKNOWN,
    Decoder,
    Encoder,
    HeartbeatDecoded,
    OtherDecoded,
    ReportDecoded,
    StatusDecoded,
)
from sitl_formation.messages.geodesy import local_to_global
from sitl_formation.messages.types import PeerReport

ROOT = Path(__file__).resolve().parents[1]
SYSIDS = (1, 2, 3)
DEADLINE_S = 5.0


@pytest.fixture(scope="module")
def scenario():
    return load_scenario("paper")


@pytest.fixture
def mavutil(monkeypatch):
    """pymavlink.mavutil, as a ground station uses it; the environment it changes is restored afterwards."""
    for name in ("MAVLINK20", "MAVLINK_DIALECT"):  # mavutil sets them (at import, and on a MAVLink 2 frame)
        if name in os.environ:
            monkeypatch.setenv(name, os.environ[name])
        else:
            monkeypatch.setenv(name, "")
            monkeypatch.delenv(name)
    from pymavlink import mavutil as mu

    return mu


@pytest.fixture
def gcs(mavutil) -> Iterator[Any]:
    """A ground station listening on a free UDP port of loopback (``gcs.port.getsockname()``)."""
    m = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
    try:
        yield m
    finally:
        m.close()


@pytest.fixture
def bridge_for(scenario) -> Iterator[Callable[..., GcsBridge]]:
    made: list[GcsBridge] = []

    def make(port: int, **kw: Any) -> GcsBridge:
        b = GcsBridge(f"udp:127.0.0.1:{port}", scenario, **kw)
        made.append(b)
        b.start()
        return b

    yield make
    for b in made:
        b.close()


def port_of(m: Any) -> int:
    return int(m.port.getsockname()[1])


class Vehicles:
    """Telemetry as the ground's decoder delivers it: vehicle encoders -> bytes -> codec.Decoder -> items."""

    def __init__(self, sysids=SYSIDS) -> None:
        self.enc = {s: Encoder(s, 1) for s in sysids}
        self.dec = Decoder(own_sysid=255)

    def report(self, sysid: int, time_ms: int, x=None, u2: float = 2.0) -> PeerReport:
        if x is None:
            x = [25.0, 0.3, 100.0 * sysid + time_ms / 40.0, -60.0 * sysid]
        u = np.zeros((50, 2))
        u[:, 1] = u2
        return PeerReport.make(sysid, time_ms, np.array(x, dtype=float), u)

    def items(
        self,
        sysid: int,
        time_ms: int,
        *,
        heartbeat: bool = True,
        mode: int = 1,
        status: str | None = None,
        x=None,
        u2: float = 2.0,
    ) -> list[Any]:
        e = self.enc[sysid]
        data = e.report(self.report(sysid, time_ms, x, u2))
        if heartbeat:
            data = e.heartbeat(mode) + data
        if status is not None:
            data += e.statustext(status)
        return self.dec.feed(data)


def recv_until(
    m: Any,
    done: Callable[[list[Any]], bool],
    *,
    types=None,
    deadline_s: float = DEADLINE_S,
    between: Callable[[], None] | None = None,
) -> list[Any]:
    """Messages received until ``done(messages)`` or the deadline (then the test fails)."""
    got: list[Any] = []
    end = time.monotonic() + deadline_s
    while not done(got):
        if time.monotonic() > end:
            kinds = sorted({(x.get_srcSystem(), x.get_type()) for x in got})
            pytest.fail(f"not seen within {deadline_s} s; got {kinds}")
        if between is not None:
            between()
        msg = m.recv_match(type=types, blocking=True, timeout=0.1)
        if msg is not None and msg.get_type() != "BAD_DATA":
            got.append(msg)
    return got


def of(msgs: list[Any], kind: str, sysid: int | None = None) -> list[Any]:
    return [x for x in msgs if x.get_type() == kind and (sysid is None or x.get_srcSystem() == sysid)]


def f32(v: float) -> float:
    return float(np.float32(v))


def decode(frames: bytes | list[bytes]) -> list[Any]:
    data = b"".join(frames) if isinstance(frames, list) else frames
    return [it.msg if isinstance(it, OtherDecoded) else it for it in Decoder().feed(data)]


# --------------------------------------------------------------------------- pure translation


ARMED_CUSTOM = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
AUTO, GUIDED = mavlink2.MAV_MODE_FLAG_AUTO_ENABLED, mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
MODE_NAMES = {None: "AUTO", "comm": "GUIDED", "radar": "AUTO", "lost": "LOITER"}
"""What MAVProxy names each mode (the README's MAVProxy section)."""


def test_heartbeat_frame_is_an_unsigned_fixed_wing_of_component_1():
    frame = heartbeat_frame(2, 3)
    assert frame[2] & 1 == 0  # no signature: ground stations hold no key
    msg = mavlink2.MAVLink(None).parse_buffer(frame)[0]
    assert (msg.get_srcSystem(), msg.get_srcComponent()) == (2, 1)
    assert msg.type == mavlink2.MAV_TYPE_FIXED_WING and msg.autopilot == mavlink2.MAV_AUTOPILOT_GENERIC
    assert msg.base_mode == ARMED_CUSTOM | AUTO and msg.custom_mode == 12  # ArduPlane's LOITER
    assert msg.system_status == mavlink2.MAV_STATE_ACTIVE
    with pytest.raises(ValueError, match="sysid 1, not 2"):
        heartbeat_frame(2, 0, encoder=Encoder(1))
    (unknown,) = Decoder().feed(heartbeat_frame(2, 6))  # no mode of ours: nobody reads one into it
    assert isinstance(unknown, HeartbeatDecoded) and unknown.mode_code == MODE_CODE_UNKNOWN


def test_every_mode_has_its_own_heartbeat_and_mavutil_names_it(mavutil):
    from sitl_formation.analysis.flightlog import MODE_CODES

    fields = {}
    for mode, code in MODE_CODES.items():
        msg = mavlink2.MAVLink(None).parse_buffer(heartbeat_frame(2, code))[0]
        assert mavutil.mode_string_v10(msg) == MODE_NAMES[mode], mode
        assert mavutil.mode_mapping_bynumber(msg.type)[msg.custom_mode] == MODE_NAMES[mode]
        assert msg.base_mode & ARMED_CUSTOM == ARMED_CUSTOM
        fields[mode] = (msg.base_mode, msg.custom_mode)
        (back,) = Decoder().feed(heartbeat_frame(2, code))
        assert isinstance(back, HeartbeatDecoded) and back.mode_code == code  # the ground reads its mode back
    assert len(set(fields.values())) == len(MODE_CODES)
    assert fields["radar"][0] & GUIDED and not fields[None][0] & GUIDED  # what tells the two AUTOs apart
    # the leader's flight modes under a ground station's orders: their own HEARTBEATs, named as ArduPlane's
    from sitl_formation.names import LEADER_MODE_CODES

    for order, name in (("path", "AUTO"), ("mission", "AUTO"), ("guided", "GUIDED"), ("loiter", "LOITER")):
        code = LEADER_MODE_CODES[order]
        msg = mavlink2.MAVLink(None).parse_buffer(heartbeat_frame(1, code))[0]
        assert mavutil.mode_string_v10(msg) == name, order
        (back,) = Decoder().feed(heartbeat_frame(1, code))
        assert isinstance(back, HeartbeatDecoded) and back.mode_code == code
        if order in ("guided", "loiter"):
            assert (msg.base_mode, msg.custom_mode) not in fields.values()  # not a comm or lost wingman's


@pytest.mark.parametrize("psi", [0.3, -0.5, math.pi, -3.0, 7.0])
def test_position_frames_georeference_the_report_to_home(scenario, psi):
    home = scenario.home
    r = PeerReport.make(2, 12_300, np.array([25.0, psi, 1200.0, -800.0]), np.array([[1.0, 3.0], [0.0, 0.0]]))
    gpi, att, lpn = decode(position_frames(r, home))
    v, p, x, y = (float(c) for c in r.x)
    lat, lon = local_to_global(x, y, home.lat_deg, home.lon_deg)
    assert gpi.get_type() == "GLOBAL_POSITION_INT" and gpi.get_srcSystem() == 2 and gpi.get_srcComponent() == 1
    assert (gpi.lat, gpi.lon) == (round(lat * 1e7), round(lon * 1e7))
    assert abs(gpi.lat / 1e7 - home.lat_deg) < 0.02 and abs(gpi.lon / 1e7 - home.lon_deg) < 0.02
    assert gpi.alt == round(home.alt_m * 1000) and gpi.relative_alt == 0
    assert (gpi.vx, gpi.vy) == (round(v * math.cos(p) * 100), round(v * math.sin(p) * 100))
    assert 0 <= gpi.hdg <= 35999 and gpi.hdg == round(math.degrees(p) * 100) % 36000
    assert gpi.time_boot_ms == att.time_boot_ms == lpn.time_boot_ms == 12_300
    assert att.roll == pytest.approx(math.atan(3.0 / 9.81), rel=1e-6) and att.pitch == 0.0
    assert att.yaw == pytest.approx(math.remainder(p, 2 * math.pi), abs=1e-6) and -math.pi <= att.yaw <= math.pi
    assert (lpn.x, lpn.y, lpn.z) == (pytest.approx(1200.0), pytest.approx(-800.0), 0.0)


def test_position_frames_at_a_fixed_altitude(scenario):
    r = PeerReport.make(1, 0, np.array([20.0, 0.0, 0.0, 0.0]), np.zeros((1, 2)))
    gpi, _, lpn = decode(position_frames(r, scenario.home, relative_alt_m=120.0))
    assert gpi.relative_alt == 120_000 and gpi.alt == round((scenario.home.alt_m + 120.0) * 1000)
    assert lpn.z == -120.0  # NED: down


def test_origin_frames_are_home(scenario):
    home = Home(lat_deg=-33.9, lon_deg=151.2, alt_m=42.5)
    origin, home_pos = decode(origin_frames(3, home, time_usec=5_000_000))
    for msg in (origin, home_pos):
        assert (msg.latitude, msg.longitude, msg.altitude) == (-339_000_000, 1_512_000_000, 42_500)
        assert msg.get_srcSystem() == 3 and msg.time_usec == 5_000_000
    assert list(home_pos.q) == [1.0, 0.0, 0.0, 0.0] and (home_pos.x, home_pos.y, home_pos.z) == (0.0, 0.0, 0.0)


def test_autopilot_version_advertises_mavlink2_and_the_parameter_encoding():
    (msg,) = decode(autopilot_version_frame(2))
    assert msg.capabilities == CAPABILITIES and msg.uid == 2
    for cap in ("MAVLINK2", "PARAM_FLOAT", "PARAM_ENCODE_C_CAST"):
        assert msg.capabilities & getattr(mavlink2, f"MAV_PROTOCOL_CAPABILITY_{cap}")
    assert not msg.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_BYTEWISE


def expected_params(scenario, sysid):
    v = scenario.vehicle(sysid)
    c, e, n = scenario.control, scenario.estimation, scenario.noise
    slot = v.slot_m or (0.0, 0.0)
    return {
        "FORM_ROLE": 0 if v.role == "leader" else 1,
        "FORM_FOLLOWS": v.follows or 0,
        "FORM_SLOT_FWD": slot[0],
        "FORM_SLOT_RGT": slot[1],
        "LINK_TIMEOUT": e.link_timeout_s,
        "NMPC_HORIZON": c.horizon,
        "NMPC_TS": scenario.ts_s,
        "NMPC_U1_MAX": c.u_max_mps2[0],
        "NMPC_U2_MAX": c.u_max_mps2[1],
        "NMPC_V_MIN": c.v_bounds_mps[0],
        "NMPC_V_MAX": c.v_bounds_mps[1],
        "NMPC_SOLVER": 0 if c.solver == "newton" else 1,
        "EKF_P0_LAMBDA": e.p0_lambda,
        "RADAR_STD": n.radar_std_m,
        "GPS_STD": n.gps_std_m,
        "FORM_PATTERN": -1,  # the paper lists its slots: no pattern (vee-10's [formation] says 0, vee)
        "FORM_SPACING": 0.0,
    }


@pytest.mark.parametrize("sysid", SYSIDS)
def test_params_for_are_the_scenarios(scenario, sysid):
    params = params_for(scenario, sysid)
    assert tuple(p[0] for p in params) == PARAM_NAMES and len(set(PARAM_NAMES)) == len(PARAM_NAMES)
    assert all(len(name) <= 16 and name.isascii() for name in PARAM_NAMES)
    assert {name: value for name, value, _ in params} == expected_params(scenario, sysid)
    for name, value, ptype in params:
        assert ptype == (PARAM_INT32 if isinstance(value, int) else PARAM_REAL32), name
    vee = dict((n, v) for n, v, _ in params_for(load_scenario("vee-10"), sysid))
    assert (vee["FORM_PATTERN"], vee["FORM_SPACING"]) == (0, 50.0)
    assert dict((n, v) for n, v, _ in params)["FORM_ROLE"] == (0 if sysid == 1 else 1)
    with pytest.raises(KeyError):
        params_for(scenario, 9)


# --------------------------------------------------------------------------- the target option


@pytest.mark.parametrize(
    "target, problem",
    [
        ("", "no scheme"),
        ("127.0.0.1:14550", "unsupported scheme"),
        ("udp:", "no port"),
        ("udp:127.0.0.1", "no port"),
        ("udp:127.0.0.1:", "is not a number"),
        ("udp::14550", "no host"),
        ("udp:127.0.0.1:0", "not in 1..65535"),
        ("udp:127.0.0.1:65536", "not in 1..65535"),
        ("udp:127.0.0.1:14550x", "is not a number"),
        ("udp:127.0.0.1:-1", "is not a number"),
        ("tcp:127.0.0.1:5760", "unsupported scheme 'tcp'"),
        ("udpin:127.0.0.1:14550", "does not listen"),
        ("udp:::1:14550", "in brackets"),
        ("udp:[::1:14550", "IPv6"),
    ],
)
def test_bad_targets_are_refused_with_the_option_and_the_expected_form(scenario, target, problem):
    with pytest.raises(ValueError) as e:
        GcsBridge(target, scenario)
    text = str(e.value)
    assert text.startswith(f"--gcs {target!r}: ") and problem in text
    assert "expected udp:HOST:PORT or udpout:HOST:PORT" in text


def test_good_targets(scenario):
    assert parse_target("udp:127.0.0.1:14550") == ("127.0.0.1", 14550)
    assert parse_target("udpout:localhost:14551") == ("localhost", 14551)
    assert parse_target("udp:[::1]:14550") == ("::1", 14550)
    with pytest.raises(ValueError, match="--gcs: expected a string"):
        GcsBridge(14550, scenario)  # type: ignore[arg-type]
    with pytest.raises(ValueError, match="relative_alt_m"):
        GcsBridge("udp:127.0.0.1:14550", scenario, relative_alt_m=math.nan)


# --------------------------------------------------------------------------- a ground station connected


def test_a_ground_station_sees_every_vehicle_on_the_map(gcs, bridge_for, scenario, mavutil):
    bridge = bridge_for(port_of(gcs))
    assert bridge.address[0] == "127.0.0.1" and bridge.running
    tlm = Vehicles()
    t = {"ms": 0}
    modes = {1: 0, 2: 1, 3: 2}  # the leader, a wingman on the link, one on radar (flightlog.MODE_CODES)

    def fly():  # the ground's telemetry handler, at 10 Hz of sim time
        for s in SYSIDS:
            bridge.on_telemetry(tlm.items(s, t["ms"], heartbeat=t["ms"] % 1000 == 0, mode=modes[s]))
        t["ms"] += 100

    def seen_all(msgs):
        return all(
            of(msgs, "HEARTBEAT", s) and of(msgs, "GLOBAL_POSITION_INT", s) and of(msgs, "HOME_POSITION", s)
            for s in SYSIDS
        )

    msgs = recv_until(gcs, seen_all, between=fly)
    home = scenario.home
    for s in SYSIDS:
        for hb in of(msgs, "HEARTBEAT", s):
            assert hb.get_srcComponent() == 1 and hb.type == mavlink2.MAV_TYPE_FIXED_WING
            assert hb.autopilot == mavlink2.MAV_AUTOPILOT_GENERIC and hb.system_status == mavlink2.MAV_STATE_ACTIVE
            assert (hb.base_mode, hb.custom_mode) == {
                1: (ARMED_CUSTOM | AUTO, 10),
                2: (ARMED_CUSTOM | GUIDED, 15),
                3: (ARMED_CUSTOM | AUTO | GUIDED, 10),
            }[s]
            assert mavutil.mode_string_v10(hb) == {1: "AUTO", 2: "GUIDED", 3: "AUTO"}[s]
        for gpi in of(msgs, "GLOBAL_POSITION_INT", s):
            assert gpi.get_srcComponent() == 1
            assert (gpi.lat, gpi.lon) != (0, 0)
            assert abs(gpi.lat / 1e7 - home.lat_deg) < 0.01 and abs(gpi.lon / 1e7 - home.lon_deg) < 0.01
        hp = of(msgs, "HOME_POSITION", s)[0]
        assert (hp.latitude, hp.longitude) == (round(home.lat_deg * 1e7), round(home.lon_deg * 1e7))
    assert not any(m.get_signed() for m in msgs)
    assert bridge.sent["HEARTBEAT"] >= 3 and bridge.errors == {}
    modes[3] = 3  # wingman 3 loses its leader
    t["ms"] = 1000 * (t["ms"] // 1000 + 1)
    msgs = recv_until(gcs, lambda g: any(hb.custom_mode == 12 for hb in of(g, "HEARTBEAT", 3)), between=fly)
    lost = [hb for hb in of(msgs, "HEARTBEAT", 3) if hb.custom_mode == 12][0]
    assert lost.base_mode == ARMED_CUSTOM | AUTO and mavutil.mode_string_v10(lost) == "LOITER"


def test_parameters_are_listed_read_and_refused(gcs, bridge_for, scenario):
    bridge = bridge_for(port_of(gcs))
    tlm = Vehicles()
    # a ground station talks back to the address it heard from: wait for the vehicles first
    recv_until(
        gcs,
        lambda msgs: len({m.get_srcSystem() for m in of(msgs, "HEARTBEAT")}) == 3,
        between=lambda: [bridge.on_telemetry(tlm.items(s, 0)) for s in SYSIDS],
    )

    def values(msgs, sysid):
        return {(m.param_index, m.param_id): m for m in of(msgs, "PARAM_VALUE", sysid)}

    # one vehicle
    gcs.mav.param_request_list_send(2, 1)
    msgs = recv_until(gcs, lambda ms: len(values(ms, 2)) == len(PARAM_NAMES), types="PARAM_VALUE")
    got = values(msgs, 2)
    counts = {m.param_count for m in got.values()}
    assert counts == {len(PARAM_NAMES)}
    assert sorted(i for i, _ in got) == list(range(len(PARAM_NAMES)))
    expected = expected_params(scenario, 2)
    for (i, name), m in got.items():
        assert name == PARAM_NAMES[i]
        assert m.param_value == f32(expected[name]), name
        assert m.param_type == (PARAM_INT32 if isinstance(expected[name], int) else PARAM_REAL32)
    assert not of(msgs, "PARAM_VALUE", 1) and not of(msgs, "PARAM_VALUE", 3)

    # every vehicle (target_system 0), as many answers as each promises
    gcs.mav.param_request_list_send(0, 0)
    msgs = recv_until(gcs, lambda ms: all(len(values(ms, s)) == len(PARAM_NAMES) for s in SYSIDS), types="PARAM_VALUE")
    for s in SYSIDS:
        assert {n: m.param_value for (_, n), m in values(msgs, s).items()} == {
            n: f32(v) for n, v in expected_params(scenario, s).items()
        }

    # read by index and by id
    gcs.mav.param_request_read_send(3, 1, b"", 5)
    (m,) = recv_until(gcs, lambda ms: len(ms) == 1, types="PARAM_VALUE")
    assert (m.get_srcSystem(), m.param_id, m.param_index, m.param_value) == (3, "NMPC_HORIZON", 5, 50.0)
    gcs.mav.param_request_read_send(1, 1, b"NMPC_TS", -1)
    (m,) = recv_until(gcs, lambda ms: len(ms) == 1, types="PARAM_VALUE")
    assert (m.param_id, m.param_index, m.param_count, m.param_value) == ("NMPC_TS", 6, len(PARAM_NAMES), f32(0.1))

    # a write is refused: the current value comes back, with a STATUSTEXT that says why
    gcs.mav.param_set_send(2, 1, b"NMPC_HORIZON", 99.0, PARAM_INT32)
    msgs = recv_until(
        gcs, lambda ms: of(ms, "PARAM_VALUE") and of(ms, "STATUSTEXT"), types=["PARAM_VALUE", "STATUSTEXT"]
    )
    (pv,), (st,) = of(msgs, "PARAM_VALUE", 2), of(msgs, "STATUSTEXT", 2)
    assert (pv.param_id, pv.param_value, pv.param_index) == ("NMPC_HORIZON", 50.0, 5)
    assert "read-only" in st.text and "NMPC_HORIZON" in st.text and st.severity == mavlink2.MAV_SEVERITY_WARNING
    gcs.mav.param_request_read_send(2, 1, b"NMPC_HORIZON", -1)
    (m,) = recv_until(gcs, lambda ms: len(ms) == 1, types="PARAM_VALUE")
    assert m.param_value == 50.0

    # an unknown name or index, or another system: no answer (the next request's answer comes first)
    gcs.mav.param_request_read_send(2, 1, b"NO_SUCH_PARAM", -1)
    gcs.mav.param_request_read_send(2, 1, b"", len(PARAM_NAMES))
    gcs.mav.param_request_list_send(7, 1)
    gcs.mav.param_set_send(2, 1, b"NO_SUCH_PARAM", 1.0, PARAM_REAL32)
    gcs.mav.param_request_read_send(2, 1, b"GPS_STD", -1)
    (m,) = recv_until(gcs, lambda ms: len(ms) == 1, types=["PARAM_VALUE", "STATUSTEXT"])
    assert m.param_id == "GPS_STD"
    assert bridge.ignored["PARAM_REQUEST_READ: unknown parameter"] == 2
    assert bridge.ignored["PARAM_SET: unknown parameter"] == 1
    assert bridge.ignored["PARAM_REQUEST_LIST: not for a vehicle here"] == 1
    assert bridge.received["PARAM_SET"] == 2 and bridge.errors == {}


def command_ack(gcs, send, command, *then):
    send()
    types = ["COMMAND_ACK", *then]
    msgs = recv_until(gcs, lambda ms: of(ms, "COMMAND_ACK") and all(of(ms, t) for t in then), types=types)
    (ack,) = of(msgs, "COMMAND_ACK")
    assert ack.command == command and ack.target_system == 255 and ack.target_component == 190
    return ack, msgs


def test_commands_are_acked_never_acted_on(gcs, bridge_for):
    bridge = bridge_for(port_of(gcs))
    tlm = Vehicles()
    recv_until(
        gcs, lambda ms: of(ms, "HEARTBEAT", 1), between=lambda: bridge.on_telemetry(tlm.items(1, 0, heartbeat=True)[:1])
    )  # a heartbeat, no report yet
    mav = gcs.mav

    def long(cmd, p1=0.0, target=1):
        return lambda: mav.command_long_send(target, 1, cmd, 0, p1, 0, 0, 0, 0, 0, 0)

    for cmd, p1 in [
        (mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 1.0),
        (mavlink2.MAV_CMD_NAV_TAKEOFF, 0.0),
        (mavlink2.MAV_CMD_DO_SET_MODE, 1.0),
        (mavlink2.MAV_CMD_REQUEST_PROTOCOL_VERSION, 1.0),
    ]:
        ack, _ = command_ack(gcs, long(cmd, p1), cmd)
        assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED

    ack, msgs = command_ack(
        gcs,
        long(mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 1.0),
        mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES,
        "AUTOPILOT_VERSION",
    )
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    (ver,) = of(msgs, "AUTOPILOT_VERSION", 1)
    assert ver.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    assert ver.capabilities & mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT

    req = mavlink2.MAV_CMD_REQUEST_MESSAGE
    for msg_id, kind in [
        (mavlink2.MAVLINK_MSG_ID_HOME_POSITION, "HOME_POSITION"),
        (mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION, "AUTOPILOT_VERSION"),
        (mavlink2.MAVLINK_MSG_ID_HEARTBEAT, "HEARTBEAT"),
    ]:
        ack, msgs = command_ack(gcs, long(req, float(msg_id)), req, kind)
        assert ack.result == mavlink2.MAV_RESULT_ACCEPTED and of(msgs, kind, 1)
    # no report heard yet: a position cannot be sent now, later it can
    ack, _ = command_ack(gcs, long(req, float(mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)), req)
    assert ack.result == mavlink2.MAV_RESULT_TEMPORARILY_REJECTED
    bridge.on_telemetry(tlm.items(1, 100, heartbeat=False))
    ack, msgs = command_ack(
        gcs, long(req, float(mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT)), req, "GLOBAL_POSITION_INT"
    )
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    # supported command, a message it cannot send or no message id at all: denied
    for p1 in (float(mavlink2.MAVLINK_MSG_ID_SYS_STATUS), 33.5, math.nan, -1.0, 1e30):
        ack, _ = command_ack(gcs, long(req, p1), req)
        assert ack.result == mavlink2.MAV_RESULT_DENIED, p1

    # COMMAND_INT too
    home_id = float(mavlink2.MAVLINK_MSG_ID_HOME_POSITION)
    ack, msgs = command_ack(
        gcs, lambda: mav.command_int_send(1, 1, 0, req, 0, 0, home_id, 0, 0, 0, 0, 0, 0.0), req, "HOME_POSITION"
    )
    assert ack.result == mavlink2.MAV_RESULT_ACCEPTED
    ack, _ = command_ack(
        gcs,
        lambda: mav.command_int_send(
            1, 1, 6, mavlink2.MAV_CMD_DO_REPOSITION, 0, 0, -1, 0, 0, 0, 363721000, 1273604000, 50.0
        ),
        mavlink2.MAV_CMD_DO_REPOSITION,
    )
    assert ack.result == mavlink2.MAV_RESULT_UNSUPPORTED

    # broadcast: every vehicle acks; another system or component: nobody does
    mav.command_long_send(5, 1, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    mav.command_long_send(1, 154, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    mav.command_long_send(0, 0, mavlink2.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 0, 0, 0, 0, 0, 0)
    msgs = recv_until(gcs, lambda ms: {m.get_srcSystem() for m in ms} == set(SYSIDS), types="COMMAND_ACK")
    assert len(msgs) == 3 and {m.result for m in msgs} == {mavlink2.MAV_RESULT_UNSUPPORTED}
    assert bridge.ignored["COMMAND_LONG: not for a vehicle here"] == 2
    assert bridge.errors == {}


def test_mission_request_list_gets_an_empty_mission(gcs, bridge_for):
    bridge = bridge_for(port_of(gcs))
    tlm = Vehicles()
    recv_until(gcs, lambda ms: of(ms, "HEARTBEAT", 2), between=lambda: bridge.on_telemetry(tlm.items(2, 0)))
    gcs.mav.mission_request_list_send(2, 1, mavlink2.MAV_MISSION_TYPE_MISSION)
    (mc,) = recv_until(gcs, lambda ms: len(ms) == 1, types="MISSION_COUNT")
    assert (mc.get_srcSystem(), mc.count, mc.target_system, mc.target_component) == (2, 0, 255, 190)
    assert mc.mission_type == mavlink2.MAV_MISSION_TYPE_MISSION
    gcs.mav.mission_request_list_send(2, 1, mavlink2.MAV_MISSION_TYPE_FENCE)
    (mc,) = recv_until(gcs, lambda ms: len(ms) == 1, types="MISSION_COUNT")
    assert mc.count == 0 and mc.mission_type == mavlink2.MAV_MISSION_TYPE_FENCE
    gcs.mav.mission_ack_send(2, 1, 0)  # QGroundControl acks the count: ignored, counted
    gcs.mav.param_request_read_send(2, 1, b"GPS_STD", -1)
    recv_until(gcs, lambda ms: len(ms) == 1, types="PARAM_VALUE")
    assert bridge.ignored["MISSION_ACK"] == 1 and bridge.received["MISSION_REQUEST_LIST"] == 2


FTP_OPEN_RO, FTP_BURST_READ, FTP_RESET, FTP_LIST, FTP_CREATE = 4, 15, 2, 3, 6


def ftp_request(seq: int, session: int, opcode: int, path: bytes = b"") -> list[int]:
    """A MAVLink FTP request payload, as MAVProxy's ``FTP_OP.pack`` makes it."""
    head = struct.pack("<HBBBBBBI", seq, session, opcode, len(path), 0, 0, 0, 0)
    return list((head + path).ljust(251, b"\0"))


def ftp_fields(payload: list[int]) -> tuple[int, ...]:
    """(seq, session, opcode, size, req_opcode, data[0]) of a reply payload."""
    seq, session, opcode, size, req_opcode = struct.unpack_from("<HBBBB", bytes(payload))
    return seq, session, opcode, size, req_opcode, payload[12]


@pytest.mark.parametrize(
    "opcode, error",
    [(FTP_OPEN_RO, 10), (FTP_LIST, 10), (FTP_BURST_READ, 4), (FTP_CREATE, 9), (1, 4), (0, 7), (16, 7), (99, 7)],
)
def test_ftp_requests_get_a_nak_with_the_spec_error(opcode, error):
    payload = ftp_reply(ftp_request(65535, 3, opcode, b"@PARAM/param.pck"))
    assert payload is not None and len(payload) == 251
    assert ftp_fields(payload) == (0, 3, 129, 1, opcode, error)  # seq + 1 (wrapped), same session, NAK
    assert not any(payload[13:])


def test_ftp_reset_sessions_succeeds_and_replies_are_not_answered():
    assert ftp_fields(ftp_reply(ftp_request(7, 0, FTP_RESET))) == (8, 0, 128, 0, FTP_RESET, 0)  # ACK: none to reset
    assert ftp_reply(ftp_request(7, 0, 128)) is None and ftp_reply(ftp_request(7, 0, 129)) is None
    assert ftp_reply([4, 0]) is None  # too short for the header
    assert ftp_fields(ftp_reply([300, -1] + [0] * 10)) == (65325, 0, 129, 1, 0, 7)  # bytes taken mod 256: 44, 255


def test_a_ground_station_gets_a_prompt_ftp_nak(gcs, bridge_for):
    bridge = bridge_for(port_of(gcs))
    tlm = Vehicles()
    recv_until(gcs, lambda ms: of(ms, "HEARTBEAT", 2), between=lambda: bridge.on_telemetry(tlm.items(2, 0)))
    # MAVProxy's first request on connection: the parameters as a file
    gcs.mav.file_transfer_protocol_send(0, 2, 1, ftp_request(41, 0, FTP_OPEN_RO, b"@PARAM/param.pck?withdefaults=1"))
    (nak,) = recv_until(gcs, lambda ms: len(ms) == 1, types="FILE_TRANSFER_PROTOCOL")
    assert (nak.get_srcSystem(), nak.get_srcComponent()) == (2, 1)
    assert (nak.target_network, nak.target_system, nak.target_component) == (0, 255, 190)  # back to the asker
    assert ftp_fields(nak.payload) == (42, 0, 129, 1, FTP_OPEN_RO, 10)  # FileNotFound
    # another system, or a reply: nobody answers; broadcast: every vehicle
    gcs.mav.file_transfer_protocol_send(0, 7, 1, ftp_request(43, 0, FTP_OPEN_RO, b"x"))
    gcs.mav.file_transfer_protocol_send(0, 2, 1, ftp_request(44, 0, 129))
    gcs.mav.file_transfer_protocol_send(0, 0, 0, ftp_request(45, 0, FTP_LIST, b"/"))
    msgs = recv_until(gcs, lambda ms: {m.get_srcSystem() for m in ms} == set(SYSIDS), types="FILE_TRANSFER_PROTOCOL")
    assert len(msgs) == 3 and {ftp_fields(m.payload) for m in msgs} == {(46, 0, 129, 1, FTP_LIST, 10)}
    assert bridge.ignored["FILE_TRANSFER_PROTOCOL: not for a vehicle here"] == 1
    assert bridge.ignored["FILE_TRANSFER_PROTOCOL: not a request"] == 1
    assert bridge.received["FILE_TRANSFER_PROTOCOL"] == 4 and bridge.errors == {}


def test_ftp_replies_are_rate_limited_per_vehicle(listener, bridge_for):
    clock = FakeClock()
    bridge = bridge_for(listener.port, wall_clock=clock)
    gs = Encoder(255, 190)

    def flood(n: int, sysid: int = 2) -> None:
        for k in range(n):
            listener.sock.sendto(
                gs.encode(
                    mavlink2.MAVLink_file_transfer_protocol_message(0, sysid, 1, ftp_request(k, 0, FTP_OPEN_RO, b"a"))
                ),
                bridge.address,
            )
        listener.sock.sendto(
            gs.encode(mavlink2.MAVLink_param_request_read_message(sysid, 1, b"GPS_STD", -1)), bridge.address
        )  # a marker: all of the flood before it was handled
        listener.until(lambda g: kinds(g, "PARAM_VALUE"))

    flood(20)  # at one instant of the wall clock: a burst, then nothing
    assert bridge.sent["FILE_TRANSFER_PROTOCOL"] == FTP_BURST and bridge.dropped["ftp reply"] == 20 - FTP_BURST
    flood(3, sysid=3)  # another vehicle has its own budget
    assert bridge.sent["FILE_TRANSFER_PROTOCOL"] == FTP_BURST + 3
    clock.t += 2.5 * MIN_INTERVAL_S  # two more for vehicle 2
    flood(5)
    assert bridge.sent["FILE_TRANSFER_PROTOCOL"] == FTP_BURST + 3 + 2 and bridge.errors == {}


# --------------------------------------------------------------------------- rate limiting and keep-alive


class Listener:
    """A plain UDP listener (decoded with the codec), for exact counts of what the bridge sent."""

    def __init__(self) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", 0))
        self.sock.settimeout(0.1)
        self.port = self.sock.getsockname()[1]
        self.dec = Decoder()
        self.peer: Any = None

    def until(
        self,
        done: Callable[[list[Any]], bool],
        deadline_s: float = DEADLINE_S,
        on_timeout: Callable[[], None] | None = None,
    ) -> list[Any]:
        """What arrives until ``done(items)``; ``on_timeout`` is called after each 0.1 s of silence."""
        got: list[Any] = []
        end = time.monotonic() + deadline_s
        while not done(got):
            if time.monotonic() > end:
                pytest.fail(f"not seen within {deadline_s} s; got {[type(g).__name__ for g in got]}")
            try:
                data, self.peer = self.sock.recvfrom(65535)
            except TimeoutError:
                if on_timeout is not None:
                    on_timeout()
                continue
            got += [it.msg if isinstance(it, OtherDecoded) else it for it in self.dec.feed(data)]
        return got

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def listener() -> Iterator[Listener]:
    lst = Listener()
    yield lst
    lst.close()


def kinds(items: list[Any], name: str) -> list[Any]:
    return [it for it in items if getattr(it, "get_type", lambda: None)() == name]


def test_only_the_newest_goes_out_at_10_hz(listener, bridge_for):
    clock = FakeClock()
    bridge = bridge_for(listener.port, wall_clock=clock)
    tlm = Vehicles()
    # 20x real time: 100 reports and 10 heartbeats within the same wall-clock instant
    for k in range(100):
        bridge.on_telemetry(tlm.items(2, 100 * k, heartbeat=k % 10 == 0, mode=k // 10 % 4))
    got = listener.until(lambda g: kinds(g, "GLOBAL_POSITION_INT"))
    clock.t += 1.5 * MIN_INTERVAL_S  # the bridge's thread sends what it held: the newest report and heartbeat
    got += listener.until(lambda g: kinds(g, "GLOBAL_POSITION_INT"))
    clock.t += 1.5 * MIN_INTERVAL_S
    bridge.on_telemetry(tlm.items(2, 10_000, heartbeat=True, mode=3))
    got += listener.until(lambda g: any(m.time_boot_ms == 10_000 for m in kinds(g, "LOCAL_POSITION_NED")))  # the last
    assert [m.time_boot_ms for m in kinds(got, "GLOBAL_POSITION_INT")] == [0, 9_900, 10_000]
    assert [m.time_boot_ms for m in kinds(got, "ATTITUDE")] == [0, 9_900, 10_000]
    hb = [it for it in got if isinstance(it, HeartbeatDecoded)]
    assert [h.mode_code for h in hb] == [0, 1, 3]
    assert bridge.dropped["report"] == 98 and bridge.dropped["heartbeat"] == 8
    assert len(kinds(got, "HOME_POSITION")) == len(kinds(got, "GPS_GLOBAL_ORIGIN")) == 1  # once, on the first report


def test_a_heard_vehicle_beats_every_second_of_wall_time_and_a_silent_one_stops(listener, bridge_for):
    clock = FakeClock()
    bridge = bridge_for(listener.port, wall_clock=clock)
    tlm = Vehicles()
    bridge.on_telemetry(tlm.items(3, 0, heartbeat=True, mode=2))
    got = listener.until(lambda g: any(isinstance(it, HeartbeatDecoded) for it in g))
    # a slow flight: reports but no heartbeat for a while; the ground station still gets one a second
    for step in range(1, 4):
        clock.t += KEEPALIVE_S + 0.01
        bridge.on_telemetry(tlm.items(3, 100 * step, heartbeat=False))
        got += listener.until(lambda g: any(isinstance(it, HeartbeatDecoded) for it in g))
    assert bridge.sent["HEARTBEAT"] == 4
    # GPS_GLOBAL_ORIGIN / HOME_POSITION come again after ORIGIN_EVERY_S while heard
    clock.t += 2.5
    bridge.on_telemetry(tlm.items(3, 400, heartbeat=False))
    got = listener.until(lambda g: kinds(g, "HOME_POSITION"))
    assert bridge.sent["HOME_POSITION"] == 2
    # silent for longer than HEARD_S: no more keep-alives (a ground station then sees the link lost)
    clock.t += HEARD_S + 1.0
    sent = bridge.sent["HEARTBEAT"]
    for _ in range(2):  # the thread pumps between two requests it answers
        listener.sock.sendto(
            Encoder(255, 190).encode(mavlink2.MAVLink_param_request_read_message(3, 1, b"GPS_STD", -1)), bridge.address
        )
        listener.until(lambda g: kinds(g, "PARAM_VALUE"))
    assert bridge.sent["HEARTBEAT"] == sent


def test_a_wall_clock_stepped_back_delays_telemetry_by_one_interval_only(listener, bridge_for):
    clock = FakeClock()
    bridge = bridge_for(listener.port, wall_clock=clock)
    tlm = Vehicles()
    bridge.on_telemetry(tlm.items(1, 0))
    listener.until(lambda g: kinds(g, "LOCAL_POSITION_NED"))
    clock.t -= 3600.0  # NTP steps the clock back an hour
    bridge.on_telemetry(tlm.items(1, 100, heartbeat=False))
    clock.t += 1.5 * MIN_INTERVAL_S
    got = listener.until(lambda g: kinds(g, "LOCAL_POSITION_NED"))
    assert [m.time_boot_ms for m in kinds(got, "GLOBAL_POSITION_INT")] == [100]


def test_statustexts_are_all_forwarded_in_order(listener, bridge_for):
    clock = FakeClock()
    bridge = bridge_for(listener.port, wall_clock=clock)
    tlm = Vehicles()
    texts = ["2: leader 1 -> radar", "2: leader 1 -> lost", "2: leader 1 -> comm"]
    for k, text in enumerate(texts):
        bridge.on_telemetry(tlm.items(2, 100 * k, heartbeat=False, status=text))
    got = listener.until(lambda g: len([it for it in g if isinstance(it, StatusDecoded)]) == 3)
    st = [it for it in got if isinstance(it, StatusDecoded)]
    assert [s.text for s in st] == texts and {s.sysid for s in st} == {2}
    assert bridge.dropped["statustext"] == 0


def test_bad_telemetry_items_never_raise(bridge_for, listener):
    bridge = bridge_for(listener.port)
    bridge.on_telemetry([OtherDecoded(9, 1, None), HeartbeatDecoded(200, 1, 0, 1)])  # not in the scenario
    bridge.on_telemetry([None, 42])  # type: ignore[list-item]
    bridge.on_telemetry(None)  # type: ignore[arg-type]
    assert bridge.ignored["telemetry of a system not in the scenario"] == 4
    assert sum(bridge.errors.values()) == 1  # iterating None
    bad = PeerReport.make(1, 0, np.array([25.0, math.nan, 0.0, 0.0]), np.zeros((2, 2)))
    bridge.on_telemetry([ReportDecoded(bad)])  # a value no frame can carry: counted, the others go on
    bridge.on_telemetry(Vehicles().items(2, 0))
    listener.until(lambda g: kinds(g, "GLOBAL_POSITION_INT"))
    assert any(k.startswith("send 1:") for k in bridge.errors) and bridge.running


# --------------------------------------------------------------------------- hostile ground stations


def with_crc(frame: bytes | bytearray) -> bytes:
    f = bytearray(frame)
    msg_id = f[7] | (f[8] << 8) | (f[9] << 16)
    end = 10 + f[1]
    crc = mavlink2.x25crc(bytes(f[1:end]))
    crc.accumulate(bytes((mavlink2.mavlink_map[msg_id].crc_extra,)))
    f[end : end + 2] = crc.crc.to_bytes(2, "little")
    return bytes(f)


def gcs_frames() -> list[bytes]:
    """What ground stations send, hostile values included, from a few systems."""
    out = []
    for sysid in (255, 1, 0xBE):
        e = Encoder(sysid, 190)
        for msg in (
            mavlink2.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3),
            mavlink2.MAVLink_param_request_list_message(0, 0),
            mavlink2.MAVLink_param_request_read_message(2, 1, b"NMPC_TS", -1),
            mavlink2.MAVLink_param_request_read_message(1, 1, b"", 32767),
            mavlink2.MAVLink_param_request_read_message(3, 1, b"\xff" * 16, -32768),
            mavlink2.MAVLink_param_set_message(2, 1, b"FORM_ROLE", math.nan, 6),
            mavlink2.MAVLink_param_set_message(1, 0, b"NMPC_V_MAX", 1e38, 9),
            mavlink2.MAVLink_command_long_message(1, 1, 512, 0, math.inf, 0, 0, 0, 0, 0, 0),
            mavlink2.MAVLink_command_long_message(0, 0, 400, 7, 1, 21196, 0, 0, 0, 0, 0),
            mavlink2.MAVLink_command_long_message(3, 1, 520, 0, 1, 0, 0, 0, 0, 0, 0),
            mavlink2.MAVLink_command_int_message(2, 1, 255, 512, 9, 9, -1e38, 0, 0, 0, -(2**31), 2**31 - 1, math.nan),
            mavlink2.MAVLink_mission_request_list_message(2, 1, 255),
            mavlink2.MAVLink_statustext_message(9, b"\xc3" * 50, 65535, 255),
        ):
            out.append(e.encode(msg))
    return out


def hostile(rng: np.random.Generator, frames: list[bytes], count: int) -> Iterator[bytes]:
    """Random, truncated, bit-flipped, re-CRCed and length-mangled frames, and valid frames of random messages."""
    ids = sorted(mavlink2.mavlink_map)
    for k in range(count):
        kind = k % 8
        f = bytearray(frames[rng.integers(len(frames))])
        if kind == 0:
            yield rng.bytes(int(rng.integers(1, 600)))
        elif kind == 1:
            yield bytes(f[: rng.integers(1, len(f))])
        elif kind == 2:
            for bit in rng.choice(8 * len(f), size=int(rng.integers(1, 4)), replace=False):
                f[bit // 8] ^= 1 << int(bit % 8)
            yield bytes(f)
        elif kind == 3:  # payload bytes changed, CRC recomputed: a valid frame with arbitrary values
            for i in rng.integers(10, 10 + f[1], size=int(rng.integers(1, 4))):
                f[int(i)] ^= int(rng.integers(1, 256))
            yield with_crc(f)
        elif kind == 4:
            f[1] = int(rng.choice([v for v in (255, 254, 0, f[1] + 1, f[1] - 1) if v != f[1] and 0 <= v <= 255]))
            yield bytes(f) + rng.bytes(int(rng.integers(0, 300)))
        elif kind == 5:
            b = bytearray(rng.bytes(int(rng.integers(1, 400))))
            for i in rng.integers(0, len(b), size=int(rng.integers(1, 8))):
                b[int(i)] = 0xFD
            yield bytes(b)
        elif kind == 6:  # several frames in one datagram, one of them scrambled
            parts = [bytearray(frames[rng.integers(len(frames))]) for _ in range(int(rng.integers(2, 5)))]
            j = int(rng.integers(len(parts)))
            parts[j][int(rng.integers(len(parts[j])))] ^= 0xFF
            yield b"".join(bytes(p) for p in parts)
        else:  # any message of the dialect, random payload, valid CRC, addressed to a vehicle or to all
            msg_id = int(ids[rng.integers(len(ids))])
            plen = int(rng.integers(1, 256))
            payload = bytearray(rng.bytes(plen))
            if plen >= 2 and rng.random() < 0.5:
                payload[:2] = bytes([int(rng.integers(0, 4)), int(rng.choice([0, 1]))])
            head = bytes(
                [
                    0xFD,
                    plen,
                    0,
                    0,
                    int(rng.integers(256)),
                    int(rng.integers(256)),
                    int(rng.integers(256)),
                    msg_id & 0xFF,
                    (msg_id >> 8) & 0xFF,
                    msg_id >> 16,
                ]
            )
            yield with_crc(head + bytes(payload) + b"\0\0")


def test_twenty_thousand_hostile_datagrams_leave_the_bridge_answering(gcs, bridge_for, listener):
    bridge = bridge_for(port_of(gcs))
    tlm = Vehicles()
    recv_until(gcs, lambda ms: of(ms, "HEARTBEAT", 1), between=lambda: bridge.on_telemetry(tlm.items(1, 0)))
    rng = np.random.default_rng(4)
    frames = gcs_frames()
    sync_enc = Encoder(255, 191)
    sync = Listener()  # its own socket: the hostile one's replies may overflow (and be dropped)
    try:
        request = sync_enc.encode(mavlink2.MAVLink_param_request_read_message(3, 1, b"", 14))

        def ask() -> None:
            sync.sock.sendto(request, bridge.address)

        for k, data in enumerate(hostile(rng, frames, 20_000)):
            listener.sock.sendto(data, bridge.address)
            if k % 100 == 99:  # flow control: wait until the bridge has read this far (asked again if lost)
                ask()
                sync.until(
                    lambda g: any(m.get_srcSystem() == 3 and m.param_id == "GPS_STD" for m in kinds(g, "PARAM_VALUE")),
                    on_timeout=ask,
                )
    finally:
        sync.close()
    assert bridge.running
    assert bridge.datagrams >= 19_000  # all but what the kernel might drop (the flow control keeps it at none here)
    # a ground station is still answered, completely
    gcs.mav.param_request_list_send(1, 1)

    def complete(ms):
        return {m.param_index for m in of(ms, "PARAM_VALUE", 1)} == set(range(len(PARAM_NAMES)))

    recv_until(gcs, complete, types="PARAM_VALUE")
    rejected = sum(bridge.rejected.values())
    assert rejected >= 5_000 and {r for r, _ in bridge.rejected} <= {"malformed", "bad_value", "stale"}
    assert bridge.received["PARAM_REQUEST_READ"] >= 40 and sum(bridge.ignored.values()) > 0
    # every hostile value was handled, none reached the catch-alls
    assert not [k for k in bridge.errors if k.startswith(("handler", "thread", "recvfrom"))], bridge.errors
    assert bridge.sent["COMMAND_ACK"] > 0 and bridge.sent["PARAM_VALUE"] > 0


def test_a_bug_in_a_handler_is_counted_and_the_thread_goes_on(gcs, bridge_for, monkeypatch):
    def broken(self, v, item, addr):
        raise RuntimeError("a bug")

    monkeypatch.setitem(GcsBridge._HANDLERS, mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST, broken)
    bridge = bridge_for(port_of(gcs))
    tlm = Vehicles()
    recv_until(gcs, lambda ms: of(ms, "HEARTBEAT", 2), between=lambda: bridge.on_telemetry(tlm.items(2, 0)))
    gcs.mav.mission_request_list_send(2, 1)
    gcs.mav.param_request_read_send(2, 1, b"GPS_STD", -1)
    (m,) = recv_until(gcs, lambda ms: len(ms) == 1, types=["PARAM_VALUE", "MISSION_COUNT"])
    assert m.get_type() == "PARAM_VALUE" and bridge.errors["handler: RuntimeError"] == 1 and bridge.running


# --------------------------------------------------------------------------- life cycle


def test_close_is_idempotent_and_joins_the_thread(scenario, listener):
    b = GcsBridge(f"udp:127.0.0.1:{listener.port}", scenario)
    b.close()  # before start: fine
    b = GcsBridge(f"udpout:localhost:{listener.port}", scenario)
    b.start()
    thread = b._thread
    assert thread is not None and thread.is_alive() and b.address[0] == "127.0.0.1"
    with pytest.raises(RuntimeError, match="already started"):
        b.start()
    b.close()
    b.close()
    assert not thread.is_alive() and not b.running
    with pytest.raises(RuntimeError, match="closed"):
        b.start()
    b.on_telemetry(Vehicles().items(1, 0))  # after close: nothing sent, nothing raised
    assert b.errors == {}
    with GcsBridge(f"udp:127.0.0.1:{listener.port}", scenario) as c:
        assert c.running
    assert not c.running and "closed" in repr(c)


def test_stats_are_plain_json(scenario, listener, bridge_for):
    import json

    bridge = bridge_for(listener.port)
    bridge.on_telemetry(Vehicles().items(1, 0))
    listener.until(lambda g: kinds(g, "GLOBAL_POSITION_INT"))
    listener.sock.sendto(b"\xfd garbage", bridge.address)
    listener.sock.sendto(
        Encoder(255, 190).encode(mavlink2.MAVLink_param_request_read_message(1, 1, b"", 0)), bridge.address
    )
    listener.until(lambda g: kinds(g, "PARAM_VALUE"))
    s = json.loads(json.dumps(bridge.stats()))
    assert s["sent"]["GLOBAL_POSITION_INT"] == 1 and s["received"] == {"PARAM_REQUEST_READ": 1}
    assert list(s["rejected"].values()) == [1] and next(iter(s["rejected"])).startswith("malformed:")


def test_the_bridge_does_not_import_mavutil():
    code = (
        "import os, sys; env = dict(os.environ); import ground.gcs; "
        "assert 'pymavlink.mavutil' not in sys.modules; assert dict(os.environ) == env; print('ok')"
    )
    out = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=60)
    assert out.returncode == 0 and out.stdout.strip() == "ok", out.stderr


# --------------------------------------------------------------------------- no amplifier, loopback unless told


def test_replies_are_rate_limited_per_source_and_refusals_counted(listener, bridge_for, scenario):
    """One 13-byte PARAM_REQUEST_LIST asks for every vehicle's 17 parameters: a flood of them draws at most
    AMPLIFICATION times its bytes (and one burst) back, the rest refused whole and counted, while a small
    request is still answered; another source has its own budget; the budget refills with the wall clock."""
    from ground.gcs import AMPLIFICATION, REFILL_BYTES_PER_S

    clock = FakeClock()
    bridge = bridge_for(listener.port, wall_clock=clock)
    gs = Encoder(255, 190)
    ask_all = gs.encode(mavlink2.MAVLink_param_request_list_message(0, 0))
    assert len(ask_all) < 20
    per_list = 3 * len(PARAM_NAMES)

    def received(sock: socket.socket) -> tuple[list[Any], int]:
        """What came back to ``sock`` until the MISSION_COUNT that answers the marker, and its bytes."""
        sock.sendto(gs.encode(mavlink2.MAVLink_mission_request_list_message(2, 1, 0)), bridge.address)
        items, nbytes = [], 0
        dec = Decoder()
        while not kinds(items, "MISSION_COUNT"):
            data = sock.recv(65535)
            nbytes += len(data)
            items += [it.msg if isinstance(it, OtherDecoded) else it for it in dec.feed(data)]
        return items, nbytes

    for _ in range(100):
        listener.sock.sendto(ask_all, bridge.address)
    listener.sock.settimeout(DEADLINE_S)
    got, nbytes = received(listener.sock)  # the marker is answered: a small request always is
    lists = len(kinds(got, "PARAM_VALUE")) / per_list
    assert lists >= 2  # a ground station that connects gets the fleet's parameters at once
    assert nbytes <= bridge.reply_burst_bytes + AMPLIFICATION * (100 * len(ask_all) + 100)  # no amplifier
    refused = dict(bridge.refused)
    assert refused["rate limit"] >= 3 * 90  # most of the hundred, once per vehicle addressed
    assert bridge.refusals() == refused and bridge.stats()["refused"] == refused
    other = Listener()  # another ground station: a budget of its own
    try:
        other.sock.sendto(ask_all, bridge.address)
        other.sock.settimeout(DEADLINE_S)
        assert len(kinds(received(other.sock)[0], "PARAM_VALUE")) == per_list
    finally:
        other.close()
    clock.t += bridge.reply_burst_bytes / REFILL_BYTES_PER_S  # the first source's budget refills, at its rate
    listener.sock.sendto(ask_all, bridge.address)
    assert len(kinds(received(listener.sock)[0], "PARAM_VALUE")) == per_list
    assert bridge.refused == refused and bridge.errors == {}


def test_the_bridge_answers_on_loopback_unless_told_to_answer_a_remote_host(scenario):
    for target in ("udp:127.0.0.1:14550", "udpout:localhost:14550"):
        with GcsBridge(target, scenario) as b:
            assert b.address[0] == "127.0.0.1"
    remote = "udp:203.0.113.7:14550"  # TEST-NET-3: a host elsewhere
    b = GcsBridge(remote, scenario)
    with pytest.raises(ValueError, match=r"203\.0\.113\.7 is not on this host.*add --gcs-remote"):
        b.start()
    assert not b.running
    b.close()
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.connect(("203.0.113.7", 14550))
    interface = probe.getsockname()[0]
    probe.close()
    with GcsBridge(remote, scenario, remote=True) as b:
        assert b.address[0] == interface and interface not in ("0.0.0.0", "127.0.0.1")  # that interface only


def test_run_refuses_a_remote_gcs_target_without_gcs_remote_in_one_line(capsys):
    from ground.gcs import remote_problem
    from sitl_formation.launch import cli

    assert remote_problem("udp:127.0.0.1:14550") is None and remote_problem("udp:localhost:14550") is None
    assert cli.main(["run", "--gcs", "udp:203.0.113.7:14550", "--out", "/nonexistent/never-made"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == (
        "sitl-formation run: --gcs udp:203.0.113.7:14550: 203.0.113.7 is not on this host; the bridge answers "
        "only on loopback unless told to answer from the network: add --gcs-remote"
    )
