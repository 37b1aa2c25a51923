"""MAVLink 2 framing: the X.25 CRC, the frame header, payload layouts, and the framer that finds frames in bytes.

Everything here works on bytes of the wire, never on a message's meaning: the
CRC-16/MCRF4XX (MAVLink's "X.25" checksum) with each message's CRC_EXTRA, the
header's struct, a generated class's payload layout read at C speed, and
:class:`Framer`, which cuts a datagram (or a stream's bytes) into whole,
CRC-valid frames, passes over the ids nobody reads and counts the garbage. What a
frame says is :mod:`.codec`'s business (its ``Decoder`` is a :class:`Framer`).

Why a framer of our own rather than pymavlink's ``parse_buffer``: under garbage
its parser is wrong twice over. A stray 0xFD and a length byte make it swallow
that many following bytes (genuine frames included) when the "frame" fails its
CRC, and it keeps a partial "frame" across calls, so a stray header at the end of
one datagram eats the frames of the next. Here a candidate that fails (bad CRC,
unknown id, bad flags, or cut short in a datagram) costs one byte: the search
resumes just after its magic byte, so no genuine frame behind garbage is lost.
Magic bytes are found with ``bytes.find``; where one heads no header (its incompat
flags unknown), the regex engine skips, at C speed rather than a Python step a
byte, the run of magic bytes it starts (a flood of 0xFD) to the last two, the only
ones of the run whose flags byte (two bytes on) is not a magic byte, and then on
to the next plausible header (:data:`_CANDIDATE`). The CRC is checked with the
message's CRC_EXTRA, which also makes pymavlink's MAV_IGNORE_CRC environment
switch irrelevant.

It imports pymavlink's generated common dialect (for the CRC_EXTRA bytes and the
payload layouts), the signing constants and the refusal reasons; never the codec,
the duplicate-sysid policy, a socket or ``pymavlink.mavutil``.
"""

from __future__ import annotations

import re
import struct
from collections import Counter
from collections.abc import Callable, Collection
from typing import Any, Generic, TypeVar

from pymavlink.dialects.v20 import common as mavlink2

from sitl_formation.messages.plan import Reason
from sitl_formation.messages.signing import CRC_LEN, HEADER_LEN, IFLAG_SIGNED, MAGIC_V2, SIGNATURE_BLOCK_LEN

FRAME_OVERHEAD = HEADER_LEN + CRC_LEN
"""Bytes of an unsigned frame around its payload."""
_MAGIC_RUN = re.compile(re.escape(bytes((MAGIC_V2,))) + b"+")
"""A run of MAVLink 2 magic bytes (the framer skips one whole)."""
_CANDIDATE = re.compile(re.escape(bytes((MAGIC_V2,))) + b".[" + re.escape(bytes((0, IFLAG_SIGNED))) + b"]", re.DOTALL)
"""Where a MAVLink 2 frame may start: the magic byte, any length, incompat flags none or signed."""


# --------------------------------------------------------------------------- CRC


def _crc_table() -> tuple[int, ...]:
    """The byte table of CRC-16/MCRF4XX: pymavlink's bitwise x25crc step for one byte, from a zero CRC."""
    table = []
    for x in range(256):
        t = (x ^ (x << 4)) & 0xFF
        table.append((t << 8) ^ (t << 3) ^ (t >> 4))
    return tuple(table)


_CRC_TABLE = _crc_table()


def crc16_mcrf4xx_py(data: bytes | bytearray | memoryview, crc: int = 0xFFFF) -> int:
    """CRC-16/MCRF4XX (MAVLink's "X.25" checksum) of ``data``, continuing from ``crc``; table-driven.

    The fallback of :func:`crc16_mcrf4xx` when fastcrc is not installed (it is a
    pymavlink dependency, so it normally is).
    """
    table = _CRC_TABLE
    for b in bytes(data):
        crc = (crc >> 8) ^ table[(crc ^ b) & 0xFF]
    return crc


crc16_mcrf4xx: Callable[..., int]
"""CRC-16/MCRF4XX ``(data, crc=0xFFFF) -> int``: fastcrc's if installed, else :func:`crc16_mcrf4xx_py`."""
try:
    from fastcrc.crc16 import mcrf4xx as crc16_mcrf4xx
except ImportError:  # pragma: no cover - fastcrc comes with pymavlink
    crc16_mcrf4xx = crc16_mcrf4xx_py

CRC_EXTRA: dict[int, bytes] = {msg_id: bytes((cls.crc_extra,)) for msg_id, cls in mavlink2.mavlink_map.items()}
"""The CRC_EXTRA byte of every message id of the common dialect."""


def crc_ok(frame: bytes) -> bool:
    """Whether a whole MAVLink 2 frame's CRC matches (its message id known to the common dialect)."""
    extra = CRC_EXTRA.get(frame[7] | (frame[8] << 8) | (frame[9] << 16))
    if extra is None:
        return False
    end = HEADER_LEN + frame[1]
    return crc16_mcrf4xx(extra, crc16_mcrf4xx(frame[1:end])) == frame[end] | (frame[end + 1] << 8)


def crc_ok_pymavlink(frame: bytes) -> bool:
    """:func:`crc_ok` with pymavlink's x25crc and class attributes (the reference path)."""
    msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    cls = mavlink2.mavlink_map.get(msg_id)
    if cls is None:
        return False
    end = HEADER_LEN + frame[1]
    crc = mavlink2.x25crc(frame[1:end])
    crc.accumulate(bytes((cls.crc_extra,)))
    return bool(crc.crc == (frame[end] | (frame[end + 1] << 8)))


# --------------------------------------------------------------------------- header, payload layouts

HEADER = struct.Struct("<BBBBBBBHB")
"""A MAVLink 2 header as pymavlink packs it: magic, len, incompat, compat, seq, sysid, compid, msgid (16 + 8 bits)."""
SIGN_BLOCK = struct.Struct("<BQ")
"""link_id and timestamp, as pymavlink's sign_packet packs them (the first 7 bytes are used)."""
_ZEROS = bytes(256)


class Layout:
    """One message type's payload, read as its generated pymavlink class reads it.

    The class's precompiled ``unpacker`` (fields in wire order,
    ``ordered_fieldnames``; a numeric array is ``lengths[k]`` values, a char
    array one ``bytes``), with MAVLink 2's payload truncation undone as
    pymavlink's ``decode`` does: a short payload is zero-padded to the full
    length, a long one (extension fields of a newer dialect) cut to it.
    """

    def __init__(self, cls: type[Any]) -> None:
        self.cls = cls
        self.struct: struct.Struct = cls.unpacker
        self.size = self.struct.size
        self.index: dict[str, slice] = {}
        start = 0
        for name, count in zip(cls.ordered_fieldnames, cls.lengths, strict=True):
            self.index[name] = slice(start, start + count)
            start += count
        if start != len(self.struct.unpack(bytes(self.size))):
            raise RuntimeError(f"{cls.msgname}: field lengths do not match its format {self.struct.format!r}")

    def at(self, field: str) -> int:
        """The position of a scalar (or char array) ``field`` in :meth:`unpack`'s tuple."""
        s = self.index[field]
        if s.stop - s.start != 1:
            raise ValueError(f"{self.cls.msgname}.{field} is an array")
        return int(s.start)

    def payload(self, frame: bytes) -> bytes:
        """The full-length payload of a whole frame (header at 0)."""
        plen = frame[1]
        if plen >= self.size:
            return frame[HEADER_LEN : HEADER_LEN + self.size]
        return frame[HEADER_LEN : HEADER_LEN + plen] + _ZEROS[: self.size - plen]

    def unpack(self, frame: bytes) -> tuple[Any, ...]:
        """The payload values of a whole frame, in wire order."""
        return self.struct.unpack(self.payload(frame))


def c_string(raw: bytes) -> str:
    """A char[] field as the generated constructors make it: up to the first NUL, ASCII, others as U+FFFD."""
    return raw.split(b"\x00", 1)[0].decode("ascii", errors="replace")


# --------------------------------------------------------------------------- the framer

T = TypeVar("T")


class Framer(Generic[T]):
    """Finds whole, CRC-valid MAVLink 2 frames in bytes and hands each one of an id it takes to
    :meth:`_frame` (a subclass's: the decoder's) with the list it fills.

    ``crc_check`` is :func:`crc_ok` or :func:`crc_ok_pymavlink`. ``stream``: False if each buffer is whole
    datagrams, so a frame cut at the end is garbage; True for a byte stream, where the bytes from a frame cut
    at the end on are kept in ``_tail``, for the next buffer to complete. ``only``: the message ids to take; a
    whole, CRC-valid frame of any other id is passed over (counted in :attr:`passed_over`) unread, or, when
    ``keyed`` (the receiver checks signatures) and the frame has no signature at all, counted as refused
    (``unsigned``), since that costs no check. Bytes in no whole, CRC-valid frame are garbage: they name no
    sender (their sysid byte is as random as the rest), so a buffer that held any counts one
    ``("malformed", None)`` in :attr:`rejected`; a frame that :meth:`_frame` raises on counts one
    ``("malformed", sysid)``.
    """

    def __init__(
        self, crc_check: Callable[[bytes], bool], *, stream: bool, only: Collection[int] | None, keyed: bool
    ) -> None:
        self.rejected: Counter[tuple[Reason, int | None]] = Counter()
        self.passed_over = 0
        self._crc_ok = crc_check
        self._stream = stream
        self._only = frozenset(only) if only is not None else None
        self._keyed = keyed
        self._tail = b""

    def _frame(self, frame: bytes, out: list[T]) -> None:
        """Take one whole, CRC-valid frame of an id in ``only``."""
        raise NotImplementedError

    def _split(self, buf: bytes, out: list[T]) -> None:
        n = len(buf)
        i = 0
        garbage = False  # bytes of this call in no frame
        crc_ok, take, only = self._crc_ok, self._frame, self._only
        while i < n:
            j = buf.find(MAGIC_V2, i)
            if j < 0:
                garbage = True
                break
            if j > i:
                garbage = True
            flen = n  # unknown until the flags are in
            if n - j > 2:
                flags = buf[j + 2]
                if flags & ~IFLAG_SIGNED:  # no header: skip to the next that may be one
                    garbage = True
                    end = _MAGIC_RUN.match(buf, j).end()  # type: ignore[union-attr]  # buf[j] is the magic byte
                    m = _CANDIDATE.search(buf, max(j + 1, end - 2))
                    i = max(j + 1, n - 2) if m is None else m.start()  # None: only a header cut at the end is left
                    continue
                flen = FRAME_OVERHEAD + buf[j + 1] + (SIGNATURE_BLOCK_LEN if flags else 0)
            if n - j < HEADER_LEN or n - j < flen:
                if self._stream:
                    self._tail = buf[j:]
                    break
                garbage, i = True, j + 1
                continue
            frame = buf[j : j + flen]
            if not crc_ok(frame):
                garbage, i = True, j + 1
                continue
            i = j + flen
            if only is not None and (frame[7] | (frame[8] << 8) | (frame[9] << 16)) not in only:
                if self._keyed and not frame[2] & IFLAG_SIGNED:
                    self.rejected[("unsigned", frame[5])] += 1  # refused for what it lacks, unread
                else:
                    self.passed_over += 1  # whole, CRC-valid and signed, and nothing here reads it
                continue
            try:
                take(frame, out)
            except Exception:
                self.rejected[("malformed", frame[5])] += 1
        if garbage:
            self.rejected[("malformed", None)] += 1
