"""The scenario's checks: a TOML document turned into a :class:`~sitl_formation.config.scenario.Scenario`, or one
:class:`~sitl_formation.errors.ScenarioError` naming the first field that is wrong.

:class:`_Table` reads one TOML table with the rules every field shares (unknown keys with a "did you mean",
types, bounds, NaN and infinities refused, integers accepted for floats, booleans never numbers); the
builders below it check what is particular to each table (a wingman's slot, the faults against the duration
and the sysids, a formation's pattern, the Zenoh files of ``[transport]``).

It imports the schema, the limits, the control defaults and the Zenoh file checks; never the solver (numba),
the brain, a transport, a process or analysis.
"""

from __future__ import annotations

import dataclasses
import difflib
import enum
import math
import os
from collections.abc import Iterable, Mapping, Sequence
from datetime import date, time
from pathlib import Path
from typing import cast

from sitl_formation.config.scenario import (
    FAULT_ACTIONS,
    FOLLOW_RULES,
    LOITER_RADIUS_M,
    ORDER_KINDS,
    PATTERNS,
    SIDES,
    START_KINDS,
    ControlConfig,
    EstimationConfig,
    FaultAction,
    FollowRule,
    FormationConfig,
    Home,
    LeaderCommand,
    LeaderPath,
    LinkConfig,
    LinkFault,
    LostLeaderConfig,
    NoiseConfig,
    OrderKind,
    PathSegment,
    Pattern,
    Scenario,
    Side,
    StartKind,
    StartSpec,
    TransportConfig,
    VehicleSpec,
    fmt_number,
    formation_slots,
)
from sitl_formation.config.zenoh_files import zenoh_config_problem
from sitl_formation.errors import ScenarioError
from sitl_formation.guidance.orders import MissionItem, Order, assign_slots
from sitl_formation.limits import (
    GROUND_SYSID,
    LOSS_MAX,
    MAX_LATENCY_S,
    PLAN_INPUTS_MAX,
    SYSID_MAX,
    SYSID_MIN,
    TICK_MS_MIN,
)
from sitl_formation.names import MISSION_KINDS, ROLES, SOLVERS, TRACKER_MODELS, MissionKind, Role, Solver, TrackerModel

# --------------------------------------------------------------------------- validation


class _Missing(enum.Enum):
    MISSING = enum.auto()


_MISSING = _Missing.MISSING


def field_path(path: str, key: str) -> str:
    return f"{path}.{key}" if path else key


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


def did_you_mean(word: str, choices: Iterable[str]) -> str:
    close = difflib.get_close_matches(word, list(choices), n=1)
    return f" (did you mean {close[0]!r}?)" if close else ""


def _bounds_text(gt: float | None, ge: float | None, lt: float | None, le: float | None) -> str:
    lo = f"({fmt_number(gt)}" if gt is not None else (f"[{fmt_number(ge)}" if ge is not None else None)
    hi = f"{fmt_number(lt)})" if lt is not None else (f"{fmt_number(le)}]" if le is not None else None)
    if lo is not None and hi is not None:
        return f"must be in {lo}, {hi}"
    if gt is not None:
        return f"must be > {fmt_number(gt)}"
    if ge is not None:
        return f"must be >= {fmt_number(ge)}"
    if lt is not None:
        return f"must be < {fmt_number(lt)}"
    assert le is not None
    return f"must be <= {fmt_number(le)}"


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
                hint = did_you_mean(key, allowed) or f" (expected one of: {', '.join(allowed)})"
                raise ScenarioError(source, self.field(key), f"unknown key {key!r}{hint}")

    def field(self, key: str) -> str:
        return field_path(self.path, key)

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
            raise ScenarioError(self.source, field, f"{_bounds_text(gt, ge, lt, le)}, got {fmt_number(x)}")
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
            raise self.error(key, f"must be one of {options}, got {v!r}{did_you_mean(v, choices)}")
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
            raise self.error(key, f"the low value {fmt_number(lo)} must be {relation} the high value {fmt_number(hi)}")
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
_COMMAND_KEYS = ("at_s", "command", "x_m", "y_m", "loiter_radius_m", "items", "start", "sysid", "slot_m", "pattern",
                 "spacing_m", "side")  # fmt: skip
_FORMATION_KEYS = _field_names(FormationConfig)
_START_KEYS = ("kind", *_FIXED_KEYS, *_RANDOM_KEYS)


def build_scenario(
    data: Mapping[str, object], source: str, fault_horizon_s: float | None = None, base_dir: Path | None = None
) -> Scenario:
    """Validate ``data``; faults and commands may lie up to ``fault_horizon_s`` if later than duration_s, then
    are cut;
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
        raise top.error("ts_s", f"rounds to a tick of 0 ms (sim time is in whole milliseconds), got {fmt_number(ts_s)}")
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
    commands = tuple(c for c in _commands(top, horizon_s, control, vehicles) if c.at_s <= duration_s)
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
        commands=commands,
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
        radar_mode_r=t.pair("radar_mode_r", d.radar_mode_r, gt=0.0),
        tracker_model=cast(TrackerModel, t.choice("tracker_model", TRACKER_MODELS, d.tracker_model)),
        tracker_turn_q_std=cast(
            tuple[float, float, float, float, float], t.numbers("tracker_turn_q_std", 5, d.tracker_turn_q_std, ge=0.0)
        ),
        tracker_imm_switch=t.pair("tracker_imm_switch", d.tracker_imm_switch, gt=0.0, lt=1.0),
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
            f"an orbit of {fmt_number(radius)} m at up to control.v_bounds_mps[1] = {fmt_number(v_max)} m/s needs "
            f"{lateral:.3g} m/s^2 of lateral acceleration, more than control.u_max_mps2[1] = {fmt_number(u2_max)} "
            f"(the radius must be at least {v_max**2 / u2_max:.4g} m)",
        )
    return LostLeaderConfig(hold_s=hold, orbit_radius_m=radius)


def _transport(t: _Table, vehicles: Sequence[VehicleSpec], base_dir: Path | None) -> TransportConfig:
    if not t.has("zenoh_config"):
        return TransportConfig()
    raw = t.string("zenoh_config", nonempty=True)
    if base_dir is None:
        return TransportConfig(zenoh_config=raw)
    path = raw if os.path.isabs(raw) else os.path.join(base_dir, raw)
    problem = zenoh_config_problem(path, [GROUND_SYSID, *(v.sysid for v in vehicles)])
    if problem is not None:
        raise t.error("zenoh_config", problem)
    return TransportConfig(zenoh_config=path)


def _check_speed(t: _Table, key: str, speeds: Sequence[float], control: ControlConfig) -> None:
    lo, hi = control.v_bounds_mps
    if any(not lo <= s <= hi for s in speeds):
        shown = ", ".join(fmt_number(s) for s in speeds)
        raise t.error(key, f"{shown} m/s is outside control.v_bounds_mps [{fmt_number(lo)}, {fmt_number(hi)}]")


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
                f"{fmt_number(rate)} deg/s at {fmt_number(speed)} m/s needs {lateral:.3g} m/s^2 of lateral acceleration, "
                f"more than control.u_max_mps2[1] = {fmt_number(u2_max)}",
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
    follows = cast(FollowRule, t.choice("follows", FOLLOW_RULES, "leader"))
    if not t.has("start"):
        example = '{ kind = "random", radius_m = 40.0 }'
        raise t.error("start", f"missing required table (the wingmen's start, e.g. {example})")
    st = t.table("start", _START_KEYS)
    if st.has("kind") and st.data["kind"] == "fixed":
        raise st.error("kind", "every generated wingman would start at the same point; use kind = 'random'")
    start = _start(st, control)
    return FormationConfig(
        pattern=pattern, wingmen=wingmen, spacing_m=spacing, start=start, side=side, columns=columns, follows=follows
    )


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
            if follows == sysid:
                raise row.error(
                    "follows", f"sysid {sysid} follows itself; follow the leader ({leader_sysid}) or a wingman"
                )
        if not row.has("start"):
            raise row.error("start", "missing required table")
        start = _start(row.table("start", _START_KEYS), control)
        out.append(VehicleSpec(sysid=sysid, role=role, start=start, slot_m=slot, follows=follows))
    _check_tree(out, {row.integer("sysid"): row for row in rows}, leader_sysid)
    return tuple(out)


def _check_tree(vehicles: Sequence[VehicleSpec], rows: Mapping[int, _Table], leader_sysid: int) -> None:
    """Every chain of ``follows`` ends at the leader: no wingman is part of a cycle of wingmen."""
    follows = {v.sysid: v.follows for v in vehicles}
    for v in vehicles:
        chain = [v.sysid]
        nxt = v.follows
        while nxt is not None and nxt != leader_sysid:
            if nxt in chain:
                loop = " -> ".join(str(s) for s in chain[chain.index(nxt) :] + [nxt])
                problem = f"a cycle of follows ({loop}) that never reaches the leader ({leader_sysid})"
                raise rows[v.sysid].error("follows", problem)
            chain.append(nxt)
            nxt = follows[nxt]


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
        VehicleSpec(sysid=sysid, role="wingman", start=formation.start, slot_m=slot, follows=followed)
        for sysid, slot, followed in zip(ids, formation.slots(), formation.followed(leader.sysid), strict=False)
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


_ORDER_KEYS: dict[str, tuple[str, ...]] = {
    "path": (),
    "guided": ("x_m", "y_m", "loiter_radius_m"),
    "loiter": ("loiter_radius_m",),
    "mission": ("items", "start"),
    "slot": ("sysid", "slot_m"),
    "formation": ("pattern", "spacing_m", "side"),
}
"""The keys each command takes besides ``at_s`` and ``command``."""
_ITEM_KEYS: dict[str, tuple[str, ...]] = {
    "waypoint": ("x_m", "y_m", "radius_m"),
    "loiter_unlim": ("x_m", "y_m", "radius_m"),
    "loiter_time": ("x_m", "y_m", "radius_m", "time_s"),
    "jump": ("jump_to", "repeat"),
}
"""The keys each mission item takes besides ``kind``."""


def _commands(
    top: _Table, duration_s: float, control: ControlConfig, vehicles: Sequence[VehicleSpec]
) -> tuple[LeaderCommand, ...]:
    out: list[LeaderCommand] = []
    for row in top.tables("commands", _COMMAND_KEYS):
        command = cast(OrderKind, row.choice("command", ORDER_KINDS))
        for key in _COMMAND_KEYS[2:]:
            if row.has(key) and key not in _ORDER_KEYS[command]:
                raise row.error(key, f"not used with command = {command!r} (it takes: "
                                f"{', '.join(_ORDER_KEYS[command]) or 'nothing more'})")  # fmt: skip
        if command == "guided":
            for key in ("x_m", "y_m"):
                if not row.has(key):
                    raise row.error(key, "a 'guided' command needs the target: x_m and y_m (north, east of home)")
        if command == "slot":
            for key in ("sysid", "slot_m"):
                if not row.has(key):
                    raise row.error(
                        key, "a 'slot' command needs the wingman (sysid) and its new slot_m = [forward, right]"
                    )
        slots: tuple[tuple[int, float, float], ...] = ()
        if command == "formation":
            slots = _formation_order(row, vehicles)
        items: tuple[MissionItem, ...] = ()
        if command == "mission":
            items = tuple(_item(t) for t in row.tables("items", _ITEM_ALL_KEYS, required=True))
        order = Order(
            command,
            x_m=row.number("x_m", 0.0),
            y_m=row.number("y_m", 0.0),
            loiter_radius_m=row.number("loiter_radius_m", LOITER_RADIUS_M),
            items=items,
            start=row.integer("start", 0),
            slot_m=row.pair("slot_m") if row.has("slot_m") else (0.0, 0.0),
            slots=slots,
        )
        cmd = LeaderCommand(
            at_s=row.number("at_s"), order=order, sysid=row.integer("sysid") if row.has("sysid") else None
        )
        problem = cmd.problem(duration_s, control)
        if problem is not None:
            raise ScenarioError(top.source, field_path(row.path, problem[0]), problem[1])
        if cmd.sysid is not None:
            wingmen = [v.sysid for v in vehicles if v.role == "wingman"]
            if cmd.sysid not in wingmen:
                raise row.error("sysid", f"must be a wingman's ({', '.join(map(str, wingmen))}), got {cmd.sysid}")
        out.append(cmd)
    return tuple(sorted(out, key=lambda c: c.at_s))


FORMATION_PATTERNS = ("vee", "echelon", "line")
"""The patterns a formation command (and ``sitl-formation formation set``) takes (a grid needs its columns)."""


def _formation_order(row: _Table, vehicles: Sequence[VehicleSpec]) -> tuple[tuple[int, float, float], ...]:
    """The slots of a ``formation`` command: its pattern's, given to the wingmen nearest them."""
    pattern = cast(Pattern, row.choice("pattern", FORMATION_PATTERNS))
    spacing = row.number("spacing_m", gt=0.0)
    side = cast(Side, row.choice("side", SIDES, "right"))
    current = {v.sysid: v.slot_m for v in vehicles if v.slot_m is not None}
    return assign_slots(current, formation_slots(pattern, len(current), spacing, side=side))


_ITEM_ALL_KEYS = ("kind", "x_m", "y_m", "radius_m", "time_s", "jump_to", "repeat")


def _item(t: _Table) -> MissionItem:
    kind = cast(MissionKind, t.choice("kind", MISSION_KINDS))
    for key in _ITEM_ALL_KEYS[1:]:
        if t.has(key) and key not in _ITEM_KEYS[kind]:
            raise t.error(key, f"not used by a {kind!r} item (it takes: {', '.join(_ITEM_KEYS[kind])})")
    if kind == "jump":
        if not t.has("jump_to"):
            raise t.error("jump_to", "a 'jump' needs the item it jumps to")
    else:
        for key in ("x_m", "y_m"):
            if not t.has(key):
                raise t.error(key, f"a {kind!r} item needs its place: x_m and y_m (north, east of home)")
    return MissionItem(
        kind,
        x_m=t.number("x_m", 0.0),
        y_m=t.number("y_m", 0.0),
        radius_m=t.number("radius_m", 0.0),
        time_s=t.number("time_s", 0.0),
        jump_to=t.integer("jump_to", 0),
        repeat=t.integer("repeat", 0),
    )


def _check_fault(source: str, path: str, f: LinkFault, duration_s: float, sysids: set[int]) -> None:
    """:meth:`~sitl_formation.config.scenario.LinkFault.problem`, raised as one ScenarioError at ``path``."""
    problem = f.problem(duration_s, sysids)
    if problem is not None:
        raise ScenarioError(source, field_path(path, problem[0]), problem[1])
