"""The live monitor: text and table rendering of a status snapshot, and the loop's exits."""

import io
import json
from pathlib import Path

import pytest
from rich.console import Console

from ground.supervisor import Supervisor
from sitl_formation.config.load import load_scenario
from sitl_formation.launch.monitor import (
    COLUMNS,
    format_link,
    format_rows,
    format_table,
    format_text,
    incoming_links,
    run_monitor,
)

SHORT = Path(__file__).parent / "scenarios" / "short.toml"


def link(state, loss=0.0, latency_s=0.0):
    return {"state": state, "loss": loss, "latency_s": latency_s}


def row(sysid, role, **kw):
    v = {
        "sysid": sysid,
        "role": role,
        "follows": None if role == "leader" else 1,
        "alive": True,
        "lost_since_s": None,
        "mode": None,
        "modes": {},
        "position_m": [100.0 * sysid, -20.5],
        "true_position_m": [100.0 * sysid, -20.0],
        "speed_mps": 25.0 + sysid,
        "heading_deg": 10.0 * sysid,
        "formation_error_m": None,
        "formation_error_t_s": None,
        "k": 123,
        "solve_time_ms": 3.25,
        "solve_time_ms_median": 2.75,
        "iterations": 4,
        "last_heard_s_ago": 0.1,
        "last_heard_wall_s_ago": 0.05,
        "rejected": {},
        "refused_v2v": 0,
        "v2v": {"sent": 10, "delivered": 9, "dropped": 1},
        "links": {},
    }
    v.update(kw)
    return v


def snapshot(**kw):
    snap = {
        "t_s": 12.3,
        "real_time_factor": 0.98,
        "duration_s": 60.0,
        "ended": False,
        "vehicles": [
            row(1, "leader", links={"2": link("up"), "3": link("killed")}),
            row(
                2,
                "wingman",
                mode="radar",
                modes={"1": "radar"},
                formation_error_m=4.56,
                links={"1": link("degraded", 0.3, 0.2), "3": link("up")},
                rejected={"bad_signature": 2, "replay": 1},
                refused_v2v=5,
            ),
            row(
                3,
                "wingman",
                alive=False,
                lost_since_s=8.1,
                mode="comm",
                modes={"1": "comm"},
                formation_error_m=7.89,
                last_heard_s_ago=4.2,
                links={"1": link("closed"), "2": link("up")},
            ),
        ],
        "links_summary": {"up": 3, "degraded": 1, "killed": 1, "closed": 1, "total": 6},
    }
    snap.update(kw)
    return snap


def lines_of(text, sysid):
    return next(line for line in text.splitlines()[2:] if line.split()[0] == str(sysid))


def test_format_link():
    assert format_link(link("up")) == "up"
    assert format_link(link("killed", 0.3, 0.2)) == "killed"
    assert format_link(link("closed")) == "closed"
    assert format_link(link("degraded", 0.3, 0.2)) == "degraded 30% 0.2 s"
    assert format_link(link("degraded", 0.05, 0.0)) == "degraded 5%"
    assert format_link(link("degraded", 0.0, 1.5)) == "degraded 1.5 s"


def test_format_text_has_a_header_and_every_vehicle_field():
    text = format_text(snapshot())
    header, columns = text.splitlines()[:2]
    assert "t = 12.3 / 60.0 s" in header and "real-time factor 0.98" in header
    assert "3 up, 1 degraded, 1 killed, 1 closed" in header and "ended" not in header
    assert columns.split()[:3] == ["id", "role", "status"]
    one, two, three = (lines_of(text, s) for s in (1, 2, 3))
    for part in ("leader", "alive", "(100.0, -20.5)", "26.0", "10.0", "3.2 (med 2.8)", "0.1 s ago", "2 up", "3 killed"):
        assert part in one, part
    for part in (
        "wingman",
        "alive",
        "1:radar",
        "(200.0, -20.5)",
        "27.0",
        "20.0",
        "4.6",
        "1 degraded 30% 0.2 s",
        "3 up",
        "bad_signature 2, replay 1; v2v refused 5",
    ):
        assert part in two, part
    for part in ("LOST since 8.1 s", "1:comm", "7.9", "4.2 s ago", "1 closed", "2 up"):
        assert part in three, part
    assert "alive" not in three


def test_format_text_of_nothing_known_yet():
    snap = snapshot(
        vehicles=[
            row(
                2,
                "wingman",
                position_m=None,
                speed_mps=None,
                heading_deg=None,
                solve_time_ms=None,
                solve_time_ms_median=None,
                last_heard_s_ago=None,
            )
        ],
        ended=True,
        overruns=3,
    )
    text = format_text(snap)
    assert "flight ended" in text.splitlines()[0] and "overruns 3" in text.splitlines()[0]
    assert "never" in lines_of(text, 2) and lines_of(text, 2).split()[2:9] == ["alive", "-", "-", "-", "-", "-", "-"]


def test_format_table_renders_every_vehicle():
    console = Console(record=True, width=160)
    console.print(format_table(snapshot()))
    out = console.export_text()
    assert "real-time factor 0.98" in out
    for name in COLUMNS:
        assert name in out, name
    body = out.splitlines()
    for sysid in (1, 2, 3):
        assert any(line.strip("│ ").startswith(f"{sysid} ") for line in body), sysid
    for marker in ("LOST since 8.1 s", "killed", "degraded 30% 0.2 s", "closed", "1:radar"):
        assert marker in out, marker


def compact(snap):
    """``snap`` as the ground sends it: rows list only the links that differ from ``link_default`` (up)."""
    default = link("up")
    vehicles = [
        {
            **v,
            "links": {
                p: ({"state": lk["state"]} | {k: lk[k] for k in ("loss", "latency_s") if lk[k]})
                for p, lk in v["links"].items()
                if lk != default
            },
        }
        for v in snap["vehicles"]
    ]
    return {**snap, "vehicles": vehicles, "link_default": default}


def test_links_not_listed_are_the_snapshots_link_default():
    full, small = snapshot(), compact(snapshot())
    assert small["vehicles"][0]["links"] == {"3": {"state": "killed"}}  # 2 -> 1 is up: not listed
    assert format_text(small) == format_text(full)
    for multiline in (False, True):
        assert format_rows(small, multiline) == format_rows(full, multiline)
    assert incoming_links(small, small["vehicles"][1]) == [("1", link("degraded", 0.3, 0.2)), ("3", link("up"))]
    rows = [row(1, "leader", links={"2": {"state": "up"}}), row(2, "wingman"), row(3, "wingman")]
    killed_default = {**small, "link_default": link("killed"), "vehicles": rows}
    assert "2 up, 3 killed" in lines_of(format_text(killed_default), 1)
    assert "1 killed, 3 killed" in lines_of(format_text(killed_default), 2)


def test_a_supervisor_snapshot_renders():
    sup = Supervisor(load_scenario(SHORT))
    sup.on_link(0, "degrade", 1, 2, 0.25, 0.5)
    snap = sup.snapshot(0, 1.0, 0.0)
    text = format_text(snap)
    assert "1 degraded 25% 0.5 s, 3 up" in lines_of(text, 2)
    assert "2 up, 3 up" in lines_of(text, 1)  # links up: the default, listed in no row, shown in every one
    console = Console(record=True, width=160)
    console.print(format_table(snap))
    assert "degraded 25% 0.5 s" in console.export_text()


class Feed:
    """A fake ``get_snapshot``: hands out the given snapshots, then None (as if it had waited each timeout)."""

    def __init__(self, snaps, then=None):
        self.snaps = list(snaps)
        self.then = then
        self.timeouts = []

    def __call__(self, timeout_s):
        self.timeouts.append(timeout_s)
        if self.snaps:
            return self.snaps.pop(0)
        if self.then is not None:
            raise self.then
        return None


def test_once_json_prints_the_snapshot():
    out = io.StringIO()
    snap = snapshot()
    assert run_monitor(Feed([snap]), once=True, as_json=True, out=out) == 0
    assert json.loads(out.getvalue()) == snap


def test_once_text_prints_format_text():
    out = io.StringIO()
    assert run_monitor(Feed([snapshot()]), once=True, as_json=False, out=out) == 0
    assert out.getvalue() == format_text(snapshot()) + "\n"


@pytest.mark.parametrize("once", [True, False])
def test_no_flight_says_so_and_fails(once):
    out, err = io.StringIO(), io.StringIO()
    feed = Feed([])
    assert run_monitor(feed, once=once, as_json=False, out=out, err=err) == 1
    assert err.getvalue() == "no flight is running\n" and out.getvalue() == ""
    assert feed.timeouts == [3.0]


def test_live_loop_ends_quietly_after_the_flight_ended():
    out, err = io.StringIO(), io.StringIO()
    snaps = [snapshot(t_s=t) for t in (1.0, 1.25, 1.5)] + [snapshot(t_s=1.75, ended=True)]
    feed = Feed(snaps)
    assert run_monitor(feed, once=False, as_json=False, refresh_hz=100.0, out=out, err=err) == 0
    assert feed.timeouts[0] == 3.0 and set(feed.timeouts[1:]) == {0.01}
    assert len(feed.timeouts) == 4 + 300  # the snapshots, then 3 s of quiet polls
    text = out.getvalue()
    assert "t = 1.8 / 60.0 s" in text and "flight ended" in text  # the last table drawn
    assert text.rstrip().endswith("flight ended at t = 1.8 s") and err.getvalue() == ""


def test_live_loop_fails_when_the_ground_goes_quiet_before_the_end():
    out, err = io.StringIO(), io.StringIO()
    assert (
        run_monitor(Feed([snapshot(), snapshot(t_s=12.5)]), once=False, as_json=False, refresh_hz=4.0, out=out, err=err)
        == 1
    )
    assert "no snapshot from the ground for 3 s: the flight stopped at t = 12.5 s" in err.getvalue()


def test_live_loop_ctrl_c_is_a_clean_exit():
    out = io.StringIO()
    assert (
        run_monitor(Feed([snapshot()], then=KeyboardInterrupt()), once=False, as_json=False, out=out, err=io.StringIO())
        == 0
    )


def test_live_json_prints_one_line_per_snapshot():
    out, err = io.StringIO(), io.StringIO()
    snaps = [snapshot(t_s=1.0), snapshot(t_s=2.0, ended=True)]
    assert run_monitor(Feed(snaps), once=False, as_json=True, refresh_hz=50.0, out=out, err=err) == 0
    assert [json.loads(line) for line in out.getvalue().splitlines()] == snaps
    assert err.getvalue() == "flight ended at t = 2.0 s\n"


def test_refresh_rate_must_be_positive():
    with pytest.raises(ValueError, match="refresh_hz"):
        run_monitor(Feed([snapshot()]), once=False, as_json=False, refresh_hz=0.0)


def test_every_refusal_of_every_receiver_is_in_the_header() -> None:
    from sitl_formation.launch.monitor import format_header, format_refused

    refused = {"ground": {"tlm: unsigned": 9, "udp tlm: unknown source": 1}, "vehicle 2": 2, "vehicle 3": 0}
    line = format_refused(refused)
    assert line == "refused 12 (ground 10: tlm: unsigned 9, udp tlm: unknown source 1; vehicle 2 2)"
    assert format_refused({"ground": {}, "vehicle 2": 0}) == "refused 0"
    assert line in format_header({"t_s": 1.0, "refused": refused})
    assert "refused" not in format_header({"t_s": 1.0})  # a ground that does not count them says nothing
