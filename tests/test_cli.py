"""The ``sitl-formation`` command as its users meet it: help, ``--version``, errors, ``scenarios``, ``--set``.

Most tests call :func:`sitl_formation.launch.cli.main` in process with an argument list; one runs the installed
command's module as a program (what a shell runs), and one flies a lockstep ``run`` over UDP with ``--set``
against ``simulate`` with the same ``--set``.
"""

from __future__ import annotations

import argparse
import importlib.metadata
import json
import os
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest
from helpers import SHORT, assert_same_flight

from sitl_formation.config.files import MAX_CONFIG_BYTES
from sitl_formation.config.load import load_scenario, packaged_scenarios, scenario_text
from sitl_formation.launch.cli import build_parser, load_from_args, main

ROOT = Path(__file__).resolve().parents[1]


def _subcommands(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    actions = [a for a in parser._actions if isinstance(a, argparse._SubParsersAction)]
    assert len(actions) == 1
    return dict(actions[0].choices)


# --------------------------------------------------------------------------- help and --version


def test_version_is_the_installed_distributions(capsys: pytest.CaptureFixture[str]) -> None:
    import sitl_formation

    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    installed = importlib.metadata.version("sitl-formation")
    assert capsys.readouterr().out == f"sitl-formation {installed}\n"
    assert sitl_formation.__version__ == installed
    # written once: pyproject.toml, which this editable install was made from
    assert tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]["version"] == installed
    assert installed not in (ROOT / "sitl_formation" / "__init__.py").read_text()


def test_top_level_help_says_what_the_tool_does_its_commands_and_exit_codes(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--help"])
    assert info.value.code == 0
    out = capsys.readouterr().out
    assert "The ``sitl-formation`` command" not in out
    assert "formation flight under communication" in out
    for name in _subcommands(build_parser()):
        assert f"\n    {name} " in out, name  # each command with its one-line summary
    assert "exit codes:\n  0    done\n" in out and "\n  2    bad input" in out
    assert "--set noise.radar_std_m=5" in out  # an example, its line kept as written


def _walk(parser: argparse.ArgumentParser, path: str = "sitl-formation"):
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _walk(sub, f"{path} {name}")
        else:
            yield path, parser, action


def test_every_option_of_every_command_has_help_and_says_its_default() -> None:
    seen = 0
    for path, parser, action in _walk(build_parser()):
        name = "/".join(action.option_strings) or action.dest
        assert action.help and action.help.strip(), f"{path} {name}: no help"
        takes_value = action.nargs != 0  # not a flag (store_true, --help, --version)
        optional = bool(action.option_strings) and not action.required or action.nargs == "?"
        if takes_value and optional:
            shown = parser._get_formatter()._expand_help(action)
            assert "default" in shown, f"{path} {name}: the help does not say the default: {shown!r}"
            if action.default not in (None, []):
                assert str(action.default) in shown, f"{path} {name}: {shown!r}"
        seen += 1
    assert seen > 40  # the walk went into every command


def test_each_command_help_shows_its_defaults(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit):
        main(["run", "--help"])
    out = capsys.readouterr().out
    assert out.startswith("usage: sitl-formation run ")
    assert "(default: lockstep)" in out and "(default: zenoh)" in out
    assert "--set KEY=VALUE" in out and "faults.0.at_s=20" in out


# --------------------------------------------------------------------------- usage errors


@pytest.mark.parametrize(
    ("argv", "command", "problem"),
    [
        (["run", "--bogus"], "run", "unrecognized arguments: --bogus"),
        (["simulate", "paper", "--sed", "3"], "simulate", "unrecognized arguments: --sed 3"),
        (["run", "paper", "extra"], "run", "unrecognized arguments: extra"),
        (["link", "kil"], "link", "invalid choice: 'kil'"),
        (["compare", "paper"], "compare", "the following arguments are required: --seeds"),
        (["run", "--seed", "x"], "run", "argument --seed: invalid int value: 'x'"),
    ],
)
def test_a_mistyped_option_shows_the_commands_usage(
    capsys: pytest.CaptureFixture[str], argv: list[str], command: str, problem: str
) -> None:
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith(f"usage: sitl-formation {command} "), err
    last = err.rstrip("\n").splitlines()[-1]
    assert last.startswith(f"sitl-formation {command}: error: ") and problem in last, err


@pytest.mark.integration  # a process of its own
def test_the_installed_command_shows_the_subcommands_usage() -> None:
    p = subprocess.run(
        [sys.executable, "-m", "sitl_formation", "run", "--bogus"],
        capture_output=True,
        text=True,
        timeout=60,
        stdin=subprocess.DEVNULL,
    )
    assert p.returncode == 2 and p.stdout == ""
    assert p.stderr.startswith("usage: sitl-formation run ")
    assert p.stderr.splitlines()[-1] == "sitl-formation run: error: unrecognized arguments: --bogus"
    assert "Traceback" not in p.stderr


# --------------------------------------------------------------------------- scenarios


def test_scenarios_shows_each_packaged_scenario_on_one_line(capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["scenarios"]) == 0
    lines = capsys.readouterr().out.splitlines()
    names = packaged_scenarios()
    assert len(lines) == len(names)
    for line, name in zip(lines, names, strict=True):
        sc = load_scenario(name)
        assert sc.description.strip(), f"{name}: no description"
        words = line.split()
        assert words[0] == name
        assert words[1:5] == [str(len(sc.vehicles)), "UAVs", f"{sc.duration_s:g}", "s"], line
        assert line.endswith("  " + sc.description)


def test_scenarios_prints_one_scenarios_toml(capsys: pytest.CaptureFixture[str], tmp_path: Path) -> None:
    assert main(["scenarios", "paper"]) == 0
    assert capsys.readouterr().out == scenario_text("paper")[0]
    assert main(["scenarios", str(SHORT)]) == 0
    assert capsys.readouterr().out == SHORT.read_text()
    bad = tmp_path / "bad.toml"
    bad.write_text(SHORT.read_text().replace("seed = 3", "seed = -3"))
    assert main(["scenarios", str(bad)]) == 2
    assert capsys.readouterr().err == f"{bad}: seed: must be in [0, 9223372036854775807], got -3\n"


# --------------------------------------------------------------------------- --set


def _args(*argv: str) -> argparse.Namespace:
    return build_parser().parse_args(list(argv))


def test_set_overrides_nested_keys_of_the_scenario() -> None:
    sc = load_from_args(
        _args(
            "simulate",
            "--set",
            "noise.radar_std_m=5",
            "--set",
            "control.solver=costate",
            "--set",
            "faults[0].at_s=20",
            "--set",
            "vehicles.1.start.radius_m=12.5",
            "--set",
            'description="my flight"',
            "--set",
            "control.q=[2, 3]",
        )
    )
    assert sc.noise.radar_std_m == 5.0 and sc.control.solver == "costate" and sc.faults[0].at_s == 20.0
    assert sc.vehicle(2).start.radius_m == 12.5 and sc.description == "my flight" and sc.control.q == (2.0, 3.0)
    paper = load_scenario("paper")
    assert (sc.noise.radar_range_m, sc.control.horizon, sc.vehicles[0]) == (
        paper.noise.radar_range_m,
        paper.control.horizon,
        paper.vehicles[0],
    )  # the rest as the file has it


def test_set_applies_in_order_and_the_shorthands_win() -> None:
    sc = load_from_args(_args("run", "--set", "seed=4", "--set", "seed=5", "--set", "duration_s=20"))
    assert (sc.seed, sc.duration_s) == (5, 20.0)
    sc = load_from_args(_args("run", "--set", "seed=4", "--seed", "7", "--set", "duration_s=20", "--duration", "12"))
    assert (sc.seed, sc.duration_s) == (7, 12.0)


def test_set_changes_a_simulated_flight(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    sets = ["--set", "noise.radar_std_m=5", "--set", "duration_s=5", "--set", "faults[0].at_s=2"]
    assert main(["simulate", str(SHORT), *sets, "--no-twin", "--no-progress", "--out", str(tmp_path / "a")]) == 0
    plain_argv = ["simulate", str(SHORT), "--duration", "5", "--no-twin", "--no-progress", "--no-figures"]
    assert main([*plain_argv, "--out", str(tmp_path / "b")]) == 0
    capsys.readouterr()
    assert (tmp_path / "a" / "fig1_relative_distance.png").is_file()
    assert (tmp_path / "b" / "summary.json").is_file() and not list((tmp_path / "b").rglob("*.png"))  # --no-figures
    changed = json.loads((tmp_path / "a" / "summary.json").read_text())
    plain = json.loads((tmp_path / "b" / "summary.json").read_text())
    assert changed["duration_s"] == plain["duration_s"] == 5.0
    for v in changed["vehicles"]:
        if v["role"] == "wingman":  # the kill at 2 s instead of 10 s: on radar within the link timeout
            radar = [m["t_s"] for m in v["mode_changes"] if m["mode"] == "radar"]
            assert radar and 2.0 < radar[0] <= 2.0 + 0.5 + 0.1 + 1e-9, v["mode_changes"]
    for v in plain["vehicles"]:
        assert all(m["mode"] != "radar" for m in v["mode_changes"])  # killed at 10 s: after this flight


BAD_SETS = [
    # (--set text, what the one line must say)
    (
        "noise.radar_stdm=5",
        "packaged:paper (override): noise.radar_stdm: unknown key 'radar_stdm' (did you mean 'radar_std_m'?)",
    ),
    ("nose.radar_std_m=5", "packaged:paper (override): nose: unknown key 'nose' (did you mean 'noise'?)"),
    ("noise.radar_std_m=abc", "packaged:paper (override): noise.radar_std_m: expected a number, got string 'abc'"),
    ("noise.radar_std_m=true", "packaged:paper (override): noise.radar_std_m: expected a number, got boolean true"),
    ("noise.radar_std_m=-1", "packaged:paper (override): noise.radar_std_m: must be > 0, got -1"),
    ("faults[0].at_s=151", "packaged:paper (override): faults[0].at_s: must be in [0, duration_s = 150], got 151"),
    ("faults.3.at_s=1", "packaged:paper (override): faults.3.at_s: faults has no element [3] (it has 1)"),
    (
        "control.solver=costat",
        "packaged:paper (override): control.solver: must be one of 'newton' | 'costate', got "
        "'costat' (did you mean 'costate'?)",
    ),
    ("noise.radar_std_m5", "--set: 'noise.radar_std_m5': expected KEY=VALUE, e.g. noise.radar_std_m=5"),
    ("=5", "--set: '=5': expected KEY=VALUE, e.g. noise.radar_std_m=5"),
    (
        "faults=[{at_s = 1979-05-27, action = 'kill'}]",
        "--set: faults: [{at_s = 1979-05-27, action = 'kill'}] is a TOML date or time, which no scenario field takes",
    ),
    ("control..q=1", "packaged:paper (override): control..q: not a key path like 'control.solver' or 'faults[0].at_s'"),
]


@pytest.mark.parametrize("command", ["simulate", "run", "compare"])
@pytest.mark.parametrize(("text", "line"), BAD_SETS, ids=[b[0] for b in BAD_SETS])
def test_a_bad_set_is_one_line_naming_the_key_and_exit_2(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], command: str, text: str, line: str
) -> None:
    out = tmp_path / "out"
    extra = ["--seeds", "1"] if command == "compare" else []
    assert main([command, "--set", text, *extra, "--no-progress", "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert captured.err == line + "\n" and captured.out == ""
    assert not out.exists() and not (tmp_path / "runs").exists()  # nothing started, nothing written


def test_set_reaches_every_process_of_a_run_and_its_log(
    run_flight, tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """A lockstep run over UDP with --set flies what simulate with the same --set flies, and its log rebuilds it."""
    from sitl_formation.analysis.logread import record_from_log
    from sitl_formation.config.load import parse_overrides

    texts = ["duration_s=12", "faults[0].at_s=4", "faults.1.at_s=8", "noise.radar_std_m=4.5"]
    sets = [a for t in texts for a in ("--set", t)]
    ln = run_flight(str(SHORT), "--transport", "udp", "--no-twin", *sets)
    assert (
        main(
            [
                "simulate",
                str(SHORT),
                *sets,
                "--no-twin",
                "--no-progress",
                "--no-figures",
                "--out",
                str(tmp_path / "sim"),
            ]
        )
        == 0
    )
    capsys.readouterr()
    rc, out = ln.wait()
    assert rc == 0, out
    run = json.loads((ln.out / "summary.json").read_text())
    simulated = json.loads((tmp_path / "sim" / "summary.json").read_text())
    assert run["completed"] and run["transport"] == "udp" and run["clock"] == "lockstep"
    assert_same_flight(run, simulated)
    for v in run["vehicles"]:  # the overridden faults were flown: the kill at 4 s, the restore at 8 s
        if v["role"] == "wingman":
            modes = [(m["mode"], m["t_s"]) for m in v["mode_changes"] if m["t_s"] > 1.0]
            assert [m for m, _ in modes] == ["radar", "comm"], modes
            assert 4.0 < modes[0][1] <= 4.6 + 1e-9 and 8.0 < modes[1][1] <= 8.2 + 1e-9, modes
    start = json.loads((ln.out / "events.jsonl").read_text().splitlines()[0])
    assert start["event"] == "start" and start["overrides"] == parse_overrides(texts)
    expected = load_scenario(str(SHORT), overrides=parse_overrides(texts))
    assert expected.noise.radar_std_m == 4.5 and [f.at_s for f in expected.faults] == [4.0, 8.0]
    assert record_from_log(ln.out).scenario == expected  # `report` rebuilds the flight that was flown
    ln.assert_all_gone()


# --------------------------------------------------------------------------- input checks at the edge


def _deep_toml(depth: int) -> str:
    return "[" * depth + "]" * depth


@pytest.fixture
def edge_files(tmp_path: Path) -> dict[str, Path]:
    """Files a user might hand the command by mistake (or on purpose): a FIFO, /dev/zero, nonsense."""
    fifo = tmp_path / "fifo.json5"
    os.mkfifo(fifo)
    bad = tmp_path / "bad.json5"
    bad.write_text('{ mode: "peer", listen: { endpoints: [ }')
    wrong = tmp_path / "wrong.json5"
    wrong.write_text('{ mode: "nonsense" }')
    deep = tmp_path / "deep.toml"
    deep.write_text(scenario_text("paper")[0] + f"\nextra = {_deep_toml(50_000)}\n")
    fifo_toml = tmp_path / "fifo.toml"
    os.mkfifo(fifo_toml)
    big = tmp_path / "big.toml"
    big.write_bytes(b"# " + b"x" * (MAX_CONFIG_BYTES + 1) + b"\n")
    return {"fifo": fifo, "zero": Path("/dev/zero"), "bad": bad, "wrong": wrong, "deep": deep} | {
        "fifo_toml": fifo_toml,
        "big": big,
    }


EDGE_INPUTS = [
    # (argv, with {name} a file of edge_files; what the one line must start with; what it must say)
    (["run", "--set", "control.horizon=600"], "packaged:paper (override): control.horizon: ", "[1, 500]"),
    (["simulate", "--set", "control.horizon=501"], "packaged:paper (override): control.horizon: ", "[1, 500]"),
    (["run", "--set", "ts_s=0.0004"], "packaged:paper (override): ts_s: ", "rounds to a tick of 0 ms"),
    (["simulate", "--set", "ts_s=0.0004"], "packaged:paper (override): ts_s: ", "rounds to a tick of 0 ms"),
    (["run", "{deep}"], "{deep}: toml: ", "nested too deeply"),
    (["simulate", "{deep}"], "{deep}: toml: ", "nested too deeply"),
    (["run", "--set", f"faults={_deep_toml(50_000)}"], "--set: faults: ", "nested too deeply"),
    (["simulate", "{fifo_toml}"], "{fifo_toml}: file: ", "is a FIFO, not a regular file"),
    (["run", "{big}"], "{big}: file: ", f"larger than {MAX_CONFIG_BYTES} bytes"),
    (["run", "--gcs", "udp:host.invalid:14550"], "sitl-formation run: --gcs: host 'host.invalid' ", "not resolve"),
    (["run", "--gcs", " udp:127.0.0.1:14550"], "sitl-formation run: --gcs ' udp:127.0.0.1:14550': ", "a space"),
    (["run", "--gcs", "udp: 127.0.0.1:14550"], "sitl-formation run: --gcs 'udp: 127.0.0.1:14550': ", "a space"),
    (["run", "--gcs-per-vehicle", "65530"], "sitl-formation run: --gcs-per-vehicle 65530: ", "within 1024..65535"),
    (["run", "--gcs-per-vehicle", "80"], "sitl-formation run: --gcs-per-vehicle 80: ", "within 1024..65535"),
    (["run", "--zenoh-config", "{fifo}"], "sitl-formation run: --zenoh-config: {fifo}: ", "is a FIFO"),
    (["run", "--zenoh-config", "{zero}"], "sitl-formation run: --zenoh-config: /dev/zero: ", "a character device"),
    (["run", "--zenoh-config", "{bad}"], "sitl-formation run: --zenoh-config: {bad}: ", "not a valid Zenoh config"),
    (["run", "--zenoh-config", "{wrong}"], "sitl-formation run: --zenoh-config: {wrong}: ", "unknown variant"),
    (["link", "kill", "--zenoh-config", "{fifo}"], "sitl-formation link: --zenoh-config: {fifo}: ", "is a FIFO"),
    (["monitor", "--zenoh-config", "{zero}"], "sitl-formation monitor: --zenoh-config: /dev/zero: ", "device"),
    (["run", "--ready-timeout", "nan"], "sitl-formation run: --ready-timeout: ", "got nan"),
    (["run", "--ready-timeout", "-1"], "sitl-formation run: --ready-timeout: ", "got -1.0"),
    (["run", "--ready-timeout", "0"], "sitl-formation run: --ready-timeout: ", "got 0.0"),
    (["run", "--ready-timeout", "inf"], "sitl-formation run: --ready-timeout: ", "got inf"),
]


@pytest.mark.timeout(60)  # a FIFO read would hang: fail, never wait for the suite's timeout
@pytest.mark.parametrize(("argv", "start", "says"), EDGE_INPUTS, ids=[" ".join(e[0]) for e in EDGE_INPUTS])
def test_each_bad_input_at_the_edge_is_one_line_naming_it_and_exit_2(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    edge_files: dict[str, Path],
    argv: list[str],
    start: str,
    says: str,
) -> None:
    names = {k: str(v) for k, v in edge_files.items()}
    out = tmp_path / "out"
    argv = [a.format(**names) for a in argv]
    tail = ["--no-progress", "--out", str(out)] if argv[0] in ("run", "simulate") else []
    assert main([*argv, *tail]) == 2
    captured = capsys.readouterr()
    lines = captured.err.splitlines()
    assert len(lines) == 1 and captured.out == "", captured.err
    assert lines[0].startswith(start.format(**names)) and says in lines[0], lines[0]
    assert not out.exists() and not (tmp_path / "runs").exists()  # nothing started, nothing written
    assert "Traceback" not in captured.err


def test_the_scenario_refuses_a_horizon_the_codec_cannot_carry() -> None:
    """One bound, the codec's: the longest horizon passes, one more does not, and a plan of it is encoded."""
    from sitl_formation.errors import ScenarioError
    from sitl_formation.limits import PLAN_INPUTS_MAX
    from sitl_formation.messages.codec import Encoder
    from sitl_formation.messages.plan import N_MAX
    from sitl_formation.messages.types import PeerReport

    assert N_MAX == PLAN_INPUTS_MAX
    sc = load_scenario("paper", overrides={"control.horizon": PLAN_INPUTS_MAX})
    assert sc.control.horizon == PLAN_INPUTS_MAX
    report = PeerReport.make(1, 0, [20.0, 0.0, 0.0, 0.0], [[0.0, 0.0]] * sc.control.horizon)
    assert Encoder(1).report(report)
    with pytest.raises(ScenarioError, match=r"control.horizon: must be in \[1, 500\], got 501"):
        load_scenario("paper", overrides={"control.horizon": PLAN_INPUTS_MAX + 1})


@pytest.mark.parametrize(
    "argv",
    [
        ["simulate", "--duration", "2"],
        ["compare", "--seeds", "1", "--duration", "34"],
        ["sweep", "paper", "noise.radar_std_m", "5", "--seeds", "1", "--duration", "34"],
    ],
    ids=["simulate", "compare", "sweep"],
)
def test_an_output_folder_that_cannot_be_made_is_refused_before_anything_flies(
    argv: list[str], tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    (tmp_path / "afile").write_text("")
    out = tmp_path / "afile" / "results"  # under a regular file: no folder can be made there
    assert main([*argv, "--no-progress", "--out", str(out)]) == 2
    captured = capsys.readouterr()
    assert captured.out == ""  # nothing flown, nothing printed
    assert captured.err == f"sitl-formation {argv[0]}: --out {out}: cannot write the results there (Not a directory)\n"


# --------------------------------------------------------------------------- a flight over several hosts: bad input

KEY = "ab" * 32


@pytest.mark.parametrize(
    ("argv", "key", "problem"),
    [
        (["run", "--vehicles", "1", "--transport", "udp"], KEY, "the UDP transport stays on one host"),
        (["run", "--vehicles", "1"], KEY, "reach the flight through a Zenoh router: give --router-listen"),
        (["run", "--vehicles", "1", "--router-listen", "tcp/10.0.0.1:7447"], None, "set $SITL_FORMATION_KEY"),
        (["run", "--vehicles", "1-4", "--router-listen", "tcp/10.0.0.1:7447"], KEY, "no vehicle with sysid 4"),
        (["run", "--vehicles", "1,x", "--router", "tcp/h:1"], KEY, "'x' is not a sysid or a range A-B"),
        (["run", "--vehicles", "3-2", "--router", "tcp/h:1"], KEY, "the range '3-2' is empty"),
        (["run", "--vehicles", "1", "--router", "tcp/h:0"], KEY, "--router 'tcp/h:0': cannot connect to port 0"),
        (["run", "--router-listen", "10.0.0.1:7447"], KEY, "--router-listen '10.0.0.1:7447': no protocol/address"),
        (["run", "--router", "tcp/h:1", "--zenoh-topology", "mesh"], KEY, "not with --zenoh-topology mesh"),
        (["join", "tcp/h:7447", "--run-id", "r1", "--vehicles", "2"], None, "set $SITL_FORMATION_KEY"),
        (["join", "h:7447", "--run-id", "r1", "--vehicles", "2"], KEY, "ENDPOINT 'h:7447': no protocol/address"),
        (["join", "tcp/h:7447", "--run-id", "r1", "--vehicles", "9"], KEY, "no vehicle with sysid 9"),
        (["join", "tcp/h:7447", "--run-id", "a/b", "--vehicles", "2"], KEY, "run id"),
        (["join", "tcp/h:7447", "--run-id", "r1", "--vehicles", "2", "--ready-timeout", "0"], KEY, "--ready-timeout"),
        (["router", "tcp/h"], KEY, "ENDPOINT 'tcp/h': no port"),
        (["router", "tcp/127.0.0.1:7447", "--zenoh-config", "/no/such.json5"], KEY, "/no/such.json5"),
        (
            [
                "run",
                "--router-listen",
                "tcp/10.0.0.1:7447",
                "--zenoh-config",
                str(ROOT / "examples/zenoh/usrpwd-hub/sysid-{sysid}.json5"),
            ],
            KEY,
            "would not follow the zenoh configuration file",
        ),  # fmt: skip
    ],
)
def test_a_flight_over_hosts_refuses_bad_input_by_name(
    capsys: pytest.CaptureFixture[str], monkeypatch: pytest.MonkeyPatch, argv: list[str], key: str | None, problem: str
) -> None:
    if key is None:
        monkeypatch.delenv("SITL_FORMATION_KEY", raising=False)
    else:
        monkeypatch.setenv("SITL_FORMATION_KEY", key)
    assert main(argv) == 2
    err = capsys.readouterr().err
    assert problem in err and err.count("\n") == 1, err


def test_vehicle_lists_read_as_they_are_written() -> None:
    from sitl_formation.launch.launcher import format_sysids, parse_vehicles

    assert parse_vehicles("26-28,2, 4", range(1, 51)) == (2, 4, 26, 27, 28)
    assert parse_vehicles("5", [5]) == (5,)
    for ids in ([1], [2, 3], [1, 2, 3, 5, 7, 8, 9, 20]):
        assert parse_vehicles(format_sysids(ids), range(1, 30)) == tuple(ids)
    assert format_sysids([9, 1, 2, 3, 5, 7, 8]) == "1-3,5,7-9"
