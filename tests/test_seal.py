"""The sealed sim plane, in process: run-bound keys, the seal, the sealed bus, the ground's tick-done rules.

Every forgery a local process without the key can make (plain JSON, a wrong key, another run's key, a
message replayed, moved to another plane, or sent under another role) is refused by the receiver, counted
by reason, and never reaches a handler; the ground takes a vehicle's tick-done once, and only for a tick the
flight is at. The live forms of these attacks are in tests/test_seal_live.py.
"""

from __future__ import annotations

import os
import random
import stat
from pathlib import Path

import pytest
from helpers import FakeClock
from test_hosts import _done

from sitl_formation.limits import CLI_SYSID, GROUND_SYSID
from sitl_formation.messages.seal import TRAILER_LEN, Opener, Sealer, body_of
from sitl_formation.messages.signing import PURPOSE_MAVLINK, PURPOSE_SIM, run_key
from sitl_formation.messages.sim import LinkCommand, Ready, Stop, Tick
from sitl_formation.transport.local_bus import LocalNetwork
from sitl_formation.transport.sealed import SealedBus

FLEET = bytes(range(32))
KEY = run_key(FLEET, "run-a", PURPOSE_SIM)
WALL_NS = 1_800_000_000 * 10**9


class NsClock:
    def __init__(self, t_ns: int = WALL_NS) -> None:
        self.t_ns = t_ns

    def __call__(self) -> int:
        return self.t_ns


def test_every_key_is_bound_to_its_run_and_its_purpose():
    keys = {run_key(FLEET, run, purpose) for run in ("run-a", "run-b") for purpose in (PURPOSE_SIM, PURPOSE_MAVLINK)}
    assert len(keys) == 4 and FLEET not in keys and all(len(k) == 32 for k in keys)
    assert run_key(FLEET, "run-a", PURPOSE_SIM) == KEY  # deterministic: every process derives the same
    with pytest.raises(ValueError, match="32 bytes"):
        run_key(b"short", "run-a", PURPOSE_SIM)


def test_a_sealed_message_opens_once_and_only_with_its_key_plane_and_run():
    clock = NsClock()
    sealer = Sealer(KEY, 2, wall_ns=clock)
    body = Ready(2, 1000, "0123abcd", "lockstep").encode()
    data = sealer.seal("sim/ready", body)
    assert len(data) == len(body) + TRAILER_LEN and body_of(data) == body
    opener = Opener(KEY, wall_ns=clock)
    assert opener.open("sim/ready", data) == (None, 2, body)
    assert opener.open("sim/ready", data)[0] == "replay"  # the same message again
    assert Opener(KEY, wall_ns=clock).open("sim/done", data)[0] == "bad_seal"  # moved to another plane
    other_run = run_key(FLEET, "run-b", PURPOSE_SIM)
    assert Opener(other_run, wall_ns=clock).open("sim/ready", data)[0] == "bad_seal"  # another run's
    assert Opener(KEY, wall_ns=clock).open("sim/ready", body)[0] == "unsealed"  # plain JSON
    forged = Sealer(os.urandom(32), 2, wall_ns=clock).seal("sim/ready", body)
    assert Opener(KEY, wall_ns=clock).open("sim/ready", forged)[0] == "bad_seal"  # a wrong key
    tampered = bytearray(data)
    tampered[3] ^= 1
    assert Opener(KEY, wall_ns=clock).open("sim/ready", bytes(tampered))[0] == "bad_seal"
    # later messages of the stream are taken, in order; an older one is a replay
    later = [sealer.seal("sim/ready", body) for _ in range(3)]
    assert [opener.open("sim/ready", d)[0] for d in (later[1], later[0], later[2])] == [None, "replay", None]


def test_a_first_message_older_than_the_window_is_stale():
    clock = NsClock()
    old = Sealer(KEY, GROUND_SYSID, wall_ns=NsClock(WALL_NS - 61 * 10**9)).seal("sim/tick", Stop().encode())
    recent = Sealer(KEY, GROUND_SYSID, wall_ns=NsClock(WALL_NS - 59 * 10**9)).seal("sim/tick", Stop().encode())
    opener = Opener(KEY, max_age_s=60.0, wall_ns=clock)
    assert opener.open("sim/tick", old)[0] == "stale" and opener.open("sim/tick", recent)[0] is None


def test_no_bytes_make_the_opener_raise():
    rng = random.Random(16)
    opener = Opener(KEY)
    good = Sealer(KEY, 2).seal("sim/done", b"{}")
    for _ in range(20_000):
        n = rng.randrange(0, 80)
        data = bytes(rng.randrange(256) for _ in range(n))
        if rng.random() < 0.3:  # a real trailer's shape with bytes flipped
            data = bytearray(good)
            data[rng.randrange(len(data))] ^= 1 << rng.randrange(8)
            data = bytes(data)
        reason, sender, body = opener.open("sim/done", data)
        assert reason in ("unsealed", "bad_seal") and sender is None and body == b""


@pytest.fixture
def net():
    return LocalNetwork()


def test_the_sealed_bus_hands_on_only_what_a_key_holder_sent_on_its_own_plane(net):
    ground = SealedBus(net.bus(GROUND_SYSID), KEY, GROUND_SYSID)
    got: list[bytes] = []
    ground.subscribe("sim/ctl", got.append)
    cli = SealedBus(net.bus(CLI_SYSID), KEY, CLI_SYSID)
    kill = LinkCommand("kill", "c1").encode()
    cli.publish("sim/ctl", kill)
    assert got == [kill]
    net.bus(CLI_SYSID).publish("sim/ctl", kill)  # no key
    SealedBus(net.bus(CLI_SYSID), run_key(FLEET, "run-b", PURPOSE_SIM), CLI_SYSID).publish("sim/ctl", kill)
    SealedBus(net.bus(2), KEY, 2).publish("sim/ctl", kill)  # a vehicle may not send link commands
    assert got == [kill]
    assert ground.refused == {"unsealed": 1, "bad_seal": 1, "wrong_sender": 1} and ground.refused_total == 3
    # the other planes pass as they are (MAVLink frames are signed on their own)
    tlm: list[bytes] = []
    ground.subscribe("tlm", tlm.append)
    net.bus(2).publish("tlm", b"\xfdframe")
    assert tlm == [b"\xfdframe"]


# ------------------------------------------------------------------------------------ the ground's rules


def test_the_ground_takes_a_tick_done_once_and_only_for_a_tick_it_is_at(net, tmp_path: Path):
    from ground.process import TICK_WINDOW, GroundConfig, GroundProcess
    from sitl_formation.config.load import load_scenario
    from sitl_formation.host.procs import BusSpec

    sc = load_scenario("paper", overrides={"duration_s": 10.0})
    spec = BusSpec("udp", "run-a", (1, 2, 3), udp_base_port=40_000)
    g = GroundProcess(
        GroundConfig(sc, spec, tmp_path, key=FLEET), open_bus=lambda sysid, planes: net.bus(sysid), now=FakeClock(0.0)
    )
    g.connect()
    v2 = SealedBus(net.bus(2), KEY, 2)
    for k in range(4):
        g.issue_tick(k)
    v2.publish("sim/done", _done(2, 3, 1.0).encode())
    v2.publish("sim/done", _done(2, 3, 99.0).encode())  # the same tick again: history is not rewritten
    v2.publish("sim/done", _done(2, 3 + TICK_WINDOW + 1, 0.0).encode())  # a tick the flight is far from
    net.bus(2).publish("sim/done", _done(2, 4, 150.0).encode())  # no key: a phantom
    assert list(g.taken_done()[2]) == [3] and g.taken_done()[2][3].x[3] == 1.0
    assert g.sim_refused() == {"duplicate": 1, "out_of_window": 1, "unsealed": 1}


def test_the_launchers_key_file_is_private_and_a_planted_one_is_refused(tmp_path: Path, monkeypatch):
    from sitl_formation.host.keys import client_sim_key, read_key_file, sim_key_path, write_key_file

    runs = tmp_path / "runs"
    path = sim_key_path(runs, "run-a")
    write_key_file(path, KEY)
    assert stat.S_IMODE(path.stat().st_mode) == 0o600 and stat.S_IMODE(runs.stat().st_mode) == 0o700
    monkeypatch.delenv("SITL_FORMATION_KEY", raising=False)
    assert client_sim_key(runs, "run-a") == KEY and client_sim_key(runs, "run-b") is None
    with pytest.raises(FileExistsError):
        write_key_file(path, KEY)  # never over a file already there
    os.chmod(path, 0o644)
    with pytest.raises(ValueError, match="readable or writable by others"):
        read_key_file(path)
    path.unlink()
    os.symlink(tmp_path / "elsewhere", path)
    with pytest.raises(ValueError, match="not a regular file"):
        read_key_file(path)
    monkeypatch.setenv("SITL_FORMATION_KEY", FLEET.hex())
    assert client_sim_key(runs, "run-b") == run_key(FLEET, "run-b", PURPOSE_SIM)


def test_a_tick_sealed_by_the_ground_reaches_the_vehicle_and_a_forged_one_is_counted(net):
    from sitl_formation.config.load import load_scenario
    from sitl_formation.host.procs import BusSpec
    from vehicles.process import VehicleConfig, VehicleProcess

    sc = load_scenario("paper", overrides={"duration_s": 10.0})
    spec = BusSpec("udp", "run-a", (1, 2, 3), udp_base_port=40_000)
    v = VehicleProcess(
        VehicleConfig(sc, 2, spec, FLEET, lockstep_wait_s=5.0), open_bus=lambda sysid, planes, inlets: net.bus(sysid)
    )
    v.connect()
    try:
        ground = SealedBus(net.bus(GROUND_SYSID), KEY, GROUND_SYSID)
        ground.publish("sim/tick", Tick(0, 0, (1, 2, 3)).encode())
        net.bus(GROUND_SYSID).publish("sim/tick", Tick(1, 100, (1, 3)).encode())  # a hidden kill, keyless
        net.bus(GROUND_SYSID).publish("sim/tick", Stop().encode())  # a forged end
        assert list(v.inbox.ticks) == [0] and not v.inbox.stop
        assert v.counted(_done(2, 0, 0.0)).bad_ticks == 2
    finally:
        v.close_v2v()


def test_the_monitor_says_when_the_ground_refused_sim_plane_messages():
    from sitl_formation.launch.monitor import format_header

    snap = {"t_s": 1.0, "duration_s": 10.0, "real_time_factor": 1.0, "vehicles": []}
    assert "sim:" not in format_header({**snap, "refused": {"ground": {}}})
    header = format_header({**snap, "refused": {"ground": {"sim: bad_seal": 2, "sim: unsealed": 3}}})
    assert "refused 5 (ground 5: sim: bad_seal 2, sim: unsealed 3)" in header


def test_a_bad_fleet_key_in_the_environment_is_one_line_from_the_launcher(tmp_path: Path, monkeypatch):
    from sitl_formation.host.keys import read_key_file
    from sitl_formation.launch.launcher import LaunchConfig, Launcher, LaunchError

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path))
    monkeypatch.setenv("SITL_FORMATION_KEY", "zz" * 32)
    launcher = Launcher(LaunchConfig("paper", tmp_path / "run"), [1, 2, 3], lambda name, line: None)
    with pytest.raises(LaunchError, match="SITL_FORMATION_KEY: 64 characters but not all hexadecimal") as e:
        launcher.write_run_key_file()
    assert "zz" not in str(e.value) and launcher.key_file is None
    monkeypatch.setenv("SITL_FORMATION_KEY", FLEET.hex())
    runs = tmp_path / "sitl-formation-runs"
    runs.mkdir(mode=0o700, exist_ok=True)
    (runs / "dead.key").write_text("00" * 32)  # a launcher killed before its teardown left it
    (runs / "alive.json").write_text("{}")
    (runs / "alive.key").write_text("00" * 32)
    launcher = Launcher(LaunchConfig("paper", tmp_path / "run"), [1, 2, 3], lambda name, line: None)
    launcher.write_run_key_file()
    assert not (runs / "dead.key").exists() and (runs / "alive.key").exists()
    path = launcher.key_file
    assert path is not None and read_key_file(path) == run_key(FLEET, launcher.run_id, PURPOSE_SIM)
    launcher.teardown()  # the flight is over: its key file goes with its registry entry
    assert not path.exists() and launcher.key_file is None
