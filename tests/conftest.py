"""Shared test set-up. Real MuJoCo everywhere; offscreen rendering through EGL on the CPU."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))

# The faults study's run (scenarios/studies/faults.toml): paper_curve_2obs with the ideal camera
# on the rendered camera's clock (10 frames/s, 50 ms) and the generated SQP; Ts 0.2 s.
FAULT_SCENARIO = ROOT / "scenarios" / "paper_curve_2obs.toml"
FAULT_SENSORS = {
    "controller.solver": '"sqp_codegen"',
    "sensors.camera.mode": '"ideal"',
    "sensors.camera.rate_hz": 10.0,
    "sensors.camera.latency_s": 0.05,
}
FAULT_TS = 0.2  # its control period (s)
# summary.json's figures of this machine (wall clock): everything else repeats with the seed.
WALL_KEYS = {"wall_s", "realtime_factor", "timing", "nmpc_ms", "nmpc_overruns"}


def without_wall(summary: dict) -> dict:
    """A summary without its machine figures (WALL_KEYS): what a repeated run must equal."""
    return {k: v for k, v in summary.items() if k not in WALL_KEYS}


def assert_same_run(a: Any, b: Any) -> None:
    """Two runs (twin.run.loop.RunResult) equal to the bit: every summary field and time-series
    value but the machine's timings (WALL_KEYS, the measured solve time)."""
    assert without_wall(a.summary) == without_wall(b.summary)
    skip = a.columns.index("nmpc_ms")
    keep_cols = [i for i in range(len(a.columns)) if i != skip]
    np.testing.assert_array_equal(a.rows[:, keep_cols], b.rows[:, keep_cols])


@pytest.fixture
def root() -> Path:
    return ROOT


def run_twin(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """The ``twin`` command as a user runs it: a subprocess in the project root."""
    return subprocess.run(
        [sys.executable, "-m", "twin.cli", *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout
    )
