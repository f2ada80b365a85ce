"""Loading a scenario: a TOML file (or text, or a parsed table) and overrides in, a validated
:class:`~twin.scenario.schema.Scenario` out.

Overrides use dotted keys, ``section.key=value`` (and ``obstacles.N.key`` for the N-th obstacle,
counting from 0). A string value is read as a TOML value (``3``, ``1.5``, ``true``, ``[1, 2]``,
``"text"``, ``[{t_s = 2.0, elbow = -1.0}]``); if that fails it is taken as a bare string. A key
an override names must exist: a misspelt one is refused as coming from the override, with the
nearest key offered.
"""

from __future__ import annotations

import dataclasses
import typing
from pathlib import Path
from typing import Any

from twin.scenario.engine import build, fail, one_line, parse_value, read_input_file, toml_loads, unknown
from twin.scenario.rules import check_rules
from twin.scenario.schema import SECTIONS, ObstacleConfig, Scenario


def _apply_override(raw: dict, dotted: str, value: Any, src: str) -> None:
    parts = dotted.split(".")
    if len(parts) < 2 or any(p == "" for p in parts):
        raise fail(src, dotted, value, "override keys look like section.key or obstacles.N.key")
    section = parts[0]
    if section == "obstacles":
        obstacles = raw.setdefault("obstacles", [])
        if len(parts) != 3 or not (parts[1].isascii() and parts[1].isdigit()):
            raise fail(src, dotted, value, "obstacle overrides look like obstacles.N.key")
        if not isinstance(obstacles, list) or not all(isinstance(o, dict) for o in obstacles):
            raise fail(src, "obstacles", obstacles, "must be an array of tables [[obstacles]]")
        idx = int(parts[1])
        if idx >= len(obstacles):
            raise fail(src, dotted, value, f"the scenario has {len(obstacles)} obstacle(s)")
        _check_key(src, dotted, value, ObstacleConfig)
        obstacles[idx][parts[2]] = parse_value(value)
        return
    if section not in SECTIONS:
        raise unknown(src, dotted, parse_value(value), [*SECTIONS, "obstacles"], "section", part=0)
    cls: Any = SECTIONS[section]
    for part in parts[1:-1]:  # intermediate parts must name nested tables, e.g. sensors.camera
        hint = typing.get_type_hints(cls).get(part)
        if hint is None or not dataclasses.is_dataclass(hint):
            raise fail(src, dotted, value, "override keys look like section.key (or section.table.key)")
        cls = hint
    _check_key(src, dotted, value, cls)
    if dataclasses.is_dataclass(typing.get_type_hints(cls).get(parts[-1])):
        raise fail(src, dotted, value, "names a table; override one of its keys")
    table = raw
    for depth, part in enumerate(parts[:-1]):
        table = table.setdefault(part, {})
        if not isinstance(table, dict):
            raise fail(src, ".".join(parts[: depth + 1]), table, "must be a table")
    table[parts[-1]] = parse_value(value)


def _check_key(src: str, dotted: str, value: Any, cls: Any) -> None:
    """An override's last part must be a key of its table: refused here, as the override's, with
    the nearest key offered (the file's own keys are checked when the scenario is built)."""
    fields = [f.name for f in dataclasses.fields(cls)]
    if dotted.rsplit(".", 1)[-1] not in fields:
        raise unknown(src, dotted, parse_value(value), fields)


def scenario_from_dict(raw: dict, src: str = "<memory>", overrides: dict[str, Any] | None = None) -> Scenario:
    """Validate a parsed TOML document into a :class:`Scenario`, with overrides as
    :func:`load_scenario` takes them (applied to ``raw`` itself: pass a copy to keep it)."""
    if overrides:
        _require_name(raw, src)  # overrides change a scenario, they do not make one
        for key, value in overrides.items():
            _apply_override(raw, key, value, f"{src} (override)")
    for k in raw:
        if k not in SECTIONS and k != "obstacles":
            raise unknown(src, k, raw[k], [*SECTIONS, "obstacles"], "section")
    _require_name(raw, src)
    parts = {name: build(cls, raw.get(name, {}), src, name) for name, cls in SECTIONS.items()}
    obstacles_raw = raw.get("obstacles", [])
    if not isinstance(obstacles_raw, list):
        raise fail(src, "obstacles", obstacles_raw, "must be an array of tables [[obstacles]]")
    obstacles = tuple(build(ObstacleConfig, t, src, f"obstacles.{i}") for i, t in enumerate(obstacles_raw))
    sc = Scenario(**parts, obstacles=obstacles, source=src)
    check_rules(sc)
    return sc


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Load and validate a scenario TOML file.

    Args:
        path: the TOML file (at most MAX_FILE_BYTES, UTF-8 with or without a BOM).
        overrides: ``{"section.key": value}``; string values are parsed as TOML values.

    Raises:
        ScenarioError: a missing or unreadable file, bad TOML, or an invalid key or value.
    """
    text = read_input_file(path, "scenario")
    return scenario_from_text(text, one_line(str(path)), overrides)


def scenario_from_text(text: str, src: str = "<memory>", overrides: dict[str, Any] | None = None) -> Scenario:
    """Validate a scenario given as TOML text (``src`` names it in messages), with overrides as
    :func:`load_scenario` takes them. A study ships the text to its workers, so a Ray node needs
    no copy of the scenario files. The text itself must name the scenario (``[scenario] name``):
    overrides change a scenario, they do not make one.

    Raises:
        ScenarioError: bad TOML, or an invalid key or value.
    """
    src = one_line(src)
    raw = toml_loads(text, src)
    _require_name(raw, src)
    return scenario_from_dict(raw, src, overrides)


def _require_name(raw: dict, src: str) -> None:
    meta = raw.get("scenario")
    if not isinstance(meta, dict) or "name" not in meta:
        raise fail(
            src,
            "scenario.name",
            None,
            'a scenario needs a [scenario] table with its name, e.g. name = "run1"',
        )
