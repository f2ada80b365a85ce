"""The robust method (docs/method.md §13): the paper's method and the robust one at a long
scan period (5 s), on a test seed.

The claim (docs/results.md "Long scan periods: the robust method"): at a 5 s scan the paper's
r_th = r_th + 10 delta grows to tens of metres when a track starts, the logistic collision cost
goes flat and the vehicle runs into an obstacle it no longer sees; the robust method
(scenarios/*_robust.toml) keeps r_th within a few metres and passes both obstacles with no
contact. Real MuJoCo, the scanning sonar, real solves.
"""

from __future__ import annotations

import numpy as np
import pytest
from conftest import ROOT

from twin.run.loop import ClosedLoop
from twin.scenario import load_scenario

pytestmark = pytest.mark.slow  # full closed loops (docs/testing.md)

LONG_SCAN = {
    "sensors.camera.mode": '"ideal"',
    "sensors.sonar.scan_period_s": "5.0",
    "controller.solver": '"sqp_codegen"',  # IPOPT's optimum, faster (tests/test_nmpc_solvers.py)
}
SEED = 2  # a test seed: the robust method was tuned on 3100-3102


def _run(name: str) -> tuple[dict, dict, float]:
    loop = ClosedLoop(load_scenario(ROOT / "scenarios" / f"{name}.toml", LONG_SCAN), seed=SEED)
    res = loop.run()
    r_th = res.rows[:, [i for i, c in enumerate(res.columns) if c.endswith("_r_th")]]
    return res.summary, dict(loop.tw.contact_counts), float(np.nanmax(r_th))


def test_at_a_5_s_scan_the_paper_method_hits_an_obstacle_and_the_robust_one_does_not() -> None:
    paper, paper_contacts, paper_r_th = _run("paper_curve_2obs")
    robust, robust_contacts, robust_r_th = _run("paper_curve_2obs_robust")
    assert not paper["success"] and paper["clearance_m"] < 0.0 and paper_contacts["obstacles"] >= 1
    assert paper_r_th > 20.0  # the variance rule: 1 + 10 (R + 0.04 t^2) over a scan or two
    assert robust["success"] and robust["reached_goal"] and robust["clearance_m"] > 0.2
    assert robust_contacts == {"obstacles": 0, "walls": 0}
    assert robust_r_th < 4.0  # 1 + 2 sigma
    assert robust["sensors"]["sonar"]["scan_period_s"] == paper["sensors"]["sonar"]["scan_period_s"]


def test_the_wall_and_reach_keys_reach_the_autopilot_and_default_to_the_paper() -> None:
    """controller.q_wall / wall_distance_m / wall_k go to the NMPC with the pool's inner faces,
    r_th_reach_speed_mps, kf_start_velocity_std and kf_start_gap_noise to the tracks; unset,
    the NMPC knows no walls, r_th has no reachability growth and the two-scan start holds the
    acceleration over the gap (the paper scenarios')."""
    from twin import autopilot_config

    paper = autopilot_config(load_scenario(ROOT / "scenarios" / "paper_curve_3obs.toml"))
    assert paper.nmpc.q_wall == 0.0 and paper.tracking.reach_speed_mps == 0.0
    assert paper.tracking.init_velocity_std == 0.2 and paper.tracking.start_gap_period_s is None
    sc = load_scenario(
        ROOT / "scenarios" / "paper_curve_3obs_robust.toml",
        {
            "controller.q_wall": "300.0",
            "controller.wall_distance_m": "0.9",
            "controller.r_th_reach_speed_mps": "0.2",
        },
    )
    cfg = autopilot_config(sc)
    # [pool] size 14 x 13 m centred on (3.5, 5.1)
    assert cfg.nmpc.walls == (-3.5, 10.5, -1.4000000000000004, 11.6)
    assert (cfg.nmpc.q_wall, cfg.nmpc.wall_distance_m, cfg.nmpc.wall_k) == (300.0, 0.9, 20.0)
    assert cfg.tracking.reach_speed_mps == 0.2 and cfg.tracking.init_velocity_std == 0.1
    assert cfg.tracking.start_gap_period_s == cfg.nmpc.ts_s == 0.2  # kf_start_gap_noise = "filter"
