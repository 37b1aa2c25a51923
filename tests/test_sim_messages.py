"""The sim plane's typed messages: each round-trips, keeps its JSON keys, and refuses every malformed field.

A decoder raises :class:`~sitl_formation.errors.MessageError` (a ValueError) naming the field, and nothing
else, on any bytes: checked field by field and by a seeded fuzz of random and mutated messages.
"""

from __future__ import annotations

import json
from collections.abc import Callable
from typing import Any

import numpy as np
import pytest

from sitl_formation.errors import MessageError
from sitl_formation.messages.sim import (
    LinkCommand,
    Ready,
    RejoinReply,
    RejoinRequest,
    Status,
    Stop,
    Tick,
    TickDone,
    TruthRow,
    V2VCounts,
    as_input,
    as_state,
    decode_ready_plane,
    decode_tick_plane,
)
from sitl_formation.messages.types import ModeChange

DONE = TickDone(
    sysid=2,
    k=7,
    x=(25.0, 0.1, 10.0, -5.0),
    x_next=(25.1, 0.11, 12.5, -5.0),
    x_est=(24.9, 0.1, 10.2, -5.1),
    u=(0.1, -0.2),
    u_solver=(0.15, -0.25),
    solve_time_s=1.5e-3,
    iterations=4,
    mode="radar",
    mode_changes=(ModeChange(700, 2, 1, "radar"),),
    published=True,
    delivered=2,
    rejected=3,
    v2v=V2VCounts(14, 12, 2),
    lockstep_timeouts=1,
    bad_ticks=5,
    self_paced=6,
)
DEGRADE = LinkCommand("degrade", "a1b2", 1, 2, 0.5, 0.2)
HARD = LinkCommand("kill", 7, 2, None, hard=True, sysids=(2,))
TICK = Tick(
    12,
    1200,
    (1, 2, 3),
    (DEGRADE, HARD),
    (TruthRow(1, (25.0, 0.0, 1.0, 2.0), True), TruthRow(3, (24.0, 0.5, -1.0, 3.0), False)),
)
REJOIN = RejoinReply(2, 4242, 31, (25.0, 0.2, 100.0, -20.0))
SNAPSHOT = {
    "t_s": 1.5,
    "real_time_factor": 0.998,
    "duration_s": 60.0,
    "ended": False,
    "vehicles": [{"sysid": 1, "role": "leader"}, {"sysid": 2, "role": "wingman"}],
    "links_summary": {"up": 2, "total": 2},
    "run_id": "r1",
}

MESSAGES: list[Any] = [
    DONE,
    TickDone(**{**DONE.__dict__, "mode": None, "mode_changes": ()}),
    TICK,
    Tick(0, None, (1,)),
    Stop(),
    REJOIN,
    RejoinReply(1, 1, -1, (0.0, 0.0, 0.0, 0.0)),
    Ready(3, 99, "0123abcd", "lockstep"),
    RejoinRequest(3, 100),
    DEGRADE,
    HARD,
    LinkCommand("stop"),
    Status.of(SNAPSHOT),
]


@pytest.mark.parametrize("msg", MESSAGES, ids=lambda m: type(m).__name__)
def test_every_message_round_trips(msg: Any) -> None:
    data = msg.encode()
    assert isinstance(data, bytes)
    assert type(msg).decode(data) == msg
    assert type(msg).decode(type(msg).decode(data).encode()) == msg


def test_the_planes_tell_their_messages_apart() -> None:
    assert decode_tick_plane(TICK.encode()) == TICK
    assert decode_tick_plane(Stop().encode()) == Stop()
    assert decode_tick_plane(REJOIN.encode()) == REJOIN
    assert decode_ready_plane(Ready(3, 99, "0123abcd", "lockstep").encode()) == Ready(3, 99, "0123abcd", "lockstep")
    assert decode_ready_plane(RejoinRequest(3, 99).encode()) == RejoinRequest(3, 99)


def test_the_wire_keeps_the_keys_the_processes_always_used() -> None:
    assert json.loads(DONE.encode()) == {
        "sysid": 2,
        "k": 7,
        "x": [25.0, 0.1, 10.0, -5.0],
        "x_next": [25.1, 0.11, 12.5, -5.0],
        "x_est": [24.9, 0.1, 10.2, -5.1],
        "u": [0.1, -0.2],
        "u_solver": [0.15, -0.25],
        "solve_time_s": 1.5e-3,
        "iterations": 4,
        "mode": "radar",
        "mode_changes": [{"time_ms": 700, "peer": 1, "mode": "radar"}],
        "published": True,
        "delivered": 2,
        "rejected": 3,
        "v2v": {"sent": 14, "delivered": 12, "dropped": 2},
        "lockstep_timeouts": 1,
        "bad_ticks": 5,
        "self_paced": 6,
    }
    assert json.loads(TICK.encode()) == {
        "k": 12,
        "t_ms": 1200,
        "live": [1, 2, 3],
        "faults": [
            {"id": "a1b2", "action": "degrade", "from": 1, "to": 2, "loss": 0.5, "latency_s": 0.2},
            {"id": 7, "action": "kill", "from": 2, "to": None, "hard": True, "sysids": [2]},
        ],
        "truth": [[1, 25.0, 0.0, 1.0, 2.0, True], [3, 24.0, 0.5, -1.0, 3.0, False]],
    }
    assert Stop().encode() == b'{"k": -1, "stop": true}'
    assert json.loads(REJOIN.encode()) == {"rejoin": 2, "pid": 4242, "k": 31, "x_next": [25.0, 0.2, 100.0, -20.0]}
    assert json.loads(Ready(3, 99, "0123abcd", "lockstep").encode()) == {
        "sysid": 3,
        "pid": 99,
        "scenario": "0123abcd",
        "clock": "lockstep",
    }
    assert json.loads(RejoinRequest(3, 99).encode()) == {"sysid": 3, "pid": 99, "rejoin": True}
    assert json.loads(Status.of(SNAPSHOT).encode()) == SNAPSHOT


def test_counters_a_sender_leaves_out_are_zero() -> None:
    """A tick-done message without the process's counters (an older vehicle's) still decodes."""
    obj = json.loads(DONE.encode())
    for key in ("rejected", "v2v", "lockstep_timeouts", "bad_ticks", "self_paced"):
        del obj[key]
    got = TickDone.decode(json.dumps(obj).encode())
    assert (got.rejected, got.v2v, got.lockstep_timeouts, got.bad_ticks, got.self_paced) == (0, V2VCounts(), 0, 0, 0)


def test_numpy_values_become_plain_floats() -> None:
    x = np.array([25.0, 0.1, 1.0, 2.0])
    assert as_state(x) == (25.0, 0.1, 1.0, 2.0) and all(type(v) is float for v in as_state(x))
    assert as_input(np.array([1.0, -1.0])) == (1.0, -1.0)
    with pytest.raises(ValueError):
        as_state([1.0, 2.0])


BIG = 2**53 + 1
NOT_NUMBERS: list[Any] = [None, "1", True, [1.0], {"a": 1}, float("nan"), float("inf"), -float("inf"), BIG]
NOT_INTS: list[Any] = [None, "1", True, 1.5, float("nan"), [1], BIG, -BIG]


def _cases(base: Callable[[], dict[str, Any]], field_values: dict[str, list[Any]]) -> list[tuple[Any, ...]]:
    return [(base, path, bad) for path, bads in field_values.items() for bad in bads]


def _done() -> dict[str, Any]:
    return dict(json.loads(DONE.encode()))


def _tick() -> dict[str, Any]:
    return dict(json.loads(TICK.encode()))


def _set(obj: Any, path: str, value: Any) -> None:
    """Set ``obj``'s field at ``path`` (``a.b``, ``a[0]``, ``a[0].b``); the value ``...`` deletes it."""
    parts = path.replace("]", "").replace("[", ".").split(".")
    for p in parts[:-1]:
        obj = obj[int(p)] if isinstance(obj, list) else obj[p]
    last = parts[-1]
    key: Any = int(last) if isinstance(obj, list) else last
    if value is ...:
        del obj[key]
    else:
        obj[key] = value


DONE_BAD = _cases(
    _done,
    {
        "sysid": [*NOT_INTS, 0, 256, -1, ...],
        "k": [*NOT_INTS, -1, ...],
        "x": [None, [1.0, 2.0, 3.0], [1.0] * 5, "abcd", ...],
        "x[2]": NOT_NUMBERS,
        "x_next[0]": NOT_NUMBERS,
        "x_est[3]": NOT_NUMBERS,
        "u": [[0.0], [0.0] * 3, None, ...],
        "u[1]": NOT_NUMBERS,
        "u_solver[0]": NOT_NUMBERS,
        "solve_time_s": [*NOT_NUMBERS, -1e-3, ...],
        "iterations": [*NOT_INTS, -1, ...],
        "mode": ["", "flying", 1, True, ...],
        "mode_changes": [None, {}, "x", ...],
        "mode_changes[0]": [None, [], 3],
        "mode_changes[0].time_ms": [*NOT_INTS, -1, ...],
        "mode_changes[0].peer": [*NOT_INTS, 0, 256, ...],
        "mode_changes[0].mode": [None, "x", 2, ...],
        "published": [None, 1, 0, "true", ...],
        "delivered": [*NOT_INTS, -2, ...],
        "rejected": [*NOT_INTS, -1],
        "v2v": [None, [], 3, "x"],
        "v2v.sent": [*NOT_INTS, -1],
        "v2v.delivered": NOT_INTS,
        "v2v.dropped": NOT_INTS,
        "lockstep_timeouts": NOT_INTS,
        "bad_ticks": NOT_INTS,
        "self_paced": [*NOT_INTS, -1],
    },
)
TICK_BAD = _cases(
    _tick,
    {
        "k": [*NOT_INTS, -1, ...],
        "t_ms": [*NOT_INTS, -100],
        "live": [None, 1, "1,2", {}, ...],
        "live[1]": [*NOT_INTS, 0, 256, 2.0],
        "faults": [None, {}, "kill"],
        "faults[0]": [None, 1, []],
        "faults[0].action": [None, "", "explode", 1, ...],
        "faults[0].loss": [*NOT_NUMBERS[1:], -0.1, 1.5],
        "faults[0].latency_s": [*NOT_NUMBERS[1:], -1.0],
        "faults[0].from": [*NOT_INTS[1:], -1],
        "faults[0].to": NOT_INTS[1:],
        "faults[0].id": [[1], {"a": 1}, True, float("nan")],
        "faults[1].hard": [1, "yes"],
        "faults[1].sysids": [2, "2", {}],
        "faults[1].sysids[0]": [*NOT_INTS, -1],
        "truth": [None, {}, "x", ...],
        "truth[0]": [None, [], [1, 2, 3, 4, 5], 1],
        "truth[0].0": [*NOT_INTS, 0, 256],
        "truth[0].1": NOT_NUMBERS,
        "truth[1].4": NOT_NUMBERS,
        "truth[0].5": [None, 1, 0, "True"],
    },
)
REJOIN_BAD = _cases(
    lambda: dict(json.loads(REJOIN.encode())),
    {
        "rejoin": [*NOT_INTS, 0, 256],
        "pid": [*NOT_INTS, 0, -1, ...],
        "k": [*NOT_INTS, -2, ...],
        "x_next": [None, [1.0, 2.0, 3.0], ...],
        "x_next[1]": NOT_NUMBERS,
    },
)
READY_BAD = _cases(
    lambda: {"sysid": 3, "pid": 99, "scenario": "0123abcd", "clock": "lockstep"},
    {
        "sysid": [*NOT_INTS, 0, 256, ...],
        "pid": [*NOT_INTS, 0, ...],
        "scenario": [None, "", "0123ABCD", "g123", "a" * 65, 12, ...],
        "clock": [None, "", "Lockstep", "wall", 1, ...],
    },
)
STATUS_BAD = _cases(
    lambda: json.loads(json.dumps(SNAPSHOT)),
    {
        "t_s": [*NOT_NUMBERS, ...],
        "real_time_factor": [*NOT_NUMBERS, ...],
        "duration_s": [*NOT_NUMBERS, ...],
        "ended": [None, 1, "no", ...],
        "vehicles": [None, {}, 3, ...],
        "vehicles[0]": [None, 1, []],
        "vehicles[1].sysid": [*NOT_INTS, 0, ...],
    },
)


def _field_of(path: str) -> str:
    """The field a decoder names for ``path``: truth rows are addressed by index, ``truth[0][1:5]`` for x."""
    if path.startswith("truth[") and path.count(".") == 1:
        row, i = path.split(".")
        return f"{row}[1:5][{int(i) - 1}]" if 1 <= int(i) <= 4 else f"{row}[{i}]"
    return path


def _case_id(v: Any) -> str:
    """A test id that is the same in every process (pytest-xdist's workers must collect the same names): a
    decoder by its message's name, a base by its function's name, never an address."""
    if callable(v):
        owner = getattr(v, "__self__", None)
        return f"{owner.__name__}.decode" if isinstance(owner, type) else v.__name__
    return repr(v)[:30]


@pytest.mark.parametrize(
    ("decode", "base", "path", "bad"),
    [
        *[(TickDone.decode, *c) for c in DONE_BAD],
        *[(Tick.decode, *c) for c in TICK_BAD],
        *[(RejoinReply.decode, *c) for c in REJOIN_BAD],
        *[(Ready.decode, *c) for c in READY_BAD],
        *[(Status.decode, *c) for c in STATUS_BAD],
    ],
    ids=lambda v: _case_id(v),
)
def test_each_malformed_field_is_refused_by_name(decode: Any, base: Any, path: str, bad: Any) -> None:
    msg = base()
    _set(msg, path, bad)
    data = json.dumps(msg).encode()
    with pytest.raises(MessageError) as err:
        decode(data)
    want = _field_of(path)
    named = err.value.field
    assert named == want or want.startswith(named + "[") or want.startswith(named + "."), (named, want)
    assert isinstance(err.value, ValueError) and named in str(err.value)


@pytest.mark.parametrize(
    "data",
    [
        b"",
        b"{",
        b"\xff\xfe",
        b"[1, 2]",
        b"null",
        b"1e999",
        b"[" * 100_000,
        b'{"k": 1' + b"0" * 5000 + b"}",
        "{}".encode("utf-16"),
    ],
)
def test_bytes_that_are_no_message_are_refused(data: bytes) -> None:
    for decode in (
        TickDone.decode,
        Tick.decode,
        Stop.decode,
        RejoinReply.decode,
        Ready.decode,
        RejoinRequest.decode,
        LinkCommand.decode,
        Status.decode,
        decode_tick_plane,
        decode_ready_plane,
    ):
        with pytest.raises(MessageError):
            decode(data)


def test_a_link_command_needs_a_known_action_and_a_stop_its_flag() -> None:
    for data in (b'{"action": "explode"}', b'{"id": 1}', b'{"action": "kill", "hard": 1}'):
        with pytest.raises(MessageError):
            LinkCommand.decode(data)
    with pytest.raises(MessageError) as err:
        Stop.decode(b'{"k": -1, "stop": 1}')
    assert err.value.field == "stop"
    with pytest.raises(MessageError) as err:
        RejoinRequest.decode(b'{"sysid": 2, "pid": 5}')
    assert err.value.field == "rejoin"


def test_a_tick_has_at_most_one_truth_row_per_vehicle() -> None:
    msg = _tick()
    msg["truth"] = [[1, 25.0, 0.0, 1.0, 2.0, True]] * 2
    with pytest.raises(MessageError) as err:
        Tick.decode(json.dumps(msg).encode())
    assert err.value.field == "truth[1][0]" and "second row" in str(err.value)


def _mutate(rng: np.random.Generator, data: bytes) -> bytes:
    b = bytearray(data)
    for _ in range(int(rng.integers(1, 6))):
        op = int(rng.integers(0, 4))
        i = int(rng.integers(0, max(1, len(b))))
        if op == 0 and b:
            b[i % len(b)] = int(rng.integers(0, 256))
        elif op == 1:
            b[i:i] = bytes(rng.choice(list(b'0123456789.-eE,[]{}":tfn '), int(rng.integers(1, 4))).tolist())
        elif op == 2 and b:
            del b[i : i + int(rng.integers(1, 8))]
        else:
            b = b[:i]
    return bytes(b)


def _json_mutate(rng: np.random.Generator, obj: Any) -> Any:
    """A copy of ``obj`` with one value somewhere replaced by a hostile one."""
    hostile: list[Any] = [
        None,
        True,
        -1,
        0,
        2**63,
        1e308,
        -1e-308,
        "",
        "x" * 50,
        [],
        {},
        [None] * 7,
        1.5,
        float("nan"),
        float("inf"),
    ]
    obj = json.loads(json.dumps(obj))
    node = obj
    for _ in range(4):
        keys = list(range(len(node))) if isinstance(node, list) else list(node) if isinstance(node, dict) else []
        if not keys:
            break
        key = keys[int(rng.integers(0, len(keys)))]
        if rng.random() < 0.5 or not isinstance(node[key], (list, dict)):
            node[key] = hostile[int(rng.integers(0, len(hostile)))]
            break
        node = node[key]
    return obj


def test_a_seeded_fuzz_raises_nothing_but_message_errors() -> None:
    rng = np.random.default_rng(15)
    decoders = (
        TickDone.decode,
        Tick.decode,
        Stop.decode,
        RejoinReply.decode,
        Ready.decode,
        RejoinRequest.decode,
        LinkCommand.decode,
        Status.decode,
        decode_tick_plane,
        decode_ready_plane,
    )
    seeds = [m.encode() for m in MESSAGES]
    refused = accepted = 0
    for i in range(3000):
        base = seeds[i % len(seeds)]
        kind = i % 3
        if kind == 0:
            data = _mutate(rng, base)
        elif kind == 1:
            data = json.dumps(_json_mutate(rng, json.loads(base))).encode()
        else:
            data = rng.integers(0, 256, int(rng.integers(0, 64)), dtype=np.uint8).tobytes()
        for decode in decoders:
            try:
                decode(data)
                accepted += 1
            except MessageError:
                refused += 1
    assert refused > 0 and accepted > 0


def test_a_tick_done_carries_its_refusals_and_a_v2v_fault_only_when_there_are_some() -> None:
    from dataclasses import replace

    told = replace(DONE, refused=(("udp v2v: unknown source", 3), ("v2v: unsigned", 2)), v2v_fault="port taken")
    assert TickDone.decode(told.encode()) == told
    assert "refused" not in json.loads(DONE.encode()) and "v2v_fault" not in json.loads(DONE.encode())
    bad = json.loads(told.encode())
    for field, value, problem in [
        ("refused", {f"k{i}": 1 for i in range(33)}, "more than 32 counters"),
        ("refused", {"v2v: unsigned": -1}, "refused.v2v: unsigned"),
        ("v2v_fault", "x" * 201, "not a string of at most 200 characters"),
        ("v2v_fault", 5, "not a string"),
    ]:
        with pytest.raises(MessageError, match=problem):
            TickDone.decode(json.dumps({**bad, field: value}).encode())


def test_a_status_row_is_one_typed_field_list_and_round_trips() -> None:
    """The supervisor's rows are VehicleStatus values: a monitor reads them typed, and gives back the same JSON."""
    from ground.supervisor import Supervisor
    from sitl_formation.config.load import load_scenario
    from sitl_formation.messages.sim import Status, VehicleStatus

    sup = Supervisor(load_scenario("paper"))
    sup.on_link(0, "degrade", 1, 2, 0.25, 0.5)
    snap = sup.snapshot(0, 1.0, 0.0, vehicle_overruns={2: 3})
    status = Status.of(snap)
    assert [v.sysid for v in status.vehicles] == [1, 2, 3]
    assert all(isinstance(v, VehicleStatus) for v in status.vehicles)
    assert [v.to_json() for v in status.vehicles] == snap["vehicles"]
    assert status.vehicles[1].overruns == 3 and "overruns" not in snap["vehicles"][0]
    assert status.vehicles[1].links == {"1": {"state": "degraded", "loss": 0.25, "latency_s": 0.5}}


@pytest.mark.parametrize(
    ("key", "value", "problem"),
    [
        ("sysid", 0, "vehicles[0].sysid"),
        ("mode", "fast", "vehicles[0].mode"),
        ("position_m", [1.0], "vehicles[0].position_m"),
        ("speed_mps", float("nan"), "vehicles[0].speed_mps"),
        ("rejected", {"bad_crc": -1}, "vehicles[0].rejected.bad_crc"),
        ("alive", "yes", "vehicles[0].alive"),
    ],
)
def test_a_bad_status_row_is_refused_naming_its_field(key: str, value: Any, problem: str) -> None:
    from sitl_formation.messages.sim import Status

    row = {"sysid": 1, "role": "leader", key: value}
    with pytest.raises(MessageError, match=problem.replace(".", r"\.").replace("[", r"\[").replace("]", r"\]")):
        Status.from_json({"t_s": 0.0, "real_time_factor": 1.0, "duration_s": 1.0, "ended": False, "vehicles": [row]})


def test_a_status_rows_v2v_counts_are_typed_and_checked_count_by_count() -> None:
    from sitl_formation.messages.sim import Status, VehicleStatus

    row = VehicleStatus(2, "wingman", v2v=V2VCounts(14, 12, 2))
    assert row.to_json()["v2v"] == {"sent": 14, "delivered": 12, "dropped": 2}
    assert VehicleStatus.from_json(row.to_json()) == row
    assert VehicleStatus.from_json({"sysid": 1, "role": "leader"}).v2v == V2VCounts()  # an older ground's row
    head = {"t_s": 0.0, "real_time_factor": 1.0, "duration_s": 1.0, "ended": False}
    for bad, where in (({"sent": -1}, "sent"), ({"delivered": 1.5}, "delivered"), ({"dropped": "x"}, "dropped")):
        with pytest.raises(MessageError, match=rf"vehicles\[0\]\.v2v\.{where}"):
            Status.from_json({**head, "vehicles": [{"sysid": 1, "role": "leader", "v2v": bad}]})
    with pytest.raises(MessageError, match=r"vehicles\[0\]\.v2v"):
        Status.from_json({**head, "vehicles": [{"sysid": 1, "role": "leader", "v2v": [1, 2, 3]}]})
