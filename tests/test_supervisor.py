"""The ground's supervisor: vehicle loss from HEARTBEAT age on sim time, modes, formation error, links, refusals."""

import json
import math
import tomllib
from collections import Counter
from pathlib import Path

import numpy as np
import pytest

import ground.supervisor as supervisor_module
from ground.supervisor import Supervisor
from sitl_formation.analysis.flightlog import MODE_CODES
from sitl_formation.config.load import load_scenario, scenario_from_dict, scenario_text
from sitl_formation.config.scenario import initial_state
from sitl_formation.messages.codec import Decoder, Encoder
from sitl_formation.messages.sim import TickDone, V2VCounts, as_state
from sitl_formation.messages.types import PeerReport

SHORT = (
    Path(__file__).parent / "scenarios" / "short.toml"
)  # 1 leader, wingmen 2 and 3; kill all at 10 s, restore at 16 s
TICK_MS = 100
KEY = bytes(range(32))


def true_state(sysid, k):
    """A made-up true state [V, psi, x, y] of vehicle ``sysid`` at tick ``k``."""
    lead = [25.0, 0.3, 2.5 * k, 1.0 * k]
    if sysid == 1:
        return lead
    return [24.0 + sysid, 0.25, lead[2] - 40.0 - sysid, lead[3] + (-45.0 if sysid == 2 else 52.0)]


def estimate(sysid, k):
    x = true_state(sysid, k)
    return [x[0] + 0.5, x[1] - 0.01, x[2] + 1.5, x[3] - 2.0]


def done_msg(sysid, k, rejected=0, solve_time_s=None):
    return TickDone(
        sysid=sysid,
        k=k,
        x=as_state(true_state(sysid, k)),
        x_next=as_state(true_state(sysid, k + 1)),
        x_est=as_state(estimate(sysid, k)),
        u=(0.1, -0.2),
        u_solver=(0.1, -0.2),
        solve_time_s=0.001 * (1 + k % 5) if solve_time_s is None else solve_time_s,
        iterations=3,
        mode=None if sysid == 1 else "comm",
        published=True,
        delivered=2,
        rejected=rejected,
        v2v=V2VCounts(2 * (k + 1), 2 * k, 0),
    )


class Flight:
    """Vehicles that send telemetry (reports each tick, HEARTBEAT at 1 Hz) through the ground's decoder."""

    def __init__(self, lost_after_s=3.0):
        self.sc = load_scenario(SHORT)
        self.sup = Supervisor(self.sc, lost_after_s=lost_after_s)
        self.enc = {s: Encoder(s, 1) for s in (1, 2, 3)}
        self.dec = Decoder(None, own_sysid=255)
        self.events = []

    def frames(self, sysid, k, status=()):
        t_ms = k * TICK_MS
        e = self.enc[sysid]
        out = e.report(PeerReport.make(sysid, t_ms, np.array(estimate(sysid, k)), np.zeros((3, 2))))
        if k % 10 == 0:
            out += e.heartbeat(MODE_CODES["comm" if sysid != 1 else None])
        for text in status:
            out += e.statustext(text)
        return out

    def tick(self, k, senders=(1, 2, 3), status=None, quiet=(), behind=None):
        """Tick k: the ground's advance, then what every sender says (:meth:`hear`)."""
        new = self.sup.advance(k * TICK_MS, 0.05 * k)
        self.events += new
        self.hear(k, senders, status, quiet, behind)
        return new

    def hear(self, k, senders=(1, 2, 3), status=None, quiet=(), behind=None):
        """What every sender says at tick k: its telemetry (none from ``quiet`` ones) and its done message,
        of tick k, or of ``behind[sysid]`` ticks before (its messages arrive that late)."""
        wall = 0.05 * k
        for s in senders:
            j = k - (behind or {}).get(s, 0)
            if s not in quiet:
                self.sup.on_telemetry(self.dec.feed(self.frames(s, j, (status or {}).get(s, ()))), wall)
            self.sup.on_done(done_msg(s, j))

    def fly(self, ks, **kw):
        return [e for k in ks for e in self.tick(k, **kw)]


def vehicle(snap, sysid):
    return next(v for v in snap["vehicles"] if v["sysid"] == sysid)


def test_vehicle_lost_after_lost_after_s_of_silence_and_back_when_it_is_heard_again():
    f = Flight()
    assert f.fly(range(0, 56)) == []  # every vehicle heard; vehicle 3's last HEARTBEAT is at k = 50 (5.0 s)
    # vehicle 3 goes silent after k = 55 (its last tick-done, 5.5 s): 3.0 s after it, it is not lost yet ...
    assert f.fly(range(56, 86), senders=(1, 2)) == []
    snap = f.sup.snapshot(85 * TICK_MS, 1.0, 4.0)
    assert vehicle(snap, 3)["alive"] is True
    assert vehicle(snap, 3)["last_heard_s_ago"] == pytest.approx(3.0)  # its last report: 5.5 s
    # ... and lost at the first tick it is more than 3.0 s old
    assert f.tick(86, senders=(1, 2)) == [
        {"event": "vehicle_lost", "t_s": 8.6, "sysid": 3, "last_heartbeat_s": 5.0, "source": "heartbeat"}
    ]
    assert f.fly(range(87, 115), senders=(1, 2)) == []  # once
    snap = f.sup.snapshot(114 * TICK_MS, 1.0, 5.7)
    v3 = vehicle(snap, 3)
    assert (v3["alive"], v3["lost_since_s"]) == (False, 8.6)
    assert v3["last_heard_s_ago"] == pytest.approx(11.4 - 5.5)
    assert v3["last_heard_wall_s_ago"] == pytest.approx(5.7 - 0.05 * 55)
    assert all(vehicle(snap, s)["alive"] for s in (1, 2))
    # it talks again at k = 115: back with what it says of that tick (taken after the ground's advance of 115)
    assert f.tick(115) == []
    assert f.tick(116) == [{"event": "vehicle_back", "t_s": 11.5, "sysid": 3, "lost_s": pytest.approx(2.9)}]
    assert f.fly(range(117, 200)) == []
    snap = f.sup.snapshot(199 * TICK_MS, 1.0, 10.0)
    assert vehicle(snap, 3)["alive"] is True and vehicle(snap, 3)["lost_since_s"] is None
    assert f.sup.summary()["lost_vehicles"] == [{"sysid": 3, "lost_at_s": 8.6, "back_at_s": 11.5}]


def test_a_vehicle_whose_telemetry_stops_but_whose_tick_dones_come_is_late_not_lost():
    # a real-time fleet over its machine's capacity: the ground's telemetry falls behind (or is dropped),
    # its tick-dones still come: the vehicle flies, and the ground does not give it up
    f = Flight()
    assert f.fly(range(0, 20)) == []
    f.fly(range(20, 120), quiet=(3,))
    assert f.events == [] and f.sup.summary()["lost_vehicles"] == []
    f.fly(range(120, 160), senders=(1, 2))  # and silent on both: lost
    assert [e["event"] for e in f.events] == ["vehicle_lost"] and f.events[0]["sysid"] == 3


def test_a_vehicle_whose_messages_arrive_seconds_late_is_late_not_lost():
    # its messages queued behind a busy machine: every tick the ground hears it, of a tick 5 s before
    f = Flight()
    assert f.fly(range(0, 50)) == []
    f.fly(range(50, 150), behind={3: 50})
    assert f.events == [] and f.sup.summary()["lost_vehicles"] == []
    assert vehicle(f.sup.snapshot(149 * TICK_MS, 1.0, 7.5), 3)["alive"] is True
    f.fly(range(150, 190), senders=(1, 2))  # then nothing more of it arrives: 3 s on, lost
    assert [(e["event"], e["sysid"], e["t_s"]) for e in f.events] == [("vehicle_lost", 3, 18.0)]


def test_a_ground_whose_own_loop_is_late_does_not_take_the_vehicles_it_hears_for_silent():
    # the ground's flight loop stalls from 1 s to 5 s (its clock then jumps ahead); the vehicles fly on and
    # their messages, of the ticks they fly, arrive all along
    f = Flight()
    assert f.fly(range(0, 10)) == []
    for k in range(10, 50):
        f.hear(k)  # no advance of the ground's meanwhile
    assert f.fly(range(50, 60)) == [] and f.sup.summary()["lost_vehicles"] == []


def test_a_vehicle_never_heard_is_lost_lost_after_s_from_the_start():
    f = Flight(lost_after_s=2.0)
    assert f.fly(range(0, 21), senders=(1, 2)) == []
    assert vehicle(f.sup.snapshot(20 * TICK_MS, 1.0, 1.0), 3)["last_heard_s_ago"] is None
    assert f.tick(21, senders=(1, 2)) == [
        {"event": "vehicle_lost", "t_s": 2.1, "sysid": 3, "last_heartbeat_s": None, "source": "heartbeat"}
    ]


def test_a_loss_noticed_by_a_snapshot_is_reported_by_the_next_advance():
    f = Flight()
    f.fly(range(0, 5))
    snap = f.sup.snapshot(50 * TICK_MS, 1.0, 1.0)  # the ground's clock jumped: nobody beat since 0.0 s
    assert not any(v["alive"] for v in snap["vehicles"])
    events = f.sup.advance(50 * TICK_MS, 1.0)
    assert sorted(e["sysid"] for e in events) == [1, 2, 3] and {e["t_s"] for e in events} == {5.0}
    assert f.sup.advance(51 * TICK_MS, 1.0) == []


def test_mode_from_statustext_and_heartbeat():
    f = Flight()
    f.fly(range(0, 3))
    snap = f.sup.snapshot(2 * TICK_MS, 1.0, 0.1)
    assert vehicle(snap, 2)["mode"] == "comm" and vehicle(snap, 2)["modes"] == {"1": "comm"}  # from the HEARTBEAT
    assert vehicle(snap, 1)["mode"] is None and vehicle(snap, 1)["modes"] == {}
    f.tick(3, status={2: ["2: leader 1 -> radar"], 3: ["3: leader 1 -> lost", "3: leader 2 -> radar"]})
    f.tick(4, status={2: ["hello", "3: leader 1 -> comm"]})  # not a mode line of its own: ignored
    snap = f.sup.snapshot(4 * TICK_MS, 1.0, 0.2)
    assert (vehicle(snap, 2)["mode"], vehicle(snap, 2)["modes"]) == ("radar", {"1": "radar"})
    assert (vehicle(snap, 3)["mode"], vehicle(snap, 3)["modes"]) == ("lost", {"1": "lost", "2": "radar"})


def test_a_wingman_following_a_wingman_names_it_and_is_judged_against_the_leader():
    f = Flight()
    f.sc = load_scenario(SHORT, overrides={"vehicles[2].follows": 2})
    assert f.sc.vehicle(3).follows == 2
    f.sup = Supervisor(f.sc, lost_after_s=3.0)
    f.fly(range(0, 3))
    snap = f.sup.snapshot(2 * TICK_MS, 1.0, 0.1)
    three = vehicle(snap, 3)
    assert three["follows"] == 2 and three["mode"] == "comm" and three["modes"] == {"2": "comm"}  # "2:comm"
    f.tick(3, status={3: ["3: leader 2 -> radar"]})
    three = vehicle(f.sup.snapshot(3 * TICK_MS, 1.0, 0.2), 3)
    assert (three["mode"], three["modes"]) == ("radar", {"2": "radar"})
    slot = f.sc.vehicle(3).slot_m
    assert slot is not None
    lead, x = true_state(1, 3), true_state(3, 3)
    want = math.hypot(
        x[2] - (lead[2] + slot[0] * math.cos(lead[1]) - slot[1] * math.sin(lead[1])),
        x[3] - (lead[3] + slot[0] * math.sin(lead[1]) + slot[1] * math.cos(lead[1])),
    )
    assert three["formation_error_m"] == pytest.approx(want, abs=1e-3)


def test_position_speed_heading_from_telemetry_and_truth_from_done():
    f = Flight()
    f.fly(range(0, 8))
    v2 = vehicle(f.sup.snapshot(7 * TICK_MS, 1.0, 0.4), 2)
    est = np.float32(estimate(2, 7))
    assert v2["position_m"] == [round(float(est[2]), 3), round(float(est[3]), 3)]  # mm
    assert v2["speed_mps"] == round(float(est[0]), 3)
    assert v2["heading_deg"] == pytest.approx(math.degrees(float(est[1])), abs=5e-4)
    assert v2["true_position_m"] == true_state(2, 7)[2:]
    assert v2["k"] == 7 and v2["iterations"] == 3
    assert v2["solve_time_ms"] == pytest.approx(3.0)  # 0.001 * (1 + 7 % 5) s
    assert v2["solve_time_ms_median"] == pytest.approx(2.5)  # median of 1 2 3 4 5 1 2 3 ms
    assert v2["v2v"] == {"sent": 16, "delivered": 14, "dropped": 0}


def test_solve_time_median_runs_over_the_last_50_ticks():
    sup = Supervisor(load_scenario(SHORT))
    for k in range(60):
        sup.on_done(done_msg(2, k, solve_time_s=1.0 if k < 10 else 0.002))
    sup.on_done(done_msg(2, 5, solve_time_s=9.0))  # a late message of an old tick changes nothing shown
    v2 = vehicle(sup.snapshot(5900, 1.0, 0.0), 2)
    assert (v2["k"], v2["solve_time_ms"], v2["solve_time_ms_median"]) == (59, 2.0, 2.0)


def test_formation_error_is_the_distance_to_the_slot_around_the_true_leader_of_the_same_tick():
    f = Flight()
    f.fly(range(0, 10))
    f.sup.on_done(done_msg(2, 10))  # wingman 2 is a tick ahead: paired with the leader's tick 9
    snap = f.sup.snapshot(10 * TICK_MS, 1.0, 0.5)
    for sysid, k in ((2, 9), (3, 9)):
        fwd, right = f.sc.vehicle(sysid).slot_m
        _, psi, xl, yl = true_state(1, k)
        slot = (xl + fwd * math.cos(psi) - right * math.sin(psi), yl + fwd * math.sin(psi) + right * math.cos(psi))
        _, _, x, y = true_state(sysid, k)
        v = vehicle(snap, sysid)
        assert v["formation_error_m"] == pytest.approx(math.hypot(x - slot[0], y - slot[1]), abs=5e-4)  # mm
        assert v["formation_error_t_s"] == pytest.approx(k / 10)
    assert vehicle(snap, 2)["k"] == 10
    assert vehicle(snap, 1)["formation_error_m"] is None


def links_of(snap):
    """Every directed link (src, dst): link_default, updated with what dst's row lists for src."""
    ids = [v["sysid"] for v in snap["vehicles"]]
    for v in snap["vehicles"]:
        assert set(v["links"]) <= {str(p) for p in ids if p != v["sysid"]}
        assert all(link != snap["link_default"] for link in v["links"].values())  # only what differs
    return {
        (p, v["sysid"]): {**snap["link_default"], **v["links"].get(str(p), {})}
        for v in snap["vehicles"]
        for p in ids
        if p != v["sysid"]
    }


def test_link_states_after_kill_degrade_restore_and_hard_kill():
    f = Flight()
    sup = f.sup
    snap = sup.snapshot(9900, 1.0, 0.0)
    assert {link["state"] for link in links_of(snap).values()} == {"up"}
    assert snap["link_default"] == {"state": "up", "loss": 0.0, "latency_s": 0.0}
    assert all(v["links"] == {} for v in snap["vehicles"])  # every link is the default: none listed
    assert snap["links_summary"] == {"up": 6, "degraded": 0, "killed": 0, "closed": 0, "total": 6}
    # the scenario's kill of every link at 10 s, and a runtime degrade of a killed link (it stays killed)
    sup.on_link(12_000, "degrade", 2, 3, 0.3, 0.2)
    assert {link["state"] for link in links_of(sup.snapshot(11_900, 1.0, 0.0)).values()} == {"killed"}
    snap = sup.snapshot(12_000, 1.0, 0.0)
    links = links_of(snap)
    assert {link["state"] for link in links.values()} == {"killed"}
    assert links[(2, 3)] == {"state": "killed", "loss": 0.3, "latency_s": 0.2}
    assert snap["link_default"] == {"state": "killed", "loss": 0.0, "latency_s": 0.0}
    assert vehicle(snap, 3)["links"] == {"2": {"state": "killed", "loss": 0.3, "latency_s": 0.2}}
    # the scenario's restore at 16 s: every link up, loss and latency gone; then a degrade of 2 -> 3
    sup.on_link(17_000, "degrade", 2, 3, 0.3, 0.2)
    links = links_of(sup.snapshot(16_000, 1.0, 0.0))
    assert {link["state"] for link in links.values()} == {"up"} and links[(2, 3)]["loss"] == 0.0
    snap = sup.snapshot(17_000, 1.0, 0.0)
    assert vehicle(snap, 3)["links"] == {"2": {"state": "degraded", "loss": 0.3, "latency_s": 0.2}}
    assert links_of(snap)[(1, 3)] == {"state": "up", "loss": 0.0, "latency_s": 0.0}
    assert snap["links_summary"]["degraded"] == 1
    # one directed link killed at runtime
    sup.on_link(17_500, "kill", 1, 2, 0.0, 0.0)
    links = links_of(sup.snapshot(17_500, 1.0, 0.0))
    assert links[(1, 2)]["state"] == "killed" and links[(2, 1)]["state"] == "up"
    # a hard kill of vehicle 2: its v2v session is closed, every link to and from it
    sup.on_link(18_000, "kill", 2, None, 0.0, 0.0, hard=True)
    snap = sup.snapshot(18_000, 1.0, 0.0)
    links = links_of(snap)
    assert {k for k, link in links.items() if link["state"] == "closed"} == {(1, 2), (3, 2), (2, 1), (2, 3)}
    assert links[(1, 3)]["state"] == links[(3, 1)]["state"] == "up"
    # most links are closed with no loss: that is the default; a listed link carries only what differs from it
    assert snap["link_default"] == {"state": "closed", "loss": 0.0, "latency_s": 0.0}
    assert vehicle(snap, 3)["links"] == {"1": {"state": "up"}, "2": {"state": "closed", "loss": 0.3, "latency_s": 0.2}}
    assert links[(2, 3)] == {"state": "closed", "loss": 0.3, "latency_s": 0.2}
    # a hard restore of it: the radio's own state shows again
    sup.on_link(19_000, "restore", 2, None, 0.0, 0.0, hard=True)
    links = links_of(sup.snapshot(19_000, 1.0, 0.0))
    assert (links[(1, 2)]["state"], links[(2, 3)]["state"], links[(2, 1)]["state"]) == ("killed", "degraded", "up")
    # a hard kill of every vehicle
    sup.on_link(19_500, "kill", None, None, hard=True)
    snap = sup.snapshot(19_500, 1.0, 0.0)
    assert snap["links_summary"] == {"up": 0, "degraded": 0, "killed": 0, "closed": 6, "total": 6}


def test_on_link_refuses_bad_faults():
    sup = Flight().sup
    with pytest.raises(ValueError, match="unknown link action"):
        sup.on_link(0, "explode", 1, 2)
    with pytest.raises(ValueError, match="loss"):
        sup.on_link(0, "degrade", 1, 2, 1.5, 0.0)
    with pytest.raises(ValueError, match="hard"):
        sup.on_link(0, "degrade", 1, 2, 0.1, 0.0, hard=True)


def test_rejected_counts_merged_per_sender():
    sc = load_scenario(SHORT)
    sup = Supervisor(sc)
    dec = Decoder(KEY, own_sysid=255)
    good = Encoder(2, 1, KEY, link_id=2)
    forged = Encoder(2, 1, bytes(32), link_id=2)  # the wrong key
    dec.feed(good.heartbeat(1))
    dec.feed(forged.heartbeat(1))
    dec.feed(forged.heartbeat(1))
    dec.feed(Encoder(3, 1).heartbeat(1))  # unsigned
    dec.feed(b"\x01\x02garbage")
    sup.on_rejected(dec.rejected)
    sup.on_rejected(dec.rejected)  # cumulative counts: taking them again adds nothing
    for s, n in ((1, 0), (2, 0), (3, 4)):
        sup.on_done(done_msg(s, 0, rejected=n))
    snap = sup.snapshot(0, 1.0, 0.0)
    assert vehicle(snap, 2)["rejected"] == {"bad_signature": 2}
    assert vehicle(snap, 3)["rejected"] == {"unsigned": 1}
    assert vehicle(snap, 1)["rejected"] == {}
    assert (vehicle(snap, 3)["refused_v2v"], vehicle(snap, 1)["refused_v2v"]) == (4, 0)
    summary = sup.summary()
    assert summary["rejected_by_sender"] == {
        "2": {"bad_signature": 2},
        "3": {"unsigned": 1},
        "unknown": {"malformed": 1},
    }
    assert summary["refused_by_vehicle"] == {"1": 0, "2": 0, "3": 4}
    sup.on_rejected(Counter({("replay", 2): 1, ("bad_signature", 2): 2}))
    assert sup.summary()["rejected_by_sender"] == {"2": {"bad_signature": 2, "replay": 1}}


def test_frames_of_unknown_senders_are_counted_only():
    f = Flight()
    dec = Decoder(None, own_sysid=255)
    f.sup.on_telemetry(dec.feed(Encoder(9, 1).heartbeat(1)), 0.0)
    assert f.sup.summary()["unknown_senders"] == {"9": 1}
    assert [v["sysid"] for v in f.sup.snapshot(0, 1.0, 0.0)["vehicles"]] == [1, 2, 3]


VEHICLE_KEYS = {
    "sysid",
    "role",
    "follows",
    "alive",
    "lost_since_s",
    "mode",
    "modes",
    "position_m",
    "true_position_m",
    "speed_mps",
    "heading_deg",
    "formation_error_m",
    "formation_error_t_s",
    "k",
    "solve_time_ms",
    "solve_time_ms_median",
    "iterations",
    "last_heard_s_ago",
    "last_heard_wall_s_ago",
    "rejected",
    "refused_v2v",
    "v2v",
    "links",
}
TOP_KEYS = {"t_s", "real_time_factor", "duration_s", "ended", "vehicles", "links_summary", "link_default"}


def test_snapshot_has_every_documented_key_and_is_json():
    doc = supervisor_module.__doc__
    for key in VEHICLE_KEYS | TOP_KEYS | {"overruns"}:
        assert f"\n    {key} " in doc or f"\n      {key} " in doc, key  # documented
    f = Flight()
    empty = f.sup.snapshot(0, 0.0, 0.0)  # before anything was heard: the same keys, unknowns null
    f.fly(range(0, 30), status={2: ["2: leader 1 -> radar"]})
    full = f.sup.snapshot(29 * TICK_MS, 2.5, 1.5, ended=True)
    for snap in (empty, full):
        assert set(snap) == TOP_KEYS
        assert len(snap["vehicles"]) == 3
        for v in snap["vehicles"]:
            assert set(v) == VEHICLE_KEYS, v["sysid"]
            assert v["links"] == {}  # every link up: the default
        assert snap["link_default"] == {"state": "up", "loss": 0.0, "latency_s": 0.0}
        assert json.loads(json.dumps(snap, allow_nan=False)) == snap
    assert empty["vehicles"][1]["position_m"] is None and empty["vehicles"][1]["formation_error_m"] is None
    assert (full["t_s"], full["real_time_factor"], full["ended"], full["duration_s"]) == (2.9, 2.5, True, 24.0)
    with_overruns = f.sup.snapshot(29 * TICK_MS, 2.5, 1.5, overruns=4, vehicle_overruns={2: 1})
    assert with_overruns["overruns"] == 4
    assert "overruns" in vehicle(with_overruns, 2) and "overruns" not in vehicle(with_overruns, 1)
    assert f.sup.snapshot(29 * TICK_MS, float("inf"), 1.5)["real_time_factor"] is None  # JSON has no inf


def test_summary_keys():
    f = Flight()
    f.fly(range(0, 3))
    assert f.sup.summary() == {
        "lost_vehicles": [],
        "rejected_by_sender": {},
        "refused_by_vehicle": {"1": 0, "2": 0, "3": 0},
        "unknown_senders": {},
        "duplicate_sysids": {},
    }


UDP_DATAGRAM_MAX = 65_507
"""The largest UDP payload over IPv4: UdpBus refuses a bigger sim/status."""


def fleet(n, k=1499):
    """A supervisor of the vee-10 path with ``n`` UAVs, ``k`` ticks into the flight (150 s: long counters, far
    positions), having heard every vehicle: reports, HEARTBEATs, a mode line, done messages."""
    text, _ = scenario_text("vee-10")
    sc = scenario_from_dict(tomllib.loads(text.replace("wingmen = 9", f"wingmen = {n - 1}", 1)), "vee-n")
    sup = Supervisor(sc)
    ids = [v.sysid for v in sc.vehicles]
    enc = {s: Encoder(s, 1) for s in ids}
    dec = Decoder(None, own_sysid=255)
    rng = np.random.default_rng(5)
    sup.since_ms = (k - 1) * TICK_MS  # as a ground that attached then: nobody lost for want of earlier beats
    spread = np.array([0.1, 0.01, 1.0, 1.0])  # of V, psi, x, y
    for kk in (k - 1, k):
        sup.advance(kk * TICK_MS, 0.1 * kk)
        for s in ids:
            x = initial_state(sc, s) + np.array([0.0, 0.0, 2.5 * kk, -0.8 * kk]) + rng.normal(0.0, 3.0, 4) * spread
            est = x + rng.normal(0.0, 1.0, 4) * spread
            frames = enc[s].report(PeerReport.make(s, kk * TICK_MS, est, np.zeros((3, 2))))
            frames += enc[s].heartbeat(MODE_CODES["radar" if s != 1 else None])
            if s != 1:
                frames += enc[s].statustext(f"{s}: leader 1 -> radar")
            sup.on_telemetry(dec.feed(frames), 0.1 * kk + rng.uniform(0.0, 0.05))
            sup.on_done(
                TickDone(
                    sysid=s,
                    k=kk,
                    x=as_state(x),
                    x_next=as_state(x),
                    x_est=as_state(est),
                    u=(0.0, 0.0),
                    u_solver=(0.0, 0.0),
                    solve_time_s=rng.uniform(0.001, 0.02),
                    iterations=7,
                    mode=None,
                    v2v=V2VCounts(99 * kk, 98 * kk - 17, kk + 17),
                )
            )
    return sup


def status_json(sup, t_ms):
    """The sim/status payload as the ground publishes it (ground/process.py: publish_status)."""
    snap = sup.snapshot(t_ms, 0.998, 151.234, overruns=123)
    snap.update({"run_id": "0123abcd", "clock": "realtime", "transport": "udp"})
    return json.dumps(snap).encode()


def test_a_100_vehicle_snapshot_fits_a_udp_datagram():
    sup = fleet(100)
    t_ms = 1499 * TICK_MS  # the scenario's kill of every link at 60 s is behind: every link killed, the default
    snap = json.loads(status_json(sup, t_ms))
    assert len(snap["vehicles"]) == 100 and all(v["position_m"] is not None for v in snap["vehicles"])
    assert snap["links_summary"]["killed"] == 100 * 99 and all(v["links"] == {} for v in snap["vehicles"])
    assert len(status_json(sup, t_ms)) < 60_000
    # a hard kill of one vehicle: 2 x 99 links closed, listed in the rows; still one datagram
    sup.on_link(t_ms, "kill", 7, None, hard=True)
    payload = status_json(sup, t_ms)
    assert len(payload) < UDP_DATAGRAM_MAX
    snap = json.loads(payload)
    assert len(vehicle(snap, 7)["links"]) == 99 and vehicle(snap, 8)["links"] == {"7": {"state": "closed"}}
