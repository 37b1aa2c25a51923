"""The sealed sim plane against a local attacker without the key, in live flights over Zenoh and UDP.

The attacker is a process-local bus client with no key: over Zenoh a session of its own on the run's
rendezvous (``test_security.Attacker``), publishing on the run's key expressions under any sysid; over UDP
a plain socket sending datagrams with the run's header to the ground's and the vehicles' sim ports. It
forges every class of sim-plane message a flight acts on: tick-done messages that would pin a phantom
leader into the radars' truth or rewrite past ticks in the tlog, ticks carrying a kill or the end, a ``stop``
command, ready and rejoin messages under a sysid in use, and a status showing every vehicle lost. Each is
sent both as plain JSON and sealed with a key of its own.

The flights are lockstep, so an undisturbed flight of the same seed is ``simulate``'s (to 1e-9,
``helpers.assert_same_flight``): the attacked flight must be that flight, and every forgery must be counted
where the flight reports refusals (``summary.json``'s ``messages.sim``, the monitor's ``refused``, the ground's ``sim: REASON``).
A frame of one run relayed into another run with the same fleet key is refused the same way.
"""

from __future__ import annotations

import os
import secrets
import signal
import socket
import threading
import time
from typing import Any

import pytest
from helpers import KEY_ENV, SHORT, Flight, assert_same_flight, wait_for
from test_security import Attacker, _monitor_snapshot

from sitl_formation.analysis.metrics import summarize
from sitl_formation.config.load import load_scenario
from sitl_formation.messages.seal import Sealer
from sitl_formation.messages.sim import (
    LinkCommand,
    Ready,
    RejoinRequest,
    Status,
    Stop,
    Tick,
    TickDone,
    TruthRow,
)
from sitl_formation.sim.simulate import simulate

SYSIDS = (1, 2, 3)
PAPER_S = 40.0  # the paper's flight to past its link kill at 30 s: the wingmen fly on radar truth from then on


@pytest.fixture(scope="module")
def paper_simulated() -> dict[str, Any]:
    return summarize(simulate(load_scenario("paper", overrides={"duration_s": PAPER_S})))


@pytest.fixture(scope="module")
def short_simulated() -> dict[str, Any]:
    return summarize(simulate(load_scenario(str(SHORT))))


def _done(sysid: int, k: int, east_m: float) -> bytes:
    """A tick-done of vehicle ``sysid`` for tick ``k``, its true state ``east_m`` east (the phantom)."""
    x = (25.0, 0.0, 0.0, east_m)
    return TickDone(sysid, k, x, x, x, (0.0, 0.0), (0.0, 0.0), 1e-3, 1, None if sysid == 1 else "comm").encode()


def forgeries(n_steps: int) -> dict[str, list[tuple[int, bytes]]]:
    """Per plane, ``(claimed sysid, message)``: every forgery class, each plain and sealed with a wrong key."""
    plain: dict[str, list[tuple[int, bytes]]] = {
        # phantom truth: the leader's "latest" tick, 150 m east; and 60 past ticks rewritten
        "sim/done": [(1, _done(1, n_steps - 1, 150.0))] + [(1, _done(1, k, 150.0)) for k in range(60)],
        # a hidden kill (only the leader live, every link killed) and the end, from "the ground"
        "sim/tick": [
            (
                255,
                Tick(
                    k, k * 100, (1,), (LinkCommand("kill", f"fk{k}"),), (TruthRow(1, (25.0, 0, 0, 150.0), True),)
                ).encode(),
            )
            for k in range(0, n_steps, n_steps // 20)
        ]
        + [(255, Stop().encode())],
        "sim/ctl": [(254, LinkCommand("stop", "forged-stop").encode()), (254, LinkCommand("kill", "fk").encode())],
        "sim/ready": [(2, Ready(2, 4242, "0123abcd", "lockstep").encode()), (3, RejoinRequest(3, 4243).encode())],
    }
    wrong = secrets.token_bytes(32)
    return {plane: items + [(s, Sealer(wrong, s).seal(plane, m)) for s, m in items] for plane, items in plain.items()}


def forged_status() -> bytes:
    snap = {
        "t_s": 999.0,
        "real_time_factor": 1.0,
        "duration_s": 999.0,
        "ended": False,
        "vehicles": [{"sysid": s, "role": "leader" if s == 1 else "wingman", "alive": False} for s in SYSIDS],
    }
    return Status.of(snap).encode()


def _truth_frames(f: Flight) -> dict[int, int]:
    """The tlog's truth frames (component 200) by vehicle."""
    from sitl_formation.messages.tlog import read_tlog

    out: dict[int, int] = {}
    for _, frame in read_tlog(f.out / "flight.tlog"):
        if frame[6] == 200:
            out[frame[5]] = out.get(frame[5], 0) + 1
    return out


def _assert_undisturbed(f: Flight, s: dict[str, Any], simulated: dict[str, Any]) -> None:
    assert s["completed"] and s["lost_vehicles"] == [], s
    assert_same_flight(s, simulated)
    kinds = {e["event"] for e in f.events()}
    assert not kinds & {"duplicate_sysid", "vehicle_rejoin", "vehicle_lost"}, kinds
    assert s["supervisor"]["duplicate_sysids"] == {}
    frames = _truth_frames(f)
    assert frames[1] == frames[2] == frames[3] > 0, frames  # no tick of the leader's written twice


def test_keyless_forgeries_over_zenoh_are_refused_counted_and_change_nothing(run_flight, paper_simulated):
    sc = load_scenario("paper", overrides={"duration_s": PAPER_S})
    f = run_flight("paper", "--duration", repr(PAPER_S), "--no-twin")
    att = _attacker(f)
    try:
        att.capture(["v2v", "sim/tick"])
        att.wait_heard({"v2v/1", "v2v/2", "v2v/3"}, timeout_s=120)  # in the mesh, before or as the flight starts
        att.wait_heard({"sim/tick/255"}, timeout_s=120)
        att.stop_capture()
        plan = forgeries(sc.n_steps)
        for plane, items in plan.items():
            for sysid, data in items:
                att.put(plane, sysid, data)
        # a forged status, many times a second, while a monitor looks
        stop = threading.Event()

        def spam() -> None:
            status = forged_status()
            while not stop.wait(0.02):
                att.put("sim/status", 255, status)

        th = threading.Thread(target=spam, daemon=True)
        th.start()
        try:
            snap = _monitor_snapshot(f.run_id)
        finally:
            stop.set()
            th.join(10)
        assert f.proc.poll() is None, "the flight ended during the attack: it is too short for this machine"
        assert snap["t_s"] < PAPER_S and all(v["alive"] for v in snap["vehicles"]), snap
        assert (
            snap["refused"]["ground"].get("sim: unsealed", 0)
            == len(plan["sim/done"] + plan["sim/ctl"] + plan["sim/ready"]) // 2
        )
        s = f.finish()
    finally:
        att.close()
    _assert_undisturbed(f, s, paper_simulated)
    to_ground = len(plan["sim/done"]) + len(plan["sim/ctl"]) + len(plan["sim/ready"])
    assert s["messages"]["sim"]["refused"] == {"unsealed": to_ground // 2, "bad_seal": to_ground // 2}
    assert s["messages"]["sim"]["rejected"] == to_ground
    assert s["messages"]["sim"]["rejected_by_vehicle"] == {str(v): len(plan["sim/tick"]) for v in SYSIDS}


def _has_registry(f: Flight) -> bool:
    try:
        return bool(f.registry().get("connect") or f.registry().get("udp_base_port"))
    except (OSError, ValueError, KeyError):
        return False


def _attacker(f: Flight, timeout_s: float = 120.0) -> Attacker:
    """An attacker on ``f``'s rendezvous as soon as its ground listens (before the flight starts)."""
    wait_for("the run's registry entry", lambda: _has_registry(f), timeout_s=timeout_s)
    deadline = time.monotonic() + timeout_s
    while True:
        try:
            return Attacker(f)
        except Exception:  # noqa: BLE001 - the ground is not listening yet (zenoh's own error type)
            assert f.proc.poll() is None and time.monotonic() < deadline, f.console()
            time.sleep(0.5)


def test_keyless_forgeries_over_udp_are_refused_counted_and_change_nothing(run_flight, short_simulated):
    from sitl_formation.transport.udp_bus import ground_ports, vehicle_ports

    sc = load_scenario(str(SHORT))
    f = run_flight(str(SHORT), "--transport", "udp", "--no-twin")
    wait_for("the run's registry entry", lambda: _has_registry(f), timeout_s=120)
    base = int(f.registry()["udp_base_port"])
    run = f.run_id.encode()
    plan = forgeries(sc.n_steps)
    f.wait_sim_time(2.0, timeout_s=300)
    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        for plane, items in plan.items():
            ports = (
                [vehicle_ports(base, v)["sim"] for v in SYSIDS] if plane == "sim/tick" else [ground_ports(base)["sim"]]
            )
            for sysid, data in items:
                datagram = b"\0".join([b"sitlf", plane.encode(), str(sysid).encode(), run, data])
                for port in ports:
                    sock.sendto(datagram, ("127.0.0.1", port))
                time.sleep(0.002)  # loopback drops nothing at this pace
    finally:
        sock.close()
    assert f.proc.poll() is None, "the flight ended during the attack: it is too short for this machine"
    s = f.finish()
    _assert_undisturbed(f, s, short_simulated)
    to_ground = len(plan["sim/done"]) + len(plan["sim/ctl"]) + len(plan["sim/ready"])
    assert s["messages"]["sim"]["refused"] == {"unsealed": to_ground // 2, "bad_seal": to_ground // 2}
    assert s["messages"]["sim"]["rejected_by_vehicle"] == {str(v): len(plan["sim/tick"]) for v in SYSIDS}


def test_a_runs_genuine_frames_relayed_into_another_run_with_the_same_key_are_refused(
    run_flight, paper_simulated, tmp_path
):
    """Two runs share ``$SITL_FORMATION_KEY``; everything run A's leader and ground send is put into run B."""
    key = secrets.token_bytes(32).hex()
    a = run_flight("paper", "--clock", "realtime", "--duration", "120", "--no-twin", name="a", env={KEY_ENV: key})
    a.wait_started()
    att_a = Attacker(a)
    att_a.capture(["v2v", "tlm", "sim/tick", "sim/done", "sim/status"])
    att_a.wait_heard({"v2v/1", "sim/tick/255", "sim/done/1"})
    b = run_flight("paper", "--duration", repr(PAPER_S), "--no-twin", name="b", env={KEY_ENV: key})
    att_b = _attacker(b)
    relayed = 0
    stop = threading.Event()

    def relay() -> None:  # A's traffic, as it comes, into B under the same keys
        nonlocal relayed
        seen = 0
        while not stop.wait(0.01):
            with att_a._lock:
                new = att_a.captured[seen:]
            seen += len(new)
            for _, k, data in new:
                plane, _, sysid = k.rpartition("/")
                att_b.put(plane, int(sysid), data)
                relayed += 1

    try:
        att_b.capture(["v2v"])
        att_b.wait_heard({"v2v/1", "v2v/2", "v2v/3"}, timeout_s=120)
        th = threading.Thread(target=relay, daemon=True)
        th.start()
        try:
            s = b.finish()
        finally:
            stop.set()
            th.join(10)
    finally:
        att_b.close()
        att_a.close()
    assert relayed > 100
    _assert_undisturbed(b, s, paper_simulated)  # no mode change: B flew simulate's flight
    assert s["messages"]["sim"]["refused"].get("bad_seal", 0) > 0, s["messages"]["sim"]
    refused_v2v = s["supervisor"]["refused_by_vehicle"]
    assert refused_v2v["2"] > 0 and refused_v2v["3"] > 0, refused_v2v
    by_sender = s["supervisor"]["rejected_by_sender"]
    assert set(by_sender["1"]) == {"bad_signature"}, by_sender  # A's telemetry of its leader, in B's ground
    os.kill(a.proc.pid, signal.SIGINT)
    a.wait()
