"""A physics divergence ends a run cleanly, and MuJoCo never prints or writes MUJOCO_LOG.TXT.

The divergent plant is a plausible-looking one: sway inertia m22 = 200 kg against surge
m11 = 57.5 kg. The twin applies the anisotropic added mass (m22 - m11) explicitly, from the
previous step's acceleration, against the MuJoCo inertia min(m11, m22); with m22 > 2 m11 that
feedback gains more than 1 per step and blows up within a fraction of a second at any time step.
"""

from __future__ import annotations

import dataclasses
import importlib
import json
import math
import pickle
from pathlib import Path

import mujoco
import pytest
from conftest import ROOT

import twin.physics.sim
from twin.io.outputs import summary_text
from twin.physics.sim import DIVERGED_SPEED_MPS, PhysicsDiverged, Twin
from twin.run.loop import ClosedLoop, RunResult
from twin.scenario import Scenario, load_scenario

DURATION_S = 3.0


def pool_line(**overrides: str) -> Scenario:
    return load_scenario(
        ROOT / "scenarios" / "pool_line.toml",
        {"scenario.duration_s": str(DURATION_S), "sensors.camera.mode": '"ideal"', **overrides},
    )


def divergent() -> Scenario:
    """Built in code: the loader refuses m22 > 1.9 m11 for this very reason, so the divergence
    handling is the backstop for a plant given through the Python API."""
    sc = pool_line()
    return dataclasses.replace(sc, vehicle=dataclasses.replace(sc.vehicle, m22=200.0))


def check_diverged_summary(res: RunResult) -> None:
    s = res.summary
    assert s["status"] == "diverged"
    assert 0.0 < s["diverged_at_s"] < DURATION_S
    assert isinstance(s["divergence"], str) and s["divergence"] and "\n" not in s["divergence"]
    assert not s["success"] and not s["reached_goal"]
    assert s["sim_s"] == s["diverged_at_s"]  # not MuJoCo's reset time
    # The rows collected up to the divergence are kept.
    t = res.rows[:, res.columns.index("t")]
    assert len(t) >= 1 and t[-1] <= s["diverged_at_s"]
    assert json.loads(summary_text(s))["status"] == "diverged"


def test_a_divergent_run_ends_with_status_diverged() -> None:
    check_diverged_summary(ClosedLoop(divergent()).run())


def test_mujoco_prints_and_writes_nothing(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch, capfd: pytest.CaptureFixture[str]
) -> None:
    """In a fresh working directory: a divergent closed loop, then a force MuJoCo itself finds
    huge (its own warning, and its reset of the data); nothing on stdout, no MUJOCO_LOG.TXT."""
    # dm_control's import installs its own warning handler; twin.env puts the twin's back.
    importlib.import_module("twin.env")

    assert mujoco.get_mju_user_warning() is twin.physics.sim._keep_warning  # installed at import
    monkeypatch.chdir(tmp_path)
    check_diverged_summary(ClosedLoop(divergent()).run())
    tw = Twin(pool_line())
    tw.advance(0.1)
    tw.set_body_force(1e15, 0.0)
    with pytest.raises(PhysicsDiverged) as info:
        tw.step()
    assert info.value.reason.startswith("MuJoCo: Nan, Inf or huge value in QACC at DOF")
    assert info.value.time_s == pytest.approx(0.1) and tw.time < 0.1  # before MuJoCo's reset
    assert "unstable" in twin.physics.sim.mujoco_messages()[-1]
    out, _ = capfd.readouterr()
    assert "unstable" not in out and "WARNING" not in out
    assert list(tmp_path.iterdir()) == []


def test_a_normal_run_completes() -> None:
    s = ClosedLoop(pool_line(**{"scenario.duration_s": "1"})).run().summary
    assert (s["status"], s["diverged_at_s"], s["divergence"]) == ("completed", None, None)
    assert s["sim_s"] == pytest.approx(1.0)


def test_advance_raises_physics_diverged() -> None:
    tw = Twin(divergent())
    tw.set_fin_frequencies(5.0, -3.0)
    with pytest.raises(PhysicsDiverged) as info:
        tw.advance(DURATION_S)
    exc = info.value
    assert 0.0 < exc.time_s < DURATION_S
    assert "velocity left the bounds" in exc.reason and f"{DIVERGED_SPEED_MPS:g} m/s" in exc.reason
    assert str(exc).startswith("the physics diverged at t = ")
    back = pickle.loads(pickle.dumps(exc))  # crosses a study worker's process boundary
    assert (back.time_s, back.reason) == (exc.time_s, exc.reason)
    assert math.isfinite(exc.time_s)
