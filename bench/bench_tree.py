"""Radar-mode formation error against the formation's size and who follows whom (the ``follows`` tree).

Flies vee-10 and a 5-UAV echelon (vee-10's file with ``formation.pattern = "echelon"``, 4 wingmen) in one
process (``simulate``), once with every wingman following the leader (``formation.follows = "leader"``, the
default) and once with each following the nearest vehicle ahead of it (``"ahead"``), over several seeds.
Every v2v link is killed at 60 s, in the leader's turn; the error is each wingman's RMS distance from its
slot about the true leader while it flies on radar, as in the summary
(``formation_error_rms_by_mode_m.radar``).

``python -m bench.bench_tree [--quick]``: one JSON object per line, per scenario and rule: every wingman's
radar RMS (mean over the seeds, and the worst seed), the worst wingman, and the worst comm-mode RMS.
Quick flies 2 seeds, the full run 5.
"""

from __future__ import annotations

import json
import statistics
import sys
from typing import Any

from sitl_formation.analysis.metrics import summarize
from sitl_formation.brain.warmup import warmup
from sitl_formation.config.load import load_scenario
from sitl_formation.sim.simulate import simulate

CASES: list[tuple[str, str, dict[str, object]]] = [
    # (label, packaged scenario, overrides)
    ("vee-10", "vee-10", {}),
    ("echelon-5", "vee-10", {"formation.pattern": "echelon", "formation.wingmen": 4}),
]
RULES = ("leader", "ahead")


def _errors(name: str, overrides: dict[str, object]) -> tuple[dict[int, float], float]:
    """Each wingman's radar-mode RMS (m) and the worst comm-mode RMS of one flight."""
    s = summarize(simulate(load_scenario(name, overrides=overrides)))
    radar: dict[int, float] = {}
    comm = 0.0
    for v in s["vehicles"]:
        if v["role"] != "wingman":
            continue
        by = v["formation_error_rms_by_mode_m"]
        radar[int(v["sysid"])] = float(by["radar"])
        comm = max(comm, float(by["comm"]))
    return radar, comm


def run(quick: bool = False) -> list[dict[str, Any]]:
    warmup()
    seeds = [1, 2] if quick else [1, 2, 3, 4, 5]
    lines: list[dict[str, Any]] = []
    for label, name, overrides in CASES:
        for rule in RULES:
            per_seed: list[dict[int, float]] = []
            comm_worst = 0.0
            for seed in seeds:
                radar, comm = _errors(name, {**overrides, "formation.follows": rule, "seed": seed})
                per_seed.append(radar)
                comm_worst = max(comm_worst, comm)
            sysids = sorted(per_seed[0])
            mean = {s: statistics.fmean(r[s] for r in per_seed) for s in sysids}
            worst = {s: max(r[s] for r in per_seed) for s in sysids}
            lines.append(
                {
                    "bench": "radar_formation_error",
                    "scenario": label,
                    "source": f"packaged:{name}" + (f" {overrides}" if overrides else ""),
                    "follows": rule,
                    "seeds": seeds,
                    "radar_rms_m_mean": {str(s): round(mean[s], 1) for s in sysids},
                    "radar_rms_m_worst_seed": {str(s): round(worst[s], 1) for s in sysids},
                    "worst_wingman_radar_rms_m": round(max(worst.values()), 1),
                    "worst_comm_rms_m": round(comm_worst, 2),
                }
            )
    return lines


if __name__ == "__main__":
    for line in run("--quick" in sys.argv):
        print(json.dumps(line), flush=True)
