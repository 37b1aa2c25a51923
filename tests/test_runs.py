"""Run identity without flying: the registry and its look-ups, run-folder locks, progress lines, the signals of
``run``, and the tools' refusals with several flights alive (registry entries of this test process)."""

from __future__ import annotations

import contextlib
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import pytest

from ground.process import progress_line
from sitl_formation.launch import cli
from sitl_formation.launch.launcher import (
    AmbiguousRunError,
    FlightProgress,
    RegistryError,
    RunFolderError,
    claim_run_folder,
    find_run,
    format_run_brief,
    list_runs,
    parse_progress,
    private_dir,
    progress_fraction,
    run_id_of,
    runs_dir,
)
from sitl_formation.launch.monitor import format_header, format_text


@pytest.fixture
def registry(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> Path:
    """An empty run registry of this test's own."""
    monkeypatch.setenv("XDG_RUNTIME_DIR", str(tmp_path / "xdg"))
    d = runs_dir()
    d.mkdir(parents=True)
    return d


def register(d: Path, run_id: str, out: Path, **kw: Any) -> dict[str, Any]:
    """A registry entry as the launcher writes it, of a flight whose launcher is this process."""
    info = {
        "run_id": run_id,
        "transport": "udp",
        "connect": [],
        "zenoh_mode": "peer",
        "udp_base_port": 1,
        "sysids": [1, 2, 3],
        "out": str(out),
        "launcher_pid": os.getpid(),
        "started": time.time(),
        "clock": "realtime",
        "scenario": "paper",
        "state": "flying",
        "t_s": 12.3,
        "duration_s": 150.0,
        "real_time_factor": 1.0,
        "pids": {"launcher": os.getpid(), "ground": 11, "vehicle-1": 12},
        **kw,
    }
    (d / f"{run_id}.json").write_text(json.dumps(info))
    return info


# --------------------------------------------------------------------------- progress in sim time


def test_the_progress_at_a_status_moves_with_sim_time_at_any_tick() -> None:
    n, ts_s = 1500, 0.1
    ticks = [7, 33, 61, 119, 254, 1001, 1499]  # where the ground's half-second statuses happened to fall
    fractions = []
    for k in ticks:
        p = parse_progress(progress_line(k, n, k * ts_s, 2.5, n * ts_s))
        assert p is not None and (p.k, p.n, p.duration_s) == (k, n, 150.0)
        assert p.t_s == pytest.approx(k * ts_s, abs=0.05)
        assert p.fraction == pytest.approx(k * ts_s / 150.0, abs=1e-3)
        fractions.append(p.fraction)
    assert fractions == sorted(fractions) and len(set(fractions)) == len(fractions)  # every status moves the bar
    assert 0.0 < fractions[0] < 0.01 and fractions[-1] > 0.99


def test_progress_lines_that_are_not_or_are_broken_give_none() -> None:
    for line in (
        "",
        "PROGRESS",
        "PROGRESS 1 2",
        "PROGRESS a 2 0.1 1.0 0.2",
        "PROGRESS 3 2 0.3 1.0 0.2",
        "PROGRESS 1 2 nan 1.0 0.2",
        "PROGRESS 1 2 -1 1.0 0.2",
        "READY ground 255",
        "ground: start {}",
        "PROGRESS 1 2 0.1 1.0 0.2 extra words",
    ):
        assert parse_progress(line) is None, line
    old = parse_progress("PROGRESS 30 300 3.0 1.00")  # a ground without the duration in its line
    assert old is not None and old.duration_s == pytest.approx(30.0) and old.fraction == pytest.approx(0.1)
    assert progress_fraction(5.0, 0.0) == 0.0 and progress_fraction(200.0, 150.0) == 1.0


def test_the_bar_text_names_the_run_the_sim_time_and_the_real_time_factor() -> None:
    assert cli.format_progress("1a2b3c4d", None) == "run 1a2b3c4d  starting"
    text = cli.format_progress("1a2b3c4d", FlightProgress(123, 1500, 12.3, 2.456, 150.0))
    assert text == "run 1a2b3c4d  t = 12.3 / 150.0 s  real-time factor 2.46"


# --------------------------------------------------------------------------- run folders


def test_a_run_folder_is_locked_while_flown_and_never_flown_again(tmp_path: Path) -> None:
    out = tmp_path / "runs" / "run-paper-seed1"
    first = claim_run_folder(out)
    assert first.path == out and out.is_dir()
    first.set_owner("aaaa1111", 4242)
    with pytest.raises(
        RunFolderError,
        match=r"run-paper-seed1: in use by run aaaa1111 \(launcher pid 4242\); "
        r"give another --out",
    ):
        claim_run_folder(out)
    second = claim_run_folder(out, next_free=True)  # the default folder: the next free name
    assert second.path == tmp_path / "runs" / "run-paper-seed1-2"
    (out / "logs").mkdir()
    (out / "logs" / "launch.json").write_text(json.dumps({"run_id": "aaaa1111"}))
    (out / "events.jsonl").write_text('{"event": "start"}\n')
    first.release()
    with pytest.raises(RunFolderError, match=r"holds the flight of run aaaa1111 \(events.jsonl\); give another --out"):
        claim_run_folder(out)  # finished: never appended to
    third = claim_run_folder(out, next_free=True)  # -2 is still held
    assert third.path == tmp_path / "runs" / "run-paper-seed1-3"
    second.release()
    third.release()
    assert claim_run_folder(out, next_free=True).path == second.path  # -2 is free again: nothing was flown there


def test_a_folder_of_an_earlier_flight_without_a_lock_file_is_refused_as_it_is(tmp_path: Path) -> None:
    out = tmp_path / "simulate-run"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    with pytest.raises(RunFolderError, match="holds an earlier flight"):
        claim_run_folder(out)
    assert sorted(p.name for p in out.iterdir()) == ["summary.json"]  # nothing added to it


def test_a_cli_run_into_a_finished_folder_is_refused_with_one_line(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "done"
    out.mkdir()
    (out / "events.jsonl").write_text('{"event": "start"}\n')
    assert cli.main(["run", "paper", "--out", str(out), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert "\n" not in err and err.startswith(f"sitl-formation run: {out}: holds an earlier flight"), err
    assert (out / "events.jsonl").read_text() == '{"event": "start"}\n'


def test_the_run_id_of_a_folder_comes_from_its_launch_record_or_its_events(tmp_path: Path) -> None:
    a, b, c = tmp_path / "a", tmp_path / "b", tmp_path / "c"
    (a / "logs").mkdir(parents=True)
    (a / "logs" / "launch.json").write_text(json.dumps({"run_id": "feedbeef"}))
    b.mkdir()
    (b / "events.jsonl").write_text('not json\n{"event": "start", "run_id": "0badcafe"}\n')
    c.mkdir()
    (c / "events.jsonl").write_text('{"event": "start", "clock": "simulate"}\n')
    assert [run_id_of(d) for d in (a, b, c, tmp_path / "missing")] == ["feedbeef", "0badcafe", None, None]


# --------------------------------------------------------------------------- the registry


def test_find_run_never_guesses_among_several_flights(registry: Path, tmp_path: Path) -> None:
    with pytest.raises(LookupError, match="no flight is running at all"):
        find_run(None)
    one = register(registry, "aaaa1111", tmp_path / "one")
    assert find_run(None)["run_id"] == "aaaa1111"  # the only one
    register(registry, "bbbb2222", tmp_path / "two", started=time.time() + 1)
    with pytest.raises(AmbiguousRunError) as e:
        find_run(None)
    assert [r["run_id"] for r in e.value.runs] == ["aaaa1111", "bbbb2222"]  # oldest first
    line = str(e.value)
    assert "\n" not in line and line.startswith("2 flights are running; name one (--run-id ID): ")
    for rid, folder in (("aaaa1111", "one"), ("bbbb2222", "two")):
        assert f"{rid} (paper, realtime, {tmp_path / folder})" in line
    assert find_run("bbbb2222")["run_id"] == "bbbb2222"
    assert find_run(str(tmp_path / "one"))["run_id"] == "aaaa1111"  # by its run folder
    with pytest.raises(LookupError, match=r"no flight is running with run id cccc3333 \(running: aaaa1111, bbbb2222\)"):
        find_run("cccc3333")
    assert format_run_brief(one) == f"aaaa1111 (paper, realtime, {tmp_path / 'one'})"


@pytest.mark.integration  # a process of its own
def test_entries_of_launchers_that_are_gone_are_not_flights(registry: Path, tmp_path: Path) -> None:
    done = subprocess.run([sys.executable, "-c", "import os; print(os.getpid())"], capture_output=True, text=True)
    register(registry, "dead0001", tmp_path / "x", launcher_pid=int(done.stdout))  # exited and reaped
    register(registry, "reused01", tmp_path / "y", started=time.time() - 10 * 365 * 86400)  # a pid given out again
    (registry / "junk0001.json").write_text("{not json")
    (registry / "half0001.json.tmp").write_text("{}")  # a rewrite under way: not an entry
    assert list_runs() == []
    register(registry, "live0001", tmp_path / "z")
    assert [r["run_id"] for r in list_runs()] == ["live0001"]


@pytest.mark.parametrize("argv", [["link", "kill"], ["monitor", "--once"], ["stop"]])
def test_tools_refuse_with_several_flights_alive_and_none_named(
    registry: Path, tmp_path: Path, argv: list[str], capsys: pytest.CaptureFixture[str]
) -> None:
    register(registry, "aaaa1111", tmp_path / "one")
    register(registry, "bbbb2222", tmp_path / "two", started=time.time() + 1)
    assert cli.main(argv) == 2  # before any bus is opened or any signal sent (the launcher here is this process)
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert captured.out == "" and "\n" not in err, err
    assert err.startswith(f"sitl-formation {argv[0]}: 2 flights are running; name one ("), err
    assert "aaaa1111 (paper, realtime" in err and "bbbb2222 (paper, realtime" in err


def test_ps_lists_every_flight_with_its_time_folder_and_pids(
    registry: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert cli.main(["ps"]) == 0 and capsys.readouterr().out.strip() == "no flight is running"
    assert cli.main(["ps", "--json"]) == 0 and json.loads(capsys.readouterr().out) == []
    a = register(registry, "aaaa1111", tmp_path / "one")
    b = register(
        registry,
        "bbbb2222",
        tmp_path / "two",
        started=time.time() + 1,
        t_s=None,
        duration_s=None,
        state="starting",
        transport="zenoh",
        clock="lockstep",
    )
    assert cli.main(["ps", "--json"]) == 0
    assert json.loads(capsys.readouterr().out) == [a, b]
    assert cli.main(["ps"]) == 0
    header, one, two = capsys.readouterr().out.strip().splitlines()
    assert header.split()[:6] == ["run", "id", "scenario", "clock", "transport", "t"]
    assert one.split()[:8] == ["aaaa1111", "paper", "realtime", "udp", "12.3", "/", "150.0", "s"]
    assert one.split()[8:10] == ["flying", str(tmp_path / "one")]
    assert one.endswith(f"launcher {os.getpid()}, ground 11, vehicle-1 12")
    assert two.split()[:6] == ["bbbb2222", "paper", "lockstep", "zenoh", "-", "starting"]


def test_the_monitor_header_names_the_run_it_watches() -> None:
    snap = {
        "run_id": "1a2b3c4d",
        "scenario": "paper",
        "clock": "realtime",
        "out": "/data/runs/x",
        "t_s": 1.5,
        "duration_s": 150.0,
        "real_time_factor": 1.0,
        "vehicles": [],
    }
    header = format_header(snap)
    assert header.startswith("run 1a2b3c4d (paper, realtime, /data/runs/x)   t = 1.5 / 150.0 s"), header
    assert format_text(snap).splitlines()[0] == header
    assert format_header({"t_s": 1.5}).startswith("t = 1.5 s")  # a snapshot that names no run


# --------------------------------------------------------------------------- signals and pipes


def test_sighup_and_sigterm_end_the_flight_as_ctrl_c_does_and_not_the_teardown() -> None:
    before = {s: signal.getsignal(s) for s in (signal.SIGHUP, signal.SIGTERM, signal.SIGINT)}
    with cli._signals_end_the_flight() as quiet:
        for sig in (signal.SIGTERM, signal.SIGINT):
            with pytest.raises(KeyboardInterrupt) as e:  # the launcher's Ctrl-C path takes them
                os.kill(os.getpid(), sig)
                time.sleep(5.0)  # the handler runs at the next bytecode; never reached
            assert isinstance(e.value, cli._Interrupted) and e.value.signum == sig
        quiet()
        os.kill(os.getpid(), signal.SIGTERM)  # during the teardown: nothing is cut short
    assert {s: signal.getsignal(s) for s in before} == before


def test_a_flight_started_with_nohup_survives_its_terminal() -> None:
    old = signal.signal(signal.SIGHUP, signal.SIG_IGN)  # what nohup hands its command
    try:
        with cli._signals_end_the_flight():
            assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
            assert signal.getsignal(signal.SIGTERM) not in (signal.SIG_IGN, signal.SIG_DFL)
        assert signal.getsignal(signal.SIGHUP) is signal.SIG_IGN
    finally:
        signal.signal(signal.SIGHUP, old)


@pytest.mark.integration  # a process of its own
def test_a_process_whose_reader_vanished_flies_on_without_a_traceback() -> None:
    code = (
        "import sys\nfrom sitl_formation.host.procs import emit\n"
        "sys.stdin.read()\n"  # until the test has closed the pipe's read end
        "print([emit(f'PROGRESS {k} 10 0.{k} 1.00 1.0') for k in range(3)], file=sys.stderr)\n"  # then /dev/null
        "print('flew on', file=sys.stderr)\n"
    )
    proc = subprocess.Popen(
        [sys.executable, "-c", code], stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True
    )
    assert proc.stdout is not None and proc.stdin is not None and proc.stderr is not None
    proc.stdout.close()  # the launcher is gone
    proc.stdin.close()
    err = proc.stderr.read()
    proc.stderr.close()
    assert proc.wait(timeout=60) == 0, err
    assert err.splitlines() == ["[False, True, True]", "flew on"], err  # no BrokenPipeError, not even at exit


class _StandIn:
    """Stands in for ``launch.Launcher`` in ``cli.main(["run", ...])``: keeps its config, flies nothing."""

    configs: list[Any] = []

    def __init__(self, cfg: Any, sysids: Any, on_line: Any) -> None:
        self.configs.append(cfg)
        self.children: list[Any] = []

    def launch(self) -> int:
        assert self.configs[-1].out.is_dir()  # claimed, and locked while it "flies"
        with pytest.raises(RunFolderError, match="in use by run"):
            claim_run_folder(self.configs[-1].out)
        return 1

    def teardown(self) -> None:
        pass


def test_run_without_out_takes_the_next_free_folder_and_says_so_first(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    import sitl_formation.launch.launcher

    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(sitl_formation.launch.launcher, "Launcher", _StandIn)
    _StandIn.configs = []
    first = Path("runs") / "run-paper-seed1"
    first.mkdir(parents=True)
    (first / "events.jsonl").write_text('{"event": "start"}\n')
    assert cli.main(["run", "--no-progress"]) == 1  # the stand-in's flight "did not complete"
    (cfg,) = _StandIn.configs
    assert cfg.out == Path("runs") / "run-paper-seed1-2" and cfg.scenario_name == "paper"
    lines = capsys.readouterr().err.splitlines()
    assert lines[0] == (
        f"sitl-formation run: run {cfg.run_id} (paper, lockstep over zenoh), folder "
        f"runs/run-paper-seed1-2 (runs/run-paper-seed1 holds an earlier flight)"
    ), lines
    assert (first / "events.jsonl").read_text() == '{"event": "start"}\n'  # the earlier flight untouched
    claim_run_folder(cfg.out).release()  # released at the end: free again (nothing was flown into it)


# --------------------------------------------------------------------------- a registry only the user can use

OTHER_UID = 65534  # nobody


def _plant(registry: Path, run_id: str, out: Path, uid: int = OTHER_UID, **kw: Any) -> Path:
    """A registry entry another user wrote (this test runs as root: it can give the file away)."""
    register(registry, run_id, out, **kw)
    p = registry / f"{run_id}.json"
    os.chown(p, uid, -1)
    return p


def test_a_planted_registry_entry_is_ignored(
    registry: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    assert os.getuid() == 0, "these checks plant files of another user: run as root"
    _plant(registry, "evil0001", tmp_path / "evil", udp_base_port=40000)  # another user's file, naming our pid
    target = register(tmp_path, "link0001", tmp_path / "t")  # a good entry, elsewhere: linked in
    (registry / "link0001.json").symlink_to(tmp_path / "link0001.json")
    register(registry, "open0001", tmp_path / "o")
    os.chmod(registry / "open0001.json", 0o666)  # anyone could have rewritten it
    (registry / "misn0001.json").write_text(json.dumps({**target, "run_id": "real0001"}))  # another run's name
    assert list_runs() == []
    err = capsys.readouterr().err
    assert f"registry entry {registry / 'evil0001.json'} ignored: owned by uid {OTHER_UID}, not by you" in err
    assert f"registry entry {registry / 'link0001.json'} ignored: not a regular file" in err
    assert f"registry entry {registry / 'open0001.json'} ignored: writable by others" in err
    assert f"registry entry {registry / 'misn0001.json'} ignored: it names run 'real0001'" in err
    assert cli.main(["link", "kill"]) == 2  # nothing to send to: not the planted port
    assert "no flight is running at all" in capsys.readouterr().err
    register(registry, "good0001", tmp_path / "g")
    assert [r["run_id"] for r in list_runs()] == ["good0001"]


@pytest.mark.integration  # a process of another user
def test_an_entry_naming_another_users_process_is_no_flight(registry: Path, tmp_path: Path) -> None:
    assert os.getuid() == 0, "this test starts a process as another user: run as root"
    other = subprocess.Popen(["sleep", "60"], user=OTHER_UID)
    try:
        register(registry, "theirs01", tmp_path / "x", launcher_pid=other.pid, started=time.time() + 5)
        assert list_runs() == []
    finally:
        other.kill()
        other.wait()


def test_the_registry_directory_is_private(registry: Path) -> None:
    assert stat.S_IMODE(os.lstat(registry).st_mode) == 0o755  # as the fixture made it
    assert private_dir(registry)
    assert stat.S_IMODE(os.lstat(registry).st_mode) == 0o700  # closed to others, once it is used
    os.chown(registry, OTHER_UID, -1)
    with pytest.raises(RegistryError, match=rf"belongs to uid {OTHER_UID}, not to you"):
        private_dir(registry)
    assert list_runs() == []


def test_the_tmp_fallback_is_made_private_and_a_planted_one_refused(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    monkeypatch.delenv("XDG_RUNTIME_DIR", raising=False)
    uid = 4_000_000_000 + os.getpid() % 1000  # no real user: the /tmp path is this test's alone
    monkeypatch.setattr(os, "getuid", lambda: uid)
    d = runs_dir()
    assert d.parent == Path(f"/tmp/sitl-formation-{uid}")
    try:
        os.mkdir(d.parent, 0o777)
        os.chown(d.parent, OTHER_UID, -1)  # someone made it first, for everyone
        with pytest.raises(RegistryError, match=rf"/tmp/sitl-formation-{uid} belongs to uid {OTHER_UID}"):
            private_dir(d)
        assert not d.exists()  # nothing made inside
        assert list_runs() == []
        assert "no registered flight is read from it" in capsys.readouterr().err
        os.rmdir(d.parent)
        monkeypatch.setattr(os, "lstat", _lstat_as(uid))
        assert private_dir(d)
        for p in (d.parent, d):
            assert stat.S_IMODE(os.stat(p).st_mode) == 0o700
    finally:
        for p in (d, d.parent):
            with contextlib.suppress(OSError):
                os.rmdir(p)


def _lstat_as(uid: int) -> Any:
    """``os.lstat`` telling that what this process owns belongs to ``uid``."""
    real = os.lstat

    def lstat(path: Any) -> Any:
        st = real(path)
        if st.st_uid != os.geteuid():
            return st
        fields = list(st)
        fields[stat.ST_UID] = uid
        return os.stat_result(fields)

    return lstat


def test_link_and_monitor_refuse_a_registered_udp_port_that_no_process_of_the_run_holds(
    registry: Path, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    import socket

    from sitl_formation.host.procs import udp_port_holders

    taken = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # the "ground's" port, held by this process
    taken.bind(("127.0.0.1", 0))
    try:
        port = taken.getsockname()[1]
        assert udp_port_holders(port, [os.getpid(), 999_999]) == {os.getpid()}
        assert udp_port_holders(port, [999_999]) == set()
        register(registry, "squat001", tmp_path / "s", udp_base_port=port, pids={"ground": 999_999})
        assert cli.main(["link", "kill"]) == 2
        err = capsys.readouterr().err
        assert f"its ground's control port (udp port {port}) is held by none of its processes (999999)" in err
        assert cli.main(["monitor", "--once"]) == 1
        assert f"its ground's port (udp port {port}) is held by none of its processes" in capsys.readouterr().err
        taken.settimeout(2.0)
        register(registry, "squat001", tmp_path / "s", udp_base_port=port, pids={"ground": os.getpid()})
        assert cli.main(["link", "kill"]) == 0  # the run's own process holds it: sent there
        assert taken.recv(65536).startswith(b"sitlf\0sim/ctl\0")
    finally:
        taken.close()


def test_the_vehicles_niceness_leaves_the_ground_its_share_of_a_core_at_any_fleet_size() -> None:
    from sitl_formation.launch.launcher import GROUND_SHARE, NICE_FROM_VEHICLES, NICE_WEIGHTS, vehicle_nice

    assert vehicle_nice(NICE_FROM_VEHICLES - 1, 2) == 0 and vehicle_nice(3, 2) == 0  # small fleets: not niced
    assert vehicle_nice(10, 2) == 10 and vehicle_nice(50, 2) == 17 and vehicle_nice(50, 8) == 11
    assert vehicle_nice(500, 2) == 19  # no niceness leaves the share: the least priority there is
    for n in range(NICE_FROM_VEHICLES, 120):
        for cores in (1, 2, 4, 8):
            nice = vehicle_nice(n, cores)
            share = 1024 / (1024 + NICE_WEIGHTS[nice] * n / cores)
            assert share >= GROUND_SHARE or nice == 19
            if nice > 10:  # and the least niceness that does
                assert 1024 / (1024 + NICE_WEIGHTS[nice - 1] * n / cores) < GROUND_SHARE
            assert vehicle_nice(n + 1, cores) >= nice


def test_a_vehicle_process_is_deprioritized_in_its_own_scheduling_group() -> None:
    # each process leads its own session; where the kernel groups scheduling by session, a group's niceness is
    # what counts against the ground's (launcher.deprioritize)
    from sitl_formation.launch.launcher import VEHICLE_NICE, deprioritize

    mine = os.getpriority(os.PRIO_PROCESS, os.getpid())
    child = subprocess.Popen([sys.executable, "-c", "import time; time.sleep(30)"], start_new_session=True)
    try:
        assert deprioritize(child.pid, VEHICLE_NICE)
        assert os.getpriority(os.PRIO_PROCESS, child.pid) == VEHICLE_NICE
        group = Path(f"/proc/{child.pid}/autogroup")
        if group.exists():  # a kernel with sched_autogroup
            assert group.read_text().split()[-1] == str(VEHICLE_NICE)
        assert os.getpriority(os.PRIO_PROCESS, os.getpid()) == mine  # the caller keeps its own
    finally:
        child.kill()
        child.wait()
    assert not deprioritize(child.pid)  # gone: nothing to set, no error
