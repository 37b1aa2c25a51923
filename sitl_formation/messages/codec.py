"""MAVLink 2 codec: typed values <-> bytes, over pymavlink's generated common dialect.

Pure bytes in, bytes out: no sockets, no threads, no ``pymavlink.mavutil`` (it
sets environment variables and global dialect state at import). This is the only
module that sees pymavlink message objects; callers get :class:`PeerReport` and
the small ``*Decoded`` dataclasses (``OtherDecoded`` hands the pymavlink object
of any other message to the boundary code that translates it).

What a :class:`PeerReport` becomes on the wire (frames: x north, y east, psi
clockwise from north, as in :mod:`sitl_formation.plant.model`)::

    LOCAL_POSITION_NED  time_boot_ms = sim time; x, y, z = 0; vx = V cos psi, vy = V sin psi, vz = 0
    ATTITUDE            time_boot_ms; roll = atan(u2_0 / g) (bank of the first planned input),
                        pitch = 0, yaw = psi wrapped to (-pi, pi], rates 0
    DEBUG_FLOAT_ARRAY   name "plan", time_usec = sim time in us, one frame per part p
                        (the layout: :mod:`.plan`)

The receiver rebuilds the report from the plan alone, bit-exactly: the float32
estimate travels in it; the first two frames are for ground stations and logs.

Decoding checks each frame in order and stops at the first failure, counting it
in ``Decoder.rejected[(reason, sysid)]``; a frame that fails changes nothing (one
exception, a ``duplicate_sysid`` part against an incomplete report: :mod:`.dupsysid`):

    malformed   not a whole MAVLink 2 frame, bad CRC, unknown message id, unknown incompat flag: garbage,
                counted once per datagram (per :meth:`Decoder.feed`) with sysid None, since bytes
                without a frame name no sender; or a whole, CRC-valid frame that fails to decode
    own_sysid   the frame claims the decoder's own sysid
    unsigned / bad_signature / replay / stale   (with a key; see :mod:`.signing`)
    bad_value   a plan part with NaN/inf or absurd values (see the ``*_MAX`` limits),
                inconsistent part counts or padding
    stale       also: a plan part for a sim time at or before the sender's last delivered report
                (an exact copy of a part already taken, or a report older than the newest taken)
    duplicate_sysid   a plan part of a second, different report from the same sysid for the same
                sim time: two vehicles claim one sysid (:mod:`.dupsysid`)

A second vehicle on a sysid already in use (two different reports from one sysid for one sim
time) is told from a late copy by :mod:`.dupsysid`, which assembles the plan parts into reports; the
frames are found in the bytes by :mod:`.framing`, and the plan's layout is :mod:`.plan`'s.

Speed: reports cross the wire every tick, so their frames skip pymavlink's
generic machinery, with the same bytes and values as a result. The CRC is
fastcrc's CRC-16/MCRF4XX (pymavlink's own dependency; a table-driven Python
fallback otherwise); DEBUG_FLOAT_ARRAY and HEARTBEAT payloads are read with the
generated classes' precompiled ``struct.Struct`` (MAVLink 2's truncated trailing
zeros padded back); LOCAL_POSITION_NED, ATTITUDE and other-named
DEBUG_FLOAT_ARRAY frames become an :class:`OtherDecoded` whose pymavlink object
is decoded from the frame when first read; every other type goes through
pymavlink's ``decode`` as before. :meth:`Encoder.report` packs its frames
itself, byte for byte as pymavlink's ``pack`` would. ``Decoder(pymavlink_decode=True)``
and ``Encoder(pymavlink_pack=True)`` keep the all-pymavlink paths, as the
reference the tests compare against and the baseline of ``bench/bench_codec.py``.

It imports pymavlink's generated dialect, the framing, the plan's layout, the duplicate-sysid policy,
signing and geodesy; never a socket, a transport or ``pymavlink.mavutil``.
"""

from __future__ import annotations

import hashlib
import math
import time
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np
from pymavlink.dialects.v20 import common as mavlink2

from sitl_formation.messages.dupsysid import MAX_PENDING_PLANS, PlanAssembler
from sitl_formation.messages.framing import (
    CRC_EXTRA,
    HEADER,
    SIGN_BLOCK,
    Framer,
    Layout,
    c_string,
    crc16_mcrf4xx,
    crc_ok,
    crc_ok_pymavlink,
)
from sitl_formation.messages.geodesy import local_to_global
from sitl_formation.messages.plan import (
    N_MAX,
    PLAN_FLOATS_PER_PART,
    PLAN_HEADER_FLOATS,
    PLAN_NAME,
    PLAN_PART,
    Reason,
    plan_parts,
)
from sitl_formation.messages.signing import IFLAG_SIGNED, KEY_LEN, MAGIC_V2, Verifier, signing_timestamp
from sitl_formation.messages.types import Formation, PeerReport
from sitl_formation.state import wrap_angle

G_MPS2 = 9.81
"""Gravity used for the bank angle roll = atan(u2 / g) in ATTITUDE."""

FORM_NAME = "form"
"""A leader's formation (:attr:`~.types.PeerReport.formation`) rides with its report: DEBUG_FLOAT_ARRAY "form",
time_usec = the report's sim time, array_id = the formation's version, data = [count, (sysid, forward, right)
x count] of at most FORM_SLOTS_PER_FRAME wingmen (a larger formation takes several frames)."""
FORM_SLOTS_PER_FRAME = 19
TRUTH_NAME = "truth"
TRUTH_MAX_VALUES = 29
"""A simulator's true-state frame: DEBUG_FLOAT_ARRAY "truth", time_usec = sim time, array_id = the
number of values; each float64 value travels as a (hi, lo) float32 pair (hi = float32(v), lo =
float32(v - hi)), so hi + lo recovers it to about 1e-14 relative: 29 values fit in 58 floats."""

# --------------------------------------------------------------------------- wire: payload layouts

_ID_DFA = mavlink2.MAVLINK_MSG_ID_DEBUG_FLOAT_ARRAY
_ID_HEARTBEAT = mavlink2.MAVLINK_MSG_ID_HEARTBEAT
_ID_LPN = mavlink2.MAVLINK_MSG_ID_LOCAL_POSITION_NED
_ID_ATTITUDE = mavlink2.MAVLINK_MSG_ID_ATTITUDE
_DFA = Layout(mavlink2.MAVLink_debug_float_array_message)
_DFA_TIME, _DFA_ARRAY_ID, _DFA_NAME = (_DFA.at(f) for f in ("time_usec", "array_id", "name"))
_DFA_DATA = _DFA.index["data"]
_DFA_DATA_OFFSET = _DFA.size - PLAN_PART.size
"""Where DEBUG_FLOAT_ARRAY.data, the last field, starts in the payload."""
if (
    _DFA.cls.ordered_fieldnames[-1] != "data"
    or _DFA_DATA.stop - _DFA_DATA.start != PLAN_FLOATS_PER_PART
    or not _DFA.struct.format.endswith(f"{PLAN_FLOATS_PER_PART}f")
):
    raise RuntimeError(f"unexpected DEBUG_FLOAT_ARRAY layout {_DFA.struct.format!r}")
_PLAN_NAME_FIELD = PLAN_NAME.encode("ascii").ljust(len(_DFA.struct.unpack(bytes(_DFA.size))[_DFA_NAME]), b"\0")
"""DEBUG_FLOAT_ARRAY.name of a plan part as :meth:`Encoder.report` packs it, NUL-padded to the field (a name
that reads as "plan" otherwise, say with bytes after its NUL, takes the general path to the same result)."""
_HB = Layout(mavlink2.MAVLink_heartbeat_message)
_HB_CUSTOM_MODE, _HB_TYPE, _HB_BASE_MODE = _HB.at("custom_mode"), _HB.at("type"), _HB.at("base_mode")

PLANE_AUTO, PLANE_LOITER, PLANE_GUIDED = 10, 12, 15
"""ArduPlane's custom-mode numbers that a HEARTBEAT here borrows (pymavlink's ``mode_mapping_apm``)."""
_HB_FLAGS = mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED | mavlink2.MAV_MODE_FLAG_SAFETY_ARMED
_HB_AUTO, _HB_GUIDED = mavlink2.MAV_MODE_FLAG_AUTO_ENABLED, mavlink2.MAV_MODE_FLAG_GUIDED_ENABLED
_HB_STABILIZE = mavlink2.MAV_MODE_FLAG_STABILIZE_ENABLED
_HB_MEANING = _HB_AUTO | _HB_GUIDED | _HB_STABILIZE
"""The base_mode flags that, with custom_mode, tell the mode codes apart."""
HEARTBEAT_MODES: dict[int, tuple[int, int]] = {
    0: (
        _HB_FLAGS | _HB_AUTO,
        PLANE_AUTO,
    ),  # the leader, flying its own reference path (or a wingman before its first tick)
    1: (_HB_FLAGS | _HB_GUIDED, PLANE_GUIDED),  # "comm": steered by the plan its leader sends over the link
    2: (_HB_FLAGS | _HB_AUTO | _HB_GUIDED, PLANE_AUTO),  # "radar": on its own radar track of the leader
    3: (_HB_FLAGS | _HB_AUTO, PLANE_LOITER),  # "lost": holds the leader's last track, then orbits a point
    4: (_HB_FLAGS | _HB_GUIDED | _HB_STABILIZE, PLANE_GUIDED),  # the leader, to a ground station's target
    5: (_HB_FLAGS | _HB_GUIDED | _HB_STABILIZE, PLANE_LOITER),  # the leader, orbiting where it was told to
}
"""(base_mode, custom_mode) of the HEARTBEAT of each mode code (:data:`~sitl_formation.analysis.flightlog.MODE_CODES`).

MAV_AUTOPILOT_GENERIC and MAV_TYPE_FIXED_WING with the custom-mode flag make
MAVProxy (``mavutil.mode_string_v10``) name the custom mode by ArduPlane's
table, so the numbers are ArduPlane modes that say what the vehicle does:
AUTO when it flies on what it has on board (the leader's path; a radar
wingman's own track of its leader), GUIDED when its target comes over MAVLink
from another system (a comm wingman flies its slot on the leader's shared
plan), LOITER when it has lost its leader. The GUIDED flag tells a radar
wingman (AUTO, guided by its track) from the leader (AUTO); the pair is what
:class:`Decoder` reads back as :attr:`HeartbeatDecoded.mode_code`. A leader
under a ground station's order (codes 4 and 5,
:data:`~sitl_formation.names.LEADER_MODE_CODES`) flies GUIDED or LOITER with
ArduPlane's own flags for them (GUIDED and STABILIZE), which tell it from a
comm wingman (GUIDED) and a lost one (AUTO, LOITER); on its path or a mission
it is AUTO, code 0, as before.
"""
_MODE_OF_HEARTBEAT = {(base & _HB_MEANING, custom): code for code, (base, custom) in HEARTBEAT_MODES.items()}
MODE_CODE_UNKNOWN = -1
""":attr:`HeartbeatDecoded.mode_code` of a HEARTBEAT that is none of :data:`HEARTBEAT_MODES` (a ground station's)."""


def heartbeat_mode_code(base_mode: int, custom_mode: int) -> int:
    """The mode code of a HEARTBEAT's ``base_mode`` and ``custom_mode``; :data:`MODE_CODE_UNKNOWN` if none."""
    return _MODE_OF_HEARTBEAT.get((int(base_mode) & _HB_MEANING, int(custom_mode)), MODE_CODE_UNKNOWN)


PEER_IDS = frozenset((_ID_DFA, _ID_HEARTBEAT))
"""What a vehicle takes of its peers' frames (``Decoder(only=PEER_IDS)``): the plan parts a report is made
of (they carry its estimate too) and HEARTBEAT; LOCAL_POSITION_NED and ATTITUDE are for MAVLink tools."""
_FAST_IDS = frozenset((_ID_DFA, _ID_HEARTBEAT, _ID_LPN, _ID_ATTITUDE))
"""The hot types: DEBUG_FLOAT_ARRAY and HEARTBEAT are read here; LOCAL_POSITION_NED and ATTITUDE
(and DEBUG_FLOAT_ARRAYs of other names), which nothing here reads, become an :class:`OtherDecoded`
that decodes its pymavlink object on first use."""

_LAZY_MAV = mavlink2.MAVLink(None)
"""The parser that lazily decoded frames go through (signing off: nothing of it is stateful then)."""


def _pymavlink_decode(frame: bytes) -> Any:
    """pymavlink's message object of a whole frame."""
    return _LAZY_MAV.decode(bytearray(frame))


# --------------------------------------------------------------------------- encoder


class Encoder:
    """Builds the MAVLink 2 frames one component (``sysid``, ``compid``) sends.

    With a ``key`` every frame is signed on ``link_id``, with a wall-clock
    timestamp (``wall_clock`` in Unix seconds, injected for tests) that is
    strictly increasing per encoder. Receivers keep one timestamp per (sysid,
    compid, link_id) stream, so two encoders that share those three would reject
    each other's frames as replays: use one encoder per stream.

    :meth:`report` packs its frames itself, the same bytes as pymavlink's
    ``pack`` (and the same sequence numbers and signing timestamps);
    ``pymavlink_pack=True`` has pymavlink pack them instead (the reference, for
    tests and benchmarks).
    """

    def __init__(
        self,
        sysid: int,
        compid: int = 1,
        key: bytes | None = None,
        link_id: int = 0,
        *,
        wall_clock: Callable[[], float] = time.time,
        pymavlink_pack: bool = False,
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
        self._pymavlink_pack = pymavlink_pack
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

    def mission_current(self, seq: int, total: int) -> bytes:
        """MISSION_CURRENT of a mission of ``total`` items at item ``seq`` (``total``: done, the last item
        shown, state COMPLETE)."""
        done = seq >= total
        state = mavlink2.MISSION_STATE_COMPLETE if done else mavlink2.MISSION_STATE_ACTIVE
        return self.encode(mavlink2.MAVLink_mission_current_message(min(seq, total - 1), total, state))

    def mission_item_reached(self, seq: int) -> bytes:
        """MISSION_ITEM_REACHED of item ``seq``."""
        return self.encode(mavlink2.MAVLink_mission_item_reached_message(seq))

    def _encode_payload(self, cls: type[Any], payload: bytes) -> bytes:
        """What :meth:`encode` makes of a message of type ``cls`` whose full payload is ``payload``.

        pymavlink's ``_pack`` and ``sign_packet`` without the message object:
        trailing zero bytes dropped (one byte kept at least), header, CRC with
        CRC_EXTRA, then link_id, the 48-bit timestamp (which then grows by one)
        and the signature; the same sequence and timestamp state as :meth:`encode`.
        """
        mav = self._mav
        signing = mav.signing
        sign = signing.sign_outgoing
        if sign:
            signing.timestamp = max(signing.timestamp, signing_timestamp(self._wall_clock()))
        body = payload.rstrip(b"\x00") or payload[:1]
        msg_id = cls.id
        head = HEADER.pack(
            MAGIC_V2,
            len(body),
            IFLAG_SIGNED if sign else 0,
            0,
            mav.seq,
            mav.srcSystem,
            mav.srcComponent,
            msg_id & 0xFFFF,
            msg_id >> 16,
        )
        crc = crc16_mcrf4xx(CRC_EXTRA[msg_id], crc16_mcrf4xx(head[1:] + body))
        frame = head + body + crc.to_bytes(2, "little")
        if sign:
            frame += SIGN_BLOCK.pack(signing.link_id, signing.timestamp)[:7]
            frame += hashlib.sha256(signing.secret_key + frame).digest()[:6]
            signing.timestamp += 1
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
        yaw = wrap_angle(psi) if finite else math.nan
        roll = math.atan(float(u[0, 1]) / G_MPS2)
        parts = plan_parts(n)
        floats = np.zeros(parts * PLAN_FLOATS_PER_PART, dtype=np.float32)
        floats[:4] = x
        floats[4] = n
        floats[PLAN_HEADER_FLOATS : PLAN_HEADER_FLOATS + 2 * n] = u.ravel()
        name = PLAN_NAME.encode("ascii")
        data = floats.tolist()
        if self._pymavlink_pack:
            out = [
                self.encode(mavlink2.MAVLink_local_position_ned_message(time_ms, px, py, 0.0, vx, vy, 0.0)),
                self.encode(mavlink2.MAVLink_attitude_message(time_ms, roll, 0.0, yaw, 0.0, 0.0, 0.0)),
            ]
            for p in range(parts):
                part = data[p * PLAN_FLOATS_PER_PART : (p + 1) * PLAN_FLOATS_PER_PART]
                out.append(
                    self.encode(
                        mavlink2.MAVLink_debug_float_array_message(time_ms * 1000, name, p | (parts << 8), part)
                    )
                )
            return b"".join(out)
        # The generated classes' own structs, given the values their pack methods give them
        # (fields in wire order); none of these values can overflow a float32 field.
        lpn, att, dfa = mavlink2.MAVLink_local_position_ned_message, mavlink2.MAVLink_attitude_message, _DFA.cls
        out = [
            self._encode_payload(lpn, lpn.unpacker.pack(time_ms, px, py, 0.0, vx, vy, 0.0)),
            self._encode_payload(att, att.unpacker.pack(time_ms, roll, 0.0, yaw, 0.0, 0.0, 0.0)),
        ]
        for p in range(parts):
            part = data[p * PLAN_FLOATS_PER_PART : (p + 1) * PLAN_FLOATS_PER_PART]
            out.append(self._encode_payload(dfa, dfa.unpacker.pack(time_ms * 1000, p | (parts << 8), name, *part)))
        if r.formation is not None:
            out += self._formation(time_ms, r.formation)
        return b"".join(out)

    def _formation(self, time_ms: int, formation: Formation) -> list[bytes]:
        """The "form" frames of a leader's formation (:data:`FORM_NAME`)."""
        version, slots = formation
        if not 1 <= version <= 0xFFFF:
            raise ValueError(f"a formation's version must be in 1..65535, got {version}")
        out = []
        for i in range(0, max(1, len(slots)), FORM_SLOTS_PER_FRAME):
            chunk = slots[i : i + FORM_SLOTS_PER_FRAME]
            data = [float(len(chunk))] + [float(v) for entry in chunk for v in entry]
            data += [0.0] * (PLAN_FLOATS_PER_PART - len(data))  # the array's 58 floats
            msg = mavlink2.MAVLink_debug_float_array_message(time_ms * 1000, FORM_NAME.encode(), version, data)
            out.append(self.encode(msg))
        return out

    def truth(self, time_ms: int, values: Sequence[float]) -> bytes:
        """A true-state frame (see :data:`TRUTH_NAME`): float64 ``values`` at sim time ``time_ms``."""
        if not 1 <= len(values) <= TRUTH_MAX_VALUES:
            raise ValueError(f"a truth frame carries 1..{TRUTH_MAX_VALUES} values, got {len(values)}")
        v64 = np.asarray(values, dtype=np.float64)
        pairs = np.zeros((TRUTH_MAX_VALUES, 2), dtype=np.float32)  # each value as float32 hi + float32 lo
        with np.errstate(over="ignore", invalid="ignore"):  # beyond float32: inf; inf - inf: NaN, as before
            pairs[: len(v64), 0] = v64.astype(np.float32)
            pairs[: len(v64), 1] = (v64 - pairs[: len(v64), 0].astype(np.float64)).astype(np.float32)
        floats = pairs.ravel().tolist()
        usec = _uint64("time_ms", time_ms) * 1000
        if self._pymavlink_pack:
            return self.encode(
                mavlink2.MAVLink_debug_float_array_message(usec, TRUTH_NAME.encode(), len(values), floats)
            )
        dfa = _DFA.cls  # fields in wire order, as in report()
        return self._encode_payload(dfa, dfa.unpacker.pack(usec, len(values), TRUTH_NAME.encode(), *floats))

    def heartbeat(self, mode_code: int) -> bytes:
        """HEARTBEAT of an armed fixed-wing in mode ``mode_code`` (see :data:`HEARTBEAT_MODES`).

        Any other uint32 goes out as the custom_mode itself, with neither the
        AUTO nor the GUIDED flag (no vehicle here sends one: it is how a test
        plays a sender of modes nobody knows, which decode as
        :data:`MODE_CODE_UNKNOWN`). ValueError beyond a uint32.
        """
        base_mode, custom_mode = HEARTBEAT_MODES.get(mode_code, (_HB_FLAGS, _uint32("mode_code", mode_code)))
        return self.encode(
            mavlink2.MAVLink_heartbeat_message(
                mavlink2.MAV_TYPE_FIXED_WING,
                mavlink2.MAV_AUTOPILOT_GENERIC,
                base_mode,
                custom_mode,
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
        values = {
            "x_north_m": x_north_m,
            "y_east_m": y_east_m,
            "alt_m": alt_m,
            "vx": vx,
            "vy": vy,
            "psi": psi,
            "home_alt_m": home_alt_m,
        }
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
class FormationDecoded:
    """Part of a leader's formation (one "form" frame, :data:`FORM_NAME`): its sender, the sim time of the report
    it rides with, its version and the slots it carries."""

    sysid: int
    time_ms: int
    version: int
    slots: tuple[tuple[int, float, float], ...]


@dataclass(frozen=True)
class HeartbeatDecoded:
    sysid: int
    compid: int
    mode_code: int
    """The mode code its base_mode and custom_mode stand for (:data:`HEARTBEAT_MODES`), or :data:`MODE_CODE_UNKNOWN`."""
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
    """Any other valid message; ``msg`` is the pymavlink object, for the boundary to translate.

    The Decoder makes those of hot message types nothing here reads (the
    LOCAL_POSITION_NED and ATTITUDE of every report) with :meth:`of_frame`:
    pymavlink decodes ``msg`` from the frame when it is first read, to the same
    object it would have made at once.
    """

    sysid: int
    compid: int
    msg: Any

    @classmethod
    def of_frame(cls, sysid: int, compid: int, frame: bytes) -> OtherDecoded:
        """One whose ``msg`` is decoded from ``frame`` on first use; ``frame`` must be a whole,
        CRC-valid frame of a known message id (then pymavlink's decode cannot fail)."""
        item = object.__new__(cls)
        item.__dict__.update(sysid=sysid, compid=compid, _frame=frame)
        return item

    if not TYPE_CHECKING:  # (for the type checker, ``msg`` is a plain field)

        def __getattr__(self, name: str) -> Any:
            # Only called for attributes not set: ``msg`` of an of_frame item not read yet.
            frame = self.__dict__.get("_frame") if name == "msg" else None
            if frame is None:
                raise AttributeError(f"{type(self).__name__!r} object has no attribute {name!r}")
            msg = _pymavlink_decode(frame)
            object.__setattr__(self, "msg", msg)
            return msg


Decoded = ReportDecoded | HeartbeatDecoded | StatusDecoded | TruthDecoded | FormationDecoded | OtherDecoded


# --------------------------------------------------------------------------- decoder


class Decoder(Framer[Decoded]):
    """Turns received bytes into :data:`Decoded` values; never raises on any bytes.

    ``key``: verify MAVLink 2 signatures with it (:class:`.signing.Verifier`,
    ``max_age_s`` and ``wall_clock`` are passed to it); None accepts signed and
    unsigned frames unchecked. ``own_sysid``: frames claiming it are refused.
    ``stream``: False (default) if each :meth:`feed` is whole datagrams (Zenoh,
    UDP), so bytes left over at the end are garbage; True for a byte stream
    (serial, TCP), where a frame cut at the end of one call is completed by the
    next (the framing is :class:`.framing.Framer`'s). Refusals are counted in :attr:`rejected` by (reason,
    sysid); sysid is None for garbage (bytes in no whole, CRC-valid frame), counted once a call. ``on_frame`` is called
    with the raw bytes of every frame that passed all checks (e.g. to log it).
    ``pymavlink_decode``: have pymavlink check the CRC of and decode every frame
    (the reference path the fast one is tested against; slower, same results).
    ``only``: the message ids to take; a whole, CRC-valid frame of any other id is
    passed over (counted in :attr:`passed_over`, not in :attr:`rejected`) without
    its signature checked or its payload decoded: it changes nothing. With a key, such
    a frame without any signature is counted as refused (``unsigned``), since that costs
    no check. A receiver
    that uses a few of the frames it gets (a vehicle on v2v: the plan and the
    HEARTBEAT) saves the rest of the work.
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
        pymavlink_decode: bool = False,
        only: Collection[int] | None = None,
    ) -> None:
        crc_check = crc_ok_pymavlink if pymavlink_decode else crc_ok
        super().__init__(crc_check, stream=stream, only=only, keyed=key is not None)
        self.on_frame = on_frame
        self.own_sysid = own_sysid
        self._verifier = Verifier(key, max_age_s=max_age_s, wall_clock=wall_clock) if key is not None else None
        # pymavlink's parser with its own signing off (no secret_key): we verify.
        self._mav = mavlink2.MAVLink(None)
        self._mav.robust_parsing = True
        self._plans = PlanAssembler(max_pending_plans)
        self._fast = not pymavlink_decode

    def __repr__(self) -> str:
        key = "key=<set>" if self._verifier is not None else "key=None"
        return f"Decoder({key}, own_sysid={self.own_sysid}, rejected={sum(self.rejected.values())})"

    @property
    def pending_plans(self) -> int:
        """Partial plans waiting for parts."""
        return self._plans.pending()

    @property
    def remembered_reports(self) -> int:
        """Report times remembered (with their parts) to detect a second sender on a sysid; at most
        :data:`~.dupsysid.RECENT_REPORTS` per sysid."""
        return self._plans.remembered()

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

    def _frame(self, frame: bytes, out: list[Decoded]) -> None:
        """Check and take one whole, CRC-valid frame."""
        msg_id = frame[7] | (frame[8] << 8) | (frame[9] << 16)  # one ``only`` takes (the framer passed over the rest)
        sysid, compid = frame[5], frame[6]
        if sysid == self.own_sysid:  # never for own_sysid None
            self.rejected[("own_sysid", sysid)] += 1
            return
        verifier = self._verifier
        stamp = None
        if verifier is not None:
            reason, stamp = verifier.inspect(frame)
            if reason is not None:
                self.rejected[(reason, sysid)] += 1
                return
        item: Decoded | Reason | None
        if self._fast and msg_id in _FAST_IDS:
            # Nothing here can fail on a whole, CRC-valid frame.
            if msg_id == _ID_DFA:
                payload = _DFA.payload(frame)
                f = _DFA.struct.unpack(payload)
                raw = payload[_DFA_DATA_OFFSET:]
                if f[_DFA_NAME] == _PLAN_NAME_FIELD:  # a plan part, as every sender here writes its name
                    item = self._plan_part(sysid, f[_DFA_TIME], f[_DFA_ARRAY_ID], f[_DFA_DATA], raw)
                else:
                    name = c_string(f[_DFA_NAME])
                    item = self._debug_array(
                        sysid, compid, f[_DFA_TIME], f[_DFA_ARRAY_ID], name, f[_DFA_DATA], raw, None, frame
                    )
            elif msg_id == _ID_HEARTBEAT:
                f = _HB.unpack(frame)
                item = HeartbeatDecoded(
                    sysid, compid, heartbeat_mode_code(f[_HB_BASE_MODE], f[_HB_CUSTOM_MODE]), int(f[_HB_TYPE])
                )
            else:
                item = OtherDecoded.of_frame(sysid, compid, frame)
        else:
            # decode() of one whole frame: the framing above replaces parse_buffer, so
            # robust_parsing (set anyway) has nothing left to do; errors are caught here.
            try:
                msg = self._mav.decode(bytearray(frame))
            except Exception:  # MAVError, or anything else a generated constructor raises
                self.rejected[("malformed", sysid)] += 1
                return
            if msg_id == _ID_DFA:
                item = self._debug_array(
                    sysid, compid, msg.time_usec, msg.array_id, msg.name, msg.data, None, msg, frame
                )
            elif msg_id == _ID_HEARTBEAT:
                item = HeartbeatDecoded(
                    sysid, compid, heartbeat_mode_code(msg.base_mode, msg.custom_mode), int(msg.type)
                )
            elif msg_id == mavlink2.MAVLINK_MSG_ID_STATUSTEXT:
                item = StatusDecoded(sysid, str(msg.text), int(msg.severity))
            else:
                item = OtherDecoded(sysid, compid, msg)
        if isinstance(item, str):
            self.rejected[(item, sysid)] += 1
            return
        if stamp is not None:
            verifier.commit(stamp)  # type: ignore[union-attr]  # a stamp comes from the verifier
        if self.on_frame is not None:
            self.on_frame(frame)
        if item is not None:
            out.append(item)

    def _plan_part(
        self, sysid: int, time_usec: int, array_id: int, data: Sequence[float], raw: bytes | None
    ) -> ReportDecoded | Reason | None:
        """A plan part offered to the assembler: the report it completes, None (taken, not complete), or why not."""
        why, report = self._plans.offer(sysid, time_usec, array_id, data, raw)
        if why is not None:
            return why
        return ReportDecoded(report) if report is not None else None

    def _debug_array(
        self,
        sysid: int,
        compid: int,
        time_usec: int,
        array_id: int,
        name: str,
        data: Sequence[float],
        raw: bytes | None,
        msg: Any,
        frame: bytes,
    ) -> Decoded | Reason | None:
        """The item of a DEBUG_FLOAT_ARRAY (None: a plan part taken, its report not complete), or why it is refused.

        ``raw``: ``data`` as the payload's float32 bytes, if at hand; ``msg``: the
        pymavlink object, if decoded (else ``frame`` is, lazily, if it must be).
        """
        if name == PLAN_NAME:
            return self._plan_part(sysid, int(time_usec), int(array_id), data, raw)
        if name == FORM_NAME:
            count = int(data[0]) if data and math.isfinite(data[0]) and data[0] == int(data[0]) else -1
            if not 1 <= count <= FORM_SLOTS_PER_FRAME or int(array_id) < 1:
                return "bad_value"
            entries = []
            for j in range(count):
                sid, fwd, right = (float(v) for v in data[1 + 3 * j : 4 + 3 * j])
                if not (sid == int(sid) and 1 <= sid <= 255 and math.isfinite(fwd) and math.isfinite(right)):
                    return "bad_value"
                entries.append((int(sid), fwd, right))
            return FormationDecoded(sysid, int(time_usec) // 1000, int(array_id), tuple(entries))
        if name == TRUTH_NAME:
            n = int(array_id)
            values = list(data) + [0.0] * (2 * TRUTH_MAX_VALUES - len(data))
            if not 1 <= n <= TRUTH_MAX_VALUES or not all(math.isfinite(v) for v in values[: 2 * n]):
                return "bad_value"
            truth = tuple(float(np.float64(values[2 * i]) + np.float64(values[2 * i + 1])) for i in range(n))
            return TruthDecoded(sysid, compid, int(time_usec) // 1000, truth)
        return OtherDecoded(sysid, compid, msg) if msg is not None else OtherDecoded.of_frame(sysid, compid, frame)
