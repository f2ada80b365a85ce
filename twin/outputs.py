"""Writing a run's outputs: strict JSON, the time series as CSV, atomic files.

Shared by ``twin run`` (twin/cli.py) and the studies (twin/study.py), so a study's run
directory holds exactly what ``twin run`` writes.
"""

from __future__ import annotations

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
