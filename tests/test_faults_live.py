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
from typing import Any

from sitl_formation.logreport import read_truth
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
        assert withheld[0]["t_s"] <= t_lost <= withheld[0]["t_s"] + 1.5  # the radar track dropped (1 s)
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
    assert 1 in s_json["lost_vehicles"]
    ln.assert_all_gone()
