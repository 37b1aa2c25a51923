"""The scenario schema: the packaged paper scenario, the validation errors, seeded starts."""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

import sitl_formation.config.scenario as scenario_module
from sitl_formation.config.load import (
    load_scenario,
    packaged_scenarios,
    parse_override,
    parse_overrides,
    scenario_from_dict,
)
from sitl_formation.config.scenario import (
    ControlConfig,
    EstimationConfig,
    FormationConfig,
    Home,
    LeaderCommand,
    LeaderPath,
    LinkConfig,
    LinkFault,
    LostLeaderConfig,
    NoiseConfig,
    PathSegment,
    Scenario,
    StartSpec,
    TransportConfig,
    VehicleSpec,
    initial_state,
)
from sitl_formation.errors import ScenarioError
from sitl_formation.guidance.orders import MissionItem, Order

BASE = """\
name = "t"
seed = 1
duration_s = 100.0
ts_s = 0.1

[control]
solver = "newton"
horizon = 50
q = [1.0, 1.0]
v_bounds_mps = [15.0, 40.0]
tol = 1e-6

[home]
lat_deg = 36.0
lon_deg = 127.0

[link]
loss = 0.0

[leader_path]
speed_mps = 25.0
[[leader_path.segments]]
duration_s = 40.0
[[leader_path.segments]]
duration_s = 40.0
turn_rate_deg_s = 3.0

[[vehicles]]
sysid = 1
role = "leader"
start = { kind = "fixed", x_m = 0.0, y_m = 0.0, speed_mps = 25.0, heading_deg = 0.0 }

[[vehicles]]
sysid = 2
role = "wingman"
slot_m = [-50.0, -50.0]
follows = 1
start = { kind = "random", radius_m = 60.0 }

[[vehicles]]
sysid = 3
role = "wingman"
slot_m = [-50.0, 50.0]
[vehicles.start]
kind = "random"
radius_m = 60.0

[[faults]]
at_s = 30.0
action = "kill"
"""


def write(tmp_path: Path, text: str, name: str = "s.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def edit(old: str, new: str, count: int = 1) -> str:
    assert BASE.count(old) >= count, old
    return BASE.replace(old, new, count)


# --------------------------------------------------------------------------- the packaged scenario


def test_packaged_scenarios_lists_paper() -> None:
    assert packaged_scenarios() == ["mission", "paper", "vee-10", "vee-50"]


def test_paper_has_what_the_paper_says() -> None:
    sc = load_scenario("paper")
    assert sc.name == "paper" and sc.source == "packaged:paper"
    assert (sc.duration_s, sc.ts_s, sc.n_steps) == (150.0, 0.1, 1500)  # 150 s at 10 Hz
    assert sc.control.horizon == 50 and sc.control.solver == "newton"
    assert sc.noise.gps_std_m == 5.0 and sc.noise.radar_std_m == 10.0
    assert sc.seed == 1
    assert not (sc.home.lat_deg == 0.0 and sc.home.lon_deg == 0.0)
    # one leader at (0, 0), two wingmen 50 m behind and 50 m to either side
    assert sc.leader.sysid == 1 and sc.leader.start.kind == "fixed"
    assert (sc.leader.start.x_m, sc.leader.start.y_m) == (0.0, 0.0)
    assert [(w.sysid, w.slot_m, w.follows) for w in sc.wingmen] == [(2, (-50.0, -50.0), 1), (3, (-50.0, 50.0), 1)]
    assert all(w.start.kind == "random" and w.start.radius_m == 60.0 for w in sc.wingmen)
    # level flight, a steady right turn, level flight
    lp = sc.leader_path
    assert lp.start_m == (0.0, 0.0) and lp.speed_mps == 25.0
    assert [s.turn_rate_deg_s for s in lp.segments] == [0.0, 3.0, 0.0]
    assert sum(s.duration_s for s in lp.segments) >= sc.duration_s
    # every v2v link killed at 30 s
    assert sc.faults == (LinkFault(at_s=30.0, action="kill", from_sysid=None, to_sysid=None),)
    assert sc.link == LinkConfig()


def test_paper_values_are_the_dataclass_defaults() -> None:
    sc = load_scenario("paper")
    assert sc.control == ControlConfig()
    assert sc.estimation == EstimationConfig()
    assert sc.noise == NoiseConfig()
    assert sc.home == Home()
    assert sc.leader_path == LeaderPath()
    assert sc.lost_leader == LostLeaderConfig()


def test_paper_toml_shows_every_field() -> None:
    text = resources.files("sitl_formation.config.scenarios").joinpath("paper.toml").read_text(encoding="utf-8")
    keys = set(re.findall(r"^#?\s*([a-z_0-9]+)\s*=", text, flags=re.M))
    keys |= set(re.findall(r"\b([a-z_0-9]+)\s*=", text))  # keys of inline tables
    toml_names = {"from_sysid": "from", "to_sysid": "to", "slots": "pattern"}  # a formation's slots: its pattern's
    classes = (Scenario, Home, ControlConfig, EstimationConfig, NoiseConfig, LeaderPath, PathSegment,
               VehicleSpec, StartSpec, LinkFault, LinkConfig, LostLeaderConfig, FormationConfig, LeaderCommand, Order,
               MissionItem)  # fmt: skip
    tables = {"home", "control", "estimation", "noise", "leader_path", "vehicles", "faults", "link", "segments",
              "start", "source", "lost_leader", "formation", "transport", "commands", "order"}  # fmt: skip
    # [transport] (deployment, not flight): commented out in paper.toml, the one listing of every field
    doc = scenario_module.__doc__ or ""
    assert "paper.toml" in doc and not re.search(r"^    \[control\]", doc, flags=re.M)  # points to it, no copy
    assert re.search(r"^# \[transport\]", text, flags=re.M) and re.search(r"^# zenoh_config = ", text, flags=re.M)
    assert re.search(r"^\[lost_leader\]", text, flags=re.M)
    assert re.search(r"^# \[formation\]$", text, flags=re.M)  # documented, commented out: paper lists its wingmen
    assert load_scenario("paper").formation is None
    for cls in classes:
        for f in dataclasses.fields(cls):
            if f.name not in tables:
                assert toml_names.get(f.name, f.name) in keys, f"{cls.__name__}.{f.name} is not in paper.toml"


def test_scenario_is_frozen_and_uses_tuples() -> None:
    sc = load_scenario("paper")
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.seed = 2  # type: ignore[misc]
    assert isinstance(sc.vehicles, tuple) and isinstance(sc.faults, tuple)
    assert isinstance(sc.control.q, tuple) and isinstance(sc.leader_path.segments, tuple)
    assert hash(sc) == hash(load_scenario("paper"))


def test_vehicle_lookup() -> None:
    sc = load_scenario("paper")
    assert sc.vehicle(3).slot_m == (-50.0, 50.0)
    with pytest.raises(KeyError):
        sc.vehicle(9)


def test_ints_are_accepted_as_floats(tmp_path: Path) -> None:
    sc = load_scenario(write(tmp_path, edit("duration_s = 100.0", "duration_s = 100")))
    assert sc.duration_s == 100.0 and isinstance(sc.duration_s, float)


def test_file_path_source_and_defaults(tmp_path: Path) -> None:
    path = write(tmp_path, BASE)
    sc = load_scenario(path)
    assert sc.source == str(path)
    assert sc.description == "" and sc.estimation == EstimationConfig()
    assert sc.lost_leader == LostLeaderConfig(hold_s=10.0, orbit_radius_m=300.0)  # no [lost_leader]: defaults
    assert sc.vehicle(3).follows == 1  # defaults to the leader
    assert sc.vehicle(2).start.speed_range_mps == (22.0, 28.0)
    assert load_scenario(str(path)) == sc


def test_faults_are_sorted_and_degrade_parsed(tmp_path: Path) -> None:
    text = BASE + '\n[[faults]]\nat_s = 10.0\naction = "degrade"\nfrom = 2\nto = 1\nloss = 0.5\nlatency_s = 0.2\n'
    sc = load_scenario(write(tmp_path, text))
    assert [f.at_s for f in sc.faults] == [10.0, 30.0]
    assert sc.faults[0] == LinkFault(at_s=10.0, action="degrade", from_sysid=2, to_sysid=1, loss=0.5, latency_s=0.2)


def test_with_faults_replaces_sorts_and_checks() -> None:
    sc = load_scenario("paper")
    assert sc.with_faults(()).faults == ()
    new = sc.with_faults([LinkFault(60.0, "restore"), LinkFault(20.0, "kill", from_sysid=1)])
    assert [f.at_s for f in new.faults] == [20.0, 60.0] and new.vehicles == sc.vehicles
    with pytest.raises(ScenarioError, match=r"^packaged:paper: faults\[0\]\.from: no vehicle has sysid 9$"):
        sc.with_faults([LinkFault(20.0, "kill", from_sysid=9)])


def test_overrides_apply(tmp_path: Path) -> None:
    sc = load_scenario(
        "paper", overrides={"seed": 3, "duration_s": 40.0, "control.solver": "costate", "vehicles[1].start.radius_m": 5}
    )
    assert (sc.seed, sc.duration_s, sc.n_steps, sc.control.solver) == (3, 40.0, 400, "costate")
    assert sc.vehicle(2).start.radius_m == 5.0
    assert load_scenario("paper") == load_scenario("paper", overrides={})  # the packaged data is not mutated


def test_lost_leader_table_parsed(tmp_path: Path) -> None:
    sc = load_scenario(write(tmp_path, BASE + "\n[lost_leader]\nhold_s = 0\norbit_radius_m = 160\n"))
    assert sc.lost_leader == LostLeaderConfig(hold_s=0.0, orbit_radius_m=160.0)  # 40^2 / 160 = 10: just allowed
    sc = load_scenario("paper", overrides={"lost_leader.hold_s": 4.5, "lost_leader.orbit_radius_m": 500.0})
    assert sc.lost_leader == LostLeaderConfig(hold_s=4.5, orbit_radius_m=500.0)


def test_scenario_from_dict() -> None:
    sc = scenario_from_dict(tomllib.loads(BASE), "dict")
    assert sc.source == "dict" and len(sc.vehicles) == 3
    with pytest.raises(ScenarioError, match=r"^dict: seed: expected an integer, got string 'x'$"):
        scenario_from_dict({**tomllib.loads(BASE), "seed": "x"}, "dict")


def test_array_elements_by_index_either_way() -> None:
    dotted = load_scenario("paper", overrides={"faults.0.at_s": 20, "vehicles.1.start.radius_m": 5, "control.q.1": 3})
    bracketed = load_scenario(
        "paper", overrides={"faults[0].at_s": 20, "vehicles[1].start.radius_m": 5, "control.q[1]": 3}
    )
    assert dotted == bracketed and dotted.faults[0].at_s == 20.0 and dotted.control.q == (1.0, 3.0)
    assert dotted.vehicle(2).start.radius_m == 5.0


def test_parse_overrides_keeps_the_order_and_the_last_value() -> None:
    ov = parse_overrides(["seed=3", "noise.radar_std_m=5", "seed=4", 'description="a = b"', "faults=[]"])
    assert ov == {"noise.radar_std_m": 5, "seed": 4, "description": "a = b", "faults": []}
    assert list(ov) == ["noise.radar_std_m", "seed", "description", "faults"]
    with pytest.raises(ScenarioError, match=r"^--set: 'seed': expected KEY=VALUE"):
        parse_overrides(["seed=1", "seed"])


def test_parse_override() -> None:
    assert parse_override("seed=3") == ("seed", 3)
    assert parse_override("control.solver = costate") == ("control.solver", "costate")
    assert parse_override("control.q=[2, 2.5]") == ("control.q", [2, 2.5])
    assert parse_override("seed=abc") == ("seed", "abc")
    with pytest.raises(ScenarioError, match="expected KEY=VALUE"):
        parse_override("seed")


# --------------------------------------------------------------------------- broken scenarios

BROKEN = [
    # (id, text, field, problem fragment)
    ("syntax", edit("seed = 1", "seed = = 1"), "toml", "(at line 2, column"),
    ("unknown-top", edit("seed = 1", "sede = 1"), "sede", "unknown key 'sede' (did you mean 'seed'?)"),
    ("unknown-control", edit("horizon = 50", "horizn = 50"), "control.horizn", "unknown key 'horizn' (did you mean 'horizon'?)"),
    ("unknown-no-hint", edit("tol = 1e-6", "zzzz = 1"), "control.zzzz", "unknown key 'zzzz' (expected one of: solver,"),
    ("unknown-vehicle", edit("slot_m = [-50.0, -50.0]", "slot = [-50.0, -50.0]"), "vehicles[1].slot", "did you mean 'slot_m'?"),
    ("unknown-segment", edit("turn_rate_deg_s = 3.0", "turn_rate = 3.0"), "leader_path.segments[1].turn_rate", "did you mean 'turn_rate_deg_s'?"),
    ("string-number", edit("duration_s = 100.0", 'duration_s = "abc"'), "duration_s", "expected a number, got string 'abc'"),
    ("bool-number", edit("ts_s = 0.1", "ts_s = true"), "ts_s", "expected a number, got boolean true"),
    ("bool-int", edit("seed = 1", "seed = false"), "seed", "expected an integer, got boolean false"),
    ("float-int", edit("horizon = 50", "horizon = 50.5"), "control.horizon", "expected an integer, got float 50.5"),
    ("array-element", edit("q = [1.0, 1.0]", 'q = [1.0, "x"]'), "control.q[1]", "expected a number, got string 'x'"),
    ("array-length", edit("slot_m = [-50.0, -50.0]", "slot_m = [-50.0]"), "vehicles[1].slot_m", "expected an array of 2 numbers, got an array of 1"),
    ("not-a-table", edit("[home]\nlat_deg = 36.0\nlon_deg = 127.0\n", "").replace("seed = 1", "seed = 1\nhome = 3"), "home", "expected a table, got integer 3"),
    ("string-not-string", edit('name = "t"', "name = 7"), "name", "expected a string, got integer 7"),
    ("empty-name", edit('name = "t"', 'name = " "'), "name", "must not be empty"),
    ("missing-key", edit("duration_s = 100.0\n", ""), "duration_s", "missing required key"),
    ("missing-table", BASE[: BASE.index("[leader_path]")] + BASE[BASE.index("[[vehicles]]") :], "leader_path", "missing required table"),
    ("infinite", edit("tol = 1e-6", "tol = inf"), "control.tol", "must be finite, got float inf"),
    ("nan", edit("speed_mps = 25.0", "speed_mps = nan"), "leader_path.speed_mps", "must be finite"),
    ("ts-zero", edit("ts_s = 0.1", "ts_s = 0"), "ts_s", "must be in (0, 100], got 0"),
    ("ts-negative", edit("ts_s = 0.1", "ts_s = -0.1"), "ts_s", "must be in (0, 100], got -0.1"),
    ("duration-negative", edit("duration_s = 100.0", "duration_s = -5"), "duration_s", "must be > 0, got -5"),
    ("seed-negative", edit("seed = 1", "seed = -1"), "seed", "must be in [0, "),
    ("horizon-zero", edit("horizon = 50", "horizon = 0"), "control.horizon", "must be in [1, 500], got 0"),
    ("bad-solver", edit('solver = "newton"', 'solver = "newtn"'), "control.solver", "must be one of 'newton' | 'costate', got 'newtn' (did you mean 'newton'?)"),
    ("v-bounds-order", edit("v_bounds_mps = [15.0, 40.0]", "v_bounds_mps = [40.0, 15.0]"), "control.v_bounds_mps", "the low value 40 must be less than the high value 15"),
    ("home-zero", edit("lat_deg = 36.0\nlon_deg = 127.0", "lat_deg = 0.0\nlon_deg = 0"), "home.lon_deg", "home at (0, 0)"),
    ("lat-range", edit("lat_deg = 36.0", "lat_deg = 91.0"), "home.lat_deg", "must be in [-90, 90], got 91"),
    ("lon-range", edit("lon_deg = 127.0", "lon_deg = -181"), "home.lon_deg", "must be in [-180, 180], got -181"),
    ("link-loss", edit("loss = 0.0", "loss = 2"), "link.loss", "must be in [0, 1], got 2"),
    ("turn-too-hard", edit("turn_rate_deg_s = 3.0", "turn_rate_deg_s = -30.0"), "leader_path.segments[1].turn_rate_deg_s", "needs 13.1 m/s^2 of lateral acceleration, more than control.u_max_mps2[1] = 10"),
    ("segment-duration", edit("[[leader_path.segments]]\nduration_s = 40.0", "[[leader_path.segments]]\nduration_s = 0.0"), "leader_path.segments[0].duration_s", "must be > 0, got 0"),
    ("path-speed-bounds", edit("speed_mps = 25.0", "speed_mps = 50.0"), "leader_path.speed_mps", "50 m/s is outside control.v_bounds_mps [15, 40]"),
    ("duplicate-sysid", edit("sysid = 3", "sysid = 2"), "vehicles[2].sysid", "duplicate sysid 2 (also vehicles[1])"),
    ("sysid-range", edit("sysid = 3", "sysid = 251"), "vehicles[2].sysid", "must be in [1, 250], got 251"),
    ("no-leader", edit('role = "leader"', 'role = "wingman"'), "vehicles", "no vehicle has role = 'leader'"),
    ("two-leaders", edit('sysid = 2\nrole = "wingman"', 'sysid = 2\nrole = "leader"'), "vehicles[1].role", "a second leader (the first is vehicles[0])"),
    ("bad-role", edit('sysid = 2\nrole = "wingman"', 'sysid = 2\nrole = "boss"'), "vehicles[1].role", "must be one of 'leader' | 'wingman', got 'boss'"),
    ("no-slot", edit("slot_m = [-50.0, 50.0]\n", ""), "vehicles[2].slot_m", "a wingman needs a slot_m"),
    ("leader-slot", edit('role = "leader"', 'role = "leader"\nslot_m = [1.0, 1.0]'), "vehicles[0].slot_m", "only wingmen have one"),
    ("slot-on-leader", edit("slot_m = [-50.0, 50.0]", "slot_m = [0, 0]"), "vehicles[2].slot_m", "(0, 0) is the leader's own position"),
    ("same-slot", edit("slot_m = [-50.0, 50.0]", "slot_m = [-50.0, -50.0]"), "vehicles[2].slot_m", "the same slot as vehicles[1]"),
    ("follows-missing", edit("follows = 1", "follows = 7"), "vehicles[1].follows", "no vehicle has sysid 7"),
    ("follows-cycle", edit("follows = 1", "follows = 3").replace("slot_m = [-50.0, 50.0]\n", "slot_m = [-50.0, 50.0]\nfollows = 2\n"),
     "vehicles[1].follows", "a cycle of follows (2 -> 3 -> 2) that never reaches the leader (1)"),
    ("follows-self", edit("follows = 1", "follows = 2"), "vehicles[1].follows", "sysid 2 follows itself"),
    ("no-start", edit("start = { kind = \"random\", radius_m = 60.0 }\n", ""), "vehicles[1].start", "missing required table"),
    ("start-kind", edit('kind = "random"\nradius_m', 'kind = "randm"\nradius_m'), "vehicles[2].start.kind", "did you mean 'random'?"),
    ("start-mixed", edit("{ kind = \"random\", radius_m = 60.0 }", "{ kind = \"random\", radius_m = 60.0, x_m = 1.0 }"), "vehicles[1].start.x_m", "only used with kind = 'fixed', not 'random'"),
    ("start-fixed-missing", edit(", heading_deg = 0.0 }", " }"), "vehicles[0].start.heading_deg", "missing required key"),
    ("start-radius", edit("radius_m = 60.0\n\n", "radius_m = -1.0\n\n"), "vehicles[2].start.radius_m", "must be >= 0, got -1"),
    ("start-speed", edit("speed_mps = 25.0, heading_deg", "speed_mps = 10.0, heading_deg"), "vehicles[0].start.speed_mps", "10 m/s is outside control.v_bounds_mps"),
    ("fault-late", edit("at_s = 30.0", "at_s = 200.0"), "faults[0].at_s", "must be in [0, duration_s = 100], got 200"),
    ("fault-early", edit("at_s = 30.0", "at_s = -1"), "faults[0].at_s", "must be in [0, duration_s = 100], got -1"),
    ("fault-action", edit('action = "kill"', 'action = "explode"'), "faults[0].action", "must be one of 'kill' | 'restore' | 'degrade', got 'explode'"),
    ("fault-loss", edit('action = "kill"', 'action = "degrade"\nloss = 1.5'), "faults[0].loss", "must be in [0, 1], got 1.5"),
    ("fault-latency", edit('action = "kill"', 'action = "degrade"\nlatency_s = -0.1'), "faults[0].latency_s", "must be in [0, 3600] s, got -0.1"),
    ("fault-latency-huge", edit('action = "kill"', 'action = "degrade"\nlatency_s = 1e306'), "faults[0].latency_s", "must be in [0, 3600] s"),
    ("fault-loss-on-kill", edit('action = "kill"', 'action = "kill"\nloss = 0.5'), "faults[0].loss", "only used with action = 'degrade', not 'kill'"),
    ("fault-empty-degrade", edit('action = "kill"', 'action = "degrade"'), "faults[0].action", "a 'degrade' needs loss or latency_s"),
    ("fault-from", edit('action = "kill"', 'action = "kill"\nfrom = 9'), "faults[0].from", "no vehicle has sysid 9"),
    ("fault-self", edit('action = "kill"', 'action = "kill"\nfrom = 2\nto = 2'), "faults[0].to", "the link from 2 to itself"),
    ("fault-type", edit('action = "kill"', 'action = "kill"\nto = "all"'), "faults[0].to", "expected an integer, got string 'all'"),
    ("lost-hold-negative", BASE + "[lost_leader]\nhold_s = -1.0\n", "lost_leader.hold_s", "must be >= 0, got -1"),
    ("lost-hold-string", BASE + '[lost_leader]\nhold_s = "10"\n', "lost_leader.hold_s", "expected a number, got string '10'"),
    ("lost-radius-zero", BASE + "[lost_leader]\norbit_radius_m = 0\n", "lost_leader.orbit_radius_m", "must be > 0, got 0"),
    ("lost-radius-negative", BASE + "[lost_leader]\norbit_radius_m = -300.0\n", "lost_leader.orbit_radius_m", "must be > 0, got -300"),
    ("lost-radius-tight", BASE + "[lost_leader]\norbit_radius_m = 100.0\n", "lost_leader.orbit_radius_m", "an orbit of 100 m at up to control.v_bounds_mps[1] = 40 m/s needs 16 m/s^2 of lateral acceleration, more than control.u_max_mps2[1] = 10 (the radius must be at least 160 m)"),
    ("lost-unknown", BASE + "[lost_leader]\nhold = 10.0\n", "lost_leader.hold", "unknown key 'hold' (did you mean 'hold_s'?)"),
    ("lost-not-table", BASE.replace("seed = 1", "seed = 1\nlost_leader = 3"), "lost_leader", "expected a table, got integer 3"),
    ("zenoh-config-missing", BASE + '[transport]\nzenoh_config = "nope.json5"\n', "transport.zenoh_config", "nope.json5: not found"),
    ("zenoh-config-pattern", BASE + '[transport]\nzenoh_config = "z/sysid-{sysid}.json5"\n', "transport.zenoh_config", "z/sysid-255.json5 (the file of sysid 255): not found"),
    ("zenoh-config-dir", BASE + '[transport]\nzenoh_config = "."\n', "transport.zenoh_config", "is a directory, not a Zenoh configuration file"),
    ("zenoh-config-type", BASE + "[transport]\nzenoh_config = 5\n", "transport.zenoh_config", "expected a string, got integer 5"),
    ("zenoh-config-array", BASE + '[transport]\nzenoh_config = ["a.json5"]\n', "transport.zenoh_config", "expected a string, got an array of 1"),
    ("zenoh-config-empty", BASE + '[transport]\nzenoh_config = ""\n', "transport.zenoh_config", "must not be empty"),
    ("transport-unknown", BASE + '[transport]\nzenoh = "a.json5"\n', "transport.zenoh", "unknown key 'zenoh' (expected one of: zenoh_config)"),
    ("transport-not-table", BASE.replace("seed = 1", 'seed = 1\ntransport = "zenoh"'), "transport", "expected a table, got string 'zenoh'"),
]  # fmt: skip


@pytest.mark.parametrize(("text", "field", "problem"), [c[1:] for c in BROKEN], ids=[c[0] for c in BROKEN])
def test_broken_scenario(tmp_path: Path, text: str, field: str, problem: str) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    err = info.value
    message = str(err)
    assert "\n" not in message
    assert err.source == str(path) and message.startswith(f"{path}: {field}: ")
    assert err.field == field
    assert problem in err.problem, message
    assert isinstance(err, ValueError)


def test_broken_cases_are_distinct() -> None:
    assert len({c[1] for c in BROKEN}) == len(BROKEN) >= 20
    for _, text, _, _ in BROKEN:
        assert text != BASE


# --------------------------------------------------------------------------- [transport]


def zenoh_files(folder: Path, sysids: tuple[int, ...] = (255, 1, 2, 3)) -> None:
    folder.mkdir(parents=True, exist_ok=True)
    for s in sysids:
        (folder / f"sysid-{s}.json5").write_text('{ "mode": "peer" }\n')


def test_zenoh_config_is_relative_to_the_scenario_file(tmp_path: Path, monkeypatch: pytest.MonkeyPatch) -> None:
    zenoh_files(tmp_path / "fleet" / "zenoh")
    path = write(tmp_path / "fleet", BASE + '[transport]\nzenoh_config = "zenoh/sysid-{sysid}.json5"\n')
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)  # not the working directory's
    sc = load_scenario(path)
    assert sc.transport == TransportConfig(zenoh_config=str(tmp_path / "fleet" / "zenoh" / "sysid-{sysid}.json5"))
    # by a relative scenario path too; an absolute zenoh_config is kept as it is
    assert load_scenario(Path("..") / "fleet" / "s.toml").transport == sc.transport
    one = tmp_path / "one.json5"
    one.write_text("{}")
    absolute = write(tmp_path, BASE + f'[transport]\nzenoh_config = "{one}"\n', "abs.toml")
    assert load_scenario(absolute).transport.zenoh_config == str(one)
    # deployment, not flight: the same scenario with or without it
    plain = load_scenario(write(tmp_path / "fleet", BASE, "plain.toml"))
    assert dataclasses.replace(plain, source=sc.source) == sc and plain.transport == TransportConfig()


def test_zenoh_config_needs_every_process_file(tmp_path: Path) -> None:
    zenoh_files(tmp_path / "z", (255, 1, 2))  # vehicle 3's is missing
    path = write(tmp_path, BASE + '[transport]\nzenoh_config = "z/sysid-{sysid}.json5"\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value) == (
        f"{path}: transport.zenoh_config: {tmp_path}/z/sysid-3.json5 (the file of sysid 3): not found"
    )
    zenoh_files(tmp_path / "z", (3,))
    assert load_scenario(path).transport.zenoh_config == f"{tmp_path}/z/sysid-{{sysid}}.json5"


def test_zenoh_config_of_a_scenario_rebuilt_from_a_mapping_is_unchecked(tmp_path: Path) -> None:
    """A log's scenario (sitl-formation report, maybe on another machine) keeps the path as written."""
    data = tomllib.loads(BASE + '[transport]\nzenoh_config = "z/sysid-{sysid}.json5"\n')
    assert scenario_from_dict(data, "events.jsonl").transport.zenoh_config == "z/sysid-{sysid}.json5"
    with pytest.raises(ScenarioError, match="transport.zenoh_config: .*sysid-255.json5 .*not found"):
        scenario_from_dict(data, "x", base_dir=tmp_path)
    zenoh_files(tmp_path / "z")
    assert (
        scenario_from_dict(data, "x", base_dir=tmp_path).transport.zenoh_config == f"{tmp_path}/z/sysid-{{sysid}}.json5"
    )


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert str(info.value) == f"{path}: file: not found"


def test_unknown_name_lists_packaged() -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario("papr")
    assert str(info.value) == (
        "papr: scenario: neither a packaged scenario (mission, paper, vee-10, vee-50) nor a file (did you mean 'paper'?)"
    )


def test_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "bin.toml"
    path.write_bytes(b'name = "\xff"\n')
    with pytest.raises(ScenarioError, match=r": toml: not valid UTF-8"):
        load_scenario(path)


BAD_OVERRIDES = [
    ({"seed": "abc"}, "seed", "expected an integer, got string 'abc'"),
    ({"seed": True}, "seed", "expected an integer, got boolean true"),
    ({"duration_s": -1.0}, "duration_s", "must be > 0, got -1"),
    ({"ts_s": 0}, "ts_s", "must be in (0, 100], got 0"),
    ({"sede": 3}, "sede", "unknown key 'sede' (did you mean 'seed'?)"),
    ({"control.solver": "newtn"}, "control.solver", "did you mean 'newton'?"),
    ({"control.horizon": 0}, "control.horizon", "must be in [1, 500], got 0"),
    ({"control.q": [1.0]}, "control.q", "expected an array of 2 numbers, got an array of 1"),
    ({"vehicles[1].start.radius_m": -1}, "vehicles[1].start.radius_m", "must be >= 0, got -1"),
    ({"vehicles[9].sysid": 3}, "vehicles[9].sysid", "vehicles has no element [9] (it has 3)"),
    ({"seed.x": 3}, "seed.x", "seed is not a table"),
    ({"control..q": 3}, "control..q", "not a key path"),
    ({"lost_leader.hold_s": -0.5}, "lost_leader.hold_s", "must be >= 0, got -0.5"),
    ({"lost_leader.orbit_radius_m": 150}, "lost_leader.orbit_radius_m", "needs 10.7 m/s^2 of lateral acceleration"),
    ({"nose.radar_std_m": 5}, "nose", "unknown key 'nose' (did you mean 'noise'?)"),  # a table the file lacks
    ({"faults.0.at_s": -1}, "faults[0].at_s", "must be in [0, duration_s = 100], got -1"),
    ({"faults.1.at_s": 1}, "faults.1.at_s", "faults has no element [1] (it has 1)"),
    ({"description": "two\nlines"}, "description", "must be one line"),
    (
        {"estimation.tracker_model": "kalman"},
        "estimation.tracker_model",
        "must be one of 'imm' | 'turn' | 'constant', got 'kalman'",
    ),
    ({"estimation.tracker_imm_switch": [0.0, 0.1]}, "estimation.tracker_imm_switch[0]", "must be in (0, 1), got 0"),
    (
        {"estimation.tracker_turn_q_std": [0.3, 0.01, 0.02, 0.1]},
        "estimation.tracker_turn_q_std",
        "expected an array of 5 numbers",
    ),
    (
        {"estimation.tracker_turn_q_std": [0.3, -0.01, 0.02, 0.1, 0.1]},
        "estimation.tracker_turn_q_std[1]",
        "must be >= 0, got -0.01",
    ),
    ({"estimation.radar_mode_r": [0.0, 0.1]}, "estimation.radar_mode_r[0]", "must be > 0, got 0"),
]


@pytest.mark.parametrize(("overrides", "field", "problem"), BAD_OVERRIDES, ids=[c[1] for c in BAD_OVERRIDES])
def test_bad_override(tmp_path: Path, overrides: dict[str, object], field: str, problem: str) -> None:
    path = write(tmp_path, BASE)
    with pytest.raises(ScenarioError) as info:
        load_scenario(path, overrides=overrides)
    err = info.value
    assert err.source == f"{path} (override)" and err.field == field and problem in err.problem, str(err)
    assert str(err).startswith(f"{path} (override): {field}: ")


def test_shorter_duration_override_drops_later_faults(tmp_path: Path) -> None:
    text = BASE + '\n[[faults]]\nat_s = 10.0\naction = "restore"\n'
    sc = load_scenario(write(tmp_path, text), overrides={"duration_s": 20.0})
    assert (sc.duration_s, [f.at_s for f in sc.faults]) == (20.0, [10.0])
    assert load_scenario("paper", overrides={"duration_s": 10.0}).faults == ()


def test_override_that_breaks_a_file_value_blames_the_file(tmp_path: Path) -> None:
    path = write(tmp_path, edit("at_s = 30.0", "at_s = 150.0"))
    with pytest.raises(ScenarioError) as info:
        load_scenario(path, overrides={"duration_s": 120.0})
    assert str(info.value) == f"{path}: faults[0].at_s: must be in [0, duration_s = 120], got 150"
    with pytest.raises(ScenarioError) as info:
        load_scenario(path, overrides={"duration_s": 20.0})
    assert str(info.value) == f"{path}: faults[0].at_s: must be in [0, duration_s = 100], got 150"


# --------------------------------------------------------------------------- initial states


def test_fixed_start_is_exact() -> None:
    sc = load_scenario("paper")
    np.testing.assert_array_equal(initial_state(sc, 1), [25.0, 0.0, 0.0, 0.0])


def test_initial_state_is_seeded() -> None:
    sc = load_scenario("paper")
    a = initial_state(sc, 2)
    assert a.shape == (4,) and a.dtype == np.float64
    np.testing.assert_array_equal(a, initial_state(load_scenario("paper"), 2))
    assert not np.array_equal(a, initial_state(dataclasses.replace(sc, seed=2), 2))
    # the leader starts at (0, 0) heading north, so a slot's offset is its position; each wingman has its own draw
    off2 = a[2:] - np.array(sc.vehicle(2).slot_m)
    off3 = initial_state(sc, 3)[2:] - np.array(sc.vehicle(3).slot_m)
    assert not np.allclose(off2, off3)


def test_initial_state_is_independent_per_vehicle(tmp_path: Path) -> None:
    full = load_scenario(write(tmp_path, BASE))
    # vehicle 3 removed, or given another start: vehicle 2's draw does not move
    only_two = dataclasses.replace(full, vehicles=full.vehicles[:2])
    other_three = dataclasses.replace(
        full,
        vehicles=(*full.vehicles[:2], dataclasses.replace(full.vehicles[2], start=StartSpec("random", radius_m=1.0))),
    )
    reordered = dataclasses.replace(full, vehicles=tuple(reversed(full.vehicles)))
    for sc in (only_two, other_three, reordered):
        np.testing.assert_array_equal(initial_state(sc, 2), initial_state(full, 2))


@pytest.mark.parametrize("seed", range(40))
def test_random_starts_lie_within_radius_of_slot(seed: int) -> None:
    sc = dataclasses.replace(load_scenario("paper"), seed=seed)
    for w in sc.wingmen:
        assert w.slot_m is not None and w.start.radius_m is not None
        v, psi, x, y = initial_state(sc, w.sysid)
        slot = np.array(w.slot_m)  # the leader starts at (0, 0) heading north: forward = x, right = y
        assert math.hypot(x - slot[0], y - slot[1]) <= w.start.radius_m
        assert 22.0 <= v <= 28.0
        assert abs(math.degrees(psi)) <= 20.0


def test_random_start_slot_turns_with_the_leader(tmp_path: Path) -> None:
    text = edit("heading_deg = 0.0 }", "heading_deg = 90.0 }").replace("radius_m = 60.0", "radius_m = 0.0")
    text = text.replace(
        'start = { kind = "random", radius_m = 0.0 }',
        'start = { kind = "random", radius_m = 0.0, heading_range_deg = [5.0, 5.0] }',
    )
    sc = load_scenario(write(tmp_path, text))
    v, psi, x, y = initial_state(sc, 2)  # slot (-50 forward, -50 right) of a leader heading east
    assert (x, y) == pytest.approx((50.0, -50.0))
    assert psi == pytest.approx(math.radians(95.0))
    _, _, x3, y3 = initial_state(sc, 3)  # (-50, +50): behind and to the south
    assert (x3, y3) == pytest.approx((-50.0, -50.0))


def test_resolve_uses_its_own_stream() -> None:
    spec = StartSpec("random", radius_m=10.0, speed_range_mps=(20.0, 20.0), heading_range_deg=(0.0, 0.0))
    v, psi, x, y = spec.resolve(7, 2, (100.0, 200.0))
    assert (v, psi) == (20.0, 0.0) and math.hypot(x - 100.0, y - 200.0) <= 10.0
    assert spec.resolve(7, 2, (100.0, 200.0)) == (v, psi, x, y)
    assert spec.resolve(7, 3, (100.0, 200.0)) != (v, psi, x, y)


def test_a_control_table_that_sets_nothing_gives_the_solvers_default_problem() -> None:
    from sitl_formation.brain.vehicle import nmptc_problem
    from sitl_formation.config.scenario import ControlConfig
    from sitl_formation.control.problem import NMPTCProblem

    sc = dataclasses.replace(load_scenario("paper"), control=ControlConfig())
    assert nmptc_problem(sc) == NMPTCProblem(ts=sc.ts_s)
    c, prob = ControlConfig(), NMPTCProblem()
    assert (c.u_max_mps2, c.v_bounds_mps, c.costate_epsilon) == (
        prob.u_max_mps2,
        prob.v_bounds_mps,
        prob.costate_epsilon,
    )


def test_the_control_table_is_the_problems_fields_with_the_problems_defaults() -> None:
    """One field list: every setting a scenario's [control] may give is the NMPTC problem's setting of the same
    name with the same default, so a scenario that sets nothing solves ``NMPTCProblem()``."""
    from sitl_formation.brain.vehicle import nmptc_problem
    from sitl_formation.config.load import load_scenario
    from sitl_formation.config.scenario import ControlConfig
    from sitl_formation.control.problem import NMPTCProblem

    problem = {f.name: f.default for f in dataclasses.fields(NMPTCProblem)}
    for f in dataclasses.fields(ControlConfig):
        assert f.name in problem, f.name
        assert f.default == problem[f.name], f.name
    sc = load_scenario("paper", overrides={"control.u_max_mps2": [4.0, 9.0], "control.costate_epsilon": 1e-9})
    prob = nmptc_problem(sc, "costate")
    assert (prob.u_max_mps2, prob.costate_epsilon, prob.solver, prob.ts) == ((4.0, 9.0), 1e-9, "costate", sc.ts_s)


def test_the_radar_fallback_options_reach_the_brain() -> None:
    """tracker_model picks the bank and the prediction; radar_mode_r is the problem a wingman on radar solves
    (none apart when it equals control.r: the paper's problem in every mode)."""
    from sitl_formation.brain.vehicle import VehicleBrain, brain_config
    from sitl_formation.estimation.ekf import TrackerBank
    from sitl_formation.estimation.imm import IMMTrackerBank
    from sitl_formation.estimation.turn import TurnTrackerBank

    sc = load_scenario("paper")
    cfg = brain_config(sc, 2)
    e = sc.estimation
    assert (cfg.tracker_model, cfg.tracker_turn_q_std, cfg.tracker_imm_switch) == (
        "imm",
        e.tracker_turn_q_std,
        e.tracker_imm_switch,
    )
    assert cfg.radar_problem is not None and cfg.radar_problem.r == sc.estimation.radar_mode_r != cfg.problem.r
    assert cfg.radar_problem == dataclasses.replace(cfg.problem, r=sc.estimation.radar_mode_r)
    bank = VehicleBrain(cfg)._bank
    assert type(bank) is IMMTrackerBank and bank._trans[0, 1] == e.tracker_imm_switch[0]
    turn = brain_config(load_scenario("paper", overrides={"estimation.tracker_model": "turn"}), 2)
    assert turn.tracker_turn_q_std == e.tracker_turn_q_std and type(VehicleBrain(turn)._bank) is TurnTrackerBank
    strict = load_scenario(
        "paper", overrides={"estimation.tracker_model": "constant", "estimation.radar_mode_r": list(sc.control.r)}
    )
    cfg = brain_config(strict, 2)
    assert cfg.radar_problem is None and type(VehicleBrain(cfg)._bank) is TrackerBank
