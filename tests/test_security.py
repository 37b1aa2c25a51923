"""Security of a live run: forged frames, hostile bytes on every receive path, the key's secrecy.

Every live test starts ``sitl-formation run`` in a process group of its own (real time,
Zenoh, 127.0.0.1) through the ``run_flight`` fixture (tests/helpers.py), waits for ``ground: start``
in its ground.log and for sim time as the flight's own ground reports it (never wall time taken
for sim time), and kills every group it started whatever happens.

Which plane path is attacked. An attacker process opens a Zenoh session of its own,
connects to the run's rendezvous (the ground's listen endpoint, from the run's registry
file in ``launch.runs_dir()``) and publishes on the run's key expressions
``sitlf/RUN/PLANE/SYSID`` with any SYSID it likes: Zenoh has no access control here, so
a put on ``v2v/1`` is the leader as far as the transport knows. That is the spoof of
test 1. (On UDP it cannot be done from another process on the host: a raw v2v or tlm
datagram is only accepted from the layout's source ports, which the live vehicles hold;
from any other port the UDP bus drops it before a decoder sees it.) The vehicles' bus
drops samples whose key ends in the vehicle's own sysid, so ``v2v/1`` reaches vehicles 2
and 3, and a MAVLink frame claiming a receiver's own sysid is refused by its decoder
(``own_sysid``). The GCS bridge is attacked over UDP, from a second socket, at the address
its telemetry comes from (what a ground station answers to).

Where refusals show: ``summary["supervisor"]["refused_by_vehicle"]`` (each vehicle's
decoder total, from its last tick-done message), ``["rejected_by_sender"]`` (the ground's
telemetry decoder, by claimed sysid and reason), ``["unknown_senders"]``,
``summary["messages"]["sim"]`` (the sim-plane JSON the ground refused, and per vehicle
the ticks it refused), ``summary["gcs"]`` (the bridge's decoder and handler errors).

The hostile-bytes test knows the fleet key (it sets ``SITL_FORMATION_KEY``) and signs with the
run's MAVLink key derived from it (``signing.run_key``): with it, it can also send frames that pass the signature and must then be refused on their values
(NaN/inf plans, NaN truth frames), and frames from an unknown sysid that are accepted and
only counted. Since every decoder is deterministic and a refused frame changes no state,
the expected counts are computed exactly, by feeding the same bytes in the same order
to local decoders with the receivers' settings.
"""

from __future__ import annotations

import contextlib
import hashlib
import json
import math
import os
import random
import secrets
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import KEY_ENV, REPO, Flight, alive

from sitl_formation.analysis.metrics import JOIN_UP_S

SYSIDS = (1, 2, 3)


# ------------------------------------------------------------------------------------ a live run


def _no_tracebacks(f: Flight) -> None:
    """No process printed a traceback or a caught handler exception (``... raised``)."""
    for log in sorted((f.out / "logs").glob("*.log")):
        text = log.read_text(errors="replace")
        assert "Traceback" not in text and " raised" not in text, f"{log.name}:\n{text[-3000:]}"


def _wingmen(summary: dict[str, Any]) -> list[dict[str, Any]]:
    return [v for v in summary["vehicles"] if v["role"] == "wingman"]


# ------------------------------------------------------------------------------------ the attacker


class Attacker:
    """A Zenoh session of its own on a live run's rendezvous: captures and publishes on the run's keys."""

    def __init__(self, flight: Flight) -> None:
        import zenoh

        from sitl_formation.transport.zenoh_bus import build_config

        self._zenoh = zenoh
        info = flight.registry()
        assert info["transport"] == "zenoh" and info["connect"], info
        self.prefix = f"sitlf/{flight.run_id}"
        self.session = zenoh.open(
            build_config(listen=("tcp/127.0.0.1:0",), connect=tuple(info["connect"]), connect_timeout_s=10.0)
        )
        self._lock = threading.Lock()
        self.captured: list[tuple[float, str, bytes]] = []  # (monotonic, "plane/sysid", payload)
        self.seen: set[str] = set()
        self._subs: list[Any] = []
        self._pubs: dict[str, Any] = {}

    def capture(self, planes: Sequence[str]) -> None:
        n = len(self.prefix) + 1

        def on_sample(sample: Any) -> None:  # a zenoh thread: copy, nothing else
            try:
                key = str(sample.key_expr)[n:]
                data = sample.payload.to_bytes()
                with self._lock:
                    self.captured.append((time.monotonic(), key, data))
                    self.seen.add(key)
            except Exception:
                pass

        for plane in planes:
            cb = self._zenoh.handlers.Callback(on_sample, indirect=False)
            self._subs.append(self.session.declare_subscriber(f"{self.prefix}/{plane}/*", cb))

    def stop_capture(self) -> list[tuple[float, str, bytes]]:
        for s in self._subs:
            s.undeclare()
        self._subs = []
        with self._lock:
            return list(self.captured)

    def wait_heard(self, keys: set[str], timeout_s: float = 20.0) -> None:
        """Until a sample of each key came in: that peer's link to us is up, and its subscriptions
        (declared on that link before any data) are known to our publishers."""
        deadline = time.monotonic() + timeout_s
        while True:
            with self._lock:
                missing = keys - self.seen
            if not missing:
                return
            assert time.monotonic() < deadline, f"never heard {sorted(missing)} (heard {sorted(self.seen)})"
            time.sleep(0.05)

    def put(self, plane: str, sysid: int, data: bytes) -> None:
        key = f"{self.prefix}/{plane}/{sysid}"
        pub = self._pubs.get(key)
        if pub is None:
            z = self._zenoh
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=z.CongestionControl.BLOCK, reliability=z.Reliability.RELIABLE
            )
        pub.put(data)

    def close(self) -> None:
        """Idempotent. Only once the flight is over: a session closed at once may drop what it still has queued."""
        subs, pubs, self._subs, self._pubs = self._subs, self._pubs, [], {}
        for s in subs:
            s.undeclare()
        for p in pubs.values():
            p.undeclare()
        self.session.close()


def _frames(bundle: bytes) -> list[bytes]:
    """The whole MAVLink 2 frames of a genuine bundle (frames back to back)."""
    i, out = 0, []
    while i + 10 <= len(bundle):
        assert bundle[i] == 0xFD
        n = 12 + bundle[i + 1] + (13 if bundle[i + 2] & 1 else 0)
        out.append(bundle[i : i + n])
        i += n
    assert i == len(bundle)
    return out


def _frames_in(bundle: bytes) -> int:
    """How many whole MAVLink 2 frames a genuine bundle holds."""
    return len(_frames(bundle))


def _frames_vehicles_read(bundle: bytes) -> int:
    """How many of a genuine bundle's frames a vehicle reads (and checks) of a peer's: ``codec.PEER_IDS``."""
    from sitl_formation.messages.codec import PEER_IDS

    return sum(f[7] | f[8] << 8 | f[9] << 16 in PEER_IDS for f in _frames(bundle))


def _mavlink_key(fleet_key: bytes, f: Flight) -> bytes:
    """The key a flight signs its MAVLink frames with: derived from the fleet key and its run id."""
    from sitl_formation.messages.signing import PURPOSE_MAVLINK, run_key

    return run_key(fleet_key, f.run_id, PURPOSE_MAVLINK)


def _monitor_snapshot(run_id: str) -> dict[str, Any]:
    r = subprocess.run(
        [sys.executable, "-m", "sitl_formation", "monitor", "--once", "--json", "--run-id", run_id],
        capture_output=True,
        text=True,
        timeout=60,
        cwd=REPO,
    )
    assert r.returncode == 0, r.stderr
    return dict(json.loads(r.stdout))


# ------------------------------------------------------------------------------------ 1. a forged leader


def test_a_leader_forged_with_the_wrong_key_moves_nobody_and_is_counted(run_flight):
    """Frames claiming the leader, 100 km away, signed with a wrong key, at 20 Hz on v2v and tlm."""
    from sitl_formation.messages.codec import Decoder, Encoder, OtherDecoded
    from sitl_formation.messages.tlog import read_tlog
    from sitl_formation.messages.types import PeerReport

    fleet_key = secrets.token_bytes(32)
    wrong_key = secrets.token_bytes(32)
    assert wrong_key != fleet_key
    f = run_flight("paper", "--clock", "realtime", "--duration", "25", "--no-twin", env={KEY_ENV: fleet_key.hex()})
    f.wait_started()
    att = Attacker(f)
    try:
        att.capture(["v2v", "tlm", "sim/tick"])
        att.wait_heard({"v2v/1", "v2v/2", "v2v/3", "tlm/1", "tlm/2", "tlm/3", "sim/tick/255"})
        att.stop_capture()
        forger = Encoder(1, 1, key=wrong_key)  # the leader's sysid and component

        def forged(t_ms: int) -> bytes:
            return forger.report(
                PeerReport.make(1, t_ms, x=[25.0, 0.0, 100_000.0, 100_000.0], u_plan=np.zeros((50, 2)))
            )

        per_message = _frames_in(forged(0))
        assert per_message == 4  # LOCAL_POSITION_NED, ATTITUDE, the plan in two parts
        sent = 0
        seconds: set[int] = set()  # the whole seconds of sim time in which the forger sent
        stop = threading.Event()
        errors: list[BaseException] = []

        def attack() -> None:
            nonlocal sent
            try:
                while not stop.wait(0.05):  # ~20 Hz
                    t_s = f.sim_time() or 0.0
                    frames = forged(int(t_s * 10.0) * 100)
                    att.put("v2v", 1, frames)
                    att.put("tlm", 1, frames)
                    seconds.add(int(t_s))
                    sent += 1
            except BaseException as e:  # noqa: BLE001 - reported by the test
                errors.append(e)

        f.wait_sim_time(4.0)
        thread = threading.Thread(target=attack, name="forger", daemon=True)
        thread.start()
        try:
            f.wait_sim_time(13.0)
            snap = _monitor_snapshot(f.run_id)  # mid-attack, what the ground sees
            f.wait_sim_time(22.0)  # into the post-join-up window (t >= 20 s) of formation_error_max_m
        finally:
            stop.set()
            thread.join(timeout=10)
        assert not errors, errors
        # the forger sent all along the window, every second of sim time from 4 s to 22 s (the counts
        # below are exact whatever the number sent: the machine's speed sets that)
        assert sent > 0 and set(range(4, 22)) <= seconds, (sent, sorted(seconds))
        # mid-attack: every wingman still follows its leader over the link, nobody is near (100 km, 100 km)
        rows = {v["sysid"]: v for v in snap["vehicles"]}
        for v in rows.values():
            assert v["alive"] and math.hypot(*v["position_m"]) < 5_000.0, v
            assert math.hypot(*v["true_position_m"]) < 5_000.0, v
        for w in (2, 3):
            assert rows[w]["mode"] == "comm" and rows[w]["formation_error_m"] < 30.0, rows[w]
            assert rows[w]["refused_v2v"] > 0, rows[w]
        assert rows[1]["rejected"].get("bad_signature", 0) > 0, rows[1]
        s = f.finish()
    finally:
        att.close()  # only now: a session closed at once may drop what it still has queued
    assert s["completed"] and s["ticks"]["issued"] == 250 and s["lost_vehicles"] == []
    for v in _wingmen(s):
        assert v["formation_error_max_m"] < 10.0, v  # a clean run: ~2-3 m
        # lost until the first report, then comm for good: the forgery moved nobody (in real time a vehicle
        # late at the start may coast a tick or two, so "comm" may come a tick or two after 0.1 s)
        changes = [(m["t_s"], m["mode"]) for m in v["mode_changes"]]
        assert changes[0] == (0.0, "lost") and [m for _, m in changes[1:]] == ["comm"], v
        assert 0.1 <= changes[1][0] <= 0.5, v
    sup = s["supervisor"]
    n = per_message * sent
    # The leader's own bus drops samples on its own key; each wingman's decoder refuses every frame it reads
    # (the plan parts; the state frames, which no vehicle reads, it passes over unchecked); the ground, every one.
    read = _frames_vehicles_read(forged(0)) * sent
    assert read == n // 2 and sup["refused_by_vehicle"] == {"1": 0, "2": read, "3": read}, (sup, sent)
    assert sup["rejected_by_sender"] == {"1": {"bad_signature": n}}, (sup, sent)
    assert sup["unknown_senders"] == {} and sup["lost_vehicles"] == []
    # and nothing of the forger reached the tlog
    dec = Decoder(_mavlink_key(fleet_key, f), max_age_s=3600.0)
    for _, frame in read_tlog(f.out / "flight.tlog"):
        for item in dec.feed(frame):
            if isinstance(item, OtherDecoded) and item.sysid == 1 and item.msg.get_type() == "LOCAL_POSITION_NED":
                assert math.hypot(item.msg.x, item.msg.y) < 5_000.0
    assert not dec.rejected, dec.rejected
    _no_tracebacks(f)


# ------------------------------------------------------------------------------------ 2. hostile bytes


N_V2V, N_TLM, N_REPLAY_V2V, N_REPLAY_TLM = 38_500, 18_500, 1_500, 1_500
N_TICK, N_DONE, N_READY, N_CTL = 4_000, 3_000, 1_500, 1_500
N_GCS = 30_000
assert N_V2V + N_TLM + N_REPLAY_V2V + N_REPLAY_TLM + N_TICK + N_DONE + N_READY + N_CTL + N_GCS == 100_000
GCS_BURST = 64
BIG = 10**400  # a JSON number no float holds
ROGUE = 77  # a sysid the scenario does not have


def _mavlink_ids() -> list[int]:
    from pymavlink.dialects.v20 import common as mavlink2

    return sorted(mavlink2.mavlink_map)


def _with_crc(frame: bytes) -> bytes:
    """``frame`` with its CRC recomputed for whatever header and payload it has (unknown ids: as it was)."""
    from pymavlink.dialects.v20 import common as mavlink2

    from sitl_formation.messages.framing import crc16_mcrf4xx

    if len(frame) < 12 or frame[0] != 0xFD:
        return frame
    end = 10 + frame[1]
    if len(frame) < end + 2:
        return frame
    cls = mavlink2.mavlink_map.get(frame[7] | frame[8] << 8 | frame[9] << 16)
    if cls is None:
        return frame
    crc = crc16_mcrf4xx(bytes((cls.crc_extra,)), crc16_mcrf4xx(frame[1:end]))
    return frame[:end] + crc.to_bytes(2, "little") + frame[end + 2 :]


class Stamps:
    """Strictly increasing signing timestamps for frames this test signs itself."""

    def __init__(self) -> None:
        from sitl_formation.messages.signing import signing_timestamp

        self.ts = signing_timestamp(time.time())

    def next(self) -> int:
        self.ts += 1
        return self.ts


def _signed(key: bytes, sysid: int, compid: int, msgid: int, payload: bytes, link_id: int, ts: int, seq: int) -> bytes:
    """A signed MAVLink 2 frame of any payload, CRC and signature right."""
    head = struct.pack("<BBBBBBBHB", 0xFD, len(payload), 1, 0, seq & 0xFF, sysid, compid, msgid & 0xFFFF, msgid >> 16)
    body = _with_crc(head + payload + b"\0\0") + bytes((link_id,)) + ts.to_bytes(6, "little")
    return body + hashlib.sha256(key + body).digest()[:6]


def _mavlink_corpus(rng: random.Random, key: bytes) -> tuple[list[bytes], list[bytes]]:
    """(bases, accepted): frames to send and mutate, all of them refused by every receiver whatever its state;
    and frames of the rogue sysid that carry the fleet key and are accepted (sent as they are, in order)."""
    from pymavlink.dialects.v20 import common as mavlink2

    from sitl_formation.messages.codec import Decoder, Encoder
    from sitl_formation.messages.types import PeerReport

    bases: list[bytes] = []
    nan, inf = math.nan, math.inf
    for s in (*SYSIDS, ROGUE):
        for enc in (Encoder(s, 1, secrets.token_bytes(32), link_id=s), Encoder(s, 1, None)):  # a wrong key; unsigned
            for x in ([25.0, 0.1, 50.0, -50.0], [25.0, 0.0, 1e5, 1e5], [nan, inf, -inf, nan], [1e30, 9.0, 1e12, 0]):
                bases.append(
                    enc.report(
                        PeerReport.make(
                            s, rng.randrange(0, 30_000, 100), x=x, u_plan=np.full((50, 2), rng.choice([0.0, nan, 1e9]))
                        )
                    )
                )
            bases += [enc.heartbeat(m) for m in (0, 1, 2, 3, 2**32 - 1)]
            bases += [enc.statustext(t) for t in (f"{s}: leader 1 -> radar", f"{s}: leader 1 -> lost", "x" * 60)]
            bases.append(enc.truth(1000, [1.0, 2.0, 3.0]))
    # The fleet key, values every receiver refuses before looking at any state: NaN/inf/absurd plan
    # headers, NaN inputs, impossible part counts, times that are not whole ms; NaN truth frames.
    check = {s: Decoder(key, own_sysid=None) for s in (*SYSIDS, ROGUE)}
    bad_headers = [
        [nan, 0, 0, 0, 50],
        [25, inf, 0, 0, 50],
        [25, 0, 1e8, 0, 50],
        [0, 0, 0, 0, 50],
        [-5, 0, 0, 0, 50],
        [25, 0, 0, 0, 0],
        [25, 0, 0, 0, 501],
        [25, 0, 0, 0, 2.5],
        [25, 0, 0, -inf, 50],
        [600, 0, 0, 0, 50],
    ]
    for s in (*SYSIDS, ROGUE):
        enc = Encoder(s, 1, key, link_id=200)  # no vehicle's stream (theirs are link_id = sysid)
        sim = Encoder(s, 200, key, link_id=200)
        frames: list[bytes] = []
        for h in bad_headers:
            data = [float(v) for v in h] + [0.0] * 53
            frames.append(enc.encode(mavlink2.MAVLink_debug_float_array_message(1_000_000, b"plan", 0 | 2 << 8, data)))
        for data, array_id, t_us in (
            ([nan] * 58, 1 | 2 << 8, 2_000_000),
            ([inf] + [0.0] * 57, 1 | 2 << 8, 2_000_000),
            ([1e9] * 58, 1 | 2 << 8, 2_000_000),
            ([25.0] + [0.0] * 57, 0, 3_000_000),
            ([25.0] + [0.0] * 57, 5 | 2 << 8, 3_000_000),
            ([25.0, 0, 0, 0, 50] + [0.0] * 53, 0 | 2 << 8, 3_000_500),
        ):
            frames.append(enc.encode(mavlink2.MAVLink_debug_float_array_message(t_us, b"plan", array_id, data)))
        for values in ([nan, 1.0], [inf] * 4, [-inf]):
            frames.append(sim.truth(1000, values))
        frames.append(sim.encode(mavlink2.MAVLink_debug_float_array_message(1000, b"truth", 0, [0.0] * 58)))
        frames.append(sim.encode(mavlink2.MAVLink_debug_float_array_message(1000, b"truth", 40, [0.0] * 58)))
        for fr in frames:
            before = sum(check[s].rejected.values())
            assert not check[s].feed(fr) and sum(check[s].rejected.values()) == before + 1
        bases += frames
    # Accepted: the rogue sysid with the fleet key, any message id, any payload (to the decoders'
    # pymavlink path), and its heartbeats (the ground counts those as an unknown sender).
    stamps, ids = Stamps(), _mavlink_ids()
    accepted: list[bytes] = []
    hb = Encoder(ROGUE, 1, key, link_id=0)
    for i in range(400):
        if i % 4 == 0:
            accepted.append(hb.heartbeat(i))
        else:
            payload = rng.randbytes(rng.randrange(1, 256))
            accepted.append(_signed(key, ROGUE, rng.choice([1, 2, 190]), rng.choice(ids), payload, 7, stamps.next(), i))
    return bases, accepted


def _mutate(rng: random.Random, bases: Sequence[bytes]) -> bytes:
    """One hostile datagram (never empty)."""
    f = bytearray(rng.choice(bases))
    r = rng.random()
    if r < 0.12:  # random bytes, some with magic bytes sprinkled in
        out = bytearray(rng.randbytes(rng.randrange(1, 300)))
        if rng.random() < 0.5:
            for _ in range(rng.randrange(1, 6)):
                out[rng.randrange(len(out))] = 0xFD
        return bytes(out)
    if r < 0.22:  # a valid frame as it is (a wrong key, unsigned, or the fleet key and a bad value)
        return bytes(f)
    if r < 0.36:  # truncated
        return bytes(f[: rng.randrange(1, len(f))])
    if r < 0.50:  # bits flipped
        for _ in range(rng.randrange(1, 5)):
            f[rng.randrange(len(f))] ^= 1 << rng.randrange(8)
        return bytes(f)
    if r < 0.66:  # payload bytes changed, CRC recomputed: it passes the framer, then the signature check
        for _ in range(rng.randrange(1, 4)):
            f[10 + rng.randrange(max(1, f[1]))] = rng.randrange(256)
        return _with_crc(bytes(f))
    if r < 0.72:  # another message id, CRC recomputed
        mid = rng.choice(_MSG_IDS)
        f[7:10] = bytes((mid & 0xFF, mid >> 8 & 0xFF, mid >> 16))
        return _with_crc(bytes(f))
    if r < 0.77:  # unknown incompat flags
        f[2] = rng.randrange(2, 256)
        return _with_crc(bytes(f))
    if r < 0.82:  # a length byte that lies
        f[1] = rng.randrange(256)
        return bytes(f)
    if r < 0.87:  # signed-flag stripped or added
        f[2] ^= 1
        return _with_crc(bytes(f))
    if r < 0.95:  # garbage around frames, several in one datagram
        parts = [rng.randbytes(rng.randrange(0, 20))]
        for _ in range(rng.randrange(1, 4)):
            parts += [rng.choice(bases), rng.randbytes(rng.randrange(0, 8))]
        return b"".join(parts) or b"\xfd"
    return bytes(
        rng.choice(
            [
                b"\xfd",
                b"\xfd" * rng.randrange(2, 400),
                b"\0" * rng.randrange(1, 400),
                b"\xfd\x09\x01" * 50,
                b"\xff" * rng.randrange(1, 64),
            ]
        )
    )


_MSG_IDS = _mavlink_ids()


def _bad_json(rng: random.Random, template: Any, mutations: Sequence[tuple[str, Any]]) -> bytes:
    """A sim-plane message the receiver must refuse: a template with one field broken, or no message at all."""
    r = rng.random()
    if r < 0.7 and isinstance(template, dict):
        key, value = rng.choice(mutations)
        msg = dict(template)
        if value is _MISSING:
            msg.pop(key, None)
        else:
            msg[key] = value
        return json.dumps(msg).encode()
    if r < 0.78:
        return rng.randbytes(rng.randrange(1, 200))  # not JSON (often not even UTF-8)
    if r < 0.86:
        return json.dumps(rng.choice([[1, 2], "tick", 42, None, 1e308, [], [template], True])).encode()
    if r < 0.9:
        return rng.choice(
            [
                b"[" * 50_000,
                b'{"a":' * 20_000,
                b"NaN",
                b"Infinity",
                b"-Infinity",
                b"1" + b"0" * 5000,
                b"\xef\xbb\xbf{}",
                b'"' + b"x" * 60_000 + b'"',
                b"{",
                b"\xff\xfe\x00{",
            ]
        )
    text = json.dumps(template)
    return text[: rng.randrange(1, len(text))].encode()  # cut short


class _Missing:
    pass


_MISSING = _Missing()
NAN, INF = math.nan, math.inf


def _tick_mutations(n_steps: int) -> list[tuple[str, Any]]:
    return [
        ("k", -1),
        ("k", "5"),
        ("k", 5.5),
        ("k", True),
        ("k", None),
        ("k", NAN),
        ("k", INF),
        ("k", BIG),
        ("k", n_steps),
        ("k", n_steps + 1000),
        ("k", 2**64),
        ("k", [5]),
        ("k", _MISSING),
        ("live", {}),
        ("live", "x"),
        ("live", None),
        ("live", [1, 2, "3"]),
        ("live", [1.0, 2, 3]),
        ("live", [True, 2, 3]),
        ("live", [[1], 2, 3]),
        ("live", [NAN]),
        ("live", _MISSING),
        ("faults", {}),
        ("faults", "x"),
        ("faults", [1]),
        ("faults", [None]),
        ("faults", [[{"action": "kill"}]]),
        ("truth", None),
        ("truth", {}),
        ("truth", "x"),
        ("truth", [[1, NAN, 0, 0, 0, True]]),
        ("truth", [[1, 25, 0, 0, BIG, True]]),
        ("truth", [[9, 25, 0, 0, 0, True]]),
        ("truth", [[1, 25, 0, 0, 0, 1]]),
        ("truth", [[1, 25, 0, 0]]),
        ("truth", [[1, 25, 0, 0, 0, True]] * 2),
        ("truth", [["1", 25, 0, 0, 0, True]]),
        ("truth", _MISSING),
    ]


def _done_mutations(n_steps: int) -> list[tuple[str, Any]]:
    return [
        ("sysid", INF),
        ("sysid", NAN),
        ("sysid", "two"),
        ("sysid", None),
        ("sysid", [2]),
        ("sysid", 99),
        ("sysid", -INF),
        ("sysid", _MISSING),
        ("k", INF),
        ("k", NAN),
        ("k", -1),
        ("k", n_steps),
        ("k", BIG),
        ("k", None),
        ("k", _MISSING),
        ("x", [NAN, 0, 0, 0]),
        ("x", [0, 0, INF]),
        ("x", [0, 0, 0, BIG]),
        ("x", "abcd"),
        ("x", None),
        ("x", _MISSING),
        ("x_next", [1, 2, 3, -INF]),
        ("x_next", [1, 2, 3, 4, 5]),
        ("x_est", [NAN] * 4),
        ("x_est", {"a": 1}),
        ("u", [INF, 0]),
        ("u", [0]),
        ("u", [BIG, 0]),
        ("u_solver", [NAN, NAN]),
        ("u_solver", [True, 0]),
        ("iterations", BIG),
        ("iterations", 2.5),
        ("iterations", "7"),
        ("iterations", NAN),
        ("iterations", None),
        ("delivered", BIG),
        ("delivered", INF),
        ("delivered", "2"),
        ("solve_time_s", NAN),
        ("solve_time_s", INF),
        ("solve_time_s", BIG),
        ("solve_time_s", "fast"),
        ("published", 1),
        ("published", "yes"),
        ("published", None),
        ("mode", "teleport"),
        ("mode", ["comm"]),
        ("mode", 1),
        ("mode", {}),
        ("mode_changes", "comm"),  # (None: a leader)
        ("mode_changes", [{"time_ms": BIG, "peer": 1, "mode": "comm"}]),
        ("mode_changes", [{"time_ms": 1.5, "peer": 1, "mode": "comm"}]),
        ("mode_changes", [{"time_ms": 100, "peer": "1", "mode": "comm"}]),
        ("mode_changes", [None]),
        ("mode_changes", [{"time_ms": 100, "peer": 1, "mode": "warp"}]),
        ("mode_changes", None),
        ("rejected", "many"),
        ("rejected", BIG),
        ("rejected", NAN),
        ("rejected", [1]),
        ("v2v", []),
        ("v2v", "x"),
        ("v2v", {"sent": "x"}),
        ("v2v", {"delivered": BIG}),
        ("v2v", {"dropped": NAN}),
        ("lockstep_timeouts", "x"),
        ("lockstep_timeouts", BIG),
        ("bad_ticks", "x"),
        ("bad_ticks", INF),
    ]


READY_MUTATIONS: list[tuple[str, Any]] = [
    ("sysid", "abc"),
    ("sysid", None),
    ("sysid", [2]),
    ("sysid", {}),
    ("sysid", NAN),
    ("sysid", INF),
    ("sysid", -INF),
    ("sysid", "1e999"),
    ("sysid", _MISSING),
]

CTL_RESTORE = {"id": "fz", "action": "restore", "from": 2, "to": 3}  # a no-op, were it taken
CTL_DEGRADE = {"id": "fz", "action": "degrade", "from": 2, "to": 3, "loss": 0.0, "latency_s": 0.0}
CTL_MUTATIONS_RESTORE: list[tuple[str, Any]] = [
    ("action", "explode"),
    ("action", ""),
    ("action", 5),
    ("action", None),
    ("action", ["kill"]),
    ("action", "STOP"),
    ("action", _MISSING),
    ("from", "2"),
    ("from", 2.5),
    ("from", True),
    ("from", [2]),
    ("to", {}),
    ("to", NAN),
    ("sysids", "all"),
    ("sysids", [1.5]),
    ("sysids", ["1"]),
    ("sysids", 5),
    ("sysids", {"1": 1}),
    ("id", [1]),
    ("id", {"x": 1}),
    ("id", [[]]),
]
CTL_MUTATIONS_DEGRADE: list[tuple[str, Any]] = [
    ("loss", -1),
    ("loss", NAN),
    ("loss", INF),
    ("loss", -INF),
    ("loss", "0.1"),
    ("loss", BIG),
    ("loss", 2.0),
    ("latency_s", -0.1),
    ("latency_s", NAN),
    ("latency_s", INF),
    ("latency_s", BIG),
    ("latency_s", 1e306),
    ("latency_s", 1e300),
    ("latency_s", "1"),
    ("latency_s", [0.1]),
]


def _gcs_corpus(rng: random.Random, scenario: Any) -> tuple[list[bytes], list[bytes]]:
    """(bases to mutate: what ground stations send; valid requests with NaN/inf or nonsense the bridge must answer)."""
    from pymavlink.dialects.v20 import common as mavlink2

    from ground.gcs import params_for
    from sitl_formation.messages.codec import Encoder

    gcs = Encoder(255, 190)
    name = params_for(scenario, 1)[0][0].encode()
    m = mavlink2
    no = 9  # not a vehicle here: as they are, the bridge ignores these; mutated, its decoder refuses them
    bases = [
        gcs.encode(m.MAVLink_param_request_list_message(no, 0)),
        gcs.encode(m.MAVLink_param_request_read_message(no, 1, name, -1)),
        gcs.encode(m.MAVLink_command_long_message(no, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, 33, 0, 0, 0, 0, 0, 0)),
        gcs.encode(m.MAVLink_command_long_message(no, 0, m.MAV_CMD_COMPONENT_ARM_DISARM, 0, 1, 21196, 0, 0, 0, 0, 0)),
        gcs.encode(m.MAVLink_mission_request_list_message(no, 1, 0)),
        gcs.encode(m.MAVLink_heartbeat_message(6, 8, 0, 0, 4, 3)),
        gcs.encode(m.MAVLink_param_set_message(no, 1, name, 1.0, 9)),
    ]
    nan, inf = math.nan, math.inf
    odd = [
        gcs.encode(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, nan, 0, 0, 0, 0, 0, 0)),
        gcs.encode(m.MAVLink_command_long_message(2, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, inf, nan, 0, 0, 0, 0, 0)),
        gcs.encode(m.MAVLink_command_long_message(1, 1, m.MAV_CMD_REQUEST_MESSAGE, 0, 1e38, 0, 0, 0, 0, 0, 0)),
        gcs.encode(m.MAVLink_command_int_message(2, 1, 0, m.MAV_CMD_REQUEST_MESSAGE, 0, 0, -inf, 0, 0, 0, 0, 0, nan)),
        gcs.encode(m.MAVLink_param_set_message(1, 1, name, nan, 9)),
        gcs.encode(m.MAVLink_param_set_message(2, 1, name, inf, 9)),
        gcs.encode(m.MAVLink_param_set_message(1, 1, b"\xff\xfe\x00junk", nan, 200)),
        gcs.encode(m.MAVLink_param_request_read_message(2, 1, b"\xff" * 16, -1)),
        gcs.encode(m.MAVLink_param_request_read_message(1, 1, b"", 32767)),
        gcs.encode(m.MAVLink_mission_request_list_message(1, 1, 255)),
        gcs.encode(m.MAVLink_command_long_message(1, 7, m.MAV_CMD_REQUEST_MESSAGE, 0, 0, 0, 0, 0, 0, 0, 0)),
    ]
    return bases, odd


GCS_HANG_S = 60.0
"""A probe the GCS bridge has not answered in this long: the bridge stopped (a hang), not a slow machine."""


def _send_gcs(
    sock: socket.socket,
    bridge: tuple[str, int],
    datagrams: Sequence[bytes],
    probe: Callable[[], bytes],
    is_answer: Callable[[bytes], bool],
) -> tuple[list[bytes], int]:
    """Send in bursts, each followed by a probe the bridge answers once it has read the burst
    (one socket, one thread: in order), so the kernel never drops any. Returns (every datagram sent, timeouts);
    stops at the first probe not answered within ``GCS_HANG_S``."""
    sent: list[bytes] = []
    sock.settimeout(0.5)
    for i in range(0, len(datagrams), GCS_BURST):
        for d in datagrams[i : i + GCS_BURST]:
            sock.sendto(d, bridge)
            sent.append(d)
        p = probe()
        sock.sendto(p, bridge)
        sent.append(p)
        deadline = time.monotonic() + GCS_HANG_S
        while True:
            try:
                data, _ = sock.recvfrom(65535)
            except TimeoutError:
                data = b""
            if data and is_answer(data):
                break
            if time.monotonic() > deadline:
                return sent, 1
    return sent, 0


def test_hostile_bytes_on_every_receive_path_are_refused_counted_and_harmless(run_flight):
    from pymavlink.dialects.v20 import common as mavlink2

    from sitl_formation.config.load import load_scenario
    from sitl_formation.launch.launcher import free_udp_base
    from sitl_formation.messages.codec import (
        PEER_IDS,
        Decoder,
        Encoder,
        HeartbeatDecoded,
        OtherDecoded,
        ReportDecoded,
        StatusDecoded,
    )
    from sitl_formation.messages.seal import body_of
    from sitl_formation.messages.tlog import read_tlog

    # The fuzz starts at 14 s of sim time and takes as long as the machine needs (8-15 s unloaded, much more on a
    # loaded one). A fixed flight it had to end inside failed whenever the machine was slow; so the flight is long
    # enough never to end first, and the test ends it (as Ctrl-C does) once the fuzz is over and counted.
    duration = 600.0
    sc = load_scenario("paper", overrides={"duration_s": duration})
    n_steps = sc.n_steps
    rng = random.Random(20_240_601)
    key = secrets.token_bytes(32)

    gcs_port = free_udp_base([1]) + 1
    station = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # where the bridge sends telemetry
    station.bind(("127.0.0.1", gcs_port))
    station.settimeout(0.5)
    fuzz_sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # a second "ground station"
    fuzz_sock.bind(("127.0.0.1", 0))
    att: Attacker | None = None
    try:
        f = run_flight(
            "paper",
            "--clock",
            "realtime",
            "--duration",
            repr(duration),
            "--no-twin",
            "--gcs",
            f"udp:127.0.0.1:{gcs_port}",
            env={KEY_ENV: key.hex()},
        )
        f.wait_started()
        pids = f.children()
        assert set(pids) == {"ground", "vehicle-1", "vehicle-2", "vehicle-3"}, pids
        # the bridge's address: where its frames come from, as a ground station learns it
        deadline = time.monotonic() + 20
        bridge = None
        while bridge is None:
            assert time.monotonic() < deadline, "no telemetry from the GCS bridge"
            with contextlib.suppress(TimeoutError):
                _, bridge = station.recvfrom(65535)
        station.close()

        att = Attacker(f)
        att.capture(["v2v", "tlm", "sim/tick", "sim/done"])
        att.wait_heard({"v2v/1", "v2v/2", "v2v/3", "tlm/1", "tlm/2", "tlm/3", "sim/tick/255", "sim/done/2"})

        # the corpus, while the formation joins up (the signing timestamps are fresh)
        key = _mavlink_key(key, f)  # from here on, the run's MAVLink key
        bases, accepted = _mavlink_corpus(rng, key)
        gcs_bases, gcs_odd = _gcs_corpus(rng, sc)
        gcs_data = [_mutate(rng, gcs_bases) for _ in range(N_GCS - 3 * len(gcs_odd))] + 3 * gcs_odd
        rng.shuffle(gcs_data)
        # The probe's answer is a COMMAND_ACK addressed to (254, 191): no mutation of the corpus (sent
        # from (255, 190); a recomputed CRC makes a valid request of a changed payload, never of a changed
        # header) can make the bridge send one.
        gcs = Encoder(254, 191)

        def probe() -> bytes:
            return gcs.encode(
                mavlink2.MAVLink_command_long_message(
                    3, 1, mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES, 0, 1, 0, 0, 0, 0, 0, 0
                )
            )

        def is_answer(data: bytes) -> bool:
            return any(
                isinstance(i, OtherDecoded)
                and i.sysid == 3
                and i.msg.get_type() == "COMMAND_ACK"
                and (i.msg.target_system, i.msg.target_component) == (254, 191)
                for i in Decoder().feed(data)
            )

        f.wait_sim_time(8.0)
        captured = att.stop_capture()
        t_fuzz = time.monotonic()
        templates = {
            k: [json.loads(body_of(d)) for t, kk, d in captured if kk.startswith(k)] for k in ("sim/tick", "sim/done")
        }
        old = [(kk, d) for t, kk, d in captured if t < t_fuzz - 1.0 and kk.split("/")[0] in ("v2v", "tlm")]
        assert templates["sim/tick"] and templates["sim/done"] and len(old) > 200, {
            k: len(v) for k, v in templates.items()
        }
        # (plane, key sysid, payload, kind): one list, sent in this order
        plan: list[tuple[str, int, bytes, str]] = []
        acc = iter(accepted)
        for _ in range(N_V2V):
            if rng.random() < 0.005:
                a = next(acc, None)
                if a is not None:
                    plan.append(("v2v", ROGUE, a, "accepted"))
                    continue
            plan.append(("v2v", rng.choice([1, 2, 3, ROGUE]), _mutate(rng, bases), "hostile"))
        for _ in range(N_TLM):
            a = next(acc, None) if rng.random() < 0.02 else None
            if a is not None:
                plan.append(("tlm", ROGUE, a, "accepted"))
            else:
                plan.append(("tlm", rng.choice([1, 2, 3, ROGUE]), _mutate(rng, bases), "hostile"))
        for plane, n in (("v2v", N_REPLAY_V2V), ("tlm", N_REPLAY_TLM)):
            pool = [x for x in old if x[0].startswith(plane + "/")]
            for _ in range(n):
                k, d = rng.choice(pool)
                plan.append((plane, int(k.split("/")[1]), d, "replay"))
        for _ in range(N_TICK):
            plan.append(
                ("sim/tick", 255, _bad_json(rng, rng.choice(templates["sim/tick"]), _tick_mutations(n_steps)), "sim")
            )
        for _ in range(N_DONE):
            plan.append(
                (
                    "sim/done",
                    rng.choice(SYSIDS),
                    _bad_json(rng, rng.choice(templates["sim/done"]), _done_mutations(n_steps)),
                    "sim",
                )
            )
        for _ in range(N_READY):
            plan.append(
                ("sim/ready", rng.choice(SYSIDS), _bad_json(rng, {"sysid": 2, "pid": 4242}, READY_MUTATIONS), "sim")
            )
        for i in range(N_CTL):
            if i % 2:
                msg = _bad_json(rng, dict(CTL_RESTORE, id=f"fz{i}"), CTL_MUTATIONS_RESTORE)
            else:
                msg = _bad_json(rng, dict(CTL_DEGRADE, id=f"fz{i}"), CTL_MUTATIONS_DEGRADE)
            plan.append(("sim/ctl", 254, msg, "sim"))
        # shuffle, but keep the accepted frames in their order (they are one signing stream each)
        order = list(range(len(plan)))
        rng.shuffle(order)
        acc_pos = sorted(i for i in order if plan[i][3] == "accepted")
        acc_iter = iter(acc_pos)
        order = [next(acc_iter) if plan[i][3] == "accepted" else i for i in order]
        plan = [plan[i] for i in order]
        assert len(plan) + N_GCS == 100_000
        # Last on each plane, after the fuzz: a plan claiming each vehicle, signed with a wrong key. A receiver
        # reads a plane in the order it was sent (one session, one link), so once it has counted these it has
        # read everything before them.
        from sitl_formation.messages.types import PeerReport

        for v in SYSIDS:
            last = Encoder(v, 1, secrets.token_bytes(32), link_id=v).report(
                PeerReport.make(v, 0, x=[25.0, 0, 0, 0], u_plan=np.zeros((50, 2)))
            )
            plan += [("v2v", v, last, "hostile"), ("tlm", v, last, "hostile")]
        f.wait_sim_time(14.0)

        # fire: the Zenoh planes from this thread, the GCS bridge from another
        gcs_result: list[Any] = []

        def fire_gcs() -> None:
            try:
                gcs_result.append(_send_gcs(fuzz_sock, bridge, gcs_data, probe, is_answer))
            except BaseException as e:  # noqa: BLE001 - reported by the test
                gcs_result.append(e)

        th = threading.Thread(target=fire_gcs, name="gcs-fuzz", daemon=True)
        th.start()
        t_fire = f.sim_time()
        assert t_fire is not None
        t0, fuzz_wall = time.monotonic(), time.time()
        for plane, sysid, data, _ in plan:
            att.put(plane, sysid, data)
        zenoh_s = time.monotonic() - t0
        th.join(timeout=60)
        fuzz_s = time.monotonic() - t0
        t_end = f.sim_time()
        assert t_end is not None and f.proc.poll() is None, "the flight ended during the fuzz"

        # every process lives on
        dead = [n for n, p in pids.items() if not alive(p)]
        assert not dead, (dead, {n: f.log(n)[-2000:] for n in dead})
        assert gcs_result and not isinstance(gcs_result[0], BaseException), gcs_result
        gcs_sent, gcs_timeouts = gcs_result[0]
        assert gcs_timeouts == 0, "the GCS bridge stopped answering during the fuzz"
        # the bridge still answers a ground station
        last = probe()
        fuzz_sock.sendto(last, bridge)
        gcs_sent.append(last)
        deadline = time.monotonic() + GCS_HANG_S
        while True:
            assert time.monotonic() < deadline, "the GCS bridge stopped answering"
            try:
                if is_answer(fuzz_sock.recvfrom(65535)[0]):
                    break
            except TimeoutError:
                pass
        # the counts, exactly: local decoders with each receiver's settings, fed what each one was sent
        local = {
            v: Decoder(key, own_sysid=v, wall_clock=lambda: fuzz_wall, only=PEER_IDS) for v in SYSIDS
        }  # as they read
        logged: list[bytes] = []
        ground = Decoder(key, own_sysid=255, wall_clock=lambda: fuzz_wall, on_frame=logged.append)
        replayed = dict.fromkeys((*SYSIDS, 255), 0)
        replayed_tlm = dict.fromkeys(SYSIDS, 0)  # of replayed[255], by the sysid the frames claim
        unknown = 0
        for plane, sysid, data, kind in plan:
            if plane == "v2v":
                for v in SYSIDS:
                    if v != sysid:  # the vehicle's bus drops its own key
                        if kind == "replay":  # refused as replays: the frames it reads (the others it passes over)
                            replayed[v] += _frames_vehicles_read(data)
                        else:
                            local[v].feed(data)
            elif plane == "tlm":
                if kind == "replay":
                    replayed[255] += _frames_in(data)
                    for fr in _frames(data):
                        replayed_tlm[fr[5]] += 1
                else:
                    items = ground.feed(data)
                    unknown += sum(isinstance(i, (ReportDecoded, HeartbeatDecoded, StatusDecoded)) for i in items)
        expected = {str(v): sum(local[v].rejected.values()) + replayed[v] for v in SYSIDS}
        expected_ground = {
            v: sum(n for (_, c), n in ground.rejected.items() if c == v) + replayed_tlm[v] for v in SYSIDS
        }
        # Until every receiver has read and counted all it was sent, as the flight itself reports (the ground's
        # snapshot: its decoder's refusals by claimed sender, each vehicle's from its latest tick-done): however
        # long the machine takes to work through the backlog. A count that never comes right is a hang here.
        deadline = time.monotonic() + 120.0
        while time.monotonic() < deadline:
            rows = {v["sysid"]: v for v in _monitor_snapshot(f.run_id)["vehicles"]}
            if all(
                rows[v]["refused_v2v"] == expected[str(v)] and sum(rows[v]["rejected"].values()) == expected_ground[v]
                for v in SYSIDS
            ):
                break
            time.sleep(1.0)
        # and the sim plane's last refusals with them; past the join-up, so that the formation error below has
        # ticks to judge (it counts only from JOIN_UP_S on), however fast the receivers caught up
        t_stop = f.wait_sim_time(max((f.sim_time() or 0.0) + 1.0, JOIN_UP_S + 5.0))
        dead = [n for n, p in pids.items() if not alive(p)]
        assert not dead, (dead, {n: f.log(n)[-2000:] for n in dead})
        os.kill(f.proc.pid, signal.SIGINT)  # as Ctrl-C: every process ends cleanly, the summary of what was flown
        rc, out = f.wait()
        assert rc == 130, out
        s = f.summary()
    finally:
        if att is not None:
            att.close()
        fuzz_sock.close()
        if station.fileno() >= 0:
            station.close()
    assert "ended with exit code" not in f.console(), f.console()
    _no_tracebacks(f)
    assert not s["completed"] and s["ticks"]["issued"] >= round(t_stop / sc.ts_s) and s["lost_vehicles"] == [], s[
        "ticks"
    ]
    for v in _wingmen(s):
        assert v["formation_error_max_m"] is not None and v["formation_error_max_m"] < 30.0, v

    sup = s["supervisor"]
    assert sup["refused_by_vehicle"] == expected
    assert min(expected.values()) > N_V2V // 2
    by_sender = sup["rejected_by_sender"]
    assert (
        sum(n for reasons in by_sender.values() for n in reasons.values())
        == sum(ground.rejected.values()) + replayed[255]
    )
    for v in SYSIDS:  # the replays were seen as such, the forgeries as forgeries
        assert by_sender[str(v)]["replay"] >= 1 and by_sender[str(v)]["bad_signature"] >= 1, by_sender[str(v)]
        assert by_sender[str(v)]["bad_value"] >= 1, by_sender[str(v)]
    assert sup["unknown_senders"] == ({str(ROGUE): unknown} if unknown else {})
    assert s["messages"]["tlm"]["frames_logged"].get(str(ROGUE), 0) == len(logged)
    # The ground reads the flood behind its sim clock: on a loaded machine the vehicles' genuine HEARTBEATs,
    # queued behind tens of thousands of hostile frames, reach its supervisor more than lost_after_s of sim
    # time late, and it counts them lost until they come through. Harmless means: nobody lost outside the
    # fuzz, every one back (the flight's own losses, above, are none); how late the ground reads is load.
    for loss in sup["lost_vehicles"]:
        assert loss["back_at_s"] is not None and t_fire <= loss["lost_at_s"] <= t_stop, (loss, t_fire, t_stop)

    sim = s["messages"]["sim"]
    assert sim["rejected"] == N_DONE + N_READY + N_CTL, sim
    # every vehicle refused every tick (the tick-done messages go to the ground only)
    assert sim.get("rejected_by_vehicle") == {str(v): N_TICK for v in SYSIDS}, sim

    g = s["gcs"]
    local_gcs = Decoder()
    for d in gcs_sent:
        local_gcs.feed(d)
    assert g["datagrams"] == len(gcs_sent), (g["datagrams"], len(gcs_sent))
    assert sum(g["rejected"].values()) == sum(local_gcs.rejected.values())
    assert g["errors"] == {}, g["errors"]
    assert sum(g["received"].values()) > 0 and sum(g["ignored"].values()) > 0

    # the tlog holds only frames that passed every check: it reads back whole and clean; the only unsigned ones
    # are the orders ground stations sent (the bridge's LOGGED kinds), from their own sysids, never a vehicle's
    from ground.gcs import LOGGED

    dec = Decoder(key, max_age_s=3600.0)
    for _, frame in read_tlog(f.out / "flight.tlog"):
        v2 = frame[0] == 0xFD
        sender, msg_id = (frame[5], frame[7] | frame[8] << 8 | frame[9] << 16) if v2 else (frame[3], frame[5])
        if sender not in SYSIDS and not (v2 and frame[2] & 1):  # unsigned, from a ground station
            assert msg_id in LOGGED, frame[:12].hex()
            continue
        for item in dec.feed(frame):
            if isinstance(item, OtherDecoded) and item.sysid in SYSIDS and item.msg.get_type() == "LOCAL_POSITION_NED":
                assert math.hypot(item.msg.x, item.msg.y) < 5_000.0
    assert not dec.rejected, dec.rejected
    print(
        f"\nfuzz: {len(plan)} zenoh messages in {zenoh_s:.1f} s, {len(gcs_sent)} GCS datagrams; "
        f"{fuzz_s:.1f} s in all; vehicles refused {expected}, the ground {sum(ground.rejected.values())} + "
        f"{replayed[255]} replays, sim {sim}"
    )


# ------------------------------------------------------------------------------------ 3, 4. a clean run


@pytest.fixture(scope="module")
def clean_run(tmp_path_factory: pytest.TempPathFactory) -> Iterator[dict[str, Any]]:
    """A clean real-time flight with the fleet key in the launcher's environment, seen while it runs."""
    key = secrets.token_bytes(32)
    f = Flight(
        tmp_path_factory.mktemp("clean") / "run",
        ["paper", "--clock", "realtime", "--duration", "6", "--no-twin"],
        {KEY_ENV: key.hex()},
    )
    try:
        f.wait_started()
        pids = {"launcher": f.proc.pid, **f.children()}
        assert set(pids) == {"launcher", "ground", "vehicle-1", "vehicle-2", "vehicle-3"}, pids
        cmdlines = {n: Path(f"/proc/{p}/cmdline").read_bytes() for n, p in pids.items()}
        entry = f"{KEY_ENV}={key.hex()}".encode()
        key_in_env = {n: entry in Path(f"/proc/{p}/environ").read_bytes().split(b"\0") for n, p in pids.items()}
        registry = json.dumps(f.registry()).encode()
        summary = f.finish()
        yield {
            "flight": f,
            "key": key,
            "cmdlines": cmdlines,
            "key_in_env": key_in_env,
            "registry": registry,
            "summary": summary,
        }
    finally:
        f.kill()


def test_the_key_is_in_no_file_and_no_command_line(clean_run):
    from sitl_formation.messages.codec import Decoder
    from sitl_formation.messages.tlog import read_tlog

    f, key = clean_run["flight"], clean_run["key"]
    needles = [key, key.hex().encode(), key.hex().upper().encode()]
    # the processes got it, through their environment only
    assert all(clean_run["key_in_env"].values()), clean_run["key_in_env"]
    for name, cmd in clean_run["cmdlines"].items():
        assert cmd and not any(n in cmd for n in needles), (name, cmd)
    assert not any(n in clean_run["registry"] for n in needles)
    # the flight was signed with the MAVLink key derived from it
    frames = [fr for _, fr in read_tlog(f.out / "flight.tlog")]
    dec = Decoder(_mavlink_key(key, f), max_age_s=3600.0)
    for fr in frames:
        dec.feed(fr)
    assert len(frames) > 500 and not dec.rejected, dec.rejected
    assert (f.out / "events.jsonl").exists() and (f.out / "summary.json").exists()
    assert sorted(p.name for p in (f.out / "logs").glob("*.log")) == [
        "ground.log",
        "vehicle-1.log",
        "vehicle-2.log",
        "vehicle-3.log",
    ]
    # and no file of the run folder holds it: tlog, logs, events.jsonl, summary.json, figures, console
    files = [p for p in f.out.rglob("*") if p.is_file()] + [f.console_path]
    for p in files:
        data = p.read_bytes()
        assert not any(n in data for n in needles), p


def test_a_clean_run_refuses_nothing(clean_run):
    """The baseline the counts of the other tests are measured against."""
    s = clean_run["summary"]
    assert s["completed"] and s["lost_vehicles"] == []
    sup = s["supervisor"]
    assert sup["rejected_by_sender"] == {} and sup["unknown_senders"] == {} and sup["lost_vehicles"] == []
    assert sup["refused_by_vehicle"] == {"1": 0, "2": 0, "3": 0}
    assert s["messages"]["sim"] == {"rejected": 0, "rejected_by_vehicle": {"1": 0, "2": 0, "3": 0}, "refused": {}}
    _no_tracebacks(clean_run["flight"])


# ------------------------------------------------------------------------------------ the defects, one by one


@pytest.fixture(scope="module")
def short_paper() -> Any:
    from sitl_formation.config.load import load_scenario

    return load_scenario("paper", overrides={"duration_s": 10.0})


def _ground(sc: Any, tmp_path: Path) -> Any:
    from ground.process import GroundConfig, GroundProcess
    from sitl_formation.host.procs import BusSpec

    return GroundProcess(GroundConfig(sc, BusSpec("udp", "unit", SYSIDS, udp_base_port=40_000), tmp_path / "out"))


def _done(sysid: int, k: int, **changes: Any) -> bytes:
    msg = {
        "sysid": sysid,
        "k": k,
        "x": [25.0, 0.0, 1.0, 2.0],
        "x_next": [25.0, 0.0, 3.0, 2.0],
        "x_est": [25.0, 0.0, 1.0, 2.0],
        "u": [0.0, 0.0],
        "u_solver": [0.0, 0.0],
        "solve_time_s": 1e-4,
        "iterations": 3,
        "mode": "comm",
        "mode_changes": [],
        "published": True,
        "delivered": 2,
        "rejected": 0,
        "v2v": {"sent": 2, "delivered": 2, "dropped": 0},
        "lockstep_timeouts": 0,
        "bad_ticks": 0,
    }
    msg.update(changes)
    return json.dumps(msg).encode()


def test_link_commands_that_would_kill_the_ground_or_the_vehicles_are_refused(short_paper, tmp_path):
    g = _ground(short_paper, tmp_path)
    bad = [
        b'{"action": "kill", "id": [1]}',  # went into a set in the tick loop: TypeError, the ground died
        b'{"action": "restore", "id": {"a": 1}}',
        b'{"action": "degrade", "latency_s": Infinity}',  # reached every vehicle: OverflowError, all died
        b'{"action": "degrade", "latency_s": 1e306}',  # finite, but its ms are not
        b'{"action": "degrade", "loss": 1' + b"0" * 400 + b"}",  # float() of it in the tick loop: OverflowError
        b'{"action": "degrade", "latency_s": 1' + b"0" * 400 + b"}",
        b'{"action": "degrade", "loss": Infinity}',
        b'{"action": "degrade", "loss": 1.5}',
    ]
    for m in bad:
        g.on_ctl(m)
    assert g.invalid_count() == len(bad) and g.queued_commands() == 0
    g.on_ctl(b'{"id": "ok", "action": "degrade", "from": 2, "to": 3, "loss": 0.5, "latency_s": 0.2}')
    assert g.queued_commands() == 1
    assert [x.latency_s for x in g.drain_ctl(0)] == [0.2]


def test_ready_and_done_messages_with_numbers_no_float_holds_are_refused_and_counted(short_paper, tmp_path):
    g = _ground(short_paper, tmp_path)
    bad_ready = [b'{"sysid": 1e999}', b'{"sysid": -Infinity}', b'{"sysid": NaN}']
    for m in bad_ready:
        g.on_ready(m)  # int(inf) raised OverflowError past the handler's except: uncounted
    bad_done = [
        b'{"sysid": 1e999, "k": 1}',
        b'{"sysid": 2, "k": 1e999}',
        _done(2, 5, iterations=BIG),  # stored, then float() of it broke the tlog write and the record at the end
        _done(2, 5, delivered=BIG),
        _done(2, 5, x=[BIG, 0, 0, 0]),  # math.isfinite(huge int) raised
        _done(2, 5, mode_changes=[{"time_ms": BIG, "peer": 1, "mode": "comm"}]),
        _done(2, 5, rejected="many"),
        _done(2, 5, v2v=[]),
        _done(2, 5, v2v={"sent": "x"}),  # broke the supervisor
        _done(2, 5, lockstep_timeouts="x"),
        _done(2, 5, bad_ticks=None),  # and the record at the end
    ]
    for m in bad_done:
        g.on_done(m)
    assert g.invalid_count() == len(bad_ready) + len(bad_done)
    assert g.taken_done() == {} and g.ready_vehicles() == set()
    g.on_done(_done(2, 5, bad_ticks=4))
    assert list(g.taken_done()) == [2]


def test_a_second_process_on_a_sysid_in_use_is_an_event_and_in_the_summary(short_paper, tmp_path, capsys):
    from sitl_formation.config.scenario import scenario_digest
    from sitl_formation.messages.sim import Ready

    g = _ground(short_paper, tmp_path)
    digest = scenario_digest(short_paper)
    g.on_ready(Ready(2, 1000, digest, "lockstep").encode())
    g.on_ready(Ready(2, 1000, digest, "lockstep").encode())  # the same process, saying it again: nothing
    assert "duplicate_sysid" not in capsys.readouterr().err
    g.on_ready(Ready(2, 2000, digest, "lockstep").encode())
    err = capsys.readouterr().err
    assert "ground: duplicate_sysid" in err and '"pids": [1000, 2000]' in err
    assert g.sup.summary()["duplicate_sysids"] and g.ready_vehicles() == {2}
    g.on_ready(b'{"sysid": 2, "pid": "x"}')  # a pid that is not one: refused and counted, never raised
    assert g.invalid_count() == 1 and g.sup.summary()["duplicate_sysids"] == {"2": [1000, 2000]}


def test_ticks_a_vehicle_cannot_use_are_refused_and_reach_the_summary(short_paper, tmp_path):
    from sitl_formation.host.procs import BusSpec
    from vehicles.process import VehicleConfig, VehicleProcess

    v = VehicleProcess(VehicleConfig(short_paper, 2, BusSpec("udp", "unit", SYSIDS, udp_base_port=40_000), None))
    live = list(SYSIDS)
    bad = [
        {"k": BIG, "live": live},  # stepped: t_ms does not fit MAVLink's uint32, the vehicle died
        {"k": 2**40, "live": live},
        {"k": short_paper.n_steps, "live": live},
        {"k": 3, "live": [1, "2"]},
        {"k": 3, "live": live, "faults": [1]},
    ]
    for m in bad:
        v.on_tick(json.dumps(m).encode())
    assert v.bad_ticks == len(bad) and not v.inbox.ticks
    v.on_tick(json.dumps({"k": short_paper.n_steps - 1, "live": live, "truth": []}).encode())
    v.on_tick(b'{"k": -1, "stop": true}')
    assert list(v.inbox.ticks) == [short_paper.n_steps - 1] and v.inbox.stop
    # the ground reports each vehicle's refused ticks (they were counted, and shown nowhere)
    g = _ground(short_paper, tmp_path)
    for s in SYSIDS:
        g.on_done(_done(s, 0, bad_ticks=s * 10))
    assert g.record().sysids == list(SYSIDS)
    assert g.vehicle_totals().bad_ticks == {"1": 10, "2": 20, "3": 30}
