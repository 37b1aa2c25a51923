"""The standard MAVLink telemetry log (``.tlog``): every record is an 8-byte
big-endian Unix timestamp in microseconds, then one raw MAVLink frame.

pymavlink's ``mavlogdump.py``, MAVExplorer, MAVProxy and QGroundControl read it,
and draw their time axes from the record stamps. What a stamp means depends on
the clock the flight flew on:

* real time: the wall clock when the frame was logged (readers take the low 2
  bits as a link number; we leave them as the clock gives them);
* lockstep and ``simulate`` (faster than real time): sim time on a fixed epoch,
  ``stamp = epoch + t`` (:func:`sim_stamp_us`), where the epoch is the flight's
  wall-clock start floored to the millisecond (:func:`sim_epoch_us`), so stamps
  are still plausible Unix times, sim time ``t`` maps to ``start + t``, and 30 s
  of flight span 30 s of graph however fast it flew. Every stamp is then a
  multiple of 1000 us: link number 0. Records stay in the order they were
  logged, so frames logged late (another plane, another vehicle) may carry a
  stamp a tick earlier than the record before them. The run's ``events.jsonl``
  start event says which (``tlog_stamps``: ``"sim"`` or ``"wall"``) and gives
  ``tlog_epoch_us``.

The writer flushes every record to the operating system, so a crash of the
writing process loses nothing already written, and ``fsync``s at least once a
second (and on close), so a crash of the machine loses at most a second.

MAVExplorer and ``mavflightview.py`` take a log for one vehicle: they draw
every GLOBAL_POSITION_INT of a log as one track, whatever its sysid, so the
vehicles of a formation would merge into one ribbon. :func:`split_by_sysid`
writes each vehicle's records to a log of its own (``by_vehicle/`` of a run
folder), as pymavlink's ``mavsplit_sysid.py`` would, but beside the flight's
own names rather than as ``flight-N.tlog`` (the name of a ground that attached).

It imports the standard library only.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType

_STAMP = struct.Struct(">Q")


def sim_epoch_us(wall_s: float) -> int:
    """The epoch of a sim-time tlog: the wall-clock time ``wall_s`` (Unix seconds, the flight's start)
    floored to whole milliseconds, in microseconds."""
    return int(wall_s * 1000.0) * 1000


def sim_stamp_us(epoch_us: int, time_ms: int) -> int:
    """The record stamp of what happened at sim time ``time_ms`` in a flight whose tlog epoch is ``epoch_us``."""
    return epoch_us + time_ms * 1000


class TlogWriter:
    """Append MAVLink frames to a tlog file."""

    def __init__(
        self,
        path: Path,
        wall_us: Callable[[], int] = lambda: time.time_ns() // 1000,
        sync_every_s: float = 1.0,
        monotonic: Callable[[], float] = time.monotonic,
    ) -> None:
        self.path = path
        self._f = open(path, "ab", buffering=0)  # noqa: SIM115 - held by the writer, closed by its close()
        self._wall_us = wall_us
        self._mono = monotonic
        self._sync_every = sync_every_s
        self._last_sync = monotonic()
        self.records = 0

    def write(self, frame: bytes, stamp_us: int | None = None) -> None:
        """Write one frame (unbuffered: it is with the OS when this returns)."""
        self.write_many([frame], stamp_us)

    def write_many(self, frames: list[bytes], stamp_us: int | None = None) -> None:
        """Write frames received together (one datagram) as one write: each its own record, one stamp."""
        if not frames:
            return
        stamp = _STAMP.pack(self._wall_us() if stamp_us is None else stamp_us)
        self._f.write(b"".join(stamp + f for f in frames))
        self.records += len(frames)
        self.maybe_sync()

    def maybe_sync(self) -> None:
        """fsync if the last one was ``sync_every_s`` ago or more."""
        now = self._mono()
        if now - self._last_sync >= self._sync_every:
            os.fsync(self._f.fileno())
            self._last_sync = now

    def close(self) -> None:
        if not self._f.closed:
            os.fsync(self._f.fileno())
            self._f.close()

    def __enter__(self) -> TlogWriter:
        return self

    def __exit__(self, et: type[BaseException] | None, e: BaseException | None, tb: TracebackType | None) -> None:
        self.close()


def read_tlog(path: Path) -> Iterator[tuple[int, bytes]]:
    """(stamp_us, frame) records of a tlog written by :class:`TlogWriter`.

    Frames are MAVLink 2 (magic 0xFD) or 1 (0xFE); a truncated last record (a
    crash mid-write) ends the iteration.
    """
    data = Path(path).read_bytes()
    i = 0
    while i + 8 + 3 <= len(data):
        (us,) = _STAMP.unpack_from(data, i)
        j = i + 8
        n = _frame_length(data, j)
        if n is None:
            raise ValueError(f"{path}: byte {j}: not a MAVLink frame (magic 0x{data[j]:02x})")
        if j + n > len(data):
            return
        yield us, data[j : j + n]
        i = j + n


def split_frames(data: bytes) -> list[bytes]:
    """The MAVLink frames of a buffer of whole frames back to back (one datagram); ValueError otherwise."""
    out = []
    i = 0
    while i < len(data):
        n = _frame_length(data, i) if i + 3 <= len(data) else None
        if n is None or i + n > len(data):
            raise ValueError(f"byte {i}: not a whole MAVLink frame")
        out.append(data[i : i + n])
        i += n
    return out


def _frame_length(data: bytes, j: int) -> int | None:
    """The length of the MAVLink 2 (magic 0xFD) or 1 (0xFE) frame at ``data[j]`` (3 bytes at least there),
    from its header; None if no frame starts there."""
    magic, plen = data[j], data[j + 1]
    if magic == 0xFD:
        return 10 + plen + 2 + (13 if data[j + 2] & 0x01 else 0)
    if magic == 0xFE:
        return 6 + plen + 2
    return None


BY_VEHICLE = "by_vehicle"
"""The folder of a run folder that holds one tlog per vehicle (:func:`split_by_sysid`)."""


def split_by_sysid(path: Path, out_dir: Path) -> dict[int, Path]:
    """Write every sysid's records of the tlog ``path`` (stamps and order kept) to
    ``out_dir/<name>-sysid<N>.tlog`` (``<name>``: ``path``'s without ``.tlog``), replacing every such file
    already there; the files written, by sysid. ValueError if ``path`` is not a tlog (see :func:`read_tlog`)."""
    by_sysid: dict[int, list[bytes]] = {}
    for us, frame in read_tlog(path):
        sysid = frame[5] if frame[0] == 0xFD else frame[3]
        by_sysid.setdefault(sysid, []).append(_STAMP.pack(us) + frame)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in out_dir.glob(f"{Path(path).stem}-sysid*.tlog"):  # of an earlier flight into this folder
        stale.unlink()
    written = {}
    for sysid, records in sorted(by_sysid.items()):
        target = out_dir / f"{Path(path).stem}-sysid{sysid}.tlog"
        target.write_bytes(b"".join(records))
        written[sysid] = target
    return written
