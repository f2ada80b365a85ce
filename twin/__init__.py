"""UBVMS digital twin: the MuJoCo world, its fluid forces, scenarios and the run program.

from twin import load_scenario, Twin
tw = Twin(load_scenario("scenarios/paper_curve_1obs.toml"))
tw.reset(seed=0)
tw.set_fin_frequencies(10.0, 10.0)
tw.advance(5.0)
tw.truth()          # [x, y, psi, u, v, r]
"""

import os

# Offscreen rendering (the overhead camera) through EGL: it works headless and on the CPU. Set
# before anything imports mujoco, which picks its GL backend at import; a user's setting wins.
os.environ.setdefault("MUJOCO_GL", "egl")

from typing import TYPE_CHECKING, Any

from twin.scenario import Scenario, ScenarioError, load_scenario

if TYPE_CHECKING:
    from twin.sim import Twin

__all__ = ["Scenario", "ScenarioError", "Twin", "load_scenario"]


def __getattr__(name: str) -> Any:
    # Twin (and so mujoco) is imported on first use: MuJoCo refuses a bad MUJOCO_GL at import
    # time, and the `twin` command reports that as one line instead of a traceback.
    if name == "Twin":
        from twin.sim import Twin

        return Twin
    raise AttributeError(f"module 'twin' has no attribute {name!r}")
