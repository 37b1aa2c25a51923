"""The figures of a flight: the paper's Figs. 1-3, a plan view, and control histories of every wingman.

Every figure marks every link event on its time axis (the scenario's faults and
the commands given at run time, soft and hard, each labelled in a strip above
the plots), and shades or draws each wingman's mode toward its leader (comm,
radar, lost). Vehicles are named by sysid everywhere (:func:`report.vehicle_name
<sitl_formation.analysis.report.vehicle_name>`: "wingman 2" is sysid 2). Inputs are drawn
thin with their 1 s moving mean bold, so that a chattering input stays readable.
Up to :data:`FEW` wingmen get a colour each and a legend beside the axes; more
are coloured by sysid along a colour bar, so that no legend covers data. The
plan view is a map, north up: x east, y north (the state's ``y`` and ``x``).
matplotlib is imported only when a figure is drawn.
"""

from __future__ import annotations

import math
import warnings
from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from sitl_formation.analysis.report import FIG1, FIG2, FIG3, vehicle_name
from sitl_formation.sim.record import FlightRecord, LinkEvent, desired_positions, scenario_link_events
from sitl_formation.state import IPSI, IX, IY, FloatArray

FIG4 = "fig4_plan_view.png"
FIG5 = "fig5_controls_all_wingmen.png"
CONTROLS_DIR = "controls"
"""One control-history figure per wingman: ``controls/wingman<sysid>.png``."""

FEW = 6
"""Up to this many wingmen: one colour each and a legend; more: a colour scale by sysid."""

MEAN_WINDOW_S = 1.0

MODE_COLOURS = {"comm": "#1a9850", "radar": "#f46d43", "lost": "#a50026", None: "#bdbdbd"}
MODE_LABELS = {"comm": "comm (link)", "radar": "radar", "lost": "lost", None: "no mode"}
_EVENT_COLOURS = {"kill": "#d62728", "restore": "#2ca02c", "degrade": "#ff7f0e"}

_PNG = {"compress_level": 6}
_DPI = 120


def control_figure_name(sysid: int) -> str:
    """The file (under the run folder) of wingman ``sysid``'s control history."""
    return f"{CONTROLS_DIR}/wingman{sysid}.png"


@dataclass(frozen=True)
class EventMark:
    """A link event as a figure marks it: when, what (one short label), and how it is drawn."""

    t_s: float
    label: str
    colour: str
    hard: bool
    command: bool  # given at run time (not in the scenario)


def _scope(e: LinkEvent) -> str:
    a = "all" if e.from_sysid is None else str(e.from_sysid)
    b = "all" if e.to_sysid is None else str(e.to_sysid)
    return "all" if a == b == "all" else f"{a}\u2192{b}"


def event_marks(record: FlightRecord) -> list[EventMark]:
    """Every link event of the flight (scenario faults and run-time commands), in time order."""
    from_scenario = set(scenario_link_events(record.scenario, record))
    out = []
    for i, e in enumerate(sorted(record.link_events, key=lambda e: e.time_ms)):
        hard = e.action.endswith("-hard")
        action = e.action.removesuffix("-hard")
        if hard:
            label = f"hard {action} " + ("all" if e.from_sysid is None else str(e.from_sysid))
        elif action == "degrade":
            label = f"degrade {_scope(e)} {e.loss:.0%}, {e.latency_s * 1000:.0f} ms"
        else:
            label = f"{action} {_scope(e)}"
        command = i not in from_scenario
        if command:
            label += " (cmd)"
        out.append(EventMark(e.time_ms / 1000.0, label, _EVENT_COLOURS.get(action, "k"), hard, command))
    return out


def moving_mean(a: FloatArray, window: int) -> FloatArray:
    """Centred moving mean of ``a`` (n,) over ``window`` samples, shorter at the ends (same length)."""
    window = min(window, a.size)  # np.convolve's "same" is as long as the longer input
    if window <= 1:
        return np.asarray(a, dtype=float).copy()
    kernel = np.ones(window)
    num = np.convolve(a, kernel, mode="same")
    den = np.convolve(np.ones(a.size), kernel, mode="same")
    out: FloatArray = num / den
    return out


def mode_runs(modes: Sequence[str | None], t_s: FloatArray, ts_s: float) -> list[tuple[float, float, str | None]]:
    """Contiguous runs of one mode: (start s, end s, mode), tick k covering [t_k, t_k + ts)."""
    runs: list[tuple[float, float, str | None]] = []
    start = 0
    for k in range(1, len(modes) + 1):
        if k == len(modes) or modes[k] != modes[start]:
            runs.append((float(t_s[start]), float(t_s[k - 1]) + ts_s, modes[start]))
            start = k
    return runs


# --------------------------------------------------------------------------- drawing helpers


def _plt() -> Any:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


def _wingmen(record: FlightRecord) -> list[int]:
    return [s for s in sorted(record.vehicles) if record.vehicles[s].role == "wingman"]


def _colours(record: FlightRecord) -> tuple[dict[int, Any], Any]:
    """A colour per vehicle (the leader black); the colour scale's mappable when there are many wingmen."""
    plt = _plt()
    wingmen = _wingmen(record)
    leader = record.scenario.leader.sysid
    out: dict[int, Any] = {leader: "k"}
    if len(wingmen) <= FEW:
        for i, s in enumerate(wingmen):
            out[s] = plt.get_cmap("tab10")(i)
        return out, None
    import matplotlib as mpl

    norm = mpl.colors.Normalize(vmin=min(wingmen), vmax=max(wingmen))
    cmap = plt.get_cmap("viridis")
    for s in wingmen:
        out[s] = cmap(norm(s))
    return out, mpl.cm.ScalarMappable(norm=norm, cmap=cmap)


def _mark_events(axes: list[Any], marks: list[EventMark], colour: str | None = None) -> None:
    """A vertical line at every event (its own colour, or ``colour`` over a colour map); hard ones solid."""
    for ax in axes:
        for m in marks:
            ax.axvline(
                m.t_s, color=colour or m.colour, ls="-" if m.hard else "--", lw=1.2 if m.hard else 0.9, zorder=1.5
            )


_LABEL_PT = 7.0
_ROW_IN = 0.15  # one row of event labels


@dataclass(frozen=True)
class _Label:
    t_s: float
    text: str
    mark: EventMark
    row: int
    right_aligned: bool


def _event_labels(marks: list[EventMark], t0: float, t1: float, width_in: float) -> list[_Label]:
    """Where each event's label goes in the strip above the plots: events at one tick share a label; a label
    that would touch the one before it goes one row down; near the right edge it goes left of its line."""
    s_per_char = (t1 - t0) / width_in * (_LABEL_PT * 0.62 / 72)
    pad = 0.004 * (t1 - t0)
    groups: list[tuple[float, list[EventMark]]] = []
    for m in marks:
        if groups and abs(groups[-1][0] - m.t_s) < 1e-9:
            groups[-1][1].append(m)
        else:
            groups.append((m.t_s, [m]))
    rows: list[float] = []  # the right edge of the last label in each row, s
    out = []
    for t, ms in groups:
        text = "; ".join(m.label for m in ms)
        size = len(text) * s_per_char
        left, right, flip = t + pad, t + pad + size, False
        if right > t1:
            left, right, flip = t - pad - size, t - pad, True
        row = next((i for i, edge in enumerate(rows) if edge < left), None)
        if row is None:
            rows.append(right)
            row = len(rows) - 1
        else:
            rows[row] = right
        out.append(_Label(t, text, ms[0], row, flip))
    return out


def _event_strip(ax: Any, labels: list[_Label], t0: float, t1: float) -> None:
    """Label every event in a strip axis above the plots (see :func:`_event_labels`)."""
    ax.set_xlim(t0, t1)
    ax.set_ylim(0, 1)
    ax.set_yticks([])
    ax.tick_params(axis="x", which="both", bottom=False, labelbottom=False)
    for side in ("left", "right", "bottom", "top"):
        ax.spines[side].set_visible(False)
    if not labels:
        ax.text(0.0, 0.3, "no link events", transform=ax.transAxes, fontsize=_LABEL_PT, color="0.4")
        return
    nrows = 1 + max(lb.row for lb in labels)
    pad = 0.004 * (t1 - t0)
    for lb in labels:
        y = 1.0 - (lb.row + 0.5) / nrows
        x = lb.t_s - pad if lb.right_aligned else lb.t_s + pad
        ax.text(
            x,
            y,
            lb.text,
            fontsize=_LABEL_PT,
            color=lb.mark.colour,
            ha="right" if lb.right_aligned else "left",
            va="center",
            clip_on=False,
        )
        ax.plot([lb.t_s, lb.t_s], [0, 1], color=lb.mark.colour, ls="-" if lb.mark.hard else "--", lw=0.9)


_W_IN, _LEFT_IN, _TOP_IN, _BOTTOM_IN, _GAP_IN = 9.0, 0.75, 0.4, 0.55, 0.12


def _time_figure(
    record: FlightRecord, marks: list[EventMark], heights_in: list[float], right_in: float
) -> tuple[Any, Any, list[Any]]:
    """A figure of panels over time (heights in inches, top to bottom, sharing x) under an event strip as
    tall as its labels need; returns (figure, strip, panels)."""
    plt = _plt()
    t = record.t_s
    t0 = float(t[0]) if t.size else 0.0
    t1 = float(t[-1]) + record.scenario.ts_s if t.size else 1.0
    width_in = _W_IN - _LEFT_IN - right_in
    labels = _event_labels(marks, t0, t1, width_in)
    strip_in = _ROW_IN * max(1, 1 + max((lb.row for lb in labels), default=0)) + 0.05
    height = _TOP_IN + strip_in + sum(heights_in) + _GAP_IN * len(heights_in) + _BOTTOM_IN
    fig = plt.figure(figsize=(_W_IN, height))
    x0, w = _LEFT_IN / _W_IN, width_in / _W_IN
    y = 1.0 - _TOP_IN / height
    strip = fig.add_axes((x0, y - strip_in / height, w, strip_in / height))
    y -= (strip_in + 0.02) / height
    panels: list[Any] = []
    for h in heights_in:
        ax = fig.add_axes((x0, y - h / height, w, h / height), sharex=panels[0] if panels else None)
        panels.append(ax)
        y -= (h + _GAP_IN) / height
    panels[0].set_xlim(t0, t1)
    for ax in panels[:-1]:
        ax.tick_params(labelbottom=False)
    panels[-1].set_xlabel("time [s]")
    _event_strip(strip, labels, t0, t1)
    return fig, strip, panels


def _shade_modes(ax: Any, record: FlightRecord, sysid: int) -> list[Any]:
    """Shade the times ``sysid`` was not in comm mode; returns the patches."""
    return [
        ax.axvspan(a, b, zorder=0, **_shade_style(mode))
        for a, b, mode in mode_runs(record.vehicles[sysid].mode, record.t_s, record.scenario.ts_s)
        if mode != "comm"
    ]


def _shade_style(mode: str | None) -> dict[str, Any]:
    """How a time span off the link is shaded: radar light, lost hatched (told apart without colour)."""
    from matplotlib.colors import to_rgba

    style: dict[str, Any] = {"facecolor": to_rgba(MODE_COLOURS[mode], 0.14), "lw": 0}
    if mode == "lost":
        style.update(hatch="///", edgecolor=to_rgba(MODE_COLOURS[mode], 0.45))
    return style


def _save(fig: Any, path: Path) -> Path:
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=_DPI, pil_kwargs=_PNG)
    _plt().close(fig)
    return path


def _legend_outside(ax: Any, handles: list[Any] | None = None, title: str | None = None) -> None:
    kw: dict[str, Any] = {
        "loc": "upper left",
        "bbox_to_anchor": (1.01, 1.0),
        "fontsize": 8,
        "frameon": False,
        "borderaxespad": 0.0,
    }
    if title:
        kw["title"] = title
        kw["title_fontsize"] = 8
    if handles is None:
        ax.legend(**kw)
    else:
        ax.legend(handles=handles, **kw)


def _mode_handles() -> list[Any]:
    from matplotlib.patches import Patch

    return [Patch(facecolor=MODE_COLOURS[m], label=MODE_LABELS[m]) for m in ("comm", "radar", "lost", None)]


def _event_handles() -> list[Any]:
    from matplotlib.lines import Line2D

    return [
        Line2D([], [], color=_EVENT_COLOURS["kill"], ls="--", lw=0.9, label="link event"),
        Line2D([], [], color=_EVENT_COLOURS["kill"], ls="-", lw=1.2, label="hard (transport)"),
    ]


# --------------------------------------------------------------------------- the figures


def _fig1(record: FlightRecord, marks: list[EventMark], path: Path) -> Path:
    from sitl_formation.analysis.metrics import formation_errors

    t = record.t_s
    wingmen = _wingmen(record)
    colours, scale = _colours(record)
    many = scale is not None
    mode_h = max(1.4, 0.6 + 0.03 * len(wingmen))
    fig, strip, (ax1, ax2, ax3) = _time_figure(record, marks, [2.4, 2.4, mode_h], right_in=2.0)
    lw = 1.1 if not many else 0.6
    errs = np.vstack([formation_errors(record, s) for s in wingmen]) if wingmen else np.empty((0, t.size))
    for i, s in enumerate(wingmen):
        tr = record.vehicles[s]
        assert tr.slot_m is not None
        lead = record.vehicles[record.scenario.leader.sysid].x_true[: t.size, IX : IY + 1]
        dist = np.linalg.norm(tr.x_true[: t.size, IX : IY + 1] - lead, axis=1)
        name = vehicle_name(s, "wingman")
        ax1.plot(t, dist, color=colours[s], lw=lw, label=name)
        if not many:
            ax1.axhline(float(np.hypot(*tr.slot_m)), color=colours[s], ls=":", lw=0.9)
        ax2.plot(t, errs[i], color=colours[s], lw=lw, alpha=0.7 if many else 1.0, label=name)
    if many and wingmen:
        with warnings.catch_warnings():  # a tick no wingman reported (a gap in the record) has neither
            warnings.simplefilter("ignore", RuntimeWarning)
            ax2.plot(t, np.nanmedian(errs, axis=0), color="k", lw=1.6, label="median")
            ax2.plot(t, np.nanmax(errs, axis=0), color="k", lw=1.0, ls="--", label="max")
    join = t >= min(20.0, float(t[-1]) / 2) if t.size else t.astype(bool)
    joined = errs[:, join][~np.isnan(errs[:, join])] if wingmen else errs
    if joined.size:  # the join-up from random starts must not flatten the rest of the flight
        top = float(np.percentile(joined, 99.5)) * 1.3
        ax2.set_ylim(0.0, max(top, 1.0))
        over = float(np.nanmax(errs))
        if over > top:
            ax2.text(
                0.995,
                0.97,
                f"axis clipped: up to {over:.0f} m during the join-up",
                transform=ax2.transAxes,
                fontsize=7,
                va="top",
                ha="right",
                color="0.35",
                bbox={"facecolor": "white", "edgecolor": "none", "alpha": 0.8, "pad": 1.0},
            )
    _mark_events([ax1, ax2], marks)
    _mark_events([ax3], marks, "k")  # over the mode colours
    _mode_raster(ax3, record, wingmen)
    for ax in (ax1, ax2):
        ax.grid(True, alpha=0.3)
    ax1.set_ylabel("distance to leader [m]")
    ax2.set_ylabel("distance to slot [m]")
    if many:
        box = ax1.get_position()
        cax = fig.add_axes((box.x1 + 0.02, box.y0, 0.015, box.height))
        fig.colorbar(scale, cax=cax, label="wingman sysid")
        hl = ax2.get_legend_handles_labels()
        ax2.legend(
            hl[0][-2:],
            hl[1][-2:],
            loc="upper left",
            bbox_to_anchor=(1.01, 1.0),
            fontsize=8,
            frameon=False,
            borderaxespad=0.0,
            title="all wingmen",
            title_fontsize=8,
        )
    else:
        from matplotlib.lines import Line2D

        _legend_outside(
            ax1, ax1.get_legend_handles_labels()[0] + [Line2D([], [], color="0.3", ls=":", lw=0.9, label="desired")]
        )
    _legend_outside(ax3, _mode_handles() + _event_handles(), "mode toward leader")
    strip.set_title(
        "Fig. 1: relative distance between the leader and the wingmen (vehicles named by sysid)",
        fontsize=10,
        loc="left",
        pad=4,
    )
    return _save(fig, path)


def _mode_raster(ax: Any, record: FlightRecord, wingmen: list[int]) -> None:
    """Each wingman's mode toward its leader over time, one row per wingman."""
    from matplotlib.colors import ListedColormap

    order = ["comm", "radar", "lost", None]
    code = {m: i for i, m in enumerate(order)}
    t = record.t_s
    grid = np.array([[code.get(m, 3) for m in record.vehicles[s].mode] for s in wingmen], dtype=float)
    if grid.size == 0 or t.size == 0:
        ax.set_yticks([])
        return
    cmap = ListedColormap([MODE_COLOURS[m] for m in order])
    ax.imshow(
        grid,
        aspect="auto",
        cmap=cmap,
        vmin=-0.5,
        vmax=3.5,
        interpolation="nearest",
        extent=(float(t[0]), float(t[-1]) + record.scenario.ts_s, len(wingmen) - 0.5, -0.5),
    )
    step = 1 if len(wingmen) <= 12 else int(math.ceil(len(wingmen) / 10))
    idx = list(range(0, len(wingmen), step))
    ax.set_yticks(idx, [str(wingmen[i]) for i in idx], fontsize=7 if len(wingmen) > 6 else 8)
    ax.set_ylabel("wingman\n(sysid)", fontsize=8)


def _controls(record: FlightRecord, marks: list[EventMark], jobs: list[tuple[int, str, Path]]) -> list[Path]:
    """Control histories, one figure per (wingman sysid, title, file) of ``jobs``.

    The figure is drawn once without what differs from one wingman to the next (its inputs, mode shading and
    title: "animated" artists), and each wingman's picture is that background with those drawn over it: the
    axes, ticks and legend are most of a figure's cost.
    """
    plt = _plt()
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    if not jobs:
        return []
    t = record.t_s
    umax = record.scenario.control.u_max_mps2
    window = max(1, int(round(MEAN_WINDOW_S / record.scenario.ts_s)))
    fig, strip, axes = _time_figure(record, marks, [2.0, 2.0], right_in=1.8)
    raw, mean = [], []
    for j, (ax, label) in enumerate(zip(axes, ("u1 forward [m/s\u00b2]", "u2 lateral [m/s\u00b2]"), strict=True)):
        raw.append(ax.plot(t, np.zeros(t.size), color="tab:blue", lw=0.5, alpha=0.45)[0])
        mean.append(ax.plot(t, np.zeros(t.size), color="tab:blue", lw=1.6)[0])
        for sign in (1, -1):
            ax.axhline(sign * umax[j], color="r", ls=":", lw=0.9)
        ax.set_ylim(-1.15 * umax[j], 1.15 * umax[j])
        ax.set_ylabel(label)
        ax.grid(True, alpha=0.3)
    _mark_events(axes, marks)
    handles: list[Any] = [
        Line2D([], [], color="tab:blue", lw=0.5, alpha=0.6, label="applied"),
        Line2D([], [], color="tab:blue", lw=1.6, label=f"{MEAN_WINDOW_S:g} s moving mean"),
        Line2D([], [], color="r", ls=":", lw=0.9, label="\u00b1 u_max"),
    ]
    handles += [Patch(**_shade_style(m), label=f"mode {m}" if m else MODE_LABELS[m]) for m in ("radar", "lost", None)]
    handles += _event_handles()
    _legend_outside(axes[0], handles)
    title = strip.set_title("", fontsize=10, loc="left", pad=4, animated=True)
    for line in (*raw, *mean):
        line.set_animated(True)
    fig.set_dpi(_DPI)
    canvas = fig.canvas
    canvas.draw()
    background = canvas.copy_from_bbox(fig.bbox)
    from PIL import Image

    out = []
    for sysid, text, path in jobs:
        tr = record.vehicles[sysid]
        canvas.restore_region(background)
        for j, ax in enumerate(axes):
            for span in _shade_modes(ax, record, sysid):
                span.set_animated(True)
                ax.draw_artist(span)
                span.remove()
            raw[j].set_ydata(tr.u[:, j])
            mean[j].set_ydata(moving_mean(tr.u[:, j], window))
            ax.draw_artist(raw[j])
            ax.draw_artist(mean[j])
        title.set_text(text)
        strip.draw_artist(title)
        path.parent.mkdir(parents=True, exist_ok=True)
        rgb = Image.fromarray(np.asarray(canvas.buffer_rgba())).convert("RGB")  # opaque: no alpha to store
        rgb.save(path, dpi=(_DPI, _DPI), compress_level=_PNG["compress_level"])
        out.append(path)
    plt.close(fig)
    return out


def _controls_all(record: FlightRecord, marks: list[EventMark], path: Path) -> Path:
    """Every wingman's inputs as colour rows (1 s moving mean over u_max), one row per wingman."""
    wingmen = _wingmen(record)
    umax = record.scenario.control.u_max_mps2
    window = max(1, int(round(MEAN_WINDOW_S / record.scenario.ts_s)))
    rows_h = max(1.6, 0.07 * len(wingmen) + 0.6)
    fig, strip, axes = _time_figure(record, marks, [rows_h, rows_h], right_in=1.3)
    t0, t1 = axes[0].get_xlim()
    image = None
    for j, (ax, name) in enumerate(zip(axes, ("u1 forward", "u2 lateral"), strict=True)):
        grid = np.array([moving_mean(record.vehicles[s].u[:, j], window) / umax[j] for s in wingmen])
        if grid.size:
            image = ax.imshow(
                grid,
                aspect="auto",
                cmap="RdBu_r",
                vmin=-1.0,
                vmax=1.0,
                interpolation="nearest",
                extent=(t0, t1, len(wingmen) - 0.5, -0.5),
            )
        step = 1 if len(wingmen) <= 12 else int(math.ceil(len(wingmen) / 10))
        idx = list(range(0, len(wingmen), step))
        ax.set_yticks(idx, [str(wingmen[i]) for i in idx], fontsize=7 if len(wingmen) > 6 else 8)
        ax.set_ylabel(f"{name}\nwingman (sysid)", fontsize=8)
    _mark_events(axes, marks, "k")
    axes[0].set_xlim(t0, t1)
    if image is not None:
        top, bottom = axes[0].get_position(), axes[1].get_position()
        cax = fig.add_axes((top.x1 + 0.02, bottom.y0, 0.015, top.y1 - bottom.y0))
        fig.colorbar(image, cax=cax, label=f"input / u_max ({MEAN_WINDOW_S:g} s moving mean)")
    strip.set_title(
        "Control inputs of every wingman, as a share of their bounds (vehicles named by sysid)",
        fontsize=10,
        loc="left",
        pad=4,
    )
    return _save(fig, path)


def snapshot_times(record: FlightRecord, marks: list[EventMark], count: int = 4) -> list[float]:
    """A few instants (at most ``count``) to draw the formation at: after the join-up (20 s, or a third of a
    shorter flight), 5 s after the first link events, and the end."""
    t = record.t_s
    if t.size == 0:
        return []
    start, end = float(t[0]), float(t[-1])
    gap = 0.08 * (end - start)
    out: list[float] = []
    for w in [min(start + 20.0, start + (end - start) / 3)] + [m.t_s + 5.0 for m in marks]:
        w = min(max(w, start), end)
        if len(out) < count - 1 and end - w > gap and all(abs(w - o) > gap for o in out):
            out.append(w)
    return sorted(out) + [end]


def _plan_view(record: FlightRecord, marks: list[EventMark], path: Path) -> Path:
    plt = _plt()
    from matplotlib.lines import Line2D

    t = record.t_s
    n = t.size
    ts = record.scenario.ts_s
    leader = record.scenario.leader.sysid
    wingmen = _wingmen(record)
    colours, scale = _colours(record)
    many = scale is not None
    if n == 0:  # nothing flown: an empty map that says so
        fig = plt.figure(figsize=(9.0, 4.0))
        fig.text(0.5, 0.5, "plan view: no tick was flown", ha="center", va="center")
        return _save(fig, path)
    snaps = snapshot_times(record, marks)
    every = np.vstack([tr.x_true[: n + 1, IX : IY + 1] for tr in record.vehicles.values()])
    every = every[~np.isnan(every).any(axis=1)]  # a gap in the record (NaN) is no place on the map
    span = np.ptp(every, axis=0) if every.size else np.ones(2)  # north, east
    map_w = 6.3
    map_h = float(np.clip(map_w * (span[0] + 1.0) / (span[1] + 1.0) * 1.08, 3.0, 7.0))  # the map's own aspect
    snap_h = 1.9 if snaps else 0.0
    height = 0.45 + map_h + 0.65 + (snap_h + 0.85 if snaps else 0.0)
    fig = plt.figure(figsize=(9.0, height))
    gs = fig.add_gridspec(
        2,
        max(1, len(snaps)),
        height_ratios=[map_h, max(snap_h, 1e-3)],
        hspace=(0.65 + 0.5) / ((map_h + snap_h) / 2),
        wspace=0.32,
        left=0.85 / 9.0,
        right=(0.85 + map_w) / 9.0,
        top=1 - 0.45 / height,
        bottom=(0.5 if snaps else 0.6) / height,
    )
    ax = fig.add_subplot(gs[0, :])
    east = {s: tr.x_true[: n + 1, IY] for s, tr in record.vehicles.items()}
    north = {s: tr.x_true[: n + 1, IX] for s, tr in record.vehicles.items()}
    for s in [*wingmen, leader]:
        ax.plot(
            east[s],
            north[s],
            color=colours[s],
            lw=2.0 if s == leader else (0.6 if many else 1.0),
            zorder=3 if s == leader else 2,
            label=vehicle_name(s, record.vehicles[s].role),
        )
        ax.plot(east[s][0], north[s][0], "o", mfc="white", mec=colours[s], ms=5, mew=1.0, zorder=4)
    lead_x = record.vehicles[leader].x_true
    for m in marks:
        k = min(n, max(0, int(round((m.t_s - (float(t[0]) if n else 0.0)) / ts))))
        ax.plot(lead_x[k, IY], lead_x[k, IX], "X", color=m.colour, ms=10, mec="white", mew=0.8, zorder=6)
        ax.annotate(
            f"{m.label}, {m.t_s:.1f} s",
            (lead_x[k, IY], lead_x[k, IX]),
            xytext=(8, -12),
            textcoords="offset points",
            fontsize=8,
            color=m.colour,
        )
    for i, ts_snap in enumerate(snaps):
        k = min(n, int(round((ts_snap - float(t[0])) / ts)))
        ax.annotate(
            f"({chr(97 + i)})",
            (lead_x[k, IY], lead_x[k, IX]),
            xytext=(-6, 8),
            textcoords="offset points",
            fontsize=8,
            ha="right",
            zorder=7,
        )
        ax.plot(lead_x[k, IY], lead_x[k, IX], "s", mfc="none", mec="k", ms=7, zorder=6)
    ordered = _plot_orders(ax, record)
    ax.set_aspect("equal", adjustable="datalim")
    ax.set_xlabel("east [m]")
    ax.set_ylabel("north [m]")
    ax.grid(True, alpha=0.3)
    last = chr(96 + max(1, len(snaps)))
    ax.set_title(
        f"Plan view, north up: every vehicle's path; (a)-({last}): the formation at those instants",
        fontsize=10,
        loc="left",
    )
    extra = [Line2D([], [], ls="none", marker="o", mfc="white", mec="k", label="start")]
    if marks:
        extra.append(
            Line2D(
                [],
                [],
                ls="none",
                marker="X",
                color=_EVENT_COLOURS["kill"],
                mec="white",
                ms=9,
                label="link event (leader)",
            )
        )
    extra.append(Line2D([], [], ls="none", marker="s", mfc="none", mec="k", label="snapshot"))
    extra += ordered
    if many:
        box = ax.get_position()
        cax = fig.add_axes((box.x1 + 0.025, box.y0 + 0.05 * box.height, 0.015, 0.55 * box.height))
        fig.colorbar(scale, cax=cax, label="wingman sysid")
        _legend_outside(ax, [Line2D([], [], color="k", lw=2.0, label=vehicle_name(leader, "leader")), *extra])
    else:
        handles = ax.get_legend_handles_labels()[0]
        _legend_outside(ax, [handles[-1], *handles[:-1], *extra])

    if not snaps:
        return _save(fig, path)
    for i, ts_snap in enumerate(snaps):
        k = min(n - 1, int(round((ts_snap - float(t[0])) / ts)))
        sub = fig.add_subplot(gs[1, i])
        le, ln = lead_x[k, IY], lead_x[k, IX]
        trail = max(0, k - int(round(5.0 / ts)))
        for s in [*wingmen, leader]:
            tr = record.vehicles[s]
            sub.plot(tr.x_true[trail : k + 1, IY], tr.x_true[trail : k + 1, IX], color=colours[s], lw=0.7, alpha=0.6)
        for s in wingmen:
            slot = desired_positions(record, s)[k]
            sub.plot([le, slot[1]], [ln, slot[0]], color="0.6", lw=0.6, zorder=1)
            sub.plot(slot[1], slot[0], "s", mfc="none", mec="0.4", ms=4 if many else 6, mew=0.7, zorder=2)
            pos = record.vehicles[s].x_true[k]
            sub.plot(pos[IY], pos[IX], "o", color=colours[s], ms=2.5 if many else 4.5, zorder=3)
        psi = float(lead_x[k, IPSI])
        if not math.isnan(psi):  # NaN: the leader reported no tick k (a gap in the record)
            sub.plot(le, ln, marker=(3, 0, -math.degrees(psi)), color="k", ms=8, zorder=4)
        pts = np.array(
            [[le, ln]]
            + [[record.vehicles[s].x_true[k, IY], record.vehicles[s].x_true[k, IX]] for s in wingmen]
            + [desired_positions(record, s)[k, ::-1] for s in wingmen]
        )
        pts = pts[~np.isnan(pts).any(axis=1)]
        if not pts.size:
            pts = np.zeros((1, 2))
        lo, hi = pts.min(axis=0), pts.max(axis=0)  # a square window around the formation, east / north
        mid, half = (lo + hi) / 2, 0.58 * float(np.max(hi - lo)) + 20.0
        sub.set_xlim(mid[0] - half, mid[0] + half)
        sub.set_ylim(mid[1] - half, mid[1] + half)
        sub.set_aspect("equal")
        sub.tick_params(labelsize=7)
        sub.grid(True, alpha=0.3)
        modes = [record.vehicles[s].mode[k] for s in wingmen]
        mode_text = ", ".join(f"{modes.count(m)} {m}" for m in ("comm", "radar", "lost") if modes.count(m))
        sub.set_title(f"({chr(97 + i)}) t = {ts_snap:.1f} s\n{mode_text}", fontsize=8)
        if i == 0:
            sub.set_ylabel("north [m]", fontsize=8)
        sub.set_xlabel("east [m]", fontsize=8)
    handles2 = [
        Line2D([], [], ls="none", marker=(3, 0, 0), color="k", label="leader"),
        Line2D([], [], ls="none", marker="o", color="tab:blue" if not many else "0.3", label="wingman"),
        Line2D([], [], ls="none", marker="s", mfc="none", mec="0.4", label="its slot"),
        Line2D([], [], color="0.3", lw=0.7, label="last 5 s"),
    ]
    fig.legend(
        handles=handles2,
        loc="upper left",
        bbox_to_anchor=((0.95 + map_w) / 9.0, gs[1, 0].get_position(fig).y1),
        fontsize=8,
        frameon=False,
    )
    return _save(fig, path)


ORDER_COLOUR = "tab:red"


def _plot_orders(ax: Any, record: FlightRecord) -> list[Any]:
    """The places the leader was ordered to (a guided target, a mission's items, numbered, joined in their
    order), each labelled with its time; the legend's handles of what was drawn."""
    from matplotlib.lines import Line2D

    handles: list[Any] = []
    lead = record.vehicles[record.scenario.leader.sysid].x_true
    t = record.t_s
    for c in record.scenario.commands:
        o = c.order
        if o.command == "formation" and t.size:  # where the leader was when it was told
            k = min(t.size - 1, max(0, int(np.searchsorted(t, c.at_s - 1e-9))))
            ax.plot(lead[k, IY], lead[k, IX], "P", color=ORDER_COLOUR, ms=9, mec="white", mew=0.6, zorder=7)
            ax.annotate(f"new formation, {c.at_s:.0f} s", (lead[k, IY], lead[k, IX]), xytext=(8, 6),
                        textcoords="offset points", fontsize=8, color=ORDER_COLOUR)  # fmt: skip
            if not any(h.get_label() == "new formation" for h in handles):
                handles.append(Line2D([], [], ls="none", marker="P", color=ORDER_COLOUR, ms=8, label="new formation"))
        elif o.command == "guided":
            ax.plot(o.y_m, o.x_m, "*", color=ORDER_COLOUR, ms=13, mec="white", mew=0.6, zorder=7)
            ax.annotate(f"guided, {c.at_s:.0f} s", (o.y_m, o.x_m), xytext=(8, 4), textcoords="offset points",
                        fontsize=8, color=ORDER_COLOUR)  # fmt: skip
            if not any(h.get_label() == "guided target" for h in handles):
                handles.append(Line2D([], [], ls="none", marker="*", color=ORDER_COLOUR, ms=11, label="guided target"))
        elif o.command == "mission":
            places = [(i, it) for i, it in enumerate(o.items) if it.nav]
            ax.plot([it.y_m for _, it in places], [it.x_m for _, it in places], ":", color=ORDER_COLOUR, lw=1.0,
                    zorder=5)  # fmt: skip
            for i, it in places:
                ax.plot(it.y_m, it.x_m, "D", mfc="white", mec=ORDER_COLOUR, ms=6, zorder=7)
                ax.annotate(str(i), (it.y_m, it.x_m), xytext=(5, 5), textcoords="offset points", fontsize=7,
                            color=ORDER_COLOUR)  # fmt: skip
            if not any(h.get_label().startswith("mission item") for h in handles):
                handles.append(Line2D([], [], ls=":", marker="D", mfc="white", mec=ORDER_COLOUR, color=ORDER_COLOUR,
                                      label=f"mission item ({c.at_s:.0f} s)"))  # fmt: skip
    return handles


def write_all(record: FlightRecord, out_dir: Path) -> list[Path]:
    """Every figure of a flight into ``out_dir``; returns the files written (Figs. 1-5, then one control
    history per wingman in ``controls/``, where no earlier flight's are left)."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for stale in (out_dir / CONTROLS_DIR).glob("wingman*.png"):  # an earlier flight's, maybe of more wingmen
        stale.unlink()
    marks = event_marks(record)
    wingmen = _wingmen(record)
    files = [_fig1(record, marks, out_dir / FIG1)]
    jobs = [
        (
            s,
            f"Fig. {i + 2}: control input history of {vehicle_name(s, 'wingman')} (the paper's wingman {i + 1})",
            out_dir / name,
        )
        for i, (name, s) in enumerate(zip((FIG2, FIG3), wingmen[:2], strict=False))
    ]
    jobs += [
        (s, f"Control input history of {vehicle_name(s, 'wingman')}", out_dir / control_figure_name(s)) for s in wingmen
    ]
    controls = _controls(record, marks, jobs)
    files += controls[: min(2, len(wingmen))]
    files.append(_plan_view(record, marks, out_dir / FIG4))
    files.append(_controls_all(record, marks, out_dir / FIG5))
    return files + controls[min(2, len(wingmen)) :]
