"""The report of one run, or of two side by side: summary, Table I and figures rebuilt from the logs, checked
against the run's own files.

The log is read by :mod:`sitl_formation.analysis.logread` and written by :mod:`sitl_formation.analysis.logwrite`;
this module formats and checks. It imports those, the experiment and the report; never a transport, a process
host or the command line.
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

from sitl_formation.analysis.flightlog import TWIN
from sitl_formation.analysis.logread import FlightLog, read_flight_log, record_of, summary_from_log, summary_of
from sitl_formation.analysis.report import vehicle_name

REPORT = "report"

# --------------------------------------------------------------------------- the report


def _vehicle_figures(v: dict[str, Any]) -> dict[str, float | int | None]:
    wing = v["role"] == "wingman"
    by = v.get("formation_error_rms_by_mode_m", {})
    return {
        "total cost": v["total_cost"],
        "formation error RMS [m]": v.get("formation_error_rms_m") if wing else None,
        "formation error RMS, comm [m]": by.get("comm") if wing else None,
        "formation error RMS, radar [m]": by.get("radar") if wing else None,
        "solve time median [ms]": v["solve_time_s"]["median"] * 1e3,
        "iterations": v["iterations_total"],
    }


def _fmt(x: float | int | None) -> str:
    if x is None:
        return "-"
    if isinstance(x, int):
        return str(x)
    return f"{x:.4g}" if abs(x) < 1e3 else f"{x:.1f}"


def format_vehicles(summary: dict[str, Any]) -> str:
    """The key figures of one flight, one row per vehicle (named by sysid), as Markdown."""
    names = list(_vehicle_figures(summary["vehicles"][0]))
    lines = ["| vehicle | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    for v in summary["vehicles"]:
        figs = _vehicle_figures(v)
        lines.append(f"| {vehicle_name(v['sysid'], v['role'])} | " + " | ".join(_fmt(figs[k]) for k in names) + " |")
    lines.append(
        f"| fleet | {_fmt(summary['total_cost'])} | | | | "
        f"(total {summary['total_solve_time_s'] * 1e3:.1f} ms) | {summary['total_iterations']} |"
    )
    return "\n".join(lines)


def _ratio(a: float | int | None, b: float | int | None) -> str:
    if a is None or b is None or a == 0:
        return "-"
    return f"{b / a:.4f}"


def format_side_by_side(a: dict[str, Any], b: dict[str, Any], label_a: str, label_b: str) -> str:
    """The key figures per vehicle of two flights (A communication-based, B sensor-based) and B / A, as Markdown."""
    va = {v["sysid"]: v for v in a["vehicles"]}
    vb = {v["sysid"]: v for v in b["vehicles"]}
    lines = [f"| vehicle | figure | A: {label_a} | B: {label_b} | B / A |", "|---|---|---|---|---|"]
    for s in sorted(set(va) | set(vb)):
        fa = _vehicle_figures(va[s]) if s in va else {}
        fb = _vehicle_figures(vb[s]) if s in vb else {}
        role = (va.get(s) or vb[s])["role"]
        for name in fa or fb:
            x, y = fa.get(name), fb.get(name)
            if x is None and y is None:
                continue
            lines.append(f"| {vehicle_name(s, role)} | {name} | {_fmt(x)} | {_fmt(y)} | {_ratio(x, y)} |")
    for name, key in (
        ("total cost", "total_cost"),
        ("total solve time [s]", "total_solve_time_s"),
        ("iterations", "total_iterations"),
    ):
        lines.append(f"| fleet | {name} | {_fmt(a[key])} | {_fmt(b[key])} | {_ratio(a[key], b[key])} |")
    return "\n".join(lines)


def _headline(summary: dict[str, Any], run_dir: Path) -> str:
    sc_n = summary["duration_s"]
    done = "complete" if summary.get("completed") else "NOT complete"
    lost = f", lost vehicles {summary['lost_vehicles']}" if summary.get("lost_vehicles") else ""
    return (
        f"{run_dir}: {summary['scenario']}, seed {summary['seed']}, {sc_n:.1f} s flown ({done}{lost}), "
        f"solver {summary['solver']}, {summary.get('clock')} over {summary.get('transport')}"
    )


def _rel(a: float, b: float) -> float:
    return abs(a - b) / max(abs(a), abs(b), 1e-300)


def _missing_keys(own: Any, rebuilt: Any, prefix: str = "") -> list[str]:
    """Dotted keys of ``own`` (top level and ``messages``) that ``rebuilt`` lacks."""
    out = []
    for k, v in own.items():
        if k not in rebuilt:
            out.append(prefix + k)
        elif k == "messages" and isinstance(v, dict) and isinstance(rebuilt[k], dict):
            out += _missing_keys(v, rebuilt[k], prefix + k + ".")
    return out


def _check_against(run_dir: Path, summary: dict[str, Any], t1: dict[str, Any] | None) -> list[str]:
    """Compare the rebuilt figures with the run's own summary.json / table1.json, if it has them."""
    out = []
    try:
        own = json.loads((run_dir / "summary.json").read_text())
        pairs = [("total_cost", own["total_cost"], summary["total_cost"])]
        ov = {v["sysid"]: v for v in own["vehicles"]}
        for v in summary["vehicles"]:
            o = ov.get(v["sysid"], {})
            for key in ("total_cost", "formation_error_rms_m", "formation_error_max_m"):
                if o.get(key) is not None and v.get(key) is not None:
                    pairs.append((f"{v['sysid']}.{key}", o[key], v[key]))
        ints = [("total_iterations", own["total_iterations"], summary["total_iterations"])]
    except (OSError, ValueError, KeyError, TypeError):
        return ["(the run folder has no readable summary.json to check against)"]
    worst = max(pairs, key=lambda p: _rel(p[1], p[2]))
    bad_ints = [name for name, x, y in ints if x != y]
    ok = _rel(worst[1], worst[2]) <= 1e-9 and not bad_ints
    out.append(
        f"check: {'agrees with' if ok else 'DIFFERS from'} the run's summary.json "
        f"(largest relative difference {_rel(worst[1], worst[2]):.1e}, in {worst[0]}"
        + (f"; differing: {', '.join(bad_ints)}" if bad_ints else "")
        + ")"
    )
    missing = _missing_keys(own, summary)
    if missing:
        out.append(f"not rebuilt from the log (in the run's summary.json only): {', '.join(missing)}")
    if t1 is not None:
        try:
            own_t1 = json.loads((run_dir / "table1.json").read_text())
            keys = ("cost_ratio", "time_ratio", "wingmen_cost_ratio", "iterations_ratio")
            diff = max(_rel(own_t1[k]["mean"], t1[k]["mean"]) for k in keys)
            out.append(
                f"check: Table I {'agrees with' if diff <= 1e-9 else 'DIFFERS from'} the run's table1.json "
                f"(largest relative difference {diff:.1e})"
            )
        except (OSError, ValueError, KeyError, TypeError):
            out.append("(the run folder has no readable table1.json to check Table I against)")
    return out


def _file_faults(log: FlightLog) -> list[tuple[float, str]]:
    """The faults of the log's scenario text at its own duration (see :func:`experiment.file_faults`)."""
    from sitl_formation.analysis.experiment import file_faults

    return file_faults(
        log.start["scenario_toml"],
        str(log.start.get("scenario_source", "events.jsonl")),
        log.start.get("overrides") or {},
    )


def _report_one(run_dir: Path, out: Path | None) -> str:
    from sitl_formation.analysis.experiment import table1_reason, write_run_folder
    from sitl_formation.analysis.report import format_table1

    log = read_flight_log(run_dir)
    record = record_of(log)
    summary = summary_of(log, record)
    twin_dir = run_dir / TWIN
    twin = summary_from_log(twin_dir) if twin_dir.exists() else None
    out = out if out is not None else run_dir / REPORT
    t1 = write_run_folder(out, record, summary, twin)
    lines = [_headline(summary, run_dir), "", format_vehicles(summary), ""]
    if t1 is not None:
        lines += [format_table1(t1), f"(communication-based: the twin's log in {twin_dir})", ""]
    elif table1_reason(record) is not None:
        lines += [str(table1_reason(record, _file_faults(log))), ""]
    else:
        lines += [
            f"no Table I: {twin_dir} holds no communication-based twin to compare with. Compare two runs "
            "instead: sitl-formation report COMM_RUN SENSOR_RUN",
            "",
        ]
    lines += _check_against(run_dir, summary, t1)
    from sitl_formation.analysis.figures import CONTROLS_DIR

    written = [
        "summary.json",
        *sorted(p.name for p in out.glob("fig*.png")),
        f"{CONTROLS_DIR}/ ({len(list((out / CONTROLS_DIR).glob('wingman*.png')))} wingmen)",
    ]
    if t1 is not None:
        written += ["table1.md", "table1.json"]
    lines.append(f"written to {out}: {', '.join(written)}")
    return "\n".join(lines)


def _report_pair(a_dir: Path, b_dir: Path, out: Path | None) -> str:
    from sitl_formation.analysis.experiment import table1_reason, write_json
    from sitl_formation.analysis.report import format_table1, table1

    a = summary_from_log(a_dir)
    b_log = read_flight_log(Path(b_dir))
    b_record = record_of(b_log)
    b = summary_of(b_log, b_record)
    out = out if out is not None else b_dir / f"report-vs-{a_dir.resolve().name}"
    out.mkdir(parents=True, exist_ok=True)
    reason = table1_reason(b_record, _file_faults(b_log))  # B must have had a link failure before its end
    t1 = table1([(a, b)]) if reason is None else None
    notes = [
        f"{key}: A {a[key]!r}, B {b[key]!r}" for key in ("scenario", "seed", "duration_s", "solver") if a[key] != b[key]
    ]
    if any(e["action"].startswith("kill") for e in a["link_events"]):
        notes.append("A had links killed: it is not a communication-based flight")
    side = format_side_by_side(a, b, str(a_dir), str(b_dir))
    if t1 is not None:
        text_t1 = format_table1(t1)
        (out / "table1.md").write_text(text_t1)
        write_json(out / "table1.json", t1)
        written = "table1.md, table1.json, compare.md, compare.json"
    else:
        text_t1 = f"{reason} (B, the sensor-based flight, is {b_dir})"
        for name in ("table1.md", "table1.json"):
            (out / name).unlink(missing_ok=True)
        written = "compare.md, compare.json"
    doc = "\n".join([f"# {b_dir} (B, sensor-based) against {a_dir} (A, communication-based)", "", side, ""])
    (out / "compare.md").write_text(doc)
    write_json(out / "compare.json", {"a": str(a_dir), "b": str(b_dir), "a_summary": a, "b_summary": b, "table1": t1})
    lines = [f"A (communication-based): {_headline(a, a_dir)}", f"B (sensor-based):        {_headline(b, b_dir)}"]
    lines += [f"note: A and B differ in {n}" for n in notes]
    lines += ["", side, "", text_t1, f"written to {out}: {written}"]
    return "\n".join(lines)


def report(run_dirs: Sequence[Path], out: Path | None = None) -> str:
    """Rebuild the report of one run (summary.json, figures, Table I against its ``twin/``) into ``out``
    (default ``RUN_DIR/report/``), or compare two runs A (communication-based) and B (sensor-based)
    into ``out`` (default ``B/report-vs-<A's name>/``). Returns the text to print; :class:`LogError`
    if a run folder cannot be read."""
    dirs = [Path(d) for d in run_dirs]
    if len(dirs) == 1:
        return _report_one(dirs[0], out)
    if len(dirs) == 2:
        return _report_pair(dirs[0], dirs[1], out)
    raise ValueError(f"report takes one or two run folders, got {len(dirs)}")
