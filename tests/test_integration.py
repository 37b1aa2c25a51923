"""Real processes over localhost: ``sitl-formation run`` with a ground and one process per UAV.

Every test starts the launcher through the ``run_flight`` fixture (tests/helpers.py: a
process group of its own), waits on the flight's own events (the launcher's exit, lines
in its logs, the sim time its ground reports), and has every group killed whatever
happens. The short scenario (tests/scenarios/short.toml) keeps the paper's
join-up and puts a kill at 10 s and a restore at 16 s inside 24 s of flight.
"""

from __future__ import annotations

import contextlib
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from helpers import SHORT, Flight, alive, assert_same_flight

from sitl_formation.analysis.metrics import summarize
from sitl_formation.config.load import load_scenario
from sitl_formation.sim.simulate import simulate

TIMEOUT_S = 120


@pytest.fixture(scope="module")
def simulated():
    return summarize(simulate(load_scenario(str(SHORT))))


def _first_change_after(v, t_s, mode):
    return next(m["t_s"] for m in v["mode_changes"] if m["t_s"] >= t_s - 1e-9 and m["mode"] == mode)


@pytest.mark.parametrize("transport", ["zenoh", "udp"])
def test_lockstep_run_equals_simulate(run_flight, simulated, transport):
    ln = run_flight(str(SHORT), "--transport", transport, "--no-twin", figures=True)
    rc, out = ln.wait()
    assert rc == 0, out
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["completed"] and s["clock"] == "lockstep" and s["transport"] == transport
    assert_same_flight(s, simulated)
    # the kill and the restore, seen from stale data alone
    for v in s["vehicles"]:
        if v["role"] == "wingman":
            assert 10.0 < _first_change_after(v, 10.0, "radar") <= 10.0 + 0.5 + 0.1 + 1e-9
            assert 16.0 < _first_change_after(v, 16.0, "comm") <= 16.2 + 1e-9
            assert v["v2v_delivered_while_all_killed"] == 0
    assert s["messages"]["v2v"]["dropped"] > 0 and s["messages"]["v2v"]["delivered"] > 0
    assert (ln.out / "flight.tlog").stat().st_size > 0
    for name in (
        "events.jsonl",
        "fig1_relative_distance.png",
        "fig2_controls_wingman1.png",
        "fig3_controls_wingman2.png",
    ):
        assert (ln.out / name).exists(), name
    ln.assert_all_gone()


def test_cpu_plan_evens_out_the_work_the_ground_counting_as_two_vehicles():
    from sitl_formation.launch.launcher import cpu_plan

    assert cpu_plan(4, [0, 1]) == [0, 1, 1, 0]  # the ground, vehicles 1, 2, 3
    plan = cpu_plan(21, [0, 1])  # 20 vehicles: 9 beside the ground, 11 on the other core
    assert plan[0] == 0 and plan[1:].count(0) == 9 and plan[1:].count(1) == 11
    assert cpu_plan(3, [5, 2, 7, 9]) == [2, 5, 7]
    assert cpu_plan(7, [0, 1, 2], ground_weight=1.0) == [0, 1, 2, 0, 1, 2, 0]  # as 1 vehicle: round robin
    assert cpu_plan(4, [3]) == [None] * 4 and cpu_plan(2, []) == [None, None]  # one core: nothing to place
    assert cpu_plan(0, [0, 1]) == []


def test_each_process_flies_pinned_to_its_core_and_no_pin_leaves_them_free(run_flight):
    from sitl_formation.launch.launcher import cpu_plan

    usable = sorted(os.sched_getaffinity(0))
    for args, pinned in (((), True), (("--no-pin",), False)):
        ln = run_flight("paper", "--clock", "realtime", "--duration", "4", "--no-twin", *args, name=f"run{len(args)}")
        ln.wait_started()
        deadline = time.monotonic() + 10
        while "cpus" not in json.loads((ln.out / "logs" / "launch.json").read_text()):
            assert time.monotonic() < deadline, "launch.json without the pinning's record"
            time.sleep(0.05)
        cpus = json.loads((ln.out / "logs" / "launch.json").read_text())["cpus"]
        kids = ln.children()
        plan = dict(zip(["ground", "vehicle-1", "vehicle-2", "vehicle-3"], cpu_plan(4, usable), strict=True))
        want = {n: c for n, c in plan.items() if c is not None} if pinned else {}
        assert cpus == want, (cpus, usable)
        for name, pid in kids.items():
            allowed = set()
            for t in os.listdir(f"/proc/{pid}/task"):
                with contextlib.suppress(ProcessLookupError):  # a thread that just ended
                    allowed.add(frozenset(os.sched_getaffinity(int(t))))
            assert allowed == {frozenset({want[name]}) if name in want else frozenset(usable)}, (name, allowed)
        rc, out = ln.wait()
        assert rc == 0, out
        ln.assert_all_gone()


def test_tlog_reads_back_with_pymavlink(run_flight):
    from pymavlink import mavutil

    ln = run_flight(str(SHORT), "--transport", "udp", "--no-twin", "--duration", "5")
    rc, out = ln.wait()
    assert rc == 0, out
    log = mavutil.mavlink_connection(str(ln.out / "flight.tlog"))
    counts: dict[tuple[int, int, str], int] = {}
    try:
        while (m := log.recv_match()) is not None:
            key = (m.get_srcSystem(), m.get_srcComponent(), m.get_type())
            counts[key] = counts.get(key, 0) + 1
    finally:
        log.close()
    for s in (1, 2, 3):
        assert counts[(s, 1, "LOCAL_POSITION_NED")] == 50
        assert counts[(s, 1, "HEARTBEAT")] == 5
        assert counts[(s, 200, "DEBUG_FLOAT_ARRAY")] == 50  # the simulator's true states
    assert not any(k[2] == "BAD_DATA" for k in counts)


def _link(*args: str) -> str:
    r = subprocess.run(
        [sys.executable, "-m", "sitl_formation", "link", *args], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_hard_outage_in_real_time_is_detected_and_recovered(run_flight):
    # 20 s: the restore must come before the end, though each `link` command is a fresh interpreter whose start
    # a loaded machine can stretch by seconds of the flight's real time
    ln = run_flight("paper", "--clock", "realtime", "--duration", "20", "--no-twin")
    ln.wait_started()
    run_id = json.loads((ln.out / "logs" / "launch.json").read_text())["run_id"]
    ln.wait_sim_time(3.0)  # let the formation fly on the link for a while
    killed = _link("kill", "--hard", "--run-id", run_id)
    assert "applied at t =" in killed
    t_kill = float(killed.rsplit("t =", 1)[1].split()[0])
    ln.wait_sim_time(t_kill + 2.0)
    restored = _link("restore", "--hard", "--run-id", run_id)
    t_restore = float(restored.rsplit("t =", 1)[1].split()[0])
    rc, out = ln.wait()
    assert rc == 0, out
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["clock"] == "realtime" and s["completed"]
    assert s["ticks"]["issued"] == 200
    for v in s["vehicles"]:
        if v["role"] == "wingman":
            assert t_kill < _first_change_after(v, t_kill, "radar") <= t_kill + 0.6 + 1e-9
            assert t_restore < _first_change_after(v, t_restore, "comm") <= t_restore + 2.0
    events = [json.loads(x) for x in (ln.out / "events.jsonl").read_text().splitlines()]
    assert [e["action"] for e in events if e["event"] == "link" and e["source"] == "runtime"] == ["kill", "restore"]
    ln.assert_all_gone()


@pytest.mark.parametrize("topology", ["mesh", "routed"])  # routed: the router process goes too
def test_ctrl_c_stops_everything(run_flight, topology):
    ln = run_flight("paper", "--clock", "realtime", "--duration", "60", "--no-twin", "--zenoh-topology", topology)
    ln.wait_started()
    assert ("router" in ln.children()) == (topology == "routed")
    os.kill(ln.proc.pid, signal.SIGINT)  # what Ctrl-C sends to the launcher
    rc, out = ln.wait(60)
    assert rc == 130, out
    ln.assert_all_gone()


def test_a_process_that_does_not_come_up_is_named_and_nothing_is_left(run_flight):
    ln = run_flight("paper", "--ready-timeout", "0.01", "--no-twin")
    rc, out = ln.wait(60)
    assert rc == 1
    assert "was not ready after" in out and ("vehicle-" in out or "ground" in out)
    ln.assert_all_gone()


def test_invalid_scenario_starts_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('name = "x"\nduration_s = "long"\nts_s = 0.1\n')
    r = subprocess.run(
        [sys.executable, "-m", "sitl_formation", "run", str(bad), "--out", str(tmp_path / "o")],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2
    assert str(bad) in r.stderr and "duration_s" in r.stderr
    assert not (tmp_path / "o").exists()


def test_a_killed_wingman_is_lost_and_the_others_fly_on(run_flight):
    from sitl_formation.messages.codec import Decoder, TruthDecoded
    from sitl_formation.messages.tlog import read_tlog

    ln = run_flight("paper", "--clock", "realtime", "--duration", "12", "--no-twin")
    ln.wait_started()
    ln.wait_sim_time(3.0)
    os.killpg(ln.children()["vehicle-3"], signal.SIGKILL)
    rc, out = ln.wait()
    assert rc == 0, out
    assert "vehicle-3 ended with exit code -9" in out
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["completed"] and s["lost_vehicles"] == [3]
    assert [v["sysid"] for v in s["vehicles"]] == [1, 2]  # the others flew the whole flight
    assert s["ticks"]["issued"] == 120
    dec = Decoder()
    last_ms = max(
        d.time_ms
        for _, f in read_tlog(ln.out / "flight.tlog")
        for d in dec.feed(f)
        if isinstance(d, TruthDecoded) and d.sysid == 3
    )
    lost = [
        e
        for e in map(json.loads, (ln.out / "events.jsonl").read_text().splitlines())
        if e["event"] == "vehicle_lost" and e["sysid"] == 3
    ]
    assert len(lost) == 1
    assert last_ms / 1000.0 < lost[0]["t_s"] <= last_ms / 1000.0 + 3.0 + 0.1 + 1e-9
    ln.assert_all_gone()


def test_a_wingman_restarted_mid_flight_rejoins(run_flight, monkeypatch):
    from sitl_formation.analysis.logread import read_truth
    from sitl_formation.launch.launcher import runs_dir

    monkeypatch.setenv("SITL_FORMATION_KEY", "5a" * 32)  # the fleet's key, which the restarted process needs too
    ln = run_flight("paper", "--clock", "realtime", "--duration", "20", "--no-twin")
    ln.wait_started()
    ln.wait_sim_time(3.0)
    old = ln.children()["vehicle-3"]
    os.killpg(old, signal.SIGKILL)
    ln.wait_sim_time(4.0)  # the airframe flies on without its computer
    run_id = json.loads((ln.out / "logs" / "launch.json").read_text())["run_id"]
    info = json.loads((runs_dir() / f"{run_id}.json").read_text())
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "vehicles",
            "--scenario",
            "paper",
            "--duration",
            "20",
            "--run-id",
            run_id,
            "--connect",
            info["connect"][0],
            "--id",
            "3",
            "--lockstep-wait",
            "0",
            "--rejoin",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        stdin=subprocess.DEVNULL,
        text=True,
        start_new_session=True,
    )
    try:
        rc, out = ln.wait()
        assert rc == 0, out
        v_out, _ = proc.communicate(timeout=30)
        assert proc.returncode == 0, v_out
    finally:
        if proc.poll() is None:
            os.killpg(proc.pid, signal.SIGKILL)
    events = [json.loads(line) for line in (ln.out / "events.jsonl").read_text().splitlines()]
    rejoin = [e for e in events if e["event"] == "vehicle_rejoin"]
    assert len(rejoin) == 1 and rejoin[0]["sysid"] == 3 and rejoin[0]["pid"] == proc.pid
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["completed"] and s["lost_vehicles"] == []
    assert not s["supervisor"]["duplicate_sysids"]  # a restart, not a second vehicle on its sysid
    assert [v["sysid"] for v in s["vehicles"]] == [1, 2, 3]  # it flew the whole flight, the gap included
    truth, _ = read_truth(ln.out / "flight.tlog")
    assert sorted(truth[3]) == list(range(200))  # no gap in the log: the stretch it was down is there too
    from sitl_formation.messages.codec import Decoder, TruthDecoded
    from sitl_formation.messages.tlog import read_tlog

    dec = Decoder()
    modes = [
        d.values[-1]
        for _, f in read_tlog(ln.out / "flight.tlog")
        for d in dec.feed(f)
        if isinstance(d, TruthDecoded) and d.sysid == 3
    ]
    assert modes[-1] == 1.0  # back on the link (MODE_CODES["comm"]) at the end
    assert 3.0 in modes  # and "lost" while it was down
    ln.assert_all_gone()


def test_mavlogdump_reads_the_tlog(run_flight):
    ln = run_flight(str(SHORT), "--transport", "udp", "--no-twin", "--duration", "3")
    rc, out = ln.wait()
    assert rc == 0, out
    tool = Path(sys.executable).parent / "mavlogdump.py"
    cmd = [sys.executable, str(tool)] if tool.exists() else ["mavlogdump.py"]
    r = subprocess.run(
        [
            *cmd,
            "--show-source",
            "--types",
            "HEARTBEAT,LOCAL_POSITION_NED,DEBUG_FLOAT_ARRAY",
            str(ln.out / "flight.tlog"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 0, r.stderr
    counts: dict[tuple[str, str, str], int] = {}
    for line in r.stdout.splitlines():
        kind = line.split(": ", 1)[1].split(" ", 1)[0]
        src = line.rsplit("srcSystem=", 1)[1].split()
        key = (src[0], src[1].split("=")[1], kind)
        counts[key] = counts.get(key, 0) + 1
    for sysid in ("1", "2", "3"):  # 3 s at 10 Hz: per vehicle, the expected frames of each kind
        assert counts[(sysid, "1", "HEARTBEAT")] == 3  # 1 Hz of sim time
        assert counts[(sysid, "1", "LOCAL_POSITION_NED")] == 30
        assert counts[(sysid, "1", "DEBUG_FLOAT_ARRAY")] == 60  # the plan, in two parts a tick
        assert counts[(sysid, "200", "DEBUG_FLOAT_ARRAY")] == 30  # the simulator's true state


# Routed, the v2v links go through the router's process, not the ground's: they outlive the ground too.
@pytest.mark.parametrize("topology", ["mesh", "routed"])
def test_a_ground_killed_mid_flight_leaves_a_whole_tlog_and_a_new_one_attaches(run_flight, topology):
    from sitl_formation.messages.tlog import read_tlog

    ln = run_flight("paper", "--clock", "realtime", "--duration", "20", "--no-twin", "--zenoh-topology", topology)
    ln.wait_started()
    tlog = ln.out / "flight.tlog"
    deadline = time.monotonic() + 20
    while (not tlog.exists() or tlog.stat().st_size < 60_000) and time.monotonic() < deadline:
        time.sleep(0.1)
    ground = ln.children()["ground"]
    os.killpg(ground, signal.SIGKILL)
    deadline = time.monotonic() + 10
    while alive(ground) and time.monotonic() < deadline:
        time.sleep(0.02)
    assert not alive(ground)
    size = tlog.stat().st_size
    records = list(read_tlog(tlog))
    assert len(records) > 200, (len(records), size)
    whole = sum(8 + len(f) for _, f in records)
    assert whole == size, (whole, size)  # one unbuffered write per record: none is half written
    from sitl_formation.messages.codec import Decoder

    dec = Decoder()
    for _, frame in records:
        dec.feed(frame)
    assert not dec.rejected, dec.rejected  # every record before the kill is a whole, valid frame

    # the vehicles fly on without a ground; `run` starts a new one, which attaches and logs to flight-2.tlog
    rc, out = ln.wait()
    assert rc == 0, out
    assert "the ground died (signal 9)" in out
    from sitl_formation.analysis.logread import read_truth

    before, _ = read_truth(tlog)
    after, _ = read_truth(ln.out / "flight-2.tlog")
    events = [json.loads(line) for line in (ln.out / "events.jsonl").read_text().splitlines()]
    attach = next(e for e in events if e["event"] == "attach")
    first_k = round(attach["t_s"] * 10)  # the first tick the new ground saw of every vehicle
    n = 200
    # ticks flown with no ground up, at least: meshed, the vehicles' sessions must find the new ground's
    # listener again (zenoh retries after a second or so); routed, it reaches their router at once (0.2 s measured)
    unlogged = 5 if topology == "mesh" else 1
    for s in (1, 2, 3):
        ks_before, ks_after = sorted(before[s]), sorted(after[s])
        assert ks_before == list(range(len(ks_before)))  # the first tlog: every tick up to the kill
        assert abs(ks_after[0] - first_k) <= 1  # the second: from where the new ground attached
        assert ks_after == list(range(ks_after[0], n))  # to the end, no gap
        assert ks_after[0] > ks_before[-1] + unlogged  # the vehicles flew on while no ground was up
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["completed"] and abs(s["attached_at_s"] - attach["t_s"]) <= 0.1 + 1e-9 and s["lost_vehicles"] == []
    assert s["supervisor"]["lost_vehicles"] == []  # none was lost, not even at the attach
    ln.assert_all_gone()


@pytest.fixture(scope="module")
def vee10_simulated():
    return summarize(simulate(load_scenario("vee-10", overrides={"duration_s": 12.0})))


# Over Zenoh ten vehicles are routed (ROUTED_FROM_VEHICLES): the ground and the vehicles are clients of a router.
@pytest.mark.parametrize("transport", ["udp", "zenoh"])
def test_vee10_as_ten_processes_in_lockstep_equals_simulate(run_flight, vee10_simulated, transport):
    ln = run_flight("vee-10", "--transport", transport, "--no-twin", "--duration", "12")
    rc, out = ln.wait(240)
    assert rc == 0, out
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["completed"] and s["lockstep_timeouts"] == 0
    assert [v["sysid"] for v in s["vehicles"]] == list(range(1, 11))
    for a, b in zip(s["vehicles"], vee10_simulated["vehicles"], strict=True):
        assert a["total_cost"] == pytest.approx(b["total_cost"], rel=1e-9, abs=1e-9)
        assert a["iterations_total"] == b["iterations_total"]
        assert a["mode_changes"] == b["mode_changes"]
    kids = ln.children()
    assert len(kids) == (12 if transport == "zenoh" else 11) and ("router" in kids) == (transport == "zenoh")
    topology = json.loads((ln.out / "logs" / "launch.json").read_text())["zenoh_topology"]
    assert topology == ("routed" if transport == "zenoh" else None)
    ln.assert_all_gone()


def test_zenoh_runs_are_routed_from_ten_vehicles_unless_told_or_configured():
    from sitl_formation.launch.launcher import zenoh_routed

    assert [zenoh_routed("auto", n, None) for n in (1, 3, 9, 10, 50)] == [False, False, False, True, True]
    assert not zenoh_routed("auto", 50, "z.json5")  # a configuration file describes the processes' own sessions
    assert zenoh_routed("routed", 3, None) and not zenoh_routed("mesh", 50, None)
    with pytest.raises(ValueError, match="routed cannot be combined with a zenoh configuration file"):
        zenoh_routed("routed", 3, "z.json5")
    with pytest.raises(ValueError, match="zenoh topology 'star'"):
        zenoh_routed("star", 3, None)


def test_tools_join_a_run_in_the_mode_its_registry_records():
    from sitl_formation.host.procs import bus_spec_from_registry

    info = {"transport": "zenoh", "run_id": "r1", "sysids": [1, 2], "connect": ["tcp/127.0.0.1:7447"]}
    assert bus_spec_from_registry({**info, "zenoh_mode": "client"}).zenoh_mode == "client"  # a routed run
    assert bus_spec_from_registry(info).zenoh_mode == "peer"  # a registry written before the router


def test_a_routed_run_with_a_zenoh_config_file_is_refused_before_anything_starts(tmp_path):
    cfg = tmp_path / "z.json5"
    cfg.write_text("{}")
    r = subprocess.run(
        [
            sys.executable,
            "-m",
            "sitl_formation",
            "run",
            "paper",
            "--zenoh-topology",
            "routed",
            "--zenoh-config",
            str(cfg),
            "--out",
            str(tmp_path / "o"),
        ],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2 and "--zenoh-topology routed cannot be combined" in r.stderr
    assert not (tmp_path / "o").exists()


# --------------------------------------------------------------------------- which flight is which


def _cli(*args: str, timeout: float = 90) -> subprocess.CompletedProcess[str]:
    return subprocess.run(
        [sys.executable, "-m", "sitl_formation", *args], capture_output=True, text=True, timeout=timeout
    )


def _flying(ln: Flight, timeout: float = 90) -> str:
    """Wait until the flight of ``ln`` is under way and its launcher has had a status of the ground (its
    registry entry has a sim time); its run id."""
    from sitl_formation.launch.launcher import runs_dir

    ln.wait_started(timeout)
    run_id = json.loads((ln.out / "logs" / "launch.json").read_text())["run_id"]
    deadline = time.monotonic() + timeout
    while True:
        try:
            if json.loads((runs_dir() / f"{run_id}.json").read_text()).get("t_s") is not None:
                return str(run_id)
        except (OSError, ValueError):
            pass
        assert time.monotonic() < deadline, f"no sim time in the registry of {run_id}"
        assert ln.proc.poll() is None, "the launcher ended"
        time.sleep(0.1)


def _runtime_links(ln: Flight) -> list[dict[str, object]]:
    events = [json.loads(line) for line in (ln.out / "events.jsonl").read_text().splitlines()]
    return [e for e in events if e["event"] == "link" and e.get("source") == "runtime"]


def test_with_two_flights_alive_tools_name_them_ps_lists_them_and_stop_ends_one(run_flight, tmp_path, monkeypatch):
    from sitl_formation.launch.launcher import list_runs, runs_dir

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "xdg"))  # a registry of this test's flights only
    args = ("paper", "--clock", "realtime", "--transport", "udp", "--duration", "300", "--no-twin")
    a, b = run_flight(*args, name="a"), run_flight(*args, name="b")
    ida, idb = _flying(a), _flying(b)
    assert ida != idb

    r = _cli("link", "kill")  # no --run-id: it refuses, listing both, and sends nothing
    line = r.stderr.strip()
    assert r.returncode == 2 and r.stdout == "" and "\n" not in line, r.stderr
    assert line.startswith("sitl-formation link: 2 flights are running; name one (--run-id ID): "), line
    for rid, ln in ((ida, a), (idb, b)):
        assert f"{rid} (paper, realtime, {ln.out.resolve()})" in line, line

    r = _cli("run", "paper", "--clock", "realtime", "--transport", "udp", "--out", str(a.out), "--no-progress")
    assert (
        r.returncode == 2
        and r.stderr.strip()
        == f"sitl-formation run: {a.out}: in use by run {ida} (launcher pid {a.proc.pid}); give another --out"
    ), r.stderr

    r = _cli("ps", "--json")
    assert r.returncode == 0, r.stderr
    runs = {x["run_id"]: x for x in json.loads(r.stdout)}
    assert sorted(runs) == sorted([ida, idb])
    for rid, ln in ((ida, a), (idb, b)):
        x = runs[rid]
        assert (x["scenario"], x["clock"], x["transport"], x["out"]) == (
            "paper",
            "realtime",
            "udp",
            str(ln.out.resolve()),
        )
        assert x["pids"] == {"launcher": ln.proc.pid, **ln.children()} and len(x["pids"]) == 5
        assert x["t_s"] >= 0.0 and x["duration_s"] == 300.0 and x["state"] == "flying"
    r = _cli("ps")
    assert r.returncode == 0 and len(r.stdout.strip().splitlines()) == 3, r.stdout
    for rid, ln in ((ida, a), (idb, b)):
        row = next(x for x in r.stdout.splitlines() if x.startswith(rid))
        assert str(ln.out.resolve()) in row and f"launcher {ln.proc.pid}" in row, row

    r = _cli("stop")
    assert r.returncode == 2 and "2 flights are running" in r.stderr and ida in r.stderr and idb in r.stderr

    r = _cli("stop", ida)  # as Ctrl-C: the partial summary, every process gone, the registry cleaned
    assert r.returncode == 0, r.stderr
    assert r.stdout.startswith(f"run {ida} (paper, realtime, {a.out.resolve()}): stopped; partial summary "), r.stdout
    rc, out = a.wait(60)
    assert rc == 128 + signal.SIGTERM, out
    assert out.splitlines()[0] == f"sitl-formation run: run {ida} (paper, realtime over udp), folder {a.out}", out
    assert "stopped by SIGTERM" in out
    s = json.loads((a.out / "summary.json").read_text())
    assert s["completed"] is False and s["clock"] == "realtime"
    assert not (runs_dir() / f"{ida}.json").exists()
    a.assert_all_gone()
    assert b.proc.poll() is None and [x["run_id"] for x in list_runs()] == [idb]  # the other flies on

    r = _cli("link", "kill")  # one flight alive: that one, and it says so
    assert r.returncode == 0 and r.stdout.startswith(f"run {idb} (paper, realtime, {b.out.resolve()}): link kill"), (
        r.stdout + r.stderr
    )
    deadline = time.monotonic() + 30
    while not _runtime_links(b):  # UDP: not acknowledged; the ground logs it when it takes it
        assert time.monotonic() < deadline, "the link kill never reached the flight"
        time.sleep(0.1)
    r = _cli("stop")
    assert r.returncode == 0 and r.stdout.startswith(f"run {idb} "), r.stdout + r.stderr
    rc, out = b.wait(60)
    assert rc == 128 + signal.SIGTERM, out
    b.assert_all_gone()
    assert list_runs() == [] and not list(runs_dir().glob("*.json"))
    assert [e["action"] for e in _runtime_links(b)] == ["kill"] and _runtime_links(a) == []  # b's, and b's only
    a_start = [json.loads(x) for x in (a.out / "events.jsonl").read_text().splitlines()]
    assert [e["run_id"] for e in a_start if e["event"] == "start"] == [ida]  # one flight in the folder


def test_sighup_to_run_ends_the_flight_as_ctrl_c_does(run_flight, tmp_path, monkeypatch):
    from sitl_formation.launch.launcher import list_runs, runs_dir

    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "xdg"))
    ln = run_flight("paper", "--clock", "realtime", "--transport", "udp", "--duration", "300", "--no-twin")
    run_id = _flying(ln)  # statuses flow through the ground's stdout to the launcher
    os.kill(ln.proc.pid, signal.SIGHUP)  # the terminal closed
    rc, out = ln.wait(90)
    assert rc == 128 + signal.SIGHUP, out
    assert "stopped by SIGHUP" in out
    ln.assert_all_gone()  # no orphan flies on
    assert not (runs_dir() / f"{run_id}.json").exists() and list_runs() == []
    logs = sorted((ln.out / "logs").glob("*.log"))
    assert [p.name for p in logs] == ["ground.log", "vehicle-1.log", "vehicle-2.log", "vehicle-3.log"]
    for p in logs:
        text = p.read_text()
        for bad in ("Traceback", "Exception ignored", "BrokenPipeError"):
            assert bad not in text, f"{p.name}:\n{text}"
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["completed"] is False and s["ticks"]["issued"] > 0
    events = [json.loads(x) for x in (ln.out / "events.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events if e["event"] in ("start", "end")] == ["start", "end"]
