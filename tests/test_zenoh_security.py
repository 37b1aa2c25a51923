"""Zenoh access control: the example configurations stop one vehicle publishing on another's keys.

Two layouts, from ``examples/zenoh/`` (see docs/zenoh-security.md):

* ``usrpwd-hub``: every process has a user name and password; the ground is a Zenoh
  router, the only process that checks them and the only one holding the access
  control; the vehicles are clients of it.
* ``mtls-mesh``: every process has its own certificate (CN = its name) from one CA;
  all are peers and each one holds the access control and filters what it receives.

Each test copies the committed files into ``tmp_path`` (their paths rewritten, the
mesh's fixed TLS port replaced by a free one, fresh certificates) and opens the
buses as the processes do: :func:`~sitl_formation.host.procs.open_bus` with the one
pattern ``sysid-{sysid}.json5``.

How absence is shown. The *forger* is one raw Zenoh session with vehicle 2's
credentials. It first publishes on its own key ``v2v/2`` until every observer has
one of those (bounded), then the forbidden samples (the leader's ``v2v/1``, the
ground's tick, ...), then a final marker on ``v2v/2``. One session's samples (same
priority, reliable) reach a subscriber in send order, and a bus hands them to its
handlers in arrival order across planes, so when an observer has the marker,
every forbidden sample that was going to reach it would already be there.
"""

from __future__ import annotations

import importlib.util
import json
import os
import shutil
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from contextlib import contextmanager, suppress
from pathlib import Path
from types import ModuleType
from typing import Any

import pytest
import zenoh

from sitl_formation.host.procs import BusSpec, open_bus, zenoh_config_for
from sitl_formation.launch.launcher import free_tcp_port
from sitl_formation.limits import GROUND_SYSID
from sitl_formation.transport.zenoh_bus import DEFAULT_LISTEN, ZenohBus, build_config

ROOT = Path(__file__).resolve().parents[1]
EXAMPLES = ROOT / "examples" / "zenoh"
SHORT = Path(__file__).parent / "scenarios" / "short.toml"
RUN = "sec"
TIMEOUT = 10.0
PATTERN = "sysid-{sysid}.json5"
OBSERVED = ("v2v", "tlm", "sim/tick", "sim/done", "sim/ready")


def _make_fleet() -> ModuleType:
    spec = importlib.util.spec_from_file_location("make_fleet", EXAMPLES / "make_fleet.py")
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


make_fleet = _make_fleet()


# -- the example files, copied and adapted --------------------------------------------------------


def _copy(layout: str, dst: Path, replace: dict[str, str]) -> Path:
    shutil.copytree(EXAMPLES / layout, dst, ignore=shutil.ignore_patterns("certs", ".gitignore"))
    replace = {f"examples/zenoh/{layout}/": f"{dst}/", **replace}
    for f in dst.glob("*.json5"):
        text = f.read_text()
        for old, new in replace.items():
            text = text.replace(old, new)
        f.write_text(text)
    return dst


def hub_files(tmp: Path) -> Path:
    return _copy("usrpwd-hub", tmp / "usrpwd-hub", {})


def mesh_files(tmp: Path, *more_names: str) -> tuple[Path, str]:
    """The mesh files with fresh certificates (also for ``more_names``), and the ground's TLS endpoint (a free port)."""
    pytest.importorskip("cryptography")
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    d = _copy("mtls-mesh", tmp / "mtls-mesh", {f"tls/127.0.0.1:{make_fleet.DEFAULT_TLS_PORT}": endpoint})
    make_fleet.make_certs(d / "certs", [*(make_fleet.name_of(s) for s in make_fleet.members([1, 2, 3])), *more_names])
    return d, endpoint


# -- what a subscriber saw -------------------------------------------------------------------------


class Seen:
    """Every payload a bus delivered, on any observed plane, in arrival order."""

    def __init__(self) -> None:
        self.items: list[bytes] = []
        self.cond = threading.Condition()

    def __call__(self, data: bytes) -> None:
        with self.cond:
            self.items.append(data)
            self.cond.notify_all()

    def wait_for(self, payload: bytes, timeout: float = TIMEOUT) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: payload in self.items, timeout)

    def wait_prefix(self, prefix: bytes, timeout: float = TIMEOUT) -> bool:
        with self.cond:
            return self.cond.wait_for(lambda: any(x.startswith(prefix) for x in self.items), timeout)

    def snapshot(self) -> list[bytes]:
        with self.cond:
            return list(self.items)


class Fleet:
    """Ground, leader 1 and wingmen 2, 3, each opened with its own file from one ``{sysid}`` pattern."""

    def __init__(self, files: Path, endpoint: str) -> None:
        self.pattern = str(files / PATTERN)
        self.endpoint = endpoint
        self.buses: dict[int, Any] = {}
        self.seen: dict[int, Seen] = {}
        try:
            self.buses[GROUND_SYSID] = open_bus(self.spec(ground=True), GROUND_SYSID, OBSERVED)
            for sysid in (1, 2, 3):
                self.buses[sysid] = open_bus(self.spec(), sysid, OBSERVED)
        except BaseException:
            self.close()
            raise
        for sysid, bus in self.buses.items():
            self.seen[sysid] = Seen()
            for plane in OBSERVED:
                bus.subscribe(plane, self.seen[sysid])

    def spec(self, *, ground: bool = False) -> BusSpec:
        if ground:
            return BusSpec("zenoh", RUN, (1, 2, 3), listen=(self.endpoint,), zenoh_config=self.pattern)
        return BusSpec(
            "zenoh", RUN, (1, 2, 3), connect=(self.endpoint,), zenoh_config=self.pattern, connect_timeout_s=TIMEOUT
        )

    def config_of(self, sysid: int) -> str:
        path = zenoh_config_for(self.pattern, sysid)
        assert path is not None
        return path

    def close(self) -> None:
        for bus in reversed(list(self.buses.values())):
            bus.close()


@contextmanager
def fleet(files: Path, endpoint: str) -> Iterator[Fleet]:
    f = Fleet(files, endpoint)
    try:
        yield f
    finally:
        f.close()


@contextmanager
def raw_session(config_file: str, endpoint: str) -> Iterator[Any]:
    """A plain Zenoh session (not a bus: it may put on any key) with a process's configuration file."""
    session: Any = zenoh.open(
        build_config(listen=DEFAULT_LISTEN, connect=[endpoint], config_file=config_file, connect_timeout_s=TIMEOUT)
    )
    try:
        yield session
    finally:
        session.close()


def key(plane: str, sysid: int) -> str:
    return f"sitlf/{RUN}/{plane}/{sysid}"


def publish_until_seen(bus: Any, plane: str, prefix: bytes, observers: list[Seen]) -> None:
    """Publish ``prefix`` + a count every 50 ms until every observer has one (a link may still be forming)."""
    deadline = time.monotonic() + TIMEOUT
    i = 0
    while not all(o.wait_prefix(prefix, 0.05) for o in observers):
        assert time.monotonic() < deadline, f"{prefix!r} did not reach every observer within {TIMEOUT} s"
        bus.publish(plane, prefix + b" %d" % i)
        i += 1


FORBIDDEN_FOR_2 = [  # (key, payload): what vehicle 2's credentials must not get through
    (key("v2v", 1), b"forged v2v/1: the leader's key"),
    (key("tlm", 1), b"forged tlm/1"),
    (key("sim/tick", GROUND_SYSID), b"forged sim/tick/255: the ground's tick"),
    (key("sim/done", 3), b"forged sim/done/3"),
    (key("sim/tick", 2), b"forged sim/tick/2: its own sysid, a plane only the ground publishes"),
]


def forge_as_vehicle_2(f: Fleet, observers: tuple[int, ...]) -> dict[int, list[bytes]]:
    """The forger's sequence (module docstring); returns what each observer had when the marker came."""
    pubs: dict[str, Any] = {}

    def put(session: Any, k: str, payload: bytes) -> None:
        if k not in pubs:
            pubs[k] = session.declare_publisher(
                k, congestion_control=zenoh.CongestionControl.BLOCK, reliability=zenoh.Reliability.RELIABLE
            )
        pubs[k].put(payload)

    with raw_session(f.config_of(2), f.endpoint) as forger:
        deadline = time.monotonic() + TIMEOUT
        i = 0
        while not all(f.seen[o].wait_prefix(b"forger ready", 0.05) for o in observers):
            assert time.monotonic() < deadline, {o: f.seen[o].snapshot()[-3:] for o in observers}
            put(forger, key("v2v", 2), b"forger ready %d" % i)
            i += 1
        for k, payload in FORBIDDEN_FOR_2:
            put(forger, k, payload)
        pubs[key("v2v", 2)].delete()  # a delete on its own key: a bus would deliver it as b""
        put(forger, key("v2v", 2), b"marker")
        for o in observers:
            assert f.seen[o].wait_for(b"marker"), f"observer {o} never got the marker"
        for p in pubs.values():
            p.undeclare()
    return {o: f.seen[o].snapshot() for o in observers}


def assert_nothing_forbidden(seen: dict[int, list[bytes]]) -> None:
    for observer, items in seen.items():
        got = [x for x in items if x.startswith(b"forged") or x == b""]
        assert not got, f"observer {observer} received {got}"
        assert items.index(b"marker") > 0


# -- the {sysid} pattern -----------------------------------------------------------------------------


def test_zenoh_config_pattern_gives_each_process_its_own_file() -> None:
    assert zenoh_config_for("cfg/sysid-{sysid}.json5", 2) == "cfg/sysid-2.json5"
    assert zenoh_config_for("cfg/{sysid}/{sysid}.json5", 255) == "cfg/255/255.json5"
    assert zenoh_config_for("cfg/fleet.json5", 3) == "cfg/fleet.json5"  # no pattern: the same file for all
    assert zenoh_config_for(None, 3) is None


def test_the_committed_examples_are_what_make_fleet_writes(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.chdir(tmp_path)  # the committed files carry paths relative to the checkout
    make_fleet.usrpwd_hub(Path("examples/zenoh/usrpwd-hub"), [1, 2, 3], demo=True)
    make_fleet.mtls_mesh(Path("examples/zenoh/mtls-mesh"), [1, 2, 3], certs=False)
    for layout in ("usrpwd-hub", "mtls-mesh"):
        made = tmp_path / "examples" / "zenoh" / layout
        committed = sorted(p.name for p in (EXAMPLES / layout).iterdir() if p.is_file() and p.name != ".gitignore")
        assert committed == sorted(p.name for p in made.iterdir())
        for name in committed:
            assert (made / name).read_text() == (EXAMPLES / layout / name).read_text(), f"{layout}/{name}"
            if name.endswith(".json5"):
                zenoh.Config.from_file(str(EXAMPLES / layout / name))  # zenoh 1.x reads it


# -- usrpwd-hub ----------------------------------------------------------------------------------------


def test_hub_vehicle_2_publishes_on_its_own_key_and_the_leader_gets_it(tmp_path: Path) -> None:
    files = hub_files(tmp_path)
    with fleet(files, f"tcp/127.0.0.1:{free_tcp_port()}") as f:
        publish_until_seen(f.buses[2], "v2v", b"v2v from 2", [f.seen[1], f.seen[3], f.seen[GROUND_SYSID]])
        publish_until_seen(f.buses[1], "tlm", b"tlm from 1", [f.seen[GROUND_SYSID]])
        publish_until_seen(f.buses[GROUND_SYSID], "sim/tick", b"tick from the ground", [f.seen[1], f.seen[3]])


def test_hub_vehicle_2_cannot_publish_on_the_leaders_or_the_grounds_keys(tmp_path: Path) -> None:
    files = hub_files(tmp_path)
    with fleet(files, f"tcp/127.0.0.1:{free_tcp_port()}") as f:
        seen = forge_as_vehicle_2(f, observers=(1, 3, GROUND_SYSID))
    assert_nothing_forbidden(seen)


@pytest.mark.parametrize("case", ["wrong password", "unknown user", "no credentials"])
def test_hub_refuses_a_session_without_valid_credentials(tmp_path: Path, case: str) -> None:
    files = hub_files(tmp_path)
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    usrpwd = {
        "wrong password": {"user": "uav2", "password": "not-the-password"},
        "unknown user": {"user": "uav9", "password": "demo-uav2-not-secret"},
        "no credentials": None,
    }[case]
    bad = tmp_path / "bad.json5"
    bad.write_text(
        json.dumps(
            {
                "mode": "client",
                "listen": {"endpoints": []},
                **({"transport": {"auth": {"usrpwd": usrpwd}}} if usrpwd else {}),
            }
        )
    )
    with fleet(files, endpoint):
        t0 = time.monotonic()
        with pytest.raises(TimeoutError, match=f"{endpoint} did not all answer .*credentials"):
            ZenohBus(RUN, 2, connect=[endpoint], config_file=str(bad), connect_timeout_s=1.0)
        assert time.monotonic() - t0 < 5.0


def test_usrpwd_identifies_only_the_session_that_opened_the_link(tmp_path: Path) -> None:
    """Why user/password needs the hub: on a link a session *opened*, it does not know who answered.

    Peer A holds the access control (default deny) and accepts user uav2 on its
    own keys. When B (uav2) connects to A, A knows it is uav2 and lets its v2v/2
    through; when A connects to B, A's side of the link has no user name, so the
    same sample from the same user is refused by default. In a peer mesh either
    side may open each link, so filtering by user name there is a coin toss.
    """
    hub = hub_files(tmp_path)
    control = json.loads(
        "\n".join(
            line for line in (hub / f"sysid-{GROUND_SYSID}.json5").read_text().splitlines() if not line.startswith("//")
        )
    )["access_control"]
    dictionary = str(hub / "credentials.txt")

    def peer_config(user: str, acl: bool) -> str:
        path = tmp_path / f"{user}-{acl}.json5"
        body: dict[str, Any] = {
            "scouting": {"gossip": {"enabled": False}},
            "transport": {
                "auth": {"usrpwd": {"user": user, "password": f"demo-{user}-not-secret", "dictionary_file": dictionary}}
            },
        }
        if acl:
            body["access_control"] = control
        path.write_text(json.dumps(body))
        return str(path)

    def delivered(a_connects_to_b: bool) -> bool:
        ep = f"tcp/127.0.0.1:{free_tcp_port()}"
        a_cfg, b_cfg = peer_config("uav1", True), peer_config("uav2", False)
        first, second = (b_cfg, a_cfg) if a_connects_to_b else (a_cfg, b_cfg)
        listener = ZenohBus(RUN, 2 if a_connects_to_b else 1, listen=[ep], config_file=first)
        try:
            opener = ZenohBus(
                RUN, 1 if a_connects_to_b else 2, connect=[ep], config_file=second, connect_timeout_s=TIMEOUT
            )
            try:
                a, b = (opener, listener) if a_connects_to_b else (listener, opener)
                seen = Seen()
                a.subscribe("v2v", seen)
                deadline = time.monotonic() + 3.0
                while time.monotonic() < deadline:
                    b.publish("v2v", b"v2v from uav2")
                    if seen.wait_for(b"v2v from uav2", 0.1):
                        return True
                return False
            finally:
                opener.close()
        finally:
            listener.close()

    assert delivered(a_connects_to_b=False)  # B opened the link: A knows it is uav2
    assert not delivered(a_connects_to_b=True)  # A opened it: unknown user, default deny


# -- mtls-mesh -----------------------------------------------------------------------------------------


def test_mesh_vehicle_2_publishes_on_its_own_key_and_the_leader_gets_it(tmp_path: Path) -> None:
    files, endpoint = mesh_files(tmp_path)
    with fleet(files, endpoint) as f:
        publish_until_seen(f.buses[2], "v2v", b"v2v from 2", [f.seen[1], f.seen[3], f.seen[GROUND_SYSID]])
        publish_until_seen(f.buses[1], "tlm", b"tlm from 1", [f.seen[GROUND_SYSID]])
        publish_until_seen(f.buses[GROUND_SYSID], "sim/tick", b"tick from the ground", [f.seen[1], f.seen[3]])


def test_mesh_vehicle_2_cannot_publish_on_the_leaders_or_the_grounds_keys(tmp_path: Path) -> None:
    files, endpoint = mesh_files(tmp_path)
    with fleet(files, endpoint) as f:
        seen = forge_as_vehicle_2(f, observers=(1, 3, GROUND_SYSID))
    assert_nothing_forbidden(seen)


def test_mesh_refuses_a_certificate_from_another_ca(tmp_path: Path) -> None:
    files, endpoint = mesh_files(tmp_path)
    make_fleet.make_certs(tmp_path / "other-ca", ["uav2"])
    bad = tmp_path / "bad.json5"
    bad.write_text((files / "sysid-2.json5").read_text().replace(str(files / "certs"), str(tmp_path / "other-ca")))
    # the file's endpoint is named, not the tcp argument it overrides
    with fleet(files, endpoint), pytest.raises(TimeoutError, match=f"{endpoint} did not all answer"):
        ZenohBus(RUN, 2, connect=["tcp/127.0.0.1:9"], config_file=str(bad), connect_timeout_s=1.0)


def test_mesh_a_certificate_outside_the_fleet_gets_nothing(tmp_path: Path) -> None:
    files, endpoint = mesh_files(tmp_path, "intruder")  # a certificate from the fleet's CA, a name the ACL lacks
    intruder_cfg = tmp_path / "intruder.json5"
    intruder_cfg.write_text((files / "sysid-2.json5").read_text().replace("/uav2.", "/intruder."))
    with fleet(files, endpoint) as f:
        intruder = ZenohBus(RUN, 9, config_file=str(intruder_cfg), connect_timeout_s=TIMEOUT)
        try:
            got = Seen()
            intruder.subscribe("v2v", got)
            assert not intruder.wait_matched("tlm", 0.5)  # nobody's subscriptions are declared to it
            intruder.publish("v2v", b"forged by a stranger")
            for i in range(20):  # the fleet's traffic flows meanwhile
                f.buses[2].publish("v2v", b"fleet %d" % i)
            assert f.seen[1].wait_for(b"fleet 19")
            assert f.seen[3].wait_for(b"fleet 19")
            assert got.snapshot() == []
            assert b"forged by a stranger" not in f.seen[1].snapshot() + f.seen[3].snapshot()
        finally:
            intruder.close()


# -- whole runs: `sitl-formation run --zenoh-config DIR/sysid-{sysid}.json5` ------------------------------


def _run(
    tmp_path: Path, pattern: Path | None, *extra: str, timeout: float = 120.0, scenario: Path = SHORT
) -> tuple[int, str, Path]:
    out = tmp_path / "run"
    option = [] if pattern is None else ["--zenoh-config", str(pattern)]
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "sitl_formation",
            "run",
            str(scenario),
            "--duration",
            "3",
            "--no-twin",
            "--no-progress",
            "--out",
            str(out),
            *option,
            *extra,
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
    )
    try:
        text, _ = proc.communicate(timeout=timeout)
    finally:
        _kill_group(proc.pid)
        kids = out / "logs" / "processes.json"
        for pid in json.loads(kids.read_text()).values() if kids.exists() else ():
            _kill_group(pid)
        proc.wait()
    return proc.returncode, text, out


def _kill_group(pid: int) -> None:
    with suppress(ProcessLookupError):
        os.killpg(pid, signal.SIGKILL)


def _logs(out: Path) -> str:
    return "".join(f"--- {p.name}\n{p.read_text()}" for p in sorted((out / "logs").glob("*.log")))


@pytest.mark.parametrize("layout", ["usrpwd-hub", "mtls-mesh"])
def test_a_run_flies_with_the_example_configs(tmp_path: Path, layout: str) -> None:
    files = hub_files(tmp_path) if layout == "usrpwd-hub" else mesh_files(tmp_path)[0]
    rc, text, out = _run(tmp_path, files / PATTERN)
    assert rc == 0, text + _logs(out)
    assert (out / "summary.json").exists()


def test_a_run_whose_vehicle_2_holds_vehicle_3s_credentials_never_starts(tmp_path: Path) -> None:
    """Vehicle 2's samples are then refused everywhere: its peers never hear it, so nobody is ready."""
    files = hub_files(tmp_path)
    f2 = files / "sysid-2.json5"
    f2.write_text(f2.read_text().replace('"uav2", "password": "demo-uav2', '"uav3", "password": "demo-uav3'))
    assert '"user": "uav3"' in f2.read_text()
    rc, text, out = _run(tmp_path, files / PATTERN, "--ready-timeout", "4")
    assert rc != 0
    assert "not ready" in text + _logs(out)
    assert not (out / "summary.json").exists()


# -- the scenario's [transport] zenoh_config ------------------------------------------------------------


def _scenario_with(tmp_path: Path, zenoh_config: str) -> Path:
    path = tmp_path / "secured.toml"
    path.write_text(SHORT.read_text() + f'\n[transport]\nzenoh_config = "{zenoh_config}"\n')
    return path


def test_a_run_flies_with_the_scenarios_zenoh_config(tmp_path: Path) -> None:
    """No --zenoh-config: the scenario's, relative to the scenario file, goes to every process."""
    hub_files(tmp_path)
    scenario = _scenario_with(tmp_path, "usrpwd-hub/" + PATTERN)
    rc, text, out = _run(tmp_path, None, scenario=scenario)
    assert rc == 0, text + _logs(out)
    assert json.loads((out / "summary.json").read_text())["completed"]
    launch = json.loads((out / "logs" / "launch.json").read_text())
    assert launch["zenoh_config"] == str(tmp_path / "usrpwd-hub" / PATTERN)


class _Launcher:
    """Stands in for sitl_formation.launch.launcher.Launcher: keeps the config it was given, starts nothing."""

    configs: list[Any] = []

    def __init__(self, cfg: Any, sysids: Any, on_line: Any) -> None:
        self.configs.append(cfg)
        self.children: list[Any] = []

    def launch(self) -> int:
        return 1

    def teardown(self) -> None:
        pass


def _handed(tmp_path: Path, monkeypatch: pytest.MonkeyPatch, *argv: str) -> tuple[int, str | None]:
    import sitl_formation.launch.launcher
    from sitl_formation.launch.cli import main

    _Launcher.configs = []
    monkeypatch.setattr(sitl_formation.launch.launcher, "Launcher", _Launcher)
    rc = main(["run", *argv, "--no-progress", "--out", str(tmp_path / "out")])
    return rc, (_Launcher.configs[0].zenoh_config if _Launcher.configs else None)


def test_the_command_line_wins_over_the_scenario(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    files = hub_files(tmp_path)
    scenario = _scenario_with(tmp_path, "usrpwd-hub/" + PATTERN)
    assert _handed(tmp_path, monkeypatch, str(scenario))[1] == str(files / PATTERN)
    other = tmp_path / "other.json5"
    other.write_text("{}")
    assert _handed(tmp_path, monkeypatch, str(scenario), "--zenoh-config", str(other))[1] == str(other)
    assert _handed(tmp_path, monkeypatch, str(SHORT))[1] is None
    capsys.readouterr()


def test_a_missing_zenoh_config_is_one_line_and_exit_2(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    files = hub_files(tmp_path)
    (files / "sysid-3.json5").unlink()
    scenario = _scenario_with(tmp_path, "usrpwd-hub/" + PATTERN)
    rc, handed = _handed(tmp_path, monkeypatch, str(scenario))
    err = capsys.readouterr().err
    assert (rc, handed) == (2, None)
    assert err == (f"{scenario}: transport.zenoh_config: {files}/sysid-3.json5 (the file of sysid 3): not found\n")
    rc, handed = _handed(tmp_path, monkeypatch, str(SHORT), "--zenoh-config", str(files / PATTERN))
    assert (rc, handed) == (2, None)
    assert capsys.readouterr().err == (
        f"sitl-formation run: --zenoh-config: {files}/sysid-3.json5 (the file of sysid 3): not found\n"
    )


def test_a_process_started_by_hand_takes_the_scenarios_zenoh_config(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    import argparse

    from sitl_formation.host.procs import KEY_ENV, add_common_args, setup_from_args

    monkeypatch.delenv(KEY_ENV, raising=False)
    files = hub_files(tmp_path)
    scenario = _scenario_with(tmp_path, "usrpwd-hub/" + PATTERN)
    p = argparse.ArgumentParser()
    add_common_args(p)
    _, _, spec = setup_from_args(p.parse_args(["--scenario", str(scenario)]), "vehicle")
    assert spec.zenoh_config == str(files / PATTERN)
    _, _, spec = setup_from_args(p.parse_args(["--scenario", str(scenario), "--zenoh-config", "x.json5"]), "vehicle")
    assert spec.zenoh_config == "x.json5"
