"""The scenario: typed, frozen configuration of one formation flight, loaded from TOML.

A scenario is read once at the entry point (file, then command-line overrides,
then validation) and passed down as a :class:`Scenario`. Every field is
type-checked and range-checked; the first problem found raises one
:class:`~sitl_formation.errors.ScenarioError` whose ``str`` is one line,
``SOURCE: FIELD: PROBLEM``, e.g.::

    runs/x.toml: vehicles[1].slot_m: a wingman needs a slot_m = [forward, right]
    runs/x.toml: control.horizn: unknown key 'horizn' (did you mean 'horizon'?)
    runs/x.toml: toml: Expected '=' after a key in a key/value pair (at line 3, column 7)
    packaged:paper (override): seed: expected an integer, got string 'abc'

``FIELD`` is a dotted path through the TOML document; arrays of tables are
indexed from 0 (``vehicles[1]`` is the second ``[[vehicles]]``). Integers are
accepted where floats are expected; booleans are never numbers; NaN and
infinities are rejected.

Frames are those of :mod:`sitl_formation.model`: ``x`` north, ``y`` east, in
metres from home; headings in degrees in the file (``*_deg``), clockwise from
north; a positive turn rate turns right.

TOML layout
-----------
``paper.toml`` in :mod:`sitl_formation.scenarios` is a commented example of
every field. Keys marked (required) have no default; every other key defaults
to the value shown, which is the paper's::

    name = "paper"                 # (required) non-empty string
    description = ""               # one line: what `sitl-formation scenarios` shows
    seed = 1                       # integer >= 0 (default 0); seeds every random draw
    duration_s = 150.0             # (required) > 0
    ts_s = 0.1                     # (required) sample time, > 0 and <= duration_s

    [home]                         # georeference of the local frame's origin
    lat_deg = 36.3721              # [-90, 90]; (lat, lon) = (0, 0) is rejected:
    lon_deg = 127.3604             # [-180, 180]  ground stations hide vehicles there
    alt_m = 100.0                  # [-500, 20000]

    [control]                      # NMPTC, eq. (3)-(6)
    solver = "newton"              # "newton" | "costate"
    horizon = 50                   # integer in [1, 500]: the longest plan a v2v report carries
    q = [1.0, 1.0]                 # output weights (x, y), >= 0
    r = [0.1, 0.1]                 # input weights (u1, u2), > 0
    p = [10.0, 10.0]               # terminal weights (x, y), >= 0
    u_max_mps2 = [5.0, 10.0]       # |u1|, |u2| bounds, > 0
    v_bounds_mps = [15.0, 40.0]    # speed bounds, 0 < low < high
    v_penalty = 100.0              # >= 0
    tol = 1e-6                     # > 0
    max_iter = 100                 # integer >= 1
    costate_epsilon = 1e-10        # > 0
    costate_max_iter = 20000       # integer >= 1
    sep_min_m = 15.0               # > 0: the minimum distance wingmen keep from every other vehicle
    sep_weight = 100.0             # >= 0: weight of the separation penalty (0: off)
    sep_margin = 1.5               # >= 1: the penalty acts below sep_margin * sep_min_m

    [estimation]
    p0_lambda = 10.0               # P(0) = lambda I, > 0
    link_timeout_s = 0.5           # > 0: a peer silent this long is tracked by radar
    tracker_q_std = [3.0, 0.2, 0.5, 0.5]  # >= 0, [m/s^2, rad/s, m/s, m/s]
    tracker_drop_after_s = 2.0     # > 0

    [noise]
    process_std = [0.2, 0.01, 0.5, 0.5]    # w(t), >= 0, [m/s^2, rad/s, m/s, m/s]
    gps_std_m = 5.0                # all > 0
    speed_std_mps = 0.5
    heading_std_rad = 0.02
    radar_std_m = 10.0
    radar_range_m = 1500.0         # > 0

    [leader_path]                  # (required)
    speed_mps = 25.0               # within control.v_bounds_mps
    heading_deg = 0.0              # initial heading of the reference, [-360, 360]
    start_m = [0.0, 0.0]           # [x north, y east]
    [[leader_path.segments]]       # (required, at least one) flown in order;
    duration_s = 40.0              # > 0          the last one extends for ever
    turn_rate_deg_s = 0.0          # 0 = level, > 0 right; speed * rate <= u_max_mps2[1]

    [[vehicles]]                   # (required, at least one, unless [formation]) sysid unique, one leader
    sysid = 1                      # (required) integer in [1, 250]
    role = "leader"                # (required) "leader" | "wingman"
    start = { kind = "fixed", x_m = 0.0, y_m = 0.0, speed_mps = 25.0, heading_deg = 0.0 }

    [[vehicles]]
    sysid = 2
    role = "wingman"
    slot_m = [-50.0, -50.0]        # (wingmen: required) [forward, right] in the leader's frame
    follows = 1                    # wingmen only; default and only allowed value: the leader
    [vehicles.start]               # (required) a sub-table or an inline table
    kind = "random"                # "fixed" (x_m, y_m, speed_mps, heading_deg all required)
    radius_m = 60.0                # | "random": (required) >= 0, around the slot at t = 0
    speed_range_mps = [22.0, 28.0] #   low <= high, within control.v_bounds_mps
    heading_range_deg = [-20.0, 20.0]  # relative to the leader's start heading, [-180, 180]

    [formation]                    # optional: wingmen generated by pattern; [[vehicles]] then
                                   # lists only the leader, or nothing (see below)
    pattern = "vee"                # (required) "vee" | "echelon" | "line" | "grid"
    wingmen = 9                    # (required) integer in [1, 249]; sysids 2..wingmen+1
    spacing_m = 50.0               # (required) > 0
    side = "right"                 # echelon only: "right" | "left"
    columns = 3                    # grid only, and required there: wingmen per row, in [1, wingmen]
    start = { kind = "random", radius_m = 40.0 }  # (required) as [vehicles.start]; "random" only

    [link]                         # the v2v radio before any fault
    loss = 0.0                     # [0, 1]
    latency_s = 0.0                # >= 0

    [lost_leader]                  # a wingman with neither a fresh report nor a radar track
    hold_s = 10.0                  # >= 0: flies on the leader's last known track this long
    orbit_radius_m = 300.0         # > 0: then orbits (right) about where it was;
                                   # v_bounds_mps[1]^2 / radius <= u_max_mps2[1]

    [[faults]]                     # v2v faults, applied in order of at_s
    at_s = 30.0                    # (required) [0, duration_s]; a shorter duration_s
                                   # override drops the faults after its end
    action = "kill"                # (required) "kill" | "restore" | "degrade"
    from = 2                       # sender sysid; absent = every vehicle
    to = 1                         # receiver sysid; absent = every vehicle
    loss = 0.5                     # degrade only, [0, 1]   (a degrade needs
    latency_s = 0.2                # degrade only, >= 0      loss or latency_s)

    [transport]                    # optional: how the processes of `sitl-formation run` reach each other
    zenoh_config = "zenoh/sysid-{sysid}.json5"   # a Zenoh JSON5 configuration handed to every process
                                   # (ground and vehicles) when the command line gives no --zenoh-config;
                                   # relative to this file's folder; {sysid}: each process's sysid (the
                                   # ground's is 255); every file it names must exist and be readable

Formations of any size (``[formation]``): instead of listing every wingman,
a scenario may generate them. Wingman ``i`` (from 1) gets sysid ``i + 1``,
``follows`` the leader, flies the slot below (``(forward, right)`` in metres in
the leader's frame, ``s = spacing_m``, ``k = ceil(i / 2)``) and starts as
``start`` says, around its own slot:

* ``"vee"``: ``(-s k, s k)`` for odd ``i`` (right), ``(-s k, -s k)`` for even ``i`` (left);
* ``"echelon"``: ``(-s i, s i)``, or ``(-s i, -s i)`` with ``side = "left"``;
* ``"line"`` (line abreast): ``(0, s k)`` for odd ``i``, ``(0, -s k)`` for even ``i``;
* ``"grid"``: rows of ``columns`` wingmen behind the leader, row ``r`` (from 1) at
  forward ``-s r``, ``s`` apart laterally and centred on the leader's track (a last,
  partial row is centred on its own).

``[[vehicles]]`` then lists only the leader (any sysid but 2..wingmen+1), or
nothing: the leader is then sysid 1, starting fixed at ``leader_path.start_m``
with the path's speed and heading. A listed wingman next to ``[formation]`` is an
error. :func:`formation_slots` computes the slots; ``Scenario.formation`` keeps
the table. The paper's slots are a ``"vee"`` of 2 wingmen at ``spacing_m = 50``
(mirrored: the paper lists sysid 2 on the left).

The lost-leader behaviour (``[lost_leader]``): when a wingman has neither a
report from its leader fresher than ``estimation.link_timeout_s`` nor a radar
track of it (mode "lost"), it first dead-reckons: for ``hold_s`` seconds after
the leader was last known (the last tick with a fresh report or a track) it
flies its slot around the leader's last known state, flown on at that state's
speed and heading. Then it orbits, turning right, on a circle of
``orbit_radius_m`` about the point where it was when the hold ended, at the
speed it had then. The check against ``control.u_max_mps2[1]`` takes the
fastest speed the wingman may have, ``control.v_bounds_mps[1]``. A wingman that
never knew its leader (the first tick of a flight) flies straight on. It returns
to "comm" or "radar" as soon as a report or a track comes back.

The ``[transport]`` table is deployment, not flight: it is not part of a
scenario's equality (a flight with and without a Zenoh configuration is the
same flight), and only a scenario loaded from a file has its path resolved and
its files checked (:func:`load_scenario`; a scenario rebuilt from a log by
:func:`scenario_from_dict` keeps the path as written, unchecked).

A random start is drawn from ``np.random.default_rng((seed, sysid))``, so each
vehicle's start depends only on the seed and its own sysid (a wingman's also on
the leader's start pose, around which its slot is placed).
"""

from __future__ import annotations

import copy
import dataclasses
import difflib
import enum
import math
import os
import re
import tomllib
from collections.abc import Iterable, Mapping, Sequence
from dataclasses import dataclass
from datetime import date, time
from importlib import resources
from pathlib import Path
from typing import ClassVar, Literal, cast

import numpy as np

from . import nmptc_defaults as D
from .config_files import read_config_file
from .errors import ConfigFileError, ScenarioError
from .guidance import slot_position
from .limits import LOSS_MAX, MAX_LATENCY_S, PLAN_INPUTS_MAX, SYSID_MAX, SYSID_MIN, TICK_MS_MIN
from .names import ROLES, SOLVERS, Role, Solver
from .state import FloatArray, wrap_angle

__all__ = [
    "ControlConfig",
    "EstimationConfig",
    "FaultAction",
    "FormationConfig",
    "Home",
    "LeaderPath",
    "LinkConfig",
    "LinkFault",
    "LostLeaderConfig",
    "NoiseConfig",
    "PathSegment",
    "Pattern",
    "Role",
    "Scenario",
    "Side",
    "Solver",
    "StartKind",
    "StartSpec",
    "TransportConfig",
    "VehicleSpec",
    "formation_slots",
    "initial_state",
    "load_scenario",
    "packaged_scenarios",
    "parse_override",
    "parse_overrides",
    "scenario_from_dict",
]

StartKind = Literal["fixed", "random"]
FaultAction = Literal["kill", "restore", "degrade"]
Pattern = Literal["vee", "echelon", "line", "grid"]
Side = Literal["right", "left"]

START_KINDS: tuple[StartKind, ...] = ("fixed", "random")
FAULT_ACTIONS: tuple[FaultAction, ...] = ("kill", "restore", "degrade")
PATTERNS: tuple[Pattern, ...] = ("vee", "echelon", "line", "grid")
SIDES: tuple[Side, ...] = ("right", "left")

_PACKAGE = "sitl_formation.scenarios"


# --------------------------------------------------------------------------- the schema


@dataclass(frozen=True)
class Home:
    """Geodetic origin of the local frame (GLOBAL_POSITION_INT is georeferenced to it)."""

    lat_deg: float = 36.3721
    lon_deg: float = 127.3604
    alt_m: float = 100.0


@dataclass(frozen=True)
class ControlConfig:
    """The NMPTC problem of eq. (3)-(6) and its solver's settings (data only)."""

    solver: Solver = D.SOLVER
    horizon: int = D.HORIZON
    q: tuple[float, float] = D.Q
    r: tuple[float, float] = D.R
    p: tuple[float, float] = D.P
    u_max_mps2: tuple[float, float] = D.U_MAX_MPS2
    v_bounds_mps: tuple[float, float] = D.V_BOUNDS_MPS
    v_penalty: float = D.V_PENALTY
    tol: float = D.TOL
    max_iter: int = D.MAX_ITER
    costate_epsilon: float = D.COSTATE_EPSILON
    costate_max_iter: int = D.COSTATE_MAX_ITER
    sep_min_m: float = D.SEP_MIN_M
    sep_weight: float = D.SEP_WEIGHT
    sep_margin: float = D.SEP_MARGIN


@dataclass(frozen=True)
class EstimationConfig:
    """EKF start-up (P(0) = lambda I) and the radar target trackers."""

    p0_lambda: float = 10.0
    link_timeout_s: float = 0.5
    tracker_q_std: tuple[float, float, float, float] = (3.0, 0.2, 0.5, 0.5)
    tracker_drop_after_s: float = 2.0


@dataclass(frozen=True)
class NoiseConfig:
    """Process noise w(t) of eq. (1) per state [m/s^2, rad/s, m/s, m/s] and sensor noise."""

    process_std: tuple[float, float, float, float] = (0.2, 0.01, 0.5, 0.5)
    gps_std_m: float = 5.0
    speed_std_mps: float = 0.5
    heading_std_rad: float = 0.02
    radar_std_m: float = 10.0
    radar_range_m: float = 1500.0


@dataclass(frozen=True)
class PathSegment:
    """A piece of the leader's reference: constant turn rate (0 = level, > 0 = right)."""

    duration_s: float
    turn_rate_deg_s: float = 0.0


def _paper_segments() -> tuple[PathSegment, ...]:
    return (PathSegment(40.0, 0.0), PathSegment(40.0, 3.0), PathSegment(70.0, 0.0))


@dataclass(frozen=True)
class LeaderPath:
    """The leader's reference path at constant speed; the last segment extends for ever."""

    speed_mps: float = 25.0
    heading_deg: float = 0.0
    start_m: tuple[float, float] = (0.0, 0.0)
    segments: tuple[PathSegment, ...] = dataclasses.field(default_factory=_paper_segments)

    def segments_rad(self) -> tuple[tuple[float, float], ...]:
        """The segments as ``guidance.path_pose`` takes them: ``(duration_s, turn_rate_rad_s)``."""
        return tuple((s.duration_s, float(np.deg2rad(s.turn_rate_deg_s))) for s in self.segments)


@dataclass(frozen=True)
class StartSpec:
    """A vehicle's initial state: fixed, or drawn at random around its slot.

    ``kind == "fixed"`` uses ``x_m, y_m, speed_mps, heading_deg`` (the others are
    None); ``kind == "random"`` uses ``radius_m, speed_range_mps,
    heading_range_deg`` (the fixed ones are None).
    """

    kind: StartKind
    x_m: float | None = None
    y_m: float | None = None
    speed_mps: float | None = None
    heading_deg: float | None = None
    radius_m: float | None = None
    speed_range_mps: tuple[float, float] = (22.0, 28.0)
    heading_range_deg: tuple[float, float] = (-20.0, 20.0)

    def resolve(
        self,
        seed: int,
        sysid: int,
        slot_position_m: tuple[float, float],
        base_heading_deg: float = 0.0,
    ) -> tuple[float, float, float, float]:
        """The start ``(V, psi_rad, x, y)``; ``psi`` wrapped to (-pi, pi].

        A random start lies uniformly in the disc of ``radius_m`` around
        ``slot_position_m`` [x, y], with speed uniform in ``speed_range_mps`` and
        heading ``base_heading_deg`` plus a uniform draw from ``heading_range_deg``.
        It is drawn from ``np.random.default_rng((seed, sysid))`` alone, so it
        does not depend on any other vehicle's draw. A fixed start ignores the
        arguments.
        """
        if self.kind == "fixed":
            if self.x_m is None or self.y_m is None or self.speed_mps is None or self.heading_deg is None:
                raise ValueError("a fixed start needs x_m, y_m, speed_mps and heading_deg")
            return self.speed_mps, wrap_angle(math.radians(self.heading_deg)), self.x_m, self.y_m
        if self.radius_m is None:
            raise ValueError("a random start needs radius_m")
        rng = np.random.default_rng((seed, sysid))
        rho = self.radius_m * math.sqrt(float(rng.uniform()))
        theta = float(rng.uniform(0.0, 2.0 * math.pi))
        speed = float(rng.uniform(*self.speed_range_mps))
        dpsi = float(rng.uniform(*self.heading_range_deg))
        x = slot_position_m[0] + rho * math.cos(theta)
        y = slot_position_m[1] + rho * math.sin(theta)
        return speed, wrap_angle(math.radians(base_heading_deg + dpsi)), x, y


@dataclass(frozen=True)
class VehicleSpec:
    """One UAV: its MAVLink sysid, role, formation slot and start."""

    sysid: int
    role: Role
    start: StartSpec
    slot_m: tuple[float, float] | None = None
    """Wingmen only: (forward, right) metres in the leader's frame."""
    follows: int | None = None
    """Wingmen only: the leader's sysid."""


@dataclass(frozen=True)
class LinkFault:
    """A change of the v2v radio at sim time ``at_s`` on the directed links from -> to.

    ``None`` for ``from_sysid`` / ``to_sysid`` means every vehicle. ``loss`` and
    ``latency_s`` are the new link properties of a ``degrade`` (0 otherwise).
    """

    at_s: float
    action: FaultAction
    from_sysid: int | None = None
    to_sysid: int | None = None
    loss: float = 0.0
    latency_s: float = 0.0


@dataclass(frozen=True)
class LinkConfig:
    """The v2v radio model's properties before any fault."""

    loss: float = 0.0
    latency_s: float = 0.0


@dataclass(frozen=True)
class LostLeaderConfig:
    """What a wingman does with neither a fresh report nor a radar track of its leader.

    For ``hold_s`` seconds after the leader was last known it flies its slot
    around the leader's last known state dead-reckoned (constant speed and
    heading); then it orbits to the right on a circle of ``orbit_radius_m``
    about where it was when the hold ended, at the speed it had then.
    """

    hold_s: float = 10.0
    orbit_radius_m: float = 300.0


@dataclass(frozen=True)
class TransportConfig:
    """How the processes of a multi-process run reach each other (the ``[transport]`` table)."""

    zenoh_config: str | None = None
    """A Zenoh JSON5 configuration file for every process, ``{sysid}`` standing for each process's sysid
    (:func:`sitl_formation.procs.zenoh_config_for`); resolved against the scenario file's folder; None:
    none. ``--zenoh-config`` on the command line wins over it."""


def formation_slots(
    pattern: Pattern, wingmen: int, spacing_m: float, *, side: Side = "right", columns: int | None = None
) -> tuple[tuple[float, float], ...]:
    """The slots ``(forward, right)`` in metres of wingmen 1..``wingmen`` of a pattern, in order.

    With ``s = spacing_m`` and wingman ``i`` counted from 1 (``k = ceil(i / 2)``):

    * ``"vee"``: ``(-s k, +s k)`` for odd ``i`` (right), ``(-s k, -s k)`` for even ``i`` (left);
    * ``"echelon"``: ``(-s i, +s i)`` on the right, ``(-s i, -s i)`` with ``side = "left"``;
    * ``"line"`` (line abreast): ``(0, +s k)`` for odd ``i``, ``(0, -s k)`` for even ``i``;
    * ``"grid"``: rows of ``columns`` wingmen, row ``r`` (from 1) at forward ``-s r``,
      ``s`` apart laterally and centred on the leader's track; a last, partial row
      is centred on its own.
    """
    if wingmen < 1:
        raise ValueError(f"wingmen must be >= 1, got {wingmen}")
    if not spacing_m > 0.0:
        raise ValueError(f"spacing_m must be > 0, got {spacing_m}")
    s = float(spacing_m)
    out: list[tuple[float, float]] = []
    if pattern == "grid":
        if columns is None or columns < 1:
            raise ValueError(f"a grid needs columns >= 1, got {columns}")
        for j in range(wingmen):
            row, col = divmod(j, columns)
            in_row = min(columns, wingmen - row * columns)
            out.append((-s * (row + 1), s * (col - (in_row - 1) / 2.0)))
        return tuple(out)
    for i in range(1, wingmen + 1):
        k = (i + 1) // 2  # ceil(i / 2)
        sign = 1.0 if i % 2 == 1 else -1.0
        if pattern == "vee":
            out.append((-s * k, sign * s * k))
        elif pattern == "echelon":
            out.append((-s * i, (s if side == "right" else -s) * i))
        elif pattern == "line":
            out.append((0.0, sign * s * k))
        else:
            raise ValueError(f"unknown pattern {pattern!r}")
    return tuple(out)


@dataclass(frozen=True)
class FormationConfig:
    """Wingmen generated by pattern (the ``[formation]`` table): sysids 2..wingmen+1, all following the leader.

    ``side`` is used by ``"echelon"`` only, ``columns`` by ``"grid"`` only (and
    required there); ``start`` is every generated wingman's start, random
    around its own slot.
    """

    pattern: Pattern
    wingmen: int
    spacing_m: float
    start: StartSpec
    side: Side = "right"
    columns: int | None = None

    FIRST_SYSID: ClassVar[int] = 2
    """The first generated wingman's sysid; the others follow in order."""

    @property
    def sysids(self) -> range:
        """The generated wingmen's sysids, in slot order."""
        return range(self.FIRST_SYSID, self.FIRST_SYSID + self.wingmen)

    def slots(self) -> tuple[tuple[float, float], ...]:
        """The slots of wingmen 1..``wingmen`` (see :func:`formation_slots`)."""
        return formation_slots(self.pattern, self.wingmen, self.spacing_m, side=self.side, columns=self.columns)


@dataclass(frozen=True)
class Scenario:
    """One formation flight: timing, configuration of every component, vehicles, faults."""

    name: str
    description: str
    source: str
    """The file it came from, or ``packaged:NAME``."""
    seed: int
    duration_s: float
    ts_s: float
    home: Home
    control: ControlConfig
    estimation: EstimationConfig
    noise: NoiseConfig
    leader_path: LeaderPath
    vehicles: tuple[VehicleSpec, ...]
    faults: tuple[LinkFault, ...]
    link: LinkConfig
    lost_leader: LostLeaderConfig = dataclasses.field(default_factory=LostLeaderConfig)
    formation: FormationConfig | None = None
    """How the wingmen were generated, if by a ``[formation]`` table (they are in ``vehicles`` either way)."""
    transport: TransportConfig = dataclasses.field(default_factory=TransportConfig, compare=False)
    """Deployment, not flight: left out of equality and hashing (see the module doc)."""

    @property
    def leader(self) -> VehicleSpec:
        """The vehicle whose role is leader."""
        return next(v for v in self.vehicles if v.role == "leader")

    @property
    def wingmen(self) -> tuple[VehicleSpec, ...]:
        """The wingmen, in file order."""
        return tuple(v for v in self.vehicles if v.role == "wingman")

    @property
    def n_steps(self) -> int:
        """Number of control steps, ``round(duration_s / ts_s)``."""
        return round(self.duration_s / self.ts_s)

    def vehicle(self, sysid: int) -> VehicleSpec:
        """The vehicle with this sysid; KeyError if there is none."""
        for v in self.vehicles:
            if v.sysid == sysid:
                return v
        raise KeyError(f"{self.source}: no vehicle with sysid {sysid}")

    def with_faults(self, faults: Iterable[LinkFault]) -> Scenario:
        """A copy with these faults (sorted by ``at_s``), checked like a file's ``[[faults]]``."""
        ordered = tuple(sorted(faults, key=lambda f: f.at_s))
        sysids = {v.sysid for v in self.vehicles}
        for i, f in enumerate(ordered):
            _check_fault(self.source, f"faults[{i}]", f, self.duration_s, sysids)
        return dataclasses.replace(self, faults=ordered)


def initial_state(scenario: Scenario, sysid: int) -> FloatArray:
    """The start state ``[V, psi, x, y]`` (4,) of vehicle ``sysid``.

    The leader's random start is around ``leader_path.start_m`` relative to
    ``leader_path.heading_deg``; a wingman's is around its slot placed about
    the leader's start pose, relative to the leader's start heading.
    """
    v = scenario.vehicle(sysid)
    if v.role == "leader":
        path = scenario.leader_path
        state = v.start.resolve(scenario.seed, sysid, path.start_m, path.heading_deg)
    else:
        if v.slot_m is None:
            raise ValueError(f"{scenario.source}: wingman {sysid} has no slot_m")
        lead = initial_state(scenario, scenario.leader.sysid)
        slot = slot_position(lead, v.slot_m)
        anchor = (float(slot[0]), float(slot[1]))
        state = v.start.resolve(scenario.seed, sysid, anchor, math.degrees(float(lead[1])))
    return np.array(state, dtype=np.float64)


# --------------------------------------------------------------------------- loading


def packaged_scenarios() -> list[str]:
    """Names of the scenarios shipped in :mod:`sitl_formation.scenarios`, sorted."""
    root = resources.files(_PACKAGE)
    return sorted(p.name[: -len(".toml")] for p in root.iterdir() if p.name.endswith(".toml"))


def load_scenario(
    name_or_path: str | os.PathLike[str],
    overrides: Mapping[str, object] | None = None,
) -> Scenario:
    """Load a packaged scenario by name, or a ``.toml`` file by path, then apply overrides.

    ``overrides`` maps dotted keys (``"seed"``, ``"control.solver"``,
    ``"vehicles[1].start.radius_m"``) to values, which replace the file's
    before validation, in order; a problem with one is reported with source
    ``"SOURCE (override)"`` and the override's key as the field. An element of
    an array (of tables, or of numbers) is addressed by its index from 0, as
    ``faults[0].at_s`` or ``faults.0.at_s``; it must exist (an override
    replaces, it does not append: set the whole array, ``faults = [{...}]``,
    to change its length). A key that names a table the file lacks creates it.
    """
    text, source = _read_source(name_or_path)
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ScenarioError(source, "toml", str(e)) from None
    except RecursionError:
        raise ScenarioError(source, "toml", "arrays or tables nested too deeply") from None
    # Paths in the file are relative to its folder; a packaged scenario's to the working directory.
    base_dir = Path.cwd() if source.startswith("packaged:") else Path(source).resolve().parent
    return _from_dict_with_overrides(data, source, overrides or {}, base_dir)


def scenario_text(name_or_path: str | os.PathLike[str]) -> tuple[str, str]:
    """The TOML text of a packaged scenario or file, and its source name (as in error messages)."""
    return _read_source(name_or_path)


def scenario_from_dict(
    data: Mapping[str, object],
    source: str,
    overrides: Mapping[str, object] | None = None,
    *,
    base_dir: str | os.PathLike[str] | None = None,
) -> Scenario:
    """Validate a TOML-shaped mapping (as ``tomllib`` returns it) into a :class:`Scenario`.

    ``base_dir``: the folder relative paths (``transport.zenoh_config``) are resolved against, and
    whose files are then checked; None keeps such paths as written, unchecked (a scenario rebuilt
    from a log, perhaps on another machine).
    """
    return _from_dict_with_overrides(data, source, overrides or {}, None if base_dir is None else Path(base_dir))


def parse_override(text: str) -> tuple[str, object]:
    """Split a command-line ``KEY=VALUE``; VALUE is read as a TOML value, else kept as a string.

    ``"seed=3"`` -> ``("seed", 3)``; ``"control.solver=costate"`` ->
    ``("control.solver", "costate")``; ``"control.q=[2, 2]"`` -> ``("control.q", [2, 2])``;
    ``'description="a b"'`` -> ``("description", "a b")``. A VALUE that is no TOML value (a
    bare word, ``5m``) is the string as written; the scenario's validation then judges it.
    A text without ``=`` or without a key raises :class:`ScenarioError` naming it.
    """
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if not sep or not key:
        example = "noise.radar_std_m=5"
        raise ScenarioError("--set", repr(text), f"expected KEY=VALUE, e.g. {example}")
    try:
        value: object = tomllib.loads(f"v = {raw}")["v"]
    except tomllib.TOMLDecodeError:
        value = raw
    except RecursionError:
        raise ScenarioError("--set", key, "arrays or tables nested too deeply") from None
    if _has_datetime(value):  # no field takes one, and the run's log (JSON) could not record it
        raise ScenarioError("--set", key, f"{raw} is a TOML date or time, which no scenario field takes")
    return key, value


def _has_datetime(value: object) -> bool:
    if isinstance(value, (date, time)):  # datetime is a date
        return True
    if isinstance(value, Mapping):
        return any(_has_datetime(v) for v in value.values())
    if isinstance(value, list):
        return any(_has_datetime(v) for v in value)
    return False


def parse_overrides(texts: Iterable[str]) -> dict[str, object]:
    """The overrides of repeated ``--set KEY=VALUE`` options, in order (a key given twice: the last wins).

    Every process of a run parses its ``--set`` options with this one function, so that the
    ground and the vehicles fly the same scenario; see :func:`parse_override` for one option.
    """
    out: dict[str, object] = {}
    for text in texts:
        key, value = parse_override(text)
        out.pop(key, None)  # the last one given is applied last
        out[key] = value
    return out


def _read_source(name_or_path: str | os.PathLike[str]) -> tuple[str, str]:
    """The TOML text and the source label of a packaged name or a file path."""
    as_text = os.fspath(name_or_path)
    packaged = packaged_scenarios()
    if isinstance(name_or_path, str) and as_text in packaged:
        source = f"packaged:{as_text}"
        return resources.files(_PACKAGE).joinpath(f"{as_text}.toml").read_text(encoding="utf-8"), source
    path = Path(as_text)
    looks_like_name = isinstance(name_or_path, str) and "/" not in as_text and os.sep not in as_text and not path.suffix
    if looks_like_name and not path.exists():
        hint = _did_you_mean(as_text, packaged)
        raise ScenarioError(
            as_text,
            "scenario",
            f"neither a packaged scenario ({', '.join(packaged)}) nor a file{hint}",
        )
    try:
        raw = read_config_file(path)  # a regular file of bounded size: a FIFO or /dev/zero is refused, not read
    except ConfigFileError as e:
        raise ScenarioError(as_text, "file", e.problem) from None
    except FileNotFoundError:
        raise ScenarioError(as_text, "file", "not found") from None
    except IsADirectoryError:
        raise ScenarioError(as_text, "file", "is a directory, not a .toml file") from None
    except OSError as e:
        raise ScenarioError(as_text, "file", f"cannot read: {e.strerror or e}") from None
    try:
        return raw.decode("utf-8"), as_text
    except UnicodeDecodeError as e:
        raise ScenarioError(as_text, "toml", f"not valid UTF-8 (byte {e.start})") from None


# --------------------------------------------------------------------------- overrides

_KEY_PART = re.compile(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)")


def _from_dict_with_overrides(
    data: Mapping[str, object], source: str, overrides: Mapping[str, object], base_dir: Path | None = None
) -> Scenario:
    if not overrides:
        return _build(data, source, base_dir=base_dir)
    merged: dict[str, object] = copy.deepcopy(dict(data))
    label = f"{source} (override)"
    for key, value in overrides.items():
        _apply_override(merged, key, value, label)
    # A shorter duration_s flies the first part of the file's flight: the file's faults are
    # checked against the file's own duration, and those after the new end are dropped.
    file_duration = data.get("duration_s")
    fault_horizon_s = None
    if isinstance(file_duration, (int, float)) and not isinstance(file_duration, bool) and file_duration > 0:
        fault_horizon_s = float(file_duration)
    try:
        return _build(merged, source, fault_horizon_s, base_dir)
    except ScenarioError as e:
        for key in overrides:
            canonical = _canonical_key(key)
            if _within(e.field, canonical) or _within(canonical, e.field):
                raise ScenarioError(label, e.field, e.problem) from None
        raise


def _canonical_key(key: str) -> str:
    """A key path as error messages spell it: ``faults.0.at_s`` -> ``faults[0].at_s``."""
    return re.sub(r"\.([0-9]+)(?=\.|\[|$)", r"[\1]", key)


def _within(field: str, key: str) -> bool:
    """Whether ``field`` is ``key`` or lies inside it (``control.q[1]`` is inside ``control.q``)."""
    return field == key or field.startswith((key + ".", key + "["))


def _apply_override(data: dict[str, object], key: str, value: object, label: str) -> None:
    """Set ``data[key]`` for a dotted key with optional [i] indices, creating tables as needed."""
    steps: list[str | int] = []
    for part in key.split("."):
        if part.isascii() and part.isdigit() and steps:  # faults.0.at_s is faults[0].at_s
            steps.append(int(part))
            continue
        m = _KEY_PART.fullmatch(part)
        if m is None:
            raise ScenarioError(label, key, "not a key path like 'control.solver' or 'faults[0].at_s'")
        steps.append(m.group(1))
        steps.extend(int(i) for i in re.findall(r"\[(\d+)\]", m.group(2)))
    node: object = data
    where = ""
    for step, nxt in zip(steps, steps[1:] + [None], strict=True):
        last = nxt is None
        if isinstance(step, int):
            if not isinstance(node, list) or step >= len(node):
                size = len(node) if isinstance(node, list) else 0
                raise ScenarioError(label, key, f"{where} has no element [{step}] (it has {size})")
            if last:
                node[step] = value
            else:
                node = node[step]
            where += f"[{step}]"
            continue
        if not isinstance(node, dict):
            raise ScenarioError(label, key, f"{where} is not a table")
        if last:
            node[step] = value
        else:
            if step not in node:
                node[step] = {} if isinstance(nxt, str) else []
            node = node[step]
        where = _join(where, step)


# --------------------------------------------------------------------------- validation


class _Missing(enum.Enum):
    MISSING = enum.auto()


_MISSING = _Missing.MISSING


def _join(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


def _fmt(x: float) -> str:
    """A number as short as it can be without changing it: 0.1, 200, 1e-06, 127.3604."""
    if isinstance(x, int):
        return str(x)
    short = f"{x:g}"
    return short if float(short) == x else repr(x)


def _describe(v: object) -> str:
    """A value as an error message shows it: its TOML type and, for scalars, the value."""
    if isinstance(v, bool):
        return f"boolean {'true' if v else 'false'}"
    if isinstance(v, int):
        return f"integer {v}"
    if isinstance(v, float):
        return f"float {v!r}"
    if isinstance(v, str):
        shown = v if len(v) <= 40 else v[:37] + "..."
        return f"string {shown!r}"
    if isinstance(v, Mapping):
        return "a table"
    if isinstance(v, (list, tuple)):
        return f"an array of {len(v)}"
    if isinstance(v, (date, time)):
        return f"datetime {v.isoformat()}"
    if v is None:
        return "None"
    return type(v).__name__


def _did_you_mean(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _bounds_text(gt: float | None, ge: float | None, lt: float | None, le: float | None) -> str:
    lo = f"({_fmt(gt)}" if gt is not None else (f"[{_fmt(ge)}" if ge is not None else None)
    hi = f"{_fmt(lt)})" if lt is not None else (f"{_fmt(le)}]" if le is not None else None)
    if lo is not None and hi is not None:
        return f"must be in {lo}, {hi}"
    if gt is not None:
        return f"must be > {_fmt(gt)}"
    if ge is not None:
        return f"must be >= {_fmt(ge)}"
    if lt is not None:
        return f"must be < {_fmt(lt)}"
    assert le is not None
    return f"must be <= {_fmt(le)}"


class _Table:
    """One TOML table being read: typed getters that raise ScenarioError with the field path."""

    def __init__(self, source: str, path: str, data: object, allowed: Sequence[str]) -> None:
        self.source = source
        self.path = path
        if not isinstance(data, Mapping):
            raise ScenarioError(source, path or "scenario", f"expected a table, got {_describe(data)}")
        self.data: Mapping[str, object] = data
        for key in data:
            if key not in allowed:
                hint = _did_you_mean(key, allowed) or f" (expected one of: {', '.join(allowed)})"
                raise ScenarioError(source, self.field(key), f"unknown key {key!r}{hint}")

    def field(self, key: str) -> str:
        return _join(self.path, key)

    def error(self, key: str, problem: str) -> ScenarioError:
        return ScenarioError(self.source, self.field(key), problem)

    def has(self, key: str) -> bool:
        return key in self.data

    def _raw(self, key: str, default: object) -> object:
        if key in self.data:
            return self.data[key]
        if default is _MISSING:
            raise self.error(key, "missing required key")
        return default

    # scalars ---------------------------------------------------------------

    def number(
        self,
        key: str,
        default: float | _Missing = _MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> float:
        return self._number_at(self.field(key), self._raw(key, default), gt, ge, lt, le)

    def _number_at(
        self, field: str, v: object, gt: float | None, ge: float | None, lt: float | None, le: float | None
    ) -> float:
        if isinstance(v, bool) or not isinstance(v, (int, float)):
            raise ScenarioError(self.source, field, f"expected a number, got {_describe(v)}")
        x = float(v)
        if not math.isfinite(x):
            raise ScenarioError(self.source, field, f"must be finite, got {_describe(v)}")
        if (
            (gt is not None and not x > gt)
            or (ge is not None and not x >= ge)
            or (lt is not None and not x < lt)
            or (le is not None and not x <= le)
        ):
            raise ScenarioError(self.source, field, f"{_bounds_text(gt, ge, lt, le)}, got {_fmt(x)}")
        return x

    def integer(
        self, key: str, default: int | _Missing = _MISSING, *, ge: int | None = None, le: int | None = None
    ) -> int:
        v = self._raw(key, default)
        if isinstance(v, bool) or not isinstance(v, int):
            raise self.error(key, f"expected an integer, got {_describe(v)}")
        if (ge is not None and v < ge) or (le is not None and v > le):
            raise self.error(key, f"{_bounds_text(None, ge, None, le)}, got {v}")
        return v

    def optional_integer(self, key: str, *, ge: int | None = None, le: int | None = None) -> int | None:
        return self.integer(key, ge=ge, le=le) if self.has(key) else None

    def string(self, key: str, default: str | _Missing = _MISSING, *, nonempty: bool = False) -> str:
        v = self._raw(key, default)
        if not isinstance(v, str):
            raise self.error(key, f"expected a string, got {_describe(v)}")
        if nonempty and not v.strip():
            raise self.error(key, "must not be empty")
        return v

    def choice(self, key: str, choices: Sequence[str], default: str | _Missing = _MISSING) -> str:
        v = self.string(key, default)
        if v not in choices:
            options = " | ".join(repr(c) for c in choices)
            raise self.error(key, f"must be one of {options}, got {v!r}{_did_you_mean(v, choices)}")
        return v

    # arrays of numbers -------------------------------------------------------

    def numbers(
        self,
        key: str,
        n: int,
        default: tuple[float, ...] | _Missing = _MISSING,
        *,
        gt: float | None = None,
        ge: float | None = None,
        lt: float | None = None,
        le: float | None = None,
    ) -> tuple[float, ...]:
        v = self._raw(key, default)
        if not isinstance(v, (list, tuple)):
            raise self.error(key, f"expected an array of {n} numbers, got {_describe(v)}")
        if len(v) != n:
            raise self.error(key, f"expected an array of {n} numbers, got an array of {len(v)}")
        return tuple(self._number_at(f"{self.field(key)}[{i}]", x, gt, ge, lt, le) for i, x in enumerate(v))

    def pair(
        self, key: str, default: tuple[float, float] | _Missing = _MISSING, **bounds: float
    ) -> tuple[float, float]:
        a, b = self.numbers(key, 2, default, **bounds)
        return a, b

    def quad(
        self, key: str, default: tuple[float, float, float, float] | _Missing = _MISSING, **bounds: float
    ) -> tuple[float, float, float, float]:
        a, b, c, d = self.numbers(key, 4, default, **bounds)
        return a, b, c, d

    def ordered_pair(
        self, key: str, default: tuple[float, float] | _Missing = _MISSING, *, strict: bool, **bounds: float
    ) -> tuple[float, float]:
        lo, hi = self.pair(key, default, **bounds)
        if lo > hi or (strict and lo == hi):
            relation = "less than" if strict else "at most"
            raise self.error(key, f"the low value {_fmt(lo)} must be {relation} the high value {_fmt(hi)}")
        return lo, hi

    # sub-tables ----------------------------------------------------------------

    def table(self, key: str, allowed: Sequence[str], *, required: bool = False) -> _Table:
        if key not in self.data and required:
            raise self.error(key, "missing required table")
        return _Table(self.source, self.field(key), self.data.get(key, {}), allowed)

    def tables(self, key: str, allowed: Sequence[str], *, required: bool = False) -> list[_Table]:
        if key not in self.data:
            if required:
                raise self.error(key, "missing required array of tables")
            return []
        v = self.data[key]
        if not isinstance(v, (list, tuple)):
            raise self.error(key, f"expected an array of tables, got {_describe(v)}")
        return [_Table(self.source, f"{self.field(key)}[{i}]", item, allowed) for i, item in enumerate(v)]


def _field_names(cls: type) -> tuple[str, ...]:
    return tuple(f.name for f in dataclasses.fields(cls))


_TOP_KEYS = tuple(k for k in _field_names(Scenario) if k != "source")
_VEHICLE_KEYS = _field_names(VehicleSpec)
_FIXED_KEYS = ("x_m", "y_m", "speed_mps", "heading_deg")
_RANDOM_KEYS = ("radius_m", "speed_range_mps", "heading_range_deg")
_FAULT_KEYS = ("at_s", "action", "from", "to", "loss", "latency_s")
_FORMATION_KEYS = _field_names(FormationConfig)
_START_KEYS = ("kind", *_FIXED_KEYS, *_RANDOM_KEYS)


def _build(
    data: Mapping[str, object], source: str, fault_horizon_s: float | None = None, base_dir: Path | None = None
) -> Scenario:
    """Validate ``data``; faults may lie up to ``fault_horizon_s`` if later than duration_s, then are cut;
    relative paths are resolved against ``base_dir`` and their files checked (None: kept as written)."""
    top = _Table(source, "", data, _TOP_KEYS)
    name = top.string("name", nonempty=True)
    description = top.string("description", "")
    if any(c in description for c in "\n\r\v\f"):
        raise top.error("description", "must be one line (`sitl-formation scenarios` shows it on one)")
    seed = top.integer("seed", 0, ge=0, le=2**63 - 1)
    duration_s = top.number("duration_s", gt=0.0)
    ts_s = top.number("ts_s", gt=0.0, le=duration_s)
    if int(round(ts_s * 1000.0)) < TICK_MS_MIN:  # the processes' tick, in the whole ms sim time travels in
        raise top.error("ts_s", f"rounds to a tick of 0 ms (sim time is in whole milliseconds), got {_fmt(ts_s)}")
    home = _home(top.table("home", _field_names(Home)))
    control = _control(top.table("control", _field_names(ControlConfig)))
    estimation = _estimation(top.table("estimation", _field_names(EstimationConfig)))
    noise = _noise(top.table("noise", _field_names(NoiseConfig)))
    link = _link(top.table("link", _field_names(LinkConfig)))
    lost_leader = _lost_leader(top.table("lost_leader", _field_names(LostLeaderConfig)), control)
    leader_path = _leader_path(top.table("leader_path", _field_names(LeaderPath), required=True), control)
    formation = _formation(top, control)
    vehicles = _vehicles(top, control, leader_path, formation)
    horizon_s = max(duration_s, fault_horizon_s or 0.0)
    faults = tuple(f for f in _faults(top, horizon_s, {v.sysid for v in vehicles}) if f.at_s <= duration_s)
    transport = _transport(top.table("transport", _field_names(TransportConfig)), vehicles, base_dir)
    return Scenario(
        name=name,
        description=description,
        source=source,
        seed=seed,
        duration_s=duration_s,
        ts_s=ts_s,
        home=home,
        control=control,
        estimation=estimation,
        noise=noise,
        leader_path=leader_path,
        vehicles=vehicles,
        faults=faults,
        link=link,
        lost_leader=lost_leader,
        formation=formation,
        transport=transport,
    )


def _home(t: _Table) -> Home:
    d = Home()
    lat = t.number("lat_deg", d.lat_deg, ge=-90.0, le=90.0)
    lon = t.number("lon_deg", d.lon_deg, ge=-180.0, le=180.0)
    alt = t.number("alt_m", d.alt_m, ge=-500.0, le=20000.0)
    if lat == 0.0 and lon == 0.0:
        raise t.error(
            "lon_deg" if t.has("lon_deg") else "lat_deg", "home at (0, 0): ground stations hide vehicles there"
        )
    return Home(lat_deg=lat, lon_deg=lon, alt_m=alt)


def _control(t: _Table) -> ControlConfig:
    d = ControlConfig()
    return ControlConfig(
        solver=cast(Solver, t.choice("solver", SOLVERS, d.solver)),
        horizon=t.integer("horizon", d.horizon, ge=1, le=PLAN_INPUTS_MAX),  # the longest plan a v2v report carries
        q=t.pair("q", d.q, ge=0.0),
        r=t.pair("r", d.r, gt=0.0),
        p=t.pair("p", d.p, ge=0.0),
        u_max_mps2=t.pair("u_max_mps2", d.u_max_mps2, gt=0.0),
        v_bounds_mps=t.ordered_pair("v_bounds_mps", d.v_bounds_mps, strict=True, gt=0.0),
        v_penalty=t.number("v_penalty", d.v_penalty, ge=0.0),
        tol=t.number("tol", d.tol, gt=0.0),
        max_iter=t.integer("max_iter", d.max_iter, ge=1),
        costate_epsilon=t.number("costate_epsilon", d.costate_epsilon, gt=0.0),
        costate_max_iter=t.integer("costate_max_iter", d.costate_max_iter, ge=1),
        sep_min_m=t.number("sep_min_m", d.sep_min_m, gt=0.0),
        sep_weight=t.number("sep_weight", d.sep_weight, ge=0.0),
        sep_margin=t.number("sep_margin", d.sep_margin, ge=1.0),
    )


def _estimation(t: _Table) -> EstimationConfig:
    d = EstimationConfig()
    return EstimationConfig(
        p0_lambda=t.number("p0_lambda", d.p0_lambda, gt=0.0),
        link_timeout_s=t.number("link_timeout_s", d.link_timeout_s, gt=0.0),
        tracker_q_std=t.quad("tracker_q_std", d.tracker_q_std, ge=0.0),
        tracker_drop_after_s=t.number("tracker_drop_after_s", d.tracker_drop_after_s, gt=0.0),
    )


def _noise(t: _Table) -> NoiseConfig:
    d = NoiseConfig()
    return NoiseConfig(
        process_std=t.quad("process_std", d.process_std, ge=0.0),
        gps_std_m=t.number("gps_std_m", d.gps_std_m, gt=0.0),
        speed_std_mps=t.number("speed_std_mps", d.speed_std_mps, gt=0.0),
        heading_std_rad=t.number("heading_std_rad", d.heading_std_rad, gt=0.0),
        radar_std_m=t.number("radar_std_m", d.radar_std_m, gt=0.0),
        radar_range_m=t.number("radar_range_m", d.radar_range_m, gt=0.0),
    )


def _link(t: _Table) -> LinkConfig:
    d = LinkConfig()
    return LinkConfig(
        loss=t.number("loss", d.loss, ge=0.0, le=LOSS_MAX),
        latency_s=t.number("latency_s", d.latency_s, ge=0.0, le=MAX_LATENCY_S),
    )


def _lost_leader(t: _Table, control: ControlConfig) -> LostLeaderConfig:
    d = LostLeaderConfig()
    hold = t.number("hold_s", d.hold_s, ge=0.0)
    radius = t.number("orbit_radius_m", d.orbit_radius_m, gt=0.0)
    v_max = control.v_bounds_mps[1]
    u2_max = control.u_max_mps2[1]
    lateral = v_max**2 / radius
    if lateral > u2_max:
        raise t.error(
            "orbit_radius_m",
            f"an orbit of {_fmt(radius)} m at up to control.v_bounds_mps[1] = {_fmt(v_max)} m/s needs "
            f"{lateral:.3g} m/s^2 of lateral acceleration, more than control.u_max_mps2[1] = {_fmt(u2_max)} "
            f"(the radius must be at least {v_max**2 / u2_max:.4g} m)",
        )
    return LostLeaderConfig(hold_s=hold, orbit_radius_m=radius)


def _transport(t: _Table, vehicles: Sequence[VehicleSpec], base_dir: Path | None) -> TransportConfig:
    if not t.has("zenoh_config"):
        return TransportConfig()
    raw = t.string("zenoh_config", nonempty=True)
    if base_dir is None:
        return TransportConfig(zenoh_config=raw)
    from .transport.bus import GROUND_SYSID
    from .transport.zenoh_files import zenoh_config_problem

    path = raw if os.path.isabs(raw) else os.path.join(base_dir, raw)
    problem = zenoh_config_problem(path, [GROUND_SYSID, *(v.sysid for v in vehicles)])
    if problem is not None:
        raise t.error("zenoh_config", problem)
    return TransportConfig(zenoh_config=path)


def _check_speed(t: _Table, key: str, speeds: Sequence[float], control: ControlConfig) -> None:
    lo, hi = control.v_bounds_mps
    if any(not lo <= s <= hi for s in speeds):
        shown = ", ".join(_fmt(s) for s in speeds)
        raise t.error(key, f"{shown} m/s is outside control.v_bounds_mps [{_fmt(lo)}, {_fmt(hi)}]")


def _leader_path(t: _Table, control: ControlConfig) -> LeaderPath:
    d = LeaderPath()
    speed = t.number("speed_mps", d.speed_mps, gt=0.0)
    _check_speed(t, "speed_mps", [speed], control)
    heading = t.number("heading_deg", d.heading_deg, ge=-360.0, le=360.0)
    start = t.pair("start_m", d.start_m)
    rows = t.tables("segments", _field_names(PathSegment), required=True)
    if not rows:
        raise t.error("segments", "needs at least one segment")
    segments = []
    u2_max = control.u_max_mps2[1]
    for row in rows:
        duration = row.number("duration_s", gt=0.0)
        rate = row.number("turn_rate_deg_s", 0.0)
        lateral = speed * math.radians(abs(rate))
        if lateral > u2_max:
            raise row.error(
                "turn_rate_deg_s",
                f"{_fmt(rate)} deg/s at {_fmt(speed)} m/s needs {lateral:.3g} m/s^2 of lateral acceleration, "
                f"more than control.u_max_mps2[1] = {_fmt(u2_max)}",
            )
        segments.append(PathSegment(duration_s=duration, turn_rate_deg_s=rate))
    return LeaderPath(speed_mps=speed, heading_deg=heading, start_m=start, segments=tuple(segments))


def _start(t: _Table, control: ControlConfig) -> StartSpec:
    kind = cast(StartKind, t.choice("kind", START_KINDS))
    other = _RANDOM_KEYS if kind == "fixed" else _FIXED_KEYS
    for key in other:
        if t.has(key):
            raise t.error(key, f"only used with kind = {'random' if kind == 'fixed' else 'fixed'!r}, not {kind!r}")
    if kind == "fixed":
        speed = t.number("speed_mps", gt=0.0)
        _check_speed(t, "speed_mps", [speed], control)
        return StartSpec(
            kind="fixed",
            x_m=t.number("x_m"),
            y_m=t.number("y_m"),
            speed_mps=speed,
            heading_deg=t.number("heading_deg", ge=-360.0, le=360.0),
        )
    d = StartSpec(kind="random")
    radius = t.number("radius_m", ge=0.0)
    speeds = t.ordered_pair("speed_range_mps", d.speed_range_mps, strict=False, gt=0.0)
    _check_speed(t, "speed_range_mps", speeds, control)
    headings = t.ordered_pair("heading_range_deg", d.heading_range_deg, strict=False, ge=-180.0, le=180.0)
    return StartSpec(kind="random", radius_m=radius, speed_range_mps=speeds, heading_range_deg=headings)


def _formation(top: _Table, control: ControlConfig) -> FormationConfig | None:
    if not top.has("formation"):
        return None
    t = top.table("formation", _FORMATION_KEYS)
    pattern = cast(Pattern, t.choice("pattern", PATTERNS))
    max_wingmen = SYSID_MAX - FormationConfig.FIRST_SYSID + 1
    wingmen = t.integer("wingmen", ge=1, le=max_wingmen)
    spacing = t.number("spacing_m", gt=0.0)
    if pattern != "echelon" and t.has("side"):
        raise t.error("side", f"only used with pattern = 'echelon', not {pattern!r}")
    side = cast(Side, t.choice("side", SIDES, "right"))
    columns: int | None = None
    if pattern == "grid":
        if not t.has("columns"):
            raise t.error("columns", "a grid needs columns = N, the number of wingmen per row")
        columns = t.integer("columns", ge=1, le=wingmen)
    elif t.has("columns"):
        raise t.error("columns", f"only used with pattern = 'grid', not {pattern!r}")
    if not t.has("start"):
        example = '{ kind = "random", radius_m = 40.0 }'
        raise t.error("start", f"missing required table (the wingmen's start, e.g. {example})")
    st = t.table("start", _START_KEYS)
    if st.has("kind") and st.data["kind"] == "fixed":
        raise st.error("kind", "every generated wingman would start at the same point; use kind = 'random'")
    start = _start(st, control)
    return FormationConfig(pattern=pattern, wingmen=wingmen, spacing_m=spacing, start=start, side=side, columns=columns)


def _vehicles(
    top: _Table, control: ControlConfig, path: LeaderPath, formation: FormationConfig | None
) -> tuple[VehicleSpec, ...]:
    if formation is None and not top.has("vehicles"):
        problem = "missing required array of tables (or a [formation] table that generates the wingmen)"
        raise top.error("vehicles", problem)
    rows = top.tables("vehicles", _VEHICLE_KEYS)
    if formation is not None:
        return _formation_vehicles(top, rows, control, path, formation)
    if not rows:
        raise top.error("vehicles", "needs at least one vehicle")
    first_row: dict[int, str] = {}
    leader: tuple[int, str] | None = None  # sysid, row
    for row in rows:  # sysids and roles first, so that `follows` can be checked against them
        sysid = row.integer("sysid", ge=SYSID_MIN, le=SYSID_MAX)
        if sysid in first_row:
            raise row.error("sysid", f"duplicate sysid {sysid} (also {first_row[sysid]})")
        first_row[sysid] = row.path
        if row.choice("role", ROLES) == "leader":
            if leader is not None:
                raise row.error("role", f"a second leader (the first is {leader[1]}); exactly one is allowed")
            leader = (sysid, row.path)
    if leader is None:
        raise top.error("vehicles", "no vehicle has role = 'leader'; exactly one is needed")
    leader_sysid = leader[0]

    out: list[VehicleSpec] = []
    slots: dict[tuple[float, float], str] = {}
    for row in rows:
        sysid = row.integer("sysid")
        role = cast(Role, row.choice("role", ROLES))
        slot: tuple[float, float] | None = None
        follows: int | None = None
        if role == "leader":
            for key in ("slot_m", "follows"):
                if row.has(key):
                    raise row.error(key, "only wingmen have one; the leader flies the leader_path")
        else:
            if not row.has("slot_m"):
                raise row.error("slot_m", "a wingman needs a slot_m = [forward, right] in the leader's frame")
            slot = row.pair("slot_m")
            if slot == (0.0, 0.0):
                raise row.error("slot_m", "(0, 0) is the leader's own position")
            if slot in slots:
                raise row.error("slot_m", f"the same slot as {slots[slot]}")
            slots[slot] = row.path
            follows = row.integer("follows", leader_sysid)
            if follows not in first_row:
                raise row.error("follows", f"no vehicle has sysid {follows}")
            if follows != leader_sysid:
                raise row.error("follows", f"sysid {follows} is a wingman; wingmen follow the leader ({leader_sysid})")
        if not row.has("start"):
            raise row.error("start", "missing required table")
        start = _start(row.table("start", _START_KEYS), control)
        out.append(VehicleSpec(sysid=sysid, role=role, start=start, slot_m=slot, follows=follows))
    return tuple(out)


def _formation_vehicles(
    top: _Table, rows: list[_Table], control: ControlConfig, path: LeaderPath, formation: FormationConfig
) -> tuple[VehicleSpec, ...]:
    """The leader (listed, or by default sysid 1 fixed on the path's start) and the generated wingmen."""
    ids = formation.sysids
    generated = f"sysids {ids[0]}..{ids[-1]}" if len(ids) > 1 else f"sysid {ids[0]}"
    for row in rows:
        if row.choice("role", ROLES) == "wingman":
            raise ScenarioError(
                top.source,
                row.path,
                f"a listed wingman, but [formation] generates the wingmen ({generated}): "
                "with [formation], [[vehicles]] lists only the leader, or nothing",
            )
    if len(rows) > 1:
        raise rows[1].error("role", f"a second leader (the first is {rows[0].path}); exactly one is allowed")
    if rows:
        row = rows[0]
        sysid = row.integer("sysid", ge=SYSID_MIN, le=SYSID_MAX)
        if sysid in ids:
            problem = f"sysid {sysid} is one of the generated wingmen's ({generated}); "
            problem += f"give the leader 1 or above {ids[-1]}"
            raise row.error("sysid", problem)
        for key in ("slot_m", "follows"):
            if row.has(key):
                raise row.error(key, "only wingmen have one; the leader flies the leader_path")
        if not row.has("start"):
            raise row.error("start", "missing required table")
        leader = VehicleSpec(sysid=sysid, role="leader", start=_start(row.table("start", _START_KEYS), control))
    else:
        x, y = path.start_m
        start = StartSpec(kind="fixed", x_m=x, y_m=y, speed_mps=path.speed_mps, heading_deg=path.heading_deg)
        leader = VehicleSpec(sysid=1, role="leader", start=start)
    wingmen = tuple(
        VehicleSpec(sysid=sysid, role="wingman", start=formation.start, slot_m=slot, follows=leader.sysid)
        for sysid, slot in zip(ids, formation.slots(), strict=False)
    )
    return (leader, *wingmen)


def _faults(top: _Table, duration_s: float, sysids: set[int]) -> tuple[LinkFault, ...]:
    out: list[LinkFault] = []
    for row in top.tables("faults", _FAULT_KEYS):
        action = cast(FaultAction, row.choice("action", FAULT_ACTIONS))
        if action != "degrade":
            for key in ("loss", "latency_s"):
                if row.has(key):
                    raise row.error(key, f"only used with action = 'degrade', not {action!r}")
        elif not (row.has("loss") or row.has("latency_s")):
            raise row.error("action", "a 'degrade' needs loss or latency_s")
        fault = LinkFault(
            at_s=row.number("at_s"),
            action=action,
            from_sysid=row.optional_integer("from"),
            to_sysid=row.optional_integer("to"),
            loss=row.number("loss", 0.0),
            latency_s=row.number("latency_s", 0.0),
        )
        _check_fault(top.source, row.path, fault, duration_s, sysids)
        out.append(fault)
    return tuple(sorted(out, key=lambda f: f.at_s))


def _check_fault(source: str, path: str, f: LinkFault, duration_s: float, sysids: set[int]) -> None:
    """Ranges and cross-references of one fault; shared by the loader and Scenario.with_faults."""

    def fail(key: str, problem: str) -> ScenarioError:
        return ScenarioError(source, _join(path, key), problem)

    if not 0.0 <= f.at_s <= duration_s:
        raise fail("at_s", f"must be in [0, duration_s = {_fmt(duration_s)}], got {_fmt(f.at_s)}")
    if f.action not in FAULT_ACTIONS:
        raise fail("action", f"must be one of {' | '.join(repr(a) for a in FAULT_ACTIONS)}, got {f.action!r}")
    for key, sysid in (("from", f.from_sysid), ("to", f.to_sysid)):
        if sysid is not None and sysid not in sysids:
            raise fail(key, f"no vehicle has sysid {sysid}")
    if f.from_sysid is not None and f.from_sysid == f.to_sysid:
        raise fail("to", f"the link from {f.from_sysid} to itself")
    if not 0.0 <= f.loss <= LOSS_MAX:
        raise fail("loss", f"must be in [0, {LOSS_MAX:g}], got {_fmt(f.loss)}")
    if not (0.0 <= f.latency_s <= MAX_LATENCY_S and math.isfinite(f.latency_s)):
        raise fail("latency_s", f"must be in [0, {MAX_LATENCY_S:g}] s, got {_fmt(f.latency_s)}")
