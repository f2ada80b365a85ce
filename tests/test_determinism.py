"""One seed, one run: the same seed gives an identical trajectory (dm_control's suite check)."""

from __future__ import annotations

import numpy as np
from conftest import ROOT

from twin import Twin, load_scenario

NOISY = {
    # Every noisy component on: random disturbance, obstacle velocity noise from t = 0.
    "disturbance.random_std": "[0.5, 0.5, 0.2]",
    "obstacles.0.activation_distance_m": "inf",
    "obstacles.1.activation_distance_m": "inf",
    "obstacles.0.noise_std_mps": "0.05",
}


def trajectory(tw: Twin, seed: int) -> np.ndarray:
    tw.reset(seed=seed)
    rows = []
    for k in range(40):
        tw.set_fin_frequencies(12.0 + 4.0 * np.sin(0.3 * k), 12.0 - 4.0 * np.cos(0.2 * k))
        tw.advance(0.25)
        rows.append(np.concatenate([tw.truth(), tw.obstacle_states().ravel()]))
    return np.array(rows)


def test_same_seed_same_trajectory_different_seed_different() -> None:
    sc = load_scenario(ROOT / "scenarios" / "paper_curve_2obs.toml", NOISY)
    tw = Twin(sc)
    a = trajectory(tw, 5)
    b = trajectory(tw, 5)  # the same twin, reset
    c = trajectory(Twin(sc), 5)  # a fresh twin
    assert np.array_equal(a, b) and np.array_equal(a, c)
    d = trajectory(tw, 6)
    assert not np.allclose(a[:, :2], d[:, :2], atol=1e-3)  # the vehicle feels the disturbance
    assert not np.allclose(a[:, 6:], d[:, 6:], atol=1e-3)  # the obstacles' noise differs


def test_components_draw_from_independent_streams() -> None:
    """Switching the random disturbance on must not change how the obstacles move."""
    base = load_scenario(
        ROOT / "scenarios" / "paper_curve_2obs.toml", {**NOISY, "disturbance.random_std": "[0, 0, 0]"}
    )
    noisy = load_scenario(ROOT / "scenarios" / "paper_curve_2obs.toml", NOISY)
    ta, tb = Twin(base), Twin(noisy)
    ta.reset(seed=1)
    tb.reset(seed=1)
    ta.advance(5.0)
    tb.advance(5.0)
    assert np.array_equal(ta.obstacle_states(), tb.obstacle_states())
    assert not np.array_equal(ta.truth(), tb.truth())
