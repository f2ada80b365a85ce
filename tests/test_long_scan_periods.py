"""Issue 16: the paper's method and the robust one at a long scan period (5 s), on a test seed.

The claim (README "Long scan periods"): at a 5 s scan the paper's r_th = r_th + 10 delta grows to
tens of metres when a track starts, the logistic collision cost goes flat and the vehicle runs into
an obstacle it no longer sees; the robust method (scenarios/*_robust.toml) keeps r_th within a few
metres and passes both obstacles with no contact. Real MuJoCo, the scanning sonar, real solves.
"""

from __future__ import annotations

import numpy as np
from conftest import ROOT

from twin.loop import ClosedLoop
from twin.scenario import load_scenario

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
