"""Floods into a live real-time flight, over its own transport: a burst of 10,000 link commands sealed with the
run's key (UDP: a key holder's runaway script; a keyless one is refused by the seal, ``test_seal_live``) and
2 MB/s of 0xFD bytes from a keyless process into every plane a process reads (Zenoh). The flight
flies to its end, writes its summary, loses no vehicle, and counts the garbage once a datagram, blaming
no sender for it."""

from __future__ import annotations

import time
from typing import Any

from sitl_formation.host.keys import client_sim_key
from sitl_formation.host.procs import bus_spec_from_registry, open_bus, open_sealed_bus
from sitl_formation.launch.launcher import find_run, runs_dir
from sitl_formation.limits import CLI_SYSID, MAX_COMMANDS_PER_TICK
from sitl_formation.messages.sim import LinkCommand

FLOOD_COMMANDS = 10_000
GARBAGE_BYTES = 60_000  # a datagram of 0xFD, as the issue's
GARBAGE_RATE = 2_000_000  # bytes a second, into each plane
GARBAGE_S = 10.0
GARBAGE_PLANES = ("v2v", "tlm", "cmd", "sim/tick", "sim/done", "sim/ready", "sim/ctl")
STRANGER = 200  # a sysid no process of the flight has


def _runtime_links(events: list[dict[str, Any]]) -> list[dict[str, Any]]:
    return [e for e in events if e["event"] == "link" and e.get("source") == "runtime"]


def test_a_flood_of_link_commands_over_udp_leaves_the_ground_flying(run_flight) -> None:
    ln = run_flight("paper", "--clock", "realtime", "--transport", "udp", "--duration", "10", "--no-twin")
    ln.wait_started()
    ln.wait_sim_time(2.0)
    key = client_sim_key(runs_dir(), ln.run_id)
    bus = open_sealed_bus(bus_spec_from_registry(find_run(ln.run_id)), CLI_SYSID, ("sim/ctl",), key)
    burst = [LinkCommand("restore", f"flood-{i}", 1, 2).encode() for i in range(FLOOD_COMMANDS)]
    try:
        for data in burst:  # as fast as it goes (a fraction of a second): restores of a link that is up
            bus.publish("sim/ctl", data)
    finally:
        bus.close()
    s = ln.finish()
    assert s["completed"] and s["ticks"]["issued"] == 100 and s["lost_vehicles"] == []
    taken = _runtime_links(ln.events())
    assert 0 < len(taken) < FLOOD_COMMANDS and s["messages"]["sim"]["rejected"] > 0  # a bounded queue: the rest refused
    per_tick: dict[float, int] = {}
    for e in taken:
        per_tick[e["t_s"]] = per_tick.get(e["t_s"], 0) + 1
    assert max(per_tick.values()) <= MAX_COMMANDS_PER_TICK
    assert "Traceback" not in ln.log("ground")
    ln.assert_all_gone()


def test_two_megabytes_a_second_of_0xfd_into_every_plane_loses_no_vehicle(run_flight) -> None:
    ln = run_flight("paper", "--clock", "realtime", "--duration", "20", "--no-twin")
    ln.wait_started()
    ln.wait_sim_time(3.0)
    bus = open_bus(bus_spec_from_registry(find_run(ln.run_id), connect_timeout_s=5.0), STRANGER, GARBAGE_PLANES)
    garbage = b"\xfd" * GARBAGE_BYTES
    period_s = GARBAGE_BYTES / GARBAGE_RATE
    sent = 0
    t0 = time.monotonic()
    try:
        while time.monotonic() - t0 < GARBAGE_S:
            for plane in GARBAGE_PLANES:
                bus.publish(plane, garbage)
            sent += 1
            time.sleep(max(0.0, t0 + sent * period_s - time.monotonic()))
    finally:
        bus.close()
    assert sent >= 0.8 * GARBAGE_S / period_s  # the rate was kept, near enough
    s = ln.finish()
    assert s["completed"] and s["lost_vehicles"] == []
    assert not [e for e in ln.events() if e["event"] == "vehicle_lost"]
    by_sender = s["supervisor"]["rejected_by_sender"]
    assert str(0xFD) not in by_sender, by_sender  # bytes without a frame blame nobody (0xFD is sysid 253)
    # once a datagram: at most one count each, and not many lost on the way
    assert sent // 2 <= by_sender["unknown"]["malformed"] <= sent, (by_sender, sent)
    refused = s["supervisor"]["refused_by_vehicle"]  # the vehicles' v2v decoders counted theirs
    assert all(sent // 2 <= refused[str(v)] for v in (1, 2, 3)), (refused, sent)
    assert "Traceback" not in ln.log("ground") + "".join(ln.log(f"vehicle-{s}") for s in (1, 2, 3))
    ln.assert_all_gone()
