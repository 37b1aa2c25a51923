"""The standard MAVLink telemetry log (``.tlog``): every record is an 8-byte
big-endian Unix timestamp in microseconds, then one raw MAVLink frame.

pymavlink's ``mavlogdump.py``, MAVProxy and QGroundControl read it. (Readers take
the low 2 bits of the stamp as a link number; we leave them as the clock gives
them.) The writer flushes every record to the operating system, so a crash of
the writing process loses nothing already written, and ``fsync``s at least once
a second (and on close), so a crash of the machine loses at most a second.
"""

from __future__ import annotations

import os
import struct
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import TracebackType

_STAMP = struct.Struct(">Q")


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
        self._f = open(path, "ab", buffering=0)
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
        magic, plen = data[j], data[j + 1]
        if magic == 0xFD:
            if j + 3 > len(data):
                return
            signed = data[j + 2] & 0x01
            n = 10 + plen + 2 + (13 if signed else 0)
        elif magic == 0xFE:
            n = 6 + plen + 2
        else:
            raise ValueError(f"{path}: byte {j}: not a MAVLink frame (magic 0x{magic:02x})")
        if j + n > len(data):
            return
        yield us, data[j : j + n]
        i = j + n
