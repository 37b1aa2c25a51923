"""The scenario's schema: the typed, frozen configuration of one formation flight.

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

Frames are those of :mod:`sitl_formation.plant.model`: ``x`` north, ``y`` east, in
metres from home; headings in degrees in the file (``*_deg``), clockwise from
north; a positive turn rate turns right.

``paper.toml`` in :mod:`sitl_formation.config.scenarios` documents every field: its default (the paper's
value), its bounds, and which fields are required. Loading and overrides are :mod:`.load`, the checks
:mod:`.validate`; this module is the schema.

Formations of any size (``[formation]``): instead of listing every wingman,
a scenario may generate them. Wingman ``i`` (from 1) gets sysid ``i + 1``,
``follows`` the leader (or the vehicle ahead of it: below), flies the slot below
(``(forward, right)`` in metres in the leader's frame, ``s = spacing_m``, ``k =
ceil(i / 2)``) and starts as ``start`` says, around its own slot:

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

Who follows whom (``follows``): the vehicles form a tree rooted at the leader.
A wingman's slot is always in the leader's frame (the formation error is judged
against the leader), but its reference is built from the vehicle it follows:
that vehicle's predicted track plus the difference of the two slots, so that a
heading error of a radar track is multiplied by the distance to the followed
vehicle, not to the leader. A listed wingman names any other vehicle
(default: the leader); the chain of ``follows`` must end at the leader, without
cycles. A ``[formation]`` with ``follows = "leader"`` (the default) makes every
wingman follow the leader; ``follows = "ahead"`` makes each follow the nearest
vehicle ahead of it (:func:`formation_follows`: in a vee the one ahead on its
arm, in an echelon the one before it, in a grid the one ahead in its column).
Over a live link a wingman still flies on the leader's own shared plan (see
:mod:`sitl_formation.brain.vehicle`); the tree is whose radar track it flies on,
and how it falls back up the tree before it is "lost".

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
its files checked (:func:`~sitl_formation.config.load.load_scenario`; a scenario rebuilt from a log by
:func:`~sitl_formation.config.load.scenario_from_dict` keeps the path as written, unchecked).

A random start is drawn from ``np.random.default_rng((seed, sysid))``, so each
vehicle's start depends only on the seed and its own sysid (a wingman's also on
the leader's start pose, around which its slot is placed).

It imports the foundations, guidance (the slot geometry) and the control and tracker defaults; never the solver (numba), the
brain, a transport, a process or analysis.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
from collections.abc import Collection, Iterable, Sequence
from dataclasses import dataclass
from typing import ClassVar, Literal

import numpy as np

from sitl_formation.control import defaults as D
from sitl_formation.errors import ScenarioError
from sitl_formation.estimation import defaults as ED
from sitl_formation.guidance.orders import LOITER_RADIUS_M as LOITER_RADIUS_M
from sitl_formation.guidance.orders import Order, order_problem
from sitl_formation.guidance.path import slot_position
from sitl_formation.limits import LOSS_MAX, MAX_LATENCY_S, POS_MAX_M
from sitl_formation.names import ORDER_KINDS as ORDER_KINDS
from sitl_formation.names import OrderKind as OrderKind
from sitl_formation.names import Role, Solver, TrackerModel
from sitl_formation.state import FloatArray, wrap_angle

StartKind = Literal["fixed", "random"]
FaultAction = Literal["kill", "restore", "degrade"]
Pattern = Literal["vee", "echelon", "line", "grid"]
Side = Literal["right", "left"]
FollowRule = Literal["ahead", "leader"]

START_KINDS: tuple[StartKind, ...] = ("fixed", "random")
FAULT_ACTIONS: tuple[FaultAction, ...] = ("kill", "restore", "degrade")
PATTERNS: tuple[Pattern, ...] = ("vee", "echelon", "line", "grid")
SIDES: tuple[Side, ...] = ("right", "left")
FOLLOW_RULES: tuple[FollowRule, ...] = ("ahead", "leader")


def fmt_number(x: float) -> str:
    """A number as short as it can be without changing it: 0.1, 200, 1e-06, 127.3604 (as errors show it)."""
    if isinstance(x, int):
        return str(x)
    short = f"{x:g}"
    return short if float(short) == x else repr(x)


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
    """EKF start-up (P(0) = lambda I) and the radar target trackers.

    ``tracker_model`` is the radar target model: ``"imm"`` (an IMM of straight flight and a coordinated turn,
    the turning model's process noise ``tracker_turn_q_std``, ``tracker_imm_switch`` the probabilities per
    sample of going into a turn and out of one; predicted along the mixture's arc), ``"turn"`` (the coordinated turn alone, process noise
    ``tracker_turn_q_std``, predicted along its arc) or ``"constant"`` (the paper's constant speed and heading,
    process noise ``tracker_q_std``, predicted straight on).

    ``radar_mode_r`` are the input weights ``R`` of eq. (3) a wingman's NMPTC uses while it flies on radar
    (``control.r`` otherwise). Larger than ``control.r`` they keep the tracker's remaining noise out of the
    inputs; ``radar_mode_r = control.r`` is the paper's problem in every mode.
    """

    p0_lambda: float = 10.0
    link_timeout_s: float = 0.5
    tracker_q_std: tuple[float, float, float, float] = ED.CONSTANT_Q_STD
    tracker_drop_after_s: float = 2.0
    tracker_model: TrackerModel = "imm"
    tracker_turn_q_std: tuple[float, float, float, float, float] = ED.TURN_Q_STD
    tracker_imm_switch: tuple[float, float] = ED.IMM_SWITCH
    radar_mode_r: tuple[float, float] = ED.RADAR_MODE_R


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
    """Wingmen only: the sysid of the vehicle it follows (the leader, or a wingman whose chain ends at it)."""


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

    def problem(self, duration_s: float, sysids: Collection[int]) -> tuple[str, str] | None:
        """The first thing wrong with this fault in a flight of ``duration_s`` among ``sysids``: (its key, the
        problem in words), or None. The loader and :meth:`Scenario.with_faults` both check it."""
        if not 0.0 <= self.at_s <= duration_s:
            return "at_s", f"must be in [0, duration_s = {fmt_number(duration_s)}], got {fmt_number(self.at_s)}"
        if self.action not in FAULT_ACTIONS:
            return "action", f"must be one of {' | '.join(repr(a) for a in FAULT_ACTIONS)}, got {self.action!r}"
        for key, sysid in (("from", self.from_sysid), ("to", self.to_sysid)):
            if sysid is not None and sysid not in sysids:
                return key, f"no vehicle has sysid {sysid}"
        if self.from_sysid is not None and self.from_sysid == self.to_sysid:
            return "to", f"the link from {self.from_sysid} to itself"
        if not 0.0 <= self.loss <= LOSS_MAX:
            return "loss", f"must be in [0, {LOSS_MAX:g}], got {fmt_number(self.loss)}"
        if not (0.0 <= self.latency_s <= MAX_LATENCY_S and math.isfinite(self.latency_s)):
            return "latency_s", f"must be in [0, {MAX_LATENCY_S:g}] s, got {fmt_number(self.latency_s)}"
        return None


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
    (:func:`sitl_formation.host.procs.zenoh_config_for`); resolved against the scenario file's folder; None:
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


def formation_follows(slots_m: Sequence[tuple[float, float]]) -> tuple[int, ...]:
    """Whom each wingman of a formation follows: 0 for the leader, ``j`` for wingman ``j`` (from 1).

    ``slots_m`` are the wingmen's slots ``(forward, right)`` in order (the leader's is ``(0, 0)``). Wingman
    ``i`` follows the nearest of the vehicles before it (the leader and wingmen ``1 .. i-1``) whose slot is
    strictly ahead of its own, or, with none ahead (a line abreast), not behind it; a tie goes to the one
    farther forward, then to the one listed first. In a vee that is the wingman ahead on the same arm, in
    an echelon the one before it, in a line abreast the one inside it on the same side, in a grid the one
    ahead in the same column (the front row follows the leader). Every chain ends at the leader, since each
    wingman follows one listed before it.
    """
    points = [(0.0, 0.0), *slots_m]
    out: list[int] = []
    for i in range(1, len(points)):
        fwd, right = points[i]
        before = range(i)
        ahead = [j for j in before if points[j][0] > fwd] or [j for j in before if points[j][0] >= fwd]
        if not ahead:
            raise ValueError(f"wingman {i} at {points[i]} has no vehicle before it that is not behind it")
        best = min(ahead, key=lambda j: (math.dist(points[j], (fwd, right)), -points[j][0], j))
        out.append(best)
    return tuple(out)


@dataclass(frozen=True)
class FormationConfig:
    """Wingmen generated by pattern (the ``[formation]`` table): sysids 2..wingmen+1.

    ``side`` is used by ``"echelon"`` only, ``columns`` by ``"grid"`` only (and
    required there); ``start`` is every generated wingman's start, random
    around its own slot; ``follows`` says whom each follows: ``"leader"`` the leader,
    ``"ahead"`` the nearest vehicle ahead of it (:func:`formation_follows`).
    """

    pattern: Pattern
    wingmen: int
    spacing_m: float
    start: StartSpec
    side: Side = "right"
    columns: int | None = None
    follows: FollowRule = "leader"

    FIRST_SYSID: ClassVar[int] = 2
    """The first generated wingman's sysid; the others follow in order."""

    @property
    def sysids(self) -> range:
        """The generated wingmen's sysids, in slot order."""
        return range(self.FIRST_SYSID, self.FIRST_SYSID + self.wingmen)

    def slots(self) -> tuple[tuple[float, float], ...]:
        """The slots of wingmen 1..``wingmen`` (see :func:`formation_slots`)."""
        return formation_slots(self.pattern, self.wingmen, self.spacing_m, side=self.side, columns=self.columns)

    def followed(self, leader_sysid: int) -> tuple[int, ...]:
        """The sysid each generated wingman follows, in slot order (by :attr:`follows`)."""
        if self.follows == "leader":
            return (leader_sysid,) * self.wingmen
        ids = self.sysids
        return tuple(leader_sysid if j == 0 else ids[j - 1] for j in formation_follows(self.slots()))


@dataclass(frozen=True)
class LeaderCommand:
    """An order at sim time ``at_s`` (a scenario's ``[[commands]]``, or one a ground station gave in flight): the
    :class:`~sitl_formation.guidance.orders.Order` (``path``, ``guided``, ``loiter``, ``mission`` to the leader;
    ``slot`` to the wingman ``sysid``), taken before the step of the first tick at or after ``at_s``."""

    at_s: float
    order: Order
    sysid: int | None = None
    """Who takes it: None for the leader (every order but ``slot``); a wingman's sysid for a ``slot``."""

    @property
    def command(self) -> OrderKind:
        return self.order.command

    def to(self, leader: int) -> int:
        """The sysid that takes it."""
        return leader if self.sysid is None else self.sysid

    def problem(self, duration_s: float, control: ControlConfig) -> tuple[str, str] | None:
        """The first thing wrong with this command in a flight of ``duration_s`` under ``control``: (its key, the
        problem in words), or None. (Whether ``sysid`` is a wingman of the flight is the scenario's to check.)"""
        if not (0.0 <= self.at_s <= duration_s):
            return "at_s", f"must be in [0, duration_s = {fmt_number(duration_s)}], got {fmt_number(self.at_s)}"
        if self.command not in ORDER_KINDS:
            return "command", f"must be one of {' | '.join(repr(c) for c in ORDER_KINDS)}, got {self.command!r}"
        return order_problem(self.order, control.v_bounds_mps[0], control.u_max_mps2[1], POS_MAX_M)

    def tick(self, ts_s: float) -> int:
        """The tick that carries it: the first whose time is at or after ``at_s`` (ticks in whole ms)."""
        return math.ceil(int(round(self.at_s * 1000.0)) / int(round(ts_s * 1000.0)))


def with_commands(scenario: Scenario, extra: Sequence[LeaderCommand]) -> Scenario:
    """``scenario`` with ``extra`` commands too (a ground station's, dated at their ticks), in time order (a
    scenario's command first at the same time)."""
    if not extra:
        return scenario
    return dataclasses.replace(scenario, commands=tuple(sorted((*scenario.commands, *extra), key=lambda c: c.at_s)))


def commands_due(commands: Sequence[LeaderCommand], k: int, ts_s: float) -> list[LeaderCommand]:
    """The commands of tick ``k``, in order (:meth:`LeaderCommand.tick`); :meth:`LeaderCommand.to` says who takes
    each."""
    return [c for c in commands if c.tick(ts_s) == k]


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
    commands: tuple[LeaderCommand, ...] = ()
    """Orders to the leader at set times (``[[commands]]``), in time order."""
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

    def follow_chain(self, sysid: int) -> tuple[int, ...]:
        """The vehicles wingman ``sysid`` can fall back on, nearest first: the one it follows, the one that
        one follows, ..., the leader (validation guarantees the chain ends there). Empty for the leader."""
        chain: list[int] = []
        v = self.vehicle(sysid)
        while v.follows is not None and len(chain) < len(self.vehicles):
            chain.append(v.follows)
            v = self.vehicle(v.follows)
        return tuple(chain)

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
            if (problem := f.problem(self.duration_s, sysids)) is not None:
                raise ScenarioError(self.source, f"faults[{i}].{problem[0]}", problem[1])
        return dataclasses.replace(self, faults=ordered)


def scenario_digest(scenario: Scenario) -> str:
    """16 hex digits of the SHA-256 of everything a flight depends on: every field but where the scenario came
    from (``source``) and how the processes reach each other (``transport``). Two processes whose digests are
    equal fly the same scenario, overrides included; a vehicle's ready carries it, so that a host that joins a
    flight with another file, seed or ``--set`` is refused by name instead of flying another flight."""
    flight = dataclasses.replace(scenario, source="", transport=TransportConfig())
    return hashlib.sha256(repr(flight).encode()).hexdigest()[:16]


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
