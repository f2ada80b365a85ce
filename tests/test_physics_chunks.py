"""Physics in chunks: with the native plugins (``physics.fluid = "plugin"``, the default) the loop
advances MuJoCo to the next event in one ``mj_step(nstep=n)`` call, and the run is the Python
reference's (``physics.fluid = "python"``: twin/physics/fluid.py's force and
twin/physics/obstacles.py's motion written after every single step), to 1e-9 m with the same
(Euler) integrator."""

from __future__ import annotations

import math

import numpy as np
import pytest
from conftest import ROOT

from twin.physics.sim import Twin
from twin.run.loop import ClosedLoop
from twin.scenario import Scenario, load_scenario

pytestmark = pytest.mark.slow  # full closed loops (docs/testing.md)

# A hard case for the fluid force and the obstacles: moving water (steady and oscillating
# current), the paper's disturbance with its random part, an initial velocity, and obstacles that
# wait for the vehicle and then move with velocity noise redrawn every 0.5 s.
HARD = {
    "vehicle.initial_state": "[0.5, 0.2, 0.3, 0.2, 0.05, 0.1]",
    "current.velocity_mps": "[0.02, -0.01]",
    "current.amplitude_mps": "[0.01, 0.015]",
    "current.period_s": "7.0",
    "disturbance.random_std": "[0.3, 0.2, 0.05]",
}


def scenario(name: str, fluid: str, **overrides: str) -> Scenario:
    return load_scenario(ROOT / "scenarios" / f"{name}.toml", {"physics.fluid": f'"{fluid}"', **overrides})


def trajectory(tw: Twin, chunks: list[int]) -> np.ndarray:
    """State, obstacle states and contact counts after each chunk of physics steps."""
    out = []
    for k, n in enumerate(chunks):
        if k % 20 == 0:  # change the inputs now and then, as the control loop does
            tw.set_fin_frequencies(10.0 + 3.0 * math.sin(k), 8.0 - 2.0 * math.cos(k))
            tw.set_body_force(0.5 * math.sin(0.3 * k), 0.1 * math.cos(0.2 * k))
        tw.advance_steps(n)
        counts = tw.contact_counts
        out.append(
            np.r_[tw.time, tw.truth(), tw.obstacle_states().ravel(), counts["obstacles"], counts["walls"]]
        )
    return np.array(out)


def test_twin_in_chunks_follows_the_python_reference_step_for_step() -> None:
    rng = np.random.default_rng(5)
    chunks = [int(n) for n in rng.integers(1, 60, size=400)]  # ~12000 steps, 24 s
    ref = trajectory(Twin(scenario("paper_curve_3obs", "python", **HARD), seed=11), chunks)
    tw = Twin(scenario("paper_curve_3obs", "plugin", **HARD), seed=11)
    got = trajectory(tw, chunks)
    assert tw.native and tw.world.fluid_instance is not None
    assert any(ob.active for ob in tw.obstacles)  # the vehicle woke at least one obstacle up
    np.testing.assert_allclose(got, ref, rtol=0.0, atol=1e-9)


def test_obstacle_noise_draws_and_activation_match_the_reference() -> None:
    """MovingObstacle draws its velocity noise lazily; the plugin gets the same draws up front."""
    a = Twin(scenario("paper_curve_2obs", "python", **{"obstacles.0.activation_distance_m": "inf"}), seed=4)
    b = Twin(scenario("paper_curve_2obs", "plugin", **{"obstacles.0.activation_distance_m": "inf"}), seed=4)
    for _ in range(30):
        a.advance(1.0)
        b.advance(1.0)
        np.testing.assert_allclose(b.obstacle_states(), a.obstacle_states(), rtol=0.0, atol=1e-12)
    assert [ob.activated_at for ob in b.obstacles] == [ob.activated_at for ob in a.obstacles]


def test_a_new_seed_rebuilds_the_plugins_draws() -> None:
    sc = scenario("paper_curve_1obs", "plugin", **HARD)
    tw = Twin(sc, seed=1)
    tw.reset(seed=2)
    ref = Twin(scenario("paper_curve_1obs", "python", **HARD), seed=2)
    for t in (tw, ref):
        t.set_fin_frequencies(12.0, 9.0)
        t.advance(5.0)
    np.testing.assert_allclose(tw.truth(), ref.truth(), rtol=0.0, atol=1e-9)


@pytest.mark.parametrize(
    ("name", "sensors"),
    [
        ("paper_curve_2obs", {"sensors.camera.mode": '"ideal"', "sensors.sonar.mode": '"ideal"'}),
        ("paper_curve_3obs", {"sensors.camera.mode": '"ideal"'}),  # the scanning sonar's pings
    ],
)
def test_closed_loop_in_chunks_is_the_reference_run(name: str, sensors: dict[str, str]) -> None:
    over = {"scenario.duration_s": "25", **sensors}
    ref = ClosedLoop(scenario(name, "python", **over), seed=3).run()
    got = ClosedLoop(scenario(name, "plugin", **over), seed=3).run()
    cols = [i for i, c in enumerate(ref.columns) if c != "nmpc_ms"]  # wall-clock solve times
    assert got.rows.shape == ref.rows.shape
    np.testing.assert_allclose(got.rows[:, cols], ref.rows[:, cols], rtol=0.0, atol=1e-9)
    for key in ("success", "collisions", "contacts", "clearance_m", "travelled_m", "sim_s", "sensors"):
        assert got.summary[key] == ref.summary[key], key
