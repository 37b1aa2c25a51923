"""Closed-loop, seeded: the paper scenario flown in process (sitl_formation.sim.simulate).

Issue 2's acceptance: both wingmen hold formation within 5 m RMS while the link is
up and 10 m on radar after the failure; commands never exceed u_max; each switches
to radar within link_timeout_s + 0.1 s of the failure, and back after a restore.
"""

import dataclasses

import numpy as np
import pytest

from sitl_formation.analysis.metrics import summarize
from sitl_formation.config.load import load_scenario
from sitl_formation.config.scenario import LinkFault
from sitl_formation.sim.simulate import simulate


@pytest.fixture(scope="module")
def paper():
    sc = load_scenario("paper")
    record = simulate(sc)
    return sc, record, summarize(record)


def _first_change_after(v, t_s, mode):
    return next(m["t_s"] for m in v["mode_changes"] if m["t_s"] >= t_s - 1e-9 and m["mode"] == mode)


def test_paper_formation_holds_on_link_and_on_radar(paper):
    sc, _, s = paper
    wingmen = [v for v in s["vehicles"] if v["role"] == "wingman"]
    assert len(wingmen) == 2
    for v in wingmen:
        by = v["formation_error_rms_by_mode_m"]
        assert by["comm"] is not None and by["comm"] <= 5.0, v
        assert by["radar"] is not None and by["radar"] <= 10.0, v


def test_paper_commands_stay_within_u_max(paper):
    _, record, s = paper
    for v in s["vehicles"]:
        assert all(a <= m + 1e-12 for a, m in zip(v["u_abs_max"], v["u_max"], strict=True)), v
        assert v["clipped_steps"] <= 0.01 * record.t_s.size  # clipping is rare
    # the solver is really working: the lateral input reaches well into its range during the join-up
    assert max(v["u_abs_max"][1] for v in s["vehicles"]) > 1.0


def test_paper_switch_to_radar_within_timeout(paper):
    sc, _, s = paper
    kill_s = next(f.at_s for f in sc.faults if f.action == "kill")
    for v in s["vehicles"]:
        if v["role"] != "wingman":
            continue
        t_radar = _first_change_after(v, kill_s, "radar")
        assert kill_s < t_radar <= kill_s + sc.estimation.link_timeout_s + 0.1 + 1e-9
        # and it stays on radar: the link never comes back in the paper scenario
        assert v["mode_changes"][-1]["mode"] == "radar"
        assert v["v2v_delivered_while_all_killed"] == 0 and v["v2v_delivered"] > 0
    assert s["messages"]["v2v"]["dropped"] > 0


def test_no_v2v_report_used_after_the_kill(paper):
    sc, record, _ = paper
    kill_s = next(f.at_s for f in sc.faults if f.action == "kill")
    late = record.t_s > kill_s + sc.estimation.link_timeout_s + 1e-9
    for tr in record.vehicles.values():
        if tr.role == "wingman":
            assert {tr.mode[k] for k in np.flatnonzero(late)} == {"radar"}


def test_restore_switches_back_to_comm():
    sc = load_scenario("paper", overrides={"duration_s": 60.0})
    sc = sc.with_faults(
        (
            LinkFault(at_s=30.0, action="kill", from_sysid=None, to_sysid=None, loss=0.0, latency_s=0.0),
            LinkFault(at_s=45.0, action="restore", from_sysid=None, to_sysid=None, loss=0.0, latency_s=0.0),
        )
    )
    s = summarize(simulate(sc))
    for v in s["vehicles"]:
        if v["role"] == "wingman":
            t_radar = _first_change_after(v, 30.0, "radar")
            t_back = _first_change_after(v, 45.0, "comm")
            assert t_radar <= 30.6 + 1e-9
            assert 45.0 < t_back <= 45.0 + 0.2 + 1e-9  # the first report after the restore arrives a tick later
            assert v["mode_changes"][-1]["mode"] == "comm"


def test_seeded_runs_repeat_exactly():
    sc = load_scenario("paper", overrides={"duration_s": 10.0})
    a, b = summarize(simulate(sc)), summarize(simulate(sc))
    for va, vb in zip(a["vehicles"], b["vehicles"], strict=True):
        assert va["total_cost"] == vb["total_cost"]
    c = summarize(simulate(dataclasses.replace(sc, seed=sc.seed + 1)))
    assert c["total_cost"] != a["total_cost"]


def test_scenario_control_defaults_are_the_solver_defaults():
    from sitl_formation.brain.vehicle import nmptc_problem
    from sitl_formation.config.scenario import ControlConfig
    from sitl_formation.control.problem import NMPTCProblem

    assert nmptc_problem(load_scenario("paper")) == NMPTCProblem()
    c, p = ControlConfig(), NMPTCProblem()
    assert (c.max_iter, c.costate_epsilon, c.costate_max_iter, c.tol, c.v_penalty) == (
        p.max_iter,
        p.costate_epsilon,
        p.costate_max_iter,
        p.tol,
        p.v_penalty,
    )


def test_a_twin_cut_short_flies_the_first_stretch_of_the_whole_twin():
    """A flight stopped at t is judged against its twin over [0, t]: that twin is the whole twin's first part."""
    from sitl_formation.analysis.experiment import comm_twin

    sc = load_scenario("paper", overrides={"duration_s": 12.0})
    whole, cut = simulate(comm_twin(sc)), simulate(comm_twin(sc, 5.04))
    assert comm_twin(sc, 5.04).duration_s == pytest.approx(5.0) and comm_twin(sc, 99.0).duration_s == 12.0
    assert comm_twin(sc, 5.0).faults == ()
    assert cut.t_s.size == 50 and whole.t_s.size == 120
    for sysid, tr in cut.vehicles.items():
        np.testing.assert_array_equal(tr.x_true, whole.vehicles[sysid].x_true[: tr.x_true.shape[0]])
        np.testing.assert_array_equal(tr.u, whole.vehicles[sysid].u[:50])


def _radar_figures(record):
    """Per wingman: (radar-mode formation error RMS at t >= 20 s, share of ticks after 35 s with u1 at its bound)."""
    from sitl_formation.analysis.metrics import JOIN_UP_S, formation_errors, input_at_bound_share

    out = []
    for spec in record.scenario.wingmen:
        a = record.arrays(spec.sysid)
        e = formation_errors(record, spec.sysid)[(a.t_s >= JOIN_UP_S) & (a.mode == "radar")]
        out.append((float(np.sqrt(np.mean(e**2))), input_at_bound_share(record, spec.sysid, 0, 35.0)))
    return out


def test_the_radar_fallback_keeps_formation_without_bang_bang_u1(paper):
    """The shipped fallback (turn tracker, radar_mode_r) against the paper's (constant tracker, control.r) on
    the same flight: each wingman within 5 m RMS on radar and u1 at its bound in at most 10 % of the ticks
    after 35 s, where the paper's tracker puts u1 at its bound in more than 30 % and flies further off."""
    _, record, _ = paper
    ours = _radar_figures(record)
    paper_fallback = _radar_figures(
        simulate(
            load_scenario(
                "paper", overrides={"estimation.tracker_model": "constant", "estimation.radar_mode_r": [0.1, 0.1]}
            )
        )
    )
    for (rms, at_bound), (rms_p, at_bound_p) in zip(ours, paper_fallback, strict=True):
        assert rms <= 5.0 and at_bound <= 0.1, (rms, at_bound)
        assert at_bound_p > 0.3 and rms_p > rms, (rms_p, at_bound_p)
