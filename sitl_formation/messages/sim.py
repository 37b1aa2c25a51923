"""The sim plane's messages between processes, as typed values with one wire form each.

Every message the ground, the vehicles, ``sitl-formation link`` and the monitors
exchange on the sim plane is a frozen dataclass here, with ``encode() -> bytes``
(JSON, the keys the processes have always used) and a classmethod
``decode(bytes)`` that checks every field (type, finiteness, range) and raises
:class:`~sitl_formation.errors.MessageError` naming the field, and nothing else,
on any bytes. The ranges are :mod:`sitl_formation.limits`' (a fault's loss and
latency, sysids, a command id's length, the commands a tick carries, a true
state's speed and position), the scenario's own, so that every receiver refuses
what the scenario would. The checks that need the flight (is this sysid one of
the scenario's, is this tick before the end) are the receiver's.

=====================  ==============  ===========================================
message                plane           who
=====================  ==============  ===========================================
:class:`Tick`          ``sim/tick``    ground -> vehicles: tick ``k``, live set, faults, truth, orders
:class:`Stop`          ``sim/tick``    ground -> vehicles: the flight is over
:class:`RejoinReply`   ``sim/tick``    ground -> a rejoining vehicle: its last tick, state after it
:class:`TickDone`      ``sim/done``    vehicle -> ground: the tick's true states, figures, counters
:class:`Ready`         ``sim/ready``   vehicle -> ground: up, every peer heard on v2v
:class:`RejoinRequest` ``sim/ready``   vehicle -> ground: a restarted vehicle asks where it was
:class:`LinkCommand`   ``sim/ctl``     CLI -> ground (and, inside a tick, ground -> vehicles)
:class:`Status`        ``sim/status``  ground -> monitors: the supervisor's snapshot
=====================  ==============  ===========================================

:func:`decode_tick_plane` and :func:`decode_ready_plane` tell apart the messages
that share a plane. This module imports only the standard library, the error
types, :mod:`sitl_formation.limits`, :mod:`.types` and the leader's orders
(:mod:`sitl_formation.guidance.orders`): nothing of transports,
processes, numerics or analysis.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable, Mapping
from dataclasses import dataclass, field
from dataclasses import fields as dataclasses_fields
from typing import Any, ClassVar, Literal, NoReturn, Self, SupportsFloat, cast

from sitl_formation.errors import MessageError
from sitl_formation.guidance.orders import LOITER_RADIUS_M, MAX_MISSION_ITEMS, MissionItem, Order
from sitl_formation.limits import (
    COMMAND_ID_MAX_CHARS,
    LOSS_MAX,
    MAX_COMMANDS_PER_TICK,
    MAX_LATENCY_S,
    POS_MAX_M,
    SYSID_MIN,
    V_MAX_MPS,
)
from sitl_formation.limits import SYSID_MAX as VEHICLE_SYSID_MAX
from sitl_formation.messages.types import MODE_CODES, ModeChange
from sitl_formation.names import MISSION_KINDS, ORDER_KINDS, MissionKind, Mode, OrderKind

INT_MAX = 2**53
"""Integers beyond this do not survive a ``float()`` (and ``math.isfinite`` raises on them)."""
SYSID_MAX = 255
"""MAVLink system ids are 1..255."""
MAX_ORDERS_PER_TICK = 8
"""The most leader orders one tick carries (the newest, repeated: :class:`TickOrder`)."""

LinkAction = Literal["kill", "restore", "degrade", "stop", "formation"]
LINK_ACTIONS: tuple[LinkAction, ...] = ("kill", "restore", "degrade", "stop", "formation")
FORMATION_PATTERNS = ("vee", "echelon", "line")
"""The patterns of a ``formation`` command (``sitl-formation formation set``)."""

State = tuple[float, float, float, float]
"""A vehicle state ``[V m/s, psi rad, x north m, y east m]``."""
Input = tuple[float, float]
"""A command ``[u1, u2]`` (m/s^2)."""


def as_state(values: Iterable[SupportsFloat]) -> State:
    """A state of four numbers (a numpy array's, say) as the messages carry it."""
    a, b, c, d = (float(v) for v in values)
    return (a, b, c, d)


def as_input(values: Iterable[SupportsFloat]) -> Input:
    """A command of two numbers as the messages carry it."""
    a, b = (float(v) for v in values)
    return (a, b)


# --- field checks: each names the message and the field it refuses ------------------------------------------------
def _load(name: str, data: bytes) -> Any:
    if not isinstance(data, (bytes, bytearray, memoryview)):
        raise MessageError(name, "(bytes)", f"not bytes: {type(data).__name__}")
    try:
        return json.loads(bytes(data))
    except (ValueError, RecursionError) as e:  # UnicodeDecodeError and JSONDecodeError are ValueErrors
        raise MessageError(name, "(bytes)", f"not JSON: {e}") from None


def _object(name: str, obj: Any, where: str = "(message)") -> dict[str, Any]:
    if not isinstance(obj, dict):
        raise MessageError(name, where, f"not a JSON object: {type(obj).__name__}")
    return cast(dict[str, Any], obj)


def _is_int(v: Any) -> bool:
    return type(v) is int and -INT_MAX <= v <= INT_MAX


def _is_number(v: Any) -> bool:
    """A JSON number that is finite and survives ``float()``: an int of at most 2**53, or a finite float."""
    if type(v) is int:
        return -INT_MAX <= v <= INT_MAX
    return type(v) is float and math.isfinite(v)


def _int(name: str, where: str, v: Any, lo: int = -INT_MAX, hi: int = INT_MAX) -> int:
    if not _is_int(v):
        raise MessageError(name, where, f"not an integer: {_brief(v)}")
    if not lo <= v <= hi:
        raise MessageError(name, where, f"out of [{lo}, {hi}]: {v}")
    return int(v)


def _number(name: str, where: str, v: Any, lo: float = -math.inf, hi: float = math.inf) -> float:
    if not _is_number(v):
        raise MessageError(name, where, f"not a finite number: {_brief(v)}")
    x = float(v)
    if not lo <= x <= hi:
        raise MessageError(name, where, f"out of [{lo}, {hi}]: {x}")
    return x


def _bool(name: str, where: str, v: Any) -> bool:
    if type(v) is not bool:
        raise MessageError(name, where, f"not true or false: {_brief(v)}")
    return v


def _list(name: str, where: str, v: Any, max_len: int | None = None) -> list[Any]:
    if not isinstance(v, list):
        raise MessageError(name, where, f"not a list: {_brief(v)}")
    if max_len is not None and len(v) > max_len:
        raise MessageError(name, where, f"more than {max_len} items: {len(v)}")
    return v


def _vector(name: str, where: str, v: Any, n: int) -> tuple[float, ...]:
    items = _list(name, where, v)
    if len(items) != n:
        raise MessageError(name, where, f"{len(items)} values, not {n}")
    return tuple(_number(name, f"{where}[{i}]", x) for i, x in enumerate(items))


def _state(name: str, where: str, v: Any) -> State:
    a, b, c, d = _vector(name, where, v, 4)
    return (a, b, c, d)


def _true_state(name: str, where: str, v: Any) -> State:
    """A vehicle's true state: |V| <= V_MAX_MPS, |x|, |y| <= POS_MAX_M, psi any angle (the plant's is unwrapped).
    The ground relays what it takes to every radar, so it takes only what every vehicle takes."""
    x = _state(name, where, v)
    for i, bound in ((0, V_MAX_MPS), (2, POS_MAX_M), (3, POS_MAX_M)):  # speed, north, east
        if not abs(x[i]) <= bound:
            raise MessageError(name, f"{where}[{i}]", f"out of [{-bound}, {bound}]: {x[i]}")
    return x


def _input(name: str, where: str, v: Any) -> Input:
    a, b = _vector(name, where, v, 2)
    return (a, b)


def _sysid(name: str, where: str, v: Any) -> int:
    return _int(name, where, v, 1, SYSID_MAX)


def _vehicle(name: str, where: str, v: Any) -> int:
    """A vehicle's sysid: in the scenario's range (the monitor, the CLI and the ground are above it)."""
    return _int(name, where, v, SYSID_MIN, VEHICLE_SYSID_MAX)


def _mode(name: str, where: str, v: Any) -> Mode | None:
    if v is not None and not (isinstance(v, str) and v in MODE_CODES):
        raise MessageError(name, where, f"not a mode ({', '.join(str(m) for m in MODE_CODES)}): {_brief(v)}")
    mode: Mode | None = v
    return mode


def _brief(v: Any) -> str:
    text = repr(v)
    return text if len(text) <= 40 else text[:37] + "..."


class SimMessage:
    """What every sim-plane message has: its name in errors, its JSON value, its bytes and its decoder."""

    NAME: ClassVar[str] = "message"

    def to_json(self) -> Any:
        """The JSON value of the message (keys as on the wire)."""
        raise NotImplementedError

    def encode(self) -> bytes:
        """The message's bytes on the wire (JSON)."""
        return json.dumps(self.to_json()).encode()

    @classmethod
    def from_json(cls, obj: Any) -> Self:
        """The message of a JSON value; MessageError naming the first field it refuses."""
        raise NotImplementedError

    @classmethod
    def decode(cls, data: bytes) -> Self:
        """The message of ``data``; MessageError (and nothing else) on any bytes that are not one."""
        return cls.from_json(_load(cls.NAME, data))


# --- ground -> vehicles: sim/tick ------------------------------------------------------------------------------------
@dataclass(frozen=True)
class LinkCommand(SimMessage):
    """A runtime link fault (or ``stop``) from ``sitl-formation link``, or a new formation from ``sitl-formation
    formation set``; the ground relays it inside a tick (the vehicles apply a fault; a formation is the leader's,
    as an order: the tick carries the command only as its acknowledgement).

    ``src`` / ``dst`` (``from`` / ``to`` on the wire): the directed link's ends, None for all. ``loss`` in
    [0, 1] and ``latency_s`` >= 0 for ``degrade``; ``hard``: a real transport outage of the vehicles in
    ``sysids`` (None: all) instead of the radio model's. ``pattern``, ``spacing_m`` and ``side`` for
    ``formation``. ``id`` makes repeats recognisable.
    """

    action: LinkAction
    id: str | int | float | None = None
    src: int | None = None
    dst: int | None = None
    loss: float | None = None
    latency_s: float | None = None
    hard: bool = False
    sysids: tuple[int, ...] | None = None
    pattern: str | None = None
    spacing_m: float | None = None
    side: str | None = None

    NAME: ClassVar[str] = "link command"

    def to_json(self) -> dict[str, Any]:
        out: dict[str, Any] = {"id": self.id, "action": self.action, "from": self.src, "to": self.dst}
        if self.loss is not None:
            out["loss"] = self.loss
        if self.latency_s is not None:
            out["latency_s"] = self.latency_s
        if self.hard:
            out["hard"] = True
            out["sysids"] = None if self.sysids is None else list(self.sysids)
        if self.action == "formation":
            out.update(pattern=self.pattern, spacing_m=self.spacing_m, side=self.side)
        return out

    @classmethod
    def from_json(cls, obj: Any, where: str = "") -> LinkCommand:
        n = cls.NAME
        msg = _object(n, obj, where.rstrip(".") or "(message)")
        action = msg.get("action")
        if action not in LINK_ACTIONS:
            raise MessageError(n, where + "action", f"not one of {', '.join(LINK_ACTIONS)}: {_brief(action)}")
        ident = msg.get("id")
        if not (ident is None or isinstance(ident, str) or _is_number(ident)):
            raise MessageError(n, where + "id", f"not a string, a finite number or null: {_brief(ident)}")
        if isinstance(ident, str) and len(ident) > COMMAND_ID_MAX_CHARS:
            raise MessageError(n, where + "id", f"longer than {COMMAND_ID_MAX_CHARS} characters: {len(ident)}")
        ends = [None if msg.get(k) is None else _vehicle(n, where + k, msg[k]) for k in ("from", "to")]
        loss = None if msg.get("loss") is None else _number(n, where + "loss", msg["loss"], 0.0, LOSS_MAX)
        latency = (
            None
            if msg.get("latency_s") is None
            else _number(n, where + "latency_s", msg["latency_s"], 0.0, MAX_LATENCY_S)
        )
        hard = msg.get("hard")
        hard = False if hard is None else _bool(n, where + "hard", hard)
        raw = msg.get("sysids")
        sysids = (
            None
            if raw is None
            else tuple(
                _vehicle(n, f"{where}sysids[{i}]", s)
                for i, s in enumerate(_list(n, where + "sysids", raw, VEHICLE_SYSID_MAX))
            )
        )
        pattern = spacing = side = None
        if action == "formation":
            pattern = msg.get("pattern")
            if pattern not in FORMATION_PATTERNS:
                raise MessageError(
                    n, where + "pattern", f"not one of {', '.join(FORMATION_PATTERNS)}: {_brief(pattern)}"
                )
            spacing = _number(n, where + "spacing_m", msg.get("spacing_m"), 0.0, POS_MAX_M)
            if spacing <= 0.0:
                raise MessageError(n, where + "spacing_m", f"not > 0: {_brief(spacing)}")
            side = msg.get("side") or "right"
            if side not in ("right", "left"):
                raise MessageError(n, where + "side", f"not right or left: {_brief(side)}")
        return cls(
            cast(LinkAction, action), ident, ends[0], ends[1], loss, latency, hard, sysids, pattern, spacing, side
        )


# --- ground -> the leader, inside a tick: an order -------------------------------------------------------------------
_ITEM_FIELDS = ("x_m", "y_m", "radius_m", "time_s")


def _order_json(order: Order) -> dict[str, Any]:
    out: dict[str, Any] = {"command": order.command}
    if order.command == "guided":
        out.update(x_m=order.x_m, y_m=order.y_m)
    if order.command in ("guided", "loiter"):
        out["loiter_radius_m"] = order.loiter_radius_m
    if order.command == "slot":
        out["slot_m"] = list(order.slot_m)
    if order.command == "formation":
        out["slots"] = [list(e) for e in order.slots]
    if order.command == "mission":
        out["start"] = order.start
        out["items"] = [
            {"kind": it.kind, "jump_to": it.jump_to, "repeat": it.repeat}
            if it.kind == "jump"
            else {"kind": it.kind, **{k: getattr(it, k) for k in _ITEM_FIELDS}}
            for it in order.items
        ]
    return out


def _order(name: str, where: str, obj: Any) -> Order:
    """An order's wire form, its types and the bounds every scenario shares checked (the receiver checks it
    against its scenario: :func:`~sitl_formation.guidance.orders.order_problem`)."""
    msg = _object(name, obj, where.rstrip(".") or "(message)")
    command = msg.get("command")
    if command not in ORDER_KINDS:
        raise MessageError(name, where + "command", f"not one of {', '.join(ORDER_KINDS)}: {_brief(command)}")
    x = _number(name, where + "x_m", msg.get("x_m", 0.0), -POS_MAX_M, POS_MAX_M)
    y = _number(name, where + "y_m", msg.get("y_m", 0.0), -POS_MAX_M, POS_MAX_M)
    radius = _number(name, where + "loiter_radius_m", msg.get("loiter_radius_m", LOITER_RADIUS_M), 0.0, POS_MAX_M)
    raw = _list(name, where + "items", msg.get("items", []), MAX_MISSION_ITEMS)
    items = []
    for i, it in enumerate(raw):
        at = f"{where}items[{i}]."
        row = _object(name, it, at.rstrip("."))
        kind = row.get("kind")
        if kind not in MISSION_KINDS:
            raise MessageError(name, at + "kind", f"not one of {', '.join(MISSION_KINDS)}: {_brief(kind)}")
        values = {k: _number(name, at + k, row.get(k, 0.0), -POS_MAX_M, POS_MAX_M) for k in _ITEM_FIELDS}
        jump_to = _int(name, at + "jump_to", row.get("jump_to", 0), 0, MAX_MISSION_ITEMS)
        repeat = _int(name, at + "repeat", row.get("repeat", 0), -1, INT_MAX)
        items.append(MissionItem(cast(MissionKind, kind), **values, jump_to=jump_to, repeat=repeat))
    start = _int(name, where + "start", msg.get("start", 0), 0, MAX_MISSION_ITEMS)
    slot = _slot(name, where + "slot_m", msg["slot_m"]) if "slot_m" in msg else (0.0, 0.0)
    slots = []
    for i, e in enumerate(_list(name, where + "slots", msg.get("slots", []), VEHICLE_SYSID_MAX)):
        entry = _list(name, f"{where}slots[{i}]", e)
        if len(entry) != 3:
            raise MessageError(name, f"{where}slots[{i}]", f"{len(entry)} values, not 3 ([sysid, forward, right])")
        fwd, right = _slot(name, f"{where}slots[{i}][1:3]", entry[1:])
        slots.append((_vehicle(name, f"{where}slots[{i}][0]", entry[0]), fwd, right))
    return Order(cast(OrderKind, command), x, y, radius, tuple(items), start, slot, tuple(slots))


@dataclass(frozen=True)
class TickOrder:
    """An order to the leader ``sysid`` (a ground station's, through the ground), ``id`` counting the flight's
    orders from 1: a tick repeats the orders of the ticks just before it (a real-time vehicle may miss a
    tick), and the leader takes each id once, at the first tick that carries it."""

    id: int
    sysid: int
    order: Order

    def to_json(self) -> dict[str, Any]:
        return {"id": self.id, "to": self.sysid, **_order_json(self.order)}

    @classmethod
    def from_json(cls, obj: Any, where: str) -> TickOrder:
        n = Tick.NAME
        msg = _object(n, obj, where.rstrip("."))
        return cls(_int(n, where + "id", msg.get("id"), 1, INT_MAX), _vehicle(n, where + "to", msg.get("to")),
                   _order(n, where, msg))  # fmt: skip


@dataclass(frozen=True)
class TruthRow:
    """One live vehicle's true state in a tick (what the radars see), and whether it sent v2v the tick before."""

    sysid: int
    x: State
    published: bool

    def to_json(self) -> list[Any]:
        return [self.sysid, *self.x, self.published]

    @classmethod
    def from_json(cls, obj: Any, where: str) -> TruthRow:
        n = Tick.NAME
        row = _list(n, where, obj)
        if len(row) != 6:
            raise MessageError(n, where, f"{len(row)} values, not 6 ([sysid, V, psi, x, y, published])")
        sysid = _vehicle(n, f"{where}[0]", row[0])
        return cls(sysid, _true_state(n, where + "[1:5]", row[1:5]), _bool(n, f"{where}[5]", row[5]))


@dataclass(frozen=True)
class Tick(SimMessage):
    """Tick ``k`` at sim time ``t_ms``: the live vehicles, the runtime faults due, the truth the radars see.

    ``t_ms`` is informative (``k`` times the scenario's step is the tick's time): None when not given.
    ``truth`` holds at most one row per vehicle (a vehicle the ground has not heard yet has none).
    """

    k: int
    t_ms: int | None
    live: tuple[int, ...]
    faults: tuple[LinkCommand, ...] = ()
    truth: tuple[TruthRow, ...] = ()
    orders: tuple[TickOrder, ...] = ()

    NAME: ClassVar[str] = "tick"

    def to_json(self) -> Any:
        head: dict[str, Any] = {"k": self.k} if self.t_ms is None else {"k": self.k, "t_ms": self.t_ms}
        out = {
            **head,
            "live": list(self.live),
            "faults": [f.to_json() for f in self.faults],
            "truth": [r.to_json() for r in self.truth],
        }
        if self.orders:
            out["orders"] = [o.to_json() for o in self.orders]
        return out

    @classmethod
    def from_json(cls, obj: Any) -> Tick:
        n = cls.NAME
        msg = _object(n, obj)
        k = _int(n, "k", msg.get("k"), 0, INT_MAX)
        t_ms = _int(n, "t_ms", msg["t_ms"], 0, INT_MAX) if "t_ms" in msg else None
        live = tuple(
            _vehicle(n, f"live[{i}]", s) for i, s in enumerate(_list(n, "live", msg.get("live"), VEHICLE_SYSID_MAX))
        )
        faults = tuple(
            LinkCommand.from_json(f, f"faults[{i}].")
            for i, f in enumerate(_list(n, "faults", msg.get("faults", []), MAX_COMMANDS_PER_TICK))
        )
        rows = _list(n, "truth", msg.get("truth"), VEHICLE_SYSID_MAX)
        truth = tuple(TruthRow.from_json(r, f"truth[{i}]") for i, r in enumerate(rows))
        seen: set[int] = set()
        for i, r in enumerate(truth):
            if r.sysid in seen:
                raise MessageError(n, f"truth[{i}][0]", f"a second row of vehicle {r.sysid}")
            seen.add(r.sysid)
        raw = _list(n, "orders", msg.get("orders", []), MAX_ORDERS_PER_TICK)
        orders = tuple(TickOrder.from_json(o, f"orders[{i}].") for i, o in enumerate(raw))
        return cls(k, t_ms, live, faults, truth, orders)


@dataclass(frozen=True)
class Stop(SimMessage):
    """The flight is over: vehicles end."""

    NAME: ClassVar[str] = "stop"

    def to_json(self) -> Any:
        return {"k": -1, "stop": True}

    @classmethod
    def from_json(cls, obj: Any) -> Stop:
        if _object(cls.NAME, obj).get("stop") is not True:
            raise MessageError(cls.NAME, "stop", "not true")
        return cls()


@dataclass(frozen=True)
class RejoinReply(SimMessage):
    """The ground's answer to the process ``pid`` rejoining as ``sysid``: its last tick done ``k`` (-1: none)
    and its true state after it."""

    sysid: int
    pid: int
    k: int
    x_next: State

    NAME: ClassVar[str] = "rejoin reply"

    def to_json(self) -> Any:
        return {"rejoin": self.sysid, "pid": self.pid, "k": self.k, "x_next": list(self.x_next)}

    @classmethod
    def from_json(cls, obj: Any) -> RejoinReply:
        n = cls.NAME
        msg = _object(n, obj)
        return cls(
            _sysid(n, "rejoin", msg.get("rejoin")),
            _int(n, "pid", msg.get("pid"), 1),
            _int(n, "k", msg.get("k"), -1),
            _true_state(n, "x_next", msg.get("x_next")),
        )


def decode_tick_plane(data: bytes) -> Tick | Stop | RejoinReply:
    """What came on ``sim/tick``: a rejoin answer (it has ``rejoin``), a stop (``stop`` true) or a tick."""
    obj = _load(Tick.NAME, data)
    msg = _object(Tick.NAME, obj)
    if "rejoin" in msg:
        return RejoinReply.from_json(msg)
    if msg.get("stop") is True:
        return Stop()
    return Tick.from_json(msg)


# --- vehicles -> ground: sim/done, sim/ready -----------------------------------------------------------------------
@dataclass(frozen=True)
class V2VCounts:
    """A vehicle's v2v reports so far: sent (one per peer), delivered to its brain, dropped by the radio;
    ``superseded``: datagrams of peers it did not decode, a newer one of the same peer having come with it
    (real time, a vehicle that fell behind: :func:`vehicles.v2v.newest_of_each`)."""

    sent: int = 0
    delivered: int = 0
    dropped: int = 0
    superseded: int = 0

    def to_json(self) -> dict[str, int]:
        out = {"sent": self.sent, "delivered": self.delivered, "dropped": self.dropped}
        if self.superseded:
            out["superseded"] = self.superseded
        return out

    @classmethod
    def read(cls, name: str, where: str, obj: Any) -> V2VCounts:
        """The counts of the JSON object ``obj`` (at ``where`` in message ``name``), each a non-negative
        integer; a count that is missing is 0."""
        counts = _object(name, obj, where)
        keys = ("sent", "delivered", "dropped", "superseded")
        return cls(*(_int(name, f"{where}.{key}", counts.get(key, 0), 0) for key in keys))


@dataclass(frozen=True)
class TickDone(SimMessage):
    """Vehicle ``sysid`` flew tick ``k``: its true state before and after, what its brain did, its counters.

    ``x`` / ``x_next``: true states at ``t_k`` / ``t_{k+1}``; ``x_est`` the brain's estimate; ``u`` the
    command applied, ``u_solver`` the solver's first input before clipping; ``mode`` how it follows its
    leader (None: the leader); ``published``: it sent v2v; ``delivered``: v2v reports its brain got this
    tick; ``coasted``: it did not fly this tick (real time, late: the plant flew on under the last command
    held, the estimate predicted across it, nothing solved or sent). The counters are the process's totals:
    ``rejected`` frames its decoder refused (and datagrams lost to a full inlet), ``bad_ticks`` sim messages it
    refused, ``self_paced`` ticks flown on its own clock, ``coasted_ticks`` ticks coasted;
    ``refused`` every refusal of its receivers by ``"plane: reason"`` (at most :data:`MAX_REFUSAL_KEYS`).
    ``v2v_fault``: why its v2v transport is not open though it should be (a port taken during a hard
    outage, say; it retries), None when all is well. ``slot``: the slot a wingman flew (forward, right, m; a
    ground station may move it), None for the leader.
    """

    sysid: int
    k: int
    x: State
    x_next: State
    x_est: State
    u: Input
    u_solver: Input
    solve_time_s: float
    iterations: int
    mode: Mode | None
    mode_changes: tuple[ModeChange, ...] = ()
    published: bool = False
    delivered: int = 0
    rejected: int = 0
    v2v: V2VCounts = field(default_factory=V2VCounts)
    lockstep_timeouts: int = 0
    bad_ticks: int = 0
    self_paced: int = 0
    refused: tuple[tuple[str, int], ...] = ()
    v2v_fault: str | None = None
    coasted: bool = False
    coasted_ticks: int = 0
    slot: Pair | None = None

    NAME: ClassVar[str] = "tick-done"

    def to_json(self) -> Any:
        out = {
            "sysid": self.sysid,
            "k": self.k,
            "x": list(self.x),
            "x_next": list(self.x_next),
            "x_est": list(self.x_est),
            "u": list(self.u),
            "u_solver": list(self.u_solver),
            "solve_time_s": self.solve_time_s,
            "iterations": self.iterations,
            "mode": self.mode,
            "mode_changes": [{"time_ms": m.time_ms, "peer": m.peer, "mode": m.mode} for m in self.mode_changes],
            "published": self.published,
            "delivered": self.delivered,
            "rejected": self.rejected,
            "v2v": self.v2v.to_json(),
            "lockstep_timeouts": self.lockstep_timeouts,
            "bad_ticks": self.bad_ticks,
            "self_paced": self.self_paced,
        }
        if self.refused:  # only when there is something to say: a tick's message stays as short as it was
            out["refused"] = dict(self.refused)
        if self.v2v_fault is not None:
            out["v2v_fault"] = self.v2v_fault
        if self.coasted:
            out["coasted"] = True
        if self.coasted_ticks:
            out["coasted_ticks"] = self.coasted_ticks
        if self.slot is not None:
            out["slot"] = list(self.slot)
        return out

    @classmethod
    def from_json(cls, obj: Any) -> TickDone:
        n = cls.NAME
        msg = _object(n, obj)
        sysid = _sysid(n, "sysid", msg.get("sysid"))
        changes: list[ModeChange] = []
        for i, c in enumerate(_list(n, "mode_changes", msg.get("mode_changes"))):
            where = f"mode_changes[{i}]"
            c = _object(n, c, where)
            mode = _mode(n, where + ".mode", c.get("mode"))
            if mode is None:
                raise MessageError(n, where + ".mode", "null")
            changes.append(
                ModeChange(
                    _int(n, where + ".time_ms", c.get("time_ms"), 0),
                    sysid,
                    _sysid(n, where + ".peer", c.get("peer")),
                    mode,
                )
            )
        return cls(
            sysid=sysid,
            k=_int(n, "k", msg.get("k"), 0),
            x=_true_state(n, "x", msg.get("x")),
            x_next=_true_state(n, "x_next", msg.get("x_next")),
            x_est=_state(n, "x_est", msg.get("x_est")),
            u=_input(n, "u", msg.get("u")),
            u_solver=_input(n, "u_solver", msg.get("u_solver")),
            solve_time_s=_number(n, "solve_time_s", msg.get("solve_time_s"), 0.0),
            iterations=_int(n, "iterations", msg.get("iterations"), 0),
            mode=_mode(n, "mode", msg["mode"]) if "mode" in msg else _missing(n, "mode"),
            mode_changes=tuple(changes),
            published=_bool(n, "published", msg.get("published")),
            delivered=_int(n, "delivered", msg.get("delivered"), 0),
            rejected=_int(n, "rejected", msg.get("rejected", 0), 0),
            v2v=V2VCounts.read(n, "v2v", msg.get("v2v", {})),
            lockstep_timeouts=_int(n, "lockstep_timeouts", msg.get("lockstep_timeouts", 0), 0),
            bad_ticks=_int(n, "bad_ticks", msg.get("bad_ticks", 0), 0),
            self_paced=_int(n, "self_paced", msg.get("self_paced", 0), 0),
            refused=_refusals(n, "refused", msg.get("refused", {})),
            v2v_fault=_text_or_none(n, "v2v_fault", msg.get("v2v_fault")),
            coasted=_bool(n, "coasted", msg.get("coasted", False)),
            coasted_ticks=_int(n, "coasted_ticks", msg.get("coasted_ticks", 0), 0),
            slot=_opt(_slot, n, "slot", msg.get("slot")),
        )


MAX_REFUSAL_KEYS = 32
"""Refusal counters a tick-done message may carry (reasons by plane: a handful each)."""
MAX_TEXT = 200
"""Characters of a free-text field (a fault's description)."""


def _refusals(name: str, where: str, v: Any) -> tuple[tuple[str, int], ...]:
    obj = _object(name, v, where)
    if len(obj) > MAX_REFUSAL_KEYS:
        raise MessageError(name, where, f"more than {MAX_REFUSAL_KEYS} counters")
    out = []
    for key, n in sorted(obj.items()):
        if len(key) > MAX_TEXT:
            raise MessageError(name, where, f"a key longer than {MAX_TEXT} characters")
        out.append((key, _int(name, f"{where}.{key}", n, 0)))
    return tuple(out)


def _text_or_none(name: str, where: str, v: Any) -> str | None:
    if v is None:
        return None
    if not isinstance(v, str) or len(v) > MAX_TEXT:
        raise MessageError(name, where, f"not a string of at most {MAX_TEXT} characters: {_brief(v)}")
    return v


def _missing(name: str, where: str) -> NoReturn:
    raise MessageError(name, where, "missing")


@dataclass(frozen=True)
class Ready(SimMessage):
    """Process ``pid`` is up as vehicle ``sysid`` and has heard every peer on v2v; it flies the scenario whose
    :func:`~sitl_formation.config.scenario.scenario_digest` is ``scenario`` on the ``clock`` "lockstep" or
    "realtime" (the ground takes only a ready of its own scenario and clock: a host that joined with another is
    refused by name)."""

    sysid: int
    pid: int
    scenario: str
    clock: str

    NAME: ClassVar[str] = "ready"
    CLOCKS: ClassVar[tuple[str, ...]] = ("lockstep", "realtime")

    def to_json(self) -> Any:
        return {"sysid": self.sysid, "pid": self.pid, "scenario": self.scenario, "clock": self.clock}

    @classmethod
    def from_json(cls, obj: Any) -> Ready:
        n = cls.NAME
        msg = _object(n, obj)
        digest = msg.get("scenario")
        if not (isinstance(digest, str) and 0 < len(digest) <= 64 and all(c in "0123456789abcdef" for c in digest)):
            raise MessageError(n, "scenario", f"not a digest of 1 to 64 hex digits: {_brief(digest)}")
        clock = msg.get("clock")
        if clock not in cls.CLOCKS:
            raise MessageError(n, "clock", f"not one of {', '.join(cls.CLOCKS)}: {_brief(clock)}")
        return cls(_sysid(n, "sysid", msg.get("sysid")), _int(n, "pid", msg.get("pid"), 1), digest, str(clock))


@dataclass(frozen=True)
class RejoinRequest(SimMessage):
    """Process ``pid``, restarted as vehicle ``sysid`` in a real-time flight, asks where it was."""

    sysid: int
    pid: int

    NAME: ClassVar[str] = "rejoin request"

    def to_json(self) -> Any:
        return {"sysid": self.sysid, "pid": self.pid, "rejoin": True}

    @classmethod
    def from_json(cls, obj: Any) -> RejoinRequest:
        n = cls.NAME
        msg = _object(n, obj)
        if msg.get("rejoin") is not True:
            raise MessageError(n, "rejoin", "not true")
        return cls(_sysid(n, "sysid", msg.get("sysid")), _int(n, "pid", msg.get("pid"), 1))


def decode_ready_plane(data: bytes) -> Ready | RejoinRequest:
    """What came on ``sim/ready``: a rejoin request (``rejoin`` true) or a ready."""
    msg = _object(Ready.NAME, _load(Ready.NAME, data))
    if msg.get("rejoin") is True:
        return RejoinRequest.from_json(msg)
    return Ready.from_json(msg)


# --- ground -> monitors: sim/status ----------------------------------------------------------------------------------

Pair = tuple[float, float]
"""North and east, m."""


def _opt(fn: Any, name: str, where: str, v: Any) -> Any:
    return None if v is None else fn(name, where, v)


def _slot(name: str, where: str, v: Any) -> Pair:
    a, b = _vector(name, where, v, 2)
    if abs(a) > POS_MAX_M or abs(b) > POS_MAX_M:
        raise MessageError(name, where, f"beyond +-{POS_MAX_M:g} m: {_brief(v)}")
    return (a, b)


def _pair(name: str, where: str, v: Any) -> Pair:
    a, b = _vector(name, where, v, 2)
    return (a, b)


def _counts(name: str, where: str, v: Any) -> dict[str, int]:
    obj = _object(name, {} if v is None else v, where)
    return {str(k): _int(name, f"{where}.{k}", n, 0) for k, n in obj.items()}


@dataclass(frozen=True)
class VehicleStatus:
    """One vehicle's row of the ground's status snapshot: what the supervisor knows of it, as the monitor shows it.

    The one field list of a row: the supervisor builds these, :meth:`to_json` is the row of ``monitor --json``,
    :meth:`from_json` checks a row a monitor receives. A field an older ground did not send takes its default.
    """

    sysid: int
    role: str
    follows: int | None = None  # the sysid of the vehicle it follows (None for the leader)
    alive: bool = True  # not lost
    lost_since_s: float | None = None  # sim time it was declared lost (None when alive)
    mode: Mode | None = None  # toward its leader: the latest of HEARTBEAT and STATUSTEXT (None: leader / unknown)
    modes: Mapping[str, Mode] = field(default_factory=dict)  # toward each peer its STATUSTEXT named
    position_m: Pair | None = None  # its own estimate (telemetry), north / east m from home
    true_position_m: Pair | None = None  # true position at t_k of its latest done tick (sim plane)
    speed_mps: float | None = None  # estimated speed (telemetry)
    heading_deg: float | None = None  # estimated heading, [0, 360) clockwise from north (telemetry)
    formation_error_m: float | None = None  # wingmen: true position to its slot about the leader's true state
    formation_error_t_s: float | None = None  # sim time of that tick
    k: int | None = None  # its latest done tick
    solve_time_ms: float | None = None  # the solver's time of that tick
    solve_time_ms_median: float | None = None  # median over its last done ticks
    iterations: int | None = None  # solver iterations of that tick
    last_heard_s_ago: float | None = None  # ground sim time minus the sim time of the last frame heard from it
    last_heard_wall_s_ago: float | None = None  # the same in wall seconds
    rejected: Mapping[str, int] = field(default_factory=dict)  # frames claiming its sysid the ground refused
    refused_v2v: int = 0  # frames its own decoder refused (its latest done message)
    v2v: V2VCounts = field(default_factory=V2VCounts)  # its v2v counts (its latest done message)
    links: Mapping[str, Mapping[str, Any]] = field(default_factory=dict)  # incoming links unlike link_default
    overruns: int | None = None  # only if the ground gives per-vehicle counts

    def to_json(self) -> dict[str, Any]:
        """The row as JSON values, every key present but ``overruns`` (only when known)."""
        out: dict[str, Any] = {}
        for f in dataclasses_fields(self):
            v = getattr(self, f.name)
            if f.name == "overruns" and v is None:
                continue
            if isinstance(v, tuple):
                v = list(v)
            elif isinstance(v, V2VCounts):
                v = v.to_json()
            elif isinstance(v, Mapping):
                v = {k: dict(x) if isinstance(x, Mapping) else x for k, x in v.items()}
            out[f.name] = v
        return out

    @classmethod
    def from_json(cls, obj: Any, where: str = "vehicles[?]") -> VehicleStatus:
        n = Status.NAME
        r = _object(n, obj, where)
        w = where

        def num(key: str) -> float | None:
            return cast("float | None", _opt(_number, n, f"{w}.{key}", r.get(key)))

        def integer(key: str) -> int | None:
            return cast("int | None", _opt(_int, n, f"{w}.{key}", r.get(key)))

        modes = _object(n, r.get("modes") or {}, f"{w}.modes")
        links = _object(n, r.get("links") or {}, f"{w}.links")
        role = r.get("role")
        if not isinstance(role, str):
            raise MessageError(n, f"{w}.role", f"not a string: {_brief(role)}")
        return cls(
            sysid=_sysid(n, f"{w}.sysid", r.get("sysid")),
            role=role,
            follows=cast("int | None", _opt(_sysid, n, f"{w}.follows", r.get("follows"))),
            alive=_bool(n, f"{w}.alive", r.get("alive", True)),
            lost_since_s=num("lost_since_s"),
            mode=_mode(n, f"{w}.mode", r.get("mode")),
            modes={str(p): m for p, v in modes.items() if (m := _mode(n, f"{w}.modes.{p}", v)) is not None},
            position_m=cast("Pair | None", _opt(_pair, n, f"{w}.position_m", r.get("position_m"))),
            true_position_m=cast("Pair | None", _opt(_pair, n, f"{w}.true_position_m", r.get("true_position_m"))),
            speed_mps=num("speed_mps"),
            heading_deg=num("heading_deg"),
            formation_error_m=num("formation_error_m"),
            formation_error_t_s=num("formation_error_t_s"),
            k=integer("k"),
            solve_time_ms=num("solve_time_ms"),
            solve_time_ms_median=num("solve_time_ms_median"),
            iterations=integer("iterations"),
            last_heard_s_ago=num("last_heard_s_ago"),
            last_heard_wall_s_ago=num("last_heard_wall_s_ago"),
            rejected=_counts(n, f"{w}.rejected", r.get("rejected")),
            refused_v2v=_int(n, f"{w}.refused_v2v", r.get("refused_v2v", 0), 0),
            v2v=V2VCounts.read(n, f"{w}.v2v", {} if r.get("v2v") is None else r.get("v2v")),
            links={str(p): _object(n, link, f"{w}.links.{p}") for p, link in links.items()},
            overruns=integer("overruns"),
        )


@dataclass(frozen=True)
class Status(SimMessage):
    """The ground's status snapshot for monitors (its keys: :mod:`ground.supervisor`'s module doc).

    The flight's header and every vehicle's row (:class:`VehicleStatus`) are typed; ``snapshot`` is the whole
    JSON object, for ``monitor --json`` and the header's other keys.
    """

    t_s: float
    real_time_factor: float
    duration_s: float
    ended: bool
    vehicles: tuple[VehicleStatus, ...]
    snapshot: Mapping[str, Any]

    NAME: ClassVar[str] = "status"

    @classmethod
    def of(cls, snapshot: Mapping[str, Any]) -> Status:
        """The status of a snapshot built by the supervisor (checked as a decoder would)."""
        return cls.from_json(dict(snapshot))

    def to_json(self) -> Any:
        return self.snapshot

    @classmethod
    def from_json(cls, obj: Any) -> Status:
        n = cls.NAME
        msg = _object(n, obj)
        rows = _list(n, "vehicles", msg.get("vehicles"))
        vehicles = tuple(VehicleStatus.from_json(v, f"vehicles[{i}]") for i, v in enumerate(rows))
        return cls(
            _number(n, "t_s", msg.get("t_s")),
            _number(n, "real_time_factor", msg.get("real_time_factor")),
            _number(n, "duration_s", msg.get("duration_s")),
            _bool(n, "ended", msg.get("ended")),
            vehicles,
            msg,
        )
