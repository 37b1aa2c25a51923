"""Sweeps beyond the paper: Table I and the formation errors as one scenario field takes several values.

A sweep names a scenario, one field as ``--set`` spells it (``noise.radar_std_m``,
``faults[0].at_s``, ``formation.wingmen``, ``estimation.link_timeout_s``) and its
values (TOML values, as ``--set`` reads them). A ``[*]`` in the field stands for
every element of that array that has the rest of the path:
``vehicles[*].start.radius_m`` sets the start radius of every wingman that starts
at random. Every value's scenario is loaded and checked before anything flies
(a bad field or value is one line naming it), then each is flown as ``compare``
flies it (:func:`~sitl_formation.analysis.experiment.fly_seeds`: every seed
sensor-based and as its communication-based twin, every solver call replayed for
the time ratio) and gives one row: the Table I ratios (whole flight, from the
failure on, the join-up's share, the replayed time and iteration ratios) and the
formation errors of the worst wingman (its RMS over ``t >= join_up_s`` in the
sensor-based flight, in its radar mode, and in the twin), each with its 95 %
interval over seeds. :func:`format_sweep` is the Markdown, :func:`write_sweep`
writes it with the JSON and the figure.

It imports the analysis modules above the simulator, the scenario loader and the figures' helpers; never a
transport, a process host or the command line.
"""

from __future__ import annotations

import json
import re
import tomllib
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from sitl_formation.analysis.experiment import Progress, file_faults, fly_seeds
from sitl_formation.analysis.metrics import JOIN_UP_S, JOIN_UP_TOL_M
from sitl_formation.analysis.replay import DEFAULT_REPEATS
from sitl_formation.analysis.report import PAPER_COST_RATIO, PAPER_TIME_RATIO, mean_stats, table1, table1_unavailable
from sitl_formation.config.load import load_scenario, parse_override, scenario_text
from sitl_formation.config.scenario import Scenario
from sitl_formation.errors import ScenarioError

SWEEP_MD, SWEEP_JSON, SWEEP_FIG = "sweep.md", "sweep.json", "sweep.png"
RESERVED = frozenset({"seed", "duration_s"})
"""Fields a sweep does not take: the seeds are its own (``--seeds``), the duration is ``--duration``."""
_WILD = "[*]"


@dataclass(frozen=True)
class SweepPlan:
    """What a sweep flies: the field as given, the keys it sets, and each value with its scenario."""

    source: str
    field: str
    keys: tuple[str, ...]
    values: tuple[object, ...]
    scenarios: tuple[Scenario, ...]


def parse_value(text: str) -> object:
    """A value as ``--set`` reads it: a TOML value (``5``, ``2.5``, ``[1, 2]``, ``"vee"``), else the text."""
    return parse_override(f"v={text}")[1]


def expand_field(document: Mapping[str, Any], field: str, source: str) -> tuple[str, ...]:
    """The keys ``field`` stands for: itself, or with its one ``[*]`` replaced by the index of every element
    of that array that has the rest of the path (ScenarioError naming the field if none has)."""
    if field.count(_WILD) == 0:
        return (field,)
    if field.count(_WILD) > 1:
        raise ScenarioError(source, field, "at most one [*] in a sweep's field")
    head, tail = field.split(_WILD)
    node: object = document
    for part in head.split("."):
        node = node.get(part) if isinstance(node, Mapping) else None
    if not isinstance(node, list):
        raise ScenarioError(source, field, f"{head} is not an array of the scenario, so [*] has nothing to stand for")
    rest = [p for p in re.split(r"[.\[\]]", tail) if p]
    keys = []
    for i, element in enumerate(node):
        sub: object = element
        for part in rest:
            if isinstance(sub, Mapping):
                sub = sub.get(part)
            elif isinstance(sub, list) and part.isdigit() and int(part) < len(sub):
                sub = sub[int(part)]
            else:
                sub = None
        if sub is not None:
            keys.append(f"{head}[{i}]{tail}")
    if not keys:
        raise ScenarioError(source, field, f"no element of {head} has {tail.lstrip('.')}")
    return tuple(keys)


def plan_sweep(
    scenario: str, field: str, value_texts: Sequence[str], overrides: Mapping[str, object] | None = None
) -> SweepPlan:
    """Load and check the scenario of every value (``overrides`` first: the command line's ``--set``,
    ``--duration``); ScenarioError, one line naming the field or the value, for anything that would not fly
    or would have no Table I."""
    text, source = scenario_text(scenario)
    if field.strip() != field or not field:
        raise ScenarioError(source, repr(field), "a sweep's field is a key path like noise.radar_std_m")
    if field in RESERVED:
        raise ScenarioError(source, field, "not a field to sweep: the seeds are --seeds, the duration --duration")
    if not value_texts:
        raise ScenarioError(source, field, "give at least one value to sweep")
    values = [parse_value(v) for v in value_texts]
    seen: list[object] = []
    for raw, v in zip(value_texts, values, strict=True):
        if v in seen:
            raise ScenarioError(source, field, f"the value {raw} is given twice")
        seen.append(v)
    try:
        document = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(source, "toml", str(e)) from None
    keys = expand_field(document, field, source)
    base = dict(overrides or {})
    scenarios = []
    for raw, v in zip(value_texts, values, strict=True):
        overrides = {**base, **{k: v for k in keys}}
        sc = load_scenario(scenario, overrides=overrides)
        reason = table1_unavailable(sc, sc.duration_s, file_faults(text, source, overrides))
        if reason is not None:
            raise ScenarioError(f"{source} (override)", field, f"with {raw}: {reason}")
        scenarios.append(sc)
    return SweepPlan(source, field, keys, tuple(values), tuple(scenarios))


def default_folder(plan: SweepPlan) -> Path:
    """``runs/sweep-SCENARIO-FIELD``, the field's brackets and other signs made underscores."""
    return Path("runs") / f"sweep-{plan.scenarios[0].name}-{re.sub(r'[^A-Za-z0-9_.-]+', '_', plan.field)}"


def _worst(summary: Mapping[str, Any], mode: str | None) -> float | None:
    """The largest formation-error RMS over the wingmen of a flight (in ``mode`` only, or overall)."""
    vals = [
        v["formation_error_rms_m"] if mode is None else v["formation_error_rms_by_mode_m"][mode]
        for v in summary["vehicles"]
        if v["role"] == "wingman"
    ]
    known = [float(x) for x in vals if x is not None]
    return max(known) if known else None


def _stats_or_none(values: Sequence[float | None]) -> dict[str, Any] | None:
    known = [v for v in values if v is not None]
    return mean_stats(known) if known and len(known) == len(values) else None


def run_sweep(
    plan: SweepPlan,
    seeds: Sequence[int],
    solver: str | None = None,
    progress: Progress | None = None,
    repeats: int = DEFAULT_REPEATS,
) -> dict[str, Any]:
    """Fly the plan: one row per value (module docstring); ``progress(k, n)`` over the whole sweep."""
    rows = []
    for i, (value, sc) in enumerate(zip(plan.values, plan.scenarios, strict=True)):

        def prog(k: int, n: int, base: int = i) -> None:
            if progress is not None:
                progress(base * n + k, len(plan.values) * n)

        main = solver or sc.control.solver
        pairs, replay = fly_seeds(sc, seeds, main, prog, timing_solvers=(main,), repeats=repeats)
        rows.append(
            {
                "value": value,
                "table1": table1(pairs, replay),
                "formation_error_rms_m": {
                    "sensor": _stats_or_none([_worst(s, None) for _, s in pairs]),
                    "sensor_radar": _stats_or_none([_worst(s, "radar") for _, s in pairs]),
                    "comm": _stats_or_none([_worst(c, None) for c, _ in pairs]),
                },
            }
        )
    first = plan.scenarios[0]
    return {
        "scenario": first.name,
        "field": plan.field,
        "keys": list(plan.keys),
        "values": list(plan.values),
        "seeds": [int(s) for s in seeds],
        "solver": solver or first.control.solver,
        "repeats": repeats,
        "paper": {"cost_ratio": PAPER_COST_RATIO, "time_ratio": PAPER_TIME_RATIO},
        "rows": rows,
    }


def _cell(r: Mapping[str, Any] | None, fmt: str = "{:.4f}", scale: float = 1.0) -> str:
    if r is None:
        return "-"
    mean = fmt.format(scale * r["mean"])
    if r["ci95_low"] is None:
        return mean
    return f"{mean} [{fmt.format(scale * r['ci95_low'])}, {fmt.format(scale * r['ci95_high'])}]"


def _value_text(v: object) -> str:
    return json.dumps(v) if not isinstance(v, str) else v


def format_sweep(t: Mapping[str, Any]) -> str:
    """The sweep as Markdown: one row per value."""
    k = len(t["seeds"])
    solver = t["solver"]
    lines = [
        f"# Sweep of {t['field']} ({t['scenario']}, solver {solver}, {k} seed{'s' if k != 1 else ''}: "
        f"{', '.join(str(s) for s in t['seeds'])})",
        "",
        f"Sets {', '.join(t['keys'])}. Ratios sensor-based / communication-based as in Table I (geometric mean "
        "[95 % interval] over seeds); shares and formation errors: mean [95 % Student-t interval] over seeds. "
        f"The paper: cost ratio {t['paper']['cost_ratio']}, time ratio {t['paper']['time_ratio']}.",
        "",
        f"| {t['field']} | cost ratio | from the failure on | join-up's share of the cost, comm (%) "
        "| time ratio (replayed) | iterations ratio | worst wingman RMS, sensor-based (m) | in radar mode (m) | communication-based (m) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for row in t["rows"]:
        t1 = row["table1"]
        rep = (t1.get("time_ratio_replay") or {}).get("solvers", {}).get(solver)
        join = t1.get("join_up")
        fe = row["formation_error_rms_m"]
        cells = [
            _value_text(row["value"]),
            _cell(t1["cost_ratio"]),
            _cell(t1.get("cost_ratio_from_failure")),
            _cell(join["share_comm"], "{:.1f}", 100.0) if join else "-",
            _cell(rep["time_ratio"]) if rep else "-",
            _cell(rep["iterations_ratio"] if rep else t1["iterations_ratio"]),
            _cell(fe["sensor"], "{:.2f}"),
            _cell(fe["sensor_radar"], "{:.2f}"),
            _cell(fe["comm"], "{:.2f}"),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    timing = (
        f"The time ratio replays every solver call of both flights in one process, alternately, best of "
        f"{t['repeats']} (as `compare` does)."
        if t["repeats"]
        else "No replayed timing (--repeats 0): no time ratio."
    )
    lines += [
        "",
        f"The join-up ends at the first tick at which every wingman is within {JOIN_UP_TOL_M:g} m of its slot; "
        f"formation errors are over t >= {JOIN_UP_S:g} s. {timing}",
        "",
    ]
    return "\n".join(lines)


def write_sweep_figure(t: Mapping[str, Any], path: Path) -> Path:
    """The sweep's figure: the cost ratios, the time and iteration ratios, and the worst wingman's formation
    error, against the field's values (one tick each, in the order given), with 95 % intervals as bars."""
    from sitl_formation.analysis.figures import _plt, _save

    plt = _plt()
    from matplotlib import ticker

    rows = t["rows"]
    x = list(range(len(rows)))
    solver = t["solver"]
    fig, axes = plt.subplots(3, 1, figsize=(7.5, 9.0), sharex=True, constrained_layout=True)

    def series(ax: Any, stats: Sequence[Mapping[str, Any] | None], label: str, offset: float, marker: str) -> None:
        """One line of means with their intervals as bars (drawn from 0 up: ratios and errors are positive)."""
        pts = [(xi + offset, s) for xi, s in zip(x, stats, strict=True) if s is not None]
        if not pts:
            return
        ys = [p[1]["mean"] for p in pts]
        lows = [max(p[1]["ci95_low"], 0.0) if p[1]["ci95_low"] is not None else p[1]["mean"] for p in pts]
        highs = [p[1]["ci95_high"] if p[1]["ci95_high"] is not None else p[1]["mean"] for p in pts]
        err = [[y - lo for y, lo in zip(ys, lows, strict=True)], [hi - y for y, hi in zip(ys, highs, strict=True)]]
        ax.errorbar([p[0] for p in pts], ys, yerr=err, marker=marker, capsize=3, lw=1.2, label=label)

    t1s = [r["table1"] for r in rows]
    ax = axes[0]
    series(ax, [a["cost_ratio"] for a in t1s], "total cost, whole flight", -0.04, "o")
    series(ax, [a.get("cost_ratio_from_failure") for a in t1s], "total cost from the failure on", 0.04, "s")
    ax.axhline(t["paper"]["cost_ratio"], color="k", ls="--", lw=1, label=f"paper {t['paper']['cost_ratio']}")
    ax.set_yscale("log")  # ratios: their intervals are symmetric in the log
    ax.set_ylabel("sensor / comm")
    ax.set_title(f"{t['scenario']}: sweep of {t['field']} ({len(t['seeds'])} seeds, solver {solver})")
    ax.legend(fontsize=8)
    ax = axes[1]
    reps = [(a.get("time_ratio_replay") or {}).get("solvers", {}).get(solver) for a in t1s]
    series(ax, [r["time_ratio"] if r else None for r in reps], "computation time (replayed)", -0.04, "o")
    series(
        ax,
        [r["iterations_ratio"] if r else a["iterations_ratio"] for r, a in zip(reps, t1s, strict=True)],
        "solver iterations",
        0.08,
        "s",
    )
    ax.axhline(t["paper"]["time_ratio"], color="k", ls="--", lw=1, label=f"paper {t['paper']['time_ratio']}")
    ax.set_yscale("log")
    plain = ticker.FuncFormatter(lambda y, _: f"{y:g}")  # 1.06, not 1.06 x 10^0, on a narrow log axis
    ax.yaxis.set_major_formatter(plain)
    ax.yaxis.set_minor_formatter(plain)
    ax.set_ylabel("sensor / comm")
    ax.legend(fontsize=8)
    ax = axes[2]
    fe = [r["formation_error_rms_m"] for r in rows]
    series(ax, [f["sensor"] for f in fe], "sensor-based flight", -0.05, "o")
    series(ax, [f["sensor_radar"] for f in fe], "sensor-based, in radar mode", 0.0, "^")
    series(ax, [f["comm"] for f in fe], "communication-based", 0.05, "s")
    ax.set_ylabel("worst wingman RMS (m)")
    if not ax.get_legend_handles_labels()[0]:
        ax.text(
            0.5,
            0.5,
            f"no formation errors: no flight reaches t = {JOIN_UP_S:g} s",
            transform=ax.transAxes,
            ha="center",
            va="center",
        )
    ax.set_xlabel(t["field"])
    ax.set_xticks(x, [_value_text(r["value"]) for r in rows])
    ax.set_xlim(-0.5, len(rows) - 0.5)
    ax.set_ylim(bottom=0.0)
    if ax.get_legend_handles_labels()[0]:
        ax.legend(fontsize=8)
    return _save(fig, path)


def write_sweep(t: Mapping[str, Any], out: Path, figure: bool = True) -> list[Path]:
    """Write sweep.md, sweep.json and (unless ``figure`` is False) sweep.png into ``out``."""
    out.mkdir(parents=True, exist_ok=True)
    md, js = out / SWEEP_MD, out / SWEEP_JSON
    md.write_text(format_sweep(t))
    js.write_text(json.dumps(t, indent=2) + "\n")
    written = [md, js]
    if figure:
        written.append(write_sweep_figure(t, out / SWEEP_FIG))
    else:
        (out / SWEEP_FIG).unlink(missing_ok=True)
    return written
