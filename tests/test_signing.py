"""MAVLink 2 signing: our verifier, its use in the Decoder, timestamps and keys."""

import itertools
import os

import numpy as np
import pytest
from helpers import WALL, FakeClock
from pymavlink.dialects.v20 import common as mavlink2

from sitl_formation.messages.codec import Decoder, Encoder, ReportDecoded
from sitl_formation.messages.signing import (
    EPOCH_2015_UNIX_S,
    Verifier,
    key_from_env,
    load_key,
    signature,
    signing_timestamp,
)
from sitl_formation.messages.types import PeerReport

KEY = bytes(range(32))
OTHER_KEY = bytes(range(1, 33))


def frames_of(data):
    out, i = [], 0
    while i < len(data):
        n = 12 + data[i + 1] + (13 if data[i + 2] & 1 else 0)
        out.append(data[i : i + n])
        i += n
    return out


def timestamp_of(frame):
    return int.from_bytes(frame[-12:-6], "little")


def report(time_ms=100, n=50, seed=0):
    rng = np.random.default_rng(seed)
    return PeerReport.make(2, time_ms, np.array([20.0, 0.3, 10.0, -4.0]), rng.normal(size=(n, 2)))


def forge(frame, ts, key=OTHER_KEY):
    """``frame`` re-stamped with ``ts`` and signed with the wrong key (ids and link_id kept)."""
    body = bytearray(frame[:-12]) + ts.to_bytes(6, "little")
    return bytes(body + signature(key, body))


# --------------------------------------------------------------------------- timestamps


def test_signing_timestamp_counts_10us_since_2015():
    assert signing_timestamp(EPOCH_2015_UNIX_S) == 0
    assert signing_timestamp(EPOCH_2015_UNIX_S + 1.5) == 150_000
    assert signing_timestamp(1_750_000_000.0) == (1_750_000_000 - 1_420_070_400) * 100_000
    with pytest.raises(ValueError):
        signing_timestamp(EPOCH_2015_UNIX_S - 1)


def test_encoder_timestamps_are_wall_clock_and_strictly_increasing():
    clock = FakeClock()
    enc = Encoder(2, key=KEY, link_id=4, wall_clock=clock)
    frames = frames_of(enc.report(report()) + enc.heartbeat(0))
    stamps = [timestamp_of(f) for f in frames]
    assert stamps[0] == signing_timestamp(WALL)
    assert all(b > a for a, b in itertools.pairwise(stamps))
    assert all(f[-13] == 4 for f in frames)  # link_id
    clock.t -= 10.0  # the wall clock steps back: timestamps still grow
    later = timestamp_of(enc.heartbeat(0))
    assert later > stamps[-1]
    clock.t += 20.0
    assert timestamp_of(enc.heartbeat(0)) == signing_timestamp(WALL + 10.0)


# --------------------------------------------------------------------------- verifier


def test_our_signatures_are_the_spec_and_pymavlinks():
    clock = FakeClock()
    data = Encoder(2, key=KEY, wall_clock=clock).report(report())
    # pymavlink's own verifier accepts every frame
    mav = mavlink2.MAVLink(None)
    mav.signing.secret_key = KEY
    msgs = mav.parse_buffer(data)
    assert len(msgs) == 4 and all(m.get_signed() for m in msgs)
    # and ours agrees with pymavlink on frames it signed
    v = Verifier(KEY, wall_clock=clock)
    assert [v.check(f) for f in frames_of(data)] == [None] * 4


def test_verifier_rejections():
    clock = FakeClock()
    enc = Encoder(2, key=KEY, wall_clock=clock)
    frames = frames_of(enc.report(report()))
    v = Verifier(KEY, wall_clock=clock)
    assert v.check(Encoder(2, wall_clock=clock).heartbeat(0)) == "unsigned"
    assert v.check(Encoder(2, key=OTHER_KEY, wall_clock=clock).heartbeat(0)) == "bad_signature"
    assert v.check(frames[0]) is None
    assert v.check(frames[0]) == "replay"
    tampered = bytearray(frames[1])
    tampered[12] ^= 0x01
    assert v.check(bytes(tampered)) == "bad_signature"
    assert v.check(frames[1]) is None  # the tampered copy changed nothing
    assert v.check(frames[2][:-1]) == "malformed"
    assert v.check(b"") == "malformed"
    # an older timestamp in the same stream is a replay even with a good signature
    assert v.check(frames[3]) is None
    assert v.check(frames[2]) == "replay"


def test_a_stream_starting_more_than_max_age_ago_is_stale():
    clock = FakeClock()
    old = Encoder(5, key=KEY, wall_clock=FakeClock(WALL - 61.0)).heartbeat(0)
    recent = Encoder(6, key=KEY, wall_clock=FakeClock(WALL - 59.0)).heartbeat(0)
    v = Verifier(KEY, wall_clock=clock)
    assert v.check(old) == "stale"
    assert v.check(recent) is None
    assert v.check(old) == "stale"  # still nothing recorded for that stream
    assert Verifier(KEY, max_age_s=120.0, wall_clock=clock).check(old) is None


def test_a_forged_frame_near_2_48_does_not_lock_the_victim_out():
    clock = FakeClock()
    enc = Encoder(2, key=KEY, link_id=0, wall_clock=clock)
    first = enc.heartbeat(0)
    forged = forge(first, (1 << 48) - 2)
    v = Verifier(KEY, wall_clock=clock)
    assert v.check(first) is None
    assert v.check(forged) == "bad_signature"
    clock.t += 1.0
    assert [v.check(f) for f in frames_of(enc.report(report()))] == [None] * 4
    # and a forged first frame of a new stream records nothing either
    v = Verifier(KEY, wall_clock=clock)
    assert v.check(forge(first, (1 << 48) - 2)) == "bad_signature"
    assert v.check(enc.heartbeat(0)) is None


def test_verifier_key_is_never_shown():
    v = Verifier(KEY)
    assert KEY.hex() not in repr(v) and repr(KEY) not in repr(v)
    enc, dec = Encoder(2, key=KEY), Decoder(key=KEY)
    for obj in (enc, dec):
        assert KEY.hex() not in repr(obj) and repr(KEY)[2:-1] not in repr(obj)
    with pytest.raises(ValueError, match="32 bytes"):
        Verifier(KEY[:16])


# --------------------------------------------------------------------------- the decoder with a key


def test_decoder_counts_each_signing_rejection_and_keeps_the_victim_working():
    clock = FakeClock()
    enc = Encoder(2, key=KEY, link_id=1, wall_clock=clock)
    dec = Decoder(key=KEY, own_sysid=1, wall_clock=clock)
    genuine = enc.report(report(time_ms=100))
    got = dec.feed(genuine)
    assert len([g for g in got if isinstance(g, ReportDecoded)]) == 1

    assert dec.feed(Encoder(2, wall_clock=clock).report(report(time_ms=200))) == []  # unsigned
    assert dec.feed(Encoder(2, key=OTHER_KEY, wall_clock=clock).report(report(time_ms=200))) == []  # wrong key
    assert dec.feed(genuine) == []  # replayed
    tampered = bytearray(frames_of(enc.heartbeat(3))[0])
    tampered[10] ^= 0x40  # payload byte, CRC recomputed so only the signature can tell
    end = 10 + tampered[1]
    crc = mavlink2.x25crc(bytes(tampered[1:end]))
    crc.accumulate(bytes((mavlink2.MAVLink_heartbeat_message.crc_extra,)))
    tampered[end : end + 2] = crc.crc.to_bytes(2, "little")
    assert dec.feed(bytes(tampered)) == []
    stale = Encoder(7, key=KEY, wall_clock=FakeClock(WALL - 61.0)).heartbeat(0)
    assert dec.feed(stale) == []
    forged = forge(frames_of(genuine)[0], (1 << 48) - 1)
    assert dec.feed(forged) == []
    assert dec.feed(Encoder(1, key=KEY, wall_clock=clock).heartbeat(0)) == []  # our own sysid
    assert dec.rejected == {
        ("unsigned", 2): 4,
        ("bad_signature", 2): 4 + 1 + 1,
        ("replay", 2): 4,
        ("stale", 7): 1,
        ("own_sysid", 1): 1,
    }
    clock.t += 0.1
    r = report(time_ms=300, seed=1)
    got = dec.feed(enc.report(r))
    assert [g.report.time_ms for g in got if isinstance(g, ReportDecoded)] == [300]


def test_a_refused_frame_records_no_timestamp():
    """Signature checks pass but the content fails: the frame's timestamp is not taken."""
    clock = FakeClock()
    enc = Encoder(2, key=KEY, wall_clock=clock)
    bad = enc.report(PeerReport.make(2, 100, np.array([np.nan, 0.0, 0.0, 0.0]), np.zeros((3, 2))))
    plan = frames_of(bad)[2]
    dec = Decoder(key=KEY, wall_clock=clock)
    dec.feed(plan)
    dec.feed(plan)
    assert dec.rejected == {("bad_value", 2): 2}  # refused twice for its content, never a "replay"


def test_decoder_without_key_accepts_signed_and_unsigned():
    clock = FakeClock()
    dec = Decoder()
    got = dec.feed(Encoder(2, key=KEY, wall_clock=clock).heartbeat(1) + Encoder(3, wall_clock=clock).heartbeat(2))
    assert [g.mode_code for g in got] == [1, 2] and not dec.rejected


# --------------------------------------------------------------------------- keys


def test_load_key_accepts_hex_or_raw(tmp_path):
    hex_file = tmp_path / "key.hex"
    hex_file.write_text(KEY.hex() + "\n")
    assert load_key(hex_file) == KEY
    upper = tmp_path / "upper.hex"
    upper.write_text("  " + KEY.hex().upper() + "\r\n")
    assert load_key(upper) == KEY
    raw = tmp_path / "key.bin"
    raw.write_bytes(KEY)
    assert load_key(raw) == KEY
    spaced = bytes([0x20] * 31 + [0x0A])  # 32 raw bytes that happen to be whitespace
    raw.write_bytes(spaced)
    assert load_key(raw) == spaced


@pytest.mark.parametrize(
    "content, problem",
    [
        (b"", "got 0 bytes"),
        (KEY.hex()[:40].encode(), "got 40 bytes"),
        (("zz" + KEY.hex()[2:]).encode(), "not all hexadecimal"),
        (KEY + b"\x00", "got 33 bytes"),
    ],
)
def test_load_key_errors_name_the_problem_not_the_key(tmp_path, content, problem):
    path = tmp_path / "bad.key"
    path.write_bytes(content)
    with pytest.raises(ValueError, match=problem) as err:
        load_key(path)
    assert str(path) in str(err.value)
    assert KEY.hex()[2:40] not in str(err.value) and "zz" not in str(err.value)
    with pytest.raises(ValueError, match="cannot read"):
        load_key(tmp_path / "missing.key")


def test_key_from_env(monkeypatch):
    monkeypatch.setenv("SITL_FORMATION_KEY", KEY.hex())
    assert key_from_env() == KEY
    monkeypatch.setenv("MY_KEY", "abc")
    with pytest.raises(ValueError, match="MY_KEY") as err:
        key_from_env("MY_KEY")
    assert "abc" not in str(err.value)
    monkeypatch.delenv("SITL_FORMATION_KEY")
    with pytest.raises(ValueError, match="SITL_FORMATION_KEY is not set"):
        key_from_env()
    assert "SITL_FORMATION_KEY" not in os.environ
