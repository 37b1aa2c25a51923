"""Faults that must not kill, in real time over real processes: a dead leader is lost and then orbited, a
vehicle's v2v port taken during a hard outage, a wingman frozen for a long stretch.

Every flight starts through the ``run_flight`` fixture (tests/helpers.py) and is judged on sim time: the
tlog's truth frames (what each vehicle flew, tick by tick, with its mode) and the run folder's summary and
events, never the wall clock.
"""

from __future__ import annotations

import json
import math
import os
import signal
import socket
import subprocess
import sys
from typing import Any

from helpers import wait_for

from sitl_formation.analysis.logread import read_truth
from sitl_formation.names import MODE_CODES

TS_S = 0.1
HOLD_S = 3.0
ORBIT_M = 160.0
# the fields of a truth frame (flightlog.TRUTH_FIELDS): k, then the state at t_k [V, psi, x, y], ...; the mode last
K, PSI, X, Y = 0, 2, 3, 4


def _mode_ticks(rows: dict[int, tuple[float, ...]], mode: str) -> list[int]:
    return sorted(k for k, r in rows.items() if int(round(r[-1])) == MODE_CODES[mode])


def test_a_killed_leader_is_lost_by_both_wingmen_who_hold_then_orbit(run_flight: Any) -> None:
    ln = run_flight(
        "paper",
        "--clock",
        "realtime",
        "--transport",
        "udp",
        "--duration",
        "26",
        "--no-twin",
        "--set",
        f"lost_leader.hold_s={HOLD_S}",
        "--set",
        f"lost_leader.orbit_radius_m={ORBIT_M}",
    )
    ln.wait_started()
    ln.wait_sim_time(3.0)
    os.killpg(ln.children()["vehicle-1"], signal.SIGKILL)
    rc, out = ln.wait()
    assert rc == 0, out
    truth, _ = read_truth(ln.out / "flight.tlog")
    t_dead = (max(truth[1]) + 1) * TS_S  # the leader's last tick flown
    events = ln.events()
    withheld = [e for e in events if e["event"] == "truth_withheld"]
    assert [e["sysid"] for e in withheld] == [1]
    assert t_dead + 3.0 < withheld[0]["t_s"] <= t_dead + 3.0 + 0.2 + 1e-9  # the ground's loss timeout (3 s)
    for s in (2, 3):
        rows = truth[s]
        assert max(rows) == 259  # the wingmen flew the whole flight
        lost = [k for k in _mode_ticks(rows, "lost") if k * TS_S > t_dead]
        assert lost, f"wingman {s} never lost its dead leader"
        t_lost = lost[0] * TS_S
        assert withheld[0]["t_s"] <= t_lost <= withheld[0]["t_s"] + 2.5  # its radar track dropped (1 s), then lost
        assert lost == list(range(lost[0], 260))  # and lost it stays: nothing brings a ghost back
        assert not [k for k in _mode_ticks(rows, "radar") if k > lost[0]]
        # the hold: straight on; then the orbit: a right-hand circle about where the hold ended
        k_orbit = lost[0] + int(round(HOLD_S / TS_S)) + 1
        centre = rows[k_orbit][X], rows[k_orbit][Y]
        turn = 0.0
        for k in range(k_orbit + 1, 260):
            d = (rows[k][PSI] - rows[k - 1][PSI] + math.pi) % (2 * math.pi) - math.pi
            turn += d
            assert math.hypot(rows[k][X] - centre[0], rows[k][Y] - centre[1]) <= ORBIT_M * 1.5
        assert turn > math.radians(60.0), f"wingman {s} turned {math.degrees(turn):.0f} deg in its orbit"
    s_json = json.loads((ln.out / "summary.json").read_text())
    assert s_json["lost_vehicles"] == [1] and s_json["completed"]  # the flight flew to its end without it
    assert s_json["completion"]["flight"] == "flown to its end" and s_json["duration_s"] == 26.0
    (gap,) = s_json["gaps"]["1"]
    assert math.isclose(gap["from_s"], t_dead, abs_tol=1e-9) and gap["to_s"] == 26.0 and "lost for good" in gap["why"]
    ln.assert_all_gone()


def _link(*args: str) -> str:
    r = subprocess.run(
        [sys.executable, "-m", "sitl_formation", "link", *args], capture_output=True, text=True, timeout=30
    )
    assert r.returncode == 0, r.stderr
    return r.stdout


def test_a_v2v_port_squatted_during_a_hard_outage_is_retried_and_the_vehicle_flies_on(run_flight: Any) -> None:
    from sitl_formation.transport.udp_bus import vehicle_ports

    ln = run_flight("paper", "--clock", "realtime", "--transport", "udp", "--duration", "16", "--no-twin")
    ln.wait_started()
    ln.wait_sim_time(3.0)
    port = vehicle_ports(int(ln.registry()["udp_base_port"]), 2)["v2v"]
    _link("kill", "--hard", "--from", "2", "--run-id", ln.run_id)
    squatter = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    try:
        wait_for("vehicle 2's v2v port given up", lambda: _bound(squatter, port), timeout_s=30.0)
        _link("restore", "--hard", "--from", "2", "--run-id", ln.run_id)
        wait_for("the refused reopen", lambda: any(e["event"] == "v2v_fault" for e in ln.events()), timeout_s=30.0)
        t_freed = ln.sim_time()
    finally:
        squatter.close()  # the squatter goes away: the next try opens it
    rc, out = ln.wait()
    assert rc == 0, out
    assert "vehicle-2 ended" not in out  # alive to the end
    events = ln.events()
    (fault,) = [e for e in events if e["event"] == "v2v_fault"]
    assert fault["sysid"] == 2 and "already in use" in fault["fault"]
    (back,) = [e for e in events if e["event"] == "v2v_reopened"]
    assert back["sysid"] == 2 and t_freed is not None and back["t_s"] <= t_freed + 2.0  # its next try (each 1 s)
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["completed"] and s["lost_vehicles"] == [] and s["gaps"] == {}
    ln.assert_all_gone()


def _bound(sock: socket.socket, port: int) -> bool:
    try:
        sock.bind(("127.0.0.1", port))
    except OSError:
        return False
    return True


def test_a_wingman_frozen_for_12_s_is_lost_then_back_and_coasts_the_ticks_it_missed(run_flight: Any) -> None:
    # Frozen far past the loss timeout (lost, then back): the summary still covers the whole flight.
    ln = run_flight("paper", "--clock", "realtime", "--duration", "24", "--no-twin")
    ln.wait_started()
    ln.wait_sim_time(3.0)
    pid = ln.children()["vehicle-3"]
    os.killpg(pid, signal.SIGSTOP)
    try:
        t_stop = ln.sim_time()
        ln.wait_sim_time(15.0)
        t_cont = ln.sim_time()
    finally:
        os.killpg(pid, signal.SIGCONT)
    assert t_stop is not None and t_cont is not None and t_cont - t_stop >= 11.5  # 12 s of sim time
    rc, out = ln.wait()
    assert rc == 0, out
    s = json.loads((ln.out / "summary.json").read_text())
    assert s["completed"] and s["duration_s"] == 24.0 and s["completion"]["flight"] == "flown to its end"
    assert [v["sysid"] for v in s["vehicles"]] == [1, 2, 3]  # the whole flight, every vehicle
    truth, _ = read_truth(ln.out / "flight.tlog")
    for sysid in (1, 2, 3):  # the gaps are exactly the ticks missing from the log, each with why
        missing = sorted(set(range(240)) - set(truth[sysid]))
        marked = [
            k for g in s["gaps"].get(str(sysid), []) for k in range(round(g["from_s"] / TS_S), round(g["to_s"] / TS_S))
        ]
        assert marked == missing, sysid
        assert all(g["why"] and g["ticks"] > 0 for g in s["gaps"].get(str(sysid), []))
    assert s["completion"]["vehicles"]["1"] == "whole flight"
    frozen = s["completion"]["vehicles"]["3"]
    lost = [x for x in s["supervisor"]["lost_vehicles"] if x["sysid"] == 3]
    assert lost and lost[0]["back_at_s"] is not None  # lost while frozen, back after
    # back, it skipped to the newest tick and coasted the 12 s it was frozen (its airframe flew on under the
    # command it held): the record has no gap, and the ticks say how many it coasted
    assert frozen == "whole flight" or frozen.endswith("ticks (gaps)")
    # the sim time it was frozen, as the ground saw it (+- 0.5 s), and on a loaded machine the vehicle may come
    # back later still than the SIGCONT
    frozen_ticks = (t_cont - t_stop) / TS_S
    assert frozen_ticks - 10 <= s["ticks"]["coasted"]["3"] <= frozen_ticks + 30, (s["ticks"]["coasted"], frozen_ticks)
    ln.assert_all_gone()
