"""The live monitor of a running flight: rendering (pure) and the loop that feeds it.

The ground publishes a status snapshot a few times a second (its JSON keys are
documented in ``ground/supervisor.py``, the snapshot's author). Everything here
is a pure function of one snapshot dict, apart from :func:`run_monitor`, which
pulls snapshots from a callable and draws them:

* :func:`format_text` -- plain text (tests, pipes, ``monitor --once``);
* :func:`format_table` -- the same rows as a :class:`rich.table.Table` (``monitor``);
* :func:`format_header` (its run: :func:`format_run`), :func:`format_rows`, :func:`format_link` -- their pieces;
  :func:`incoming_links` -- a vehicle's every incoming link (a snapshot lists only
  those that differ from its ``link_default``).

Per vehicle: sysid, role, alive / LOST, mode toward each peer, estimated
position, speed and heading, formation error (wingmen), solver time (last and
running median), when it was last heard (sim time), the state of each incoming
v2v link (``up``, ``killed``, ``degraded 30% 0.2 s``, ``closed``) and the frames
refused (by the ground, claiming its sysid; by its own decoder on v2v). The header
adds every refusal of every receiver (:func:`format_refused`).

It imports rich and the sim plane's message types only: the status it renders arrives as JSON, its rows checked
by :class:`~sitl_formation.messages.sim.VehicleStatus`.
"""

from __future__ import annotations

import json
import sys
from collections.abc import Callable, Mapping, Sequence
from pathlib import Path
from typing import Any, TextIO

from rich import box
from rich.console import Console
from rich.live import Live
from rich.table import Table
from rich.text import Text

from sitl_formation.messages.sim import VehicleStatus

Snapshot = dict[str, Any]

COLUMNS = (
    "id",
    "role",
    "status",
    "mode",
    "position m",
    "V m/s",
    "hdg deg",
    "form err m",
    "solve ms",
    "heard",
    "links in",
    "rejected",
)
"""The columns of :func:`format_text` and :func:`format_table`, in order."""

NO_FLIGHT = "no flight is running"


# --------------------------------------------------------------------------- cells


def _f(x: Any, fmt: str = ".1f") -> str:
    return "-" if x is None else format(float(x), fmt)


def format_link(link: Mapping[str, Any]) -> str:
    """One directed link's state: ``up``, ``killed``, ``closed``, ``degraded 30% 0.2 s``."""
    state = str(link.get("state", "?"))
    if state != "degraded":
        return state
    loss, latency = float(link.get("loss") or 0.0), float(link.get("latency_s") or 0.0)
    parts = [state]
    if loss > 0.0:
        parts.append(f"{loss * 100.0:.0f}%")
    if latency > 0.0:
        parts.append(f"{latency:g} s")
    return " ".join(parts)


def vehicle_rows(snapshot: Mapping[str, Any]) -> tuple[VehicleStatus, ...]:
    """The snapshot's vehicle rows, typed and checked (MessageError names the first bad field)."""
    return tuple(VehicleStatus.from_json(v, f"vehicles[{i}]") for i, v in enumerate(snapshot.get("vehicles", [])))


def _status(v: VehicleStatus) -> str:
    if v.alive:
        return "alive"
    return "LOST" if v.lost_since_s is None else f"LOST since {v.lost_since_s:.1f} s"


def _mode(v: VehicleStatus, sep: str) -> str:
    if v.modes:
        return sep.join(f"{peer}:{mode}" for peer, mode in v.modes.items())
    return "-" if v.mode is None else v.mode


def _position(v: VehicleStatus) -> str:
    p = v.position_m
    return "-" if p is None else f"({p[0]:.1f}, {p[1]:.1f})"


def _solve(v: VehicleStatus) -> str:
    last, med = v.solve_time_ms, v.solve_time_ms_median
    if last is None:
        return "-"
    return f"{last:.1f}" if med is None else f"{last:.1f} (med {med:.1f})"


def _heard(v: VehicleStatus) -> str:
    ago = v.last_heard_s_ago
    return "never" if ago is None else f"{ago:.1f} s ago"


def incoming_links(
    snapshot: Mapping[str, Any], v: VehicleStatus | Mapping[str, Any]
) -> list[tuple[str, dict[str, Any]]]:
    """Every incoming link ``(peer, link)`` of vehicle row ``v``, in the order of the snapshot's vehicles.

    A row's ``links`` lists only the links that differ from the snapshot's ``link_default`` (and of
    those, only the fields that differ): the others are ``link_default``. A snapshot without
    ``link_default`` (an older ground's) lists every link in full, in its own order.
    """
    if not isinstance(v, VehicleStatus):  # a row of the JSON snapshot
        v = VehicleStatus.from_json(v)
    links = v.links
    default = snapshot.get("link_default")
    if not isinstance(default, Mapping):
        return [(str(peer), dict(link)) for peer, link in links.items()]
    me = str(v.sysid)
    peers = [str(w.get("sysid")) for w in snapshot.get("vehicles", [])]
    peers = [p for p in peers if p != me]
    peers += [str(p) for p in links if str(p) not in peers]  # listed, though not a vehicle of the snapshot
    return [(p, {**default, **links.get(p, {})}) for p in peers]


def _links(snapshot: Mapping[str, Any], v: VehicleStatus, sep: str) -> str:
    return sep.join(f"{peer} {format_link(link)}" for peer, link in incoming_links(snapshot, v)) or "-"


def _rejected(v: VehicleStatus, sep: str) -> str:
    cell = sep.join(f"{reason} {n}" for reason, n in v.rejected.items()) or "0"
    refused = v.refused_v2v
    if not refused:
        return cell
    return cell + ("\n" if sep == "\n" else "; ") + f"v2v refused {refused}"


def format_rows(snapshot: Mapping[str, Any], multiline: bool = False) -> list[list[str]]:
    """One row of cells (:data:`COLUMNS`) per vehicle of the snapshot.

    ``multiline``: one line per peer's mode, per link and per refusal reason in their cells (for the table).
    """
    return _cells(snapshot, vehicle_rows(snapshot), multiline)


def _cells(snapshot: Mapping[str, Any], vehicles: Sequence[VehicleStatus], multiline: bool) -> list[list[str]]:
    sep = "\n" if multiline else ", "
    rows = []
    for v in vehicles:
        rows.append(
            [
                str(v.sysid),
                v.role,
                _status(v),
                _mode(v, "\n" if multiline else " "),
                _position(v),
                _f(v.speed_mps),
                _f(v.heading_deg),
                _f(v.formation_error_m),
                _solve(v),
                _heard(v),
                _links(snapshot, v, sep),
                _rejected(v, sep),
            ]
        )
    return rows


def format_run(snapshot: Mapping[str, Any]) -> str:
    """``run 1a2b3c4d (paper, realtime, runs/run-paper-seed1)``: the flight a snapshot is of (its folder
    relative to the working directory when inside it); what the snapshot does not say is left out."""
    details = [str(snapshot[k]) for k in ("scenario", "clock") if snapshot.get(k)]
    out = snapshot.get("out")
    if out:
        try:
            details.append(str(Path(str(out)).relative_to(Path.cwd())))
        except (ValueError, OSError):
            details.append(str(out))
    return f"run {snapshot.get('run_id') or '?'}" + (f" ({', '.join(details)})" if details else "")


def format_header(snapshot: Mapping[str, Any]) -> str:
    """``run ID (scenario, clock, folder)   t = 12.3 / 60.0 s   real-time factor 1.00   links: ...`` (and
    every refusal of every receiver, :func:`format_refused`, ``flight ended`` at the end); the run's part only
    when the snapshot names its run."""
    t = snapshot.get("t_s")
    duration = snapshot.get("duration_s")
    parts = [format_run(snapshot)] if snapshot.get("run_id") else []
    parts.append(f"t = {_f(t)}" + ("" if duration is None else f" / {_f(duration)}") + " s")
    parts.append(f"real-time factor {_f(snapshot.get('real_time_factor'), '.2f')}")
    summary: Mapping[str, int] = snapshot.get("links_summary") or {}
    if summary:
        parts.append("links: " + ", ".join(f"{summary.get(k, 0)} {k}" for k in ("up", "degraded", "killed", "closed")))
    if snapshot.get("overruns") is not None:
        parts.append(f"overruns {snapshot['overruns']}")
    if isinstance(snapshot.get("refused"), Mapping):  # the sim plane's refusals are the ground's "sim: REASON"
        parts.append(format_refused(snapshot["refused"]))
    if snapshot.get("ended"):
        parts.append("flight ended")
    return "   ".join(parts)


def format_refused(refused: Mapping[str, Any]) -> str:
    """``refused 12 (ground 10: tlm: unsigned 9, udp tlm: unknown source 1; vehicle 2 2)``: every refusal of
    every receiver (the snapshot's ``refused``: the ground's by reason, each vehicle's total)."""
    total = 0
    parts = []
    for who, counts in refused.items():
        if isinstance(counts, Mapping):
            n = sum(int(c) for c in counts.values() if isinstance(c, int))
            detail = ", ".join(f"{reason} {c}" for reason, c in counts.items())
            if n:
                parts.append(f"{who} {n}: {detail}")
        else:
            n = int(counts) if isinstance(counts, int) else 0
            if n:
                parts.append(f"{who} {n}")
        total += n
    return f"refused {total}" + (f" ({'; '.join(parts)})" if parts else "")


# --------------------------------------------------------------------------- whole views


def format_text(snapshot: Mapping[str, Any]) -> str:
    """The snapshot as plain text: the header line, then an aligned table (no trailing newline)."""
    rows = [list(COLUMNS), *format_rows(snapshot)]
    widths = [max(len(r[i]) for r in rows) for i in range(len(COLUMNS))]
    lines = [format_header(snapshot)]
    lines += ["  ".join(cell.ljust(w) for cell, w in zip(r, widths, strict=True)).rstrip() for r in rows]
    return "\n".join(lines)


def format_table(snapshot: Mapping[str, Any]) -> Table:
    """The snapshot as a rich table (title: the header line); LOST, killed, closed and degraded are coloured."""
    table = Table(title=format_header(snapshot), title_justify="left", box=box.SIMPLE_HEAD, collapse_padding=True)
    for name in COLUMNS:  # one line per item: about 150 columns wide; a narrower terminal cuts cells (ellipsis)
        table.add_column(name, no_wrap=True)
    vehicles = vehicle_rows(snapshot)
    for v, cells in zip(vehicles, _cells(snapshot, vehicles, multiline=True), strict=True):
        styles = [""] * len(COLUMNS)
        styles[COLUMNS.index("status")] = "green" if v.alive else "bold red"
        links = cells[COLUMNS.index("links in")]
        if "closed" in links or "killed" in links:
            styles[COLUMNS.index("links in")] = "red"
        elif "degraded" in links:
            styles[COLUMNS.index("links in")] = "yellow"
        if cells[COLUMNS.index("rejected")] != "0":
            styles[COLUMNS.index("rejected")] = "yellow"
        table.add_row(*(Text(c, style=s) for c, s in zip(cells, styles, strict=True)))  # Text: no markup in the values
    return table


# --------------------------------------------------------------------------- the loop


def run_monitor(
    get_snapshot: Callable[[float], Snapshot | None],
    once: bool,
    as_json: bool,
    refresh_hz: float = 4.0,
    out: TextIO | None = None,
    *,
    err: TextIO | None = None,
    stale_after_s: float = 3.0,
) -> int:
    """Show a running flight; the exit code.

    ``get_snapshot(timeout_s)`` returns the latest snapshot, or None when none
    arrived within ``timeout_s`` (it is trusted to have waited that long: this
    loop reads no clock). The first call waits ``stale_after_s``; if it gets
    nothing, "no flight is running" goes to ``err`` (default stderr) and the
    result is 1. ``once``: print that snapshot (``as_json``: as one JSON
    object; else :func:`format_text`) to ``out`` (default stdout) and return 0.
    Otherwise draw :func:`format_table` in a :class:`rich.live.Live` view,
    polling ``refresh_hz`` times a second (``as_json``: print each new snapshot
    as one JSON line instead, and the closing line to ``err``), until Ctrl-C
    (0) or until no snapshot came for ``stale_after_s``: then 0 with "flight
    ended ..." if the last snapshot said ``"ended": true``, else 1 with "...
    the flight stopped" (on ``err``). Ctrl-C at any point returns 0.
    """
    if not refresh_hz > 0.0:
        raise ValueError(f"refresh_hz must be > 0, got {refresh_hz}")
    out = sys.stdout if out is None else out
    err = sys.stderr if err is None else err
    try:
        first = get_snapshot(stale_after_s)
    except KeyboardInterrupt:
        return 0
    if first is None:
        print(NO_FLIGHT, file=err, flush=True)
        return 1
    snap: Snapshot = first
    if once:
        print(json.dumps(snap) if as_json else format_text(snap), file=out, flush=True)
        return 0
    period = 1.0 / refresh_hz
    quiet_polls = [0]  # polls in a row that brought nothing

    def quiet_s() -> float:
        return quiet_polls[0] * period

    def poll() -> tuple[Snapshot | None, bool]:
        """The next snapshot (None for a quiet poll), and whether it has now been quiet for stale_after_s."""
        nxt = get_snapshot(period)
        if nxt is not None:
            quiet_polls[0] = 0
            return nxt, False
        quiet_polls[0] += 1
        return None, quiet_s() >= stale_after_s - 1e-9

    try:
        if as_json:
            print(json.dumps(snap), file=out, flush=True)
            while True:
                nxt, stale = poll()
                if stale:
                    break
                if nxt is not None:
                    snap = nxt
                    print(json.dumps(snap), file=out, flush=True)
        else:
            console = Console(file=out)
            with Live(
                _live_view(snap, 0.0), console=console, auto_refresh=False, redirect_stdout=False, redirect_stderr=False
            ) as live:
                while True:
                    nxt, stale = poll()
                    if stale:
                        break
                    if nxt is not None:
                        snap = nxt
                    live.update(_live_view(snap, quiet_s()), refresh=True)
    except KeyboardInterrupt:
        return 0
    t = _f(snap.get("t_s"))
    if snap.get("ended"):
        print(f"flight ended at t = {t} s", file=err if as_json else out, flush=True)  # JSON lines stay JSON
        return 0
    print(f"no snapshot from the ground for {stale_after_s:g} s: the flight stopped at t = {t} s", file=err, flush=True)
    return 1


def _live_view(snap: Mapping[str, Any], quiet_s: float) -> Table:
    table = format_table(snap)
    if quiet_s > 0.0:
        table.caption = f"no update for {quiet_s:.1f} s"
    return table


__all__ = [
    "COLUMNS",
    "format_header",
    "format_link",
    "format_rows",
    "vehicle_rows",
    "format_run",
    "format_table",
    "format_text",
    "incoming_links",
    "run_monitor",
]
