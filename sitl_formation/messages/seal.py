"""Sealing the sim plane: every message authenticated with the run's sim key, and never taken twice.

A sealed message is the message's bytes followed by a fixed trailer::

    body | b"S1" | sender (1) | session (8) | counter (8, big-endian) | tag (16)
    tag = BLAKE2b-128(key = the run's sim key, plane NUL body b"S1" sender session counter)

``sender`` is the publishing process's sysid (the ground 255, the CLI 254, a vehicle its own), ``session``
8 random bytes drawn when the :class:`Sealer` is made (a process restarted under the same sysid is a new
stream), ``counter`` the wall clock in nanoseconds, made strictly increasing per sealer. The plane is in the
tag, not on the wire: a tick replayed as a tick-done, or a frame of another run (another key,
:func:`~.signing.run_key`), fails its tag.

:class:`Opener` refuses, and records nothing for, a message that is ``"unsealed"`` (too short for a
trailer, or no trailer mark), has a ``"bad_seal"`` (wrong key, other run, other plane, tampered), is a
``"replay"`` (counter not above the last one taken from its (plane, sender, session) stream) or
``"stale"`` (the first message of a stream, older than ``max_age_s`` by the wall clock). Which sender
may use which plane is the bus's rule (:mod:`sitl_formation.transport.sealed`); what the message says,
the receiver's. Streams are at most :data:`MAX_STREAMS` (only key holders make them); the oldest go first.

Imports only the standard library and :mod:`.signing` (its key length); no key or tag ever appears in a
message or repr.
"""

from __future__ import annotations

import hashlib
import hmac
import os
import threading
import time
from collections.abc import Callable
from typing import Literal

from sitl_formation.messages.signing import KEY_LEN

SealReason = Literal["unsealed", "bad_seal", "replay", "stale", "wrong_sender"]
"""Why a sealed plane refused a message (``"wrong_sender"``: the bus's plane rule)."""
SEAL_REASONS: tuple[SealReason, ...] = ("unsealed", "bad_seal", "replay", "stale", "wrong_sender")

MARK = b"S1"
TAG_LEN = 16
TRAILER_LEN = len(MARK) + 1 + 8 + 8 + TAG_LEN
"""Bytes a seal adds to a message."""
MAX_STREAMS = 4096
"""Streams an :class:`Opener` remembers (the oldest are forgotten first)."""

_blake2b = hashlib.blake2b
_compare_digest = hmac.compare_digest


def _check_key(key: bytes) -> bytes:
    if not isinstance(key, (bytes, bytearray)) or len(key) != KEY_LEN:
        raise ValueError(f"a sim key must be {KEY_LEN} bytes")
    return bytes(key)


def _tag(key: bytes, plane: bytes, signed: bytes | memoryview) -> bytes:
    h = _blake2b(plane, key=key, digest_size=TAG_LEN)
    h.update(signed)
    return h.digest()


class Sealer:
    """Seals one process's sim-plane messages (thread-safe): ``seal(plane, body) -> bytes``."""

    def __init__(self, key: bytes, sender: int, wall_ns: Callable[[], int] = time.time_ns) -> None:
        if not isinstance(sender, int) or not 0 < sender < 256:
            raise ValueError(f"sender must be a sysid in 1..255, got {sender!r}")
        self._key = _check_key(key)
        self._head = MARK + bytes([sender]) + os.urandom(8)
        self._wall_ns = wall_ns
        self._last = 0
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"Sealer(key=<{KEY_LEN} bytes>, sender={self._head[len(MARK)]})"

    def seal(self, plane: str, body: bytes) -> bytes:
        with self._lock:
            counter = max(self._wall_ns(), self._last + 1)
            self._last = counter
        signed = body + self._head + counter.to_bytes(8, "big")
        return signed + _tag(self._key, plane.encode() + b"\0", signed)


class Opener:
    """Checks sealed messages against one key, with per-stream replay protection (thread-safe).

    :meth:`open` returns ``(None, sender, body)`` for a message to take, else ``(reason, None, b"")``.
    """

    def __init__(
        self,
        key: bytes,
        max_age_s: float = 60.0,
        wall_ns: Callable[[], int] = time.time_ns,
        max_streams: int = MAX_STREAMS,
    ) -> None:
        if not max_age_s > 0:
            raise ValueError(f"max_age_s must be positive, got {max_age_s!r}")
        self._key = _check_key(key)
        self._max_age_ns = int(max_age_s * 1e9)
        self._wall_ns = wall_ns
        self._max_streams = max(1, max_streams)
        self._last: dict[bytes, int] = {}  # plane NUL sender session -> the last counter taken
        self._lock = threading.Lock()

    def __repr__(self) -> str:
        return f"Opener(key=<{KEY_LEN} bytes>, streams={len(self._last)})"

    def open(self, plane: str, data: bytes) -> tuple[SealReason | None, int | None, bytes]:
        n = len(data)
        if n < TRAILER_LEN or data[n - TRAILER_LEN : n - TRAILER_LEN + len(MARK)] != MARK:
            return "unsealed", None, b""
        view = memoryview(data)
        p = plane.encode() + b"\0"
        if not _compare_digest(_tag(self._key, p, view[: n - TAG_LEN]), view[n - TAG_LEN :]):
            return "bad_seal", None, b""
        at = n - TRAILER_LEN + len(MARK)
        stream = p + bytes(view[at : at + 9])
        counter = int.from_bytes(view[at + 9 : at + 17], "big")
        with self._lock:
            last = self._last.get(stream)
            if last is None:
                if counter < self._wall_ns() - self._max_age_ns:
                    return "stale", None, b""
                if len(self._last) >= self._max_streams:
                    del self._last[next(iter(self._last))]
            elif counter <= last:
                return "replay", None, b""
            self._last[stream] = counter
        return None, data[at], bytes(view[: n - TRAILER_LEN])


def body_of(data: bytes) -> bytes:
    """The message inside a sealed ``data``, unchecked (for tools that read captures); ``data`` if unsealed."""
    n = len(data)
    if n >= TRAILER_LEN and data[n - TRAILER_LEN : n - TRAILER_LEN + len(MARK)] == MARK:
        return data[: n - TRAILER_LEN]
    return data
