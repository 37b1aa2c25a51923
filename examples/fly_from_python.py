"""Fly a formation from Python: load a scenario with overrides, fly it in process, plot its record.

The same steps work in a notebook. The flight is the packaged ``paper``
scenario (a leader and two wingmen, every v2v link killed at ``--kill-at``),
flown by :func:`sitl_formation.analysis.experiment.fly` in this process; its
:class:`~sitl_formation.sim.record.FlightRecord` gives each vehicle's ticks as
numpy arrays (:meth:`~sitl_formation.sim.record.FlightRecord.arrays`). The script
writes ``trajectories.png`` (true tracks, coloured by how each wingman follows
its leader, and each wingman's distance to its slot) and ``flight.npz`` (the
arrays, keyed ``SYSID_FIELD``) to OUT_DIR, a new temporary folder if none is
given, and prints where they are::

    python examples/fly_from_python.py [OUT_DIR] [--duration S] [--kill-at S] [--seed N]
"""

from __future__ import annotations

import argparse
import sys
import tempfile
from pathlib import Path

import numpy as np

from sitl_formation.analysis.experiment import fly
from sitl_formation.config.load import load_scenario
from sitl_formation.errors import ScenarioError
from sitl_formation.plant.model import IX, IY
from sitl_formation.sim.record import FlightRecord, desired_positions

MODE_COLOURS = {"": "black", "comm": "tab:blue", "radar": "tab:orange", "lost": "tab:red"}
"""Line colour by mode (the leader's is "")."""
VEHICLE_COLOURS = ("tab:green", "tab:purple", "tab:brown", "tab:pink", "tab:olive", "tab:cyan", "tab:gray")
"""Line colours of the wingmen against time (none a mode's colour); the leader is black."""


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("out_dir", nargs="?", type=Path, help="where the PNG and the arrays go (default: a new temp dir)")
    p.add_argument("--duration", type=float, default=60.0, help="seconds of flight (default 60)")
    p.add_argument(
        "--kill-at",
        type=float,
        default=None,
        help="when every v2v link dies, s (default: the scenario's 30 s, or half the flight if shorter)",
    )
    p.add_argument("--seed", type=int, default=1, help="seeds every random draw (default 1)")
    return p.parse_args(argv)


def plot(record: FlightRecord, path: Path) -> None:
    """The true tracks on the map (north up, east right), coloured by mode; each wingman's distance to its slot;
    each vehicle's position estimate error, against sim time."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax_map, ax_err, ax_est) = plt.subplots(
        1, 3, figsize=(15, 5), layout="constrained", gridspec_kw={"width_ratios": (1.0, 1.3, 1.3)}
    )
    seen: set[str] = set()
    wingmen = [s for s in record.sysids if record.vehicles[s].role != "leader"]
    for sysid in record.sysids:
        a = record.arrays(sysid)
        colour = VEHICLE_COLOURS[wingmen.index(sysid) % len(VEHICLE_COLOURS)] if sysid in wingmen else "black"
        north, east = a.x_true[:, IX], a.x_true[:, IY]
        # one line per run of ticks in the same mode, so that the colour says how it followed
        cuts = [0] + [k for k in range(1, a.mode.size) if a.mode[k] != a.mode[k - 1]] + [a.mode.size]
        for k0, k1 in zip(cuts[:-1], cuts[1:], strict=True):
            mode = str(a.mode[k0])
            seen.add(mode)
            ax_map.plot(east[k0 : k1 + 1], north[k0 : k1 + 1], color=MODE_COLOURS.get(mode, "grey"), lw=1.5)
        right = a.slot_m is not None and a.slot_m[1] > 0.0  # label each track on its own side
        ax_map.annotate(
            f"{sysid}",
            (east[-1], north[-1]),
            textcoords="offset points",
            fontsize=9,
            xytext=(6 if right else -6, 0) if a.slot_m else (0, 6),
            ha="left" if right else ("right" if a.slot_m else "center"),
        )
        est_err = np.hypot(*(a.x_est[:, IX : IY + 1] - a.x_true[:, IX : IY + 1]).T)
        ax_est.plot(a.t_s, est_err, lw=0.8, color=colour, label=f"{a.role} {sysid}")
        if a.role != "leader":
            err = np.hypot(*(a.x_true[:, IX : IY + 1] - desired_positions(record, sysid)).T)
            ax_err.plot(a.t_s, err, color=colour, label=f"wingman {sysid}")
    for ax in (ax_err, ax_est):
        for ev in record.link_events:
            ax.axvline(ev.time_ms / 1000.0, color="tab:red", lw=0.8, ls="--")
            ax.annotate(
                f"link {ev.action}",
                (ev.time_ms / 1000.0, 1.0),
                xycoords=("data", "axes fraction"),
                xytext=(3, -12),
                textcoords="offset points",
                fontsize=8,
                color="tab:red",
            )
        ax.set_ylim(bottom=0.0)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=8, loc="upper left")
    for mode, colour in MODE_COLOURS.items():
        if mode in seen:
            ax_map.plot([], [], color=colour, label=mode or "leader")
    ax_map.set(xlabel="east y [m]", ylabel="north x [m]", title="true tracks, by mode toward the leader")
    ax_map.set_aspect("equal", adjustable="datalim")
    ax_map.legend(fontsize=8, loc="lower right")
    ax_map.grid(alpha=0.3)
    ax_err.set(xlabel="sim time [s]", ylabel="distance to slot [m]", title="formation error (true states)")
    ax_est.set(xlabel="sim time [s]", ylabel="|estimate - truth| [m]", title="own position estimate error (EKF)")
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    kill_at = args.kill_at if args.kill_at is not None else min(30.0, args.duration / 2.0)
    try:  # dotted keys replace the file's values before validation, as `--seed` etc. do on the command line
        scenario = load_scenario(
            "paper", overrides={"duration_s": args.duration, "seed": args.seed, "faults[0].at_s": kill_at}
        )
    except ScenarioError as e:
        print(f"fly_from_python: {e}", file=sys.stderr)
        return 2
    if not scenario.faults:  # a fault after the flight's end is dropped with it
        print(
            f"fly_from_python: --kill-at {kill_at:g} is after the flight's end ({scenario.duration_s:g} s)",
            file=sys.stderr,
        )
        return 2
    out = args.out_dir if args.out_dir is not None else Path(tempfile.mkdtemp(prefix="fly-from-python-"))
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        print(f"fly_from_python: cannot use {out} as the output folder: {e.strerror or e}", file=sys.stderr)
        return 2

    record, summary = fly(scenario)  # numba compiles on the first flight of a fresh install
    arrays = {}
    costs = {v["sysid"]: v["total_cost"] for v in summary["vehicles"]}
    for sysid in record.sysids:
        a = record.arrays(sysid)
        for name in ("t_s", "x_true", "x_est", "u", "mode"):
            arrays[f"{sysid}_{name}"] = getattr(a, name)
        modes, counts = np.unique(a.mode, return_counts=True)
        share = ", ".join(f"{m or 'leader'} {c}" for m, c in zip(modes, counts, strict=True))
        print(f"{a.role:8} {sysid}: {a.t_s.size} ticks ({share}), cost {costs[sysid]:.1f}")
    np.savez(out / "flight.npz", **arrays)
    plot(record, out / "trajectories.png")
    print(f"wrote {out / 'trajectories.png'} and {out / 'flight.npz'}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
