"""Every receiver checks what arrives against the scenario's bounds (sitl_formation.limits), counts what it
refuses, and stays alive: the vehicle's ticks, the ground's link commands, a flood of them, the size of a tick.

Over the in-memory bus, with a clock of the test's, through the hosts' public handlers."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import pytest

from ground.process import GroundConfig, GroundProcess
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import initial_state
from sitl_formation.errors import MessageError
from sitl_formation.host.procs import BusSpec
from sitl_formation.limits import (
    COMMAND_ID_MAX_CHARS,
    MAX_COMMANDS_PER_TICK,
    MAX_LATENCY_S,
    MAX_QUEUED_COMMANDS,
    MAX_SEEN_COMMAND_IDS,
    POS_MAX_M,
    SYSID_MAX,
    V_MAX_MPS,
)
from sitl_formation.messages.sim import LinkCommand, Tick, TickDone, TruthRow, as_state
from sitl_formation.transport.local_bus import LocalNetwork
from sitl_formation.transport.udp_bus import MAX_DATAGRAM
from vehicles.process import VehicleConfig, VehicleProcess

SYSIDS = [1, 2, 3]
SPEC = BusSpec("udp", "unit", SYSIDS, udp_base_port=40_000)  # never opened: the hosts get in-memory buses
BIG_INT = 10**30  # beyond a float's integers
HUGE_DIGITS = "1" + "0" * 400  # a JSON number no float holds

# A degrade as the forged tick carried it, and its kin: each refused by the tick's decoder.
BAD_FAULTS: list[str] = [
    '{"action": "degrade", "latency_s": 1e308}',
    '{"action": "degrade", "latency_s": NaN}',
    '{"action": "degrade", "latency_s": Infinity}',
    '{"action": "degrade", "latency_s": -Infinity}',
    '{"action": "degrade", "latency_s": -1e-9}',
    f'{{"action": "degrade", "latency_s": {MAX_LATENCY_S * (1 + 1e-12)}}}',
    f'{{"action": "degrade", "latency_s": {HUGE_DIGITS}}}',
    '{"action": "degrade", "loss": NaN}',
    '{"action": "degrade", "loss": -0.5}',
    '{"action": "degrade", "loss": 1.0000001}',
    f'{{"action": "degrade", "loss": {HUGE_DIGITS}}}',
    f'{{"action": "kill", "from": {BIG_INT}}}',
    f'{{"action": "kill", "to": {SYSID_MAX + 1}}}',
    '{"action": "kill", "from": -1}',
    '{"action": "kill", "from": 0}',
    '{"action": "kill", "from": 1.5}',
    f'{{"action": "kill", "hard": true, "sysids": [{BIG_INT}]}}',
    f'{{"action": "kill", "hard": true, "sysids": {list(range(1, SYSID_MAX + 2))}}}',
    f'{{"action": "kill", "id": "{"x" * (COMMAND_ID_MAX_CHARS + 1)}"}}',
    '{"action": "kill", "id": 1e999}',
    '{"action": "explode"}',
]


def _tick_json(k: Any = 3, faults: str = "[]", truth: str | None = None, live: str = "[1, 2, 3]") -> bytes:
    rows = truth if truth is not None else json.dumps([[s, 25.0, 0.0, 0.0, 10.0 * s, True] for s in SYSIDS])
    return f'{{"k": {k}, "t_ms": 300, "live": {live}, "faults": {faults}, "truth": {rows}}}'.encode()


# Every other field of a tick at its extremes.
BAD_TICKS: list[bytes] = [
    *(_tick_json(faults=f"[{f}]") for f in BAD_FAULTS),
    _tick_json(faults=json.dumps([{"action": "restore", "id": i} for i in range(MAX_COMMANDS_PER_TICK + 1)])),
    _tick_json(k=BIG_INT),
    _tick_json(k=HUGE_DIGITS),
    _tick_json(k=-1),
    _tick_json(k="NaN"),
    _tick_json(k=1e308),
    _tick_json(live=f"[{BIG_INT}]"),
    _tick_json(live=json.dumps(list(range(1, SYSID_MAX + 2)))),
    _tick_json(truth=f"[[2, {V_MAX_MPS * 2}, 0.0, 0.0, 0.0, true]]"),
    _tick_json(truth="[[2, 25.0, NaN, 0.0, 0.0, true]]"),
    _tick_json(truth=f"[[2, 25.0, 0.0, {POS_MAX_M * 10}, 0.0, true]]"),
    _tick_json(truth="[[2, 25.0, 0.0, 0.0, -1e308, true]]"),
    _tick_json(truth="[[2, 25.0, 0.0, 0.0, Infinity, true]]"),
    _tick_json(truth=f"[[2, {HUGE_DIGITS}, 0.0, 0.0, 0.0, true]]"),
    _tick_json(truth=f"[[{BIG_INT}, 25.0, 0.0, 0.0, 0.0, true]]"),
]


@pytest.fixture(scope="module")
def scenario() -> Any:
    return load_scenario("paper", overrides={"duration_s": 10.0})


def _ground(scenario: Any, tmp_path: Path) -> GroundProcess:
    net = LocalNetwork()
    return GroundProcess(GroundConfig(scenario, SPEC, tmp_path), open_bus=lambda sysid, planes: net.bus(sysid))


@pytest.mark.parametrize("data", BAD_TICKS)
def test_the_tick_decoder_refuses_every_field_at_extreme_values(data: bytes) -> None:
    with pytest.raises(MessageError):
        Tick.decode(data)


@pytest.mark.parametrize("data", BAD_FAULTS)
def test_the_command_decoder_refuses_what_the_scenario_would(data: str) -> None:
    with pytest.raises(MessageError):
        LinkCommand.decode(data.encode())


def test_the_bounds_themselves_pass() -> None:
    """The refusals above are of values past the bounds, not of the fields: at the bounds they pass."""
    cmd = LinkCommand.decode(
        json.dumps(
            {"action": "degrade", "id": "x" * COMMAND_ID_MAX_CHARS, "from": 1, "to": SYSID_MAX, "loss": 1.0}
            | {"latency_s": MAX_LATENCY_S}
        ).encode()
    )
    assert (cmd.latency_s, cmd.loss, cmd.dst) == (MAX_LATENCY_S, 1.0, SYSID_MAX)
    faults = json.dumps([{"action": "restore", "id": i} for i in range(MAX_COMMANDS_PER_TICK)])
    edge = f"[[2, {-V_MAX_MPS}, 1e300, {POS_MAX_M}, {-POS_MAX_M}, false]]"  # psi: any angle (the plant's is unwrapped)
    tick = Tick.decode(_tick_json(faults=faults, truth=edge))
    assert len(tick.faults) == MAX_COMMANDS_PER_TICK and tick.truth[0].x == (-V_MAX_MPS, 1e300, POS_MAX_M, -POS_MAX_M)


def test_a_vehicle_refuses_and_counts_every_extreme_tick_and_flies_on(scenario) -> None:
    net = LocalNetwork()
    v = VehicleProcess(
        VehicleConfig(scenario, 2, SPEC, None, lockstep_wait_s=0.0),
        open_bus=lambda sysid, planes, inlets: net.bus(sysid),
    )
    v.connect()
    ground = net.bus(255)
    for data in BAD_TICKS:
        ground.publish("sim/tick", data)
    assert v.bad_ticks == len(BAD_TICKS) and not v.inbox.ticks
    x = {s: as_state(initial_state(scenario, s)) for s in SYSIDS}
    degrade = LinkCommand("degrade", "d1", 1, 2, 0.0, MAX_LATENCY_S)  # the longest latency the bounds allow
    ground.publish(
        "sim/tick", Tick(0, 0, tuple(SYSIDS), (degrade,), tuple(TruthRow(s, x[s], False) for s in SYSIDS)).encode()
    )
    got = v.next_tick(0, 1.0)
    assert got is not None
    done = v.step(*got)
    assert (done.k, done.bad_ticks, done.x) == (0, len(BAD_TICKS), x[2]) and done.x_next != done.x
    assert TickDone.decode(done.encode()) == done
    v.close_v2v()


def test_the_ground_refuses_and_counts_commands_past_the_bounds(scenario, tmp_path) -> None:
    g = _ground(scenario, tmp_path)
    for data in BAD_FAULTS:
        g.on_ctl(data.encode())
    assert g.invalid_count() == len(BAD_FAULTS) and g.queued_commands() == 0


def test_a_flood_of_commands_is_bounded_at_every_step(scenario, tmp_path) -> None:
    """10,000 commands: the queue holds MAX_QUEUED_COMMANDS and counts the rest; a tick relays at most
    MAX_COMMANDS_PER_TICK; the ids remembered stay bounded; every command is either taken or counted."""
    g = _ground(scenario, tmp_path)
    n = 10_000
    for i in range(n):
        g.on_ctl(LinkCommand("restore", f"flood-{i}", 1, 2).encode())
    assert g.queued_commands() == MAX_QUEUED_COMMANDS and g.invalid_count() == n - MAX_QUEUED_COMMANDS
    relayed = [g.drain_ctl(100 * k) for k in range(MAX_QUEUED_COMMANDS // MAX_COMMANDS_PER_TICK + 1)]
    assert [len(r) for r in relayed] == [MAX_COMMANDS_PER_TICK] * (MAX_QUEUED_COMMANDS // MAX_COMMANDS_PER_TICK) + [0]
    assert [c.id for r in relayed for c in r] == [f"flood-{i}" for i in range(MAX_QUEUED_COMMANDS)]
    for i in range(MAX_SEEN_COMMAND_IDS + 10):  # more ids than it remembers, a few at a time
        g.on_ctl(LinkCommand("restore", f"later-{i}", 1, 2).encode())
        if g.queued_commands() >= MAX_COMMANDS_PER_TICK:
            g.drain_ctl(0)
    g.drain_ctl(0)
    assert g.commands.remembered == MAX_SEEN_COMMAND_IDS
    g.on_ctl(LinkCommand("restore", f"later-{MAX_SEEN_COMMAND_IDS + 9}", 1, 2).encode())  # a repeat: not again
    assert g.drain_ctl(0) == []


def test_the_largest_tick_the_bounds_allow_fits_a_udp_datagram() -> None:
    """Every vehicle's row with the longest numbers, and a tick's worth of the longest commands."""
    worst = -1.2345678901234567e-300
    rows = tuple(TruthRow(s, (worst, worst, worst, worst), True) for s in range(1, SYSID_MAX + 1))
    cmd = LinkCommand(
        "degrade",
        "\u2028" * COMMAND_ID_MAX_CHARS,
        100,
        200,
        0.12345678901234567,
        3599.1234567890123,
        True,
        tuple(range(1, SYSID_MAX + 1)),
    )
    tick = Tick(2**53, 2**53, tuple(range(1, SYSID_MAX + 1)), (cmd,) * MAX_COMMANDS_PER_TICK, rows)
    data = tick.encode()
    assert Tick.decode(data) == tick
    assert len(data) + 64 <= MAX_DATAGRAM, len(data)  # room for the bus's own header


def test_a_status_too_large_for_the_transport_is_skipped_not_fatal(scenario, tmp_path, capsys) -> None:
    from types import SimpleNamespace

    g = _ground(scenario, tmp_path)
    bus = g.connect()
    sent: list[str] = []

    def publish(plane: str, data: bytes) -> None:
        if plane == "sim/status":
            raise ValueError("sim/status message of 70000 bytes does not fit a udp datagram (65507 max)")
        sent.append(plane)

    bus.publish = publish  # type: ignore[method-assign]
    clock = SimpleNamespace(overruns=0)
    g.publish_status(0, clock)
    g.publish_status(100, clock)
    assert g.status_unsent == 2
    assert capsys.readouterr().err.count("ground: status not sent: ") == 1  # said once


@pytest.mark.parametrize("field", ["x", "x_next"])
@pytest.mark.parametrize(
    "value", [[V_MAX_MPS * 2, 0.0, 0.0, 0.0], [25.0, 0.0, POS_MAX_M * 2, 0.0], [25.0, 0.0, 0.0, -1e308]]
)
def test_the_ground_takes_no_true_state_a_vehicle_would_refuse(scenario, tmp_path, field, value) -> None:
    """What the ground takes from a tick-done it relays to every radar: a state past the bounds would make
    every vehicle refuse every tick after it, so the ground refuses it first (and counts it)."""
    from sitl_formation.messages.sim import RejoinReply, V2VCounts

    done = TickDone(
        sysid=2,
        k=0,
        x=(25.0, 0.0, 0.0, 0.0),
        x_next=(25.0, 0.0, 2.5, 0.0),
        x_est=(25.0, 0.0, 0.0, 0.0),
        u=(0.0, 0.0),
        u_solver=(0.0, 0.0),
        solve_time_s=1e-3,
        iterations=1,
        mode="comm",
        v2v=V2VCounts(),
    )
    msg = done.to_json() | {field: value}
    g = _ground(scenario, tmp_path)
    g.on_done(json.dumps(msg).encode())
    assert g.invalid_count() == 1 and g.truth_rows(1, SYSIDS) == []
    g.on_done(done.encode())
    assert g.invalid_count() == 1 and [r.sysid for r in g.truth_rows(1, SYSIDS)] == [2]
    with pytest.raises(MessageError):
        RejoinReply.decode(json.dumps({"rejoin": 2, "pid": 10, "k": 3, "x_next": value}).encode())
