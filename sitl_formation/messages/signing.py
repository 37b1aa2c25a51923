"""MAVLink 2 message signing: verification done here, timestamps, keys.

Why not pymavlink's ``MAVLink.check_signature``: it stores the stream's
timestamp *before* it compares the signature, so one forged frame carrying a
victim's (sysid, compid, link_id) and a timestamp near 2^48 makes every later
genuine frame of that victim a "replay" until the receiver restarts (and its
``allow_unsigned_callback`` is asked about bad signatures too). Here a frame
changes the stream state only after it has passed every check, and the Decoder
defers even that until the frame's content has been checked too
(:meth:`Verifier.inspect` then :meth:`Verifier.commit`).

Signed MAVLink 2 frame (https://mavlink.io/en/guide/message_signing.html)::

    0xFD len incompat compat seq sysid compid msgid(3) | payload(len) | crc(2) | link_id(1) timestamp(6) signature(6)
    signature = sha256(secret_key + header + payload + crc + link_id + timestamp)[:6]

where ``header`` is the 10 bytes from the magic on. The timestamp is in 10 us
units since 2015-01-01 00:00 UTC (wall clock: the format requires it) and must
grow strictly within each (sysid, compid, link_id) stream.

Keys are 32 bytes; :func:`load_key` / :func:`key_from_env` accept 64 hex
characters or 32 raw bytes. No message or repr here ever contains a key. The
fleet key itself signs nothing: every plane's key is :func:`run_key` of it, the
run id and the plane's purpose (HKDF-SHA256), so a frame of one run, or of one
plane, is refused by every other.

It imports only the standard library: no pymavlink, no transport.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import time
from collections.abc import Callable
from pathlib import Path
from typing import Literal

_compare_digest = hmac.compare_digest
_sha256 = hashlib.sha256

SigningReason = Literal["unsigned", "bad_signature", "replay", "stale", "malformed"]
"""Why :class:`Verifier` refused a frame."""

EPOCH_2015_UNIX_S = 1_420_070_400
"""2015-01-01 00:00:00 UTC in Unix seconds, the origin of signing timestamps."""
TICKS_PER_S = 100_000
"""Signing timestamps count 10 us ticks."""
TIMESTAMP_MAX = (1 << 48) - 1

MAGIC_V2 = 0xFD
HEADER_LEN = 10
CRC_LEN = 2
SIGNATURE_BLOCK_LEN = 13
IFLAG_SIGNED = 0x01
KEY_LEN = 32

StreamKey = tuple[int, int, int]
"""(sysid, compid, link_id) of a signing stream."""
Stamp = tuple[StreamKey, int]
"""A verified frame's stream and timestamp, to :meth:`Verifier.commit`."""


def signing_timestamp(wall_s: float) -> int:
    """The signing timestamp (10 us ticks since 2015-01-01 UTC) of Unix time ``wall_s``."""
    ticks = int((wall_s - EPOCH_2015_UNIX_S) * TICKS_PER_S)
    if not 0 <= ticks <= TIMESTAMP_MAX:
        raise ValueError(f"wall clock {wall_s!r} s is outside the signing timestamp range (2015 .. 2104)")
    return ticks


def signature(key: bytes, signed_part: bytes | bytearray | memoryview) -> bytes:
    """The 6-byte signature of a frame whose bytes up to (not including) the signature are ``signed_part``."""
    return hashlib.sha256(bytes(key) + bytes(signed_part)).digest()[:6]


class Verifier:
    """Checks signed MAVLink 2 frames against one key, with per-stream replay protection.

    ``check(frame)`` returns None for a frame to accept (and records its timestamp),
    else the reason: ``"malformed"`` (not one whole MAVLink 2 frame), ``"unsigned"``,
    ``"bad_signature"``, ``"replay"`` (timestamp not greater than the last
    *accepted* one of its (sysid, compid, link_id) stream), ``"stale"`` (the first
    frame of a stream older than ``max_age_s`` by ``wall_clock``). A refused frame
    changes nothing. The CRC is not checked here (the framer does that).
    """

    def __init__(self, key: bytes, max_age_s: float = 60.0, wall_clock: Callable[[], float] = time.time) -> None:
        if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_LEN:
            raise ValueError(f"a signing key must be {KEY_LEN} bytes")
        if not max_age_s > 0:
            raise ValueError(f"max_age_s must be positive, got {max_age_s!r}")
        self._key = bytes(key)
        self._max_age_ticks = int(max_age_s * TICKS_PER_S)
        self._wall_clock = wall_clock
        self._last: dict[StreamKey, int] = {}

    def __repr__(self) -> str:
        return f"Verifier(key=<{KEY_LEN} bytes>, streams={len(self._last)})"

    def inspect(self, frame: bytes | bytearray | memoryview) -> tuple[SigningReason | None, Stamp | None]:
        """Check ``frame`` without recording anything: ``(None, stamp)`` if it passes, else ``(reason, None)``."""
        n = len(frame)
        if n < HEADER_LEN + CRC_LEN or frame[0] != MAGIC_V2:
            return "malformed", None
        flags = frame[2]
        if flags & ~IFLAG_SIGNED:
            return "malformed", None
        # flags is now 0 or IFLAG_SIGNED
        if n != HEADER_LEN + frame[1] + CRC_LEN + (SIGNATURE_BLOCK_LEN if flags else 0):
            return "malformed", None
        if not flags:
            return "unsigned", None
        if not _compare_digest(_sha256(self._key + frame[:-6]).digest()[:6], frame[-6:]):  # signature(); constant time
            return "bad_signature", None
        stream = (frame[5], frame[6], frame[-13])
        ts = int.from_bytes(frame[-12:-6], "little")
        last = self._last.get(stream)
        if last is not None:
            if ts <= last:
                return "replay", None
        else:
            now = signing_timestamp(self._wall_clock())
            if ts < now - self._max_age_ticks:
                return "stale", None
        return None, (stream, ts)

    def commit(self, stamp: Stamp) -> None:
        """Record an inspected frame as accepted: its stream now needs later timestamps."""
        stream, ts = stamp
        last = self._last
        if ts > last.get(stream, -1):
            last[stream] = ts

    def check(self, frame: bytes | bytearray | memoryview) -> SigningReason | None:
        """:meth:`inspect` and, if the frame passes, :meth:`commit`; None means accepted."""
        reason, stamp = self.inspect(frame)
        if stamp is not None:
            self.commit(stamp)
        return reason


PURPOSE_MAVLINK = "mavlink"
"""The key that signs MAVLink 2 frames: v2v and telemetry (a vehicle sends the same frames on both) and the
tlog's truth frames."""
PURPOSE_SIM = "sim"
"""The key that seals the sim plane's messages (:mod:`.seal`)."""
_HKDF_SALT = b"sitl-formation fleet key v1"


def run_key(fleet_key: bytes, run_id: str, purpose: str) -> bytes:
    """The 32-byte key of ``purpose`` in run ``run_id``: HKDF-SHA256 (RFC 5869) of ``fleet_key``, one
    block, info ``purpose NUL run_id``. Runs sharing a fleet key share no plane key."""
    if not isinstance(fleet_key, (bytes, bytearray)) or len(fleet_key) != KEY_LEN:
        raise ValueError(f"a fleet key must be {KEY_LEN} bytes")
    if not run_id or not purpose or "\0" in purpose:
        raise ValueError("run_key needs a run id and a purpose")
    prk = hmac.new(_HKDF_SALT, bytes(fleet_key), hashlib.sha256).digest()
    info = purpose.encode() + b"\0" + run_id.encode()
    return hmac.new(prk, info + b"\x01", hashlib.sha256).digest()


def parse_key(data: bytes, source: str) -> bytes:
    """A 32-byte key from 64 hex characters (surrounding whitespace ignored) or exactly 32 raw bytes.

    ``source`` names where the data came from, for the error message, which
    never contains the data itself.
    """
    text = data.strip()
    if len(text) == 2 * KEY_LEN:
        try:
            return bytes.fromhex(text.decode("ascii"))
        except (UnicodeDecodeError, ValueError):
            raise ValueError(f"{source}: {2 * KEY_LEN} characters but not all hexadecimal digits") from None
    if len(data) == KEY_LEN:
        return bytes(data)
    raise ValueError(
        f"{source}: a signing key must be {2 * KEY_LEN} hex characters or {KEY_LEN} raw bytes, got {len(data)} bytes"
    )


def load_key(path: str | os.PathLike[str]) -> bytes:
    """The 32-byte signing key in file ``path`` (64 hex characters or 32 raw bytes)."""
    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as e:
        raise ValueError(f"signing key file {str(p)!r}: cannot read it ({e.strerror})") from None
    return parse_key(data, f"signing key file {str(p)!r}")


def key_from_env(name: str = "SITL_FORMATION_KEY") -> bytes:
    """The 32-byte signing key in environment variable ``name`` (64 hex characters)."""
    value = os.environ.get(name)
    if value is None:
        raise ValueError(f"environment variable {name} is not set (it should hold 64 hex characters)")
    return parse_key(os.fsencode(value), f"environment variable {name}")
