"""The tlog writer: records as mavlogdump reads them, with the OS as soon as a write returns."""

from __future__ import annotations

import os
from pathlib import Path

import pytest

from sitl_formation.messages.codec import HEARTBEAT_MODES, Encoder
from sitl_formation.tlog import TlogWriter, read_tlog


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
