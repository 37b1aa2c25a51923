"""The radar fallback over seeds: formation error of the paper's wingmen on radar, and how much u1 chatters.

    python -m bench --only bench_radar [--quick]      (or: python bench/bench_radar.py [--quick] [--seeds N])

The paper scenario as shipped (links killed at 30 s), seeds 0..N-1 (20; 3 with ``--quick``), flown in
``simulate`` with four settings of the radar fallback, one JSON line each:

* ``default``: the scenario as shipped (the IMM tracker of straight flight and a coordinated turn, ``radar_mode_r``);
* ``turn``: the coordinated-turn tracker alone (``tracker_model = "turn"``), as shipped before the IMM;
* ``imm_paper_r``: the IMM tracker with the paper's input weights on radar (``radar_mode_r = control.r``);
* ``paper``: the paper's method in every part (the constant-speed-and-heading tracker, ``control.r``);
* ``comm``: the same flights with the link kept (no faults), the communication-based twin.

Figures, over both wingmen of every seed, on true states (:mod:`sitl_formation.analysis.metrics`):
``formation_error_rms_m`` pooled over every tick at ``t >= 20 s`` in the mode (radar; comm for the twin),
``formation_error_p99_m`` and ``_max_m`` over the same ticks, ``rms_per_wingman_m`` the range of the
wingmen's own RMS; ``u1_at_bound_share`` the share of ticks after 35 s with u1 applied at its bound (pooled),
``u1_mean_abs_change`` the mean per-tick change of u1 over the same ticks (m/s^2). Targets (the radar
wingmen): RMS <= 3.5 m, p99 <= 10 m, u1 at its bound <= 10 %; the comm twin no worse than 1.3-1.8 m RMS.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
from typing import Any

import numpy as np

try:
    import sitl_formation  # noqa: F401
except ImportError:  # run from a checkout without installation
    sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

from sitl_formation.analysis.metrics import JOIN_UP_S, formation_errors, input_at_bound_share
from sitl_formation.brain.warmup import warmup
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import Scenario
from sitl_formation.sim.simulate import simulate

CHATTER_AFTER_S = 35.0
SETTINGS: dict[str, dict[str, object]] = {
    "default": {},
    "turn": {"estimation.tracker_model": "turn"},
    "imm_paper_r": {"estimation.radar_mode_r": [0.1, 0.1]},
    "paper": {"estimation.tracker_model": "constant", "estimation.radar_mode_r": [0.1, 0.1]},
    "comm": {},
}


def _scenario(setting: str, seed: int) -> Scenario:
    sc = load_scenario("paper", {"seed": seed, **SETTINGS[setting]})
    return sc.with_faults(()) if setting == "comm" else sc


def measure(setting: str, seeds: range) -> dict[str, Any]:
    """One setting's JSON line over ``seeds`` (see the module doc)."""
    mode = "comm" if setting == "comm" else "radar"
    errs: list[np.ndarray] = []
    rms: list[float] = []
    at_bound: list[float] = []
    changes: list[float] = []
    for seed in seeds:
        rec = simulate(_scenario(setting, seed))
        for spec in rec.scenario.wingmen:
            a = rec.arrays(spec.sysid)
            e = formation_errors(rec, spec.sysid)[(a.t_s >= JOIN_UP_S - 1e-9) & (a.mode == mode)]
            errs.append(e)
            rms.append(float(np.sqrt(np.mean(e**2))))
            share = input_at_bound_share(rec, spec.sysid, 0, CHATTER_AFTER_S)
            at_bound.append(0.0 if share is None else share)
            late = a.u[a.t_s >= CHATTER_AFTER_S - 1e-9, 0]
            changes.append(float(np.mean(np.abs(np.diff(late)))))
    pooled = np.concatenate(errs)
    return {
        "bench": "radar_fallback",
        "setting": setting,
        "mode": mode,
        "seeds": len(seeds),
        "wingmen": len(rms),
        "formation_error_rms_m": round(float(np.sqrt(np.mean(pooled**2))), 3),
        "formation_error_p99_m": round(float(np.percentile(pooled, 99)), 2),
        "formation_error_max_m": round(float(np.max(pooled)), 2),
        "rms_per_wingman_m": [round(min(rms), 2), round(max(rms), 2)],
        "u1_at_bound_share": round(float(np.mean(at_bound)), 4),
        "u1_mean_abs_change": round(float(np.mean(changes)), 3),
        "targets": {"rms_m": 3.5, "p99_m": 10.0, "u1_at_bound_share": 0.1} if mode == "radar" else {"rms_m": 1.8},
    }


def run(quick: bool = False, seeds: int | None = None) -> list[dict[str, Any]]:
    warmup()
    n = seeds if seeds is not None else (3 if quick else 20)
    return [measure(s, range(n)) for s in SETTINGS]


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="3 seeds instead of 20")
    p.add_argument("--seeds", type=int, help="this many seeds (0..N-1)")
    args = p.parse_args(argv)
    for line in run(args.quick, args.seeds):
        print(json.dumps(line), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
