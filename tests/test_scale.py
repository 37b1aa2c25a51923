"""Formations of any size: [formation] tables, the vee-10 / vee-50 scenarios, a closed-loop vee-10 flight."""

from __future__ import annotations

import dataclasses
import itertools
import math
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from sitl_formation.analysis.metrics import summarize
from sitl_formation.config.load import load_scenario, packaged_scenarios, scenario_from_dict
from sitl_formation.config.scenario import FormationConfig, Scenario, StartSpec, formation_slots, initial_state
from sitl_formation.errors import ScenarioError
from sitl_formation.plant.model import IX, IY
from sitl_formation.sim.simulate import FlightRecord, VehicleTrace, simulate

MIN_SEPARATION_M = 15.0

BASE = """\
name = "f"
seed = 1
duration_s = 100.0
ts_s = 0.1

[leader_path]
speed_mps = 25.0
[[leader_path.segments]]
duration_s = 40.0

[formation]
pattern = "vee"
wingmen = 4
spacing_m = 50.0
start = { kind = "random", radius_m = 40.0 }

[[faults]]
at_s = 30.0
action = "kill"
"""

LEADER = """
[[vehicles]]
sysid = 1
role = "leader"
start = { kind = "fixed", x_m = 0.0, y_m = 0.0, speed_mps = 25.0, heading_deg = 0.0 }
"""

WINGMAN = """
[[vehicles]]
sysid = 2
role = "wingman"
slot_m = [-50.0, -50.0]
start = { kind = "random", radius_m = 60.0 }
"""


def write(tmp_path: Path, text: str, name: str = "f.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def edit(old: str, new: str, base: str = BASE) -> str:
    assert base.count(old) == 1, old
    return base.replace(old, new)


# --------------------------------------------------------------------------- slot geometry, by hand


def test_vee_slots() -> None:
    # wingman i at (-s ceil(i/2), +-s ceil(i/2)), odd i on the right
    assert formation_slots("vee", 5, 10.0) == (
        (-10.0, 10.0),
        (-10.0, -10.0),
        (-20.0, 20.0),
        (-20.0, -20.0),
        (-30.0, 30.0),
    )


def test_echelon_slots() -> None:
    assert formation_slots("echelon", 3, 20.0) == ((-20.0, 20.0), (-40.0, 40.0), (-60.0, 60.0))
    assert formation_slots("echelon", 3, 20.0, side="left") == ((-20.0, -20.0), (-40.0, -40.0), (-60.0, -60.0))


def test_line_abreast_slots() -> None:
    assert formation_slots("line", 4, 30.0) == ((0.0, 30.0), (0.0, -30.0), (0.0, 60.0), (0.0, -60.0))


def test_grid_slots() -> None:
    # rows of 3 behind the leader, centred on its track; the last, partial row centred on its own
    assert formation_slots("grid", 7, 10.0, columns=3) == (
        (-10.0, -10.0), (-10.0, 0.0), (-10.0, 10.0),
        (-20.0, -10.0), (-20.0, 0.0), (-20.0, 10.0),
        (-30.0, 0.0),
    )  # fmt: skip
    assert formation_slots("grid", 3, 10.0, columns=2) == ((-10.0, -5.0), (-10.0, 5.0), (-20.0, 0.0))
    assert formation_slots("grid", 2, 10.0, columns=1) == ((-10.0, 0.0), (-20.0, 0.0))


def test_slot_function_rejects_nonsense() -> None:
    with pytest.raises(ValueError):
        formation_slots("vee", 0, 10.0)
    with pytest.raises(ValueError):
        formation_slots("grid", 3, 10.0)
    with pytest.raises(ValueError):
        formation_slots("vee", 3, 0.0)


def test_paper_slots_are_a_vee_of_two_at_50_m() -> None:
    paper = load_scenario("paper")
    assert paper.formation is None  # the paper lists its wingmen
    vee = formation_slots("vee", 2, 50.0)
    assert sorted(vee) == sorted(w.slot_m for w in paper.wingmen if w.slot_m is not None)
    # the same slots, mirrored in sysid order: the paper lists sysid 2 on the left, the vee puts wingman 1 right
    assert [w.slot_m for w in paper.wingmen] == list(reversed(vee))


@pytest.mark.parametrize(
    ("table", "pattern", "slots"),
    [
        ('pattern = "vee"\nwingmen = 2\nspacing_m = 50.0', "vee", ((-50.0, 50.0), (-50.0, -50.0))),
        ('pattern = "echelon"\nwingmen = 2\nspacing_m = 40.0\nside = "left"', "echelon", ((-40.0, -40.0), (-80.0, -80.0))),
        ('pattern = "line"\nwingmen = 3\nspacing_m = 60', "line", ((0.0, 60.0), (0.0, -60.0), (0.0, 120.0))),
        ('pattern = "grid"\nwingmen = 5\nspacing_m = 30.0\ncolumns = 2', "grid",
         ((-30.0, -15.0), (-30.0, 15.0), (-60.0, -15.0), (-60.0, 15.0), (-90.0, 0.0))),
    ],
    ids=["vee", "echelon-left", "line", "grid"],
)  # fmt: skip
def test_formation_table_generates_the_wingmen(
    tmp_path: Path, table: str, pattern: str, slots: tuple[tuple[float, float], ...]
) -> None:
    text = edit('pattern = "vee"\nwingmen = 4\nspacing_m = 50.0', table)
    sc = load_scenario(write(tmp_path, text))
    assert sc.formation is not None and sc.formation.pattern == pattern
    assert [w.slot_m for w in sc.wingmen] == list(slots)
    assert [w.sysid for w in sc.wingmen] == list(range(2, 2 + len(slots)))
    assert all(w.follows == 1 and w.role == "wingman" for w in sc.wingmen)
    assert all(w.start == StartSpec("random", radius_m=40.0) for w in sc.wingmen)


def test_default_leader_sits_on_the_path_start(tmp_path: Path) -> None:
    text = edit("speed_mps = 25.0", "speed_mps = 30.0\nheading_deg = 90.0\nstart_m = [100.0, -200.0]")
    sc = load_scenario(write(tmp_path, text))
    assert sc.leader.sysid == 1 and sc.vehicles[0] is sc.leader
    assert sc.leader.start == StartSpec("fixed", x_m=100.0, y_m=-200.0, speed_mps=30.0, heading_deg=90.0)
    np.testing.assert_array_equal(initial_state(sc, 1), [30.0, math.pi / 2, 100.0, -200.0])


def test_listed_leader_is_kept_and_followed(tmp_path: Path) -> None:
    text = BASE + LEADER.replace("sysid = 1", "sysid = 7")
    sc = load_scenario(write(tmp_path, text))
    assert [v.sysid for v in sc.vehicles] == [7, 2, 3, 4, 5]
    assert sc.leader.sysid == 7 and all(w.follows == 7 for w in sc.wingmen)
    assert load_scenario(write(tmp_path, BASE + LEADER)).leader.start.kind == "fixed"


def test_formation_is_hashable_and_overridable() -> None:
    sc = load_scenario("vee-10", overrides={"formation.wingmen": 19, "formation.pattern": "echelon"})
    assert len(sc.vehicles) == 20 and sc.formation is not None
    assert sc.formation.pattern == "echelon" and sc.vehicle(20).slot_m == (-950.0, 950.0)
    assert hash(sc) == hash(
        load_scenario("vee-10", overrides={"formation.wingmen": 19, "formation.pattern": "echelon"})
    )


# --------------------------------------------------------------------------- the packaged scenarios


def _check_packaged(sc: Scenario, wingmen: int) -> None:
    assert sc.formation is not None
    f = sc.formation
    assert (f.pattern, f.wingmen) == ("vee", wingmen)
    assert len(sc.vehicles) == wingmen + 1
    sysids = [v.sysid for v in sc.vehicles]
    assert len(set(sysids)) == len(sysids)
    assert sc.leader.sysid == 1 and [w.sysid for w in sc.wingmen] == list(range(2, wingmen + 2))
    assert all(w.follows == 1 for w in sc.wingmen)
    assert [w.slot_m for w in sc.wingmen] == list(formation_slots("vee", wingmen, f.spacing_m))
    # slots (and the leader) at least 2 x the minimum separation apart
    points = [(0.0, 0.0), *(w.slot_m for w in sc.wingmen if w.slot_m is not None)]
    nearest = min(math.dist(a, b) for a, b in itertools.combinations(points, 2))
    assert 40.0 <= f.spacing_m <= 60.0 and nearest >= 2 * MIN_SEPARATION_M
    # the radar reaches the leader from the farthest slot, with the start radius to spare
    assert f.start.kind == "random" and f.start.radius_m is not None
    farthest = max(math.hypot(*p) for p in points)
    assert sc.noise.radar_range_m >= farthest + f.start.radius_m
    # the paper's path, every v2v link killed once, inside the flight
    assert sc.leader_path.speed_mps == 25.0 and sc.leader_path.start_m == (0.0, 0.0)
    assert len(sc.faults) == 1 and sc.faults[0].action == "kill"
    assert (sc.faults[0].from_sysid, sc.faults[0].to_sysid) == (None, None)
    assert 0.0 < sc.faults[0].at_s < sc.duration_s


def test_packaged_lists_the_vees() -> None:
    assert {"vee-10", "vee-50"} <= set(packaged_scenarios())


def test_vee_10() -> None:
    sc = load_scenario("vee-10")
    _check_packaged(sc, 9)
    assert sc.name == "vee-10" and sc.duration_s == 150.0 and sc.faults[0].at_s == 60.0
    assert sc.leader_path == load_scenario("paper").leader_path
    assert sc.formation is not None and sc.formation.start.radius_m == 40.0


def test_vee_50() -> None:
    sc = load_scenario("vee-50")
    _check_packaged(sc, 49)
    assert sc.name == "vee-50" and sc.duration_s == 60.0 and sc.faults[0].at_s == 30.0
    f = sc.formation
    assert f is not None
    # the vee's extent: 25 wingmen on the right arm, 24 on the left; the radar covers tip to tip
    assert sc.vehicle(50).slot_m == (-25 * f.spacing_m, 25 * f.spacing_m)
    assert sc.vehicle(49).slot_m == (-24 * f.spacing_m, -24 * f.spacing_m)
    extent = math.dist((-25 * f.spacing_m, 25 * f.spacing_m), (-24 * f.spacing_m, -24 * f.spacing_m))
    assert sc.noise.radar_range_m >= extent
    # the turn is gentle enough for both arms: inner tip >= v_min, outer tip <= v_max
    v = sc.leader_path.speed_mps
    lo, hi = sc.control.v_bounds_mps
    for seg in sc.leader_path.segments:
        if seg.turn_rate_deg_s:
            radius = v / math.radians(abs(seg.turn_rate_deg_s))
            assert v * (radius - 25 * f.spacing_m) / radius >= lo and v * (radius + 24 * f.spacing_m) / radius <= hi


@pytest.mark.parametrize("name", ["vee-10", "vee-50"])
@pytest.mark.parametrize("seed", [0, 1, 7])
def test_starts_lie_within_radius_of_slots(name: str, seed: int) -> None:
    sc = dataclasses.replace(load_scenario(name), seed=seed)
    np.testing.assert_array_equal(initial_state(sc, 1), [25.0, 0.0, 0.0, 0.0])
    for w in sc.wingmen:
        assert w.slot_m is not None and w.start.radius_m is not None
        v, psi, x, y = initial_state(sc, w.sysid)  # the leader starts at (0, 0) heading north: (fwd, right) = (x, y)
        assert math.hypot(x - w.slot_m[0], y - w.slot_m[1]) <= w.start.radius_m
        assert 22.0 <= v <= 28.0 and abs(math.degrees(psi)) <= 20.0


def test_scenario_from_dict_with_a_formation() -> None:
    import tomllib

    sc = scenario_from_dict(tomllib.loads(BASE), "dict", overrides={"formation.wingmen": 19})
    assert len(sc.wingmen) == 19 and sc.source == "dict"


# --------------------------------------------------------------------------- broken [formation] tables

BROKEN = [
    # (id, text, field, problem fragment)
    ("unknown-key", edit("spacing_m = 50.0", "spacing = 50.0"), "formation.spacing",
     "unknown key 'spacing' (did you mean 'spacing_m'?)"),
    ("bad-pattern", edit('pattern = "vee"', 'pattern = "vea"'), "formation.pattern",
     "must be one of 'vee' | 'echelon' | 'line' | 'grid', got 'vea' (did you mean 'vee'?)"),
    ("pattern-typo-echelon", edit('pattern = "vee"', 'pattern = "echelo"'), "formation.pattern",
     "(did you mean 'echelon'?)"),
    ("no-pattern", edit('pattern = "vee"\n', ""), "formation.pattern", "missing required key"),
    ("wingmen-zero", edit("wingmen = 4", "wingmen = 0"), "formation.wingmen", "must be in [1, 249], got 0"),
    ("wingmen-too-many", edit("wingmen = 4", "wingmen = 250"), "formation.wingmen", "must be in [1, 249], got 250"),
    ("wingmen-float", edit("wingmen = 4", "wingmen = 4.5"), "formation.wingmen", "expected an integer, got float 4.5"),
    ("wingmen-string", edit("wingmen = 4", 'wingmen = "4"'), "formation.wingmen", "expected an integer, got string '4'"),
    ("no-wingmen", edit("wingmen = 4\n", ""), "formation.wingmen", "missing required key"),
    ("spacing-zero", edit("spacing_m = 50.0", "spacing_m = 0"), "formation.spacing_m", "must be > 0, got 0"),
    ("spacing-negative", edit("spacing_m = 50.0", "spacing_m = -5.0"), "formation.spacing_m", "must be > 0, got -5"),
    ("spacing-bool", edit("spacing_m = 50.0", "spacing_m = true"), "formation.spacing_m", "expected a number, got boolean true"),
    ("side-on-vee", edit("spacing_m = 50.0", 'spacing_m = 50.0\nside = "left"'), "formation.side",
     "only used with pattern = 'echelon', not 'vee'"),
    ("bad-side", edit('pattern = "vee"', 'pattern = "echelon"\nside = "lft"'), "formation.side",
     "must be one of 'right' | 'left', got 'lft' (did you mean 'left'?)"),
    ("columns-on-line", edit('pattern = "vee"', 'pattern = "line"\ncolumns = 2'), "formation.columns",
     "only used with pattern = 'grid', not 'line'"),
    ("grid-no-columns", edit('pattern = "vee"', 'pattern = "grid"'), "formation.columns", "a grid needs columns = N"),
    ("grid-columns-zero", edit('pattern = "vee"', 'pattern = "grid"\ncolumns = 0'), "formation.columns",
     "must be in [1, 4], got 0"),
    ("grid-columns-too-many", edit('pattern = "vee"', 'pattern = "grid"\ncolumns = 5'), "formation.columns",
     "must be in [1, 4], got 5"),
    ("no-start", edit('start = { kind = "random", radius_m = 40.0 }\n', ""), "formation.start", "missing required table"),
    ("start-fixed", edit('kind = "random", radius_m = 40.0', 'kind = "fixed", x_m = 0.0, y_m = 0.0, speed_mps = 25.0, heading_deg = 0.0'),
     "formation.start.kind", "every generated wingman would start at the same point; use kind = 'random'"),
    ("start-radius", edit("radius_m = 40.0", "radius_m = -1.0"), "formation.start.radius_m", "must be >= 0, got -1"),
    ("start-no-radius", edit(', radius_m = 40.0', ""), "formation.start.radius_m", "missing required key"),
    ("start-unknown", edit("radius_m = 40.0", "radius_m = 40.0, radius = 3"), "formation.start.radius",
     "unknown key 'radius' (did you mean 'radius_m'?)"),
    ("start-speed", edit("radius_m = 40.0", "radius_m = 40.0, speed_range_mps = [10.0, 20.0]"),
     "formation.start.speed_range_mps", "10, 20 m/s is outside control.v_bounds_mps [15, 40]"),
    ("not-a-table", edit('[formation]\npattern = "vee"\nwingmen = 4\nspacing_m = 50.0\nstart = { kind = "random", radius_m = 40.0 }\n',
                         "").replace('ts_s = 0.1\n', 'ts_s = 0.1\nformation = "vee"\n'), "formation", "expected a table, got string 'vee'"),
    ("mixed-wingman", BASE + LEADER + WINGMAN, "vehicles[1]",
     "a listed wingman, but [formation] generates the wingmen (sysids 2..5): with [formation], [[vehicles]] lists only the leader, or nothing"),
    ("only-wingman", BASE + WINGMAN, "vehicles[0]", "a listed wingman, but [formation] generates the wingmen"),
    ("leader-sysid-taken", BASE + LEADER.replace("sysid = 1", "sysid = 3"), "vehicles[0].sysid",
     "sysid 3 is one of the generated wingmen's (sysids 2..5); give the leader 1 or above 5"),
    ("two-leaders", BASE + LEADER + LEADER.replace("sysid = 1", "sysid = 9"), "vehicles[1].role",
     "a second leader (the first is vehicles[0])"),
    ("leader-slot", BASE + LEADER.replace('role = "leader"', 'role = "leader"\nslot_m = [1.0, 1.0]'), "vehicles[0].slot_m",
     "only wingmen have one"),
    ("leader-no-start", BASE + LEADER.replace('start = { kind = "fixed", x_m = 0.0, y_m = 0.0, speed_mps = 25.0, heading_deg = 0.0 }\n', ""),
     "vehicles[0].start", "missing required table"),
    ("fault-beyond-formation", edit('action = "kill"', 'action = "kill"\nfrom = 6'), "faults[0].from", "no vehicle has sysid 6"),
    ("no-formation-no-vehicles", BASE.split("[formation]")[0], "vehicles",
     "missing required array of tables (or a [formation] table that generates the wingmen)"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "field", "problem"), [c[1:] for c in BROKEN], ids=[c[0] for c in BROKEN])
def test_broken_formation(tmp_path: Path, text: str, field: str, problem: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    err = info.value
    assert "\n" not in str(err)
    assert err.source == str(path), str(err)
    assert err.field == field, str(err)
    assert problem in err.problem, str(err)
    assert str(err) == f"{path}: {field}: {err.problem}"


def test_broken_cases_are_distinct() -> None:
    assert len({c[1] for c in BROKEN}) == len(BROKEN) >= 8
    assert len({c[0] for c in BROKEN}) == len(BROKEN)


def test_bad_formation_override_blames_the_override() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("vee-10", overrides={"formation.wingmen": 0})
    assert str(info.value) == "packaged:vee-10 (override): formation.wingmen: must be in [1, 249], got 0"
    with pytest.raises(ScenarioError) as info:
        load_scenario("vee-10", overrides={"formation.patern": "line"})
    assert str(info.value) == (
        "packaged:vee-10 (override): formation.patern: unknown key 'patern' (did you mean 'pattern'?)"
    )


def test_formation_config_slots_match_the_function() -> None:
    f = FormationConfig("grid", 7, 10.0, StartSpec("random", radius_m=1.0), columns=3)
    assert f.slots() == formation_slots("grid", 7, 10.0, columns=3) and list(f.sysids) == list(range(2, 9))


# --------------------------------------------------------------------------- vee-10 in closed loop

VEE10_DURATION_S = 90.0  # the kill at 60 s stays inside; keeps the flight to a few seconds of wall time


@pytest.fixture(scope="module")
def vee10() -> tuple[Scenario, FlightRecord, dict[str, Any]]:
    sc = load_scenario("vee-10", overrides={"duration_s": VEE10_DURATION_S})
    assert [f.at_s for f in sc.faults] == [60.0]
    record = simulate(sc)
    return sc, record, summarize(record)


def min_separation(record: FlightRecord) -> tuple[float, int, int, float]:
    """The smallest distance between any two vehicles over the flight (true states): (m, sysid, sysid, t_s)."""
    ids = sorted(record.vehicles)
    pos = np.stack([record.vehicles[s].x_true[:, IX : IY + 1] for s in ids])  # (M, n+1, 2)
    i, j = np.triu_indices(len(ids), 1)
    dist = np.linalg.norm(pos[i] - pos[j], axis=-1)  # (pairs, n+1)
    p, k = np.unravel_index(int(np.argmin(dist)), dist.shape)
    return float(dist[p, k]), ids[i[p]], ids[j[p]], k * record.scenario.ts_s


def test_vee10_holds_formation_on_the_link(vee10: tuple[Scenario, FlightRecord, dict[str, Any]]) -> None:
    _, _, s = vee10
    wingmen = [v for v in s["vehicles"] if v["role"] == "wingman"]
    assert [v["sysid"] for v in wingmen] == list(range(2, 11))
    for v in wingmen:
        comm = v["formation_error_rms_by_mode_m"]["comm"]  # t >= join_up_s (20 s), link up
        assert comm is not None and comm <= 10.0, v


def test_vee10_every_wingman_on_radar_after_the_kill(vee10: tuple[Scenario, FlightRecord, dict[str, Any]]) -> None:
    sc, _, s = vee10
    kill_s = sc.faults[0].at_s
    for v in s["vehicles"]:
        if v["role"] != "wingman":
            continue
        after = [m for m in v["mode_changes"] if m["t_s"] >= kill_s - 1e-9]
        assert after, v["mode_changes"]
        last = after[-1]
        assert last["mode"] == "radar" and last["peer"] == 1, after
        assert kill_s < last["t_s"] <= kill_s + sc.estimation.link_timeout_s + 0.1 + 1e-9, after
        assert v["v2v_delivered_while_all_killed"] == 0


def test_vee10_minimum_separation(vee10: tuple[Scenario, FlightRecord, dict[str, Any]]) -> None:
    _, record, _ = vee10
    d, a, b, t = min_separation(record)
    print(f"vee-10 minimum separation {d:.1f} m (sysids {a} and {b} at t = {t:.1f} s)")
    assert d >= MIN_SEPARATION_M, (d, a, b, t)


def test_min_separation_helper() -> None:
    sc = dataclasses.replace(load_scenario("paper"), vehicles=load_scenario("paper").vehicles[:2])
    n = 3
    x = np.zeros((n + 1, 4))
    rec = FlightRecord(sc, "newton", np.arange(n) * 0.1, {}, {}, [])
    for sid, y in ((1, 0.0), (2, 30.0), (3, 100.0)):
        xt = x.copy()
        xt[:, IY] = y
        xt[2, IY] = y * 0.5 if sid == 2 else y  # at tick 2 vehicle 2 comes within 15 m of vehicle 1
        rec.vehicles[sid] = VehicleTrace(sid, "wingman", (0.0, 1.0), 1, xt, np.zeros((n, 4)), np.zeros((n, 2)),
                                         np.zeros((n, 2)), np.zeros(n), np.zeros(n, dtype=int), [None] * n,
                                         np.zeros(n, dtype=int))  # fmt: skip
    assert min_separation(rec) == (15.0, 1, 2, pytest.approx(0.2))
