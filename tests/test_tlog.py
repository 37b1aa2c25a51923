"""The tlog writer: records as mavlogdump reads them, with the OS as soon as a write returns; what the ground
logs in it (a position of every report) and on which stamps (sim time in lockstep, else the wall clock's)."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sitl_formation.messages.codec import HEARTBEAT_MODES, Encoder
from sitl_formation.messages.signing import PURPOSE_MAVLINK, run_key
from sitl_formation.messages.tlog import TlogWriter, read_tlog, sim_epoch_us, sim_stamp_us, split_by_sysid, split_frames


def _frames(n: int) -> list[bytes]:
    enc = Encoder(2, 1)
    return [enc.heartbeat(i % 4) for i in range(n)]


def test_write_many_is_one_record_a_frame_with_one_stamp(tmp_path: Path) -> None:
    path = tmp_path / "x.tlog"
    frames = _frames(5)
    with TlogWriter(path, wall_us=lambda: 1_700_000_000_000_000) as w:
        w.write(frames[0], stamp_us=11)
        w.write_many(frames[1:4], stamp_us=22)
        w.write_many([])
        w.write_many(frames[4:])
        assert w.records == 5
        # unbuffered: another reader sees every record before close (a crash loses nothing written)
        assert [f for _, f in read_tlog(path)] == frames
    assert [s for s, _ in read_tlog(path)] == [11, 22, 22, 22, 1_700_000_000_000_000]


def test_pymavlink_reads_what_write_many_wrote(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    for name in ("MAVLINK20", "MAVLINK_DIALECT"):  # mavutil sets them: restored after the test
        monkeypatch.setenv(name, os.environ.get(name, ""))
        if name not in os.environ or not os.environ[name]:
            monkeypatch.delenv(name)
    from pymavlink import mavutil

    path = tmp_path / "x.tlog"
    frames = _frames(6)
    with TlogWriter(path) as w:
        w.write_many(frames)
    log = mavutil.mavlink_connection(str(path), dialect="common")
    got = []
    try:
        while (m := log.recv_match(type="HEARTBEAT")) is not None:
            got.append((m.base_mode, m.custom_mode))
    finally:
        log.close()
    assert got == [HEARTBEAT_MODES[i % 4] for i in range(6)]


# --------------------------------------------------------------------------- the ground's records

KEY = bytes(range(32))
EPOCH_US = 1_797_000_000_123_000
UNIT_MAVLINK_KEY = run_key(KEY, "unit", PURPOSE_MAVLINK)
"""What run ``unit`` (the ground's below) signs MAVLink frames with: every key is bound to its run."""


def _ground(tmp_path: Path, clock: str, wall_us: int) -> Any:
    """A ground process (its bus never opened) logging to ``tmp_path/flight.tlog`` with a fixed wall clock."""
    from ground.process import GroundConfig, GroundProcess
    from sitl_formation.config.load import load_scenario
    from sitl_formation.host.procs import BusSpec

    sc = load_scenario("paper", overrides={"duration_s": 5.0})
    g = GroundProcess(
        GroundConfig(sc, BusSpec("udp", "unit", [1, 2, 3], udp_base_port=40_000), tmp_path, clock=clock, key=KEY)
    )
    g.log.open(TlogWriter(tmp_path / "flight.tlog", wall_us=lambda: wall_us))
    g.log.begin(EPOCH_US)
    return g


def _bundle(enc: Encoder, k: int, x: tuple[float, float, float, float]) -> bytes:
    """What vehicle ``enc.sysid`` sends on telemetry in tick ``k`` (vehicles/process.py): report, HEARTBEAT."""
    from sitl_formation.messages.types import PeerReport

    rep = PeerReport.make(enc.sysid, k * 100, np.array(x), np.zeros((50, 2)))
    return enc.report(rep) + enc.heartbeat(1)


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_the_ground_logs_a_position_of_every_report_on_sim_time_in_lockstep(tmp_path: Path, clock: str) -> None:
    from sitl_formation.messages.codec import Decoder, OtherDecoded
    from sitl_formation.messages.geodesy import global_to_local

    wall_us = 1_900_000_000_000_001
    g = _ground(tmp_path, clock, wall_us)
    encs = {s: Encoder(s, 1, UNIT_MAVLINK_KEY, link_id=s) for s in (2, 3)}  # the run's key, as the vehicles sign
    sent = {(2, 7): (25.0, 0.3, 120.0, -40.0), (3, 7): (26.0, -0.2, 110.0, 45.0), (2, 8): (25.0, 0.3, 122.4, -39.3)}
    for (s, k), x in sent.items():
        g.on_tlm(_bundle(encs[s], k, x))
    g.log.close()
    records = list(read_tlog(tmp_path / "flight.tlog"))
    dec = Decoder(UNIT_MAVLINK_KEY, max_age_s=1e9)  # the ground signs what it adds: the whole log reads back clean
    got: list[tuple[int, Any]] = []
    for us, frame in records:
        got += [(us, item) for item in dec.feed(frame)]
    assert not dec.rejected, dec.rejected
    positions = [
        (us, it) for us, it in got if isinstance(it, OtherDecoded) and it.msg.get_type() == "GLOBAL_POSITION_INT"
    ]
    assert len(positions) == len(sent)
    home = g.sc.home
    for (us, it), ((s, k), x) in zip(positions, sent.items(), strict=True):
        assert (it.sysid, it.compid, it.msg.time_boot_ms) == (s, 1, k * 100)
        north, east = global_to_local(it.msg.lat / 1e7, it.msg.lon / 1e7, home.lat_deg, home.lon_deg)
        assert abs(north - x[2]) < 0.02 and abs(east - x[3]) < 0.02  # 1e-7 degrees is about a centimetre
        assert us == (EPOCH_US + k * 100_000 if clock == "lockstep" else wall_us)
    # every record of a datagram carries the stamp of its report
    stamps = {us for us, _ in records}
    assert stamps == ({EPOCH_US + 700_000, EPOCH_US + 800_000} if clock == "lockstep" else {wall_us})
    # and the summary counts the positions with the frames logged: the log's own count
    logged = g.log.frames_logged()
    assert logged == {2: 2 * (2 + 1 + 2) + 2, 3: (2 + 1 + 2) + 1}  # LPN, ATT, HEARTBEAT, 2 plan parts; GPI


@pytest.mark.parametrize("clock", ["lockstep", "realtime"])
def test_the_ground_stamps_truth_frames_with_their_tick_in_lockstep(tmp_path: Path, clock: str) -> None:
    wall_us = 1_900_000_000_000_001
    g = _ground(tmp_path, clock, wall_us)
    done = {
        "sysid": 2,
        "k": 13,
        "x": [25.0, 0.0, 1.0, 2.0],
        "x_next": [25.0, 0.0, 3.5, 2.0],
        "x_est": [25.0, 0.0, 1.1, 2.0],
        "u": [0.0, 0.0],
        "u_solver": [0.0, 0.0],
        "solve_time_s": 0.001,
        "iterations": 3,
        "mode": "comm",
        "mode_changes": [],
        "published": True,
        "delivered": 2,
    }
    import json

    g.ticks.reach(13)  # the ground takes a tick-done only for a tick it has reached
    g.on_done(json.dumps(done).encode())
    g.log.close()
    assert g.invalid_count() == 0
    [(us, frame)] = list(read_tlog(tmp_path / "flight.tlog"))
    assert (frame[5], frame[6]) == (2, 200)
    assert us == (EPOCH_US + 1_300_000 if clock == "lockstep" else wall_us)


def test_sim_stamps_are_the_epoch_plus_sim_time_on_link_0() -> None:
    epoch = sim_epoch_us(1_797_778_011.1476)
    assert epoch == 1_797_778_011_147_000  # floored to the millisecond
    assert sim_stamp_us(epoch, 0) == epoch and sim_stamp_us(epoch, 23_900) == epoch + 23_900_000
    assert all(sim_stamp_us(epoch, 100 * k) & 0x3 == 0 for k in range(50))  # readers' link number: 0


def test_split_frames(tmp_path: Path) -> None:
    frames = _frames(3) + [Encoder(2, 1, KEY).heartbeat(1)]
    assert split_frames(b"".join(frames)) == frames
    with pytest.raises(ValueError, match="not a whole MAVLink frame"):
        split_frames(b"".join(frames)[:-1])
    with pytest.raises(ValueError, match="byte 0"):
        split_frames(b"\x00" * 20)


def test_split_by_sysid_keeps_each_vehicles_records_in_order(tmp_path: Path) -> None:
    path = tmp_path / "flight-2.tlog"
    recs = [(10 * i, Encoder(s, c).heartbeat(i)) for i, (s, c) in enumerate([(1, 1), (2, 1), (2, 200), (1, 1), (3, 1)])]
    with TlogWriter(path) as w:
        for us, frame in recs:
            w.write(frame, us)
    (tmp_path / "by").mkdir()
    (tmp_path / "by" / "flight-2-sysid9.tlog").write_bytes(b"an earlier flight's")
    (tmp_path / "by" / "flight-sysid9.tlog").write_bytes(b"another log's")
    written = split_by_sysid(path, tmp_path / "by")
    assert written == {s: tmp_path / "by" / f"flight-2-sysid{s}.tlog" for s in (1, 2, 3)}
    for s, p in written.items():
        assert list(read_tlog(p)) == [(us, f) for us, f in recs if f[5] == s]
    assert sorted(p.name for p in (tmp_path / "by").iterdir()) == [
        "flight-2-sysid1.tlog",
        "flight-2-sysid2.tlog",
        "flight-2-sysid3.tlog",
        "flight-sysid9.tlog",
    ]
