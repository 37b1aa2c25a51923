"""The MAVLink 2 codec: PeerReport round trips, pymavlink interoperability, plan assembly, garbage, georeference,
and the fast paths against the all-pymavlink ones."""

import dataclasses
import math
import os
import pickle
import struct
import subprocess
import sys
from collections import Counter

import numpy as np
import pytest
from helpers import WALL, FakeClock
from pymavlink.dialects.v20 import common as mavlink2

from sitl_formation.messages import codec, framing
from sitl_formation.messages.codec import (
    Decoder,
    Encoder,
    HeartbeatDecoded,
    OtherDecoded,
    ReportDecoded,
    StatusDecoded,
    TruthDecoded,
)
from sitl_formation.messages.geodesy import EARTH_RADIUS_M, global_to_local, local_to_global
from sitl_formation.messages.plan import plan_parts
from sitl_formation.messages.signing import signature, signing_timestamp
from sitl_formation.messages.types import PeerReport

KEY = bytes(range(32))


def make_report(rng, n=50, sysid=2, time_ms=12_300):
    x = np.array([rng.uniform(15, 30), rng.uniform(-math.pi, math.pi), rng.uniform(-5e3, 5e3), rng.uniform(-5e3, 5e3)])
    return PeerReport.make(sysid, time_ms, x, rng.normal(scale=2.0, size=(n, 2)))


def frames_of(data):
    """Split well-formed MAVLink 2 frames (test helper; the Decoder has its own robust framer)."""
    out, i = [], 0
    while i < len(data):
        assert data[i] == 0xFD
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        out.append(data[i : i + n])
        i += n
    assert i == len(data)
    return out


def reports(items):
    return [it.report for it in items if isinstance(it, ReportDecoded)]


def same_bits(a, b):
    return (
        a.sysid == b.sysid
        and a.time_ms == b.time_ms
        and a.x.tobytes() == b.x.tobytes()
        and a.u_plan.dtype == b.u_plan.dtype
        and a.u_plan.shape == b.u_plan.shape
        and a.u_plan.tobytes() == b.u_plan.tobytes()
    )


def pymavlink_parse(data, key=None):
    mav = mavlink2.MAVLink(None)
    if key is not None:
        mav.signing.secret_key = key
    msgs = mav.parse_buffer(data) or []
    return msgs


def with_crc(frame):
    """``frame`` (unsigned) with its CRC recomputed, as a corrupting sender would."""
    f = bytearray(frame)
    msg_id = f[7] | (f[8] << 8) | (f[9] << 16)
    end = 10 + f[1]
    crc = mavlink2.x25crc(bytes(f[1:end]))
    crc.accumulate(bytes((mavlink2.mavlink_map[msg_id].crc_extra,)))
    f[end : end + 2] = crc.crc.to_bytes(2, "little")
    return bytes(f)


# --------------------------------------------------------------------------- round trips


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
@pytest.mark.parametrize("n", [1, 2, 26, 27, 50, 55, 56, 100, 500])
def test_report_round_trip_is_bit_exact(n, key):
    rng = np.random.default_rng(n)
    clock = FakeClock()
    enc = Encoder(2, key=key, link_id=3, wall_clock=clock)
    dec = Decoder(key=key, own_sysid=1, wall_clock=clock)
    for k in range(3):
        r = make_report(rng, n=n, time_ms=1000 + 100 * k)
        data = enc.report(r)
        assert len(frames_of(data)) == 2 + plan_parts(n)
        got = dec.feed(data)
        assert len(reports(got)) == 1 and same_bits(reports(got)[0], r)
        assert reports(got)[0].u_plan.shape == (n, 2)
    assert not dec.rejected
    assert dec.pending_plans == 0


def test_plan_part_boundaries():
    assert [plan_parts(n) for n in (1, 26, 27, 55, 56, 500)] == [1, 1, 2, 2, 3, 18]


def test_each_frame_decodes_with_pymavlinks_own_parser():
    rng = np.random.default_rng(1)
    r = make_report(rng, n=50)
    for key in (None, KEY):
        enc = Encoder(2, key=key, wall_clock=FakeClock())
        msgs = pymavlink_parse(enc.report(r), key=key)
        types = [m.get_type() for m in msgs]
        assert types == ["LOCAL_POSITION_NED", "ATTITUDE"] + ["DEBUG_FLOAT_ARRAY"] * 2
        assert all(m.get_srcSystem() == 2 and m.get_srcComponent() == 1 for m in msgs)
        assert all(m.get_signed() == (key is not None) for m in msgs)
        assert [m.get_seq() for m in msgs] == [0, 1, 2, 3]
        v, psi, x, y = (float(c) for c in r.x)
        lpn, att, p0, p1 = msgs
        assert lpn.time_boot_ms == r.time_ms and (lpn.x, lpn.y, lpn.z) == (x, y, 0.0)
        assert lpn.vx == pytest.approx(v * math.cos(psi), rel=1e-6) and lpn.vy == pytest.approx(
            v * math.sin(psi), rel=1e-6
        )
        assert att.yaw == pytest.approx(psi, abs=1e-6) and att.pitch == 0.0
        assert att.roll == pytest.approx(math.atan(float(r.u_plan[0, 1]) / 9.81), rel=1e-6)
        assert (p0.name, p0.time_usec, p0.array_id, p1.array_id) == (
            "plan",
            r.time_ms * 1000,
            0 | (2 << 8),
            1 | (2 << 8),
        )
        floats = np.array(p0.data + p1.data, dtype=np.float32)
        assert floats[:4].tobytes() == r.x.tobytes() and floats[4] == 50
        assert floats[5:105].tobytes() == r.u_plan.tobytes() and not floats[105:].any()


def test_attitude_yaw_is_wrapped_and_the_plan_keeps_psi():
    r = PeerReport.make(2, 0, np.array([20.0, 3.5, 0.0, 0.0]), np.zeros((3, 2)))
    msgs = pymavlink_parse(Encoder(2).report(r))
    assert msgs[1].yaw == pytest.approx(3.5 - 2 * math.pi, abs=1e-6)
    got = reports(Decoder().feed(Encoder(2).report(r)))
    assert same_bits(got[0], r)


def test_heartbeat_statustext_and_other_messages():
    enc = Encoder(3, key=KEY, wall_clock=FakeClock())
    dec = Decoder(key=KEY, wall_clock=FakeClock())
    long_text = "x" * 60
    data = (
        enc.heartbeat(3)
        + enc.statustext("2: leader 1 -> radar")
        + enc.statustext(long_text, mavlink2.MAV_SEVERITY_WARNING)
    )
    data += enc.statustext("café")
    data += enc.encode(mavlink2.MAVLink_system_time_message(1_700_000_000_000_000, 4_000))
    got = dec.feed(data)
    assert got[0] == HeartbeatDecoded(sysid=3, compid=1, mode_code=3, mav_type=mavlink2.MAV_TYPE_FIXED_WING)
    assert got[1] == StatusDecoded(sysid=3, text="2: leader 1 -> radar", severity=mavlink2.MAV_SEVERITY_NOTICE)
    assert got[2] == StatusDecoded(sysid=3, text="x" * 50, severity=mavlink2.MAV_SEVERITY_WARNING)
    assert got[3].text == "caf?"
    assert (
        isinstance(got[4], OtherDecoded) and got[4].msg.get_type() == "SYSTEM_TIME" and got[4].msg.time_boot_ms == 4_000
    )
    hb = pymavlink_parse(enc.heartbeat(3), key=KEY)[0]
    assert (hb.type, hb.autopilot, hb.custom_mode, hb.system_status) == (
        mavlink2.MAV_TYPE_FIXED_WING,
        mavlink2.MAV_AUTOPILOT_GENERIC,
        12,  # ArduPlane's LOITER: a lost wingman
        mavlink2.MAV_STATE_ACTIVE,
    )
    flags = (
        mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
        | mavlink2.MAV_MODE_FLAG_AUTO_ENABLED
        | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
    )
    assert hb.base_mode == flags
    assert not dec.rejected


def test_global_position_is_georeferenced_to_home():
    home = (36.3721, -94.2088, 380.0)
    msg = pymavlink_parse(
        Encoder(2).global_position(5_000, 1000.0, -500.0, 120.0, 18.0, -6.0, math.radians(-30.0), *home)
    )[0]
    lat, lon = local_to_global(1000.0, -500.0, home[0], home[1])
    assert (msg.time_boot_ms, msg.lat, msg.lon) == (5_000, round(lat * 1e7), round(lon * 1e7))
    assert (msg.alt, msg.relative_alt, msg.vx, msg.vy, msg.vz, msg.hdg) == (500_000, 120_000, 1800, -600, 0, 33_000)
    with pytest.raises(ValueError, match="alt_m"):
        Encoder(2).global_position(0, 0.0, 0.0, math.nan, 0.0, 0.0, 0.0, *home)


def test_encoder_refuses_reports_it_cannot_represent():
    enc = Encoder(2)
    with pytest.raises(ValueError, match="u_plan"):
        enc.report(PeerReport.make(2, 0, np.ones(4), np.ones((501, 2))))
    with pytest.raises(ValueError, match="time_ms"):
        enc.report(PeerReport.make(2, -1, np.ones(4), np.ones((3, 2))))
    with pytest.raises(ValueError, match="sysid"):
        Encoder(0)


@pytest.mark.integration  # a process of its own
def test_importing_the_codec_leaves_environment_and_mavutil_alone():
    code = (
        "import os, sys; env = dict(os.environ); import sitl_formation.messages.codec, sitl_formation.messages.signing;"
        "assert dict(os.environ) == env; assert 'pymavlink.mavutil' not in sys.modules; print('ok')"
    )
    res = subprocess.run(
        [sys.executable, "-c", code],
        capture_output=True,
        text=True,
        env={k: v for k, v in os.environ.items() if not k.startswith("MAVLINK")},
    )
    assert res.returncode == 0, res.stderr
    assert res.stdout.strip() == "ok"
    code = "import sys, sitl_formation.messages; assert not any(m.startswith('pymavlink') for m in sys.modules)"
    assert subprocess.run([sys.executable, "-c", code]).returncode == 0


# --------------------------------------------------------------------------- plan assembly


def test_plan_parts_out_of_order_and_duplicated():
    rng = np.random.default_rng(2)
    r = make_report(rng, n=120)  # 245 floats: 5 parts
    frames = frames_of(Encoder(2).report(r))
    plan = frames[2:]
    assert len(plan) == 5
    dec = Decoder()
    order = rng.permutation(len(plan))
    got = []
    for k in order:
        got += dec.feed(plan[k])
        got += dec.feed(plan[k])  # every part twice
    assert len(reports(got)) == 1 and same_bits(reports(got)[0], r)
    # the copy of the last part came after its report was delivered: stale, never a second report
    assert dec.rejected == {("stale", 2): 1}
    assert reports(dec.feed(b"".join(plan))) == []
    assert dec.rejected == {("stale", 2): 6}


def test_missing_part_holds_the_report_and_a_newer_one_evicts_it():
    rng = np.random.default_rng(3)
    enc = Encoder(2)
    dec = Decoder()
    old = frames_of(enc.report(make_report(rng, n=50, time_ms=100)))
    assert reports(dec.feed(b"".join(old[:3]))) == []  # plan part 1 lost
    assert dec.pending_plans == 1
    new = make_report(rng, n=50, time_ms=200)
    assert same_bits(reports(dec.feed(enc.report(new)))[0], new)
    assert dec.pending_plans == 0
    assert reports(dec.feed(old[3])) == [] and dec.rejected[("stale", 2)] == 1


def test_partial_plans_per_sender_are_bounded():
    rng = np.random.default_rng(4)
    enc = Encoder(2)
    dec = Decoder(max_pending_plans=4)
    firsts = [frames_of(enc.report(make_report(rng, n=50, time_ms=100 * k)))[2] for k in range(1, 8)]
    for f in firsts:
        dec.feed(f)
    assert dec.pending_plans == 4
    assert reports(dec.feed(firsts[0])) == [] and dec.rejected[("stale", 2)] == 1  # older than every pending one


def plan_frame(enc, time_usec, array_id, floats):
    data = list(floats) + [0.0] * (58 - len(floats))
    return enc.encode(mavlink2.MAVLink_debug_float_array_message(time_usec, b"plan", array_id, data))


def test_inconsistent_parts_are_bad_values():
    enc = Encoder(2)
    header = [20.0, 0.1, 0.0, 0.0]
    cases = {
        "N says 1 part, array_id 2": plan_frame(enc, 1000, 0 | (2 << 8), header + [1.0, 0.0, 0.0]),
        "part index >= count": plan_frame(enc, 1000, 2 | (2 << 8), [0.0]),
        "zero parts": plan_frame(enc, 1000, 0, header + [1.0, 0.0, 0.0]),
        "N = 0": plan_frame(enc, 1000, 0 | (1 << 8), header + [0.0]),
        "N = 501": plan_frame(enc, 1000, 0 | (18 << 8), header + [501.0]),
        "N not an integer": plan_frame(enc, 1000, 0 | (1 << 8), header + [1.5, 0.0, 0.0]),
        "padding not zero": plan_frame(enc, 1000, 0 | (1 << 8), header + [1.0, 0.0, 0.0, 7.0]),
        "time not whole ms": plan_frame(enc, 1001, 0 | (1 << 8), header + [1.0, 0.0, 0.0]),
    }
    for what, frame in cases.items():
        dec = Decoder()
        assert dec.feed(frame) == [], what
        assert dec.rejected == {("bad_value", 2): 1}, what
        assert dec.pending_plans == 0, what
    # parts that disagree about the count, or a copy that differs: two reports for one (sysid, time),
    # refused as a second sender on the sysid (tests/test_duplicate_sysid.py), never taken
    for second in (plan_frame(enc, 1000, 1 | (3 << 8), [0.5] * 58), plan_frame(enc, 1000, 1 | (2 << 8), [0.25] * 58)):
        dec = Decoder()
        dec.feed(plan_frame(enc, 1000, 1 | (2 << 8), [0.5] * 58))
        assert dec.feed(second) == [] and dec.rejected == {("duplicate_sysid", 2): 1}
    # part 0 whose N leaves non-zero padding in the last part already received
    dec = Decoder()
    dec.feed(plan_frame(enc, 1000, 1 | (2 << 8), [0.5] * 58))
    dec.feed(plan_frame(enc, 1000, 0 | (2 << 8), header + [27.0] + [0.0] * 53))  # 59 floats: part 1 carries 1
    assert dec.rejected == {("bad_value", 2): 1}
    assert dec.pending_plans == 1


@pytest.mark.parametrize(
    "x, u",
    [
        ([math.nan, 0.0, 0.0, 0.0], 0.0),
        ([20.0, math.inf, 0.0, 0.0], 0.0),
        ([20.0, 0.0, 1e9, 0.0], 0.0),
        ([20.0, 0.0, 0.0, -1e9], 0.0),
        ([0.0, 0.0, 0.0, 0.0], 0.0),
        ([-5.0, 0.0, 0.0, 0.0], 0.0),
        ([600.0, 0.0, 0.0, 0.0], 0.0),
        ([20.0, 4.5, 0.0, 0.0], 0.0),
        ([20.0, 0.0, 0.0, 0.0], math.nan),
        ([20.0, 0.0, 0.0, 0.0], -math.inf),
        ([20.0, 0.0, 0.0, 0.0], 2e3),
    ],
)
def test_impossible_values_are_rejected(x, u):
    up = np.zeros((60, 2))
    up[-1, 1] = u  # in the second part
    r = PeerReport.make(2, 500, np.array(x), up)
    dec = Decoder()
    got = dec.feed(Encoder(2).report(r))
    assert reports(got) == []
    assert dec.rejected[("bad_value", 2)] == 1
    assert len(got) == 2  # LOCAL_POSITION_NED and ATTITUDE are passed on for the boundary to judge


def test_a_decoder_that_takes_only_some_ids_passes_over_the_rest_unchecked():
    """A vehicle reads only the plan parts and HEARTBEATs of its peers: the same reports and beats as a full
    decoder, the state frames passed over (a forged one too: it changes nothing), a forged plan part refused."""
    from sitl_formation.messages.codec import PEER_IDS

    rng = np.random.default_rng(9)
    clock = FakeClock()
    enc = Encoder(2, key=KEY, link_id=2, wall_clock=clock)
    data = b"".join(enc.report(make_report(rng, time_ms=100 * k)) + enc.heartbeat(1) for k in range(1, 4))
    full, some = Decoder(KEY, own_sysid=1, wall_clock=clock), Decoder(KEY, own_sysid=1, wall_clock=clock, only=PEER_IDS)
    got_full, got_some = full.feed(data), some.feed(data)
    assert [same_bits(a, b) for a, b in zip(reports(got_full), reports(got_some), strict=True)] == [True] * 3
    assert [i for i in got_some if isinstance(i, HeartbeatDecoded)] == [
        i for i in got_full if isinstance(i, HeartbeatDecoded)
    ]
    assert len(got_full) == 3 * 4 and len(got_some) == 3 * 2  # the full one also returns LPN and ATTITUDE frames
    assert some.passed_over == 3 * 2 and full.passed_over == 0 and not some.rejected and not full.rejected
    forger = Encoder(2, key=bytes(32), link_id=2, wall_clock=clock)  # the wrong key
    lpn, att, *plan = frames_of(forger.report(make_report(rng, time_ms=500)))
    assert some.feed(lpn + att) == [] and some.passed_over == 3 * 2 + 2 and not some.rejected
    assert some.feed(b"".join(plan)) == [] and some.rejected == {("bad_signature", 2): len(plan)}
    assert sum(full.rejected.values()) == 0 and full.feed(lpn) == [] and full.rejected == {("bad_signature", 2): 1}


def test_unsigned_frames_a_decoder_passes_over_are_counted_as_refused():
    """A vehicle does not read its peers' LOCAL_POSITION_NED and ATTITUDE, but an unsigned one is refused
    (counted, with its sender) rather than passed over: a keyless process's frames show in the counts."""
    from sitl_formation.messages.codec import PEER_IDS

    rng = np.random.default_rng(10)
    clock = FakeClock()
    some = Decoder(KEY, own_sysid=1, wall_clock=clock, only=PEER_IDS)
    lpn, att, *plan = frames_of(Encoder(2).report(make_report(rng, time_ms=500)))  # no key: unsigned
    assert some.feed(lpn + att) == [] and some.passed_over == 0
    assert some.rejected == {("unsigned", 2): 2}
    assert some.feed(b"".join(plan)) == [] and some.rejected == {("unsigned", 2): 2 + len(plan)}
    keyless = Decoder(None, own_sysid=1, only=PEER_IDS)  # a decoder without a key checks nothing
    assert keyless.feed(lpn + att) == [] and keyless.passed_over == 2 and not keyless.rejected


def test_own_sysid_is_refused():
    dec = Decoder(own_sysid=2)
    rng = np.random.default_rng(5)
    assert dec.feed(Encoder(2).report(make_report(rng)) + Encoder(2).heartbeat(0)) == []
    assert dec.rejected == {("own_sysid", 2): 5}


# --------------------------------------------------------------------------- garbage


def test_frames_behind_garbage_are_not_lost():
    rng = np.random.default_rng(6)
    enc = Encoder(2)
    r = make_report(rng)
    good = enc.report(r) + enc.heartbeat(1)
    # stray headers claiming long frames, a truncated frame, a frame with a bad CRC, a MAVLink 1 start byte
    hb = enc.heartbeat(1)
    for junk in [
        b"\xfd\xff\x00",
        b"\xfd\x30\x00\x00\x00\x05",
        hb[:15],
        hb[:-1] + b"\x00",
        b"\xfe\x09",
        b"\x00" * 7,
        b"\xfd\x01\x02" + bytes(20),
    ]:
        dec = Decoder()
        got = dec.feed(junk + good)
        assert len(got) == 4, junk  # LOCAL_POSITION_NED, ATTITUDE, the report, HEARTBEAT
        assert same_bits(reports(got)[0], r)
        assert sum(dec.rejected.values()) >= 1
        assert set(k[0] for k in dec.rejected) == {"malformed"}


def test_stream_mode_reassembles_frames_cut_anywhere():
    rng = np.random.default_rng(7)
    enc = Encoder(2, key=KEY, wall_clock=FakeClock())
    r = make_report(rng)
    data = b"\x01\xfd\x05" + enc.report(r) + enc.heartbeat(1)
    dec = Decoder(key=KEY, stream=True, wall_clock=FakeClock())
    got = []
    cuts = np.sort(rng.choice(len(data), size=40, replace=False))
    for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True):
        got += dec.feed(data[a:b])
    assert len(got) == 4 and same_bits(reports(got)[0], r)
    # byte by byte too
    dec = Decoder(stream=True)
    got = [it for k in range(len(data)) for it in dec.feed(data[k : k + 1])]
    assert len(got) == 4 and same_bits(reports(got)[0], r)


def _mutations(rng, frames, count):
    """``count`` hostile byte strings: random, truncated, bit-flipped, re-CRCed, huge lengths, concatenations."""
    for k in range(count):
        kind = k % 7
        f = bytearray(frames[rng.integers(len(frames))])
        if kind == 0:
            yield rng.bytes(int(rng.integers(1, 600)))
        elif kind == 1:
            yield bytes(f[: rng.integers(1, len(f))])
        elif kind == 2:
            for bit in rng.choice(8 * len(f), size=int(rng.integers(1, 4)), replace=False):
                f[bit // 8] ^= 1 << int(bit % 8)
            yield bytes(f)
        elif kind == 3:  # payload byte changed, CRC recomputed (signature now wrong)
            plen = f[1]
            i = 10 + int(rng.integers(plen))
            f[i] ^= int(rng.integers(1, 256))
            yield with_crc(f[: 12 + plen]) + bytes(f[12 + plen :])
        elif kind == 4:  # huge / wrong lengths
            f[1] = int(rng.choice([v for v in (255, 254, 0, f[1] + 1, f[1] - 1) if v != f[1] and 0 <= v <= 255]))
            yield bytes(f) + rng.bytes(int(rng.integers(0, 300)))
        elif kind == 5:  # random bytes sprinkled with magic bytes and plausible headers
            b = bytearray(rng.bytes(int(rng.integers(1, 400))))
            for i in rng.integers(0, len(b), size=int(rng.integers(1, 8))):
                b[i] = 0xFD
            yield bytes(b)
        else:  # a valid frame with its signature block or header fields scrambled
            i = int(rng.integers(len(f)))
            f[i] ^= int(rng.integers(1, 256))
            yield bytes(f)


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_twenty_thousand_hostile_inputs_raise_nothing_and_are_counted(key):
    rng = np.random.default_rng(8)
    clock = FakeClock()
    enc = Encoder(2, key=KEY, wall_clock=clock)
    frames = []
    for k in range(10):
        frames += frames_of(enc.report(make_report(rng, n=int(rng.integers(1, 150)), time_ms=100 * k)))
        frames += frames_of(enc.heartbeat(k) + enc.statustext(f"text {k}"))
    dec = Decoder(key=key, own_sysid=1, wall_clock=clock)
    total = 0
    decoded = 0
    for data in _mutations(rng, frames, 20_000):
        got = dec.feed(data)
        decoded += len(got)
        now = sum(dec.rejected.values())
        if key is not None:
            assert got == [] and now > total, data.hex()  # every hostile input refused and counted
        total = now  # unsigned, a mutated frame with a good CRC is a valid frame (often a pending plan part)
    reasons = {r for r, _ in dec.rejected}
    assert "malformed" in reasons
    assert reasons <= {"malformed", "bad_signature", "bad_value", "stale", "replay", "unsigned", "duplicate_sysid"}
    if key is not None:
        assert decoded == 0 and "bad_signature" in reasons
    # and the decoder still works
    good = make_report(rng, n=50, time_ms=10_000_000)
    assert same_bits(reports(dec.feed(enc.report(good)))[0], good)


def test_feed_swallows_its_own_bugs(monkeypatch):
    dec = Decoder()
    monkeypatch.setattr(dec, "_frame", lambda frame, out: 1 / 0)
    assert dec.feed(Encoder(2).heartbeat(0)) == []
    assert dec.rejected == {("malformed", 2): 1}


# --------------------------------------------------------------------------- georeference


def test_local_to_global_known_point():
    lat, lon = local_to_global(1000.0, 0.0, 36.3721, -94.2088)
    assert lat - 36.3721 == pytest.approx(0.0089932, abs=2e-7)
    assert lon == pytest.approx(-94.2088, abs=1e-12)
    lat, lon = local_to_global(0.0, 1000.0, 36.3721, -94.2088)
    assert lat == pytest.approx(36.3721, abs=1e-12)
    assert lon + 94.2088 == pytest.approx(0.0089932 / math.cos(math.radians(36.3721)), abs=2e-7)  # 0.011172 deg
    # the haversine distance on the same sphere agrees over a few km
    lat, lon = local_to_global(3000.0, 4000.0, 36.3721, -94.2088)
    p1, p2, dl = math.radians(36.3721), math.radians(lat), math.radians(lon + 94.2088)
    h = math.sin((p2 - p1) / 2) ** 2 + math.cos(p1) * math.cos(p2) * math.sin(dl / 2) ** 2
    assert 2 * EARTH_RADIUS_M * math.asin(math.sqrt(h)) == pytest.approx(5000.0, abs=2.0)


def test_local_global_round_trip():
    rng = np.random.default_rng(9)
    for _ in range(1000):
        home = (rng.uniform(-80, 80), rng.uniform(-180, 180))
        x, y = rng.uniform(-2e4, 2e4, size=2)
        lat, lon = local_to_global(x, y, *home)
        assert -180.0 <= lon < 180.0
        assert global_to_local(lat, lon, *home) == pytest.approx((x, y), abs=1e-6)
    lat, lon = local_to_global(0.0, 5000.0, 10.0, 179.99)  # across the antimeridian
    assert lon < 0 and global_to_local(lat, lon, 10.0, 179.99) == pytest.approx((0.0, 5000.0), abs=1e-6)
    with pytest.raises(ValueError, match="latitude"):
        local_to_global(0.0, 0.0, 90.0, 0.0)


# --------------------------------------------------------------------------- fast paths against pymavlink
#
# The Decoder reads the hot message types (DEBUG_FLOAT_ARRAY, HEARTBEAT; LOCAL_POSITION_NED and
# ATTITUDE lazily) without pymavlink, and Encoder.report packs its frames itself; both keep the
# all-pymavlink path behind a switch, and must agree with it on everything.

HOT = {
    "DEBUG_FLOAT_ARRAY": mavlink2.MAVLink_debug_float_array_message,
    "LOCAL_POSITION_NED": mavlink2.MAVLink_local_position_ned_message,
    "ATTITUDE": mavlink2.MAVLink_attitude_message,
    "HEARTBEAT": mavlink2.MAVLink_heartbeat_message,
}


def raw_frame(cls, payload, seq=0, sysid=2, compid=1, key=None, link_id=0, ts=None):
    """A CRC-valid MAVLink 2 frame of ``payload`` as it is (any length, trailing zeros or not), by pymavlink's x25crc."""
    msg_id = cls.id
    head = struct.pack(
        "<BBBBBBBHB",
        0xFD,
        len(payload),
        1 if key is not None else 0,
        0,
        seq,
        sysid,
        compid,
        msg_id & 0xFFFF,
        msg_id >> 16,
    )
    crc = mavlink2.x25crc(head[1:] + payload)
    crc.accumulate(bytes((cls.crc_extra,)))
    frame = head + payload + crc.crc.to_bytes(2, "little")
    if key is not None:
        frame += bytes((link_id,)) + (ts if ts is not None else signing_timestamp(WALL)).to_bytes(6, "little")
        frame += signature(key, frame)
    return frame


def random_payload(rng, cls, name=None):
    """Random payload bytes for ``cls``: any length from empty to 3 bytes past the message (capped at 255)."""
    size = cls.unpacker.size
    n = int(rng.integers(0, min(size + 3, 255) + 1))
    b = bytearray(rng.bytes(n))
    if name is not None and cls is mavlink2.MAVLink_debug_float_array_message and n >= 10:
        b[10:20] = name.ljust(10, b"\x00")[:10]
    if n and rng.random() < 0.3:  # runs of zeros, as truncation leaves and as real data has
        k = int(rng.integers(0, n))
        b[k:] = bytes(n - k)
    return bytes(b)


def bits(v):
    """A value with floats by their bits (so NaN == NaN, and 0.0 != -0.0)."""
    if isinstance(v, float):
        return ("f", struct.pack("<d", v))
    if isinstance(v, (list, tuple)):
        return tuple(bits(x) for x in v)
    return v


def msg_key(m):
    """Everything of a pymavlink message object, floats by bits."""
    h = m.get_header()
    return (
        m.get_type(),
        tuple((f, bits(getattr(m, f))) for f in m.get_fieldnames()),
        (h.msgId, h.incompat_flags, h.compat_flags, h.mlen, h.seq, h.srcSystem, h.srcComponent),
        m.get_crc(),
        m.get_signed(),
        m.get_link_id(),
        bytes(m.get_msgbuf()),
        bytes(m.get_payload()),
    )


def item_key(it):
    """A Decoded value, comparable with NaN-carrying pymavlink objects and numpy arrays."""
    if isinstance(it, ReportDecoded):
        r = it.report
        return (
            "report",
            r.sysid,
            r.time_ms,
            r.x.dtype.str,
            r.x.tobytes(),
            r.u_plan.dtype.str,
            r.u_plan.shape,
            r.u_plan.tobytes(),
            r.x.flags.writeable,
            r.u_plan.flags.writeable,
        )
    if isinstance(it, OtherDecoded):
        return ("other", it.sysid, it.compid, msg_key(it.msg))
    return ("value", type(it).__name__, bits(dataclasses.astuple(it)))


def test_crc_matches_pymavlinks_x25crc_on_random_data():
    rng = np.random.default_rng(20)
    check = 0x6F91  # the CRC's check value
    assert framing.crc16_mcrf4xx(b"123456789") == framing.crc16_mcrf4xx_py(b"123456789") == check
    for _ in range(500):
        data = rng.bytes(int(rng.integers(0, 600)))
        ref = mavlink2._x25crc_slow(data).crc  # pymavlink's bitwise pure-Python CRC
        assert framing.crc16_mcrf4xx(data) == framing.crc16_mcrf4xx_py(data) == mavlink2.x25crc(data).crc == ref
        # continued from a running CRC, as the CRC_EXTRA byte is
        k = int(rng.integers(0, len(data) + 1))
        first = mavlink2._x25crc_slow(data[:k])
        assert framing.crc16_mcrf4xx_py(data[k:], first.crc) == framing.crc16_mcrf4xx(data[k:], first.crc) == ref
        assert framing.crc16_mcrf4xx_py(bytearray(data)) == framing.crc16_mcrf4xx_py(memoryview(data)) == ref


def test_layouts_come_from_the_generated_classes():
    dfa, hb = codec._DFA, codec._HB
    assert dfa.struct is mavlink2.MAVLink_debug_float_array_message.unpacker and dfa.struct.format == "<QH10s58f"
    assert hb.struct is mavlink2.MAVLink_heartbeat_message.unpacker
    assert [dfa.index[f] for f in ("time_usec", "array_id", "name", "data")] == [
        slice(0, 1),
        slice(1, 2),
        slice(2, 3),
        slice(3, 61),
    ]
    assert (codec._HB_CUSTOM_MODE, codec._HB_TYPE) == (0, 1)
    assert codec._DFA_DATA_OFFSET == 20


@pytest.mark.parametrize("type_name", list(HOT))
def test_fast_reads_equal_pymavlinks_decode_on_random_frames(type_name):
    """Random payloads (any bytes: NaN, inf, subnormals; truncated, empty, or longer than the message)."""
    cls = HOT[type_name]
    rng = np.random.default_rng(sum(type_name.encode()))
    mav = mavlink2.MAVLink(None)
    for k in range(2000):
        name = [None, b"plan", b"truth", b"pla", b"plan\x00x", b"pl\xffan"][k % 6]
        frame = raw_frame(
            cls,
            random_payload(rng, cls, name),
            seq=k % 256,
            sysid=int(rng.integers(1, 256)),
            compid=int(rng.integers(0, 256)),
        )
        assert framing.crc_ok(frame) and framing.crc_ok_pymavlink(frame)
        ref = mav.decode(bytearray(frame))
        if cls is mavlink2.MAVLink_debug_float_array_message:
            f = codec._DFA.unpack(frame)
            payload = codec._DFA.payload(frame)
            assert len(payload) == 252
            assert (f[codec._DFA_TIME], f[codec._DFA_ARRAY_ID], framing.c_string(f[codec._DFA_NAME])) == (
                ref.time_usec,
                ref.array_id,
                ref.name,
            )
            assert bits(list(f[codec._DFA_DATA])) == bits(ref.data)
            assert bits(struct.unpack("<58f", payload[codec._DFA_DATA_OFFSET :])) == bits(
                tuple(ref.data)
            )  # the raw floats
        elif cls is mavlink2.MAVLink_heartbeat_message:
            f = codec._HB.unpack(frame)
            for field, s in codec._HB.index.items():
                assert f[s.start] == getattr(ref, field), field
        # and what the Decoder makes of the frame, either way
        got, want = Decoder().feed(frame), Decoder(pymavlink_decode=True).feed(frame)
        assert [item_key(it) for it in got] == [item_key(it) for it in want]
        if type_name in ("LOCAL_POSITION_NED", "ATTITUDE"):
            assert msg_key(got[0].msg) == msg_key(ref)


def test_truncated_plan_parts_read_as_zero_padded():
    enc = Encoder(2)
    frame = plan_frame(enc, 5000, 0 | (1 << 8), [20.0, 0.1, 3.0, -4.0, 2.0, 0.5, -0.25])  # N = 2, then zeros
    assert frame[1] == 20 + 7 * 4  # trailing zero floats are not sent
    floats = codec._DFA.unpack(frame)[codec._DFA_DATA]
    assert floats[:7] == (20.0, float(np.float32(0.1)), 3.0, -4.0, 2.0, 0.5, -0.25) and not any(floats[7:])
    for dec in (Decoder(), Decoder(pymavlink_decode=True)):
        (item,) = dec.feed(frame)
        assert item.report.u_plan.tolist() == [[0.5, -0.25], [0.0, 0.0]]
    # a payload cut to nothing at all, and one longer than the message
    for payload in (b"", bytes(252) + b"\x07\x08\x09", b"\x01"):
        frame = raw_frame(mavlink2.MAVLink_debug_float_array_message, payload)
        ref = mavlink2.MAVLink(None).decode(bytearray(frame))
        f = codec._DFA.unpack(frame)
        assert (f[0], f[1], list(f[3:])) == (ref.time_usec, ref.array_id, ref.data)


def test_a_plan_name_with_bytes_after_its_nul_reads_as_plan_either_way():
    # Encoder.report pads "plan" with NULs, which the Decoder reads directly; a name that C reads as "plan"
    # all the same (bytes after the NUL, as the generated constructors cut them) takes the general path
    r = make_report(np.random.default_rng(4), n=50)
    clean = frames_of(Encoder(2).report(r))[2:]  # the plan parts
    odd = []
    for f in clean:
        payload = bytearray(f[10 : 10 + f[1]])
        payload[10:20] = b"plan\x00junk\x01"
        odd.append(raw_frame(mavlink2.MAVLink_debug_float_array_message, bytes(payload)))
    for dec in (Decoder(), Decoder(pymavlink_decode=True)):
        (item,) = [it for f in odd for it in dec.feed(f)]
        assert item_key(item) == item_key(ReportDecoded(r)) and not dec.rejected


def mixed_inputs(rng, key, clock):
    """Datagrams of every kind: valid reports (also with impossible values, out of order, lost, twice),
    plan parts with random floats and ids, truth frames, heartbeats, status texts, other messages,
    random hot frames (signed with ``key``), then hostile mutations of all of them."""
    enc = Encoder(2, key=KEY, wall_clock=clock)
    other = Encoder(3, key=KEY, wall_clock=clock)
    inputs = []
    for k in range(120):
        t = 100 * (k // 3)  # some reports share a time: duplicates, stale parts
        n = int(rng.choice([1, 26, 27, 50, 60, 120, 500]))
        r = make_report(rng, n=n, time_ms=t)
        if k % 5 == 0:  # impossible values somewhere
            x, u = r.x.copy(), r.u_plan.copy()
            bad = rng.choice([np.nan, np.inf, -np.inf, 2e3, -1.0001e3, 1e3, -1e3, -0.0])
            if rng.integers(0, 3) == 0:
                x[rng.integers(0, 4)] = bad
            else:
                u[rng.integers(0, n), rng.integers(0, 2)] = bad
            r = PeerReport.make(2, t, x, u)
        parts = frames_of(enc.report(r))
        if k % 4 == 1:  # out of order, some lost, some twice
            parts = [parts[i] for i in rng.permutation(len(parts))][: max(1, len(parts) - 1)] + parts[:1]
        inputs += parts
        fl = list(rng.normal(scale=float(rng.choice([1.0, 300.0, 2e3])), size=58).astype(np.float32).tolist())
        fl[4] = float(rng.choice([1, 26, 27, 2.5, 0]))
        inputs.append(
            plan_frame(
                enc, 1000 * int(rng.integers(0, 50)), int(rng.integers(0, 4)) | (int(rng.integers(0, 4)) << 8), fl
            )
        )
        inputs.append(enc.truth(t, list(rng.normal(size=int(rng.integers(1, 30))))))
        inputs.append(enc.heartbeat(int(rng.integers(0, 2**32))) + other.statustext(f"text {k}"))
        inputs.append(other.encode(mavlink2.MAVLink_system_time_message(k, k)))
        inputs.append(enc.encode(mavlink2.MAVLink_debug_float_array_message(k, b"other", k, list(rng.normal(size=58)))))
        cls = list(HOT.values())[k % 4]
        inputs.append(
            raw_frame(
                cls, random_payload(rng, cls, b"plan"), seq=k % 256, sysid=9, key=key, ts=signing_timestamp(WALL) + k
            )
        )
    return inputs + list(_mutations(rng, [f for data in inputs for f in frames_of_lenient(data) if f[1]], 6000))


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_fast_decoder_equals_the_pymavlink_path_item_for_item(key):
    """The same bytes into both decoders: the same items, rejections, pending plans and on_frame calls."""
    rng = np.random.default_rng(21)
    clock = FakeClock()
    inputs = mixed_inputs(rng, key, clock)
    seen = ([], [])
    fast = Decoder(key=key, own_sysid=1, wall_clock=clock, on_frame=seen[0].append)
    ref = Decoder(key=key, own_sysid=1, wall_clock=clock, on_frame=seen[1].append, pymavlink_decode=True)
    kinds = Counter()
    for data in inputs:
        got, want = fast.feed(data), ref.feed(data)
        assert [item_key(it) for it in got] == [item_key(it) for it in want], data.hex()
        assert fast.rejected == ref.rejected and fast.pending_plans == ref.pending_plans
        kinds.update(type(it).__name__ for it in got)
    assert seen[0] == seen[1]
    assert {"ReportDecoded", "HeartbeatDecoded", "StatusDecoded", "TruthDecoded", "OtherDecoded"} <= set(kinds)
    assert {"bad_value", "stale", "malformed"} <= {reason for reason, _ in fast.rejected}
    assert kinds["ReportDecoded"] >= 25


def frames_of_lenient(data):
    """The whole frames at the start of well-formed ``data`` (stops at anything else)."""
    out, i = [], 0
    while i + 12 <= len(data) and data[i] == 0xFD:
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        out.append(data[i : i + n])
        i += n
    return out


def test_plan_input_limits_exactly_at_u_max():
    """|u| = U_MAX passes, the next float32 above fails, and many large inputs (norm > U_MAX) still pass."""
    above = float(np.nextafter(np.float32(1e3), np.float32(2e3)))
    cases = [(1e3, True), (-1e3, True), (above, False), (-above, False), (999.9, True)]
    for value, ok in cases:
        for where in (0, 1):  # in part 0 (after the header) and in part 1
            u = np.full((60, 2), 999.0)
            u[5 if where == 0 else 40, 1] = value
            r = PeerReport.make(2, 500, np.array([20.0, 0.1, 0.0, 0.0]), u)
            for dec in (Decoder(), Decoder(pymavlink_decode=True)):
                got = reports(dec.feed(Encoder(2).report(r)))
                assert (len(got) == 1 and same_bits(got[0], r)) == ok, (value, where)
                assert dec.rejected == ({} if ok else {("bad_value", 2): 1})


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_truth_frames_are_byte_identical_to_pymavlinks(key):
    rng = np.random.default_rng(23)
    fast = Encoder(3, 200, key=key, link_id=3, wall_clock=FakeClock(step=3e-6))
    ref = Encoder(3, 200, key=key, link_id=3, wall_clock=FakeClock(step=3e-6), pymavlink_pack=True)
    for k in range(300):
        n = int(rng.integers(1, 30))
        values = list(rng.normal(scale=10.0 ** rng.integers(-3, 9), size=n))
        if k % 5 == 0:
            values[int(rng.integers(0, n))] = float(
                rng.choice([0.0, -0.0, 1e-40, 3.5e38, -1e39, 123456789.123, math.inf, -math.inf, math.nan])
            )
        t = int(rng.integers(0, 2**40))
        assert fast.truth(t, values) == ref.truth(t, values), k


@pytest.mark.parametrize("key", [None, KEY], ids=["unsigned", "signed"])
def test_report_frames_are_byte_identical_to_pymavlinks(key):
    """Same sequence numbers (wrapping past 255), signing timestamps, link id and ids; odd values included."""
    rng = np.random.default_rng(22)
    link_id, compid = int(rng.integers(0, 256)), int(rng.integers(0, 256))
    fast = Encoder(7, compid, key=key, link_id=link_id, wall_clock=FakeClock(step=3e-6))
    ref = Encoder(7, compid, key=key, link_id=link_id, wall_clock=FakeClock(step=3e-6), pymavlink_pack=True)
    specials = [np.nan, np.inf, -np.inf, -0.0, 0.0, 1e-45, 3.4e38, -3.4e38, float(np.float32(np.pi))]
    frames = 0
    for k in range(200):
        n = int(rng.choice([1, 2, 26, 27, 50, 56, 120, 500]))
        x = np.array([rng.uniform(0, 40), rng.uniform(-7, 7), rng.uniform(-1e4, 1e4), rng.uniform(-1e4, 1e4)])
        u = rng.normal(scale=3.0, size=(n, 2))
        if k % 3 == 0:
            u[rng.integers(0, n, size=3), rng.integers(0, 2, size=3)] = rng.choice(specials, size=3)
            x[rng.integers(0, 4)] = rng.choice(specials)
        if k % 7 == 0:
            u[:] = 0.0  # long zero tails: maximal truncation
        r = PeerReport.make(2, int(rng.integers(0, 2**32)), x, u)
        if k == 5:  # all-zero LOCAL_POSITION_NED and ATTITUDE payloads: one zero byte is sent
            r = PeerReport.make(2, 0, np.zeros(4), np.zeros((1, 2)))
        a, b = fast.report(r), ref.report(r)
        assert a == b, k
        frames += len(frames_of(a))
        if k % 10 == 0:  # the generic path in between shares the sequence and timestamps
            assert fast.heartbeat(k) == ref.heartbeat(k)
            assert fast.statustext(f"t{k}") == ref.statustext(f"t{k}")
    assert frames > 600  # the sequence number wrapped
    assert fast._mav.seq == ref._mav.seq and fast._mav.signing.timestamp == ref._mav.signing.timestamp
    # and pymavlink's own parser takes them
    msgs = pymavlink_parse(fast.report(make_report(rng, n=50)), key=key)
    assert [m.get_type() for m in msgs] == ["LOCAL_POSITION_NED", "ATTITUDE", "DEBUG_FLOAT_ARRAY", "DEBUG_FLOAT_ARRAY"]


def test_lazy_other_decoded_is_the_eager_one():
    enc = Encoder(2, key=KEY, wall_clock=FakeClock())
    r = make_report(np.random.default_rng(23))
    data = enc.report(r)
    lazy = Decoder(key=KEY, wall_clock=FakeClock()).feed(data)[:2]
    eager = Decoder(key=KEY, wall_clock=FakeClock(), pymavlink_decode=True).feed(data)[:2]
    assert "msg" not in lazy[0].__dict__  # not decoded yet
    for a, b in zip(lazy, eager, strict=True):
        assert type(a) is OtherDecoded and a == b and repr(a).split(" object at")[0] == repr(b).split(" object at")[0]
        assert msg_key(a.msg) == msg_key(b.msg) and a.msg is a.msg  # decoded once
        assert dataclasses.astuple(a)[:2] == (2, 1) and dataclasses.replace(a, sysid=5).msg is a.msg
        with pytest.raises(dataclasses.FrozenInstanceError):
            a.sysid = 3
        with pytest.raises(AttributeError):
            a.nothing  # noqa: B018
    back = pickle.loads(pickle.dumps(Decoder().feed(Encoder(2).report(r))[0]))  # pickled before its msg was read
    assert back.msg.get_type() == "LOCAL_POSITION_NED" and back.msg.time_boot_ms == r.time_ms
    with pytest.raises(AttributeError):
        OtherDecoded(1, 1, None).__getattr__("msg")
    assert OtherDecoded(1, 2, "m").msg == "m"


def test_truth_frames_decode_the_same_either_way():
    enc = Encoder(2)
    values = [1.0 / 3.0, -2e5 + 1e-7, 0.0, 123456.789, -1e-30]
    data = enc.truth(4_000, values)
    for dec in (Decoder(), Decoder(pymavlink_decode=True)):
        (t,) = dec.feed(data)
        assert (
            isinstance(t, TruthDecoded)
            and t.time_ms == 4_000
            and t.values == pytest.approx(values, rel=1e-13, abs=1e-40)
        )


# --------------------------------------------------------------------------- garbage


def _garbage_kinds(rng: np.random.Generator) -> dict[str, bytes]:
    hb = Encoder(7).heartbeat(1)
    return {
        "0xFD x 60000": b"\xfd" * 60_000,
        "0xFD x 1": b"\xfd",
        "0xFD x 2": b"\xfd\xfd",
        "0xFD runs and flags": b"\xfd\xfd\x02" * 500 + b"\xfd" * 700 + b"\xfd\x05\x03" * 100,
        "random": rng.bytes(20_000),
        "random and 0xFD": bytes(rng.choice([0xFD, 0x00, 0x01, 0x42], size=20_000).astype(np.uint8)),
        "a frame cut short": hb[:-3],
        "a frame with a bad CRC": hb[:-1] + bytes([hb[-1] ^ 1]),
        "0xFD then a cut frame": b"\xfd" * 1000 + hb[:5],
    }


@pytest.mark.parametrize("kind", list(_garbage_kinds(np.random.default_rng(0))))
def test_garbage_in_a_datagram_is_counted_once_and_blames_nobody(kind):
    rng = np.random.default_rng(11)
    junk = _garbage_kinds(rng)[kind]
    enc = Encoder(2)
    r = make_report(rng)
    good = enc.report(r) + enc.heartbeat(1)
    dec = Decoder()
    assert dec.feed(junk) == [] and dec.rejected == {("malformed", None): 1}
    for data in (junk + good, good + junk, junk + good + junk):  # frames on either side of it are all taken
        dec = Decoder()
        got = dec.feed(data)
        assert len(got) == 4 and same_bits(reports(got)[0], r), kind
        assert dec.rejected == {("malformed", None): 1}, kind


def test_frames_between_floods_of_magic_bytes_are_all_taken():
    rng = np.random.default_rng(12)
    enc = Encoder(2)
    rs = [make_report(rng, time_ms=100 * k) for k in range(20)]
    data = b"".join(b"\xfd" * int(rng.integers(0, 3000)) + enc.report(r) for r in rs) + b"\xfd" * 5
    for stream in (False, True):
        dec = Decoder(stream=stream)
        if stream:  # cut anywhere, a magic byte at every cut included
            cuts = np.sort(rng.choice(len(data), size=200, replace=False))
            got = [it for a, b in zip([0, *cuts], [*cuts, len(data)], strict=True) for it in dec.feed(data[a:b])]
        else:
            got = dec.feed(data)
        assert [x.time_ms for x in reports(got)] == [r.time_ms for r in rs]
        assert set(dec.rejected) == {("malformed", None)}
