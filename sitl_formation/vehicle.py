"""The vehicle brain: one step per tick, sense -> estimate -> predict -> guide -> solve.

The brain is the whole method of the paper for one UAV, and the only one: the
UAV process, :mod:`sitl_formation.simulate` and the tests all call
:meth:`VehicleBrain.step`. It does no I/O and reads no clock; the host hands in
sim time, the sensor readings and the reports received since the last tick, and
gets back the command for the plant and the reports to send. (A host that wants
solver times passes a ``timer``, e.g. ``time.perf_counter``; the brain only
subtracts two of its readings.)

Following a peer (Sec. IV.B-C). Nobody tells the brain that a link died. While
the newest report from its leader is no older than ``link_timeout_s`` the
wingman flies on the shared estimate and plan (mode "comm"); when it goes stale
it flies on its radar tracker's estimate, predicted at constant speed and
heading (mode "radar"); when reports flow again it goes back to "comm". With
neither it is "lost" and flies on straight from its own estimate.
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from .control import NMPTCProblem, Solution, shift_inputs, solve
from .estimation import OwnStateEKF, TrackerBank, predict_constant, process_noise_cov
from .guidance import horizon_times, path_pose, predict_from_plan, slot_positions
from .messages import ModeChange, PeerReport
from .model import IV, IX, IY, FloatArray
from .scenario import Scenario
from .sensors import OwnSensorNoise, own_measurement_cov

COMM, RADAR, LOST = "comm", "radar", "lost"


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
    # wingmen
    follows: int | None = None
    slot_m: tuple[float, float] | None = None
    # leader: reference path (speed, initial heading, start, segments as (duration_s, rate_rad_s))
    path_speed_mps: float = 0.0
    path_heading_rad: float = 0.0
    path_start_m: tuple[float, float] = (0.0, 0.0)
    path_segments: tuple[tuple[float, float], ...] = ()

    @property
    def ts(self) -> float:
        return self.problem.ts

    @property
    def tick_ms(self) -> int:
        return int(round(self.problem.ts * 1000.0))


def nmptc_problem(scenario: Scenario, solver: str | None = None) -> NMPTCProblem:
    """The scenario's NMPTC problem, optionally with another solver."""
    c = scenario.control
    return NMPTCProblem(
        horizon=c.horizon,
        ts=scenario.ts_s,
        q=c.q,
        r=c.r,
        p=c.p,
        u_max=c.u_max_mps2,
        v_bounds=c.v_bounds_mps,
        solver=solver or c.solver,
        v_penalty=c.v_penalty,
        tol=c.tol,
        max_iter=c.max_iter,
        epsilon=c.costate_epsilon,
        costate_max_iter=c.costate_max_iter,
    )


def brain_config(scenario: Scenario, sysid: int, solver: str | None = None) -> BrainConfig:
    """The brain of vehicle ``sysid`` in ``scenario``."""
    spec = scenario.vehicle(sysid)
    n = scenario.noise
    e = scenario.estimation
    lp = scenario.leader_path
    return BrainConfig(
        sysid=sysid,
        role=spec.role,
        problem=nmptc_problem(scenario, solver),
        link_timeout_s=e.link_timeout_s,
        own_q=process_noise_cov(np.asarray(n.process_std, dtype=float), scenario.ts_s),
        own_r=own_measurement_cov(
            OwnSensorNoise(gps_std_m=n.gps_std_m, speed_std_mps=n.speed_std_mps, heading_std_rad=n.heading_std_rad)
        ),
        p0_lambda=e.p0_lambda,
        tracker_q_std=e.tracker_q_std,
        radar_std_m=n.radar_std_m,
        tracker_drop_after_s=e.tracker_drop_after_s,
        follows=spec.follows,
        slot_m=spec.slot_m,
        path_speed_mps=lp.speed_mps,
        path_heading_rad=float(np.deg2rad(lp.heading_deg)),
        path_start_m=lp.start_m,
        path_segments=tuple((s.duration_s, float(np.deg2rad(s.turn_rate_deg_s))) for s in lp.segments),
    )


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
    mode: str | None  # how it follows its leader (None for the leader)
    outbox: tuple[PeerReport, ...]
    mode_changes: tuple[ModeChange, ...]


def _no_timer() -> float:
    return 0.0


class VehicleBrain:
    """The state one vehicle carries from tick to tick, and its :meth:`step`."""

    def __init__(self, config: BrainConfig, timer: Callable[[], float] = _no_timer) -> None:
        self.config = config
        self._timer = timer
        self._ekf = OwnStateEKF(config.ts, config.own_q, config.own_r, config.p0_lambda)
        self._bank = TrackerBank(
            config.ts,
            np.asarray(config.tracker_q_std, dtype=float),
            config.radar_std_m,
            None,  # the bank's own start-up covariance for a two-point radar start (see TrackerBank)
            config.tracker_drop_after_s,
        )
        self._reports: dict[int, PeerReport] = {}
        self._u_prev = np.zeros(2)
        self._warm: FloatArray | None = None
        self._mode: str | None = None
        self._umax = np.asarray(config.problem.u_max, dtype=float)

    @property
    def mode(self) -> str | None:
        return self._mode

    def step(self, time_ms: int, readings: Readings, inbox: Sequence[PeerReport]) -> StepResult:
        cfg = self.config
        for r in inbox:
            old = self._reports.get(r.sysid)
            if r.sysid != cfg.sysid and (old is None or r.time_ms > old.time_ms):
                self._reports[r.sysid] = r

        # Estimate: own state (eq. 7-9 start-up, then EKF), other vehicles from radar.
        if self._ekf.step(readings.own_z, self._u_prev):
            x_hat = np.array(self._ekf.x, dtype=float)
        else:
            x_hat = np.array(readings.own_z, dtype=float)
        x_hat[IV] = max(float(x_hat[IV]), 1.0)  # psi_dot = u2 / V needs V > 0
        t_s = time_ms / 1000.0
        self._bank.step(t_s, readings.radar_ids, readings.radar_z)

        # Predict and guide: the desired outputs over the horizon.
        n = cfg.problem.horizon
        changes: list[ModeChange] = []
        mode: str | None = None
        if cfg.role == "leader":
            y_ref, _ = path_pose(
                horizon_times(t_s, n, cfg.ts), cfg.path_speed_mps, cfg.path_heading_rad, cfg.path_start_m, cfg.path_segments
            )
        else:
            assert cfg.follows is not None and cfg.slot_m is not None
            mode, leader_traj = self._leader_future(time_ms, x_hat)
            y_ref = slot_positions(leader_traj, cfg.slot_m) if mode != LOST else leader_traj[:, IX : IY + 1]
            if mode != self._mode:
                changes.append(ModeChange(time_ms, cfg.sysid, cfg.follows, mode))
            self._mode = mode

        # Solve the NMPTC problem (eq. 3-6), warm-started from the shifted last plan.
        t0 = self._timer()
        sol = solve(cfg.problem, x_hat, y_ref, warm=self._warm)
        solve_time = self._timer() - t0
        self._warm = shift_inputs(sol.u)
        u0 = sol.u[0]
        command = np.clip(u0, -self._umax, self._umax)
        clipped = bool(np.any(np.abs(u0) > self._umax))
        self._u_prev = command
        report = PeerReport.make(cfg.sysid, time_ms, x_hat, sol.u)
        return StepResult(command, clipped, sol, solve_time, x_hat, mode, (report,), tuple(changes))

    def _leader_future(self, time_ms: int, x_hat: FloatArray) -> tuple[str, FloatArray]:
        """How to follow the leader now, and its predicted trajectory (N+1, 4)."""
        cfg = self.config
        assert cfg.follows is not None
        n = cfg.problem.horizon
        r = self._reports.get(cfg.follows)
        timeout_ms = int(round(cfg.link_timeout_s * 1000.0))
        if r is not None and time_ms - r.time_ms <= timeout_ms:
            age = (time_ms - r.time_ms) // cfg.tick_ms
            return COMM, predict_from_plan(r.x.astype(float), r.u_plan.astype(float), age, n, cfg.ts)
        track = self._bank.estimate(cfg.follows)
        if track is not None:
            return RADAR, predict_constant(track[0], n, cfg.ts)
        return LOST, predict_constant(x_hat, n, cfg.ts)
