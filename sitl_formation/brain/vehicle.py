"""The vehicle brain: one step per tick, sense -> estimate -> predict -> guide -> solve.

The brain is the whole method of the paper for one UAV, and the only one: the
UAV process, :mod:`sitl_formation.sim.simulate` and the tests all call
:meth:`VehicleBrain.step`. It does no I/O and reads no clock; the host hands in
sim time, the sensor readings and the reports received since the last tick, and
gets back the command for the plant and the reports to send. (A host that wants
solver times passes a ``timer``, e.g. ``time.perf_counter``; the brain only
subtracts two of its readings.)

Following a peer (Sec. IV.B-C). Nobody tells the brain that a link died. While
the newest report from its leader is no older than ``link_timeout_s`` the
wingman flies on the shared estimate and plan (mode "comm"); when it goes stale
it flies on its radar tracker's estimate (mode "radar"), predicted along the
estimated arc (the scenario's ``tracker_model``: ``"imm"``, straight flight and a
coordinated turn mixed, :mod:`sitl_formation.estimation.imm`; ``"turn"``, the
coordinated turn alone, :mod:`sitl_formation.estimation.turn`) or, as in the
paper, at constant speed and heading (``"constant"``); when reports flow again it
goes back to "comm".
On radar it solves the NMPTC problem with the scenario's ``radar_mode_r`` as the
input weights (by default a heavier forward weight than the link's, so that the
track's noise does not become bang-bang u1).

Whose estimate (the scenario's ``follows`` tree). A wingman's slot is in the
leader's frame, but its reference may be built from another vehicle's
prediction: that vehicle's predicted states with the slot difference
``slot - slot_anchor`` in its frame (in steady flight every vehicle of the
formation has the leader's heading, so this is the same slot). The anchor is
the first known of, in order: the leader's fresh report, then a fresh report of
each vehicle down the chain to the followed one (mode "comm": a shared plan is
exact about its sender, and the one nearest the root carries the least error
accumulated below it, so over a live link a wingman flies on the leader's own
plan, as without a tree); then a radar track of the followed vehicle, then of
the one it follows, and so on up to the leader (mode "radar": a track's heading
error is multiplied by the distance to it, so the nearest is best). Only with
none of them known is the mode "lost".

Lost leader (the scenario's ``[lost_leader]``). With neither a fresh report nor a
track (the leader's process died, or it flew out of radar range) the mode is
"lost", and the wingman

1. *holds* for ``lost_hold_s`` after the leader was last known (the last tick
   it had a fresh report or a track of an anchor; the leader's state is then
   the anchor's moved back by the anchor's slot): it flies its slot around the
   leader's last known state, dead-reckoned at that state's speed and heading;
2. then *orbits*: a right-hand (clockwise seen from above) circle of
   ``orbit_radius_m`` about the point where it was when the hold ended, at the
   speed it had then (:func:`orbit_positions` gives the desired outputs over
   the horizon).

Its mode stays "lost" through both (the phase is :attr:`VehicleBrain.lost_phase`);
a report or a track that comes back returns it to "comm" or "radar" at once,
and a later loss starts a new hold. A wingman that never knew its leader (the
first tick of a flight) flies on straight from its own estimate.

It imports the numerics (control, estimation, guidance, sensors, state), the message types and the scenario's
schema: never a transport, a clock, analysis or the command line, so that every host runs the same brain.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass, fields, replace
from typing import Any

import numpy as np

from sitl_formation.brain.leader import LeaderGuidance, LeaderLimits
from sitl_formation.config.scenario import Scenario
from sitl_formation.control.problem import NMPTCProblem, Solution, SolveInputs
from sitl_formation.control.solver import shift_inputs, solve
from sitl_formation.errors import SolverError
from sitl_formation.estimation.ekf import OwnStateEKF, TrackerBank, predict_constant, process_noise_cov
from sitl_formation.estimation.imm import DEFAULT_IMM_SWITCH, IMMTrackerBank
from sitl_formation.estimation.turn import DEFAULT_TURN_Q_STD, TurnTrackerBank, predict_turn
from sitl_formation.guidance.orbit import orbit_positions
from sitl_formation.guidance.orders import Order
from sitl_formation.guidance.path import (
    horizon_times,
    path_pose,
    predict_from_plans,
    slot_position,
    slot_positions,
)
from sitl_formation.messages.types import Formation, ModeChange, PeerReport, rounded
from sitl_formation.names import COMM, LOST, RADAR, Mode, OrderKind, TrackerModel
from sitl_formation.plant.sensors import OwnSensorNoise, own_measurement_cov
from sitl_formation.state import IPSI, IV, IX, IY, FloatArray

SEPARATION_RADIUS_M = 300.0
"""A wingman keeps its distance (the NMPTC separation term) from the vehicles this close to it now."""
RADAR_SEPARATION_HORIZON_S = 2.0
"""How far ahead a radar track's prediction counts in the separation term (a shared plan counts over the whole
horizon). Beyond it a track flown on is a guess: in and after a turn a neighbour 70 m away, predicted along
its estimated arc for 5 s, crossed a wingman's plan that the true neighbour never came near, and the
wingman swerved from it (vee-10, seed 5: 19.5 m RMS on radar, 5.4 m with this; a neighbour in formation
closes at a few m/s, so 2 s still sees a real approach from 22.5 m well before 15 m)."""
STRAIGHT, HOLD, ORBIT = "straight", "hold", "orbit"
"""Phases of the "lost" mode: nothing ever known of the leader, dead-reckoning its last track, orbiting."""


@dataclass(frozen=True)
class BrainConfig:
    """Everything one brain needs, built once from the scenario by :func:`brain_config`."""

    sysid: int
    role: str  # "leader" | "wingman"
    problem: NMPTCProblem
    link_timeout_s: float
    own_q: FloatArray  # (4, 4) EKF process noise
    own_r: FloatArray  # (4, 4) own measurement noise
    p0_lambda: float
    tracker_q_std: tuple[float, float, float, float]
    radar_std_m: float
    tracker_drop_after_s: float
    # the radar target model: "imm" (straight and turning: tracker_imm_switch, the turning model
    # tracker_turn_q_std), "turn" (coordinated turn, tracker_turn_q_std) or the paper's "constant"
    tracker_model: TrackerModel = "imm"
    tracker_turn_q_std: tuple[float, float, float, float, float] = DEFAULT_TURN_Q_STD
    tracker_imm_switch: tuple[float, float] = DEFAULT_IMM_SWITCH
    # a wingman on radar solves this problem (the scenario's estimation.radar_mode_r as R); None: ``problem``
    radar_problem: NMPTCProblem | None = None
    # wingmen
    follows: int | None = None
    slot_m: tuple[float, float] | None = None
    # wingmen: (sysid, slot_m) of the vehicles it may build its reference from, nearest first: the followed
    # one, the one that follows, ..., the leader (slot (0, 0)); empty: the followed one is the leader
    chain: tuple[tuple[int, tuple[float, float]], ...] = ()
    # leader: reference path (speed, initial heading, start, segments as (duration_s, rate_rad_s))
    path_speed_mps: float = 0.0
    path_heading_rad: float = 0.0
    path_start_m: tuple[float, float] = (0.0, 0.0)
    path_segments: tuple[tuple[float, float], ...] = ()
    # wingmen, leader lost: dead-reckon its last track this long, then orbit (right) on this radius
    lost_hold_s: float = 10.0
    orbit_radius_m: float = 300.0

    @property
    def ts(self) -> float:
        return self.problem.ts

    @property
    def tick_ms(self) -> int:
        return int(round(self.problem.ts * 1000.0))


def nmptc_problem(scenario: Scenario, solver: str | None = None) -> NMPTCProblem:
    """The scenario's NMPTC problem, optionally with another solver.

    Every field of the scenario's :class:`~sitl_formation.config.scenario.ControlConfig` is the problem's field
    of the same name (one list, one set of defaults: :mod:`sitl_formation.control.defaults`); ``ts`` is the
    scenario's, the problem's other solver settings keep their defaults.
    """
    c = scenario.control
    settings: dict[str, Any] = {f.name: getattr(c, f.name) for f in fields(c)}
    if solver:
        settings["solver"] = solver
    return NMPTCProblem(ts=scenario.ts_s, **settings)


def brain_config(scenario: Scenario, sysid: int, solver: str | None = None) -> BrainConfig:
    """The brain of vehicle ``sysid`` in ``scenario``."""
    spec = scenario.vehicle(sysid)
    n = scenario.noise
    e = scenario.estimation
    lp = scenario.leader_path
    problem = nmptc_problem(scenario, solver)
    return BrainConfig(
        sysid=sysid,
        role=spec.role,
        problem=problem,
        radar_problem=replace(problem, r=e.radar_mode_r) if e.radar_mode_r != problem.r else None,
        link_timeout_s=e.link_timeout_s,
        own_q=process_noise_cov(np.asarray(n.process_std, dtype=float), scenario.ts_s),
        own_r=own_measurement_cov(
            OwnSensorNoise(gps_std_m=n.gps_std_m, speed_std_mps=n.speed_std_mps, heading_std_rad=n.heading_std_rad)
        ),
        p0_lambda=e.p0_lambda,
        tracker_q_std=e.tracker_q_std,
        radar_std_m=n.radar_std_m,
        tracker_drop_after_s=e.tracker_drop_after_s,
        tracker_model=e.tracker_model,
        tracker_turn_q_std=e.tracker_turn_q_std,
        tracker_imm_switch=e.tracker_imm_switch,
        follows=spec.follows,
        slot_m=spec.slot_m,
        chain=tuple((s, scenario.vehicle(s).slot_m or (0.0, 0.0)) for s in scenario.follow_chain(sysid)),
        path_speed_mps=lp.speed_mps,
        path_heading_rad=float(np.deg2rad(lp.heading_deg)),
        path_start_m=lp.start_m,
        path_segments=lp.segments_rad(),
        lost_hold_s=scenario.lost_leader.hold_s,
        orbit_radius_m=scenario.lost_leader.orbit_radius_m,
    )


def dead_reckon(state: FloatArray, dt_s: float) -> FloatArray:
    """``state`` [V, psi, x, y] (4,) flown on ``dt_s`` seconds at constant speed and heading."""
    out = np.array(state, dtype=np.float64)
    out[IX] += dt_s * out[IV] * np.cos(out[IPSI])
    out[IY] += dt_s * out[IV] * np.sin(out[IPSI])
    return out


def _moved_by_slot(state: FloatArray, slot_m: tuple[float, float]) -> FloatArray:
    """``state`` [V, psi, x, y] (4,) with its position moved to ``slot_m`` (forward, right) in its own frame."""
    out = np.array(state, dtype=np.float64)
    out[IX : IY + 1] = slot_position(out, slot_m)
    return out


def _tracker_bank(config: BrainConfig) -> TrackerBank:
    """The radar trackers of ``config.tracker_model``, each with the bank's own start-up covariance for a
    two-point radar start (see :class:`~sitl_formation.estimation.ekf.TrackerBank`)."""
    ts, r, drop = config.ts, config.radar_std_m, config.tracker_drop_after_s
    if config.tracker_model == "imm":
        return IMMTrackerBank(ts, config.tracker_turn_q_std, r, None, drop, config.tracker_imm_switch)
    if config.tracker_model == "turn":
        return TurnTrackerBank(ts, config.tracker_turn_q_std, r, None, drop)
    return TrackerBank(ts, config.tracker_q_std, r, None, drop)


@dataclass(frozen=True)
class Readings:
    """One tick's sensor readings: own [V, psi, x, y] (4,) and radar positions of others."""

    own_z: FloatArray
    radar_ids: np.ndarray
    radar_z: FloatArray


@dataclass(frozen=True)
class StepResult:
    """What one brain step decided."""

    command: FloatArray  # (2,) sent to the plant, never beyond u_max
    clipped: bool  # the solver's first input exceeded u_max and was clipped
    solution: Solution
    solve_time_s: float
    estimate: FloatArray  # (4,) own state estimate used by the controller
    mode: Mode | None  # how it follows its leader (None for the leader)
    outbox: tuple[PeerReport, ...]
    mode_changes: tuple[ModeChange, ...]
    desired: FloatArray  # (N+1, 2) the desired outputs y_d over the horizon the solver tracked
    solve_inputs: SolveInputs | None = None  # what the solver was given (a host may record it to replay)
    reached: tuple[int, ...] = ()  # the leader's mission items completed at this step


def _no_timer() -> float:
    return 0.0


class VehicleBrain:
    """The state one vehicle carries from tick to tick, and its :meth:`step`."""

    def __init__(self, config: BrainConfig, timer: Callable[[], float] = _no_timer) -> None:
        self.config = config
        self._timer = timer
        self._ekf = OwnStateEKF(config.ts, config.own_q, config.own_r, config.p0_lambda)
        self._bank = _tracker_bank(config)
        self._predict_track = predict_constant if config.tracker_model == "constant" else predict_turn
        self._reports: dict[int, PeerReport] = {}
        self._timeout_ms = int(round(config.link_timeout_s * 1000.0))
        self._u_prev = np.zeros(2)
        self._warm: FloatArray | None = None
        self._mode: Mode | None = None
        self._x_hat = np.zeros(4)  # the latest own estimate (what coast() predicts on from)
        self.cold_restarts = 0  # solves done again from a cold start, the warm one having failed
        self._umax = np.asarray(config.problem.u_max_mps2, dtype=float)
        self._umax_l: list[float] = self._umax.tolist()
        self._radar_sep_steps = int(round(RADAR_SEPARATION_HORIZON_S / config.ts))
        # the lost-leader behaviour: the leader's last known (time_ms, state), the orbit once flown
        self._last_known: tuple[int, FloatArray] | None = None
        self._orbit: tuple[FloatArray, float, float] | None = None  # centre (2,), speed, entry course
        self._lost_phase: str | None = None
        # this tick's peer predictions (the leader's is needed twice: to follow it and to keep clear of it)
        self._predicted: dict[int, tuple[Mode, FloatArray] | None] = {}
        # a wingman's slot (forward, right of the leader, m): the scenario's until a ground station moves it, and
        # its chain's (module doc), from the leader's formation as last heard
        self._slot: tuple[float, float] | None = config.slot_m
        self._chain: tuple[tuple[int, tuple[float, float]], ...] = (
            (config.chain or ((config.follows, (0.0, 0.0)),)) if config.follows is not None else ()
        )
        self.formation_version = 0  # a wingman: of the formation it flies; the leader: of the one it broadcasts
        self._formation: Formation | None = None  # the leader's, once a ground station changed it
        # the leader's standing order (its scripted path until told otherwise)
        self.leader: LeaderGuidance | None = None
        if config.role == "leader":
            p = config.problem
            self.leader = LeaderGuidance(LeaderLimits(config.path_speed_mps, p.v_bounds_mps, p.u_max_mps2[1]))

    def order(self, order: Order) -> None:
        """Take an order (:class:`~sitl_formation.guidance.orders.Order`). The leader's: from the next step on
        the reference is the guided flight to its target and the orbit there, a loiter where it is, a mission, or
        (``path``) the scripted path again. A wingman's (``slot``): from the next step on it flies that slot.
        ``ValueError`` for an order the vehicle does not take (only the leader flies a path, only a wingman a
        slot)."""
        sysid = self.config.sysid
        if order.command == "slot":
            if self.leader is not None:
                raise ValueError(f"vehicle {sysid} is the leader: it has no slot")
            self._slot = (float(order.slot_m[0]), float(order.slot_m[1]))
            return
        if order.command == "formation" and self.leader is not None:  # broadcast from the next report on
            self.formation_version += 1
            self._formation = rounded((self.formation_version, order.slots))
            return
        if self.leader is None:
            raise ValueError(f"vehicle {sysid} is a wingman: only the leader takes a {order.command!r} order")
        self.leader.order(order)

    @property
    def slot(self) -> tuple[float, float] | None:
        """The slot a wingman flies (forward, right of the leader, m); None for the leader."""
        return self._slot

    def _take_formation(self, inbox: Sequence[PeerReport]) -> None:
        """A wingman that hears a newer formation from the leader (with its report) flies its slot in it, and
        builds its reference on its chain's slots in it."""
        if not self._chain:
            return
        root = self._chain[-1][0]
        for r in inbox:
            if r.sysid != root or r.formation is None or r.formation[0] <= self.formation_version:
                continue
            self.formation_version = r.formation[0]
            slots = {s: (f, right) for s, f, right in r.formation[1]}
            self._slot = slots.get(self.config.sysid, self._slot)
            self._chain = tuple((s, (0.0, 0.0) if s == root else slots.get(s, slot)) for s, slot in self._chain)

    @property
    def flight_mode(self) -> OrderKind | None:
        """The leader's order flown (``path``, ``guided``, ``loiter``, ``mission``); None for a wingman."""
        return None if self.leader is None else self.leader.mode

    @property
    def mode(self) -> Mode | None:
        return self._mode

    @property
    def command(self) -> FloatArray:
        """The command of the latest step (zero before the first), a copy: what the airframe holds."""
        out: FloatArray = self._u_prev.copy()
        return out

    def plan(self) -> FloatArray | None:
        """The plan it flies on (N, 2): the command held, then the rest of its latest plan as shifted since;
        None before the first step. What a coasting vehicle still reports to its peers."""
        if self._warm is None:
            return None
        out: FloatArray = self._warm.copy()
        out[0] = self._u_prev
        return out

    def coast(self) -> FloatArray:
        """A sample this brain does not fly (real time, the vehicle late): nothing measured, solved or sent;
        the own estimate is predicted across it with the command held, the warm start shifted by it. The
        estimate at the sample's end (once the EKF is started; before, the last one)."""
        if self._ekf.predict(self._u_prev):
            self._x_hat = np.array(self._ekf.x, dtype=float)
        if self._warm is not None:
            self._warm = shift_inputs(self._warm)
        return self._x_hat.copy()

    @property
    def lost_phase(self) -> str | None:
        """In mode "lost": "straight" (leader never known), "hold" or "orbit"; otherwise None."""
        return self._lost_phase

    @property
    def leader_last_known(self) -> tuple[int, FloatArray] | None:
        """``(time_ms, state (4,))``: the leader as last known (a fresh report or a track), or None."""
        if self._last_known is None:
            return None
        return self._last_known[0], self._last_known[1].copy()

    @property
    def orbit(self) -> tuple[FloatArray, float, float] | None:
        """The orbit being flown, ``(centre (2,), speed_mps, entry_course_rad)``, or None."""
        if self._orbit is None:
            return None
        return self._orbit[0].copy(), self._orbit[1], self._orbit[2]

    def step(self, time_ms: int, readings: Readings, inbox: Sequence[PeerReport]) -> StepResult:
        cfg = self.config
        for r in inbox:
            old = self._reports.get(r.sysid)
            if r.sysid != cfg.sysid and (old is None or r.time_ms > old.time_ms):
                self._reports[r.sysid] = r
        self._take_formation(inbox)

        # Estimate: own state (eq. 7-9 start-up, then EKF), other vehicles from radar.
        if self._ekf.step(readings.own_z, self._u_prev):
            x_hat = np.array(self._ekf.x, dtype=float)
        else:
            x_hat = np.array(readings.own_z, dtype=float)
        x_hat[IV] = max(float(x_hat[IV]), 1.0)  # psi_dot = u2 / V needs V > 0
        self._x_hat = x_hat
        t_s = time_ms / 1000.0
        self._bank.step(t_s, readings.radar_ids, readings.radar_z)
        self._predicted = {}

        # Predict and guide: the desired outputs over the horizon.
        n = cfg.problem.horizon
        changes: list[ModeChange] = []
        mode: Mode | None = None
        ordered, reached = self.leader.reference(t_s, x_hat, n, cfg.ts) if self.leader is not None else (None, ())
        if ordered is not None:
            y_ref = ordered
        elif cfg.role == "leader":
            y_ref, _ = path_pose(
                horizon_times(t_s, n, cfg.ts),
                cfg.path_speed_mps,
                cfg.path_heading_rad,
                cfg.path_start_m,
                cfg.path_segments,
            )
        else:
            assert cfg.follows is not None and self._slot is not None
            mode, y_ref = self._follow(time_ms, x_hat)
            if mode != self._mode:
                changes.append(ModeChange(time_ms, cfg.sysid, cfg.follows, mode))
            self._mode = mode

        # Solve the NMPTC problem (eq. 3-6), warm-started from the shifted last plan; a wingman also keeps
        # its distance from every vehicle it knows of nearby (the separation term).
        others = self._others(time_ms, x_hat) if cfg.role == "wingman" and cfg.problem.sep_weight > 0 else None
        problem = cfg.radar_problem if mode == RADAR and cfg.radar_problem is not None else cfg.problem
        t0 = self._timer()
        warm = self._warm
        try:
            sol = solve(problem, x_hat, y_ref, warm=warm, others=others)
        except SolverError:
            if warm is None:
                raise
            # the warm start brakes the model to a standstill (a slow vehicle that coasted under a braking
            # command, say): solved again from a cold start, which keeps the speed
            self.cold_restarts += 1
            warm = None
            sol = solve(problem, x_hat, y_ref, warm=None, others=others)
        solve_time = self._timer() - t0
        self._warm = shift_inputs(sol.u)
        u0 = sol.u[0]
        command = np.minimum(np.maximum(u0, -self._umax), self._umax)  # np.clip, without its Python overhead
        u0l, umax = u0.tolist(), self._umax_l
        clipped = abs(u0l[0]) > umax[0] or abs(u0l[1]) > umax[1]
        self._u_prev = command
        report = PeerReport.make(cfg.sysid, time_ms, x_hat, sol.u, self._formation)
        inputs = SolveInputs(problem, x_hat, y_ref, warm, others)
        return StepResult(
            command, clipped, sol, solve_time, x_hat, mode, (report,), tuple(changes), y_ref, inputs, reached
        )

    def _others(self, time_ms: int, x_hat: FloatArray) -> FloatArray | None:
        """Predicted positions (N+1, M, 2) of the M other vehicles within :data:`SEPARATION_RADIUS_M`.

        From a fresh report (its plan), else from the radar track (flown on as the tracker's model says, as
        for the leader, and only for :data:`RADAR_SEPARATION_HORIZON_S`: NaN, a missing prediction, after
        it); vehicles known neither way are not avoided.
        """
        peers = sorted((set(self._reports) | set(self._bank.ids)) - {self.config.sysid})
        self._predict_from_reports(peers, time_ms)
        known = [k for k in (self._predict_peer(s, time_ms) for s in peers) if k is not None]
        if not known:
            return None
        pos = np.stack([traj for _, traj in known], axis=1)[:, :, IX : IY + 1]  # (N+1, M, 2), in sysid order
        radar = np.array([mode == RADAR for mode, _ in known])
        if radar.any():
            pos[self._radar_sep_steps + 1 :, radar] = np.nan
        near = np.hypot(pos[0, :, 0] - x_hat[IX], pos[0, :, 1] - x_hat[IY]) <= SEPARATION_RADIUS_M
        return pos[:, near] if near.any() else None

    def _fresh(self, sysid: int, time_ms: int) -> PeerReport | None:
        """``sysid``'s last report if it is within the link timeout, else None."""
        r = self._reports.get(sysid)
        return r if r is not None and time_ms - r.time_ms <= self._timeout_ms else None

    def _predict_from_reports(self, peers: Sequence[int], time_ms: int) -> None:
        """:meth:`_predict_peer` of every one of ``peers`` with a fresh report, in one kernel call."""
        cfg = self.config
        todo = [(s, r) for s in peers if s not in self._predicted and (r := self._fresh(s, time_ms)) is not None]
        if not todo:
            return
        trajs = predict_from_plans(
            [r.x for _, r in todo],
            [r.u_plan for _, r in todo],  # float32 to 64: exact
            [(time_ms - r.time_ms) // cfg.tick_ms for _, r in todo],
            cfg.problem.horizon,
            cfg.ts,
        )
        for (s, _), traj in zip(todo, trajs, strict=True):
            self._predicted[s] = (COMM, traj)

    def _predict_peer(self, sysid: int, time_ms: int) -> tuple[Mode, FloatArray] | None:
        """How ``sysid`` is known now and its predicted states (N+1, 4): "comm" from a fresh report's plan
        (Sec. IV.B), else "radar" from its track flown on (Sec. IV.C: along its estimated arc with the "turn"
        tracker, at constant speed and heading with the paper's "constant" one), else None.
        Computed once per tick and peer (the tick's reports and tracks are fixed once :meth:`step` has read them)."""
        if sysid not in self._predicted:
            self._predict_from_reports((sysid,), time_ms)  # "comm", if it has a fresh report
        if sysid not in self._predicted:
            track = self._bank.estimate(sysid)
            cfg = self.config
            self._predicted[sysid] = (
                None if track is None else (RADAR, self._predict_track(track[0], cfg.problem.horizon, cfg.ts))
            )
        return self._predicted[sysid]

    def _follow(self, time_ms: int, x_hat: FloatArray) -> tuple[Mode, FloatArray]:
        """How to follow the leader now, and the desired outputs (N+1, 2) over the horizon."""
        cfg = self.config
        slot = self._slot
        assert cfg.follows is not None and slot is not None
        anchor = self._anchor(time_ms)
        if anchor is not None:
            mode, traj, (fwd, right) = anchor  # the leader itself: slot (0, 0), moved by nothing
            self._orbit = None
            self._lost_phase = None
            self._last_known = (time_ms, _moved_by_slot(traj[0], (-fwd, -right)))
            return mode, slot_positions(traj, (slot[0] - fwd, slot[1] - right))
        return LOST, self._lost_reference(time_ms, x_hat)

    def _anchor(self, time_ms: int) -> tuple[Mode, FloatArray, tuple[float, float]] | None:
        """Whose prediction the reference is built from now (module doc): its mode, its predicted states
        (N+1, 4) and its slot; None if none of the chain is known."""
        cfg = self.config
        assert cfg.follows is not None
        chain = self._chain
        for sysid, slot in reversed(chain):  # a shared plan: the leader's first
            if self._fresh(sysid, time_ms) is not None:
                known = self._predict_peer(sysid, time_ms)
                assert known is not None
                return known[0], known[1], slot
        for sysid, slot in chain:  # a radar track: the nearest first
            known = self._predict_peer(sysid, time_ms)
            if known is not None:
                return known[0], known[1], slot
        return None

    def _lost_reference(self, time_ms: int, x_hat: FloatArray) -> FloatArray:
        """Desired outputs (N+1, 2) with the leader lost: straight on, hold, or orbit (module doc)."""
        cfg = self.config
        assert self._slot is not None
        n, ts = cfg.problem.horizon, cfg.ts
        if self._last_known is None:  # never knew the leader: fly on straight
            self._lost_phase = STRAIGHT
            straight: FloatArray = predict_constant(x_hat, n, ts)[:, IX : IY + 1]
            return straight
        known_ms, leader = self._last_known
        if time_ms - known_ms < int(round(cfg.lost_hold_s * 1000.0)):
            self._lost_phase = HOLD
            now = dead_reckon(leader, (time_ms - known_ms) / 1000.0)
            return slot_positions(predict_constant(now, n, ts), self._slot)
        if self._orbit is None:  # the hold ends here: orbit about this point at this speed
            lo, hi = cfg.problem.v_bounds_mps
            fastest = min(hi, float(np.sqrt(cfg.problem.u_max_mps2[1] * cfg.orbit_radius_m)))
            speed = float(np.clip(x_hat[IV], min(lo, fastest), fastest))
            self._orbit = (np.array(x_hat[IX : IY + 1], dtype=np.float64), speed, float(x_hat[IPSI]))
        self._lost_phase = ORBIT
        centre, speed, entry = self._orbit
        return orbit_positions(centre, cfg.orbit_radius_m, x_hat[IX : IY + 1], speed, n, ts, entry)
