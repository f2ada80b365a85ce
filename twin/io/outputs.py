"""Writing a run's outputs: strict JSON, the time series as CSV, atomic files.

Shared by ``twin run`` (twin/cli.py) and the studies (twin/study/), so a study's run
directory holds exactly what ``twin run`` writes.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import sys
import tempfile
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np


def json_ready(value: object) -> object:
    """NaN and infinities (a figure with no samples, e.g. no NMPC solve) as null: strict JSON."""
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, dict):
        return {k: json_ready(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [json_ready(v) for v in value]
    return value


def summary_text(summary: dict) -> str:
    """``summary.json`` as written: indented strict JSON with a final newline."""
    return json.dumps(json_ready(summary), indent=2, allow_nan=False) + "\n"


def timeseries_text(columns: Sequence[str], rows: np.ndarray) -> str:
    """``timeseries.csv`` as written: a header and one ``%.6g`` row per control cycle."""
    lines = [",".join(columns)] + [",".join(f"{v:.6g}" for v in row) for row in rows]
    return "\n".join(lines) + "\n"


def write_atomic(path: Path, data: str | bytes) -> None:
    """Write via a temporary file in the same directory and rename, so a crash or a kill never
    leaves a half-written file under ``path``'s name (the temporary name starts with a dot)."""
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.")
    try:
        with os.fdopen(fd, "wb") as f:
            f.write(data.encode("utf-8") if isinstance(data, str) else data)
        os.chmod(tmp, 0o644)  # mkstemp makes it private; outputs are for sharing
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise


def terminal_bar(total: float, unit: str, desc: str | None = None, initial: float = 0) -> Any:
    """tqdm's progress bar on stderr, sized to the terminal (80 x 24 where the terminal reports
    no size, e.g. a fresh pseudo-terminal: tqdm hides a bar outside a 0-line screen)."""
    from tqdm import tqdm

    size = shutil.get_terminal_size((80, 24))
    return tqdm(
        total=total,
        initial=initial,
        unit=unit,
        desc=desc,
        ncols=size.columns or 80,
        nrows=size.lines or 24,
        file=sys.stderr,
        leave=True,
    )


NAME_MAX = 255  # bytes in one file name (Linux, macOS)
PATH_MAX = 4095  # bytes in a whole path


def _say(path: Path | str) -> str:
    from twin.scenario import one_line

    return one_line(str(path))


def check_output_path(out: Path, names: Sequence[str], flag: str = "--out") -> None:
    """Refuse, before any work, an output directory a run could not write: an empty name, a
    file name over NAME_MAX bytes, a regular file (or a link to nowhere) as the directory or
    one of its parents, or something that is not a regular file where one of ``names`` would
    go. Writability is proved by :class:`OutputDir`, which creates its staging directory then.

    Raises:
        ScenarioError: one line naming the flag, the path and what is wrong.
    """
    from twin.scenario import ScenarioError

    text = str(out)
    if text == "" or text.strip() == "":
        raise ScenarioError(f"{flag} {text!r}: must name a directory (it is empty)")
    where = f"{flag} {_say(out)}"
    for part in out.parts:
        if len(os.fsencode(part)) > NAME_MAX:
            size = len(os.fsencode(part))
            raise ScenarioError(f"{where}: the name {_say(part[:40])}... is {size} bytes; at most {NAME_MAX}")
    if len(os.fsencode(os.path.abspath(out))) > PATH_MAX:
        raise ScenarioError(f"{where}: the path is longer than {PATH_MAX} bytes")
    p = out
    while True:
        if os.path.islink(p) and not os.path.exists(p):
            what = "is" if p == out else f"has {_say(p)}, which is"
            raise ScenarioError(f"{where}: {what} a link to nowhere (a dangling symlink)")
        if os.path.lexists(p):
            if not os.path.isdir(p):
                if p == out:
                    raise ScenarioError(f"{where}: exists and is not a directory")
                raise ScenarioError(f"{where}: its parent {_say(p)} is not a directory")
            break
        if p == p.parent:
            break
        p = p.parent
    if os.path.isdir(out):
        for name in names:
            q = out / name
            if os.path.lexists(q) and not os.path.isfile(q):
                kind = "a directory" if os.path.isdir(q) else "not a regular file"
                raise ScenarioError(f"{where}: {_say(q)} is {kind}; it is in the way of the run's {name}")


class OutputDir:
    """A run's output directory, staged: every output is written into a hidden temporary
    directory and moved into place by :meth:`commit`, so a rejected, failed or interrupted run
    leaves nothing (no half-written file, no temporary, no parent directory it created).

    A new directory appears whole (the staging directory, a sibling, is renamed to it); into
    an existing one each file is renamed in, replacing the earlier run's copy, and an earlier
    run's output this run does not write (one of ``names``) is removed, so the directory never
    mixes two runs.
    """

    def __init__(self, out: Path, names: Sequence[str], flag: str = "--out") -> None:
        """Check ``out`` (:func:`check_output_path`) and create the staging directory.

        Raises:
            ScenarioError: ``out`` cannot be written (one line); nothing is left behind.
        """
        from twin.scenario import ScenarioError

        check_output_path(out, names, flag)
        self.out, self.names = out, tuple(names)
        self._created: list[Path] = []
        self._into_existing = os.path.isdir(out)
        try:
            if self._into_existing:
                parent = out
            else:
                parent = out.parent
                missing = []
                while not os.path.lexists(parent):
                    missing.append(parent)
                    parent = parent.parent
                for d in reversed(missing):
                    d.mkdir()
                    self._created.append(d)
                parent = out.parent
            self.stage = Path(tempfile.mkdtemp(prefix=".twin-", dir=parent))
        except OSError as exc:
            self._remove_created()
            raise ScenarioError(f"{flag} {_say(out)}: cannot write there: {exc.strerror or exc}") from None

    def path(self, name: str) -> Path:
        """Where to write output ``name`` now (inside the staging directory)."""
        return self.stage / name

    def commit(self) -> None:
        """Move the outputs into ``out``."""
        if self._into_existing:
            written = {f.name for f in self.stage.iterdir()}
            for name in sorted(written):
                os.replace(self.stage / name, self.out / name)
            for name in set(self.names) - written:  # an earlier run's, e.g. recording.rrd after --no-record
                if os.path.isfile(self.out / name):
                    os.unlink(self.out / name)
            self.stage.rmdir()
        else:
            os.chmod(self.stage, 0o755)  # mkdtemp makes it private; outputs are for sharing
            os.rename(self.stage, self.out)
        self._created = []

    def discard(self) -> None:
        """Remove the staging directory and any parent this run created."""
        shutil.rmtree(self.stage, ignore_errors=True)
        self._remove_created()

    def _remove_created(self) -> None:
        for d in reversed(self._created):
            try:
                d.rmdir()
            except OSError:
                break  # something else wrote there meanwhile: keep it
        self._created = []


def read_timeseries(path: Path) -> dict[str, np.ndarray]:
    """A ``timeseries.csv`` as columns of floats by name (``nan`` and empty fields are NaN): the
    one reader of the time series, for ``twin plot`` and a study's report.

    Raises:
        ScenarioError: the file is unreadable, empty, header only, or a row or value is malformed.
    """
    from twin.scenario import ScenarioError

    try:
        with path.open(newline="", encoding="utf-8") as f:
            rows = list(csv.reader(f))
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{path}: cannot read: {exc}") from None
    rows = [row for row in rows if row]  # blank lines, e.g. a trailing one
    if not rows:
        raise ScenarioError(f"{path}: empty file (run `twin run` again)")
    header = [name.strip() for name in rows[0]]
    dup = sorted({name for name in header if header.count(name) > 1})
    if dup:
        raise ScenarioError(f"{path}: duplicate column {dup[0]!r}")
    if len(rows) < 2:
        raise ScenarioError(f"{path}: header only, no data rows")
    values = np.empty((len(rows) - 1, len(header)))
    for n, row in enumerate(rows[1:]):
        line = n + 2
        if len(row) != len(header):
            raise ScenarioError(f"{path} line {line}: {len(row)} fields, the header has {len(header)}")
        for j, field in enumerate(row):
            field = field.strip()
            try:
                values[n, j] = float(field) if field else math.nan
            except ValueError:
                raise ScenarioError(
                    f"{path} line {line}, column {header[j]!r}: not a number: {field!r}"
                ) from None
    return {name: values[:, j] for j, name in enumerate(header)}
