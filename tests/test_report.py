"""Table I and the figures (sitl_formation.analysis.report, sitl_formation.analysis.figures).

The ratio statistics against values worked out by hand; the rule that a flight
without a link failure before its end gets no Table I, in the pure function and
through ``sitl-formation simulate`` / ``compare``; the figures of short seeded
in-process flights: every file (one control history per wingman, the plan view),
the event labels, and the one naming of vehicles.
"""

from __future__ import annotations

import dataclasses
import json
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest
from PIL import Image

from sitl_formation.analysis.experiment import comm_twin, table1_reason, write_run_folder
from sitl_formation.analysis.figures import (
    CONTROLS_DIR,
    FIG4,
    FIG5,
    control_figure_name,
    event_marks,
    mode_runs,
    moving_mean,
    snapshot_times,
    write_all,
)
from sitl_formation.analysis.logreport import format_side_by_side, format_vehicles
from sitl_formation.analysis.metrics import summarize
from sitl_formation.analysis.report import (
    FIG1,
    FIG2,
    FIG3,
    RATIO_METHOD,
    format_table1,
    ratio_stats,
    table1,
    table1_unavailable,
    vehicle_name,
)
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import LinkFault
from sitl_formation.launch import cli
from sitl_formation.sim.record import LinkEvent
from sitl_formation.sim.simulate import FlightRecord, simulate

SHORT = Path(__file__).parent / "scenarios" / "short.toml"  # kill at 10 s, restore at 16 s, 24 s
T975_DF2 = 0.95 * math.sqrt(2.0 / (1.0 - 0.95**2))  # Student-t 0.975 quantile, 2 degrees of freedom, in closed form


# --------------------------------------------------------------------------- ratio statistics


def test_log_t_interval_on_a_known_sample() -> None:
    r = ratio_stats([1.0, math.e, math.e**2])  # logs 0, 1, 2: mean 1, sample sd 1, n 3
    half = T975_DF2 * 1.0 / math.sqrt(3)
    assert r["mean"] == pytest.approx(math.e, rel=1e-12)
    assert r["ci95_low"] == pytest.approx(math.exp(1 - half), rel=1e-12)  # 0.2267
    assert r["ci95_high"] == pytest.approx(math.exp(1 + half), rel=1e-12)  # 32.59
    assert r["per_seed"] == [1.0, math.e, math.e**2]
    assert r["method"] == RATIO_METHOD
    assert r["arithmetic_mean"] == pytest.approx((1 + math.e + math.e**2) / 3, rel=1e-12)


def test_log_t_interval_of_equal_ratios_is_a_point() -> None:
    r = ratio_stats([1.03, 1.03, 1.03, 1.03, 1.03])
    assert r["mean"] == pytest.approx(1.03, rel=1e-12)
    assert r["ci95_low"] == pytest.approx(1.03, rel=1e-12) and r["ci95_high"] == pytest.approx(1.03, rel=1e-12)


def test_one_seed_has_no_interval() -> None:
    r = ratio_stats([1.25])
    assert (r["mean"], r["ci95_low"], r["ci95_high"], r["method"]) == (1.25, None, None, "one seed")


@pytest.mark.parametrize("seed", range(5))
def test_ratio_intervals_stay_positive_with_wild_spread(seed: int) -> None:
    rng = np.random.default_rng(seed)
    values = np.exp(rng.normal(0.0, 3.0, size=3))  # ratios from 1/1000 to 1000
    values[0] = 40.0  # one wild seed
    r = ratio_stats(list(values))
    a = np.asarray(values)
    naive_low = np.mean(a) - T975_DF2 * np.std(a, ddof=1) / math.sqrt(a.size)
    assert naive_low < 0.0  # the raw-ratio t-interval would cross zero here
    assert 0.0 < r["ci95_low"] <= r["mean"] <= r["ci95_high"]
    assert math.isfinite(r["ci95_high"])


@pytest.mark.parametrize("bad", [[], [1.0, 0.0], [1.0, -2.0], [1.0, math.nan], [math.inf]])
def test_ratio_stats_refuses_what_is_not_a_positive_ratio(bad: list[float]) -> None:
    with pytest.raises(ValueError, match="ratio"):
        ratio_stats(bad)


def _summary(seed: int, cost: float, time_s: float) -> dict[str, Any]:
    return {
        "scenario": "s",
        "solver": "newton",
        "seed": seed,
        "total_cost": cost,
        "total_solve_time_s": time_s,
        "total_iterations": 100,
        "vehicles": [{"role": "leader", "total_cost": 1.0}, {"role": "wingman", "total_cost": cost - 1.0}],
    }


def test_table1_over_seeds_keeps_its_keys_and_says_its_method() -> None:
    pairs = [(_summary(s, 10.0, 1.0), _summary(s, c, 1.0)) for s, c in ((1, 9.0), (2, 40.0), (3, 11.0))]
    t = table1(pairs)
    for key in ("cost_ratio", "time_ratio", "wingmen_cost_ratio", "iterations_ratio"):
        assert {"mean", "ci95_low", "ci95_high", "per_seed", "method"} <= set(t[key])
    assert t["cost_ratio"]["per_seed"] == [0.9, 4.0, 1.1]
    assert t["cost_ratio"]["ci95_low"] > 0.0
    assert t["cost_ratio"]["mean"] == pytest.approx((0.9 * 4.0 * 1.1) ** (1 / 3), rel=1e-12)
    text = format_table1(t)
    assert "geometric mean" in text and "log of the per-seed ratios" in text
    assert f"{t['cost_ratio']['mean']:.4f} [{t['cost_ratio']['ci95_low']:.4f}, " in text


# --------------------------------------------------------------------------- what the ratios are made of


@pytest.fixture(scope="module")
def short_pair() -> Any:
    """The short scenario (kill at 10 s) flown as a pair, every solver call replayed once."""
    from sitl_formation.analysis.experiment import fly_pair

    return fly_pair(load_scenario(SHORT), repeats=1)


def test_cost_phases_split_the_total_at_the_join_up_and_at_the_failure(short_pair: Any) -> None:
    from sitl_formation.analysis.metrics import JOIN_UP_TOL_M, fleet_stage_costs, formation_errors

    for summary, rec in ((short_pair.sensor, short_pair.sensor_record), (short_pair.comm, short_pair.comm_record)):
        ph = summary["cost_phases"]
        assert ph["failure_s"] == 10.0  # the twin is split at its flight's kill, which it does not have itself
        assert ph["cost_before_failure"] + ph["cost_from_failure"] == pytest.approx(summary["total_cost"], rel=1e-12)
        assert ph["total_cost"] == pytest.approx(summary["total_cost"], rel=1e-12)
        end = ph["join_up_end_s"]
        assert end is not None and 0.0 < end < 10.0
        k = int(round(end / rec.scenario.ts_s))
        worst = np.max([formation_errors(rec, s) for s in (2, 3)], axis=0)
        assert worst[k] < JOIN_UP_TOL_M and np.all(worst[:k] >= JOIN_UP_TOL_M)  # the first tick all are in
        assert ph["join_up_cost"] == pytest.approx(float(np.sum(fleet_stage_costs(rec)[:k])), rel=1e-12)
    # the two flights are the same until the failure: the same join-up, at the same cost
    c, s = short_pair.comm["cost_phases"], short_pair.sensor["cost_phases"]
    assert (c["join_up_end_s"], c["join_up_cost"], c["cost_before_failure"]) == (
        s["join_up_end_s"],
        s["join_up_cost"],
        s["cost_before_failure"],
    )


def test_table1_gives_the_ratio_from_the_failure_on_and_the_join_up_share(short_pair: Any) -> None:
    t = table1([(short_pair.comm, short_pair.sensor)])
    c, s = short_pair.comm["cost_phases"], short_pair.sensor["cost_phases"]
    assert t["cost_ratio_from_failure"]["mean"] == pytest.approx(s["cost_from_failure"] / c["cost_from_failure"])
    assert t["join_up"]["share_comm"]["mean"] == pytest.approx(c["join_up_cost"] / c["total_cost"])
    assert t["join_up"]["share_sensor"]["mean"] == pytest.approx(s["join_up_cost"] / s["total_cost"])
    text = format_table1(t)
    assert f"| Total cost from the failure on (t >= 10.0 s) | 1 | {t['cost_ratio_from_failure']['mean']:.4f} |" in text
    assert f"| Join-up's share of the total cost (t < {c['join_up_end_s']:.1f} s at the latest) |" in text
    assert "within 5 m of its slot" in text
    # a twin summarized on its own (no failure to split at) gives no ratio from the failure on, and says so
    alone = summarize(short_pair.comm_record)
    assert alone["cost_phases"]["failure_s"] is None
    t2 = table1([(alone, short_pair.sensor)])
    assert t2["cost_ratio_from_failure"] is None and "`sitl-formation compare` gives it" in format_table1(t2)


def test_replay_repeats_every_call_of_both_flights(short_pair: Any) -> None:
    r = short_pair.replay
    n = short_pair.sensor_record.t_s.size * 3
    assert r.calls == (n, n) and r.repeats == 1
    # the replayed calls are the flights' calls: the same iterations, call by call and in total
    assert (r.comm_iterations, r.sensor_iterations) == (
        short_pair.comm["total_iterations"],
        short_pair.sensor["total_iterations"],
    )
    assert r.comm_time_s > 0.0 and r.sensor_time_s > 0.0
    assert r.iterations_ratio == pytest.approx(
        short_pair.sensor["total_iterations"] / short_pair.comm["total_iterations"]
    )


def test_replay_takes_the_best_time_and_alternates_the_flights() -> None:
    from sitl_formation.analysis.replay import replay_pair, replay_table
    from sitl_formation.sim.simulate import SolveCall

    calls: dict[str, list[SolveCall]] = {"comm": [], "sensor": []}
    sc = load_scenario(SHORT, overrides={"duration_s": 1.0})
    for name, variant in (("comm", comm_twin(sc)), ("sensor", sc)):
        simulate(variant, solve_calls=calls[name])
    order: list[int] = []
    ticks = iter(range(10**6))

    def timer() -> float:  # a fake clock: each solve takes 1 s more than the one before, so the best is the first
        k = next(ticks)
        order.append(k)
        return float(k * k)

    r = replay_pair(calls["comm"], calls["sensor"], repeats=2, timer=timer)
    assert r.calls == (30, 30)
    # solve j (j = 0, 1, ...) is timed by readings 2j, 2j+1: (2j+1)^2 - (2j)^2 = 4j + 1; the calls alternate comm
    # (two repeats), sensor (two repeats), ...; the best of a call's two repeats is its first
    comm_js = [4 * i for i in range(30)]
    sensor_js = [4 * i + 2 for i in range(30)]
    assert r.comm_time_s == sum(4 * j + 1 for j in comm_js)
    assert r.sensor_time_s == sum(4 * j + 1 for j in sensor_js)
    t = replay_table({"newton": [r]})
    assert t["solvers"]["newton"]["time_ratio"]["mean"] == pytest.approx(r.sensor_time_s / r.comm_time_s)
    assert "alternately" in t["method"] and "each 2 times" in t["method"]
    # a call that does not replay as it was flown is refused
    bad = [dataclasses.replace(calls["comm"][0], iterations=calls["comm"][0].iterations + 1)]
    with pytest.raises(ValueError, match="not the same call"):
        replay_pair(bad, calls["sensor"][:1], repeats=1)
    with pytest.raises(ValueError, match="repeats must be at least 1"):
        replay_pair(calls["comm"], calls["sensor"], repeats=0)


# --------------------------------------------------------------------------- no Table I without a failure


def test_table1_unavailable_rule() -> None:
    sc = load_scenario(SHORT)  # kill at 10 s
    assert table1_unavailable(sc, 24.0) is None
    assert table1_unavailable(sc, 10.05) is None
    why = table1_unavailable(sc, 10.0)
    assert why is not None and why.startswith(
        "no Table I: the flight ends at 10.0 s, before its first link failure (kill at 10.0 s)"
    )
    none = sc.with_faults(())
    assert "no link failure" in str(table1_unavailable(none, 24.0))
    assert table1_unavailable(none, 24.0, [(5.0, "kill-hard")]) is None  # a hard kill given at run time
    assert table1_unavailable(none, 24.0, [(5.0, "kill")]) is None
    degraded = sc.with_faults([LinkFault(5.0, "degrade", loss=0.5)])
    assert "only degraded" in str(table1_unavailable(degraded, 24.0))
    cut = load_scenario(SHORT, overrides={"duration_s": 8.0})  # the loader drops the faults after the end
    assert "kill at 10.0 s" in str(table1_unavailable(cut, 8.0, [(10.0, "kill"), (16.0, "restore")]))


def test_simulate_before_the_kill_writes_no_table1(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "run"
    out.mkdir()
    for name in ("table1.md", "table1.json"):  # an earlier flight's, in the same folder
        (out / name).write_text("stale")
    rc = cli.main(["simulate", str(SHORT), "--duration", "8", "--out", str(out), "--no-progress"])
    printed = capsys.readouterr().out
    assert rc == 0
    assert ("no Table I: the flight ends at 8.0 s, before its first link failure (kill at 10.0 s)") in printed
    assert "Total cost" not in printed
    assert not (out / "table1.md").exists() and not (out / "table1.json").exists()
    assert json.loads((out / "summary.json").read_text())["duration_s"] == pytest.approx(8.0)


def test_compare_before_the_kill_is_refused(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    rc = cli.main(
        ["compare", str(SHORT), "--duration", "8", "--seeds", "2", "--out", str(tmp_path / "c"), "--no-progress"]
    )
    err = capsys.readouterr().err.strip().splitlines()
    assert rc == 2
    assert len(err) == 1 and "no Table I: the flight ends at 8.0 s" in err[0] and "Traceback" not in err[0]
    assert not (tmp_path / "c").exists()


# --------------------------------------------------------------------------- the figures


@pytest.fixture(scope="module")
def short_flight() -> FlightRecord:
    return simulate(load_scenario(SHORT))


@pytest.fixture(scope="module")
def vee_flight() -> FlightRecord:
    """vee-10 for 12 s (9 wingmen: more than get a colour each), killed at 6 s, plus run-time commands."""
    sc = load_scenario("vee-10", overrides={"duration_s": 12.0})
    rec = simulate(sc.with_faults([LinkFault(6.0, "kill")]))
    rec.link_events += [
        LinkEvent(8000, "degrade", 2, None, 0.3, 0.2),
        LinkEvent(9000, "kill-hard", 3, None, 0.0, 0.0),
        LinkEvent(10000, "restore-hard", 3, None, 0.0, 0.0),
    ]
    return rec


def _png_size(path: Path) -> tuple[int, int]:
    with Image.open(path) as im:
        im.verify()
    with Image.open(path) as im:
        assert im.format == "PNG"
        return im.size


@pytest.mark.parametrize("which", ["short_flight", "vee_flight"])
def test_figures_for_every_wingman_and_a_plan_view(which: str, request: pytest.FixtureRequest, tmp_path: Path) -> None:
    rec: FlightRecord = request.getfixturevalue(which)
    wingmen = [s for s, tr in sorted(rec.vehicles.items()) if tr.role == "wingman"]
    (tmp_path / CONTROLS_DIR).mkdir()
    (tmp_path / CONTROLS_DIR / "wingman99.png").write_bytes(b"an earlier flight's")
    (tmp_path / CONTROLS_DIR / "notes.txt").write_text("the user's")
    files = write_all(rec, tmp_path)
    assert (tmp_path / CONTROLS_DIR / "notes.txt").exists()
    (tmp_path / CONTROLS_DIR / "notes.txt").unlink()
    expected = [FIG1, FIG2, FIG3, FIG4, FIG5] + [control_figure_name(s) for s in wingmen]
    assert [str(p.relative_to(tmp_path)) for p in files] == expected
    assert sorted(p.name for p in (tmp_path / CONTROLS_DIR).iterdir()) == sorted(f"wingman{s}.png" for s in wingmen)
    for p in files:
        w, h = _png_size(p)
        assert w >= 900 and h >= 500, p
    # Fig. 2 is the first wingman's control history: its own file's plots (the title above them differs)
    fig2, fig3, own2, own3 = (
        _plots(tmp_path / name)
        for name in (FIG2, FIG3, control_figure_name(wingmen[0]), control_figure_name(wingmen[1]))
    )
    np.testing.assert_array_equal(fig2, own2)
    np.testing.assert_array_equal(fig3, own3)
    assert not np.array_equal(fig2, fig3)


def _plots(path: Path) -> np.ndarray:
    """A control figure's pixels below its title."""
    with Image.open(path) as im:
        a = np.asarray(im.convert("RGB"))
    return a[a.shape[0] // 8 :]


def test_every_event_is_labelled(vee_flight: FlightRecord) -> None:
    marks = event_marks(vee_flight)
    assert [(m.t_s, m.label, m.hard, m.command) for m in marks] == [
        (6.0, "kill all", False, False),
        (8.0, "degrade 2\u2192all 30%, 200 ms (cmd)", False, True),
        (9.0, "hard kill 3 (cmd)", True, True),
        (10.0, "hard restore 3 (cmd)", True, True),
    ]
    assert marks[0].colour != [m for m in marks if "restore" in m.label][0].colour


def test_snapshots_after_the_join_up_after_each_event_and_at_the_end(
    short_flight: FlightRecord, vee_flight: FlightRecord
) -> None:
    end = float(short_flight.t_s[-1])  # 23.9 s; kill at 10 s, restore at 16 s
    snaps = snapshot_times(short_flight, event_marks(short_flight))
    np.testing.assert_allclose(snaps, [end / 3, 15.0, 21.0, end])
    # four events in the last half of a 12 s flight: one snapshot after the join-up, none crowding the end
    snaps = snapshot_times(vee_flight, event_marks(vee_flight))
    np.testing.assert_allclose(snaps, [float(vee_flight.t_s[-1]) / 3, float(vee_flight.t_s[-1])])


def test_moving_mean_reads_through_chatter() -> None:
    chatter = np.where(np.arange(200) % 2 == 0, 5.0, -5.0) + 1.0  # bang-bang about 1.0
    mean = moving_mean(chatter, 10)
    assert mean.shape == chatter.shape
    np.testing.assert_allclose(mean[10:-10], 1.0, atol=1e-12)
    np.testing.assert_allclose(moving_mean(np.arange(5.0), 3), [0.5, 1.0, 2.0, 3.0, 3.5])
    np.testing.assert_allclose(moving_mean(np.array([1.0, 3.0, 2.0]), 10), [2.0, 2.0, 2.5])  # shorter than 1 s
    assert moving_mean(np.empty(0), 10).shape == (0,)


def test_mode_runs() -> None:
    t = np.arange(6) * 0.1
    runs = mode_runs([None, "comm", "comm", "radar", "radar", "comm"], t, 0.1)
    assert [(round(a, 9), round(b, 9), m) for a, b, m in runs] == [
        (0.0, 0.1, None),
        (0.1, 0.3, "comm"),
        (0.3, 0.5, "radar"),
        (0.5, 0.6, "comm"),
    ]


# --------------------------------------------------------------------------- one naming of vehicles


def test_vehicle_name_is_role_and_sysid() -> None:
    assert vehicle_name(2, "wingman") == "wingman 2"
    assert vehicle_name(1, "leader") == "leader 1"


def test_tables_and_text_name_vehicles_by_sysid(short_flight: FlightRecord) -> None:
    s = summarize(short_flight)
    rows = format_vehicles(s).splitlines()
    assert (
        rows[2].startswith("| leader 1 |")
        and rows[3].startswith("| wingman 2 |")
        and rows[4].startswith("| wingman 3 |")
    )
    side = format_side_by_side(s, s, "a", "b")
    assert "| wingman 3 | total cost |" in side
    flight = cli.format_flight(s).splitlines()
    assert flight[1].strip().startswith("leader 1:") and flight[3].strip().startswith("wingman 3:")


def test_run_folder_of_a_flight_with_its_twin(short_flight: FlightRecord, tmp_path: Path) -> None:
    twin = simulate(comm_twin(short_flight.scenario))
    assert table1_reason(short_flight) is None
    t1 = write_run_folder(tmp_path, short_flight, summarize(short_flight), summarize(twin))
    assert t1 is not None and t1["cost_ratio"]["method"] == "one seed"
    assert json.loads((tmp_path / "table1.json").read_text())["cost_ratio"]["mean"] == t1["cost_ratio"]["mean"]
    # the same flight cut before its kill: no Table I even with a twin at hand, and no stale files
    cut = dataclasses.replace(short_flight, t_s=short_flight.t_s[:80], link_events=[])
    assert table1_reason(cut) is not None
    assert write_run_folder(tmp_path, short_flight, summarize(short_flight), None) is None
    assert not (tmp_path / "table1.md").exists()


def test_report_of_a_flight_cut_before_its_kill_says_why(tmp_path: Path) -> None:
    from sitl_formation.analysis.logreport import report
    from sitl_formation.analysis.logwrite import write_flight_log
    from sitl_formation.config.load import scenario_text

    toml, _ = scenario_text(SHORT)
    sc = load_scenario(SHORT, overrides={"duration_s": 8.0})  # the loader drops the kill at 10 s
    rec, twin = simulate(sc), simulate(comm_twin(sc))
    run = tmp_path / "run"
    write_flight_log(rec, run, toml, {"duration_s": 8.0}, rec.solver)
    write_flight_log(twin, run / "twin", toml, {"duration_s": 8.0}, twin.solver)
    text = report([run])
    assert "no Table I: the flight ends at 8.0 s, before its first link failure (kill at 10.0 s)" in text
    assert not (run / "report" / "table1.md").exists() and (run / "report" / FIG4).exists()
    pair = report([run / "twin", run])
    assert "no Table I: the flight ends at 8.0 s" in pair
    assert not (run / "report-vs-twin" / "table1.json").exists()
    assert json.loads((run / "report-vs-twin" / "compare.json").read_text())["table1"] is None


def test_a_flight_that_lost_every_vehicle_still_writes_its_summary(tmp_path: Path) -> None:
    # a real-time fleet far over its machine's capacity can lose every vehicle: the run folder says so
    from sitl_formation.analysis.experiment import write_run_folder
    from sitl_formation.analysis.flightlog import assemble_record
    from sitl_formation.analysis.metrics import summarize

    sc = load_scenario("paper", overrides={"duration_s": 5.0})
    record = assemble_record(sc, "newton", {}, {1, 2, 3}, [], {"sent": 0, "delivered": 0, "dropped": 0}, 0.0)
    summary = summarize(record)
    assert summary["vehicles"] == [] and summary["total_cost"] == 0.0
    write_run_folder(tmp_path, record, summary, None, figures=False)
    assert json.loads((tmp_path / "summary.json").read_text())["vehicles"] == []
