"""``sitl-formation link`` and ``formation set``: send a link fault, or a new formation, to a running flight over
the sim plane.

The flight is the one named (run id or run folder), or the only one alive: with
several alive and none named it refuses, listing them (``launch.find_run``). The
command goes to the ground (``sim/ctl``), which puts it into its next tick,
so every vehicle applies it at the same sim time. The sender repeats it until it
sees it in a tick (the acknowledgement), so a command is never lost to a bus
that was still connecting; the ground ignores repeats by the command's id.

The command is sealed with the run's sim key (:func:`~sitl_formation.host.keys.client_sim_key`);
the ground refuses one that is not.

A formation is checked first against the flight's own scenario (read from its ``events.jsonl``), as the ground
checks it (:class:`ground.orders.OrderDesk`), so that a refusal is one line here and not a silent timeout.

It imports the sim messages, the limits, the host plumbing and (for a formation) the flight's scenario from
its log; never the brain or the simulator.
"""

from __future__ import annotations

import math
import secrets
import threading
import time
from pathlib import Path
from typing import Any, cast

from sitl_formation.errors import MessageError
from sitl_formation.host.keys import client_sim_key
from sitl_formation.host.procs import bus_spec_from_registry, check_udp_port, open_sealed_bus
from sitl_formation.launch.launcher import find_run, format_run_brief, runs_dir
from sitl_formation.limits import CLI_SYSID, LOSS_MAX, MAX_LATENCY_S
from sitl_formation.messages.sim import FORMATION_PATTERNS, LinkAction, LinkCommand, Tick, decode_tick_plane
from sitl_formation.transport.udp_bus import ground_ports


def link_command(
    action: str, src: int | None, dst: int | None, loss: float, latency_s: float, hard: bool
) -> LinkCommand:
    """The control message; raises ValueError naming a bad option."""
    if action not in ("kill", "restore", "degrade"):
        raise ValueError(f"action: unknown {action!r} (kill, restore, degrade)")
    if not (math.isfinite(loss) and 0.0 <= loss <= LOSS_MAX):
        raise ValueError(f"--loss: must be in [0, {LOSS_MAX:g}], got {loss}")
    if not (math.isfinite(latency_s) and 0.0 <= latency_s <= MAX_LATENCY_S):
        raise ValueError(f"--latency: must be in [0, {MAX_LATENCY_S:g}] s, got {latency_s}")
    if action == "degrade" and loss == 0.0 and latency_s == 0.0:
        raise ValueError("degrade: give --loss or --latency")
    if hard and action == "degrade":
        raise ValueError("--hard: only with kill or restore")
    degrade = action == "degrade"
    return LinkCommand(
        cast(LinkAction, action),
        secrets.token_hex(6),
        src,
        dst,
        loss if degrade else None,
        latency_s if degrade else None,
        hard,
        (None if src is None else (src,)) if hard else None,
    )


def send_link_command(
    run_id: str | None,
    action: str,
    src: int | None,
    dst: int | None,
    loss: float,
    latency_s: float,
    hard: bool,
    timeout_s: float = 5.0,
    zenoh_config: str | None = None,
) -> str:
    msg = link_command(action, src, dst, loss, latency_s, hard)
    return send_control(find_run(run_id), msg, f"link {_what(msg)}", timeout_s, zenoh_config)


def formation_command(run_dir: str, pattern: str, spacing_m: float, side: str) -> LinkCommand:
    """The ``formation set`` message for the flight of ``run_dir``; ValueError (one line) if the flight's
    scenario cannot fly it (a spacing that brings slots within 2 ``sep_min_m`` of each other or of the
    leader, a slot beyond the radar's range), checked as the ground checks it."""
    from ground.orders import OrderDesk
    from sitl_formation.analysis.logread import LogError, scenario_of_run
    from sitl_formation.config.scenario import formation_slots
    from sitl_formation.guidance.orders import assign_slots

    if pattern not in FORMATION_PATTERNS:
        raise ValueError(f"pattern: unknown {pattern!r} ({', '.join(FORMATION_PATTERNS)})")
    if not (math.isfinite(spacing_m) and spacing_m > 0.0):
        raise ValueError(f"--spacing: must be > 0 m, got {spacing_m}")
    try:
        sc = scenario_of_run(Path(run_dir))
    except LogError as e:
        raise ValueError(str(e)) from None
    desk = OrderDesk(sc)
    slots = assign_slots(desk.slots, formation_slots(pattern, len(desk.slots), spacing_m, side=side))  # type: ignore[arg-type]
    why = desk.formation_problem(slots)
    if why is not None:
        raise ValueError(f"{pattern} at {spacing_m:g} m: {why}")
    return LinkCommand("formation", secrets.token_hex(6), pattern=pattern, spacing_m=spacing_m, side=side)


def send_formation_command(
    run_id: str | None, pattern: str, spacing_m: float, side: str, timeout_s: float = 5.0,
    zenoh_config: str | None = None,
) -> str:  # fmt: skip
    info = find_run(run_id)
    msg = formation_command(str(info["out"]), pattern, spacing_m, side)
    what = f"formation {pattern} at {spacing_m:g} m"
    return send_control(info, msg, what, timeout_s, zenoh_config) + " (a wingman takes it when it hears the leader)"


def send_control(info: dict[str, Any], msg: LinkCommand, what: str, timeout_s: float, zenoh_config: str | None) -> str:
    """Send ``msg`` to the ground of the flight ``info`` (its registry entry, :func:`find_run`) on ``sim/ctl``
    until a tick carries it back (its acknowledgement; over UDP, three times, unacknowledged): the line to print."""
    data = msg.encode()
    spec = bus_spec_from_registry(info, zenoh_config=zenoh_config)
    acked = threading.Event()
    applied: list[int | None] = []

    def on_tick(data: bytes) -> None:
        try:
            tick = decode_tick_plane(data)
        except MessageError:
            return
        if isinstance(tick, Tick) and any(f.id == msg.id for f in tick.faults):
            applied.append(tick.t_ms)
            acked.set()

    if spec.transport == "udp":  # the ground's port must be the flight's, not a process that took it
        check_udp_port(ground_ports(spec.udp_base_port)["sim"], info, "ground's control port")
    key = client_sim_key(runs_dir(), spec.run_id)
    bus = open_sealed_bus(spec, CLI_SYSID, ("sim/ctl", "sim/tick"), key)
    if spec.transport == "udp":  # ticks go to the vehicles' ports only: no acknowledgement to wait for
        try:
            for _ in range(3):
                bus.publish("sim/ctl", data)
                time.sleep(0.05)
        finally:
            bus.close()
        return f"run {format_run_brief(info)}: {what} sent to the ground (UDP: not acknowledged)"
    try:
        bus.subscribe("sim/tick", on_tick)
        deadline = time.monotonic() + timeout_s
        while not acked.is_set():
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"the ground of run {info['run_id']} did not take the command within {timeout_s:.0f} s"
                )
            bus.publish("sim/ctl", data)
            acked.wait(0.2)
    finally:
        bus.close()
    t_ms = applied[0]
    at = "?" if t_ms is None else f"{t_ms / 1000.0:.1f}"
    return f"run {format_run_brief(info)}: {what} applied at t = {at} s"


def _what(msg: LinkCommand) -> str:
    hard = " (hard)" if msg.hard else ""
    return f"{msg.action}{hard} from {msg.src or 'all'} to {msg.dst or 'all'}"
