"""Faults: the lost-leader behaviour (hold, then orbit) and a seeded v2v fault soak.

The lost leader is tested on the brain itself: :meth:`VehicleBrain.step` is fed
synthetic readings (its own noisy sensors on a truth integrated here with
``model.plant_step``, the radar return of the leader while it lives) and the
leader's reports, which stop when its process dies. The soak flies the paper
scenario in process (``simulate``) under kill/restore cycles of every v2v link,
packet loss and latency, and prints one JSON line of figures per case
(``pytest -s`` shows them); then flies every case again as processes
(``sitl-formation run``, lockstep over UDP), which must equal the in-process flight.
"""

from __future__ import annotations

import json
import math
from collections.abc import Callable
from dataclasses import dataclass, replace
from typing import Any

import numpy as np
import pytest

from sitl_formation.analysis.metrics import summarize
from sitl_formation.brain.vehicle import (
    BrainConfig,
    Readings,
    VehicleBrain,
    brain_config,
    dead_reckon,
)
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import LinkFault, LostLeaderConfig, Scenario
from sitl_formation.estimation.ekf import predict_constant
from sitl_formation.guidance.orbit import orbit_course, orbit_positions
from sitl_formation.guidance.path import slot_position, slot_positions
from sitl_formation.messages.types import PeerReport
from sitl_formation.plant.model import IPSI, IV, IX, IY, plant_step
from sitl_formation.plant.sensors import OwnSensorNoise, RadarConfig, own_measurement, radar_measurements
from sitl_formation.sim.simulate import simulate

TICK_MS = 100
TS = 0.1


# --------------------------------------------------------------------------- orbit geometry


def _bearings(points: np.ndarray, centre: np.ndarray) -> np.ndarray:
    d = points - centre
    return np.unwrap(np.arctan2(d[:, 1], d[:, 0]))


def _curvature(points: np.ndarray) -> np.ndarray:
    steps = np.diff(points, axis=0)
    course = np.unwrap(np.arctan2(steps[:, 1], steps[:, 0]))
    return np.diff(course) / np.hypot(steps[1:, 0], steps[1:, 1])


def test_orbit_on_the_circle_flies_it_clockwise() -> None:
    centre, r, v = np.array([120.0, -40.0]), 300.0, 25.0
    start = centre + r * np.array([1.0, 0.0])  # due north of the centre
    p = orbit_positions(centre, r, start, v, 50, TS, entry_course_rad=2.0)  # entry course: unused out here
    assert p.shape == (51, 2) and np.array_equal(p[0], start)
    assert np.allclose(np.hypot(*(p - centre).T), r, atol=0.01)  # on the circle
    steps = np.diff(p, axis=0)
    assert np.allclose(np.hypot(*steps.T), v * TS, rtol=1e-12)  # at the speed given
    # north of the centre a right-hand (clockwise) orbit flies east; the bearing grows at V / R
    assert steps[0, 1] > 0.0 and abs(steps[0, 0]) < 0.02  # a chord: (V ts)^2 / 2R = 1 cm south
    assert np.allclose(np.diff(_bearings(p, centre)), v * TS / r, rtol=1e-3)
    # flying it takes V^2 / R of lateral acceleration
    assert np.allclose(_curvature(p) * v**2, v**2 / r, rtol=1e-3)


def test_orbit_course_is_the_tangent_on_the_circle_outwards_inside_inwards_outside() -> None:
    c, r = np.zeros(2), 300.0
    for b in np.linspace(-3.0, 3.0, 7):
        ray = np.array([math.cos(b), math.sin(b)])
        tangent = b + math.pi / 2
        assert math.isclose(math.remainder(orbit_course(c, r, r * ray, 0.0) - tangent, 2 * math.pi), 0.0, abs_tol=1e-12)
        inside = orbit_course(c, r, 0.8 * r * ray, 0.0)
        outside = orbit_course(c, r, 1.5 * r * ray, 0.0)
        assert math.cos(inside - b) > 0.0 and math.sin(inside - tangent) < 0.0 < math.cos(inside - tangent)
        assert math.cos(outside - b) < 0.0 and math.sin(outside - tangent) > 0.0
    # at the centre the course is the entry course (the heading the vehicle had there)
    assert orbit_course(c, r, c, 0.7) == 0.7


@pytest.mark.parametrize("speed", [15.0, 25.0, 40.0])
def test_orbit_from_the_centre_joins_the_circle(speed: float) -> None:
    centre, r, heading = np.array([500.0, 200.0]), 300.0, 0.3
    p = orbit_positions(centre, r, centre, speed, 3000, TS, heading)
    d = np.hypot(*(p - centre).T)
    steps = np.diff(p, axis=0)
    assert np.allclose(np.hypot(*steps.T), speed * TS, rtol=1e-12)
    # out along the heading it had at the centre, then a right turn onto the circle, never past it
    assert abs(math.remainder(math.atan2(steps[0, 1], steps[0, 0]) - heading, 2 * math.pi)) < 1e-3
    assert np.all(_curvature(p) > -1e-9)  # it only ever turns right
    assert d.max() <= r + 0.01
    t_join = np.argmax(np.abs(d - r) < 0.01 * r) * TS
    assert 0.0 < t_join <= 1.8 * r / speed
    assert np.all(np.abs(d[int(round(2.2 * r / speed / TS)) :] - r) < 1.0)
    # the entry turns at up to about 2.5 V^2 / R (at least 2 V^2 / R is needed), the circle at V^2 / R
    assert np.max(_curvature(p)) * r < 2.6


def test_orbit_from_outside_comes_in_clockwise() -> None:
    centre, r, v = np.zeros(2), 300.0, 25.0
    p = orbit_positions(centre, r, np.array([0.0, -900.0]), v, 3000, TS, 0.0)
    d = np.hypot(*(p - centre).T)
    assert np.all(np.diff(d) < 1e-9) and np.all(np.abs(d[-500:] - r) < 0.1)
    assert np.max(np.abs(_curvature(p))) * r <= 1.0 + 1e-3  # never sharper than the circle itself
    assert np.all(np.diff(_bearings(p[-500:], centre)) > 0.0)  # clockwise


def test_orbit_positions_is_pure() -> None:
    centre, pos = np.array([1.0, 2.0]), np.array([50.0, -20.0])
    a = orbit_positions(centre, 300.0, pos, 25.0, 50, TS, 1.0)
    assert np.array_equal(a, orbit_positions(centre, 300.0, pos, 25.0, 50, TS, 1.0))
    assert np.array_equal(centre, [1.0, 2.0]) and np.array_equal(pos, [50.0, -20.0])


def test_dead_reckon_flies_straight_on() -> None:
    x = np.array([20.0, math.pi / 2, 10.0, 5.0])  # 20 m/s due east
    assert np.allclose(dead_reckon(x, 3.0), [20.0, math.pi / 2, 10.0, 65.0])
    assert np.allclose(dead_reckon(x, 3.0)[None, :], predict_constant(x, 30, TS)[-1])
    assert np.array_equal(x, [20.0, math.pi / 2, 10.0, 5.0])


# --------------------------------------------------------------------------- configuration


def test_brain_config_carries_the_lost_leader_table() -> None:
    sc = load_scenario("paper", overrides={"lost_leader.hold_s": 4.0, "lost_leader.orbit_radius_m": 450.0})
    assert sc.lost_leader == LostLeaderConfig(hold_s=4.0, orbit_radius_m=450.0)
    cfg = brain_config(sc, 2)
    assert (cfg.lost_hold_s, cfg.orbit_radius_m) == (4.0, 450.0)
    paper = brain_config(load_scenario("paper"), 3)
    assert (paper.lost_hold_s, paper.orbit_radius_m) == (10.0, 300.0)


# --------------------------------------------------------------------------- the brain with its leader lost


@dataclass
class Tick:
    t_ms: int
    mode: str | None
    phase: str | None
    x: np.ndarray  # wingman's true state before the step
    leader: np.ndarray  # leader's true state (flown on even after its "death", for comparison)
    estimate: np.ndarray
    command: np.ndarray
    desired: np.ndarray
    last_known: tuple[int, np.ndarray] | None
    orbit: tuple[np.ndarray, float, float] | None


def fly_wingman(
    cfg: BrainConfig,
    seconds: float,
    reports: Callable[[int], bool],
    radar: Callable[[int], bool],
    leader_turn_deg_s: float = 3.0,
    seed: int = 7,
) -> list[Tick]:
    """Wingman ``cfg.sysid`` in closed loop, its leader flying a steady turn from (0, 0) north at 25 m/s.

    ``reports(t_ms)``: the leader sends its report at t_ms (delivered a tick later,
    as the in-memory bus does); ``radar(t_ms)``: the wingman's radar sees it.
    """
    sc = load_scenario("paper")
    assert cfg.slot_m is not None
    brain = VehicleBrain(cfg)
    n = cfg.problem.horizon
    u_leader = np.array([0.0, 25.0 * math.radians(leader_turn_deg_s)])
    plan = np.tile(u_leader, (n, 1))
    leader = np.array([25.0, 0.0, 0.0, 0.0])
    x = np.array([25.0, 0.0, *slot_position(leader, cfg.slot_m)])
    noise = sc.noise
    own_noise = OwnSensorNoise(noise.gps_std_m, noise.speed_std_mps, noise.heading_std_rad)
    radar_cfg = RadarConfig(noise.radar_std_m, noise.radar_range_m)
    w_std = np.asarray(noise.process_std, dtype=float)
    rng_plant, rng_own, rng_radar = (np.random.default_rng([seed, p]) for p in (1, 2, 3))
    in_flight: list[PeerReport] = []
    out: list[Tick] = []
    for k in range(int(round(seconds / TS))):
        t_ms = k * TICK_MS
        inbox = [r for r in in_flight if r.time_ms < t_ms]
        in_flight = [r for r in in_flight if r.time_ms >= t_ms]
        if radar(t_ms):
            ids, z = radar_measurements(x[IX : IY + 1], np.array([1]), leader[None, IX : IY + 1], radar_cfg, rng_radar)
        else:
            ids, z = np.empty(0, dtype=np.int64), np.empty((0, 2))
        res = brain.step(t_ms, Readings(own_measurement(x, own_noise, rng_own), ids, z), inbox)
        if reports(t_ms):
            in_flight.append(PeerReport.make(1, t_ms, leader, plan))
        out.append(Tick(t_ms, res.mode, brain.lost_phase, x.copy(), leader.copy(), res.estimate, res.command,
                        res.desired, brain.leader_last_known, brain.orbit))  # fmt: skip
        x = plant_step(x, res.command, TS, w_std, rng_plant)
        leader = plant_step(leader, u_leader, TS, np.zeros(4), rng_plant)
    return out


def _first(ticks: list[Tick], pred: Callable[[Tick], bool]) -> Tick:
    return next(t for t in ticks if pred(t))


def _within_u_max(ticks: list[Tick], cfg: BrainConfig) -> bool:
    u = np.array([t.command for t in ticks])
    return bool(np.all(np.abs(u) <= np.asarray(cfg.problem.u_max_mps2) + 1e-12))


@pytest.fixture(scope="module")
def dead_leader() -> tuple[BrainConfig, list[Tick], int]:
    """The leader's process dies at 20 s: no more reports, and no radar return either."""
    cfg = brain_config(load_scenario("paper"), 2)
    kill_ms = 20_000
    alive: Callable[[int], bool] = lambda t: t < kill_ms  # noqa: E731
    return cfg, fly_wingman(cfg, 20.0 + 2.5 + cfg.lost_hold_s + 70.0, alive, alive), kill_ms


def test_dead_leader_radar_then_lost_then_hold(dead_leader: tuple[BrainConfig, list[Tick], int]) -> None:
    cfg, ticks, kill_ms = dead_leader
    assert (ticks[0].mode, ticks[0].phase) == ("lost", "straight") and ticks[1].mode == "comm"
    t_radar = _first(ticks, lambda t: t.t_ms >= kill_ms and t.mode == "radar").t_ms
    t_lost = _first(ticks, lambda t: t.t_ms >= kill_ms and t.mode == "lost").t_ms
    timeout_ms = int(cfg.link_timeout_s * 1000)
    assert kill_ms < t_radar <= kill_ms + timeout_ms + 100
    # the track coasts until tracker_drop_after_s after its last return, then the leader is lost
    assert t_lost == kill_ms - TICK_MS + int(cfg.tracker_drop_after_s * 1000)
    assert t_lost <= kill_ms + timeout_ms + int(cfg.tracker_drop_after_s * 1000) + 100
    assert {t.mode for t in ticks if kill_ms < t.t_ms < kill_ms + timeout_ms} == {"comm"}
    assert {t.mode for t in ticks if t_radar <= t.t_ms < t_lost} == {"radar"}
    assert {t.mode for t in ticks if t.t_ms >= t_lost} == {"lost"}  # and it stays lost: the leader is dead

    # the hold: the slot around the leader's last known state (the track's, last tick), flown on straight
    known = ticks[(t_lost - TICK_MS) // TICK_MS]
    assert known.mode == "radar" and ticks[t_lost // TICK_MS].last_known is not None
    known_ms, state = ticks[t_lost // TICK_MS].last_known  # type: ignore[misc]
    assert known_ms == known.t_ms
    hold_end = known_ms + int(cfg.lost_hold_s * 1000)
    hold = [t for t in ticks if t_lost <= t.t_ms < hold_end]
    assert hold and {t.phase for t in hold} == {"hold"}
    for t in hold:
        leader_now = dead_reckon(state, (t.t_ms - known_ms) / 1000)
        assert np.allclose(t.desired, slot_positions(predict_constant(leader_now, 50, TS), (-50.0, -50.0)), atol=1e-9)
    # the radar track was a fair estimate of the leader where it died
    assert np.hypot(*(state[IX : IY + 1] - known.leader[IX : IY + 1])) < 40.0
    assert _first(ticks, lambda t: t.t_ms >= hold_end).phase == "orbit"


def test_dead_leader_orbit_converges_to_the_circle(dead_leader: tuple[BrainConfig, list[Tick], int]) -> None:
    cfg, ticks, _ = dead_leader
    r = cfg.orbit_radius_m
    orbit = [t for t in ticks if t.phase == "orbit"]
    first = orbit[0]
    assert first.orbit is not None
    centre, speed, entry = first.orbit
    # about the point where it was when the hold ended, at the speed and with the heading it had then
    assert np.array_equal(centre, first.estimate[IX : IY + 1]) and speed == first.estimate[IV]
    assert entry == first.estimate[IPSI]
    assert np.hypot(*(centre - first.x[IX : IY + 1])) < 5.0
    assert all(t.orbit is not None and np.array_equal(t.orbit[0], centre) for t in orbit)
    assert len(orbit) * TS >= 60.0
    # the desired outputs are the orbit's, from where it is
    for t in orbit[::25]:
        assert np.array_equal(t.desired, orbit_positions(centre, r, t.estimate[IX : IY + 1], speed, 50, TS, entry))
    # after 40 s of the 60 it flies the circle, within a few metres, clockwise, at its speed
    late = [t for t in orbit if t.t_ms >= first.t_ms + 40_000][:200]
    pos = np.array([t.x[IX : IY + 1] for t in late])
    d = np.hypot(*(pos - centre).T)
    assert np.max(np.abs(d - r)) < 3.0, np.max(np.abs(d - r))
    assert np.all(np.diff(_bearings(pos, centre)) > 0.0)
    assert np.all(np.abs(np.array([t.x[IV] for t in late]) - speed) < 1.5)
    u2 = np.array([t.command[1] for t in late])
    assert abs(float(np.mean(u2)) - speed**2 / r) < 0.5  # the turn of the circle, to the right
    assert _within_u_max(ticks, cfg)


def test_lost_leader_comm_only_dead_reckons_then_recovers() -> None:
    """No radar track at all (out of range): lost right after link_timeout_s; back to comm when reports return."""
    cfg = brain_config(load_scenario("paper"), 3)
    down = [(20_000, 25_000), (40_000, 85_000)]  # back during the hold, then during the orbit
    sends: Callable[[int], bool] = lambda t: not any(a <= t < b for a, b in down)  # noqa: E731
    ticks = fly_wingman(cfg, 95.0, sends, lambda t: False)
    modes = [(t.t_ms, t.mode) for k, t in enumerate(ticks) if k == 0 or t.mode != ticks[k - 1].mode]
    timeout_ms = int(cfg.link_timeout_s * 1000)
    # the last report before each outage is sent a tick before it; it is stale link_timeout_s later
    assert modes == [(0, "lost"), (100, "comm"), (20_000 + timeout_ms, "lost"), (25_100, "comm"),
                     (40_000 + timeout_ms, "lost"), (85_100, "comm")]  # fmt: skip
    for start, end in down:
        lost = [t for t in ticks if start + timeout_ms <= t.t_ms < end + TICK_MS]
        known_ms = start + timeout_ms - TICK_MS
        assert all(t.last_known is not None and t.last_known[0] == known_ms for t in lost)
        truth = ticks[known_ms // TICK_MS].leader
        for t in lost:
            if t.t_ms - known_ms >= cfg.lost_hold_s * 1000:
                break
            assert t.phase == "hold"
            # the slot around the leader's true state when last known, flown on straight (the report was exact)
            expect = slot_positions(predict_constant(dead_reckon(truth, (t.t_ms - known_ms) / 1000), 50, TS),
                                    (-50.0, 50.0))  # fmt: skip
            assert np.max(np.hypot(*(t.desired - expect).T)) < 0.5
        # the dead-reckoned slot is not where a still-turning leader's slot would be
        end_hold = ticks[min(end, known_ms + int(cfg.lost_hold_s * 1000)) // TICK_MS - 1]
        if end_hold.t_ms - known_ms > 4000:
            assert np.hypot(*(end_hold.desired[0] - slot_position(end_hold.leader, (-50.0, 50.0)))) > 10.0
    # the second outage outlasts the hold: an orbit, ended by the first fresh report
    assert any(t.phase == "orbit" for t in ticks if 40_000 <= t.t_ms < 85_100)
    back = ticks[85_100 // TICK_MS]
    assert (back.mode, back.phase, back.orbit) == ("comm", None, None)
    assert not any(t.phase == "orbit" for t in ticks if 20_000 <= t.t_ms < 40_000)  # back before the hold ended
    # and it flies back towards its slot, faster than the leader flies
    gap = [float(np.hypot(*(t.x[IX : IY + 1] - slot_position(t.leader, (-50.0, 50.0))))) for t in ticks[851:]]
    assert gap[-1] < gap[0] - 100.0
    assert _within_u_max(ticks, cfg)


def test_no_hold_orbits_at_once_and_a_leader_never_known_is_flown_away_from_straight() -> None:
    sc = load_scenario("paper", overrides={"lost_leader.hold_s": 0.0})
    cfg = brain_config(sc, 2)
    ticks = fly_wingman(cfg, 6.0, lambda t: t < 3000, lambda t: False)
    lost = [t for t in ticks if t.t_ms >= 3000 and t.mode == "lost"]
    assert lost[0].t_ms == 3000 + int(cfg.link_timeout_s * 1000) and {t.phase for t in lost} == {"orbit"}
    # never a report nor a track: straight on from its own estimate, for as long as that lasts
    never = fly_wingman(cfg, 3.0, lambda t: False, lambda t: False)
    assert {(t.mode, t.phase, t.orbit, t.last_known) for t in never} == {("lost", "straight", None, None)}
    for t in never:
        assert np.array_equal(t.desired, predict_constant(t.estimate, 50, TS)[:, IX : IY + 1])


def test_lost_leader_flight_repeats_exactly() -> None:
    cfg = replace(brain_config(load_scenario("paper"), 2), lost_hold_s=1.0)
    a, b = (fly_wingman(cfg, 8.0, lambda t: t < 2000, lambda t: False) for _ in range(2))
    assert all(np.array_equal(x.command, y.command) and x.phase == y.phase for x, y in zip(a, b, strict=True))
    assert any(t.phase == "orbit" for t in a)


# --------------------------------------------------------------------------- the soak

BOUND_M = 30.0  # every wingman within this of its slot after the join-up, in every case


def _all_links(at_s: float, action: str) -> LinkFault:
    return LinkFault(at_s=at_s, action=action)  # type: ignore[arg-type]


def kill_restore_cycles(first_s: float = 25.0, n: int = 20, down_s: float = 5.0) -> tuple[LinkFault, ...]:
    """``n`` kills of every v2v link for ``down_s``, each followed by 5-10 s of link (5, 6, ... 10, 5, ...)."""
    out: list[LinkFault] = []
    t = first_s
    for i in range(n):
        out += [_all_links(t, "kill"), _all_links(t + down_s, "restore")]
        t += down_s + 5.0 + (i % 6)
    return tuple(out)


def _figures(case: str, summary: dict[str, Any]) -> dict[str, Any]:
    wingmen = [v for v in summary["vehicles"] if v["role"] == "wingman"]
    return {
        "case": case,
        "wingmen": {
            str(v["sysid"]): {
                "formation_error_rms_m": round(v["formation_error_rms_m"], 3),
                "formation_error_max_m": round(v["formation_error_max_m"], 3),
                "mode_changes": len(v["mode_changes"]),
            }
            for v in wingmen
        },
    }


def _soak(case: str, sc: Scenario) -> dict[str, Any]:
    summary = summarize(simulate(sc))
    print(json.dumps(_figures(case, summary)))
    for v in summary["vehicles"]:
        if v["role"] == "wingman":
            assert v["formation_error_max_m"] <= BOUND_M, (case, v["sysid"], v["formation_error_max_m"])
            assert all(a <= m + 1e-12 for a, m in zip(v["u_abs_max"], v["u_max"], strict=True)), (case, v)
            assert all(c["mode"] != "lost" for c in v["mode_changes"] if c["t_s"] > 1.0), (case, v["mode_changes"])
    return summary


def test_soak_20_kill_restore_cycles_of_every_link() -> None:
    sc = load_scenario("paper", overrides={"duration_s": 300.0})
    faults = kill_restore_cycles()
    sc = sc.with_faults(faults)  # the paper's own kill at 30 s is replaced
    assert len([f for f in sc.faults if f.action == "kill"]) == 20 and sc.faults[-1].at_s < 300.0
    summary = _soak("kill_restore_x20", sc)
    limit_s = sc.estimation.link_timeout_s + 0.1 + 1e-9
    kills = [f.at_s for f in faults if f.action == "kill"]
    restores = [f.at_s for f in faults if f.action == "restore"]
    for v in (v for v in summary["vehicles"] if v["role"] == "wingman"):
        changes = [(c["t_s"], c["mode"]) for c in v["mode_changes"]]
        assert changes[:2] == [(0.0, "lost"), (0.1, "comm")]
        # after that, exactly one switch to radar per kill and one back to comm per restore, in turn
        assert [m for _, m in changes[2:]] == ["radar", "comm"] * len(kills)
        for (t_radar, _), (t_comm, _), kill, restore in zip(changes[2::2], changes[3::2], kills, restores, strict=True):
            assert kill < t_radar <= kill + limit_s
            assert restore < t_comm <= restore + 0.2 + 1e-9  # the first report after a restore lands a tick later


SOAK_CASES = [
    ("loss_10pct", {"link.loss": 0.1}),
    ("loss_30pct", {"link.loss": 0.3}),
    ("loss_50pct", {"link.loss": 0.5}),
    ("latency_0.1s", {"link.latency_s": 0.1}),
    ("latency_0.5s", {"link.latency_s": 0.5}),
]


@pytest.mark.parametrize(("case", "link"), SOAK_CASES, ids=[c[0] for c in SOAK_CASES])
def test_soak_loss_and_latency(case: str, link: dict[str, float]) -> None:
    sc = load_scenario("paper", overrides={"duration_s": 120.0, **link}).with_faults(())  # the link is never killed
    summary = _soak(case, sc)
    for v in (v for v in summary["vehicles"] if v["role"] == "wingman"):
        assert v["v2v_delivered"] > 0
        if case == "latency_0.5s":  # every report arrives exactly link_timeout_s old: still on the link
            assert [c["mode"] for c in v["mode_changes"] if c["t_s"] > 0.5] == []
            assert v["mode_changes"][-1] == {"t_s": 0.5, "peer": 1, "mode": "comm"}  # the first report lands


# --------------------------------------------------------------------------- the soak, once more as processes

MP_CASES = [("kill_restore_x20", {})] + [c for c in SOAK_CASES if c[0] in ("loss_30pct", "latency_0.5s")]
"""As processes: the cycles, one loss rate and one latency (the radio model's drops and its delays; every rate of
both is flown in process above, by the same radio model code the processes run)."""


def _soak_toml(case: str, link: dict[str, float]) -> str:
    """The paper scenario's text with the case's faults (the 20 cycles) or its radio (loss, latency)."""
    from sitl_formation.config.load import scenario_text

    text, _ = scenario_text("paper")
    head = text[: text.index("[[faults]]")]
    if case == "kill_restore_x20":
        faults = "".join(f'[[faults]]\nat_s = {f.at_s!r}\naction = "{f.action}"\n\n' for f in kill_restore_cycles())
        return head + faults
    for key, value in link.items():  # "link.loss" -> the [link] table's "loss = 0.0" line
        name = key.split(".", 1)[1]
        start = head.index("[link]")
        line_at = head.index(f"\n{name} = ", start) + 1
        head = head[:line_at] + f"{name} = {value!r}" + head[head.index("  ", line_at) :]
    return head


@pytest.mark.integration  # a process of its own
@pytest.mark.parametrize(("case", "link"), MP_CASES, ids=[c[0] for c in MP_CASES])
def test_soak_as_processes_in_lockstep_equals_the_soak_in_process(
    case: str, link: dict[str, float], tmp_path, run_flight
) -> None:
    """The same soak cases flown by `sitl-formation run` (a ground and three UAV processes, UDP, lockstep):
    nothing crashes, the run equals `simulate` to 1e-9 (the radio model's losses and delays included), and
    the in-process bounds hold for it."""

    from sitl_formation.config.load import load_scenario as load

    # the radio cases fly 600 seeded ticks of loss or delay (their in-process soak above flies 1200): enough for
    # the processes to equal simulate through every kind of drop and delay; the cycles need their 300 s
    duration = 300.0 if case == "kill_restore_x20" else 60.0
    toml = tmp_path / f"{case}.toml"
    toml.write_text(_soak_toml(case, link))
    sc = load(str(toml), overrides={"duration_s": duration})
    if case == "kill_restore_x20":
        assert sc.faults == kill_restore_cycles()
    else:
        assert (sc.link.loss, sc.link.latency_s) == (link.get("link.loss", 0.0), link.get("link.latency_s", 0.0))
    want = summarize(simulate(sc))
    f = run_flight(str(toml), "--duration", repr(duration), "--transport", "udp", "--no-twin")
    rc, console = f.wait(300)
    assert rc == 0, console
    got = f.summary()
    assert got["completed"] and got["lockstep_timeouts"] == 0 and got["lost_vehicles"] == []
    print(json.dumps({**_figures(case, got), "processes": True}))
    for a, b in zip(got["vehicles"], want["vehicles"], strict=True):
        assert a["sysid"] == b["sysid"] and a["mode_changes"] == b["mode_changes"]
        assert a["total_cost"] == pytest.approx(b["total_cost"], rel=1e-9, abs=1e-9)
        assert a["v2v_delivered"] == b["v2v_delivered"]
        if a["role"] == "wingman":
            assert a["formation_error_max_m"] == pytest.approx(b["formation_error_max_m"], rel=1e-9, abs=1e-9)
            assert a["formation_error_max_m"] <= BOUND_M, (case, a["sysid"])


# --------------------------------------------------------------------------- a record with gaps


def test_a_record_with_gaps_covers_the_whole_flight_and_its_figures_draw(tmp_path: Any) -> None:
    """A wingman silent for a stretch (its process stopped) and a leader dead before the end: the record
    still runs to the last tick the others flew, the silent ticks are gaps (NaN, counted for nothing), and
    the summary and every figure are written (warnings are errors here)."""
    from helpers import SHORT

    from sitl_formation.analysis.experiment import write_run_folder
    from sitl_formation.analysis.flightlog import assemble_record
    from sitl_formation.analysis.logread import read_truth
    from sitl_formation.analysis.logwrite import write_flight_log

    sc = load_scenario(str(SHORT))
    sim = simulate(sc)
    write_flight_log(sim, tmp_path / "log", SHORT.read_text(), {}, sim.solver)
    rows, _ = read_truth(tmp_path / "log" / "flight.tlog")
    n = sc.n_steps
    whole = assemble_record(sc, sim.solver, rows)
    assert whole.gaps == {} and whole.t_s.size == sim.t_s.size == n
    holed = {s: dict(r) for s, r in rows.items()}
    for k in range(50, 120):  # wingman 3 frozen for 7 s
        del holed[3][k]
    for k in range(200, n):  # the leader dead at 20 s, lost for good
        del holed[1][k]
    rec = assemble_record(sc, sim.solver, holed, lost={1})
    assert rec.t_s.size == n  # not the 5 s before the first gap
    assert rec.gaps == {1: [(200, n)], 3: [(50, 120)]}
    assert np.isnan(rec.vehicles[3].x_true[50:120]).all() and not np.isnan(rec.vehicles[3].x_true[120:]).any()
    summary = summarize(rec)
    json.dumps(summary, allow_nan=False)  # no NaN leaks into summary.json
    v3 = next(v for v in summary["vehicles"] if v["sysid"] == 3)
    full3 = next(v for v in summarize(whole)["vehicles"] if v["sysid"] == 3)
    gap_solve_s = sum(rows[3][k][-4] for k in range(50, 120))  # TRUTH_FIELDS: ..., solve_time_s, iterations, ...
    assert v3["solve_time_s"]["total"] == pytest.approx(full3["solve_time_s"]["total"] - gap_solve_s, rel=1e-12)
    outside = [m for m in full3["mode_changes"] if not 5.0 <= m["t_s"] <= 12.0]
    assert [m for m in v3["mode_changes"] if m["t_s"] != 12.0] == outside  # the gap changes nothing else
    assert [m["mode"] for m in v3["mode_changes"] if m["t_s"] == 12.0] == ["radar"]  # where it was at the end
    write_run_folder(tmp_path / "run", rec, summary, None)
    assert (tmp_path / "run" / "fig4_plan_view.png").stat().st_size > 0
