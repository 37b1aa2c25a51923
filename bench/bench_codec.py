"""Cost of the MAVLink 2 codec, per frame and per PeerReport (N = 50), in microseconds.

One JSON line per measurement: the median over batches of the time per operation.
``sign_us`` is the difference between a signed and an unsigned encode of the same
frame; ``verify_us`` is :class:`Verifier.check` accepting a fresh signed frame;
``decode_us`` is :meth:`Decoder.feed` of one frame (with ``signed``: verified).
The report lines are LOCAL_POSITION_NED + ATTITUDE + 2 plan parts a report:
``codec_report_decode`` is :meth:`Decoder.feed` of one pre-encoded report bundle
(the receiver's per-peer, per-tick cost), ``codec_report_encode`` is
:meth:`Encoder.report`, ``codec_report_encode_decode`` both.

``codec_framer_garbage`` is :meth:`Decoder.feed` of 60 KB datagrams of garbage (``garbage``: all 0xFD,
the flood that once cost a Python step a byte, or random bytes), in MB/s; ``codec_framer_genuine`` of
datagrams of genuine report bundles, in MB/s, with ``only`` = none (the framer and the CRC alone) or
all (every frame decoded). Both carry ``path``: "legacy" is the framer as it was (:class:`LegacyFramer`,
kept here as the baseline), "fast" the default; they are measured in alternating batches, and the fast
line carries ``ratio`` = fast MB/s / legacy MB/s; ``rejected_per_datagram`` counts the refusals each
datagram cost (the legacy framer counted garbage once a candidate, the fast one once a datagram).

``path``: "pymavlink" is the all-pymavlink reference path
(``Decoder(pymavlink_decode=True)``, ``Encoder(pymavlink_pack=True)``), the
before; "fast" the default, the after. The two are measured in the same run, in
alternating batches (so load on the machine hits both alike), and the fast line
carries ``speedup`` = pymavlink median / fast median.
"""

from __future__ import annotations

import json
import os
import statistics
import sys
import time
from collections.abc import Callable
from typing import Any

import numpy as np

try:
    import sitl_formation  # noqa: F401
except ImportError:  # run from a checkout without installation
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from pymavlink.dialects.v20 import common as mavlink2

from sitl_formation.messages.codec import Decoded, Decoder, Encoder
from sitl_formation.messages.framing import FRAME_OVERHEAD
from sitl_formation.messages.signing import HEADER_LEN, IFLAG_SIGNED, MAGIC_V2, SIGNATURE_BLOCK_LEN, Verifier
from sitl_formation.messages.types import PeerReport

KEY = bytes(range(32))
WALL = 1_750_000_000.0


def _median_us(op: Callable[[int], None], batch: int, batches: int) -> float:
    """Median over ``batches`` of the time per call of ``op(i)``, i running over every call."""
    return _medians_us({"op": op}, batch, batches)["op"]


def _medians_us(ops: dict[str, Callable[[int], None]], batch: int, batches: int) -> dict[str, float]:
    """:func:`_median_us` of each op, their batches alternating; each op's i runs over its own calls."""
    per: dict[str, list[float]] = {name: [] for name in ops}
    for b in range(batches):
        for name, op in ops.items():
            t0 = time.perf_counter()
            for i in range(b * batch, (b + 1) * batch):
                op(i)
            per[name].append((time.perf_counter() - t0) / batch * 1e6)
    return {name: statistics.median(v) for name, v in per.items()}


def _line(bench: str, us: float, **extra: Any) -> dict[str, Any]:
    return {"bench": bench, "us_median": round(us, 2), **extra, "cores": os.cpu_count()}


def _pair(bench: str, us: dict[str, float], **extra: Any) -> list[dict[str, Any]]:
    """The before (pymavlink) and after (fast) lines of one measurement."""
    return [
        _line(bench, us["pymavlink"], path="pymavlink", **extra),
        _line(bench, us["fast"], path="fast", **extra, speedup=round(us["pymavlink"] / us["fast"], 2)),
    ]


class LegacyFramer(Decoder):
    """The decoder with the framer it had before garbage was skipped at C speed: the baseline of the
    ``codec_framer_*`` lines (its refusals were counted per candidate, by the candidate's sysid byte)."""

    def _split(self, buf: bytes, out: list[Decoded]) -> None:
        n = len(buf)
        i = 0
        counted = False  # the bytes being skipped were already counted as one rejection
        crc_ok, take, only = self._crc_ok, self._frame, self._only
        while i < n:
            j = buf.find(MAGIC_V2, i)
            if j < 0:
                if not counted:
                    self.rejected[("malformed", None)] += 1
                return
            if j > i and not counted:
                self.rejected[("malformed", None)] += 1
            counted = False
            flen = n  # unknown until the header is in
            if n - j >= HEADER_LEN:
                flags = buf[j + 2]
                if flags & ~IFLAG_SIGNED:
                    self.rejected[("malformed", buf[j + 5])] += 1
                    i, counted = j + 1, True
                    continue
                flen = FRAME_OVERHEAD + buf[j + 1] + (SIGNATURE_BLOCK_LEN if flags else 0)
            if n - j < HEADER_LEN or n - j < flen:
                if self._stream:
                    self._tail = buf[j:]
                    return
                self.rejected[("malformed", buf[j + 5] if n - j > 5 else None)] += 1
                i, counted = j + 1, True
                continue
            frame = buf[j : j + flen]
            if not crc_ok(frame):
                self.rejected[("malformed", frame[5])] += 1
                i, counted = j + 1, True
                continue
            i = j + flen
            if only is not None and (frame[7] | (frame[8] << 8) | (frame[9] << 16)) not in only:
                self.passed_over += 1  # whole and CRC-valid, and nothing here reads it
                continue
            try:
                take(frame, out)
            except Exception:
                self.rejected[("malformed", frame[5])] += 1


def _framer_pair(
    bench: str, framers: dict[str, Decoder], data: Callable[[int], bytes], batch: int, batches: int, **extra: Any
) -> list[dict[str, Any]]:
    """The legacy and fast lines of one framer measurement: MB/s of ``feed(data(i))``, alternating batches."""
    us = _medians_us({p: (lambda i, d=d: d.feed(data(i)) and None) for p, d in framers.items()}, batch, batches)
    size = sum(len(data(i)) for i in range(batch * batches)) / (batch * batches)
    mbps = {p: round(size / t, 2) for p, t in us.items()}  # bytes per microsecond = MB/s
    calls = batch * batches
    return [
        {"bench": bench, "path": p, **extra, "bytes": round(size), "mbps": mbps[p]}
        | ({"ratio": round(mbps["fast"] / mbps["legacy"], 3)} if p == "fast" else {})
        | {"rejected_per_datagram": round(sum(framers[p].rejected.values()) / calls, 3), "cores": os.cpu_count()}
        for p in ("legacy", "fast")
    ]


def framer_lines(quick: bool = False) -> list[dict[str, Any]]:
    """The framer's throughput on garbage and on genuine traffic, the fast framer against the legacy one."""
    batches = 5 if quick else 15
    rng = np.random.default_rng(1)
    lines: list[dict[str, Any]] = []
    garbage = {"0xFD": bytes((MAGIC_V2,)) * 60_000, "random": rng.bytes(60_000)}
    for name, data in garbage.items():
        batch = (2 if quick else 5) if name == "random" else 1  # the legacy framer takes tens of ms a datagram of 0xFD
        framers = {"legacy": LegacyFramer(), "fast": Decoder()}
        lines += _framer_pair("codec_framer_garbage", framers, lambda i, x=data: x, batch, batches, garbage=name)
    gbatch, gbatches = (20, 5) if quick else (50, 41)  # short batches, many: load hits both paths alike
    enc = Encoder(2)
    bundles = [  # one a call, each a tick's v2v datagram of a vehicle: its report (N = 50) and a HEARTBEAT
        enc.report(PeerReport.make(2, 100 * k, np.array([20.0, 0.3, 10.0, -4.0]), rng.normal(size=(50, 2))))
        + enc.heartbeat(1)
        for k in range(gbatch * gbatches)
    ]
    for only in ("none", "all"):
        framers = {p: c(only=() if only == "none" else None) for p, c in (("legacy", LegacyFramer), ("fast", Decoder))}
        lines += _framer_pair("codec_framer_genuine", framers, bundles.__getitem__, gbatch, gbatches, only=only)
        assert not any(d.rejected for d in framers.values())
    return lines


def run(quick: bool = False) -> list[dict[str, Any]]:
    batch, batches = (50, 5) if quick else (500, 15)
    total = batch * batches
    rng = np.random.default_rng(0)

    def lpn(i: int) -> Any:
        return mavlink2.MAVLink_local_position_ned_message(i, 1.0, 2.0, 0.0, 3.0, 4.0, 0.0)

    plain, signed = Encoder(2), Encoder(2, key=KEY)
    enc_us = _median_us(lambda i: plain.encode(lpn(i)), batch, batches)
    enc_signed_us = _median_us(lambda i: signed.encode(lpn(i)), batch, batches)

    fresh = Encoder(3, key=KEY)
    signed_frames = [fresh.encode(lpn(i)) for i in range(total)]
    verifier = Verifier(KEY)
    verify_us = _median_us(lambda i: verifier.check(signed_frames[i]) and None, batch, batches)

    plain_frame = plain.encode(lpn(0))
    dec = {path: Decoder(pymavlink_decode=path == "pymavlink") for path in ("pymavlink", "fast")}
    decode_us = _medians_us(
        {path: (lambda i, d=d: d.feed(plain_frame) and None) for path, d in dec.items()}, batch, batches
    )
    dec_signed = {path: Decoder(key=KEY, pymavlink_decode=path == "pymavlink") for path in ("pymavlink", "fast")}
    decode_signed_us = _medians_us(
        {path: (lambda i, d=d: d.feed(signed_frames[i]) and None) for path, d in dec_signed.items()}, batch, batches
    )

    n = 50
    rep_batch, rep_batches = (20, 5) if quick else (100, 15)
    reports = [
        PeerReport.make(2, 100 * k, np.array([20.0, 0.3, 10.0, -4.0]), rng.normal(size=(n, 2)))
        for k in range(rep_batch * rep_batches)
    ]
    lines: list[dict[str, Any]] = [
        _line("codec_encode_frame", enc_us, message="LOCAL_POSITION_NED", signed=False),
        _line(
            "codec_sign_frame",
            enc_signed_us - enc_us,
            message="LOCAL_POSITION_NED",
            note="signed minus unsigned encode",
        ),
        _line("codec_verify_frame", verify_us, message="LOCAL_POSITION_NED"),
        *_pair("codec_decode_frame", decode_us, message="LOCAL_POSITION_NED", signed=False),
        *_pair("codec_decode_frame", decode_signed_us, message="LOCAL_POSITION_NED", signed=True),
    ]
    decoders: list[Decoder] = [*dec.values(), *dec_signed.values()]
    for key in (KEY, None):
        paths = ("pymavlink", "fast")
        # Decode: every path's decoder is fed the same bundles, encoded beforehand (signed
        # ones are fresh to each decoder: each keeps its own replay state).
        bundle_enc = Encoder(2, key=key, wall_clock=lambda: WALL)
        bundles = [bundle_enc.report(r) for r in reports]
        rep_dec = {
            p: Decoder(key=key, own_sysid=1, wall_clock=lambda: WALL, pymavlink_decode=p == "pymavlink") for p in paths
        }
        us = _medians_us(
            {p: (lambda i, d=d, b=bundles: d.feed(b[i]) and None) for p, d in rep_dec.items()}, rep_batch, rep_batches
        )
        lines += _pair("codec_report_decode", us, n_inputs=n, frames=4, bytes=len(bundles[0]), signed=key is not None)
        rep_enc = {p: Encoder(2, key=key, pymavlink_pack=p == "pymavlink") for p in paths}
        us = _medians_us(
            {p: (lambda i, e=e: e.report(reports[i]) and None) for p, e in rep_enc.items()}, rep_batch, rep_batches
        )
        lines += _pair("codec_report_encode", us, n_inputs=n, frames=4, signed=key is not None)
        # Encode then decode, as before this split (one encoder and decoder pair a path).
        pairs = {
            p: (
                Encoder(2, key=key, pymavlink_pack=p == "pymavlink"),
                Decoder(key=key, own_sysid=1, pymavlink_decode=p == "pymavlink"),
            )
            for p in paths
        }
        us = _medians_us(
            {p: (lambda i, e=e, d=d: d.feed(e.report(reports[i])) and None) for p, (e, d) in pairs.items()},
            rep_batch,
            rep_batches,
        )
        lines += _pair("codec_report_encode_decode", us, n_inputs=n, frames=4, signed=key is not None)
        decoders += [*rep_dec.values(), *(d for _, d in pairs.values())]
    assert not any(d.rejected for d in decoders)
    return lines + framer_lines(quick)


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line))
