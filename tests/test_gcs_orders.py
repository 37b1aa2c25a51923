"""Flying the formation from a ground station: pymavlink as the ground station (not the project's client code) on
the GCS bridge of a lockstep flight sets the leader's mode, sends it to a guided target 2 km away, uploads a
6-item mission with a DO_JUMP and starts it; the refusals are acknowledged and counted; the run folder holds the
orders, and ``report`` flies them again."""

from __future__ import annotations

import contextlib
import json
import math
import os
import queue
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import assert_same_flight
from pymavlink.dialects.v20 import common as mavlink2

from sitl_formation.analysis.logread import record_from_log
from sitl_formation.analysis.metrics import summarize
from sitl_formation.config.load import load_scenario
from sitl_formation.guidance.path import slot_positions
from sitl_formation.messages.geodesy import global_to_local, local_to_global

pytestmark = pytest.mark.timeout(300)

TARGET = (2150.0, 0.0)  # 2 km ahead of the leader at 6 s: it starts at home, flying north at 25 m/s
RADIUS = 200.0
MISSION = [  # (MAV_CMD name, x north, y east, param1, param2, param3): short legs beside the guided target's orbit
    ("NAV_WAYPOINT", 2400.0, 200.0, 0.0, 0.0, 0.0),
    ("NAV_WAYPOINT", 2400.0, 450.0, 0.0, 0.0, 0.0),
    ("NAV_LOITER_TIME", 2150.0, 600.0, 3.0, 0.0, 120.0),  # 3 s on a 120 m circle
    ("DO_JUMP", 0.0, 0.0, 1.0, 1.0, 0.0),  # to item 1, once more
    ("NAV_WAYPOINT", 1950.0, 400.0, 0.0, 0.0, 0.0),
    ("NAV_LOITER_UNLIM", 1950.0, 150.0, 0.0, 0.0, 0.0),
]
REACHED = [0, 1, 2, 1, 2, 4]  # every item completed, the jump taken once


class Station:
    """A ground station on pymavlink: what it heard of each vehicle, read as it waits."""

    def __init__(self, mavutil: Any) -> None:
        self.mavutil = mavutil
        self.mav2 = mavutil.mavlink
        self.conn = mavutil.mavlink_connection("udpin:127.0.0.1:0", source_system=255, source_component=190)
        self.port = int(self.conn.port.getsockname()[1])
        self.modes: dict[int, str] = {}
        self.pos: dict[int, tuple[float, float, int]] = {}  # sysid -> (lat, lon, time_boot_ms)
        self.reached: list[int] = []
        self.texts: list[tuple[int, str]] = []
        self.acks: list[Any] = []
        self.other: list[Any] = []
        self.params: dict[int, dict[int, float]] = {}  # sysid -> param_index -> value

    def _take(self, m: Any) -> None:
        kind, src = m.get_type(), m.get_srcSystem()
        if kind == "HEARTBEAT" and m.get_srcComponent() == 1:
            self.modes[src] = self.mavutil.mode_string_v10(m)
        elif kind == "GLOBAL_POSITION_INT":
            self.pos[src] = (m.lat / 1e7, m.lon / 1e7, m.time_boot_ms)
        elif kind == "MISSION_ITEM_REACHED":
            self.reached.append(int(m.seq))
        elif kind == "STATUSTEXT":
            self.texts.append((src, m.text))
        elif kind in ("COMMAND_ACK", "MISSION_ACK"):
            self.acks.append(m)
        elif kind == "PARAM_VALUE":
            self.params.setdefault(src, {})[int(m.param_index)] = float(m.param_value)
        elif kind.startswith("MISSION_"):
            self.other.append(m)

    def until(self, what: str, cond: Callable[[], Any], timeout_s: float = 120.0) -> Any:
        deadline = time.monotonic() + timeout_s
        while True:
            got = cond()
            if got:
                return got
            if time.monotonic() > deadline:
                raise AssertionError(f"the ground station waited {timeout_s:.0f} s for {what}")
            m = self.conn.recv_match(blocking=True, timeout=0.2)
            if m is not None:
                self._take(m)

    def ack(self, command: int, send: Callable[[], None]) -> Any:
        self.acks.clear()
        send()
        return self.until(
            f"the COMMAND_ACK of {command}",
            lambda: next((a for a in self.acks if a.get_type() == "COMMAND_ACK" and a.command == command), None),
            10.0,
        )

    def mission_ack(self) -> Any:
        return self.until(
            "a MISSION_ACK", lambda: next((a for a in self.acks if a.get_type() == "MISSION_ACK"), None), 10.0
        )

    def xy(self, sysid: int, home: Any) -> tuple[float, float]:
        lat, lon, _ = self.pos[sysid]
        return global_to_local(lat, lon, home.lat_deg, home.lon_deg)

    def upload(self, sysid: int, items: list[Any]) -> Any:
        """The mission protocol as a ground station speaks it: MISSION_COUNT, then each item asked for."""
        self.acks.clear()
        self.conn.mav.mission_count_send(sysid, 1, len(items), 0)
        sent: set[int] = set()
        while True:
            req = self.until("a MISSION_REQUEST_INT or the MISSION_ACK", lambda: self.acks or next(
                (m for m in self.other if m.get_type() == "MISSION_REQUEST_INT"), None), 10.0)  # fmt: skip
            if self.acks:
                return self.acks[0]
            self.other = [m for m in self.other if m is not req]
            self.conn.mav.send(items[req.seq])
            sent.add(req.seq)


def _items(mav: Any, home: Any) -> list[Any]:
    """The mission's items, encoded by the ground station's own MAVLink (its dialect, as it speaks it now)."""
    out = []
    for seq, (name, x, y, p1, p2, p3) in enumerate(MISSION):
        cmd = getattr(mavlink2, f"MAV_CMD_{name}")
        if name == "DO_JUMP":
            frame, lat, lon = mavlink2.MAV_FRAME_MISSION, 0, 0
        else:
            frame = mavlink2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT
            la, lo = local_to_global(x, y, home.lat_deg, home.lon_deg)
            lat, lon = round(la * 1e7), round(lo * 1e7)
        out.append(mav.mission_item_int_encode(1, 1, seq, frame, cmd, 0, 1, p1, p2, p3, 0.0, lat, lon, 100.0))
    return out


def test_a_ground_station_flies_the_leader_to_a_target_and_a_mission_and_the_formation_keeps(run_flight) -> None:
    from pymavlink import mavutil

    home = load_scenario("paper").home
    gs = Station(mavutil)
    port = gs.port
    mav2 = mavlink2
    try:
        ln = run_flight("paper", "--duration", "600", "--set", "faults=[]", "--transport", "udp", "--no-twin",
                        "--gcs", f"udp:127.0.0.1:{port}")  # fmt: skip
        ln.wait_started()
        gs.until("the leader's HEARTBEAT (AUTO) and position", lambda: gs.modes.get(1) == "AUTO" and 1 in gs.pos)

        # refusals, each acknowledged as it should be
        ack = gs.ack(
            mav2.MAV_CMD_NAV_TAKEOFF, lambda: gs.conn.mav.command_long_send(1, 1, mav2.MAV_CMD_NAV_TAKEOFF, 0, *[0] * 7)
        )
        assert ack.result == mav2.MAV_RESULT_UNSUPPORTED
        lat, lon = local_to_global(*TARGET, home.lat_deg, home.lon_deg)
        reposition = lambda s: lambda: gs.conn.mav.command_int_send(s, 1, mav2.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, mav2.MAV_CMD_DO_REPOSITION, 0, 0, -1, 1, 0, math.nan, round(lat * 1e7), round(lon * 1e7), 100.0)  # noqa: E731  # fmt: skip
        ack = gs.ack(mav2.MAV_CMD_DO_REPOSITION, reposition(2))
        assert ack.result == mav2.MAV_RESULT_DENIED and ack.get_srcSystem() == 2
        gs.until("the wingman's reason", lambda: any(s == 2 and "only the leader" in t for s, t in gs.texts), 5.0)
        ack = gs.ack(11, lambda: gs.conn.mav.set_mode_send(1, mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 0))  # MANUAL
        assert ack.result == mav2.MAV_RESULT_DENIED
        assert gs.upload(2, _items(gs.conn.mav, home)).type == mav2.MAV_MISSION_DENIED  # a wingman flies no mission

        # a guided target 2 km ahead, once the wingmen have joined up (by 4 s in this flight; 6 s): reached, orbited
        gs.until("6 s of flight", lambda: gs.pos[1][2] >= 6000)
        ack = gs.ack(mav2.MAV_CMD_DO_REPOSITION, reposition(1))
        assert ack.result == mav2.MAV_RESULT_ACCEPTED
        gs.until("the leader in GUIDED", lambda: gs.modes.get(1) == "GUIDED", 10.0)  # its HEARTBEAT says so
        ordered_ms = gs.pos[1][2]
        d0 = math.dist(gs.xy(1, home), TARGET)
        assert d0 > 1900.0

        def there() -> bool:
            return 1 in gs.pos and math.dist(gs.xy(1, home), TARGET) < 1.1 * RADIUS

        gs.until("the leader at its target", there)
        transit_s = (gs.pos[1][2] - ordered_ms) / 1000.0
        # the stated time: straight to its circle at 25 m/s after at most a half turn at the guided rate (0.2 rad/s)
        assert transit_s < (d0 - 1.1 * RADIUS) / 25.0 + math.pi / 0.2 + 5.0, (transit_s, d0)

        # a mission: uploaded, read back, started, flown
        ack = gs.upload(1, _items(gs.conn.mav, home))
        assert ack.type == mav2.MAV_MISSION_ACCEPTED
        gs.other.clear()
        gs.conn.mav.mission_request_list_send(1, 1, 0)
        count = gs.until(
            "the MISSION_COUNT", lambda: next((m for m in gs.other if m.get_type() == "MISSION_COUNT"), None), 10.0
        )
        assert count.count == len(MISSION)
        gs.conn.mav.mission_request_int_send(1, 1, 3, 0)
        jump = gs.until("item 3", lambda: next((m for m in gs.other if m.get_type() == "MISSION_ITEM_INT"), None), 10.0)
        assert jump.command == mav2.MAV_CMD_DO_JUMP and (jump.param1, jump.param2) == (1.0, 1.0)
        ack = gs.ack(
            mav2.MAV_CMD_MISSION_START,
            lambda: gs.conn.mav.command_long_send(1, 1, mav2.MAV_CMD_MISSION_START, 0, *[0] * 7),
        )
        assert ack.result == mav2.MAV_RESULT_ACCEPTED
        gs.until("the leader in AUTO", lambda: gs.modes.get(1) == "AUTO", 10.0)
        gs.until(f"MISSION_ITEM_REACHED {REACHED}", lambda: len(gs.reached) >= len(REACHED))
        reached_ms = gs.pos[1][2]
        assert gs.reached[: len(REACHED)] == REACHED
        gs.until("the orbit of the last item", lambda: gs.pos[1][2] >= reached_ms + 5000)
        # a mode: LOITER (ArduPlane's 12), seen in the leader's HEARTBEAT
        ack = gs.ack(11, lambda: gs.conn.mav.set_mode_send(1, mav2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 12))
        assert ack.result == mav2.MAV_RESULT_ACCEPTED
        gs.until("the leader in LOITER", lambda: gs.modes.get(1) == "LOITER", 10.0)
        # the flight is long enough for a slow ground station: stopped once it has seen all (a partial summary)
        stop = subprocess.run(
            [sys.executable, "-m", "sitl_formation", "stop", ln.run_id], capture_output=True, text=True, timeout=60
        )
        assert stop.returncode == 0, stop.stderr
        rc, out = ln.wait()
        assert rc == 128 + signal.SIGTERM, out
    finally:
        gs.conn.close()

    s = json.loads((ln.out / "summary.json").read_text())
    g = s["gcs"]
    assert g["orders_taken"] == {"DO_REPOSITION": 1, "MISSION_START": 1, "SET_MODE": 1}, g
    assert g["orders_refused"] == {
        "DO_REPOSITION: DENIED": 1,
        "SET_MODE: DENIED": 1,
        "MISSION_COUNT: MAV_MISSION_DENIED": 1,
    }, g
    events = [json.loads(line) for line in (ln.out / "events.jsonl").read_text().splitlines()]
    orders = [e for e in events if e["event"] == "order"]
    assert [o["command"] for o in orders] == ["guided", "mission", "loiter"]
    assert [o["id"] for o in orders] == sorted({o["id"] for o in orders}) and len(orders) == 3  # new, increasing
    said = [e for e in events if e["event"] == "gcs_order"]
    assert len(said) == 5 and {e["result"] for e in said} == {"ACCEPTED", "DENIED"}

    # the formation kept its slots in comm mode through the transit
    rec = record_from_log(ln.out)  # the run folder, as report reads it: the orders are commands of its scenario
    assert [c.command for c in rec.scenario.commands] == ["guided", "mission", "loiter"]
    t, lead = rec.t_s, rec.vehicles[1].x_true[: rec.t_s.size]
    transit = (t >= orders[0]["t_s"]) & (np.hypot(lead[:, 2] - TARGET[0], lead[:, 3] - TARGET[1]) > 1.1 * RADIUS)
    transit &= t <= orders[1]["t_s"]
    assert transit.sum() > 500
    for sysid in (2, 3):
        tr = rec.vehicles[sysid]
        assert tr.slot_m is not None and set(np.asarray(tr.mode)[: t.size][transit]) == {"comm"}
        err = np.hypot(*(tr.x_true[: t.size, 2:4] - slot_positions(lead, tr.slot_m)).T)
        assert math.sqrt(float(np.mean(err[transit] ** 2))) <= 5.0, (sysid, float(np.sqrt(np.mean(err[transit] ** 2))))
    assert_same_flight(s, summarize(rec))  # report flies the same flight from the log


class MAVProxy:
    """``mavproxy.py --master tcp:...`` as a user runs it, its console read line by line as it comes; commands
    typed on its stdin."""

    def __init__(self, master: str, cwd: Path) -> None:
        exe = Path(sys.executable).parent / "mavproxy.py"
        cmd = [sys.executable, str(exe)] if exe.exists() else ["mavproxy.py"]
        self.proc = subprocess.Popen(
            [*cmd, "--master", master, "--nowait", "--source-system", "255"],
            cwd=cwd,
            stdin=subprocess.PIPE,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
            bufsize=1,
            start_new_session=True,
        )
        self.lines: queue.Queue[str] = queue.Queue()
        self.seen: list[str] = []
        threading.Thread(target=self._read, daemon=True).start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.put(line.rstrip("\n"))

    def type(self, command: str) -> None:
        assert self.proc.stdin is not None
        self.proc.stdin.write(command + "\n")
        self.proc.stdin.flush()

    def expect(self, text: str, timeout_s: float = 30.0) -> str:
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            try:
                line = self.lines.get(timeout=0.2)
            except queue.Empty:
                continue
            self.seen.append(line)
            if text in line:
                return line
        raise AssertionError(f"MAVProxy did not say {text!r} in {timeout_s:.0f} s; it said: {self.seen[-20:]}")

    def close(self) -> None:
        if self.proc.poll() is None:
            os.killpg(self.proc.pid, signal.SIGKILL)
        self.proc.wait(timeout=10)
        for f in (self.proc.stdin, self.proc.stdout):
            if f is not None:
                with contextlib.suppress(OSError):
                    f.close()


def json_events(out: Path, kind: str) -> list[dict[str, Any]]:
    """The events of ``kind`` in a run folder's events.jsonl so far."""
    path = out / "events.jsonl"
    lines = path.read_text().splitlines() if path.exists() else []
    return [e for e in (json.loads(x) for x in lines if x.strip()) if e.get("event") == kind]


def _free_endpoint_base(n: int) -> int:
    """A base port whose n endpoints (5760's rule: base + 10 (N - 1)) are free on loopback now."""
    for _ in range(50):
        probe = socket.socket()
        probe.bind(("127.0.0.1", 0))
        base = probe.getsockname()[1]
        probe.close()
        if base + 10 * n > 65535:
            continue
        socks = []
        try:
            for i in range(n):
                s = socket.socket()
                socks.append(s)
                s.bind(("127.0.0.1", base + 10 * i))
            return base
        except OSError:
            continue
        finally:
            for s in socks:
                s.close()
    raise AssertionError("no free ports for the endpoints")


def test_mavproxy_flies_a_real_time_leader_on_its_own_endpoint_while_the_relay_shows_every_vehicle(
    run_flight, tmp_path
) -> None:
    """MAVProxy (the test extra's) on vehicle 1's own endpoint: ``mode guided``, a ``guided`` target, ``wp load``
    of a mission file, ``param set``, each answered and said in events.jsonl; pymavlink on the fleet relay sees
    every vehicle, its mode's name and its parameters meanwhile; ``formation set`` moves the wingmen; and the
    monitor's ``--once --json`` snapshot of the same flight has every vehicle (one real-time flight for all)."""
    from pymavlink import mavutil

    home = load_scenario("paper").home
    base = _free_endpoint_base(3)
    relay = Station(mavutil)
    wp = tmp_path / "mission.txt"  # QGroundControl's WPL format, as MAVProxy's wp save writes it
    rows = [(16, 2000.0, 0.0, 0, 0), (16, 2000.0, 600.0, 0, 0), (177, 0.0, 0.0, 0, -1), (17, 1500.0, 300.0, 0, 0)]
    lines = ["QGC WPL 110"]
    for seq, (cmd, x, y, p1, p2) in enumerate(rows):
        lat, lon = local_to_global(x, y, home.lat_deg, home.lon_deg) if cmd != 177 else (0.0, 0.0)
        lines.append(f"{seq}\t0\t{3 if cmd != 177 else 2}\t{cmd}\t{p1}\t{p2}\t0\t0\t{lat:.7f}\t{lon:.7f}\t100\t1")
    wp.write_text("\n".join(lines) + "\n")
    mp = None
    try:
        ln = run_flight("paper", "--clock", "realtime", "--duration", "120", "--set", "faults=[]", "--no-twin",
                        "--gcs", f"udp:127.0.0.1:{relay.port}", "--gcs-per-vehicle", str(base))  # fmt: skip
        ln.wait_started()
        # on the fleet relay: every vehicle, its mode's name, its parameters
        relay.until(
            "every vehicle's HEARTBEAT and position", lambda: len(relay.modes) == 3 and len(relay.pos) == 3, 20.0
        )
        assert relay.modes[1] == "AUTO" and {relay.modes[2], relay.modes[3]} <= {"GUIDED", "LOITER"}, relay.modes
        assert all(
            abs(lat - home.lat_deg) < 0.1 and abs(lon - home.lon_deg) < 0.1 for lat, lon, _ in relay.pos.values()
        )
        for sysid in (1, 2, 3):
            relay.conn.mav.param_request_list_send(sysid, 1)
            relay.until(f"vehicle {sysid}'s 17 parameters", lambda s=sysid: len(relay.params.get(s, {})) == 17, 10.0)
        mp = MAVProxy(f"tcp:127.0.0.1:{base}", tmp_path)
        mp.expect("Detected vehicle 1:1")  # vehicle 1 alone on its endpoint
        mp.expect("Received 17 parameters")
        mp.type("mode guided")
        mp.expect("DO_SET_MODE: ACCEPTED")
        mp.expect("Mode GUIDED")  # its HEARTBEAT, named by MAVProxy
        lat, lon = local_to_global(1500.0, 1500.0, home.lat_deg, home.lon_deg)
        mp.type(f"guided {lat:.7f} {lon:.7f} 100")
        mp.expect("DO_REPOSITION: ACCEPTED")
        mp.type(f"wp load {wp}")
        mp.expect("MISSION_ACK: TYPE_MISSION: ACCEPTED")
        mp.type("param set NMPC_HORIZON 20")  # read-only here: the value stays, and it says why
        mp.expect("read-only")
        mp.type("mode auto")
        mp.expect("Mode AUTO")

        # the fleet command: a new formation, broadcast by the leader; and one the flight cannot fly
        def formation_set(spacing: str) -> subprocess.CompletedProcess[str]:
            argv = ["formation", "set", "line", "--spacing", spacing, "--run-id", ln.run_id]
            return subprocess.run(
                [sys.executable, "-m", "sitl_formation", *argv], capture_output=True, text=True, timeout=60
            )

        bad = formation_set("10")
        assert bad.returncode == 2 and bad.stderr.count("\n") == 1, bad.stderr
        assert (
            bad.stderr.startswith("sitl-formation formation: line at 10 m: wingman ")
            and "under 2 sep_min_m" in bad.stderr
        )
        ok = formation_set("60")
        assert ok.returncode == 0 and "formation line at 60 m applied at t = " in ok.stdout, (ok.stdout, ok.stderr)
        relay.until(
            "both wingmen in their new slots", lambda: {e["sysid"] for e in json_events(ln.out, "slot")} == {2, 3}, 20.0
        )

        mp.type("exit")
        # the monitor's snapshot of the same flight, as a script reads it
        r = subprocess.run([sys.executable, "-m", "sitl_formation", "monitor", "--once", "--json", "--run-id", ln.run_id],
                           capture_output=True, text=True, timeout=30)  # fmt: skip
        assert r.returncode == 0, r.stderr
        snap = json.loads(r.stdout)
        assert (
            snap["run_id"] == ln.run_id and snap["t_s"] >= 0.0 and [v["sysid"] for v in snap["vehicles"]] == [1, 2, 3]
        )
        keys = ("role", "alive", "mode", "position_m", "speed_mps", "heading_deg", "formation_error_m",
                "solve_time_ms", "last_heard_s_ago", "links", "rejected")  # fmt: skip
        assert all(key in v for v in snap["vehicles"] for key in keys), snap["vehicles"]
        stop = subprocess.run(
            [sys.executable, "-m", "sitl_formation", "stop", ln.run_id], capture_output=True, text=True, timeout=60
        )
        assert stop.returncode == 0, stop.stderr  # long enough for a slow ground station, stopped when done
        rc, out = ln.wait()
        assert rc == 128 + signal.SIGTERM, out
        r = subprocess.run([sys.executable, "-m", "sitl_formation", "monitor", "--once", "--run-id", ln.run_id],
                           capture_output=True, text=True, timeout=30)  # fmt: skip
        assert r.returncode == 1 and "no flight is running" in r.stderr
    finally:
        relay.conn.close()
        if mp is not None:
            mp.close()
    events = [json.loads(line) for line in (ln.out / "events.jsonl").read_text().splitlines()]
    said = [(e["request"], e["result"]) for e in events if e["event"] == "gcs_order"]
    denied = ("PARAM_SET", "DENIED")  # MAVProxy sends it again (up to 3 times) while the value it asked for is not seen
    assert [x for i, x in enumerate(said) if x != denied or said.index(denied) == i] == [
        ("DO_SET_MODE", "ACCEPTED"), ("DO_REPOSITION", "ACCEPTED"), denied, ("DO_SET_MODE", "ACCEPTED")], said  # fmt: skip
    assert [e["items"] for e in events if e["event"] == "gcs_mission"] == [4]
    orders = [e for e in events if e["event"] == "order"]
    assert [o["command"] for o in orders] == ["guided", "guided", "mission", "formation"]
    assert sorted((e["sysid"], tuple(e["slot_m"])) for e in events if e["event"] == "slot") == [
        (2, (0.0, -60.0)),
        (3, (0.0, 60.0)),
    ]
    s = json.loads((ln.out / "summary.json").read_text())
    ep = s["gcs_endpoints"]["1"]
    assert ep["target"] == f"tcpin:127.0.0.1:{base}" and ep["connections"] == 1 and ep["errors"] == {}
    assert ep["orders_taken"] == {"DO_SET_MODE": 2, "DO_REPOSITION": 1}
    assert s["gcs_endpoints"]["2"]["connections"] == 0 and s["gcs"]["errors"] == {}
    assert s["gcs"]["target"] == f"udp:127.0.0.1:{relay.port}" and s["gcs"]["received"]["PARAM_REQUEST_LIST"] == 3
