"""The paper's Table I and Figures 1-3 from flight data.

Table I compares a communication-based flight (the link kept for the whole
flight) with a sensor-based one (the scenario's link failure) flown with the same
seed: the ratio, sensor over communication, of the fleet's total closed-loop cost
and of its total solver time. Over several seeds each ratio is given as a mean
with a 95 % Student-t interval. The paper's values are 1.0328 and 1.1297.

Formatting functions are pure (``format_*``); figure writers take a record and a
folder and import matplotlib only when called.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

PAPER_COST_RATIO = 1.0328
PAPER_TIME_RATIO = 1.1297

FIG1 = "fig1_relative_distance.png"
FIG2 = "fig2_controls_wingman1.png"
FIG3 = "fig3_controls_wingman2.png"


def vehicle_name(sysid: int, role: str) -> str:
    """The one name of a vehicle in every figure, table and text: its role and its MAVLink sysid.

    ``vehicle_name(2, "wingman") == "wingman 2"`` is sysid 2, whatever its place in the formation (the
    paper's "wingman 1" is the first wingman, sysid 2).
    """
    return f"{role} {sysid}"


def ratio_stats(values: Sequence[float]) -> dict[str, Any]:
    """Mean and two-sided 95 % Student-t interval of per-seed ratios (interval None for one seed)."""
    a = np.asarray(values, dtype=float)
    mean = float(np.mean(a))
    if a.size < 2:
        lo = hi = None
    else:
        from scipy.stats import t as student_t

        half = float(student_t.ppf(0.975, a.size - 1) * np.std(a, ddof=1) / math.sqrt(a.size))
        lo, hi = mean - half, mean + half
    return {"mean": mean, "ci95_low": lo, "ci95_high": hi, "per_seed": [float(v) for v in a]}


def table1(pairs: Sequence[tuple[dict[str, Any], dict[str, Any]]]) -> dict[str, Any]:
    """Table I from (communication-based, sensor-based) summary pairs, one pair per seed."""
    if not pairs:
        raise ValueError("table1 needs at least one (comm, sensor) pair")
    cost = [s["total_cost"] / c["total_cost"] for c, s in pairs]
    wing_cost = [_wingmen_cost(s) / _wingmen_cost(c) for c, s in pairs]
    time_ = [s["total_solve_time_s"] / c["total_solve_time_s"] for c, s in pairs]
    iters = [s["total_iterations"] / c["total_iterations"] for c, s in pairs]
    return {
        "scenario": pairs[0][1]["scenario"],
        "solver": pairs[0][1]["solver"],
        "seeds": [s["seed"] for _, s in pairs],
        "cost_ratio": ratio_stats(cost),
        "time_ratio": ratio_stats(time_),
        "wingmen_cost_ratio": ratio_stats(wing_cost),
        "iterations_ratio": ratio_stats(iters),
        "paper": {"cost_ratio": PAPER_COST_RATIO, "time_ratio": PAPER_TIME_RATIO},
        "per_seed": [
            {
                "seed": s["seed"],
                "comm": {"total_cost": c["total_cost"], "total_solve_time_s": c["total_solve_time_s"],
                         "total_iterations": c["total_iterations"]},
                "sensor": {"total_cost": s["total_cost"], "total_solve_time_s": s["total_solve_time_s"],
                           "total_iterations": s["total_iterations"]},
            }
            for c, s in pairs
        ],
    }


def _wingmen_cost(summary: dict[str, Any]) -> float:
    return float(sum(v["total_cost"] for v in summary["vehicles"] if v["role"] == "wingman"))


def _fmt_ratio(r: dict[str, Any]) -> str:
    if r["ci95_low"] is None:
        return f"{r['mean']:.4f}"
    return f"{r['mean']:.4f} [{r['ci95_low']:.4f}, {r['ci95_high']:.4f}]"


def format_table1(t: dict[str, Any]) -> str:
    """Table I as Markdown."""
    k = len(t["seeds"])
    interval = "mean [95 % interval]" if k > 1 else "one seed"
    lines = [
        f"# Table I: the performance comparison ({t['scenario']}, solver {t['solver']}, "
        f"{k} seed{'s' if k != 1 else ''}: {', '.join(str(s) for s in t['seeds'])})",
        "",
        f"Ratios sensor-based / communication-based, {interval}; the paper's values beside.",
        "",
        "| | Communication-based | Sensor-based | Paper (sensor-based) |",
        "|---|---|---|---|",
        f"| **Total cost** | 1 | {_fmt_ratio(t['cost_ratio'])} | {t['paper']['cost_ratio']} |",
        f"| **Total computation time** | 1 | {_fmt_ratio(t['time_ratio'])} | {t['paper']['time_ratio']} |",
        "",
        f"Wingmen only, total cost: {_fmt_ratio(t['wingmen_cost_ratio'])}; "
        f"solver iterations: {_fmt_ratio(t['iterations_ratio'])}.",
        "Costs are closed-loop sums of the stage cost of eq. (3) on true states; computation time is the",
        "solvers' wall time, measured on a shared machine (the iteration ratio is its noise-free twin).",
        "",
    ]
    return "\n".join(lines)


def write_figures(record: Any, out_dir: Path) -> list[Path]:
    """Every figure of a flight record (:func:`sitl_formation.figures.write_all`); returns the files written."""
    from .figures import write_all

    return write_all(record, out_dir)
