"""The paper's Table I from flight summaries, the one naming of vehicles, and the entry to the figures.

Table I compares a communication-based flight (the link kept for the whole
flight) with a sensor-based one (the scenario's link failure) flown with the same
seed: the ratio, sensor over communication, of the fleet's total closed-loop cost
and of its total solver time. A flight gets a Table I only if a link failed (was
killed) before its end (:func:`table1_unavailable` says why not). Over several
seeds each ratio, a ratio of positive quantities, is given as a geometric mean
with the exp of a 95 % Student-t interval on its logarithm, which is positive
and never crosses zero. The paper's values are 1.0328 and 1.1297.

Formatting functions are pure (``format_*``); figure writers take a record and a
folder and import matplotlib only when called (:mod:`sitl_formation.analysis.figures`).
"""

from __future__ import annotations

import math
from collections.abc import Iterable, Sequence
from typing import TYPE_CHECKING, Any

import numpy as np

if TYPE_CHECKING:
    from sitl_formation.config.scenario import Scenario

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


RATIO_METHOD = "log-t"
RATIO_METHOD_TEXT = (
    "geometric mean over seeds, 95 % interval = exp of a Student-t interval on the log of the per-seed ratios"
)


def ratio_stats(values: Sequence[float]) -> dict[str, Any]:
    """Geometric mean and 95 % interval of per-seed ratios of positive quantities (interval None for one seed).

    With ``l_i = log r_i`` (n seeds), mean ``m`` and sample standard deviation ``s``: ``mean = exp(m)``,
    ``[ci95_low, ci95_high] = exp(m -+ t_{0.975, n-1} s / sqrt(n))``, positive whatever the spread.
    ``method`` names this (:data:`RATIO_METHOD`); ``arithmetic_mean`` is the plain mean, for reference.
    ValueError on an empty list or a ratio that is not positive and finite.
    """
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        raise ValueError("ratio_stats: no ratios")
    if not np.all(np.isfinite(a)) or np.any(a <= 0.0):
        raise ValueError(f"ratio_stats: ratios must be positive and finite, got {[float(v) for v in a]}")
    logs = np.log(a)
    m = float(np.mean(logs))
    lo: float | None
    hi: float | None
    if a.size < 2:
        lo = hi = None
    else:
        from scipy.stats import t as student_t

        half = float(student_t.ppf(0.975, a.size - 1) * np.std(logs, ddof=1) / math.sqrt(a.size))
        lo, hi = math.exp(m - half), math.exp(m + half)
    return {
        "mean": math.exp(m),
        "ci95_low": lo,
        "ci95_high": hi,
        "per_seed": [float(v) for v in a],
        "method": RATIO_METHOD if a.size > 1 else "one seed",
        "arithmetic_mean": float(np.mean(a)),
    }


def table1_unavailable(scenario: Scenario, end_s: float, link_events: Iterable[tuple[float, str]] = ()) -> str | None:
    """Why a flight of ``scenario`` that ended at ``end_s`` gets no Table I; None when it gets one.

    Table I needs a link failure before the end: a kill (soft or hard, of any link) from the scenario's
    faults or from ``link_events`` (``(t_s, action)``: the commands given at run time). Without one
    the "sensor-based" flight was communication-based too, and its ratio to its twin would mean nothing.
    """
    events = [(f.at_s, f.action) for f in scenario.faults] + [(float(t), str(a)) for t, a in link_events]
    kills = sorted(t for t, a in events if a.startswith("kill"))
    if any(t < end_s for t in kills):
        return None
    if kills:
        return (
            f"no Table I: the flight ends at {end_s:.1f} s, before its first link failure (kill at "
            f"{kills[0]:.1f} s), so it has no sensor-based part to compare with its communication-based twin"
        )
    if events:
        return (
            "no Table I: no link is killed during the flight (only degraded or restored), so it has no "
            "sensor-based part to compare with its communication-based twin"
        )
    return (
        "no Table I: the scenario has no link failure (no kill in [[faults]]), so the flight has no "
        "sensor-based part to compare with its communication-based twin"
    )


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
                "comm": {
                    "total_cost": c["total_cost"],
                    "total_solve_time_s": c["total_solve_time_s"],
                    "total_iterations": c["total_iterations"],
                },
                "sensor": {
                    "total_cost": s["total_cost"],
                    "total_solve_time_s": s["total_solve_time_s"],
                    "total_iterations": s["total_iterations"],
                },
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
    interval = f"{RATIO_METHOD_TEXT}; shown as geometric mean [low, high]" if k > 1 else "one seed"
    lines = [
        f"# Table I: the performance comparison ({t['scenario']}, solver {t['solver']}, "
        f"{k} seed{'s' if k != 1 else ''}: {', '.join(str(s) for s in t['seeds'])})",
        "",
        f"Ratios sensor-based / communication-based ({interval}); the paper's values beside.",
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
