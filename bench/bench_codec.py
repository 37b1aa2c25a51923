"""Cost of the MAVLink 2 codec, per frame and per PeerReport (N = 50), in microseconds.

One JSON line per measurement: the median over batches of the time per operation.
``sign_us`` is the difference between a signed and an unsigned encode of the same
frame; ``verify_us`` is :class:`Verifier.check` accepting a fresh signed frame;
``decode_us`` is :meth:`Decoder.feed` of one frame (with ``signed``: verified).
The report lines are LOCAL_POSITION_NED + ATTITUDE + 2 plan parts a report.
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
from pymavlink.dialects.v20 import common as mavlink2

from sitl_formation.messages import PeerReport
from sitl_formation.messages.codec import Decoder, Encoder
from sitl_formation.messages.signing import Verifier

KEY = bytes(range(32))


def _median_us(op: Callable[[int], None], batch: int, batches: int) -> float:
    """Median over ``batches`` of the time per call of ``op(i)``, i running over every call."""
    per = []
    i = 0
    for _ in range(batches):
        t0 = time.perf_counter()
        for _ in range(batch):
            op(i)
            i += 1
        per.append((time.perf_counter() - t0) / batch * 1e6)
    return statistics.median(per)


def _line(bench: str, us: float, **extra: Any) -> dict[str, Any]:
    return {"bench": bench, "us_median": round(us, 2), **extra, "cores": os.cpu_count()}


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
    dec = Decoder()
    decode_us = _median_us(lambda i: dec.feed(plain_frame) and None, batch, batches)
    dec_signed = Decoder(key=KEY)
    decode_signed_us = _median_us(lambda i: dec_signed.feed(signed_frames[i]) and None, batch, batches)

    n = 50
    rep_batch, rep_batches = (20, 5) if quick else (100, 15)
    reports = [
        PeerReport.make(2, 100 * k, np.array([20.0, 0.3, 10.0, -4.0]), rng.normal(size=(n, 2)))
        for k in range(rep_batch * rep_batches)
    ]
    rep_enc, rep_dec = Encoder(2, key=KEY), Decoder(key=KEY, own_sysid=1)
    report_us = _median_us(lambda i: rep_dec.feed(rep_enc.report(reports[i])) and None, rep_batch, rep_batches)
    rep_enc_u, rep_dec_u = Encoder(2), Decoder(own_sysid=1)
    report_unsigned_us = _median_us(lambda i: rep_dec_u.feed(rep_enc_u.report(reports[i])) and None, rep_batch, rep_batches)
    frame_bytes = len(rep_enc.report(reports[0]))
    assert not rep_dec.rejected and not rep_dec_u.rejected and not dec_signed.rejected

    return [
        _line("codec_encode_frame", enc_us, message="LOCAL_POSITION_NED", signed=False),
        _line("codec_sign_frame", enc_signed_us - enc_us, message="LOCAL_POSITION_NED", note="signed minus unsigned encode"),
        _line("codec_verify_frame", verify_us, message="LOCAL_POSITION_NED"),
        _line("codec_decode_frame", decode_us, message="LOCAL_POSITION_NED", signed=False),
        _line("codec_decode_frame", decode_signed_us, message="LOCAL_POSITION_NED", signed=True),
        _line("codec_report_encode_decode", report_us, n_inputs=n, frames=4, bytes=frame_bytes, signed=True),
        _line("codec_report_encode_decode", report_unsigned_us, n_inputs=n, frames=4, signed=False),
    ]


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line))
