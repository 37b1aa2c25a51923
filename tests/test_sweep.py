"""``sitl-formation sweep``: Table I and the formation errors over the values of one scenario field.

Two small sweeps of the paper's flight cut to 34 s (its kill at 30 s, two seeds): the radar noise through the command
(its Markdown, JSON and figure, each row as ``compare`` would give it for that value), and every wingman's start
radius through a ``[*]`` field (the join-up grows with it). Bad fields and values are refused before anything
flies: one line naming them, exit 2.
"""

from __future__ import annotations

import json
from pathlib import Path

import pytest
from PIL import Image

from sitl_formation.analysis.experiment import fly_pair
from sitl_formation.analysis.report import table1
from sitl_formation.analysis.sweep import SWEEP_FIG, SWEEP_JSON, SWEEP_MD, format_sweep, plan_sweep, run_sweep
from sitl_formation.config.load import load_scenario
from sitl_formation.errors import ScenarioError
from sitl_formation.launch.cli import main

FLIGHT = ["--duration", "34", "--seeds", "2", "--no-progress"]


def test_a_sweep_of_the_radar_noise_writes_its_table_and_figure(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "sweep"
    code = main(["sweep", "paper", "noise.radar_std_m", "5", "20", *FLIGHT, "--repeats", "1", "--out", str(out)])
    assert code == 0
    printed = capsys.readouterr().out
    t = json.loads((out / SWEEP_JSON).read_text())
    assert (t["field"], t["keys"], t["values"], t["seeds"], t["solver"]) == (
        "noise.radar_std_m",
        ["noise.radar_std_m"],
        [5, 20],
        [1, 2],
        "newton",
    )
    md = (out / SWEEP_MD).read_text()
    assert md == format_sweep(t) and md in printed
    assert "| noise.radar_std_m | cost ratio | from the failure on |" in md
    with Image.open(out / SWEEP_FIG) as im:
        assert im.format == "PNG" and im.size[0] > 400
    # each row is what the pairs of that value give: seed 2 of the noisier value flown again on its own
    row = t["rows"][1]
    pair = fly_pair(load_scenario("paper", overrides={"noise.radar_std_m": 20, "duration_s": 34.0, "seed": 2}))
    again = table1([(pair.comm, pair.sensor)])
    for key in ("cost_ratio", "cost_ratio_from_failure", "iterations_ratio"):
        assert row["table1"][key]["per_seed"][1] == pytest.approx(again[key]["mean"], rel=1e-12), key
    wingmen = [v for v in pair.sensor["vehicles"] if v["role"] == "wingman"]
    worst = max(v["formation_error_rms_m"] for v in wingmen)
    assert row["formation_error_rms_m"]["sensor"]["per_seed"][1] == pytest.approx(worst, rel=1e-12)
    rep = row["table1"]["time_ratio_replay"]["solvers"]["newton"]
    assert rep["iterations_ratio"]["per_seed"][1] == pytest.approx(again["iterations_ratio"]["mean"], rel=1e-12)
    assert all(r > 0.0 for r in rep["time_ratio"]["per_seed"])
    # a noisier radar makes the radar-mode flight worse, on every seed
    fe = [r["formation_error_rms_m"]["sensor_radar"]["per_seed"] for r in t["rows"]]
    assert all(hi > lo for lo, hi in zip(fe[0], fe[1], strict=True)), fe


def test_a_sweep_of_every_wingmans_start_radius(tmp_path: Path) -> None:
    plan = plan_sweep("paper", "vehicles[*].start.radius_m", ["5", "60"], {"duration_s": 34.0})
    assert plan.keys == ("vehicles[1].start.radius_m", "vehicles[2].start.radius_m")  # the wingmen, not the leader
    assert [v.start.radius_m for v in plan.scenarios[1].wingmen] == [60.0, 60.0]  # type: ignore[union-attr]
    t = run_sweep(plan, [1, 2], repeats=0)
    assert all(r["table1"]["time_ratio_replay"] is None for r in t["rows"])
    assert "No replayed timing" in format_sweep(t)
    near, far = (r["table1"]["join_up"] for r in t["rows"])
    # a farther start: a longer join-up that takes more of the cost, and pulls the whole-flight ratio toward 1
    assert all(b > a for a, b in zip(near["share_comm"]["per_seed"], far["share_comm"]["per_seed"], strict=True))
    whole = [r["table1"]["cost_ratio"]["mean"] for r in t["rows"]]
    assert abs(whole[1] - 1.0) < abs(whole[0] - 1.0), whole


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["noise.radar_sd_m", "5"], "noise.radar_sd_m: unknown key 'radar_sd_m' (did you mean 'radar_std_m'?)"),
        (["noise.radar_std_m", "5", "-3"], "noise.radar_std_m: must be > 0, got -3"),
        (["noise.radar_std_m", "5", "5"], "noise.radar_std_m: the value 5 is given twice"),
        (["vehicles[*].start.radiu", "5"], "vehicles[*].start.radiu: no element of vehicles has start.radiu"),
        (["formation[*].wingmen", "5"], "formation is not an array of the scenario"),
        (["seed", "1", "2"], "seed: not a field to sweep"),
        (["faults[0].at_s", "20", "40"], "faults[0].at_s: with 40: no Table I: the flight ends at 34.0 s"),
    ],
)
def test_a_bad_field_or_value_is_one_line_and_exit_2(
    argv: list[str], message: str, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(["sweep", "paper", *argv, *FLIGHT, "--out", str(tmp_path / "s")])
    err = capsys.readouterr().err
    assert code == 2
    assert message in err and err.count("\n") == 1 and "Traceback" not in err, err
    assert not (tmp_path / "s").exists()  # refused before anything flew or was written


def test_bad_counts_are_refused(capsys: pytest.CaptureFixture[str]) -> None:
    for extra, message in (
        (["--seeds", "0"], "--seeds: must be at least 1"),
        (["--repeats", "-1", "--seeds", "1"], "--repeats: must be at least 0"),
    ):
        assert main(["sweep", "paper", "noise.radar_std_m", "5", *extra]) == 2
        err = capsys.readouterr().err
        assert message in err and err.count("\n") == 1


def test_plan_refuses_an_empty_list_of_values() -> None:
    with pytest.raises(ScenarioError, match="give at least one value"):
        plan_sweep("paper", "noise.radar_std_m", [])
