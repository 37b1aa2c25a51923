"""A flight rebuilt from its logs (sitl_formation.analysis.logreport, ``sitl-formation report``).

In-process flights of tests/scenarios/short.toml are written as logs with
``write_flight_log`` and read back; one end-to-end test reads the log of a real
``sitl-formation run`` over UDP and checks it against that run's summary.json.
"""

from __future__ import annotations

import json
import math
import os
import struct
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from helpers import Flight

from sitl_formation.analysis.experiment import comm_twin
from sitl_formation.analysis.flightlog import EVENTS, MODE_CODES, TLOG
from sitl_formation.analysis.logread import LogError, record_from_log, summary_from_log
from sitl_formation.analysis.logreport import report
from sitl_formation.analysis.logwrite import SYNTHETIC_EPOCH_US, write_flight_log
from sitl_formation.analysis.metrics import summarize
from sitl_formation.analysis.report import format_table1, table1
from sitl_formation.config.load import load_scenario, scenario_text
from sitl_formation.launch import cli
from sitl_formation.messages.codec import heartbeat_mode_code
from sitl_formation.messages.tlog import read_tlog
from sitl_formation.sim.simulate import FlightRecord, simulate

SHORT = Path(__file__).parent / "scenarios" / "short.toml"
EPOCH_US = 1_797_778_011_147_000  # a flight's start, as simulate and the ground take it (whole ms)
TIMEOUT_S = 120
REL = 1e-9


def assert_close(a: Any, b: Any, path: str = "", skip: tuple[str, ...] = ()) -> None:
    """Equal JSON-like values; floats to REL relative."""
    if isinstance(a, dict):
        assert isinstance(b, dict), path
        keys = set(a) - set(skip)
        assert keys == set(b) - set(skip), f"{path}: keys {sorted(keys ^ (set(b) - set(skip)))}"
        for k in keys:
            assert_close(a[k], b[k], f"{path}.{k}", skip)
    elif isinstance(a, (list, tuple)):
        assert len(a) == len(b), path
        for i, (x, y) in enumerate(zip(a, b, strict=True)):
            assert_close(x, y, f"{path}[{i}]", skip)
    elif isinstance(a, float) or isinstance(b, float):
        assert a is not None and b is not None, f"{path}: {a!r} vs {b!r}"
        assert math.isclose(a, b, rel_tol=REL, abs_tol=1e-300), f"{path}: {a!r} vs {b!r}"
    else:
        assert a == b, f"{path}: {a!r} vs {b!r}"


@pytest.fixture(scope="module")
def flights() -> dict[str, Any]:
    sc = load_scenario(SHORT)
    toml, _ = scenario_text(SHORT)
    rec = simulate(sc)
    twin = simulate(comm_twin(sc))
    return {"sc": sc, "toml": toml, "rec": rec, "twin": twin}


def make_run(flights: dict[str, Any], root: Path, twin: bool = True) -> Path:
    run = root / "run"
    write_flight_log(flights["rec"], run, flights["toml"], {}, flights["rec"].solver)
    if twin:
        write_flight_log(flights["twin"], run / "twin", flights["toml"], {}, flights["twin"].solver)
    return run


def assert_same_record(a: FlightRecord, b: FlightRecord) -> None:
    assert a.scenario == b.scenario
    assert a.solver == b.solver
    np.testing.assert_array_equal(a.t_s, b.t_s)
    assert a.link_events == b.link_events
    assert sorted(a.vehicles) == sorted(b.vehicles)
    for s, ta in a.vehicles.items():
        tb = b.vehicles[s]
        assert (ta.role, ta.slot_m, ta.follows) == (tb.role, tb.slot_m, tb.follows)
        for name in ("x_true", "x_est", "u", "u_solver", "solve_time_s"):
            x, y = getattr(ta, name), getattr(tb, name)
            assert x.shape == y.shape, name
            np.testing.assert_allclose(y, x, rtol=1e-13, atol=1e-300, err_msg=f"{s}.{name}")
        np.testing.assert_array_equal(ta.iterations, tb.iterations)
        np.testing.assert_array_equal(ta.delivered, tb.delivered)
        assert ta.mode == tb.mode
        assert ta.mode_changes == tb.mode_changes


# --------------------------------------------------------------------------- round trips


def test_record_round_trip(flights: dict[str, Any], tmp_path: Path) -> None:
    rec = flights["rec"]
    run = make_run(flights, tmp_path, twin=False)
    back = record_from_log(run)
    assert_same_record(rec, back)
    assert back.v2v == rec.v2v and back.wall_time_s == rec.wall_time_s
    assert any(c.mode == "radar" for tr in back.vehicles.values() for c in tr.mode_changes)  # the kill was seen
    assert [e.action for e in back.link_events] == ["kill", "restore"]
    assert_close(summarize(rec), summarize(back))


def test_twin_round_trip_keeps_its_faultless_scenario(flights: dict[str, Any], tmp_path: Path) -> None:
    twin = flights["twin"]
    write_flight_log(twin, tmp_path / "twin", flights["toml"], {}, twin.solver)  # the file's text has faults
    back = record_from_log(tmp_path / "twin")
    assert back.scenario.faults == () and back.link_events == []
    assert_same_record(twin, back)
    assert_close(summarize(twin), summarize(back))


def test_overrides_round_trip_paper(tmp_path: Path) -> None:
    sc = load_scenario("paper", overrides={"duration_s": 35.0, "seed": 2})
    rec = simulate(sc)
    write_flight_log(rec, tmp_path, scenario_text("paper")[0], {"duration_s": 35.0, "seed": 2}, rec.solver)
    back = record_from_log(tmp_path)
    assert back.scenario.seed == 2 and back.t_s.size == 350
    assert_same_record(rec, back)
    assert_close(summarize(rec), summarize(back))


def test_summary_from_log_keys(flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path, twin=False)
    s = summary_from_log(run)
    assert s["clock"] == "simulate" and s["transport"] == "memory"
    assert s["completed"] is True and s["lost_vehicles"] == []
    assert "ticks" not in s and "sim" not in s["messages"]
    assert s["messages"]["v2v"] == flights["rec"].v2v  # a write_flight_log log carries them
    assert "ticks" in s["rebuilt_from_log"]["not_rebuilt"]
    assert_close(
        summarize(flights["rec"]),
        s,
        skip=("clock", "transport", "completed", "lost_vehicles", "rebuilt_from_log", "messages"),
    )


def test_write_flight_log_refuses_a_log_that_would_not_rebuild(flights: dict[str, Any], tmp_path: Path) -> None:
    rec = flights["rec"]
    with pytest.raises(ValueError, match="scenario"):
        write_flight_log(rec, tmp_path, flights["toml"], {"seed": 7}, rec.solver)
    with pytest.raises(ValueError, match="solver"):
        write_flight_log(rec, tmp_path, flights["toml"], {}, "costate")


def test_written_log_stamps_are_the_epoch_plus_sim_time(flights: dict[str, Any], tmp_path: Path) -> None:
    from sitl_formation.messages.codec import Decoder, TruthDecoded

    n = flights["sc"].n_steps
    for epoch, run in ((SYNTHETIC_EPOCH_US, make_run(flights, tmp_path, twin=False)), (EPOCH_US, tmp_path / "e")):
        if epoch == EPOCH_US:
            write_flight_log(flights["rec"], run, flights["toml"], {}, flights["rec"].solver, epoch_us=EPOCH_US)
        records = list(read_tlog(run / TLOG))
        truth = [(us, d) for us, f in records if f[6] == 200 for d in Decoder(key=None).feed(f)]
        assert len(truth) == 3 * n and all(isinstance(d, TruthDecoded) for _, d in truth)
        assert all(us == epoch + d.time_ms * 1000 for us, d in truth)
        assert records[0][0] == epoch and records[-1][0] == epoch + (n - 1) * 100_000
        start = json.loads((run / EVENTS).read_text().splitlines()[0])
        assert (start["tlog_stamps"], start["tlog_epoch_us"]) == ("sim", epoch)


def _read_mavutil(path: Path, monkeypatch: pytest.MonkeyPatch) -> list[Any]:
    """Every message of a tlog as MAVExplorer reads it (pymavlink's mavutil), with ``_timestamp``."""
    for name in ("MAVLINK20", "MAVLINK_DIALECT"):  # mavutil sets them: restored after the test
        monkeypatch.setenv(name, os.environ.get(name, ""))
        if not os.environ[name]:
            monkeypatch.delenv(name)
    from pymavlink import mavutil

    log = mavutil.mavlink_connection(str(path), dialect="common")
    out = []
    try:
        while (m := log.recv_match()) is not None:
            out.append(m)
    finally:
        log.close()
    return out


def assert_positions_on_the_map(msgs: list[Any], sc: Any, epoch_us: int) -> None:
    """GLOBAL_POSITION_INT from every vehicle (component 1) every tick, near home and moving, on sim-time stamps."""
    from sitl_formation.messages.geodesy import global_to_local

    assert not [m for m in msgs if m.get_type() == "BAD_DATA"]
    n = sc.n_steps
    for v in sc.vehicles:
        gpi = [m for m in msgs if m.get_type() == "GLOBAL_POSITION_INT" and m.get_srcSystem() == v.sysid]
        assert [m.time_boot_ms for m in gpi] == [k * 100 for k in range(n)], v.sysid
        assert all(m.get_srcComponent() == 1 for m in gpi)
        assert all(m._timestamp == pytest.approx((epoch_us + m.time_boot_ms * 1000) / 1e6, abs=1e-6) for m in gpi)
        local = np.array([global_to_local(m.lat / 1e7, m.lon / 1e7, sc.home.lat_deg, sc.home.lon_deg) for m in gpi])
        assert np.hypot(local[:, 0], local[:, 1]).max() < 2_000.0  # 24 s at 25 m/s from within 100 m of home
        assert np.hypot(*(local[-1] - local[0])) > 10.0 * sc.duration_s  # and it moved (at 15 m/s or more)
        assert all(m.alt == round(sc.home.alt_m * 1000) and m.relative_alt == 0 for m in gpi)
        # each one is where the vehicle's own LOCAL_POSITION_NED of that tick says it is
        lpn = {m.time_boot_ms: m for m in msgs if m.get_type() == "LOCAL_POSITION_NED" and m.get_srcSystem() == v.sysid}
        for m, (north, east) in zip(gpi, local, strict=True):
            assert abs(north - lpn[m.time_boot_ms].x) < 0.02 and abs(east - lpn[m.time_boot_ms].y) < 0.02


def assert_one_log_per_vehicle(run: Path, sc: Any, monkeypatch: pytest.MonkeyPatch) -> None:
    """``by_vehicle/``: each vehicle's records of flight.tlog, its own GLOBAL_POSITION_INT track among them."""
    files = sorted(p.name for p in (run / "by_vehicle").iterdir())
    assert files == [f"flight-sysid{v.sysid}.tlog" for v in sc.vehicles]
    whole = list(read_tlog(run / TLOG))
    for v in sc.vehicles:
        mine = list(read_tlog(run / "by_vehicle" / f"flight-sysid{v.sysid}.tlog"))
        assert mine == [(us, f) for us, f in whole if f[5] == v.sysid]
    msgs = _read_mavutil(run / "by_vehicle" / "flight-sysid2.tlog", monkeypatch)
    assert {m.get_srcSystem() for m in msgs} == {2}
    assert sum(m.get_type() == "GLOBAL_POSITION_INT" for m in msgs) == sc.n_steps


def test_written_log_reads_in_pymavlink_as_a_flight(
    flights: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    sc, rec = flights["sc"], flights["rec"]
    write_flight_log(rec, tmp_path, flights["toml"], {}, rec.solver, epoch_us=EPOCH_US)
    msgs = _read_mavutil(tmp_path / TLOG, monkeypatch)
    assert_positions_on_the_map(msgs, sc, EPOCH_US)
    assert_one_log_per_vehicle(tmp_path, sc, monkeypatch)
    span = msgs[-1]._timestamp - msgs[0]._timestamp
    assert abs(span - sc.duration_s) <= sc.ts_s + 1e-6  # the time axis is the flight's
    n = sc.n_steps
    for s, tr in rec.vehicles.items():
        mine = [m for m in msgs if m.get_srcSystem() == s and m.get_srcComponent() == 1]
        kinds = [m.get_type() for m in mine]
        assert kinds.count("LOCAL_POSITION_NED") == n and kinds.count("ATTITUDE") == n
        assert kinds.count("DEBUG_FLOAT_ARRAY") == 0  # the plan is not in a record
        beats = [m for m in mine if m.get_type() == "HEARTBEAT"]
        assert len(beats) == n // 10  # 1 Hz of sim time
        assert [heartbeat_mode_code(b.base_mode, b.custom_mode) for b in beats] == [
            MODE_CODES[tr.mode[k]] for k in range(0, n, 10)
        ]  # the modes as the vehicles send them
        texts = [m.text for m in mine if m.get_type() == "STATUSTEXT"]
        assert texts == [c.text() for c in tr.mode_changes] and (s == 1) == (not texts)
        lpn = [m for m in mine if m.get_type() == "LOCAL_POSITION_NED"]
        np.testing.assert_allclose([(m.x, m.y) for m in lpn], tr.x_est[:, 2:4], rtol=1e-6)


@pytest.mark.integration  # a process of its own
def test_mavlogdump_reads_a_written_log(flights: dict[str, Any], tmp_path: Path) -> None:
    rec = flights["rec"]
    write_flight_log(rec, tmp_path, flights["toml"], {}, rec.solver, epoch_us=EPOCH_US)
    tool = Path(sys.executable).parent / "mavlogdump.py"
    cmd = [sys.executable, str(tool)] if tool.exists() else ["mavlogdump.py"]
    r = subprocess.run(
        [
            *cmd,
            "--format",
            "json",
            "--show-source",
            "--types",
            "GLOBAL_POSITION_INT,HEARTBEAT,DEBUG_FLOAT_ARRAY",
            str(tmp_path / TLOG),
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert r.returncode == 0, r.stderr
    counts: dict[tuple[int, int, str], int] = {}
    stamps = []
    for line in r.stdout.splitlines():
        meta = json.loads(line)["meta"]
        key = (meta["srcSystem"], meta["srcComponent"], meta["type"])
        counts[key] = counts.get(key, 0) + 1
        stamps.append(meta["timestamp"])
    n = flights["sc"].n_steps
    assert counts == {
        k: v
        for s in (1, 2, 3)
        for k, v in (
            ((s, 1, "GLOBAL_POSITION_INT"), n),
            ((s, 1, "HEARTBEAT"), n // 10),
            ((s, 200, "DEBUG_FLOAT_ARRAY"), n),
        )
    }
    assert min(stamps) == pytest.approx(EPOCH_US / 1e6, abs=1e-6)
    assert max(stamps) == pytest.approx(EPOCH_US / 1e6 + (n - 1) * 0.1, abs=1e-6)


# --------------------------------------------------------------------------- damaged and partial logs


def test_truncated_tlog_reads_what_is_whole(flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path, twin=False)
    data = (run / TLOG).read_bytes()
    ends, at = [], 0
    for _, f in read_tlog(run / TLOG):
        at += 8 + len(f)
        ends.append((at, f[6]))
    last_truth = max(end for end, compid in ends if compid == 200)
    (run / TLOG).write_bytes(data[: last_truth - 7])  # the writer died inside the last truth record
    n = flights["sc"].n_steps
    back = record_from_log(run)
    assert back.t_s.size == n - 1  # the last tick's last vehicle is cut: the common ticks are one fewer
    rec = flights["rec"]
    for s, tr in back.vehicles.items():
        np.testing.assert_allclose(tr.x_true, rec.vehicles[s].x_true[:n], rtol=1e-13)
        np.testing.assert_array_equal(tr.iterations, rec.vehicles[s].iterations[: n - 1])
    s = summary_from_log(run)
    assert s["duration_s"] == pytest.approx((n - 1) * 0.1)
    assert s["completed"] is False  # the log's end event says completed, but not every tick is in it


def test_unterminated_last_event_line_is_dropped(flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path, twin=False)
    with open(run / EVENTS, "a") as f:
        f.write('{"event": "mode", "t_s": 3')
    assert record_from_log(run).t_s.size == flights["sc"].n_steps


def _drop_frames_of(run: Path, sysid: int, from_k: int) -> None:
    keep = [
        (us, f)
        for us, f in read_tlog(run / TLOG)
        if not (f[5] == sysid and us >= SYNTHETIC_EPOCH_US + from_k * 100_000)
    ]
    (run / TLOG).write_bytes(b"".join(struct.pack(">Q", us) + f for us, f in keep))


def _edit_events(run: Path, lost: list[int] | None, extra: list[dict[str, Any]]) -> None:
    """Put ``extra`` events before the end event and set its ``lost`` (None: drop the end event)."""
    events = [json.loads(line) for line in (run / EVENTS).read_text().splitlines()]
    end = events.pop()
    assert end["event"] == "end"
    events += extra
    if lost is not None:
        events.append({**end, "lost": lost})
    (run / EVENTS).write_text("".join(json.dumps(e) + "\n" for e in events))


@pytest.mark.parametrize("with_end", [True, False])
def test_lost_vehicle_is_left_out(with_end: bool, flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path, twin=False)
    _drop_frames_of(run, 3, 200)
    _edit_events(
        run,
        [3] if with_end else None,
        [{"event": "vehicle_lost", "wall_time": 0.0, "t_s": 19.9, "sysid": 3, "source": "lockstep"}],
    )
    back = record_from_log(run)
    n = flights["sc"].n_steps
    assert back.t_s.size == n and sorted(back.vehicles) == [1, 2]  # as the ground: the others fly on
    s = summary_from_log(run)
    assert s["lost_vehicles"] == [3] and [v["sysid"] for v in s["vehicles"]] == [1, 2]
    assert s["completed"] is with_end  # the ground's rule: an end event saying so, and every tick flown
    rec = flights["rec"]
    for v in s["vehicles"]:
        assert math.isclose(v["total_cost"], summarize(rec)["vehicles"][v["sysid"] - 1]["total_cost"], rel_tol=REL)
    assert "lost vehicles [3]" in report([run])


def test_heartbeat_loss_for_good_is_left_out(flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path, twin=False)
    _edit_events(
        run,
        [],
        [
            {
                "event": "vehicle_lost",
                "wall_time": 0.0,
                "t_s": 5.0,
                "sysid": 2,
                "source": "heartbeat",
                "last_heartbeat_s": 1.0,
            }
        ],
    )
    back = record_from_log(run)
    assert sorted(back.vehicles) == [1, 3] and back.t_s.size == flights["sc"].n_steps
    assert summary_from_log(run)["lost_vehicles"] == [2]


def test_heartbeat_loss_and_back_changes_nothing(flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path, twin=False)
    _edit_events(
        run,
        [],
        [
            {
                "event": "vehicle_lost",
                "wall_time": 0.0,
                "t_s": 5.0,
                "sysid": 2,
                "source": "heartbeat",
                "last_heartbeat_s": 1.0,
            },
            {"event": "vehicle_back", "wall_time": 0.0, "t_s": 6.0, "sysid": 2, "lost_s": 1.0},
        ],
    )
    assert_same_record(flights["rec"], record_from_log(run))
    assert summary_from_log(run)["lost_vehicles"] == []


def test_vehicle_missing_ticks_without_lost_event(flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path, twin=False)
    _drop_frames_of(run, 2, 150)  # the ground crashed: no lost event, no end event
    lines = (run / EVENTS).read_text().splitlines()
    (run / EVENTS).write_text("\n".join(line for line in lines if '"end"' not in line) + "\n")
    back = record_from_log(run)
    assert back.t_s.size == 150 and all(tr.x_est.shape[0] == 150 for tr in back.vehicles.values())
    assert back.wall_time_s == 0.0
    assert summary_from_log(run)["completed"] is False


# --------------------------------------------------------------------------- the report


def test_report_one_run_with_twin(flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path)
    text = report([run], None)
    out = run / "report"
    expected = table1([(summarize(flights["twin"]), summarize(flights["rec"]))])
    got = json.loads((out / "table1.json").read_text())
    assert_close(expected, got)
    assert (out / "table1.md").read_text() == format_table1(expected)
    assert format_table1(expected) in text
    for name in (
        "summary.json",
        "fig1_relative_distance.png",
        "fig2_controls_wingman1.png",
        "fig3_controls_wingman2.png",
    ):
        assert (out / name).exists(), name
    assert_close(
        summarize(flights["rec"]),
        json.loads((out / "summary.json").read_text()),
        skip=("clock", "transport", "completed", "lost_vehicles", "rebuilt_from_log", "messages"),
    )


def test_report_checks_against_the_runs_own_files(flights: dict[str, Any], tmp_path: Path) -> None:
    from sitl_formation.analysis.experiment import write_run_folder

    run = make_run(flights, tmp_path)
    write_run_folder(run, flights["rec"], summarize(flights["rec"]), summarize(flights["twin"]))  # as a run would
    text = report([run], tmp_path / "elsewhere")
    assert "check: agrees with the run's summary.json" in text
    assert "check: Table I agrees with the run's table1.json" in text
    assert (tmp_path / "elsewhere" / "table1.md").exists()


def test_report_one_run_without_twin(flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path, twin=False)
    text = report([run], None)
    assert "no Table I" in text and "twin" in text
    assert not (run / "report" / "table1.md").exists() and not (run / "report" / "table1.json").exists()
    assert (run / "report" / "summary.json").exists()


def test_report_two_runs(flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path)
    text = report([run / "twin", run], None)
    out = run / "report-vs-twin"
    expected = table1([(summarize(flights["twin"]), summarize(flights["rec"]))])
    assert_close(expected, json.loads((out / "table1.json").read_text()))
    compare = (out / "compare.md").read_text()
    for figure in ("total cost", "formation error RMS, comm [m]", "solve time median [ms]", "iterations"):
        assert figure in compare
    for name in ("leader 1", "wingman 2", "wingman 3"):  # report.vehicle_name: named by sysid
        assert f"| {name} |" in compare
    assert compare.split("\n", 2)[2] in text  # the table printed is the one written
    assert "note:" not in text  # same scenario, seed and solver


def test_report_two_runs_notes_differences(flights: dict[str, Any], tmp_path: Path) -> None:
    run = make_run(flights, tmp_path)
    text = report([run, run / "twin"], tmp_path / "swapped")  # A had its links killed
    assert "A had links killed" in text


# --------------------------------------------------------------------------- the command


def test_cli_report(flights: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = make_run(flights, tmp_path)
    assert cli.main(["report", str(run), "--out", str(tmp_path / "r1")]) == 0
    assert "Table I" in capsys.readouterr().out
    assert cli.main(["report", str(run / "twin"), str(run)]) == 0
    assert "Table I" in capsys.readouterr().out
    assert (run / "report-vs-twin" / "compare.md").exists()


def _garble_truth_frame(run: Path) -> None:
    data = bytearray((run / TLOG).read_bytes())
    data[8 + 10 + 20] ^= 0xFF  # a payload byte of the first frame: its CRC fails
    (run / TLOG).write_bytes(bytes(data))


def _append(path: Path, text: str) -> None:
    with open(path, "a") as f:
        f.write(text)


BAD_RUNS = {
    "missing folder": (lambda run: None, "nope", "no such folder"),
    "a file": (lambda run: (run / "flight.tlog").rename(run.parent / "afile"), "afile", "not a folder"),
    "no tlog": (lambda run: (run / TLOG).unlink(), "run", "flight.tlog: missing"),
    "no events": (lambda run: (run / EVENTS).unlink(), "run", "events.jsonl: missing"),
    "tlog garbage": (lambda run: (run / TLOG).write_bytes(b"\x00" * 64), "run", "flight.tlog: corrupt"),
    "tlog bad crc": (_garble_truth_frame, "run", "flight.tlog: corrupt: 1 truth frame(s) do not decode"),
    "tlog empty": (lambda run: (run / TLOG).write_bytes(b""), "run", "flight.tlog: no truth frames"),
    "events garbage": (
        lambda run: (run / EVENTS).write_text('{"event": "start"}\nnot json\n{"event": "end"}\n'),
        "run",
        "events.jsonl: corrupt: line 2",
    ),
    "events no start": (
        lambda run: (run / EVENTS).write_text('{"event": "end", "ticks": 3}\n'),
        "run",
        "events.jsonl: corrupt: no start event",
    ),
    "events no scenario": (
        lambda run: (run / EVENTS).write_text('{"event": "start", "clock": "lockstep"}\n'),
        "run",
        "events.jsonl: the start event carries no scenario_toml",
    ),
    "events bad link": (
        lambda run: _append(run / EVENTS, '{"event": "link", "source": "runtime"}\n'),
        "run",
        "events.jsonl: corrupt: a link, order, vehicle_lost/back or end event",
    ),
    "events bad scenario": (
        lambda run: (run / EVENTS).write_text(
            json.dumps({"event": "start", "scenario_toml": "seed = -1\n", "scenario_source": "x.toml"}) + "\n"
        ),
        "run",
        "events.jsonl: the start event's scenario does not validate",
    ),
}


@pytest.mark.parametrize("case", list(BAD_RUNS))
def test_cli_bad_run_folder(
    case: str, flights: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    damage, name, message = BAD_RUNS[case]
    run = make_run(flights, tmp_path, twin=False)
    damage(run)
    assert cli.main(["report", str(tmp_path / name)]) == 2
    captured = capsys.readouterr()
    err = captured.err.strip()
    assert captured.out == ""
    assert "\n" not in err, err
    assert err.startswith(f"sitl-formation report: {tmp_path / name}"), err
    assert message in err, err
    with pytest.raises(LogError):
        report([tmp_path / name])


def test_cli_bad_second_run(flights: dict[str, Any], tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    run = make_run(flights, tmp_path)
    assert cli.main(["report", str(run), str(tmp_path / "missing")]) == 2
    assert "missing: no such folder" in capsys.readouterr().err


# --------------------------------------------------------------------------- a real run


@pytest.fixture(scope="module")
def real_run(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The run folder of a real lockstep ``sitl-formation run`` of short.toml over UDP."""
    out = tmp_path_factory.mktemp("real") / "run"
    f = Flight(out, [str(SHORT), "--transport", "udp"])
    try:
        rc, log = f.wait(TIMEOUT_S)
    finally:
        f.kill()  # every group it started, whatever happened
    assert rc == 0, log
    return out


def test_report_of_a_real_run_over_udp(real_run: Path) -> None:
    out = real_run
    own = json.loads((out / "summary.json").read_text())
    rebuilt = summarize(record_from_log(out))
    assert math.isclose(rebuilt["total_cost"], own["total_cost"], rel_tol=REL)
    by_sysid = {v["sysid"]: v for v in own["vehicles"]}
    for v in rebuilt["vehicles"]:
        o = by_sysid[v["sysid"]]
        assert math.isclose(v["total_cost"], o["total_cost"], rel_tol=REL)
        for key in ("formation_error_rms_m", "formation_error_max_m"):
            if v["role"] == "wingman":
                assert math.isclose(v[key], o[key], rel_tol=REL), key
        for key in ("formation_error_rms_by_mode_m", "formation_error_max_by_mode_m"):
            for mode, x in v.get(key, {}).items():
                assert (x is None and o[key][mode] is None) or math.isclose(x, o[key][mode], rel_tol=REL)
        assert v["iterations_total"] == o["iterations_total"] and v["mode_changes"] == o["mode_changes"]
        assert v["v2v_delivered"] == o["v2v_delivered"]
    full = summary_from_log(out)
    assert set(full) - set(own) == {"rebuilt_from_log"}
    assert_close({k: own[k] for k in full if k in own}, full, skip=("messages", "rebuilt_from_log", "wall_time_s"))
    assert json.loads(json.dumps(full["messages"]["tlm"])) == own["messages"]["tlm"]
    text = report([out])
    assert "check: agrees with the run's summary.json" in text
    if (out / "twin").exists():  # once the ground writes its twin's log, Table I is rebuilt and checked too
        assert "check: Table I agrees with the run's table1.json" in text
        assert (out / "report" / "table1.md").read_text() == (out / "table1.md").read_text()


def test_a_lockstep_runs_tlog_is_on_sim_time_with_every_vehicle_on_the_map(
    real_run: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    events = [json.loads(line) for line in (real_run / EVENTS).read_text().splitlines()]
    start, end = events[0], events[-1]
    assert start["event"] == "start" and start["clock"] == "lockstep" and start["tlog_stamps"] == "sim"
    epoch = start["tlog_epoch_us"]
    assert epoch % 1000 == 0 and abs(epoch / 1e6 - start["wall_time"]) < 1.0  # the flight's start, to the ms
    sc = load_scenario(SHORT)
    msgs = _read_mavutil(real_run / TLOG, monkeypatch)
    assert_positions_on_the_map(msgs, sc, epoch)
    assert_one_log_per_vehicle(real_run, sc, monkeypatch)
    # every record is on the tick grid of sim time from the epoch: the time axis is the flight's, not the wall's
    stamps = [us for us, _ in read_tlog(real_run / TLOG)]
    assert all((us - epoch) % 100_000 == 0 and 0 <= us - epoch < sc.n_steps * 100_000 for us in stamps)
    span = msgs[-1]._timestamp - msgs[0]._timestamp
    assert abs(span - sc.duration_s) <= sc.ts_s + 1e-6, span
    assert max(m._timestamp for m in msgs) - min(m._timestamp for m in msgs) == pytest.approx(span, abs=1e-6)
    print(
        f"\nlockstep run: tlog spans {span:.1f} s of sim time; the flight took "
        f"{end['wall_time'] - start['wall_time']:.1f} s of wall time"
    )
    # the twin's log shares the flight's time axis
    twin_start = json.loads((real_run / "twin" / EVENTS).read_text().splitlines()[0])
    assert twin_start["tlog_epoch_us"] == epoch
    assert next(read_tlog(real_run / "twin" / TLOG))[0] == epoch


def test_report_reads_a_simulate_folder_and_agrees_with_its_summary(
    flights: dict[str, Any], tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sim"
    assert (
        cli.main(["simulate", str(SHORT), "--duration", "12", "--no-progress", "--no-figures", "--out", str(out)]) == 0
    )
    capsys.readouterr()
    for name in (TLOG, EVENTS, f"twin/{TLOG}", f"twin/{EVENTS}", "summary.json", "table1.json"):
        assert (out / name).is_file(), name
    text = report([out])
    assert "check: agrees with the run's summary.json" in text, text
    assert "check: Table I agrees with the run's table1.json" in text, text
    own = json.loads((out / "summary.json").read_text())
    rebuilt = summary_from_log(out)
    assert rebuilt["clock"] == "simulate" and rebuilt["completed"] is True
    assert set(own) - set(rebuilt) == set()  # the log gives back every figure simulate's summary has
    assert_close(own, {k: rebuilt[k] for k in own}, skip=("messages",))
    assert rebuilt["messages"]["v2v"] == own["messages"]["v2v"]
    sc = load_scenario(SHORT, overrides={"duration_s": 12.0})
    start = json.loads((out / EVENTS).read_text().splitlines()[0])
    assert start["overrides"] == {"duration_s": 12.0}
    assert_positions_on_the_map(_read_mavutil(out / TLOG, monkeypatch), sc, start["tlog_epoch_us"])
    assert_one_log_per_vehicle(out, sc, monkeypatch)
    # flown again into the same folder without its twin: the earlier twin's log is not taken for this one's
    assert (
        cli.main(
            [
                "simulate",
                str(SHORT),
                *("--duration", "12", "--no-progress", "--no-twin", "--no-figures", "--seed", "4", "--out", str(out)),
            ]
        )
        == 0
    )
    capsys.readouterr()
    assert not (out / "twin").exists()
    text = report([out])
    assert "no Table I" in text and "seed 4" in text


def test_simulate_into_a_file_is_refused_before_flying(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch
) -> None:
    from sitl_formation.analysis import experiment

    def no_flight(*args: Any, **kwargs: Any) -> Any:
        raise AssertionError("flown")

    monkeypatch.setattr(experiment, "fly", no_flight)
    (tmp_path / "afile").write_text("mine")
    assert cli.main(["simulate", str(SHORT), "--no-progress", "--out", str(tmp_path / "afile")]) == 2
    captured = capsys.readouterr()
    assert captured.err == f"sitl-formation simulate: --out {tmp_path / 'afile'}: not a folder\n"
    assert (tmp_path / "afile").read_text() == "mine"
