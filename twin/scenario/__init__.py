"""Scenario files: TOML in, frozen typed dataclasses out, with no MuJoCo.

A scenario is one TOML file; unknown sections or keys, wrong types and out-of-range values raise
:class:`ScenarioError`, whose one-line message names the file, the key, the value and what is
allowed. Every number has a bounded range and the rules over several keys are checked at load
time, so the work of an accepted run is known before it starts (:func:`work_estimate`);
:func:`settings_table` lists every key (docs/scenarios.md).

- :mod:`twin.scenario.engine`: the typed TOML engine (fields with docs and ranges, one-line
  errors, file reading), shared with study files;
- :mod:`twin.scenario.schema`: the sections and their keys;
- :mod:`twin.scenario.rules`: the rules over several keys, the work estimate;
- :mod:`twin.scenario.loader`: files, text and overrides to a :class:`Scenario`;
- :mod:`twin.scenario.table`: the settings table.
"""

from twin.scenario.engine import MAX_FILE_BYTES, ScenarioError, one_line, read_input_file, shown, toml_loads
from twin.scenario.loader import load_scenario, scenario_from_dict, scenario_from_text
from twin.scenario.rules import check_rigid_inertia, work_estimate
from twin.scenario.schema import (
    ARM_RANGES,
    MAX_DURATION_S,
    MAX_OBSTACLES,
    SEED_MAX,
    ArmTarget,
    CameraConfig,
    CameraFaults,
    ControllerConfig,
    CurrentConfig,
    DisturbanceConfig,
    FaultsConfig,
    FinFaults,
    ManipulatorConfig,
    ObstacleConfig,
    PathConfig,
    PhysicsConfig,
    PoolConfig,
    RecordingConfig,
    Scenario,
    ScenarioMeta,
    SensorsConfig,
    SolverFaults,
    SonarConfig,
    SonarFaults,
    VehicleConfig,
    WaterFaults,
    Window,
)
from twin.scenario.table import settings_table

__all__ = [
    "ARM_RANGES",
    "MAX_DURATION_S",
    "MAX_FILE_BYTES",
    "MAX_OBSTACLES",
    "SEED_MAX",
    "ArmTarget",
    "CameraConfig",
    "CameraFaults",
    "ControllerConfig",
    "CurrentConfig",
    "DisturbanceConfig",
    "FaultsConfig",
    "FinFaults",
    "ManipulatorConfig",
    "ObstacleConfig",
    "PathConfig",
    "PhysicsConfig",
    "PoolConfig",
    "RecordingConfig",
    "Scenario",
    "ScenarioError",
    "ScenarioMeta",
    "SensorsConfig",
    "SolverFaults",
    "SonarConfig",
    "SonarFaults",
    "VehicleConfig",
    "WaterFaults",
    "Window",
    "check_rigid_inertia",
    "load_scenario",
    "one_line",
    "read_input_file",
    "scenario_from_dict",
    "scenario_from_text",
    "settings_table",
    "shown",
    "toml_loads",
    "work_estimate",
]
