"""The GCS bridge: the ground's telemetry, forwarded to MAVLink ground stations (MAVProxy, QGroundControl).

``--gcs udp:HOST:PORT`` (or ``udpout:HOST:PORT``) makes the ground send, from one
UDP socket bound to an ephemeral port, to a ground station listening on
HOST:PORT (QGroundControl listens on 14550; ``mavproxy.py --master
udpin:127.0.0.1:14550``). The ground station answers to the address it heard us
from, so the same socket receives its requests, on a daemon thread. As in
MAVProxy's ``--out``, ``udp:`` means *send to*; a listening bridge (``udpin:``)
is not offered.

Every vehicle appears as a system of its own, unsigned (ground stations hold no key): HEARTBEAT in its
ArduPlane mode, GLOBAL_POSITION_INT, ATTITUDE, LOCAL_POSITION_NED, the origin and home, STATUSTEXT, paced
per vehicle on the wall clock. A ground station may read the parameters (the scenario's, read-only), ask
for capabilities and messages, list missions (none) and try MAVLink FTP (no files); commands are acked and
never acted on. Replies keep within a byte budget per source, and the socket is bound to loopback unless
``remote``. The whole protocol, message by message, with its rates and budgets: ``docs/gcs.md``.

Nothing a ground station sends raises out of the thread: the decoder never raises, and every handler and
socket error is caught and counted in ``errors``. Nothing it sends reaches the flight either: the bridge has
no path to the vehicles.

The ground wires it as::

    bridge = GcsBridge(args.gcs, scenario)       # ValueError for a bad --gcs
    bridge.start()                               # ValueError if HOST does not resolve, or is remote
    ...                                          # in the telemetry handler:
    bridge.on_telemetry(self.tlm_decoder.feed(data))   # only frames that passed its checks
    ...
    bridge.close()                               # in the finally; idempotent

It imports the codec, the messages and the supervisor's view; never a vehicle, the brain or the command line.
"""

from __future__ import annotations

import collections
import functools
import ipaddress
import math
import socket
import struct
import threading
import time
from collections import Counter
from collections.abc import Callable, Collection, Sequence
from dataclasses import dataclass, field
from typing import Any, Protocol

from pymavlink.dialects.v20 import common as mavlink2

from ground.gcs_orders import (
    GUIDED_ITEM,
    Refusal,
    guided_order,
    item_message,
    item_of,
    latlon_of,
    mode_order,
    position_target_order,
    reposition_order,
)
from sitl_formation import __version__
from sitl_formation.analysis.flightlog import global_position_frame
from sitl_formation.config.scenario import Home, Scenario
from sitl_formation.guidance.orders import MAX_MISSION_ITEMS, MissionItem, Order
from sitl_formation.messages.codec import (
    G_MPS2,
    HEARTBEAT_MODES,
    Decoded,
    Decoder,
    Encoder,
    HeartbeatDecoded,
    OtherDecoded,
    ReportDecoded,
    StatusDecoded,
)
from sitl_formation.messages.geodesy import local_to_global
from sitl_formation.messages.types import PeerReport

__all__ = [
    "GcsBridge",
    "autopilot_version_frame",
    "ftp_reply",
    "heartbeat_frame",
    "origin_frames",
    "params_for",
    "parse_target",
    "position_frames",
]

OPTION = "--gcs"
"""The command-line option a bad target is blamed on."""
TARGET_FORMS = "udp:HOST:PORT or udpout:HOST:PORT (e.g. udp:127.0.0.1:14550)"

COMPID = mavlink2.MAV_COMP_ID_AUTOPILOT1
"""Every vehicle speaks as component 1 (QGroundControl makes vehicles only from it)."""
MIN_INTERVAL_S = 0.1
"""At most 10 Hz (wall time) per vehicle per forwarded message."""
KEEPALIVE_S = 0.9
"""A heard vehicle's HEARTBEAT is repeated after this long without one (wall time): at least 1 Hz."""
HEARD_S = 3.0
"""A vehicle counts as heard while anything came from its sysid within this many wall seconds."""
ORIGIN_EVERY_S = 5.0
"""GPS_GLOBAL_ORIGIN and HOME_POSITION are repeated this often (wall time) while a vehicle is heard."""
POLL_S = 0.05
"""The thread's socket timeout: held items go out, and close() is noticed, within this."""
STATUS_QUEUE = 32
STATUS_BURST = 5
STATUS_CHUNKS = 4
"""A STATUSTEXT of the bridge's own (a refusal's reason) is at most this many chunks of 50 characters."""
FTP_BURST = 5
AMPLIFICATION = 3
"""Bytes of replies a source earns per byte it sends (the anti-amplification factor QUIC uses)."""
REFILL_BYTES_PER_S = 256.0
"""Bytes of replies a source earns a second, besides."""
REPLY_BURST_MIN_BYTES = 4096
"""The most a source may hold, at least; and at least twice every vehicle's parameter list (a ground
station connecting asks for it, and for a few messages, within a second)."""
MAX_SOURCES = 64
"""Sources whose reply budget is remembered; the longest idle is forgotten first."""
"""FTP replies a vehicle may send at once; then one every MIN_INTERVAL_S."""

WRITABLE = frozenset({"FORM_SLOT_FWD", "FORM_SLOT_RGT"})
"""The parameters a ground station may write on a wingman: its slot (m, forward and right of the leader), which
it then flies; the others are the scenario's."""
LEADER_WRITABLE = frozenset({"FORM_PATTERN", "FORM_SPACING"})
"""The parameters a ground station may write on the leader: the formation it gives its wingmen (a pattern,
FORM_PATTERNS's index, and its spacing, m), broadcast with its reports as ``sitl-formation formation set``."""
PARAM_REAL32 = mavlink2.MAV_PARAM_TYPE_REAL32
PARAM_INT32 = mavlink2.MAV_PARAM_TYPE_INT32
PARAM_NAMES = (
    "FORM_ROLE",
    "FORM_FOLLOWS",
    "FORM_SLOT_FWD",
    "FORM_SLOT_RGT",
    "LINK_TIMEOUT",
    "NMPC_HORIZON",
    "NMPC_TS",
    "NMPC_U1_MAX",
    "NMPC_U2_MAX",
    "NMPC_V_MIN",
    "NMPC_V_MAX",
    "NMPC_SOLVER",
    "EKF_P0_LAMBDA",
    "RADAR_STD",
    "GPS_STD",
    "FORM_PATTERN",
    "FORM_SPACING",
)
"""The parameters every vehicle reports, in param_index order."""
FORM_PATTERNS = ("vee", "echelon", "line")
"""FORM_PATTERN's values, from 0 (-1: the scenario's own slots, no pattern)."""
DEFAULT_SPACING_M = 50.0
"""The spacing a FORM_PATTERN set on a formation without one takes (FORM_SPACING 0)."""

CAPABILITIES = (
    mavlink2.MAV_PROTOCOL_CAPABILITY_MAVLINK2
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_FLOAT
    | mavlink2.MAV_PROTOCOL_CAPABILITY_PARAM_ENCODE_C_CAST
    | mavlink2.MAV_PROTOCOL_CAPABILITY_MISSION_INT
)
REQUESTABLE = frozenset(
    {
        mavlink2.MAVLINK_MSG_ID_HEARTBEAT,
        mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION,
        mavlink2.MAVLINK_MSG_ID_GLOBAL_POSITION_INT,
        mavlink2.MAVLINK_MSG_ID_HOME_POSITION,
    }
)
"""The message ids MAV_CMD_REQUEST_MESSAGE is accepted for."""

ORDER_COMMANDS = {
    mavlink2.MAV_CMD_DO_SET_MODE: "DO_SET_MODE",
    mavlink2.MAV_CMD_DO_REPOSITION: "DO_REPOSITION",
    mavlink2.MAV_CMD_MISSION_START: "MISSION_START",
}
"""The commands that give the leader an order (with an OrderTaker: the ground's)."""
FORWARDED = frozenset({mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT, mavlink2.MAVLINK_MSG_ID_MISSION_ITEM_REACHED})
"""Telemetry forwarded as it comes (re-encoded, unsigned): the leader's place in its mission."""
LOGGED = frozenset(
    {
        mavlink2.MAVLINK_MSG_ID_COMMAND_LONG,
        mavlink2.MAVLINK_MSG_ID_COMMAND_INT,
        mavlink2.MAVLINK_MSG_ID_COMMAND_ACK,
        mavlink2.MAVLINK_MSG_ID_SET_MODE,
        mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT,
        mavlink2.MAVLINK_MSG_ID_MISSION_COUNT,
        mavlink2.MAVLINK_MSG_ID_MISSION_ITEM_INT,
        mavlink2.MAVLINK_MSG_ID_MISSION_ITEM,
        mavlink2.MAVLINK_MSG_ID_MISSION_ACK,
        mavlink2.MAVLINK_MSG_ID_MISSION_CLEAR_ALL,
        mavlink2.MAVLINK_MSG_ID_MISSION_SET_CURRENT,
        mavlink2.MAVLINK_MSG_ID_PARAM_SET,
    }
)
"""The ground stations' frames the ground's tlog keeps: their orders, as they sent them (unsigned: ground stations
hold no key), from their own sysids (a frame claiming a vehicle's is not logged: the tlog's frames of a vehicle's
sysid are the vehicle's, signed). The answers are in ``events.jsonl``."""

Address = tuple[Any, ...]


class OrderTaker(Protocol):
    """Where the bridge passes the leader's orders (:class:`ground.orders.OrderDesk`)."""

    slots: dict[int, tuple[float, float]]

    def offer(self, sysid: int, order: Order) -> str | None: ...

    def problem(self, sysid: int, order: Order) -> str | None: ...


Param = tuple[str, float | int, int]


# --------------------------------------------------------------------------- the target option


def parse_target(target: str) -> tuple[str, int]:
    """(host, port) of ``udp:HOST:PORT`` / ``udpout:HOST:PORT`` (IPv6 hosts in brackets); ValueError otherwise."""

    def bad(problem: str) -> ValueError:
        return ValueError(f"{OPTION} {target!r}: {problem}; expected {TARGET_FORMS}")

    if not isinstance(target, str):
        raise ValueError(f"{OPTION}: expected a string {TARGET_FORMS}, got {type(target).__name__}")
    if any(c.isspace() for c in target) or not target.isprintable():
        raise bad("a space or a control character in it")
    scheme, sep, rest = target.partition(":")
    if not sep:
        raise bad("no scheme")
    if scheme == "udpin":
        raise bad("the bridge sends to a ground station that listens; it does not listen itself (udpin)")
    if scheme not in ("udp", "udpout"):
        raise bad(f"unsupported scheme {scheme!r} (only UDP output)")
    if rest.startswith("["):
        host, bracket, tail = rest[1:].partition("]")
        if not bracket or not tail.startswith(":"):
            raise bad("an IPv6 host needs the form [ADDR]:PORT")
        port_text = tail[1:]
    else:
        host, sep, port_text = rest.rpartition(":")
        if not sep:
            raise bad("no port")
        if ":" in host:
            raise bad("an IPv6 host must be written in brackets, [ADDR]:PORT")
    if not host:
        raise bad("no host")
    if not port_text.isdigit():
        raise bad(f"port {port_text!r} is not a number")
    port = int(port_text)
    if not 1 <= port <= 65535:
        raise bad(f"port {port} is not in 1..65535")
    return host, port


def resolve_target(host: str, port: int) -> tuple[int, Address]:
    """The socket family and address of a ground station at (``host``, ``port``), IPv4 first; ValueError
    (one line naming the option) if the host does not resolve."""
    try:
        infos = socket.getaddrinfo(host, port, 0, socket.SOCK_DGRAM)
    except (OSError, UnicodeError) as e:  # socket.gaierror is an OSError; an IDNA label too long a UnicodeError
        raise ValueError(f"{OPTION}: host {host!r} does not resolve ({getattr(e, 'strerror', None) or e})") from None
    family, _, _, _, dest = next((i for i in infos if i[0] == socket.AF_INET), infos[0])
    return family, tuple(dest)


def remote_problem(target: str) -> str | None:
    """Why the bridge would refuse ``target`` without ``remote=True`` (its host is not this one), or None
    (a loopback host, or one that does not resolve: that is said when the bridge starts)."""
    try:
        _, dest = resolve_target(*parse_target(target))
    except ValueError:
        return None
    addr = str(dest[0]).split("%")[0]
    return None if ipaddress.ip_address(addr).is_loopback else _not_here(target, addr)


def _not_here(target: str, addr: str) -> str:
    return (
        f"{OPTION} {target}: {addr} is not on this host; the bridge answers only on loopback "
        "unless told to answer from the network: add --gcs-remote"
    )


def _interface_to(family: int, dest: Any) -> str:
    """The local address this host sends from to reach ``dest``: the one interface a remote ground station
    can answer to (a connected UDP socket's name; no datagram is sent)."""
    probe = socket.socket(family, socket.SOCK_DGRAM)
    try:
        probe.connect(dest)
        return str(probe.getsockname()[0])
    finally:
        probe.close()


# --------------------------------------------------------------------------- pure translation


def _encoder(sysid: int, encoder: Encoder | None) -> Encoder:
    if encoder is None:
        return Encoder(sysid, COMPID)
    if encoder.sysid != sysid:
        raise ValueError(f"the encoder speaks for sysid {encoder.sysid}, not {sysid}")
    return encoder


def heartbeat_frame(sysid: int, mode_code: int, *, encoder: Encoder | None = None) -> bytes:
    """The HEARTBEAT of vehicle ``sysid`` in mode ``mode_code`` (see :meth:`Encoder.heartbeat`), unsigned."""
    return _encoder(sysid, encoder).heartbeat(mode_code)


def position_frames(
    report: PeerReport, home: Home, *, relative_alt_m: float = 0.0, encoder: Encoder | None = None
) -> list[bytes]:
    """GLOBAL_POSITION_INT, ATTITUDE and LOCAL_POSITION_NED of ``report``, georeferenced to ``home``.

    ValueError for values a frame cannot carry (non-finite; the decoder never
    delivers such a report).
    """
    enc = _encoder(report.sysid, encoder)
    v, psi, x, y = (float(c) for c in report.x)
    u2 = float(report.u_plan[0, 1]) if report.u_plan.size else 0.0
    vx, vy = v * math.cos(psi), v * math.sin(psi)
    t = report.time_ms
    gpi = global_position_frame(enc, report, home, relative_alt_m)  # the one the ground's tlog logs too
    yaw = math.remainder(psi, 2.0 * math.pi)
    yawspeed = u2 / v if v > 0.0 else 0.0
    att = enc.encode(mavlink2.MAVLink_attitude_message(t, math.atan(u2 / G_MPS2), 0.0, yaw, 0.0, 0.0, yawspeed))
    lpn = enc.encode(mavlink2.MAVLink_local_position_ned_message(t, x, y, -relative_alt_m, vx, vy, 0.0))
    return [gpi, att, lpn]


def origin_frames(sysid: int, home: Home, *, time_usec: int = 0, encoder: Encoder | None = None) -> list[bytes]:
    """GPS_GLOBAL_ORIGIN and HOME_POSITION of ``home`` (the local frame's origin), from vehicle ``sysid``."""
    enc = _encoder(sysid, encoder)
    lat, lon = local_to_global(0.0, 0.0, home.lat_deg, home.lon_deg)  # checks home as the positions do
    lat_e7, lon_e7, alt_mm = round(lat * 1e7), round(lon * 1e7), round(home.alt_m * 1000.0)
    return [
        enc.encode(mavlink2.MAVLink_gps_global_origin_message(lat_e7, lon_e7, alt_mm, time_usec)),
        enc.encode(
            mavlink2.MAVLink_home_position_message(
                lat_e7, lon_e7, alt_mm, 0.0, 0.0, 0.0, [1.0, 0.0, 0.0, 0.0], 0.0, 0.0, 0.0, time_usec
            )
        ),
    ]


def _version_word(version: str) -> int:
    parts = [int(p) if p.isdigit() else 0 for p in version.split(".")[:3]] + [0, 0, 0]
    dev = int(mavlink2.FIRMWARE_VERSION_TYPE_DEV)
    return (parts[0] & 0xFF) << 24 | (parts[1] & 0xFF) << 16 | (parts[2] & 0xFF) << 8 | dev


def autopilot_version_frame(sysid: int, *, encoder: Encoder | None = None) -> bytes:
    """AUTOPILOT_VERSION of vehicle ``sysid``: :data:`CAPABILITIES`, this package's version, uid = sysid."""
    enc = _encoder(sysid, encoder)
    custom = list(b"sitlform")
    return enc.encode(
        mavlink2.MAVLink_autopilot_version_message(
            CAPABILITIES, _version_word(__version__), 0, 0, 0, custom, [0] * 8, [0] * 8, 0, 0, sysid
        )
    )


FTP_OP_RESET_SESSIONS = 2
FTP_OP_ACK, FTP_OP_NAK = 128, 129
FTP_ERR_INVALID_SESSION, FTP_ERR_UNKNOWN_COMMAND, FTP_ERR_FILE_PROTECTED, FTP_ERR_FILE_NOT_FOUND = 4, 7, 9, 10
FTP_ERRORS: dict[int, int] = {
    1: FTP_ERR_INVALID_SESSION,  # TerminateSession
    3: FTP_ERR_FILE_NOT_FOUND,  # ListDirectory
    4: FTP_ERR_FILE_NOT_FOUND,  # OpenFileRO
    5: FTP_ERR_INVALID_SESSION,  # ReadFile
    6: FTP_ERR_FILE_PROTECTED,  # CreateFile
    7: FTP_ERR_INVALID_SESSION,  # WriteFile
    8: FTP_ERR_FILE_NOT_FOUND,  # RemoveFile
    9: FTP_ERR_FILE_PROTECTED,  # CreateDirectory
    10: FTP_ERR_FILE_NOT_FOUND,  # RemoveDirectory
    11: FTP_ERR_FILE_NOT_FOUND,  # OpenFileWO
    12: FTP_ERR_FILE_NOT_FOUND,  # TruncateFile
    13: FTP_ERR_FILE_NOT_FOUND,  # Rename
    14: FTP_ERR_FILE_NOT_FOUND,  # CalcFileCRC32
    15: FTP_ERR_INVALID_SESSION,  # BurstReadFile
}
"""The NAK error of each MAVLink FTP request opcode (a vehicle here has no files and no sessions);
any other request opcode gets FTP_ERR_UNKNOWN_COMMAND."""
FTP_PAYLOAD_LEN = 251
_FTP_HEADER = struct.Struct("<HBBBBBBI")
"""seq_number, session, opcode, size, req_opcode, burst_complete, padding, offset; then data[239]."""


def ftp_reply(request_payload: Sequence[int]) -> list[int] | None:
    """The FILE_TRANSFER_PROTOCOL payload answering the request ``request_payload`` (251 bytes), or None.

    None for a reply (ACK / NAK opcode) or a payload too short for the header:
    those are not answered. Otherwise an ACK of ResetSessions, or a NAK carrying
    one error byte (:data:`FTP_ERRORS`), with seq_number + 1 and the request's
    session and opcode (as req_opcode), per the MAVLink FTP protocol.
    """
    raw = bytes(int(b) & 0xFF for b in request_payload[:FTP_PAYLOAD_LEN])
    if len(raw) < _FTP_HEADER.size:
        return None
    seq, session, opcode = _FTP_HEADER.unpack_from(raw)[:3]
    if opcode in (FTP_OP_ACK, FTP_OP_NAK):
        return None
    next_seq = (seq + 1) % 65536
    if opcode == FTP_OP_RESET_SESSIONS:
        head, data = _FTP_HEADER.pack(next_seq, session, FTP_OP_ACK, 0, opcode, 0, 0, 0), b""
    else:
        error = FTP_ERRORS.get(opcode, FTP_ERR_UNKNOWN_COMMAND)
        head, data = _FTP_HEADER.pack(next_seq, session, FTP_OP_NAK, 1, opcode, 0, 0, 0), bytes((error,))
    return list((head + data).ljust(FTP_PAYLOAD_LEN, b"\0"))


def params_for(scenario: Scenario, sysid: int) -> list[Param]:
    """Vehicle ``sysid``'s parameters ``(name, value, MAV_PARAM_TYPE)`` in param_index order.

    Values are the scenario's exactly (int for INT32, float for REAL32); a
    PARAM_VALUE carries them as float32 (INT32 C-cast). KeyError for a sysid the
    scenario does not have. A leader follows nobody (FORM_FOLLOWS 0) and has
    slot (0, 0).
    """
    v = scenario.vehicle(sysid)
    c, e, n = scenario.control, scenario.estimation, scenario.noise
    slot = v.slot_m or (0.0, 0.0)
    f = scenario.formation
    known = f is not None and f.pattern in FORM_PATTERNS
    pattern = FORM_PATTERNS.index(f.pattern) if known and f is not None else -1
    spacing = float(f.spacing_m) if known and f is not None else 0.0
    values: list[Param] = [
        ("FORM_ROLE", 0 if v.role == "leader" else 1, PARAM_INT32),
        ("FORM_FOLLOWS", v.follows or 0, PARAM_INT32),
        ("FORM_SLOT_FWD", float(slot[0]), PARAM_REAL32),
        ("FORM_SLOT_RGT", float(slot[1]), PARAM_REAL32),
        ("LINK_TIMEOUT", float(e.link_timeout_s), PARAM_REAL32),
        ("NMPC_HORIZON", int(c.horizon), PARAM_INT32),
        ("NMPC_TS", float(scenario.ts_s), PARAM_REAL32),
        ("NMPC_U1_MAX", float(c.u_max_mps2[0]), PARAM_REAL32),
        ("NMPC_U2_MAX", float(c.u_max_mps2[1]), PARAM_REAL32),
        ("NMPC_V_MIN", float(c.v_bounds_mps[0]), PARAM_REAL32),
        ("NMPC_V_MAX", float(c.v_bounds_mps[1]), PARAM_REAL32),
        ("NMPC_SOLVER", 0 if c.solver == "newton" else 1, PARAM_INT32),
        ("EKF_P0_LAMBDA", float(e.p0_lambda), PARAM_REAL32),
        ("RADAR_STD", float(n.radar_std_m), PARAM_REAL32),
        ("GPS_STD", float(n.gps_std_m), PARAM_REAL32),
        ("FORM_PATTERN", pattern, PARAM_INT32),
        ("FORM_SPACING", spacing, PARAM_REAL32),
    ]
    assert tuple(name for name, _, _ in values) == PARAM_NAMES
    return values


def _param_value_frame(enc: Encoder, params: Sequence[Param], index: int) -> bytes:
    name, value, ptype = params[index]
    msg = mavlink2.MAVLink_param_value_message(name.encode("ascii"), float(value), ptype, len(params), index)
    return enc.encode(msg)


def _msg_id(frame: bytes) -> int:
    return frame[7] | (frame[8] << 8) | (frame[9] << 16) if frame[0] == 0xFD else frame[5]


def _sender(frame: bytes) -> int:
    return frame[5] if frame[0] == 0xFD else frame[3]


def _msg_name(frame: bytes) -> str:
    cls = mavlink2.mavlink_map.get(_msg_id(frame))
    return str(cls.msgname) if cls is not None else "UNKNOWN"


def _same_on_the_wire(sent: float, current: float) -> bool:
    """Whether ``sent`` (a PARAM_SET's float32) is ``current`` as a PARAM_VALUE would carry it."""
    try:
        return bool(struct.unpack("<f", struct.pack("<f", current))[0] == sent)
    except OverflowError:
        return False


# --------------------------------------------------------------------------- the bridge


@dataclass
class _Vehicle:
    sysid: int
    enc: Encoder
    params: list[Param]
    heard: float = -math.inf
    mode_code: int | None = None
    hb_pending: bool = False
    hb_sent: float = -math.inf
    report_pending: PeerReport | None = None
    report_last: PeerReport | None = None
    report_sent: float = -math.inf
    origin_sent: float | None = None
    status: collections.deque[tuple[str, int]] = field(default_factory=lambda: collections.deque(maxlen=STATUS_QUEUE))
    status_tokens: float = float(STATUS_BURST)
    status_at: float = -math.inf
    ftp_tokens: float = float(FTP_BURST)
    ftp_at: float = -math.inf
    leader: bool = False
    text_id: int = 0  # the id of its last chunked STATUSTEXT
    mission: tuple[MissionItem, ...] = ()  # the mission uploaded (the leader's)
    mission_seq: int = 0  # the item it flies, as its MISSION_CURRENT says
    upload: _Upload | None = None
    forward: collections.deque[Any] = field(default_factory=lambda: collections.deque(maxlen=STATUS_QUEUE))


@dataclass
class _Upload:
    """A mission being uploaded: its count and the items so far (a new MISSION_COUNT starts it again)."""

    count: int
    items: list[MissionItem] = field(default_factory=list)


class GcsBridge:
    """Forwards the ground's decoded telemetry to a ground station and answers its requests.

    ``target``: ``udp:HOST:PORT`` or ``udpout:HOST:PORT`` (ValueError otherwise).
    ``wall_clock`` (Unix s) paces the rate limits, keep-alives and repeats;
    injected for tests. ``relative_alt_m``: the height above home ground
    stations are shown (the plant is 2-D). Counters (``collections.Counter``):
    ``received`` valid frames by message type, ``rejected`` the decoder's
    refusals by (reason, sysid), ``sent`` frames by message type, ``dropped``
    telemetry replaced by newer items or overflowing the queue by kind,
    ``ignored`` requests not handled by reason, ``errors`` caught exceptions by
    where they happened; ``datagrams`` counts what ground stations sent.

    Use: ``b = GcsBridge(...); b.start()``; ``b.on_telemetry(items)`` from any
    thread; ``b.close()`` (idempotent; also a context manager).
    """

    def __init__(
        self,
        target: str,
        scenario: Scenario,
        *,
        wall_clock: Callable[[], float] = time.time,
        relative_alt_m: float = 0.0,
        remote: bool = False,
        orders: OrderTaker | None = None,
        on_event: Callable[..., None] | None = None,
        leader_at: Callable[[int], tuple[float, float, float, float] | None] | None = None,
        log_frames: Callable[[list[bytes]], None] | None = None,
        sysids: Collection[int] | None = None,
    ) -> None:
        self.host, self.port = self._parse(target)
        self.orders = orders
        self._on_event = on_event
        self._leader_at = leader_at
        self._log_frames = log_frames
        self._later: list[Callable[[], None]] = []  # events and log frames, said once the lock is released
        self.remote = bool(remote)
        if not math.isfinite(relative_alt_m):
            raise ValueError(f"relative_alt_m must be finite, got {relative_alt_m!r}")
        self.target = target
        self.scenario = scenario
        self.relative_alt_m = float(relative_alt_m)
        self._wall = wall_clock
        self._vehicles = {
            v.sysid: _Vehicle(
                v.sysid, Encoder(v.sysid, COMPID), params_for(scenario, v.sysid), leader=v.role == "leader"
            )
            for v in scenario.vehicles
            if sysids is None or v.sysid in sysids
        }
        self._fleet = frozenset(v.sysid for v in scenario.vehicles)
        self._others = self._fleet - set(self._vehicles)
        """Vehicles of the flight this bridge does not speak for (a per-vehicle endpoint speaks for one)."""
        self.received: Counter[str] = Counter()
        self.sent: Counter[str] = Counter()
        self.dropped: Counter[str] = Counter()
        self.ignored: Counter[str] = Counter()
        self.errors: Counter[str] = Counter()
        self.refused: Counter[str] = Counter()
        """Requests refused whole, by reason (``rate limit``)."""
        self.orders_taken: Counter[str] = Counter()
        """Orders a ground station gave that were passed to the leader, by what asked for them."""
        self.orders_refused: Counter[str] = Counter()
        """Orders refused (and acknowledged so), by what asked for them and the result."""
        self.datagrams = 0
        """Datagrams read from ground stations (good or not)."""
        lists = sum(  # the bytes of every vehicle's parameter list, on a scratch encoder (no sequence used up)
            len(_param_value_frame(Encoder(v.sysid, COMPID), v.params, i))
            for v in self._vehicles.values()
            for i in range(len(v.params))
        )
        self.reply_burst_bytes = max(REPLY_BURST_MIN_BYTES, 2 * lists)
        self._budget: collections.OrderedDict[Address, tuple[float, float]] = collections.OrderedDict()
        """source -> (replies left, when counted), the most recently served last."""
        self._decoder = Decoder(key=None, on_frame=self._count_received)
        self._lock = threading.RLock()
        self._sock: socket.socket | None = None
        self._dest: Address | None = None
        self._thread: threading.Thread | None = None
        self._stop = threading.Event()
        self._closed = False
        self._last_pump = -math.inf

    def _parse(self, target: str) -> tuple[str, int]:
        """(host, port) of the target (a UDP ground station here; an endpoint has its own)."""
        return parse_target(target)

    def __repr__(self) -> str:
        state = "closed" if self._closed else ("running" if self._sock is not None else "not started")
        return f"GcsBridge({self.target!r}, vehicles={sorted(self._vehicles)}, {state})"

    def __enter__(self) -> GcsBridge:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    @property
    def rejected(self) -> Counter[Any]:
        """The receive decoder's refusals, by (reason, sysid)."""
        return self._decoder.rejected

    @property
    def address(self) -> Address:
        """The local (host, port) ground stations' requests come to; RuntimeError before start()."""
        if self._sock is None:
            raise RuntimeError("the GCS bridge is not started")
        return tuple(self._sock.getsockname())

    @property
    def running(self) -> bool:
        return self._thread is not None and self._thread.is_alive()

    # --- life cycle -----------------------------------------------------------------------------

    def start(self) -> None:
        """Open the socket and start the receive thread. ValueError (one line) if HOST does not resolve, or is
        remote and the bridge was not told ``remote``."""
        if self._closed:
            raise RuntimeError("a closed GCS bridge cannot be started again")
        if self._sock is not None:
            raise RuntimeError("the GCS bridge is already started")
        family, dest = resolve_target(self.host, self.port)
        # A loopback target is answered from loopback only; a ground station on another host only when
        # the user said so, and then from the one interface that routes to it, never from every interface.
        loopback = ipaddress.ip_address(str(dest[0]).split("%")[0]).is_loopback
        v6 = family == socket.AF_INET6
        if loopback:
            bind_host = "::1" if v6 else "127.0.0.1"
        elif not self.remote:
            raise ValueError(_not_here(self.target, str(dest[0])))
        else:
            bind_host = _interface_to(family, dest)
        sock = socket.socket(family, socket.SOCK_DGRAM)
        try:
            sock.bind((bind_host, 0))
            sock.settimeout(POLL_S)
        except OSError:
            sock.close()
            raise
        with self._lock:
            self._sock = sock
            self._dest = tuple(dest)
        self._thread = threading.Thread(target=self._run, name=f"gcs-bridge {self.target}", daemon=True)
        self._thread.start()

    def close(self) -> None:
        """Stop the thread (within POLL_S) and close the socket; idempotent."""
        self._closed = True
        self._stop.set()
        thread = self._thread
        if thread is not None and thread is not threading.current_thread():
            thread.join(timeout=5.0)
        with self._lock:
            self._close_sockets()

    def _close_sockets(self) -> None:
        """Close what the bridge listens and sends on (lock held; an endpoint has its clients too)."""
        if self._sock is not None:
            self._sock.close()
        self._sock = None

    def _error(self, where: str) -> None:
        with self._lock:  # counters are bumped from the ground's threads and the bridge's
            self.errors[where] += 1

    # --- telemetry in (the ground's threads) ---------------------------------------------------

    def on_telemetry(self, items: Sequence[Decoded]) -> None:
        """Take what the ground's telemetry decoder produced; sends what is due. Never raises."""
        try:
            now = self._wall()
            with self._lock:
                for item in items:
                    self._take(item, now)
                self._pump(now)
        except Exception as e:  # the ground's telemetry handler must not die of its GCS output
            self._error(f"on_telemetry: {type(e).__name__}")

    def _take(self, item: Decoded, now: float) -> None:
        sysid: object = item.report.sysid if isinstance(item, ReportDecoded) else getattr(item, "sysid", None)
        v = self._vehicles.get(sysid) if isinstance(sysid, int) else None
        if v is None:
            if sysid not in self._others:
                self.ignored["telemetry of a system not in the scenario"] += 1
            return
        v.heard = now
        if isinstance(item, ReportDecoded):
            newest = v.report_pending or v.report_last
            if newest is not None and item.report.time_ms < newest.time_ms:
                self.dropped["report (older than one already taken)"] += 1
                return
            if v.report_pending is not None:
                self.dropped["report"] += 1
            v.report_pending = item.report
        elif isinstance(item, HeartbeatDecoded):
            if item.compid != COMPID:
                return
            if item.mode_code not in HEARTBEAT_MODES:
                self.ignored["heartbeat of an unknown mode"] += 1
                return
            if v.hb_pending:
                self.dropped["heartbeat"] += 1
            v.mode_code = item.mode_code
            v.hb_pending = True
        elif isinstance(item, StatusDecoded):
            if len(v.status) == v.status.maxlen:
                self.dropped["statustext"] += 1
            v.status.append((item.text, item.severity))
        elif isinstance(item, OtherDecoded) and item.msg.get_msgId() in FORWARDED and item.compid == COMPID:
            if item.msg.get_msgId() == mavlink2.MAVLINK_MSG_ID_MISSION_CURRENT:
                v.mission_seq = int(item.msg.seq)
            if len(v.forward) == v.forward.maxlen:
                self.dropped["mission"] += 1
            v.forward.append(item.msg)
        # any other item (LOCAL_POSITION_NED, ATTITUDE of the vehicle, truth frames) only says it is heard

    # --- telemetry out --------------------------------------------------------------------------

    def _pump(self, now: float) -> None:
        """Send what is due for every vehicle (with the lock held)."""
        self._last_pump = now
        if self._sock is None or self._dest is None:
            return
        for v in self._vehicles.values():
            try:
                self._pump_vehicle(v, now)
            except Exception as e:  # one bad value must not stop the others
                self._error(f"send {v.sysid}: {type(e).__name__}")

    def _pump_vehicle(self, v: _Vehicle, now: float) -> None:
        assert self._dest is not None
        # The wall clock may be stepped back (NTP): a stamp in the future is taken as
        # "just now", which delays the next send by one interval instead of by the step.
        v.heard, v.hb_sent = min(v.heard, now), min(v.hb_sent, now)
        v.report_sent, v.status_at = min(v.report_sent, now), min(v.status_at, now)
        if v.origin_sent is not None:
            v.origin_sent = min(v.origin_sent, now)
        heard = now - v.heard <= HEARD_S
        if v.mode_code is not None:
            due = now - v.hb_sent
            if (v.hb_pending and due >= MIN_INTERVAL_S) or (heard and due >= KEEPALIVE_S):
                v.hb_pending = False
                v.hb_sent = now
                self._send([v.enc.heartbeat(v.mode_code)], self._dest)
        if v.report_pending is not None and now - v.report_sent >= MIN_INTERVAL_S:
            report, v.report_pending = v.report_pending, None
            v.report_sent = now
            v.report_last = report
            if v.origin_sent is None:  # home first, on the first report
                self._send_origin(v, now)
            self._send(
                position_frames(report, self.scenario.home, relative_alt_m=self.relative_alt_m, encoder=v.enc),
                self._dest,
            )
        if v.origin_sent is not None and heard and now - v.origin_sent >= ORIGIN_EVERY_S:
            self._send_origin(v, now)
        while v.forward:
            self._send([v.enc.encode(v.forward.popleft())], self._dest)
        if v.status:
            v.status_tokens = min(float(STATUS_BURST), v.status_tokens + (now - v.status_at) / MIN_INTERVAL_S)
            v.status_at = now
            while v.status and v.status_tokens >= 1.0:
                text, severity = v.status.popleft()
                v.status_tokens -= 1.0
                self._send([self._statustext(v, text, severity)], self._dest)

    def _send_origin(self, v: _Vehicle, now: float) -> None:
        assert self._dest is not None
        v.origin_sent = now
        t_us = v.report_last.time_ms * 1000 if v.report_last is not None else 0
        self._send(origin_frames(v.sysid, self.scenario.home, time_usec=t_us, encoder=v.enc), self._dest)

    @staticmethod
    def _statustext(v: _Vehicle, text: str, severity: int) -> bytes:
        """STATUSTEXT of ``text``: one frame of up to 50 characters, or (longer, a refusal's reason) MAVLink 2's
        chunks of 50 with one id (ground stations join them), at most STATUS_CHUNKS, in one datagram."""
        raw = str(text).encode("ascii", errors="replace")[: 50 * STATUS_CHUNKS]
        sev = int(severity) & 0xFF
        if len(raw) <= 50:
            return v.enc.encode(mavlink2.MAVLink_statustext_message(sev, raw, 0, 0))
        v.text_id = v.text_id % 65535 + 1
        chunks = [raw[i : i + 50] for i in range(0, len(raw), 50)]
        return b"".join(
            v.enc.encode(mavlink2.MAVLink_statustext_message(sev, c, v.text_id, i)) for i, c in enumerate(chunks)
        )

    def _earn(self, addr: Address, nbytes: int) -> None:
        """A datagram of ``nbytes`` came from ``addr``: its budget grows (module doc). Lock held."""
        now = self._wall()
        cap = float(self.reply_burst_bytes)
        left, at = self._budget.pop(addr, (cap, now))
        self._budget[addr] = (min(cap, left + AMPLIFICATION * nbytes + max(0.0, now - at) * REFILL_BYTES_PER_S), now)
        while len(self._budget) > MAX_SOURCES:
            self._budget.popitem(last=False)

    def _reply(self, frames: Sequence[bytes], addr: Address) -> None:
        """Answer a ground station's request: all of ``frames`` if its source's budget allows (and charge it),
        else none (refused, counted: ``rate limit``). Lock held."""
        cost = sum(len(f) for f in frames)
        left, at = self._budget.get(addr, (float(self.reply_burst_bytes), self._wall()))
        if cost > left:
            self.refused["rate limit"] += 1
            return
        self._budget[addr] = (left - cost, at)
        self._send(frames, addr)

    def refusals(self) -> dict[str, int]:
        """Every refusal of the bridge's receiver, by reason: the decoder's (``unsigned`` never: ground
        stations do not sign; ``malformed``, ...), and requests refused whole (``rate limit``)."""
        with self._lock:
            out: dict[str, int] = {}
            for (why, _), n in dict(self.rejected).items():  # a copy: the bridge's thread counts on
                out[str(why)] = out.get(str(why), 0) + n
            for what, n in self.refused.items():
                out[what] = out.get(what, 0) + n
            return dict(sorted(out.items()))

    def _send(self, frames: Sequence[bytes], addr: Address) -> None:
        """One datagram per frame (what every MAVLink tool expects of UDP)."""
        sock = self._sock
        if sock is None:
            return
        for f in frames:
            try:
                sock.sendto(f, addr)
            except OSError as e:  # e.g. no route to a remote ground station: count, carry on
                self._error(f"sendto: {type(e).__name__}")
                continue
            self.sent[_msg_name(f)] += 1

    # --- ground station in (the bridge's thread) ----------------------------------------------

    def _run(self) -> None:
        while not self._stop.is_set():
            try:
                sock = self._sock
                if sock is None:
                    break
                try:
                    data, addr = sock.recvfrom(65535)
                except TimeoutError:
                    pass
                except OSError:
                    if self._stop.is_set():
                        break
                    self._error("recvfrom")
                    self._stop.wait(POLL_S)  # a broken socket must not spin
                else:
                    self._on_datagram(data, addr)
                now = self._wall()
                if now - self._last_pump >= POLL_S or now < self._last_pump:
                    with self._lock:
                        self._pump(now)
                    self._say_later()
            except Exception as e:  # nothing may end the thread but close()
                self._error(f"thread: {type(e).__name__}")

    def _count_received(self, frame: bytes) -> None:
        with self._lock:
            self.received[_msg_name(frame)] += 1
            if self._log_frames is not None and _msg_id(frame) in LOGGED and _sender(frame) not in self._fleet:
                self._later.append(functools.partial(self._log_frames, [frame]))

    def _feed(self, data: bytes, addr: Address) -> list[Decoded]:
        """The frames of what ``addr`` sent (a whole datagram here: a stream endpoint keeps one decoder a client)."""
        return self._decoder.feed(data)

    def _on_datagram(self, data: bytes, addr: Address) -> None:
        self.datagrams += 1  # the decoder and these counters are this thread's alone
        with self._lock:
            self._earn(tuple(addr), len(data))
        items = self._feed(data, addr)  # never raises; refusals counted in rejected
        for item in items:
            try:
                with self._lock:
                    self._handle(item, tuple(addr))
            except Exception as e:
                self._error(f"handler: {type(e).__name__}")
        self._say_later()

    def _say_later(self) -> None:
        """Say the events and log the frames the handlers left (outside the lock: the ground's log has its own,
        and its telemetry handler holds that one when it calls the bridge)."""
        with self._lock:
            later, self._later = self._later, []
        for fn in later:
            try:
                fn()
            except Exception as e:
                self._error(f"log: {type(e).__name__}")

    def _handle(self, item: Decoded, addr: Address) -> None:
        if not isinstance(item, OtherDecoded):
            return  # a ground station's own HEARTBEAT (or STATUSTEXT): nothing to answer
        msg = item.msg
        handler = self._HANDLERS.get(msg.get_msgId())
        if handler is None:
            self.ignored[str(msg.get_type())] += 1
            return
        targets = self._targets(int(msg.target_system), int(getattr(msg, "target_component", COMPID)))
        if not targets:
            self.ignored[f"{msg.get_type()}: not for a vehicle here"] += 1
            return
        for v in targets:
            handler(self, v, item, addr)

    def _targets(self, system: int, component: int) -> list[_Vehicle]:
        if component not in (0, COMPID):
            return []
        if system == 0:
            return list(self._vehicles.values())
        v = self._vehicles.get(system)
        return [v] if v is not None else []

    # handlers: (vehicle addressed, the request, reply address), lock held

    def _param_request_list(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        self._reply([_param_value_frame(v.enc, v.params, i) for i in range(len(v.params))], addr)

    def _param_index(self, v: _Vehicle, param_id: Any) -> int | None:
        name = str(param_id).split("\x00", 1)[0]
        return next((i for i, p in enumerate(v.params) if p[0] == name), None)

    def _param_request_read(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        index = int(item.msg.param_index)
        i = self._param_index(v, item.msg.param_id) if index < 0 else (index if index < len(v.params) else None)
        if i is None:
            self.ignored["PARAM_REQUEST_READ: unknown parameter"] += 1
            return
        self._reply([_param_value_frame(v.enc, v.params, i)], addr)

    def _param_set(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        i = self._param_index(v, item.msg.param_id)
        if i is None:
            self.ignored["PARAM_SET: unknown parameter"] += 1
            return
        name, value, ptype = v.params[i]
        sent = float(item.msg.param_value)
        if _same_on_the_wire(sent, float(value)):
            self._reply([_param_value_frame(v.enc, v.params, i)], addr)
            return
        if name in LEADER_WRITABLE and v.leader and self.orders is not None:
            why = self._formation_param(v, i, name, sent, ptype)
            if why is None:
                self._reply([_param_value_frame(v.enc, v.params, i)], addr)  # the new value: the write took
                return
        elif name in WRITABLE and not v.leader and self.orders is not None:
            slot = dict((n, float(x)) for n, x, _ in v.params)
            slot[name] = sent
            why = self.orders.offer(v.sysid, Order("slot", slot_m=(slot["FORM_SLOT_FWD"], slot["FORM_SLOT_RGT"])))
            if why is None:
                v.params[i] = (name, sent, ptype)
                self.orders_taken["PARAM_SET"] += 1
                self._say("gcs_order", sysid=v.sysid, request="PARAM_SET", param=name, value=sent, result="ACCEPTED")
                self._reply([_param_value_frame(v.enc, v.params, i)], addr)  # the new value: the write took
                return
        elif name not in WRITABLE | LEADER_WRITABLE:
            why = f"{name} is read-only: set it in the scenario"
        elif self.orders is None:
            why = f"{name}: this bridge relays no orders"
        else:
            why = f"{name}: the leader has no slot" if v.leader else f"{name}: the leader's (the formation) only"
        writable = name in WRITABLE | LEADER_WRITABLE
        self.orders_refused["PARAM_SET: " + ("DENIED" if writable else "read-only")] += 1
        self._say("gcs_order", sysid=v.sysid, request="PARAM_SET", param=name, value=sent, result="DENIED", why=why)
        frames = [_param_value_frame(v.enc, v.params, i), self._statustext(v, why, mavlink2.MAV_SEVERITY_WARNING)]
        self._reply(frames, addr)  # the value stays: that is the refusal

    def _formation_param(self, v: _Vehicle, i: int, name: str, sent: float, ptype: int) -> str | None:
        """A write of the leader's FORM_PATTERN or FORM_SPACING: the formation it makes, ordered (None), or why
        not. The pattern's slots go to the wingmen nearest them (:func:`~sitl_formation.guidance.orders.assign_slots`)."""
        from sitl_formation.config.scenario import formation_slots
        from sitl_formation.guidance.orders import assign_slots

        assert self.orders is not None
        have = {n: x for n, x, _ in v.params}
        pattern, spacing = int(have["FORM_PATTERN"]), float(have["FORM_SPACING"])
        if name == "FORM_PATTERN":
            if not (sent == int(sent) and 0 <= int(sent) < len(FORM_PATTERNS)):
                return f"FORM_PATTERN {sent:g}: 0 vee, 1 echelon, 2 line"
            pattern = int(sent)
        else:
            if not (math.isfinite(sent) and sent > 0.0):
                return f"FORM_SPACING {sent:g}: must be > 0 m"
            spacing = sent
        pattern = pattern if pattern >= 0 else 0
        spacing = spacing if spacing > 0.0 else DEFAULT_SPACING_M
        current = dict(self.orders.slots)
        slots = assign_slots(current, formation_slots(FORM_PATTERNS[pattern], len(current), spacing))  # type: ignore[arg-type]
        why = self.orders.offer(v.sysid, Order("formation", slots=slots))
        if why is not None:
            return why
        v.params = [
            (n, pattern if n == "FORM_PATTERN" else spacing if n == "FORM_SPACING" else x, t) for n, x, t in v.params
        ]
        self.orders_taken["PARAM_SET"] += 1
        self._say("gcs_order", sysid=v.sysid, request="PARAM_SET", param=name, value=sent, result="ACCEPTED",
                  command="formation", pattern=FORM_PATTERNS[pattern], spacing_m=spacing)  # fmt: skip
        return None

    def _say(self, kind: str, **fields: Any) -> None:
        """An event for the ground's log, said once the lock is released."""
        if self._on_event is not None:
            self._later.append(functools.partial(self._on_event, kind, **fields))

    def _command(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        msg = item.msg
        command = int(msg.command)
        ordering = ORDER_COMMANDS.get(command)
        if ordering is not None and self.orders is not None:
            result, then = self._order_command(v, command, msg)
        else:
            result, then = self._command_result(v, command, float(msg.param1))
        ack = mavlink2.MAVLink_command_ack_message(command, result, 0, 0, item.sysid, item.compid)
        self._reply([v.enc.encode(ack), *then], addr)

    # --- orders to the leader --------------------------------------------------------------------

    def _order(self, v: _Vehicle, made: Order | Refusal, what: str) -> tuple[int, list[bytes]]:
        """Pass ``made`` (an order, or a refusal of it) to the leader: the MAV_RESULT and the frames that say
        why it was refused (a STATUSTEXT). Counted, and said in the ground's events."""
        assert self.orders is not None
        if isinstance(made, Order):
            why = self.orders.offer(v.sysid, made)
            result = mavlink2.MAV_RESULT_ACCEPTED if why is None else mavlink2.MAV_RESULT_DENIED
        else:
            result, why = made
        name = mavlink2.enums["MAV_RESULT"][result].name.removeprefix("MAV_RESULT_")
        fields: dict[str, Any] = {"sysid": v.sysid, "request": what, "result": name}
        if why is None:
            assert isinstance(made, Order)
            self.orders_taken[what] += 1
            fields["command"] = made.command
        else:
            self.orders_refused[f"{what}: {name}"] += 1
            fields["why"] = why
        if self._on_event is not None:
            self._later.append(functools.partial(self._on_event, "gcs_order", **fields))
        if why is None:
            return result, []
        return result, [self._statustext(v, why, mavlink2.MAV_SEVERITY_WARNING)]

    def _leader_xy(self, v: _Vehicle) -> tuple[float, float] | None:
        est = self._leader_at(v.sysid) if self._leader_at is not None else None
        if est is None:
            report = v.report_pending or v.report_last
            return None if report is None else (float(report.x[2]), float(report.x[3]))
        return est[2], est[3]

    def _mode_order(self, v: _Vehicle, base_mode: float, custom_mode: float) -> Order | Refusal:
        if not (math.isfinite(base_mode) and int(base_mode) & mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED):
            return mavlink2.MAV_RESULT_DENIED, "only custom modes (ArduPlane's numbers) are flown here"
        return mode_order(custom_mode, v.mission, v.mission_seq, self._leader_xy(v))

    def _order_command(self, v: _Vehicle, command: int, msg: Any) -> tuple[int, list[bytes]]:
        what = ORDER_COMMANDS[command]
        if command == mavlink2.MAV_CMD_DO_SET_MODE:
            return self._order(v, self._mode_order(v, float(msg.param1), float(msg.param2)), what)
        if command == mavlink2.MAV_CMD_DO_REPOSITION:
            return self._order(v, reposition_order(msg, self.scenario.home), what)
        # MAV_CMD_MISSION_START
        first = float(msg.param1)
        if not v.mission:
            made: Order | Refusal = mavlink2.MAV_RESULT_DENIED, "no mission: upload one first"
        elif not (math.isfinite(first) and first == int(first) and 0 <= first < len(v.mission)):
            made = mavlink2.MAV_RESULT_DENIED, f"item {first:g} is not in the mission of {len(v.mission)}"
        else:
            made = Order("mission", items=v.mission, start=int(first))
        return self._order(v, made, what)

    def _set_mode(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        if self.orders is None:
            self.ignored["SET_MODE"] += 1
            return
        msg = item.msg
        result, then = self._order(v, self._mode_order(v, float(msg.base_mode), float(msg.custom_mode)), "SET_MODE")
        ack = mavlink2.MAVLink_command_ack_message(
            mavlink2.MAVLINK_MSG_ID_SET_MODE, result, 0, 0, item.sysid, item.compid
        )
        self._reply([v.enc.encode(ack), *then], addr)

    def _position_target(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        made = position_target_order(item.msg, self.scenario.home) if self.orders is not None else None
        if made is None:
            self.ignored[
                "SET_POSITION_TARGET_GLOBAL_INT: no position" if self.orders else "SET_POSITION_TARGET_GLOBAL_INT"
            ] += 1
            return
        _, then = self._order(v, made, "SET_POSITION_TARGET_GLOBAL_INT")  # no ACK in the protocol: a refusal says why
        if then:
            self._reply(then, addr)

    # --- the mission protocol --------------------------------------------------------------------

    def _mission_ack(self, v: _Vehicle, item: OtherDecoded, result: int, mission_type: int = 0) -> bytes:
        ack = mavlink2.MAVLink_mission_ack_message(item.sysid, item.compid, result, mission_type)
        return v.enc.encode(ack)

    def _mission_count(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        msg = item.msg
        mission_type = int(getattr(msg, "mission_type", 0))
        count = int(msg.count)
        if self.orders is None or mission_type != mavlink2.MAV_MISSION_TYPE_MISSION or not v.leader:
            why = (
                "this bridge takes no missions" if self.orders is None
                else f"vehicle {v.sysid} is a wingman: only the leader flies a mission" if not v.leader
                else "only missions (no fences, no rally points)"
            )  # fmt: skip
            result = mavlink2.MAV_MISSION_DENIED if not v.leader else mavlink2.MAV_MISSION_UNSUPPORTED
            self.orders_refused[f"MISSION_COUNT: {mavlink2.enums['MAV_MISSION_RESULT'][result].name}"] += 1
            self._reply(
                [
                    self._mission_ack(v, item, result, mission_type),
                    self._statustext(v, why, mavlink2.MAV_SEVERITY_WARNING),
                ],
                addr,
            )
            return
        if count > MAX_MISSION_ITEMS:
            self.orders_refused["MISSION_COUNT: MAV_MISSION_NO_SPACE"] += 1
            self._reply([self._mission_ack(v, item, mavlink2.MAV_MISSION_NO_SPACE)], addr)
            return
        if count <= 0:
            v.mission, v.upload = (), None
            self._reply([self._mission_ack(v, item, mavlink2.MAV_MISSION_ACCEPTED)], addr)
            return
        v.upload = _Upload(count)
        self._request_item(v, item, addr)

    def _request_item(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        assert v.upload is not None
        seq = len(v.upload.items)
        self._reply([v.enc.encode(mavlink2.MAVLink_mission_request_int_message(item.sysid, item.compid, seq, 0))], addr)

    def _mission_item(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        msg = item.msg
        if int(msg.current) == GUIDED_ITEM:  # ArduPilot's guided target (MAVProxy's ``guided``)
            if self.orders is None:
                self.ignored["MISSION_ITEM: guided"] += 1
                return
            lat, lon = latlon_of(msg)
            result, then = self._order(
                v, guided_order(float(lat), float(lon), self.scenario.home), f"{msg.get_type()} (guided)"
            )
            ok = mavlink2.MAV_MISSION_ACCEPTED if result == mavlink2.MAV_RESULT_ACCEPTED else mavlink2.MAV_MISSION_ERROR
            self._reply([self._mission_ack(v, item, ok), *then], addr)
            return
        up = v.upload
        if up is None or int(getattr(msg, "mission_type", 0)) != mavlink2.MAV_MISSION_TYPE_MISSION:
            self.ignored[f"{msg.get_type()}: no upload under way"] += 1
            return
        if int(msg.seq) != len(up.items):
            self._request_item(v, item, addr)  # out of sequence: ask again for the one it waits for
            return
        got = item_of(msg, self.scenario.home)
        if not isinstance(got, MissionItem):
            v.upload = None
            self.orders_refused[f"MISSION_ITEM: {mavlink2.enums['MAV_MISSION_RESULT'][got[0]].name}"] += 1
            self._reply(
                [self._mission_ack(v, item, got[0]), self._statustext(v, got[1], mavlink2.MAV_SEVERITY_WARNING)], addr
            )
            return
        up.items.append(got)
        if len(up.items) < up.count:
            self._request_item(v, item, addr)
            return
        v.upload = None
        mission = tuple(up.items)
        assert self.orders is not None
        why = self.orders.problem(v.sysid, Order("mission", items=mission))
        if why is not None:
            self.orders_refused["MISSION_ITEM: MAV_MISSION_INVALID"] += 1
            self._reply(
                [
                    self._mission_ack(v, item, mavlink2.MAV_MISSION_INVALID),
                    self._statustext(v, why, mavlink2.MAV_SEVERITY_WARNING),
                ],
                addr,
            )
            return
        v.mission, v.mission_seq = mission, 0
        if self._on_event is not None:
            self._later.append(functools.partial(self._on_event, "gcs_mission", sysid=v.sysid, items=len(mission)))
        self._reply([self._mission_ack(v, item, mavlink2.MAV_MISSION_ACCEPTED)], addr)

    def _mission_request(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        msg = item.msg
        seq = int(msg.seq)
        if int(getattr(msg, "mission_type", 0)) != mavlink2.MAV_MISSION_TYPE_MISSION or not 0 <= seq < len(v.mission):
            self.ignored[f"{msg.get_type()}: no such item"] += 1
            return
        as_int = msg.get_type() == "MISSION_REQUEST_INT"
        out = item_message(v.mission[seq], seq, self.scenario.home, (item.sysid, item.compid), as_int)
        self._reply([v.enc.encode(out)], addr)

    def _mission_clear_all(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        mission_type = int(getattr(item.msg, "mission_type", 0))
        if mission_type in (mavlink2.MAV_MISSION_TYPE_MISSION, mavlink2.MAV_MISSION_TYPE_ALL):
            v.mission, v.upload = (), None
        self._reply([self._mission_ack(v, item, mavlink2.MAV_MISSION_ACCEPTED, mission_type)], addr)

    def _mission_set_current(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        seq = int(item.msg.seq)
        if self.orders is None or not v.mission or not 0 <= seq < len(v.mission):
            self.ignored["MISSION_SET_CURRENT: no such item"] += 1
            return
        _, then = self._order(v, Order("mission", items=v.mission, start=seq), "MISSION_SET_CURRENT")
        if then:
            self._reply(then, addr)

    def _command_result(self, v: _Vehicle, command: int, param1: float) -> tuple[int, list[bytes]]:
        if command == mavlink2.MAV_CMD_REQUEST_AUTOPILOT_CAPABILITIES:
            return mavlink2.MAV_RESULT_ACCEPTED, [autopilot_version_frame(v.sysid, encoder=v.enc)]
        if command != mavlink2.MAV_CMD_REQUEST_MESSAGE:
            return mavlink2.MAV_RESULT_UNSUPPORTED, []  # this SITL takes no commands from ground stations
        if not (math.isfinite(param1) and param1 == int(param1) and int(param1) in REQUESTABLE):
            return mavlink2.MAV_RESULT_DENIED, []
        msg_id = int(param1)
        if msg_id == mavlink2.MAVLINK_MSG_ID_AUTOPILOT_VERSION:
            return mavlink2.MAV_RESULT_ACCEPTED, [autopilot_version_frame(v.sysid, encoder=v.enc)]
        if msg_id == mavlink2.MAVLINK_MSG_ID_HOME_POSITION:
            return mavlink2.MAV_RESULT_ACCEPTED, origin_frames(v.sysid, self.scenario.home, encoder=v.enc)[1:]
        if msg_id == mavlink2.MAVLINK_MSG_ID_HEARTBEAT:
            if v.mode_code is None:
                return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED, []
            return mavlink2.MAV_RESULT_ACCEPTED, [v.enc.heartbeat(v.mode_code)]
        report = v.report_pending or v.report_last  # GLOBAL_POSITION_INT
        if report is None:
            return mavlink2.MAV_RESULT_TEMPORARILY_REJECTED, []
        frames = position_frames(report, self.scenario.home, relative_alt_m=self.relative_alt_m, encoder=v.enc)
        return mavlink2.MAV_RESULT_ACCEPTED, frames[:1]

    def _mission_request_list(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        mission_type = int(getattr(item.msg, "mission_type", 0))
        n = len(v.mission) if mission_type == mavlink2.MAV_MISSION_TYPE_MISSION else 0
        count = mavlink2.MAVLink_mission_count_message(item.sysid, item.compid, n, mission_type)
        self._reply([v.enc.encode(count)], addr)

    def _ftp(self, v: _Vehicle, item: OtherDecoded, addr: Address) -> None:
        payload = ftp_reply(item.msg.payload)
        if payload is None:
            self.ignored["FILE_TRANSFER_PROTOCOL: not a request"] += 1
            return
        now = self._wall()
        v.ftp_tokens = min(float(FTP_BURST), v.ftp_tokens + max(0.0, now - v.ftp_at) / MIN_INTERVAL_S)
        v.ftp_at = now
        if v.ftp_tokens < 1.0:
            self.dropped["ftp reply"] += 1
            return
        v.ftp_tokens -= 1.0
        reply = mavlink2.MAVLink_file_transfer_protocol_message(0, item.sysid, item.compid, payload)
        self._reply([v.enc.encode(reply)], addr)

    _HANDLERS: dict[int, Callable[[GcsBridge, _Vehicle, OtherDecoded, Address], None]] = {
        mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_LIST: _param_request_list,
        mavlink2.MAVLINK_MSG_ID_PARAM_REQUEST_READ: _param_request_read,
        mavlink2.MAVLINK_MSG_ID_PARAM_SET: _param_set,
        mavlink2.MAVLINK_MSG_ID_COMMAND_LONG: _command,
        mavlink2.MAVLINK_MSG_ID_COMMAND_INT: _command,
        mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_LIST: _mission_request_list,
        mavlink2.MAVLINK_MSG_ID_FILE_TRANSFER_PROTOCOL: _ftp,
        mavlink2.MAVLINK_MSG_ID_SET_MODE: _set_mode,
        mavlink2.MAVLINK_MSG_ID_SET_POSITION_TARGET_GLOBAL_INT: _position_target,
        mavlink2.MAVLINK_MSG_ID_MISSION_COUNT: _mission_count,
        mavlink2.MAVLINK_MSG_ID_MISSION_ITEM_INT: _mission_item,
        mavlink2.MAVLINK_MSG_ID_MISSION_ITEM: _mission_item,
        mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST_INT: _mission_request,
        mavlink2.MAVLINK_MSG_ID_MISSION_REQUEST: _mission_request,
        mavlink2.MAVLINK_MSG_ID_MISSION_CLEAR_ALL: _mission_clear_all,
        mavlink2.MAVLINK_MSG_ID_MISSION_SET_CURRENT: _mission_set_current,
    }

    # --- for the ground's summary ---------------------------------------------------------------

    def stats(self) -> dict[str, Any]:
        """The counters as plain JSON-ready dicts (e.g. for summary.json)."""
        with self._lock:
            return {
                "target": self.target,
                "datagrams": self.datagrams,
                "sent": dict(sorted(self.sent.items())),
                "received": dict(sorted(self.received.items())),
                "rejected": {f"{r}:{s}": n for (r, s), n in sorted(dict(self.rejected).items(), key=str)},
                "dropped": dict(sorted(self.dropped.items())),
                "ignored": dict(sorted(self.ignored.items())),
                "refused": dict(sorted(self.refused.items())),
                "errors": dict(sorted(self.errors.items())),
                "orders_taken": dict(sorted(self.orders_taken.items())),
                "orders_refused": dict(sorted(self.orders_refused.items())),
            }
