"""MAVLink 2 codec: typed values <-> bytes, over pymavlink's generated common dialect.

Pure bytes in, bytes out: no sockets, no threads, no ``pymavlink.mavutil`` (it
sets environment variables and global dialect state at import). This is the only
module that sees pymavlink message objects; callers get :class:`PeerReport` and
the small ``*Decoded`` dataclasses (``OtherDecoded`` hands the pymavlink object
of any other message to the boundary code that translates it).

What a :class:`PeerReport` becomes on the wire (frames: x north, y east, psi
clockwise from north, as in :mod:`sitl_formation.model`)::

    LOCAL_POSITION_NED  time_boot_ms = sim time; x, y, z = 0; vx = V cos psi, vy = V sin psi, vz = 0
    ATTITUDE            time_boot_ms; roll = atan(u2_0 / g) (bank of the first planned input),
                        pitch = 0, yaw = psi wrapped to (-pi, pi], rates 0
    DEBUG_FLOAT_ARRAY   name "plan", time_usec = sim time in us, one frame per part p:
                        floats F = [V, psi, x, y, N, u_0_1, u_0_2, ..., u_{N-1}_2] (float32),
                        part p carries F[58p : 58p + 58] zero-padded,
                        array_id = p | (n_parts << 8)

The receiver rebuilds the report from the plan alone, bit-exactly: the float32
estimate travels in it; the first two frames are for ground stations and logs.

Decoding checks each frame in order and stops at the first failure, counting it
in ``Decoder.rejected[(reason, sysid)]``; a frame that fails changes nothing:

    malformed   not a whole MAVLink 2 frame, bad CRC, unknown message id, unknown incompat flag
    own_sysid   the frame claims the decoder's own sysid
    unsigned / bad_signature / replay / stale   (with a key; see :mod:`.signing`)
    bad_value   a plan part with NaN/inf or absurd values (see the ``*_MAX`` limits),
                inconsistent part counts or padding, or a duplicate part that differs
    stale       also: a plan part for a sim time at or before the sender's last delivered report
"""

from __future__ import annotations

import math
import time
from collections import Counter
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any, Literal

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from .signing import (
    CRC_LEN,
    HEADER_LEN,
    IFLAG_SIGNED,
    KEY_LEN,
    MAGIC_V2,
    SIGNATURE_BLOCK_LEN,
    Verifier,
    signing_timestamp,
)
from .types import PeerReport

Reason = Literal["bad_signature", "unsigned", "replay", "stale", "malformed", "bad_value", "own_sysid"]
"""Why the :class:`Decoder` refused a frame (the keys of ``Decoder.rejected`` pair it with a sysid)."""

G_MPS2 = 9.81
"""Gravity used for the bank angle roll = atan(u2 / g) in ATTITUDE."""
EARTH_RADIUS_M = 6_371_000.0
"""Mean Earth radius of the flat-earth conversion (the sphere PX4's map projection uses)."""

PLAN_NAME = "plan"
PLAN_FLOATS_PER_PART = 58
"""DEBUG_FLOAT_ARRAY carries 58 floats a frame."""
PLAN_HEADER_FLOATS = 5
"""[V, psi, x, y, N] before the inputs."""
N_MAX = 500
"""Longest plan (inputs) a report may carry."""

V_MAX_MPS = 500.0
PSI_MAX_RAD = 4.0
POS_MAX_M = 1e7
U_MAX = 1e3
"""Receiver-side limits: a report with 0 < V < V_MAX, |psi| <= PSI_MAX, |x|, |y| <= POS_MAX, |u| <= U_MAX."""

MAX_PENDING_PLANS = 4

TRUTH_NAME = "truth"
TRUTH_MAX_VALUES = 29
"""A simulator's true-state frame: DEBUG_FLOAT_ARRAY "truth", time_usec = sim time, array_id = the
number of values; each float64 value travels as a (hi, lo) float32 pair (hi = float32(v), lo =
float32(v - hi)), so hi + lo recovers it to about 1e-14 relative: 29 values fit in 58 floats."""
"""Partial plans kept per sender; a newer one evicts the oldest."""

_FRAME_OVERHEAD = HEADER_LEN + CRC_LEN


def plan_parts(n_inputs: int) -> int:
    """How many DEBUG_FLOAT_ARRAY parts carry a plan of ``n_inputs`` inputs."""
    return -(-(PLAN_HEADER_FLOATS + 2 * n_inputs) // PLAN_FLOATS_PER_PART)


PARTS_MAX = plan_parts(N_MAX)


# --------------------------------------------------------------------------- georeference


def local_to_global(x_north_m: float, y_east_m: float, home_lat_deg: float, home_lon_deg: float) -> tuple[float, float]:
    """(lat_deg, lon_deg) of the local point (x north, y east) metres from home.

    Flat earth (local tangent plane at home) on a sphere of radius
    :data:`EARTH_RADIUS_M`: ``lat = lat0 + x / R``, ``lon = lon0 + y / (R cos lat0)``
    (radians). Good to well under a metre within a few km of home, which is what a
    ground-station map needs. Longitude is wrapped to [-180, 180).
    """
    _check_home(home_lat_deg, home_lon_deg)
    lat = home_lat_deg + math.degrees(x_north_m / EARTH_RADIUS_M)
    lon = home_lon_deg + math.degrees(y_east_m / (EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg))))
    return lat, (lon + 180.0) % 360.0 - 180.0


def global_to_local(lat_deg: float, lon_deg: float, home_lat_deg: float, home_lon_deg: float) -> tuple[float, float]:
    """(x_north_m, y_east_m) of (lat, lon) from home: the inverse of :func:`local_to_global`."""
    _check_home(home_lat_deg, home_lon_deg)
    dlon = (lon_deg - home_lon_deg + 180.0) % 360.0 - 180.0
    x = math.radians(lat_deg - home_lat_deg) * EARTH_RADIUS_M
    y = math.radians(dlon) * EARTH_RADIUS_M * math.cos(math.radians(home_lat_deg))
    return x, y


def _check_home(home_lat_deg: float, home_lon_deg: float) -> None:
    if not (math.isfinite(home_lat_deg) and abs(home_lat_deg) <= 89.0):
        raise ValueError(f"home latitude {home_lat_deg!r} deg: must be finite and within +-89 deg for a flat-earth frame")
    if not (math.isfinite(home_lon_deg) and abs(home_lon_deg) <= 180.0):
        raise ValueError(f"home longitude {home_lon_deg!r} deg: must be finite and within +-180 deg")


def _wrap_pi(a: float) -> float:
    """``a`` wrapped to (-pi, pi]."""
    w = math.remainder(a, 2.0 * math.pi)
    return math.pi if w == -math.pi else w


# --------------------------------------------------------------------------- encoder


class Encoder:
    """Builds the MAVLink 2 frames one component (``sysid``, ``compid``) sends.

    With a ``key`` every frame is signed on ``link_id``, with a wall-clock
    timestamp (``wall_clock`` in Unix seconds, injected for tests) that is
    strictly increasing per encoder. Receivers keep one timestamp per (sysid,
    compid, link_id) stream, so two encoders that share those three would reject
    each other's frames as replays: use one encoder per stream.
    """

    def __init__(
        self,
        sysid: int,
        compid: int = 1,
        key: bytes | None = None,
        link_id: int = 0,
        *,
        wall_clock: Callable[[], float] = time.time,
    ) -> None:
        for name, value, low in (("sysid", sysid, 1), ("compid", compid, 0), ("link_id", link_id, 0)):
            if not low <= value <= 255:
                raise ValueError(f"{name} must be in {low}..255, got {value!r}")
        if key is not None and len(key) != KEY_LEN:
            raise ValueError(f"a signing key must be {KEY_LEN} bytes")
        self.sysid = sysid
        self.compid = compid
        self._wall_clock = wall_clock
        # The v20 dialect module packs MAVLink 2 (its WIRE_PROTOCOL_VERSION is "2.0");
        # nothing is read from or written to the environment.
        self._mav = mavlink2.MAVLink(None, srcSystem=sysid, srcComponent=compid)
        if key is not None:
            self._mav.signing.secret_key = bytes(key)
            self._mav.signing.link_id = link_id
            self._mav.signing.sign_outgoing = True

    def __repr__(self) -> str:
        signed = "signed" if self._mav.signing.sign_outgoing else "unsigned"
        return f"Encoder(sysid={self.sysid}, compid={self.compid}, {signed})"

    def encode(self, msg: Any) -> bytes:
        """The frame of any pymavlink message object, with this encoder's ids, sequence and signature."""
        mav = self._mav
        if mav.signing.sign_outgoing:
            # pymavlink signs with signing.timestamp and then adds 1: keep it at
            # least the wall clock, and never let it go back.
            mav.signing.timestamp = max(mav.signing.timestamp, signing_timestamp(self._wall_clock()))
        frame = bytes(msg.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        return frame

    def report(self, r: PeerReport) -> bytes:
        """LOCAL_POSITION_NED, ATTITUDE and the plan's DEBUG_FLOAT_ARRAY parts of ``r``, concatenated."""
        x = np.asarray(r.x, dtype=np.float32)
        u = np.asarray(r.u_plan, dtype=np.float32)
        if x.shape != (4,):
            raise ValueError(f"PeerReport.x must have shape (4,), got {x.shape}")
        if u.ndim != 2 or u.shape[1] != 2 or not 1 <= u.shape[0] <= N_MAX:
            raise ValueError(f"PeerReport.u_plan must have shape (N, 2) with 1 <= N <= {N_MAX}, got {u.shape}")
        time_ms = _uint32("PeerReport.time_ms", r.time_ms)
        v, psi, px, py = (float(c) for c in x)
        n = u.shape[0]
        # Non-finite values are sent as they are (NaN); receivers refuse such reports.
        finite = math.isfinite(psi)
        vx, vy = (v * math.cos(psi), v * math.sin(psi)) if finite else (math.nan, math.nan)
        yaw = _wrap_pi(psi) if finite else math.nan
        out = [
            self.encode(mavlink2.MAVLink_local_position_ned_message(time_ms, px, py, 0.0, vx, vy, 0.0)),
            self.encode(mavlink2.MAVLink_attitude_message(time_ms, math.atan(float(u[0, 1]) / G_MPS2), 0.0, yaw, 0.0, 0.0, 0.0)),
        ]
        parts = plan_parts(n)
        floats = np.zeros(parts * PLAN_FLOATS_PER_PART, dtype=np.float32)
        floats[:4] = x
        floats[4] = n
        floats[PLAN_HEADER_FLOATS : PLAN_HEADER_FLOATS + 2 * n] = u.ravel()
        name = PLAN_NAME.encode("ascii")
        for p in range(parts):
            data = floats[p * PLAN_FLOATS_PER_PART : (p + 1) * PLAN_FLOATS_PER_PART].tolist()
            out.append(self.encode(mavlink2.MAVLink_debug_float_array_message(time_ms * 1000, name, p | (parts << 8), data)))
        return b"".join(out)

    def truth(self, time_ms: int, values: Sequence[float]) -> bytes:
        """A true-state frame (see :data:`TRUTH_NAME`): float64 ``values`` at sim time ``time_ms``."""
        if not 1 <= len(values) <= TRUTH_MAX_VALUES:
            raise ValueError(f"a truth frame carries 1..{TRUTH_MAX_VALUES} values, got {len(values)}")
        floats: list[float] = []
        for v in values:
            hi = np.float32(v)
            floats += [float(hi), float(np.float32(float(v) - float(hi)))]
        floats += [0.0] * (2 * TRUTH_MAX_VALUES - len(floats))
        msg = mavlink2.MAVLink_debug_float_array_message(
            _uint64("time_ms", time_ms) * 1000, TRUTH_NAME.encode(), len(values), floats
        )
        return self.encode(msg)

    def heartbeat(self, mode_code: int) -> bytes:
        """HEARTBEAT of an armed, guided fixed-wing in custom mode ``mode_code``."""
        base_mode = (
            mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
            | mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
            | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
        )
        return self.encode(
            mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_FIXED_WING,
                mavlink2.MAV_AUTOPILOT_GENERIC,
                base_mode,
                _uint32("mode_code", mode_code),
                mavlink2.MAV_STATE_ACTIVE,
                3,
            )
        )

    def statustext(self, text: str, severity: int = mavlink2.MAV_SEVERITY_NOTICE) -> bytes:
        """STATUSTEXT of ``text``, ASCII (others become '?') and cut to the field's 50 characters."""
        if not 0 <= severity <= 7:
            raise ValueError(f"severity must be a MAV_SEVERITY (0..7), got {severity!r}")
        raw = text.encode("ascii", errors="replace")[:50]
        return self.encode(mavlink2.MAVLink_statustext_message(severity, raw, 0, 0))

    def global_position(
        self,
        time_ms: int,
        x_north_m: float,
        y_east_m: float,
        alt_m: float,
        vx: float,
        vy: float,
        psi: float,
        home_lat_deg: float,
        home_lon_deg: float,
        home_alt_m: float,
    ) -> bytes:
        """GLOBAL_POSITION_INT of a local state, georeferenced to home by :func:`local_to_global`.

        ``alt_m`` is the height above home (relative_alt); alt (MSL) is
        ``home_alt_m + alt_m``. ``vx``, ``vy`` are north / east m/s, ``psi`` the
        heading (rad, clockwise from north).
        """
        values = {"x_north_m": x_north_m, "y_east_m": y_east_m, "alt_m": alt_m, "vx": vx, "vy": vy, "psi": psi, "home_alt_m": home_alt_m}
        for name, value in values.items():
            if not math.isfinite(value):
                raise ValueError(f"global_position: {name} must be finite, got {value!r}")
        lat, lon = local_to_global(x_north_m, y_east_m, home_lat_deg, home_lon_deg)
        hdg_cdeg = round(math.degrees(psi) * 100.0) % 36000
        return self.encode(
            mavlink2.MAVLink_global_position_int_message(
                _uint32("time_ms", time_ms),
                round(lat * 1e7),
                round(lon * 1e7),
                _clip(round((home_alt_m + alt_m) * 1000.0), -(2**31), 2**31 - 1),
                _clip(round(alt_m * 1000.0), -(2**31), 2**31 - 1),
                _clip(round(vx * 100.0), -(2**15), 2**15 - 1),
                _clip(round(vy * 100.0), -(2**15), 2**15 - 1),
                0,
                hdg_cdeg,
            )
        )


def _uint64(name: str, value: int) -> int:
    v = int(value)
    if not 0 <= v < 2**64 // 1000:
        raise ValueError(f"{name} must fit a uint64 in microseconds, got {value!r}")
    return v


def _uint32(name: str, value: int) -> int:
    if not 0 <= value < 2**32:
        raise ValueError(f"{name} must fit a uint32 (0 .. 2^32-1), got {value!r}")
    return int(value)


def _clip(v: int, low: int, high: int) -> int:
    return max(low, min(high, v))


# --------------------------------------------------------------------------- decoded values


@dataclass(frozen=True)
class ReportDecoded:
    """A whole :class:`PeerReport` (all plan parts of one sender and sim time arrived)."""

    report: PeerReport


@dataclass(frozen=True)
class HeartbeatDecoded:
    sysid: int
    compid: int
    mode_code: int
    """HEARTBEAT.custom_mode."""
    mav_type: int


@dataclass(frozen=True)
class StatusDecoded:
    sysid: int
    text: str
    severity: int


@dataclass(frozen=True)
class TruthDecoded:
    """A simulator's true-state frame: float64 ``values`` (see :meth:`Encoder.truth`) at ``time_ms``."""

    sysid: int
    compid: int
    time_ms: int
    values: tuple[float, ...]


@dataclass(frozen=True)
class OtherDecoded:
    """Any other valid message; ``msg`` is the pymavlink object, for the boundary to translate."""

    sysid: int
    compid: int
    msg: Any


Decoded = ReportDecoded | HeartbeatDecoded | StatusDecoded | TruthDecoded | OtherDecoded


# --------------------------------------------------------------------------- plan assembly


@dataclass
class _Plan:
    n_parts: int
    parts: dict[int, list[float]]
    n_inputs: int | None
    """N, known once part 0 is in."""


class _PlanAssembler:
    """Collects DEBUG_FLOAT_ARRAY "plan" parts per (sysid, time_usec) into reports.

    :meth:`offer` either refuses a part (returning the reason, changing nothing)
    or takes it. Parts may come in any order and more than once; a sender keeps
    at most ``max_pending`` partial plans (a newer one evicts the oldest); a
    delivered report evicts its sender's partial plans of that time and earlier,
    and later parts of those times are refused as stale.
    """

    def __init__(self, max_pending: int) -> None:
        self._max_pending = max_pending
        self._pending: dict[int, dict[int, _Plan]] = {}
        self._delivered: dict[int, int] = {}

    def pending(self) -> int:
        return sum(len(plans) for plans in self._pending.values())

    def offer(self, sysid: int, time_usec: int, array_id: int, data: Sequence[float]) -> tuple[Reason | None, PeerReport | None]:
        p, n = array_id & 0xFF, array_id >> 8
        if not (1 <= n <= PARTS_MAX and p < n) or len(data) != PLAN_FLOATS_PER_PART or time_usec % 1000:
            return "bad_value", None
        last = self._delivered.get(sysid)
        if last is not None and time_usec <= last:
            return "stale", None
        values = list(data)
        vals = np.asarray(values, dtype=np.float64)
        if not np.isfinite(vals).all():
            return "bad_value", None
        n_inputs: int | None = None
        if p == 0:
            v, psi, px, py, nf = (float(c) for c in vals[:PLAN_HEADER_FLOATS])
            if not (0.0 < v < V_MAX_MPS and abs(psi) <= PSI_MAX_RAD and abs(px) <= POS_MAX_M and abs(py) <= POS_MAX_M):
                return "bad_value", None
            if nf != int(nf) or not 1 <= nf <= N_MAX or plan_parts(int(nf)) != n:
                return "bad_value", None
            n_inputs = int(nf)
            inputs = vals[PLAN_HEADER_FLOATS:]
        else:
            inputs = vals
        if inputs.size and float(np.abs(inputs).max()) > U_MAX:
            return "bad_value", None

        plans = self._pending.get(sysid, {})
        plan = plans.get(time_usec)
        if plan is not None:
            if plan.n_parts != n:
                return "bad_value", None
            old = plan.parts.get(p)
            if old is not None:
                return (None, None) if old == values else ("bad_value", None)
            if plan.n_inputs is not None:
                n_inputs = plan.n_inputs
        # The last part's padding must be zero; check it as soon as N and that part are both known.
        last_part = values if p == n - 1 else (plan.parts.get(n - 1) if plan is not None else None)
        if n_inputs is not None and last_part is not None:
            used = PLAN_HEADER_FLOATS + 2 * n_inputs - PLAN_FLOATS_PER_PART * (n - 1)
            if any(f != 0.0 for f in last_part[used:]):
                return "bad_value", None
        evict: int | None = None
        if plan is None and len(plans) >= self._max_pending:
            evict = min(plans)
            if time_usec < evict:
                return "stale", None

        # Every check passed: change state.
        if evict is not None:
            del plans[evict]
        if plan is None:
            plan = _Plan(n_parts=n, parts={}, n_inputs=None)
            plans[time_usec] = plan
            self._pending[sysid] = plans
        plan.parts[p] = values
        if p == 0:
            plan.n_inputs = n_inputs
        if len(plan.parts) < n or plan.n_inputs is None:
            return None, None
        for t in [t for t in plans if t <= time_usec]:
            del plans[t]
        if not plans:
            del self._pending[sysid]
        self._delivered[sysid] = time_usec
        floats = np.array([f for q in range(n) for f in plan.parts[q]], dtype=np.float64)
        nu = plan.n_inputs
        report = PeerReport.make(
            sysid,
            time_usec // 1000,
            floats[:4],
            floats[PLAN_HEADER_FLOATS : PLAN_HEADER_FLOATS + 2 * nu].reshape(nu, 2),
        )
        return None, report


# --------------------------------------------------------------------------- decoder


class Decoder:
    """Turns received bytes into :data:`Decoded` values; never raises on any bytes.

    ``key``: verify MAVLink 2 signatures with it (:class:`.signing.Verifier`,
    ``max_age_s`` and ``wall_clock`` are passed to it); None accepts signed and
    unsigned frames unchecked. ``own_sysid``: frames claiming it are refused.
    ``stream``: False (default) if each :meth:`feed` is whole datagrams (Zenoh,
    UDP), so bytes left over at the end are garbage; True for a byte stream
    (serial, TCP), where a frame cut at the end of one call is completed by the
    next. Refusals are counted in :attr:`rejected` by (reason, sysid); sysid is
    None for bytes that do not even look like a frame. ``on_frame`` is called
    with the raw bytes of every frame that passed all checks (e.g. to log it).
    """

    def __init__(
        self,
        key: bytes | None = None,
        own_sysid: int | None = None,
        *,
        stream: bool = False,
        max_age_s: float = 60.0,
        wall_clock: Callable[[], float] = time.time,
        max_pending_plans: int = MAX_PENDING_PLANS,
        on_frame: Callable[[bytes], None] | None = None,
    ) -> None:
        self.rejected: Counter[tuple[Reason, int | None]] = Counter()
        self.on_frame = on_frame
        self.own_sysid = own_sysid
        self._stream = stream
        self._verifier = Verifier(key, max_age_s=max_age_s, wall_clock=wall_clock) if key is not None else None
        # pymavlink's parser with its own signing off (no secret_key): we verify.
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self._plans = _PlanAssembler(max_pending_plans)
        self._tail = b""

    def __repr__(self) -> str:
        key = "key=<set>" if self._verifier is not None else "key=None"
        return f"Decoder({key}, own_sysid={self.own_sysid}, rejected={sum(self.rejected.values())})"

    @property
    def pending_plans(self) -> int:
        """Partial plans waiting for parts."""
        return self._plans.pending()

    def feed(self, data: bytes | bytearray | memoryview) -> list[Decoded]:
        """The values decoded from ``data`` (after any bytes kept from the last call in stream mode)."""
        out: list[Decoded] = []
        buf = self._tail + bytes(memoryview(data))  # memoryview: a non-bytes argument is a TypeError, not bytes(n)
        self._tail = b""
        try:
            self._split(buf, out)
        except Exception:  # a bug of ours must not take a receiver down: count it, keep what was decoded
            self.rejected[("malformed", None)] += 1
        return out

    # Framing is done here rather than by pymavlink's parse_buffer, because under
    # garbage its parser is wrong twice over: a stray 0xFD and a length byte make
    # it swallow that many following bytes (genuine frames included) when the
    # "frame" fails its CRC, and it keeps a partial "frame" across calls, so a
    # stray header at the end of one datagram eats the frames of the next. Here a
    # candidate that fails (bad CRC, unknown id, bad flags, or cut short in a
    # datagram) costs one byte: the search resumes just after its magic byte, so
    # no genuine frame behind garbage is lost. The CRC is checked here too, with
    # the message's CRC_EXTRA, which also makes pymavlink's MAV_IGNORE_CRC
    # environment switch irrelevant.
    def _split(self, buf: bytes, out: list[Decoded]) -> None:
        n = len(buf)
        i = 0
        counted = False  # the bytes being skipped were already counted as one rejection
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
                flen = _FRAME_OVERHEAD + buf[j + 1] + (SIGNATURE_BLOCK_LEN if flags & IFLAG_SIGNED else 0)
            if n - j < HEADER_LEN or n - j < flen:
                if self._stream:
                    self._tail = buf[j:]
                    return
                self.rejected[("malformed", buf[j + 5] if n - j > 5 else None)] += 1
                i, counted = j + 1, True
                continue
            frame = buf[j : j + flen]
            if not _crc_ok(frame):
                self.rejected[("malformed", frame[5])] += 1
                i, counted = j + 1, True
                continue
            try:
                self._frame(frame, out)
            except Exception:
                self.rejected[("malformed", frame[5])] += 1
            i = j + flen

    def _frame(self, frame: bytes, out: list[Decoded]) -> None:
        """Check and take one whole, CRC-valid frame."""
        sysid, compid = frame[5], frame[6]
        if self.own_sysid is not None and sysid == self.own_sysid:
            self.rejected[("own_sysid", sysid)] += 1
            return
        stamp = None
        if self._verifier is not None:
            reason, stamp = self._verifier.inspect(frame)
            if reason is not None:
                self.rejected[(reason, sysid)] += 1
                return
        # decode() of one whole frame: the framing above replaces parse_buffer, so
        # robust_parsing (set anyway) has nothing left to do; errors are caught here.
        try:
            msg = self._mav.decode(bytearray(frame))
        except Exception:  # MAVError, or anything else a generated constructor raises
            self.rejected[("malformed", sysid)] += 1
            return
        item: Decoded | None
        msg_id = msg.get_msgId()
        if msg_id == mavlink2.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY and msg.name == PLAN_NAME:
            why, report = self._plans.offer(sysid, int(msg.time_usec), int(msg.array_id), msg.data)
            if why is not None:
                self.rejected[(why, sysid)] += 1
                return
            item = ReportDecoded(report) if report is not None else None
        elif msg_id == mavlink2.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY and msg.name == TRUTH_NAME:
            n = int(msg.array_id)
            data = list(msg.data) + [0.0] * (2 * TRUTH_MAX_VALUES - len(msg.data))
            if not 1 <= n <= TRUTH_MAX_VALUES or not all(math.isfinite(v) for v in data[: 2 * n]):
                self.rejected[("bad_value", sysid)] += 1
                return
            values = tuple(float(np.float64(data[2 * i]) + np.float64(data[2 * i + 1])) for i in range(n))
            item = TruthDecoded(sysid, compid, int(msg.time_usec) // 1000, values)
        elif msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            item = HeartbeatDecoded(sysid, compid, int(msg.custom_mode), int(msg.type))
        elif msg_id == mavlink2.MAVLINK_MSG_ID_STATUSTEXT:
            item = StatusDecoded(sysid, str(msg.text), int(msg.severity))
        else:
            item = OtherDecoded(sysid, compid, msg)
        if stamp is not None and self._verifier is not None:
            self._verifier.commit(stamp)
        if self.on_frame is not None:
            self.on_frame(frame)
        if item is not None:
            out.append(item)


def _crc_ok(frame: bytes) -> bool:
    """Whether a whole MAVLink 2 frame's CRC matches (its message id known to the common dialect)."""
    msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)
    cls = mavlink2.mavlink_map.get(msg_id)
    if cls is None:
        return False
    end = HEADER_LEN + frame[1]
    crc = mavlink2.x25crc(frame[1:end])
    crc.accumulate(bytes((cls.crc_extra,)))
    return bool(crc.crc == (frame[end] | (frame[end + 1] << 8)))
