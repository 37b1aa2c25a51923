"""The paper's Table I from flight summaries, the one naming of vehicles, and the entry to the figures.

Table I compares a communication-based flight (the link kept for the whole
flight) with a sensor-based one (the scenario's link failure) flown with the same
seed: the ratio, sensor over communication, of the fleet's total closed-loop cost
and of its total solver time. A flight gets a Table I only if a link failed (was
killed) before its end (:func:`table1_unavailable` says why not). Over several
seeds each ratio, a ratio of positive quantities, is given as a geometric mean
with the exp of a 95 % Student-t interval on its logarithm, which is positive
and never crosses zero. The paper's values are 1.0328 and 1.1297.

The table says what the ratio is made of: the cost ratio over the whole flight
and from the failure on (the twin split at the sensor-based flight's first
kill), and the share of each flight's cost that the join-up takes (its end is
defined in :mod:`sitl_formation.analysis.metrics`); shares are fractions, given
as an arithmetic mean with a 95 % Student-t interval. The computation-time ratio
of a flight's own solver clocks is machine noise at a fraction of a millisecond a
solve; a Table I given the replayed timing (:mod:`sitl_formation.analysis.replay`)
shows that one, per solver, beside the iteration ratio.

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


def _t_half_width(a: np.ndarray) -> float | None:
    """Half the width of the 95 % Student-t interval of the mean of ``a`` (n >= 2), None for one value:
    ``t_{0.975, n-1} s / sqrt(n)``."""
    if a.size < 2:
        return None
    from scipy.stats import t as student_t

    return float(student_t.ppf(0.975, a.size - 1) * np.std(a, ddof=1) / math.sqrt(a.size))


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
    half = _t_half_width(logs)
    lo, hi = (None, None) if half is None else (math.exp(m - half), math.exp(m + half))
    return {
        "mean": math.exp(m),
        "ci95_low": lo,
        "ci95_high": hi,
        "per_seed": [float(v) for v in a],
        "method": RATIO_METHOD if a.size > 1 else "one seed",
        "arithmetic_mean": float(np.mean(a)),
    }


def mean_stats(values: Sequence[float]) -> dict[str, Any]:
    """Arithmetic mean and 95 % Student-t interval of per-seed values (interval None for one seed).

    For quantities that may be zero or of either sign (a share, a formation error), where the
    log-t interval of :func:`ratio_stats` does not apply. ValueError on an empty list or a value
    that is not finite.
    """
    a = np.asarray(values, dtype=float)
    if a.size == 0:
        raise ValueError("mean_stats: no values")
    if not np.all(np.isfinite(a)):
        raise ValueError(f"mean_stats: values must be finite, got {[float(v) for v in a]}")
    m = float(np.mean(a))
    half = _t_half_width(a)
    lo, hi = (None, None) if half is None else (m - half, m + half)
    return {"mean": m, "ci95_low": lo, "ci95_high": hi, "per_seed": [float(v) for v in a]}


def _phases(summary: dict[str, Any]) -> dict[str, Any] | None:
    out: dict[str, Any] | None = summary.get("cost_phases")
    return out


def _from_failure_ratios(pairs: Sequence[tuple[dict[str, Any], dict[str, Any]]]) -> list[float] | None:
    """Per seed, sensor over twin cost from the failure on; None unless every twin was split at its flight's
    failure (a twin summarized on its own has no failure to split at)."""
    out = []
    for c, s in pairs:
        pc, ps = _phases(c), _phases(s)
        if pc is None or ps is None or ps["failure_s"] is None or pc["failure_s"] != ps["failure_s"]:
            return None
        if not pc["cost_from_failure"] > 0.0:
            return None
        out.append(ps["cost_from_failure"] / pc["cost_from_failure"])
    return out


def _join_up(pairs: Sequence[tuple[dict[str, Any], dict[str, Any]]]) -> dict[str, Any] | None:
    """The join-up's end (s, the twin's; None where it never joined) and its share of each flight's cost."""
    comm = [p for c, _ in pairs if (p := _phases(c)) is not None]
    sensor = [p for _, s in pairs if (p := _phases(s)) is not None]
    if len(comm) != len(pairs) or len(sensor) != len(pairs):
        return None
    ends: list[float | None] = [p["join_up_end_s"] for p in comm]
    known = [e for e in ends if e is not None]
    return {
        "tol_m": comm[0]["join_up_tol_m"],
        "end_s": ends,
        "end_s_max": max(known) if len(known) == len(ends) else None,
        "share_comm": _share_stats([p["join_up_cost"] / p["total_cost"] for p in comm]),
        "share_sensor": _share_stats([p["join_up_cost"] / p["total_cost"] for p in sensor]),
    }


def _share_stats(shares: Sequence[float]) -> dict[str, Any]:
    """:func:`mean_stats` of fractions, the interval clipped to [0, 1] (a share is never outside it)."""
    out = mean_stats(shares)
    if out["ci95_low"] is not None:
        out["ci95_low"], out["ci95_high"] = max(out["ci95_low"], 0.0), min(out["ci95_high"], 1.0)
    return out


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


def table1(
    pairs: Sequence[tuple[dict[str, Any], dict[str, Any]]], replay: dict[str, Any] | None = None
) -> dict[str, Any]:
    """Table I from (communication-based, sensor-based) summary pairs, one pair per seed.

    ``replay``: the replayed timing per solver (:func:`sitl_formation.analysis.replay.replay_table`), kept
    as ``time_ratio_replay``; the flights' own ``time_ratio`` stays beside it.
    """
    if not pairs:
        raise ValueError("table1 needs at least one (comm, sensor) pair")
    from_failure = _from_failure_ratios(pairs)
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
        "cost_ratio_from_failure": None if from_failure is None else ratio_stats(from_failure),
        "failure_s": (_phases(pairs[0][1]) or {}).get("failure_s"),
        "join_up": _join_up(pairs),
        "time_ratio_replay": replay,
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


def _fmt_share(r: dict[str, Any]) -> str:
    if r["ci95_low"] is None:
        return f"{100 * r['mean']:.1f} %"
    return f"{100 * r['mean']:.1f} % [{100 * r['ci95_low']:.1f}, {100 * r['ci95_high']:.1f}]"


def _join_up_rows(t: dict[str, Any]) -> tuple[list[str], list[str]]:
    """The table's join-up row and the note that defines it."""
    j = t.get("join_up")
    if j is None:
        return [], []
    end = "never joined" if j["end_s_max"] is None else f"t < {j['end_s_max']:.1f} s at the latest"
    shares = f"{_fmt_share(j['share_comm'])} | {_fmt_share(j['share_sensor'])}"
    row = f"| Join-up's share of the total cost ({end}) | {shares} | - |"
    note = (
        f"The join-up ends at the first tick at which every wingman is within {j['tol_m']:g} m of its slot "
        "(true states); its share is the fleet's cost before that tick over the flight's total (mean over seeds "
        "[95 % Student-t interval, clipped to 0-100 %]). The flights are the same until the failure, so a "
        "join-up that is over by then costs both the same and weighs the whole-flight ratio toward 1 by its share."
    )
    return [row], [note]


def _timing_rows(t: dict[str, Any]) -> tuple[list[str], list[str]]:
    """The computation-time rows (replayed per solver, if measured; the flights' own clocks) and their note."""
    paper = t["paper"]["time_ratio"]
    rows: list[str] = []
    notes: list[str] = []
    rep = t.get("time_ratio_replay")
    if rep is not None:
        for name, r in rep["solvers"].items():
            bold = "**" if name == t["solver"] else ""
            rows.append(
                f"| {bold}Total computation time{bold} (replayed, solver {name}) | 1 | {_fmt_ratio(r['time_ratio'])} "
                f"| {paper} |"
            )
            rows.append(f"| Solver iterations (solver {name}) | 1 | {_fmt_ratio(r['iterations_ratio'])} | - |")
        notes.append(rep["method"])
    rows.append(
        f"| Total computation time (the flights' own clocks, solver {t['solver']}) | 1 | "
        f"{_fmt_ratio(t['time_ratio'])} | {paper} |"
    )
    if rep is None:
        rows.append(f"| Solver iterations (solver {t['solver']}) | 1 | {_fmt_ratio(t['iterations_ratio'])} | - |")
    notes.append(
        "The flights' own clocks time each solve once, as it is flown, on a shared machine: at a fraction of a "
        "millisecond a solve that ratio is mostly noise (the iteration ratio is its noise-free twin)."
    )
    return rows, notes


def format_table1(t: dict[str, Any]) -> str:
    """Table I as Markdown: the cost ratio over the whole flight and from the failure on, the join-up's share,
    the computation-time ratio (replayed per solver when measured, and the flights' own), the iterations."""
    k = len(t["seeds"])
    interval = f"{RATIO_METHOD_TEXT}; shown as geometric mean [low, high]" if k > 1 else "one seed"
    paper = t["paper"]
    rows = [f"| **Total cost** | 1 | {_fmt_ratio(t['cost_ratio'])} | {paper['cost_ratio']} |"]
    notes: list[str] = []
    ff = t.get("cost_ratio_from_failure")
    if ff is not None:
        rows.append(f"| Total cost from the failure on (t >= {t['failure_s']:.1f} s) | 1 | {_fmt_ratio(ff)} | - |")
    else:
        notes.append(
            "The cost from the failure on needs a twin split at the flight's failure (`sitl-formation compare` "
            "gives it)."
        )
    join_rows, join_notes = _join_up_rows(t)
    time_rows, time_notes = _timing_rows(t)
    lines = [
        f"# Table I: the performance comparison ({t['scenario']}, solver {t['solver']}, "
        f"{k} seed{'s' if k != 1 else ''}: {', '.join(str(s) for s in t['seeds'])})",
        "",
        f"Ratios sensor-based / communication-based ({interval}); the paper's values beside.",
        "",
        "| | Communication-based | Sensor-based | Paper (sensor-based) |",
        "|---|---|---|---|",
        *rows,
        *join_rows,
        *time_rows,
        "",
        f"Wingmen only, total cost: {_fmt_ratio(t['wingmen_cost_ratio'])}. Costs are closed-loop sums of the "
        "stage cost of eq. (3) on true states.",
    ]
    for note in (*join_notes, *time_notes, *notes):
        lines += ["", note]
    return "\n".join(lines) + "\n"
