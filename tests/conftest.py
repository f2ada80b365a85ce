"""Shared test set-up. Real MuJoCo everywhere; offscreen rendering through EGL on the CPU."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

ROOT = Path(__file__).resolve().parent.parent
SCENARIOS = sorted((ROOT / "scenarios").glob("*.toml"))


@pytest.fixture
def root() -> Path:
    return ROOT


def run_twin(*args: str, timeout: float = 300) -> subprocess.CompletedProcess:
    """The ``twin`` command as a user runs it: a subprocess in the project root."""
    return subprocess.run(
        [sys.executable, "-m", "twin.cli", *args], capture_output=True, text=True, cwd=ROOT, timeout=timeout
    )
