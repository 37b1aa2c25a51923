"""A flight spread over hosts: the ground and the Zenoh router on one, vehicles on others, each host joining with
``sitl-formation join``. The hosts are Linux network namespaces on one switch (:mod:`netns`), each with its own
address and nothing else: the processes of two hosts reach each other only through their interfaces, as on two
machines. Lockstep over hosts is the flight ``simulate`` flies; real time takes a link kill and a ground restart;
a host behind 5 ms and 1 % loss flies the whole flight. Without namespaces (not root, a container that refuses)
these skip, saying why; the refusal of a joining host with another scenario needs none (loopback)."""

from __future__ import annotations

import json
import os
import secrets
import signal
import subprocess
import sys
from collections.abc import Callable, Iterator, Sequence
from pathlib import Path

import netns
import pytest
from helpers import KEY_ENV, REPO, Flight, alive, assert_same_flight, wait_for

from sitl_formation.analysis.metrics import summarize
from sitl_formation.config.load import load_scenario
from sitl_formation.sim.simulate import simulate

KEY = secrets.token_hex(32)  # the fleet's key, alike on every host (as a user exports it on each)
PORT = 7447


@pytest.fixture
def hosts() -> Iterator[netns.Hosts]:
    """Four hosts: ``g`` (the ground, and the run's router), ``a`` and ``b`` (vehicles), ``r`` (a router of its
    own, for a test that wants one); nothing of them left after."""
    why = netns.unavailable()
    if why is not None:
        pytest.skip(f"no network namespaces here: {why}")
    with netns.Hosts(["g", "a", "b", "r"]) as h:
        yield h
    assert h.leftovers() == []


Fly = Callable[..., Flight]


@pytest.fixture
def fly(tmp_path: Path) -> Iterator[Fly]:
    """``fly(name, command, args, prefix=())``: ``sitl-formation COMMAND ARGS`` with the fleet's key, its folder at
    ``tmp_path/name``; every one killed at the end, the test passed or not."""
    started: list[Flight] = []

    def start(name: str, command: str, args: Sequence[str], prefix: Sequence[str] = ()) -> Flight:
        f = Flight(tmp_path / name, args, {KEY_ENV: KEY}, command=command, prefix=prefix)
        started.append(f)
        return f

    yield start
    for f in started:
        f.kill()


def _run_id(ground: Flight) -> str:
    wait_for("the run's launch.json", lambda: (ground.out / "logs" / "launch.json").exists(), timeout_s=60)
    return ground.run_id


def _joined(j: Flight) -> None:
    rc, out = j.wait()
    assert rc == 0, f"join exit {rc}:\n{out}"
    assert "every vehicle flew to the end" in out


def _over_hosts(
    hosts: netns.Hosts, fly: Fly, flight: list[str], router: tuple[str, str], placement: dict[str, str]
) -> tuple[Flight, list[Flight]]:
    """``run`` on host ``g`` with its vehicles of ``placement`` and ``router`` (its option and endpoint), then a
    ``join`` on every other host of ``placement`` with its vehicles: the ground's flight and the joins."""
    option, endpoint = router
    ground = fly("g", "run", [*flight, "--vehicles", placement["g"], option, endpoint, "--no-pin", "--no-twin"],
                 hosts.run("g"))  # fmt: skip
    run_id = _run_id(ground)
    joins = [
        fly(name, "join", [endpoint, *flight, "--run-id", run_id, "--vehicles", which], hosts.run(name))
        for name, which in placement.items()
        if name != "g"
    ]
    return ground, joins


def test_vee10_over_three_hosts_in_lockstep_is_the_flight_simulate_flies(hosts: netns.Hosts, fly: Fly) -> None:
    router = ("--router-listen", f"tcp/{hosts.addr['g']}:{PORT}")
    placement = {"g": "1-4", "a": "5-7", "b": "8-10"}
    ground, joins = _over_hosts(hosts, fly, ["vee-10", "--duration", "12"], router, placement)
    summary = ground.finish()
    assert_same_flight(summary, summarize(simulate(load_scenario("vee-10", overrides={"duration_s": 12.0}))))
    for j in joins:
        _joined(j)
    assert set(ground.children()) == {"ground", "router", *(f"vehicle-{s}" for s in range(1, 5))}
    assert set(joins[0].children()) == {f"vehicle-{s}" for s in (5, 6, 7)}
    assert set(joins[1].children()) == {f"vehicle-{s}" for s in (8, 9, 10)}
    for f in (ground, *joins):
        f.assert_all_gone()


def test_a_real_time_flight_over_hosts_takes_a_link_kill_and_a_ground_restart(
    hosts: netns.Hosts, fly: Fly, tmp_path: Path
) -> None:
    # four hosts: a router of its own (`sitl-formation router`), the ground (and the leader), two of wingmen
    router = f"tcp/{hosts.addr['r']}:{PORT}"
    with open(tmp_path / "router.txt", "w") as log:
        standalone = subprocess.Popen(
            [*hosts.run("r"), sys.executable, "-m", "sitl_formation", "router", router],
            stdout=subprocess.PIPE, stderr=log, text=True, cwd=REPO, start_new_session=True,
        )  # fmt: skip
    assert standalone.stdout is not None
    assert standalone.stdout.readline().startswith("READY router")
    flight = ["paper", "--duration", "16", "--clock", "realtime"]
    ground, joins = _over_hosts(hosts, fly, flight, ("--router", router), {"g": "1", "a": "2", "b": "3"})
    run_id = ground.run_id
    ground.wait_started()
    ground.wait_sim_time(3.0)
    kill = subprocess.run(
        [*hosts.run("g"), sys.executable, "-m", "sitl_formation", "link", "kill", "--run-id", run_id],
        capture_output=True, text=True, timeout=60, cwd=REPO, env={**os.environ, KEY_ENV: KEY},
    )  # fmt: skip
    assert kill.returncode == 0, kill.stdout + kill.stderr
    ground.wait_sim_time(6.0)
    first = ground.children()["ground"]
    os.killpg(first, signal.SIGKILL)  # the ground's host loses its ground; the vehicles fly on, a new one attaches
    wait_for("the ground killed", lambda: not alive(first), timeout_s=10)
    rc, out = ground.wait()
    assert rc == 0, out
    assert "the ground died (signal 9)" in out
    for j in joins:
        _joined(j)
    s = ground.summary()
    assert s["completed"] and s["lost_vehicles"] == [] and s["supervisor"]["lost_vehicles"] == []
    events = ground.events()
    assert any(e["event"] == "attach" for e in events)
    kills = [e for e in events if e["event"] == "link" and e.get("source") == "runtime"]
    assert [e["action"] for e in kills] == ["kill"] and 3.0 <= kills[0]["t_s"] <= 6.5, kills
    radar = {e["sysid"]: e["t_s"] for e in events if e["event"] == "mode" and e["mode"] == "radar"}
    assert sorted(radar) == [2, 3], radar  # the wingmen on hosts a and b noticed the dead link and flew on radar
    assert all(kills[0]["t_s"] < t < kills[0]["t_s"] + 2.0 for t in radar.values()), radar
    assert "router" not in ground.children()  # the flight went through the router of host r, still up
    assert standalone.poll() is None
    standalone.send_signal(signal.SIGINT)
    assert standalone.wait(timeout=10) == 0  # Ctrl-C ends it cleanly
    standalone.stdout.close()


def test_a_host_behind_a_slow_lossy_link_flies_the_whole_flight(hosts: netns.Hosts, fly: Fly) -> None:
    # what host a sends to the router is 5 ms late and 1 % lost (netem, or a relay that does the same to TCP)
    reach, how = hosts.slow_link("a", to="g", port=PORT, delay_s=0.005, loss=0.01)
    flight = ["paper", "--duration", "10"]
    ground = fly("g", "run", [*flight, "--vehicles", "1", "--router-listen", f"tcp/{hosts.addr['g']}:{PORT}",
                              "--no-pin", "--no-twin"], hosts.run("g"))  # fmt: skip
    join = fly("a", "join", [f"tcp/{reach}", *flight, "--run-id", _run_id(ground), "--vehicles", "2-3"],
               hosts.run("a"))  # fmt: skip
    summary = ground.finish()
    _joined(join)
    assert_same_flight(summary, summarize(simulate(load_scenario("paper", overrides={"duration_s": 10.0}))))
    print(f"slow link by {how}")


def test_a_host_that_joins_with_another_scenario_is_refused_by_name(fly: Fly, tmp_path: Path) -> None:
    port = 20000 + secrets.randbelow(30000)
    router = f"tcp/127.0.0.1:{port}"
    ground = fly("g", "run", ["paper", "--duration", "5", "--vehicles", "1", "--router-listen", router,
                              "--ready-timeout", "10", "--no-twin"])  # fmt: skip
    run_id = _run_id(ground)
    join = fly(
        "a", "join", [router, "paper", "--duration", "5", "--seed", "7", "--run-id", run_id, "--vehicles", "2-3"]
    )
    rc, out = ground.wait()
    assert rc == 1, out
    log = ground.log("ground")
    assert "ready_refused" in log and "it flies another scenario" in log
    assert "vehicles not ready after 10 s: [2, 3] (refused: [2, 3]" in log
    rc, out = join.wait()  # the ground called the flight off: the joined vehicles end too, and say why
    assert rc == 1, out
    assert "the ground ended the flight before it started" in join.log("vehicle-2")
    events = [json.loads(line) for line in (ground.out / "events.jsonl").read_text().splitlines()]
    refused = sorted(e["sysid"] for e in events if e["event"] == "ready_refused")
    assert refused == [2, 3]  # each said once, though each vehicle sent its ready many times


def _tls_files(tmp: Path, router_address: str) -> tuple[Path, Path]:
    """A fleet CA and the router's certificate for ``router_address`` (``examples/zenoh/make_fleet.py``), the
    router's Zenoh configuration (TLS only, that certificate) and every other process's (TLS only, the CA)."""
    sys.path.insert(0, str(REPO / "examples" / "zenoh"))
    try:
        import make_fleet
    finally:
        sys.path.pop(0)
    certs = tmp / "certs"
    make_fleet.make_certs(certs, ["router"], addresses=[router_address])
    ca = str(certs / "ca.pem")
    router = tmp / "router.json5"
    router.write_text(json.dumps({"transport": {"link": {"protocols": ["tls"], "tls": {
        "root_ca_certificate": ca,
        "listen_certificate": str(certs / "router.pem"),
        "listen_private_key": str(certs / "router.key"),
    }}}}))  # fmt: skip
    client = tmp / "client.json5"
    client.write_text(json.dumps({"transport": {"link": {"protocols": ["tls"], "tls": {"root_ca_certificate": ca}}}}))
    return router, client


def test_a_fleet_over_hosts_flies_through_a_tls_router_and_plain_tcp_is_refused(
    hosts: netns.Hosts, fly: Fly, tmp_path: Path
) -> None:
    # the layout of docs/zenoh-security.md over a network: a router of its own on host r listening on TLS alone
    # (its certificate names its address), the ground and the leader on host g, the wingmen on host a
    router_cfg, client_cfg = _tls_files(tmp_path, hosts.addr["r"])
    router = f"tls/{hosts.addr['r']}:{PORT}"
    with open(tmp_path / "router.txt", "w") as log:
        standalone = subprocess.Popen(
            [*hosts.run("r"), sys.executable, "-m", "sitl_formation", "router", router, "--zenoh-config", str(router_cfg)],
            stdout=subprocess.PIPE, stderr=log, text=True, cwd=REPO, start_new_session=True,
        )  # fmt: skip
    try:
        assert standalone.stdout is not None
        assert standalone.stdout.readline().startswith("READY router"), (tmp_path / "router.txt").read_text()
        flight = ["paper", "--duration", "8", "--zenoh-config", str(client_cfg)]
        ground, joins = _over_hosts(hosts, fly, flight, ("--router", router), {"g": "1", "a": "2-3"})
        summary = ground.finish()
        for j in joins:
            _joined(j)
        assert_same_flight(summary, summarize(simulate(load_scenario("paper", overrides={"duration_s": 8.0}))))
        assert f"--zenoh-config {client_cfg}" in ground.console()  # the join line it printed for the other hosts
        # a process that speaks plain TCP to the router's port gets no session
        probe = (
            "from sitl_formation.transport.zenoh_bus import ZenohBus\n"
            "try:\n"
            f"    ZenohBus('probe', 200, connect=['tcp/{hosts.addr['r']}:{PORT}'], mode='client', connect_timeout_s=3)\n"
            "    print('OPENED')\n"
            "except OSError as e:\n"
            "    print('REFUSED', e)\n"
        )
        got = subprocess.run([*hosts.run("g"), sys.executable, "-c", probe], capture_output=True, text=True,
                             timeout=60, cwd=REPO)  # fmt: skip
        assert got.stdout.startswith("REFUSED"), got.stdout + got.stderr
    finally:
        standalone.send_signal(signal.SIGINT)
        assert standalone.wait(timeout=10) == 0
        if standalone.stdout is not None:
            standalone.stdout.close()
