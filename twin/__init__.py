"""UBVMS digital twin: the MuJoCo world, its fluid forces, scenarios and the run program.

    from twin import ClosedLoop, Twin, autopilot_config, load_scenario

    sc = load_scenario("scenarios/paper_curve_1obs.toml")   # no MuJoCo yet
    cfg = autopilot_config(sc)                               # the vehicle's settings, no MuJoCo
    tw = Twin(sc)                                            # the world (MuJoCo)
    tw.set_fin_frequencies(10.0, 10.0)
    tw.advance(5.0)
    tw.truth()                                               # [x, y, psi, u, v, r]
    result = ClosedLoop(sc, seed=0).run()                    # one run of the paper's closed loop

The package's rooms follow the block diagram (docs/architecture.md): twin.scenario (files to
typed settings), twin.physics (the MuJoCo world and its water), twin.run (the loop, the
instruments, faults and metrics), twin.io (outputs, recordings, figures), twin.study (many
runs), twin.env (learning environments) and twin.cli (the ``twin`` command).
"""

import importlib
import importlib.abc
import importlib.machinery
import importlib.metadata
import os
import sys
import types
import warnings

# Offscreen rendering (the overhead camera) through EGL: it works headless and on the CPU. Set
# before anything imports mujoco, which picks its GL backend at import; a user's setting wins.
os.environ.setdefault("MUJOCO_GL", "egl")

from typing import TYPE_CHECKING, Any

from twin.scenario import Scenario, ScenarioError, load_scenario

if TYPE_CHECKING:
    from twin.physics.sim import Twin
    from twin.run.config import autopilot_config
    from twin.run.loop import ClosedLoop

__all__ = ["ClosedLoop", "Scenario", "ScenarioError", "Twin", "autopilot_config", "load_scenario"]

# Imported on first use: Twin and ClosedLoop bring MuJoCo (which refuses a bad MUJOCO_GL at
# import time: the `twin` command reports that as one line instead of a traceback), and
# autopilot_config the controllers' CasADi, which loading a scenario does not need.
_LAZY = {
    "Twin": "twin.physics.sim",
    "ClosedLoop": "twin.run.loop",
    "autopilot_config": "twin.run.config",
}

# Modules that moved into the sub-packages, by their old names: importing an old name gives
# the module at its new place, with a DeprecationWarning (users' scripts keep working).
MOVED = {
    "twin.loop": "twin.run.loop",
    "twin.sensing": "twin.run.instruments",
    "twin.faults": "twin.run.faults",
    "twin.metrics": "twin.run.metrics",
    "twin.sim": "twin.physics.sim",
    "twin.world": "twin.physics.world",
    "twin.fluid": "twin.physics.fluid",
    "twin.obstacles": "twin.physics.obstacles",
    "twin.native": "twin.physics.native",
    "twin.native.obstacles": "twin.physics.native.obstacles",
    "twin.native.view": "twin.physics.native.view",
    "twin.outputs": "twin.io.outputs",
    "twin.recording": "twin.io.recording",
    "twin.plot": "twin.io.plot",
    "twin.grpc_probe": "twin.io.grpc_probe",
    "twin.study_report": "twin.study.report",
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Finds a moved module's old name and hands out the module at its new place."""

    def find_spec(
        self, name: str, path: Any = None, target: Any = None
    ) -> importlib.machinery.ModuleSpec | None:
        if name not in MOVED:
            return None
        return importlib.machinery.ModuleSpec(name, self)

    def create_module(self, spec: importlib.machinery.ModuleSpec) -> types.ModuleType:
        warnings.warn(
            f"{spec.name} is now {MOVED[spec.name]}; the old name will go in a later release",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(MOVED[spec.name])

    def exec_module(self, module: types.ModuleType) -> None:
        """The module at its new place is imported already."""


if not any(isinstance(f, _MovedModules) for f in sys.meta_path):
    # First: an old name under a moved package (twin.native.obstacles) must not be found again,
    # as a second module, in the new package's folder by the path finders.
    sys.meta_path.insert(0, _MovedModules())


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(_LAZY[name]), name)
    if name == "__version__":
        return importlib.metadata.version("ubvms-twin")
    raise AttributeError(f"module 'twin' has no attribute {name!r}")
