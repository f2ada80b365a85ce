"""Obstacle motion (docs/method.md §5, §12.11-§12.12), activation, and contacts counted from MuJoCo."""

from __future__ import annotations

import math

import numpy as np
import pytest

from twin import Twin
from twin.physics.obstacles import MovingObstacle
from twin.scenario import ObstacleConfig, scenario_from_dict


def test_velocity_statistics_match_the_configuration() -> None:
    v0, sigma, interval = (-0.15, 0.05), 0.02, 1.0
    cfg = ObstacleConfig(
        velocity_mps=v0, noise_std_mps=sigma, noise_interval_s=interval, activation_distance_m=math.inf
    )
    ob = MovingObstacle(cfg, np.random.default_rng(3))
    dt, n_intervals = 0.1, 2000
    positions = []
    for k in range(round(n_intervals * interval / dt) + 1):
        positions.append(ob.update(k * dt, 100.0, 100.0))
    p = np.array(positions)
    # Velocity per interval from the positions alone: (p(t_k+1) - p(t_k)) / interval.
    per = round(interval / dt)
    v = (p[per::per] - p[:-per:per]) / interval
    assert len(v) == n_intervals
    se = sigma / math.sqrt(n_intervals)
    np.testing.assert_allclose(v.mean(axis=0), v0, atol=4 * se)
    np.testing.assert_allclose(v.std(axis=0), sigma, rtol=0.08)
    # Constant within an interval: the positions inside one are collinear in time.
    seg = p[: per + 1]
    steps = np.diff(seg, axis=0)
    np.testing.assert_allclose(steps, np.broadcast_to(steps[0], steps.shape), atol=1e-12)
    # Independent between intervals, and between axes.
    assert abs(np.corrcoef(v[:-1, 0], v[1:, 0])[0, 1]) < 0.1
    assert abs(np.corrcoef(v[:, 0], v[:, 1])[0, 1]) < 0.1


def _approach(activation: float) -> dict:
    return {
        "scenario": {"name": "approach"},
        "disturbance": {"enabled": False},
        "obstacles": [
            {
                "position_m": [5.0, 1.5],
                "velocity_mps": [0.0, -0.1],
                "noise_std_mps": 0.0,
                "activation_distance_m": activation,
            }
        ],
    }


def test_obstacle_waits_until_the_vehicle_comes_within_activation_distance() -> None:
    tw = Twin(scenario_from_dict(_approach(2.5)))
    tw.set_body_force(15.0, 0.0)
    ob = tw.obstacles[0]
    first_close = None
    while tw.time < 20.0 and first_close is None:
        assert not ob.active and ob.position == (5.0, 1.5)
        tw.step()
        x, y = tw.truth()[:2]
        if math.hypot(5.0 - x, 1.5 - y) <= 2.5:
            first_close = tw.time
    assert ob.active and first_close is not None
    assert ob.activated_at == pytest.approx(first_close, abs=1e-9)
    t_act = ob.activated_at
    tw.advance(3.0)
    # It moves at the configured velocity from then on, and MuJoCo's body moves with it.
    assert ob.position[1] == pytest.approx(1.5 - 0.1 * (tw.time - t_act), abs=2e-4)
    body = tw.world.obstacle_body_ids[0]
    tw.step()
    np.testing.assert_allclose(tw.data.xpos[body][:2], ob.position, atol=1e-3)


def test_infinite_activation_distance_moves_from_the_start() -> None:
    tw = Twin(scenario_from_dict(_approach(math.inf)))
    assert tw.obstacles[0].active
    tw.advance(2.0)
    assert tw.obstacle_states()[0, 1] == pytest.approx(1.5 - 0.2, abs=1e-9)


def test_contacts_with_obstacles_and_walls_are_counted_once_per_episode() -> None:
    raw = {
        "scenario": {"name": "crash"},
        "disturbance": {"enabled": False},
        "pool": {"size_m": [8.0, 4.0], "center_m": [2.0, 0.0]},
        "obstacles": [{"position_m": [2.5, 0.0], "noise_std_mps": 0.0, "activation_distance_m": math.inf}],
    }
    tw = Twin(scenario_from_dict(raw))
    tw.set_body_force(20.0, 0.0)
    tw.advance(6.0)  # drives into the obstacle, is pushed aside or stopped
    assert tw.contact_counts["obstacles"] == 1
    assert tw.contacts_per_obstacle == [1]
    # Straight into the east wall at x = 6 from the side of the obstacle.
    tw.reset()
    tw.data.qpos[tw.model.joint("ubvms/y").qposadr[0]] = 1.2
    tw.set_body_force(20.0, 0.0)
    tw.advance(40.0)
    assert tw.contact_counts == {"obstacles": 0, "walls": 1}
    x = tw.truth()[0]
    assert x < 6.0 - 0.475 + 0.02  # the wall stops the hull (half length 0.475 m)


def test_no_contacts_in_open_water() -> None:
    tw = Twin(scenario_from_dict({"scenario": {"name": "open"}}))
    tw.set_fin_frequencies(15.0, 14.0)
    tw.advance(20.0)
    assert tw.contact_counts == {"obstacles": 0, "walls": 0}
