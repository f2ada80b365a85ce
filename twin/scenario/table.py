"""The settings table: every scenario key with its default, its allowed values and its meaning,
generated from the schema (docs/scenarios.md holds it; a test checks that it is current)."""

from __future__ import annotations

import dataclasses
import typing
from typing import Any

from twin.scenario.engine import range_text
from twin.scenario.schema import ARM_RANGES, SECTIONS, ArmTarget, ObstacleConfig


def _default_text(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        v = f.default
    else:
        return ""
    if v is None:
        return "unset"
    if isinstance(v, str):
        return f'"{v}"' if v else '""'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, tuple):
        return json_text(v) if len(str(v)) <= 40 else "(see file)"
    return f"{v:g}" if isinstance(v, float) else str(v)


def json_text(v: Any) -> str:
    """A default as TOML would spell it (arrays in brackets)."""
    if isinstance(v, tuple):
        return "[" + ", ".join(json_text(x) for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _allowed_text(meta: dict, tp: Any) -> str:
    if meta.get("choices"):
        return ", ".join(f"`{c}`" for c in meta["choices"])
    if meta.get("pattern"):
        empty = " (or empty)" if meta["pattern"].endswith("?") else ""
        return "1-64 of `A-Z a-z 0-9 . _ -`, first a letter or digit" + empty
    if tp is str and meta.get("max_len") is not None:
        return f"at most {meta['max_len']} characters"
    if tp is bool:
        return "`true`, `false`"
    parts = []
    per_element = [b for b in (meta.get("gt"), meta.get("ge"), meta.get("le")) if isinstance(b, tuple)]
    if per_element:
        parts.append(" ".join(range_text(meta, i) for i in range(len(per_element[0]))))
    elif range_text(meta):
        parts.append(range_text(meta))
    if meta.get("min_len") is not None or meta.get("max_len") is not None:
        parts.append(f"{meta.get('min_len') or 0}-{meta.get('max_len') or 'any'} entries")
    return "; ".join(parts) or "any"


def settings_rows() -> list[tuple[str, str, str, str]]:
    """Every scenario key as (key, default, allowed values, meaning), in the schema's order."""
    rows = []

    def add(prefix: str, cls: type) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]):
                add(f"{prefix}.{f.name}", hints[f.name])
                continue
            meta = f.metadata
            allowed = _allowed_text(meta, hints[f.name])
            if cls is ArmTarget and f.name in ARM_RANGES:
                allowed = "[{:g}, {:g}]".format(*ARM_RANGES[f.name])
            rows.append((f"{prefix}.{f.name}", _default_text(f), allowed, meta["doc"]))

    for name, cls in SECTIONS.items():
        add(name, cls)
    add("manipulator.schedule[i]", ArmTarget)
    add("obstacles.N", ObstacleConfig)
    return rows


def table_row(row: tuple[str, str, str, str]) -> str:
    """One row of the settings table in markdown."""
    key, default, allowed, doc = row
    return f"| `{key}` | `{default}` | {allowed} | {doc.replace('|', '/')} |"


def settings_table() -> str:
    """Every scenario key with its default, its allowed values and its meaning, as the markdown
    table of docs/scenarios.md (tests/test_hostile.py checks that it holds exactly this)."""
    rows = ["| key | default | allowed | meaning |", "|---|---|---|---|"]
    rows += [table_row(r) for r in settings_rows()]
    return "\n".join(rows) + "\n"
