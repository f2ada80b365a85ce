"""The typed TOML engine: frozen dataclasses whose fields carry their documentation and allowed
values, built from TOML tables with one-line errors.

A field is declared with :func:`setting` (its default, its doc and its range or choices);
:func:`build` makes a dataclass from a TOML table, checking every key, type and range; a bad one
is a :class:`ScenarioError` whose one line names the file, the key (with the element, e.g.
``pool.size_m[1]``), the value and what is allowed. Scenario files (twin.scenario.schema) and
study files (twin.study.spec) are both declared this way. No MuJoCo here.
"""

from __future__ import annotations

import dataclasses
import difflib
import math
import os
import re
import stat
import tomllib
import types
import typing
from dataclasses import field
from pathlib import Path
from typing import Any


class ScenarioError(ValueError):
    """A scenario file or override is invalid. The message is one line."""


Bound = float | tuple[float, ...] | None
REQUIRED: Any = object()  # setting()'s default for a key that has none: the file must give it
# Names that become file or entity paths (runs/<scenario name>, obstacles/<name>, a study, a case): letters,
# digits, '.', '_' and '-', starting with a letter or digit, so none can climb out of runs/ or
# hide as a dot file.
SAFE_NAME = r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}"


def setting(
    default: Any,
    doc: str,
    *,
    ge: Bound = None,
    gt: Bound = None,
    le: Bound = None,
    choices: tuple[str, ...] | None = None,
    min_len: int | None = None,
    max_len: int | None = None,
    pattern: str | None = None,
    allow_inf: bool = False,
) -> Any:
    """A dataclass field with its documentation and allowed range.

    ``ge``, ``gt`` and ``le`` bound every number of the value; a tuple gives one bound per
    element of a fixed-length array. ``max_len`` bounds an array's entries or a string's
    characters; ``pattern`` is a regular expression a string must match in full.
    """
    meta = {
        "doc": doc,
        "ge": ge,
        "gt": gt,
        "le": le,
        "choices": choices,
        "min_len": min_len,
        "max_len": max_len,
        "pattern": pattern,
        "allow_inf": allow_inf,
    }
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for defaults")
    if default is REQUIRED:
        return field(metadata=meta)
    return field(default=default, metadata=meta)


_CONTROL = {c: f"\\x{c:02x}" for c in (*range(0x20), 0x7F)} | {
    0x09: "\\t",
    0x0A: "\\n",
    0x0D: "\\r",
    0x85: "\\x85",
    0x2028: "\\u2028",
    0x2029: "\\u2029",
}
MAX_SHOWN = 200  # characters of a value echoed in a message


def one_line(text: str) -> str:
    """``text`` with every control character (and Unicode line separator) escaped, so that a
    message always prints as one line whatever a user put in a key, a value or a path."""
    return text.translate(_CONTROL)


def shown(value: Any) -> str:
    """A value as a message echoes it: strings quoted, control characters escaped, at most
    MAX_SHOWN characters."""
    text = repr(value) if isinstance(value, str) else str(value)
    if len(text) > MAX_SHOWN:
        text = text[: MAX_SHOWN - 3] + "..."
    return one_line(text)


def fail(src: str, key: str, value: Any, allowed: str) -> ScenarioError:
    """The one-line error of a bad value: ``<file>: <key> = <value>: <what is allowed>``."""
    return ScenarioError(one_line(f"{src}: {key} = {shown(value)}: {allowed}"))


def unknown(
    src: str, key: str, value: Any, allowed: list[str], what: str = "key", part: int = -1
) -> ScenarioError:
    """The error of a key (or section, ``what``) that does not exist: ``part`` is the index of the
    unknown part of the dotted ``key``; the nearest allowed name is offered in its place."""
    parts = key.split(".")
    near = difflib.get_close_matches(parts[part], allowed, n=1, cutoff=0.6)
    hint = ""
    if near:
        parts[part] = near[0]
        hint = f" (did you mean {'.'.join(parts)}?)"
    return fail(src, key, value, f"unknown {what}{hint}; allowed: " + ", ".join(allowed))


def _coerce(value: Any, tp: Any, src: str, key: str) -> Any:
    """Convert a TOML value to the annotated type, or raise ScenarioError."""
    origin = typing.get_origin(tp)
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        # An array takes the union's array type (``int | tuple[int, ...]``: a count or a list).
        arrays = [a for a in args if typing.get_origin(a) is tuple]
        if arrays and isinstance(value, (list, tuple)):
            return _coerce(value, arrays[0], src, key)
        return _coerce(value, next((a for a in args if a not in arrays), args[0]), src, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise fail(src, key, value, "must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise fail(src, key, value, "must be an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise fail(src, key, value, "must be a number")
        try:
            out = float(value)
        except OverflowError:
            raise fail(src, key, value, "must be a number within float range") from None
        if math.isnan(out):
            raise fail(src, key, value, "must be a number, not nan")
        return out
    if tp is str:
        if not isinstance(value, str):
            raise fail(src, key, value, "must be a string")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise fail(src, key, value, f"must be an array ({_describe(tp)})")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], src, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise fail(src, key, value, f"must be an array of {len(args)} ({_describe(tp)})")
        return tuple(
            _coerce(v, a, src, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if dataclasses.is_dataclass(tp):
        return build(tp, value, src, key)
    raise TypeError(f"unsupported field type {tp!r}")  # a programming error, not user input


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"[{_describe(args[0])}, ...]"
        return "[" + ", ".join(_describe(a) for a in args) + "]"
    if dataclasses.is_dataclass(tp):
        return "table"
    return getattr(tp, "__name__", str(tp))


def _scalars(value: Any) -> list[float]:
    """Every number inside a (nested) tuple, for range checks."""
    if isinstance(value, tuple):
        return [x for v in value for x in _scalars(v)]
    return [value] if isinstance(value, (int, float)) and not isinstance(value, bool) else []


def _bound(bound: Any, i: int) -> float | None:
    """The bound of element i: one bound for all, or one per element."""
    return bound[i] if isinstance(bound, tuple) else bound


def _check_range(value: Any, meta: dict, src: str, key: str) -> None:
    if value is None:
        return
    if meta["choices"] is not None and value not in meta["choices"]:
        raise fail(src, key, value, "must be one of " + ", ".join(repr(c) for c in meta["choices"]))
    if meta["min_len"] is not None and len(value) < meta["min_len"]:
        raise fail(src, key, _show(value), f"needs at least {meta['min_len']} entries")
    if meta["max_len"] is not None and len(value) > meta["max_len"]:
        what = "characters" if isinstance(value, str) else "entries"
        raise fail(src, key, _show(value), f"has {len(value)} {what}; at most {meta['max_len']}")
    if meta["pattern"] is not None and not re.fullmatch(meta["pattern"], value):
        raise fail(
            src,
            key,
            value,
            "must be 1-64 of A-Z a-z 0-9 . _ - starting with a letter or digit (it becomes a path)",
        )
    flat = isinstance(value, tuple) and not any(isinstance(v, tuple) for v in value)
    for i, x in enumerate(_scalars(value)):
        j = i if flat else 0  # per-element bounds apply to flat fixed-length arrays
        name = f"{key}[{i}]" if flat else key
        if isinstance(x, float) and math.isinf(x):  # (an int of any size is finite)
            if x > 0 and meta["allow_inf"]:
                continue
            raise fail(src, key, _show(value), "must be finite")
        gt, ge, le = (_bound(meta[b], j) for b in ("gt", "ge", "le"))
        if gt is not None and not x > gt:
            raise fail(src, name, x, f"must be > {_num(gt)}{_range_hint(meta, j)}")
        if ge is not None and not x >= ge:
            raise fail(src, name, x, f"must be >= {_num(ge)}{_range_hint(meta, j)}")
        if le is not None and not x <= le:
            raise fail(src, name, x, f"must be <= {_num(le)}{_range_hint(meta, j)}")


def _num(bound: float) -> str:
    return str(bound) if isinstance(bound, int) else f"{bound:g}"


def _range_hint(meta: dict, i: int = 0) -> str:
    text = range_text(meta, i)
    return f" (allowed: {text})" if text else ""


def range_text(meta: dict, i: int = 0) -> str:
    """The allowed interval of a field (element i of a per-element bound), e.g. ``(0, 3600]``;
    empty for a field without numeric bounds."""
    gt, ge, le = (_bound(meta.get(b), i) for b in ("gt", "ge", "le"))
    if gt is None and ge is None and le is None:
        return ""
    lo = f"({_num(gt)}" if gt is not None else (f"[{_num(ge)}" if ge is not None else "(-inf")
    hi = f"{_num(le)}]" if le is not None else "inf)"
    if meta.get("allow_inf"):
        hi = hi + " or inf"
    return f"{lo}, {hi}"


def _show(value: Any) -> Any:
    return [_show(v) for v in value] if isinstance(value, tuple) else value


def build(cls: type, table: Any, src: str, prefix: str) -> Any:
    """Build a config dataclass from a TOML table, checking keys, types and ranges."""
    if not isinstance(table, dict):
        raise fail(src, prefix, table, "must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in table:
        if k not in fields:
            raise unknown(src, f"{prefix}.{k}" if prefix else k, table[k], list(fields))
    kwargs = {}
    for name, f in fields.items():
        if name not in table:
            if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING:
                raise fail(
                    src, f"{prefix}.{name}" if prefix else name, None, f"is required: {f.metadata['doc']}"
                )
            continue
        key = f"{prefix}.{name}" if prefix else name
        value = _coerce(table[name], hints[name], src, key)
        if f.metadata:  # nested tables carry no range
            _check_range(value, f.metadata, src, key)
        kwargs[name] = value
    return cls(**kwargs)


def parse_value(value: Any) -> Any:
    if not isinstance(value, str):
        return value
    try:
        return toml_loads(f"v = {value}", "")["v"]
    except ScenarioError:
        return value


MAX_FILE_BYTES = 1 << 20  # scenario and study files: 1 MiB, far above any real one


def read_input_file(path: str | Path, what: str = "scenario") -> str:
    """The text of a scenario or study file: a regular file of at most MAX_FILE_BYTES, UTF-8
    with or without a byte-order mark. Checked before reading, so ``/dev/zero``, a FIFO or a
    directory is refused at once.

    Raises:
        ScenarioError: one line naming the file and what is wrong.
    """
    src = one_line(str(path))
    if str(path) == "":
        raise ScenarioError(f"'': no {what} file named (an empty path)")
    try:
        st = os.stat(path)
    except FileNotFoundError:
        if os.path.islink(path):
            raise ScenarioError(f"{src}: is a link to nowhere (a dangling symlink)") from None
        raise ScenarioError(f"{src}: no such {what} file") from None
    except OSError as exc:
        raise ScenarioError(f"{src}: cannot read: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ScenarioError(f"{src}: is a directory, not a {what} file")
    if not stat.S_ISREG(st.st_mode):
        raise ScenarioError(f"{src}: is not a regular file (a device, FIFO or socket); give a {what} file")
    if st.st_size > MAX_FILE_BYTES:
        raise ScenarioError(
            f"{src}: is {st.st_size} bytes; a {what} file may have at most {MAX_FILE_BYTES} bytes"
        )
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(f"{src}: cannot read: {exc.strerror or exc}") from None
    if len(data) > MAX_FILE_BYTES:  # grew since the stat
        raise ScenarioError(f"{src}: a {what} file may have at most {MAX_FILE_BYTES} bytes")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{src}: is not UTF-8 text (byte {exc.start}: {data[exc.start]:#04x})") from None


def toml_loads(text: str, src: str) -> dict:
    """Parse TOML text (a leading byte-order mark is dropped).

    Raises:
        ScenarioError: not valid TOML, or nested too deeply for the parser, in one line.
    """
    try:
        return tomllib.loads(text.removeprefix("\ufeff"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(one_line(f"{src}: not valid TOML: {exc}")) from None
    except RecursionError:  # tomllib recurses per level of nested arrays or tables
        raise ScenarioError(f"{src}: not valid TOML here: arrays or tables nested too deeply") from None
