"""Loading a scenario: a packaged name or a TOML file, its command-line overrides, then validation.

A scenario is read once at the entry point (file, then ``--set`` overrides, then the checks of
:mod:`.validate`) and passed down as a :class:`~sitl_formation.config.scenario.Scenario`. An override is a
dotted TOML key (``vehicles[1].start.radius_m``, ``faults.0.at_s``) and a TOML value applied to the document
before validation, so that an override is checked exactly as the file's own value would be.

It imports the schema and the checks; never the solver (numba), the brain, a transport, a process or analysis.
"""

from __future__ import annotations

import copy
import os
import re
import tomllib
from collections.abc import Iterable, Mapping
from datetime import date, time
from importlib import resources
from pathlib import Path

from sitl_formation.config.files import read_config_file
from sitl_formation.config.scenario import Scenario
from sitl_formation.config.validate import build_scenario, did_you_mean, field_path
from sitl_formation.errors import ConfigFileError, ScenarioError

_PACKAGE = "sitl_formation.config.scenarios"
"""Where the packaged scenarios live (``NAME.toml``)."""


# --------------------------------------------------------------------------- loading


def packaged_scenarios() -> list[str]:
    """Names of the scenarios shipped in :mod:`sitl_formation.config.scenarios`, sorted."""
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
        hint = did_you_mean(as_text, packaged)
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
        return build_scenario(data, source, base_dir=base_dir)
    merged: dict[str, object] = copy.deepcopy(dict(data))
    label = f"{source} (override)"
    for key, value in overrides.items():
        _apply_override(merged, key, value, label)
    # A shorter duration_s flies the first part of the file's flight: the file's faults and commands
    # are checked against the file's own duration, and those after the new end are dropped.
    file_duration = data.get("duration_s")
    fault_horizon_s = None
    if isinstance(file_duration, (int, float)) and not isinstance(file_duration, bool) and file_duration > 0:
        fault_horizon_s = float(file_duration)
    try:
        return build_scenario(merged, source, fault_horizon_s, base_dir)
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
        where = field_path(where, step)
