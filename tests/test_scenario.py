"""The scenario loader (twin/scenario/): shipped files, bad input, overrides, and a property test.

Every bad input must raise ScenarioError with a one-line message that names the file, the
offending dotted key, the offending value and what is allowed.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import pytest
from conftest import run_twin
from hypothesis import example, given, settings
from hypothesis import strategies as st

from twin.scenario import Scenario, ScenarioError, load_scenario, scenario_from_dict

ROOT = Path(__file__).resolve().parent.parent
SCENARIO_DIR = ROOT / "scenarios"
SHIPPED = sorted(SCENARIO_DIR.glob("*.toml"))
PAPER_1OBS = SCENARIO_DIR / "paper_curve_1obs.toml"
POOL_LINE = SCENARIO_DIR / "pool_line.toml"

PAPER_WAYPOINTS = ((0.0, 0.0), (2.0, 0.0), (4.0, 0.6), (5.6, 1.9), (6.3, 3.6), (6.0, 5.6), (5.2, 7.6))

# A valid base that bad cases append to: default pool (14 x 10 m around (3.5, 3.8)), default path.
BASE = '[scenario]\nname = "t"\n'
ONE_OBSTACLE = '[[obstacles]]\nname = "a"\nposition_m = [3.0, 3.0]\n'


def write(tmp_path: Path, text: str, name: str = "bad.toml") -> Path:
    path = tmp_path / name
    path.write_text(text, encoding="utf-8")
    return path


def assert_one_line_message(
    err: ScenarioError, path: Path, key: str | None, value: str | None, allowed: str
) -> None:
    msg = str(err)
    assert "\n" not in msg and "\r" not in msg, msg
    assert str(path) in msg, msg
    if key is not None:
        assert f"{key} = " in msg, msg
    if value is not None:
        assert value in msg, msg
    assert allowed in msg, msg


# ---------------------------------------------------------------------------------------------
# Shipped scenarios


@pytest.mark.parametrize("path", SHIPPED, ids=lambda p: p.stem)
def test_every_shipped_scenario_loads(path: Path) -> None:
    sc = load_scenario(path)
    assert isinstance(sc, Scenario)
    assert sc.source == str(path)
    assert sc.scenario.name == path.stem


def test_shipped_scenarios_exist() -> None:
    names = {p.stem for p in SHIPPED}
    assert {"paper_curve_1obs", "paper_curve_2obs", "paper_curve_3obs", "pool_line"} <= names


def test_paper_values_in_paper_curve_1obs() -> None:
    sc = load_scenario(PAPER_1OBS)
    v = sc.vehicle
    assert (v.m11, v.m22, v.m33) == (57.5, 61.3, 1.15)
    assert (v.d11, v.d22, v.d33) == (53.0, 58.0, 3.1)
    assert sc.disturbance.enabled is True
    assert sc.disturbance.amplitude == (0.5, 0.4, 0.3)
    assert sc.disturbance.frequency_rad_s == (0.075, 0.075, 0.09)
    assert len(sc.path.waypoints) == 7
    assert sc.path.waypoints == PAPER_WAYPOINTS
    assert all(ob.safety_radius_m == 0.5 for ob in sc.obstacles)


@pytest.mark.parametrize("count", [1, 2, 3])
def test_obstacle_counts_in_paper_curves(count: int) -> None:
    sc = load_scenario(SCENARIO_DIR / f"paper_curve_{count}obs.toml")
    assert len(sc.obstacles) == count
    names = [sc.obstacle_name(i) for i in range(count)]
    assert len(set(names)) == count


def test_defaults_are_the_paper_values() -> None:
    sc = scenario_from_dict({"scenario": {"name": "t"}})
    assert (sc.vehicle.m11, sc.vehicle.m22, sc.vehicle.m33) == (57.5, 61.3, 1.15)
    assert (sc.vehicle.d11, sc.vehicle.d22, sc.vehicle.d33) == (53.0, 58.0, 3.1)
    assert sc.disturbance.amplitude == (0.5, 0.4, 0.3)
    assert sc.disturbance.frequency_rad_s == (0.075, 0.075, 0.09)
    assert sc.obstacles == ()
    assert sc.source == "<memory>"


def test_scenario_is_frozen() -> None:
    sc = load_scenario(PAPER_1OBS)
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.vehicle.m11 = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.obstacles[0].radius_m = 1.0  # type: ignore[misc]
    with pytest.raises(dataclasses.FrozenInstanceError):
        sc.source = "elsewhere"  # type: ignore[misc]
    # Arrays come back as tuples, so nothing inside can be mutated either.
    assert isinstance(sc.path.waypoints, tuple)
    assert all(isinstance(wp, tuple) for wp in sc.path.waypoints)
    assert isinstance(sc.obstacles, tuple)


def test_inf_activation_distance_is_accepted(tmp_path: Path) -> None:
    path = write(tmp_path, BASE + ONE_OBSTACLE + "activation_distance_m = inf\n", "ok.toml")
    assert load_scenario(path).obstacles[0].activation_distance_m == math.inf
    sc = load_scenario(PAPER_1OBS, {"obstacles.0.activation_distance_m": "inf"})
    assert sc.obstacles[0].activation_distance_m == math.inf


# ---------------------------------------------------------------------------------------------
# Bad input


@dataclass(frozen=True)
class Bad:
    """One bad input. ``text`` None means "no file"; key/value None: the message has none."""

    id: str
    text: str | None
    key: str | None
    value: str | None
    allowed: str
    overrides: dict[str, Any] | None = None


BAD = [
    Bad("missing_file", None, None, None, "no such scenario file"),
    Bad("invalid_toml", BASE + "[vehicle\n", None, None, "not valid TOML"),
    Bad("unknown_section", BASE + "[bogus_section]\nx = 1\n", "bogus_section", "{'x': 1}", "unknown section"),
    Bad(
        "unknown_key",
        BASE + "[vehicle]\nbogus_key = 1\n",
        "vehicle.bogus_key",
        "1",
        "unknown key; allowed: m11, m22, m33",
    ),
    Bad("section_not_a_table", "vehicle = 3\n" + BASE, "vehicle", "3", "must be a table"),
    Bad("string_for_number", BASE + '[vehicle]\nd11 = "abc"\n', "vehicle.d11", "'abc'", "must be a number"),
    Bad("bool_for_number", BASE + "[vehicle]\nd11 = true\n", "vehicle.d11", "True", "must be a number"),
    Bad("bool_for_int", BASE + "seed = true\n", "scenario.seed", "True", "must be an integer"),
    Bad("float_for_int", BASE + "seed = 1.5\n", "scenario.seed", "1.5", "must be an integer"),
    Bad("number_for_string", "[scenario]\nname = 3\n", "scenario.name", "3", "must be a string"),
    Bad(
        "number_for_bool", BASE + "[disturbance]\nenabled = 1\n", "disturbance.enabled", "1", "true or false"
    ),
    Bad("negative_ge0", BASE + "[vehicle]\nd11 = -1\n", "vehicle.d11", "-1", "must be >= 0"),
    Bad("negative_int_ge0", BASE + "seed = -1\n", "scenario.seed", "-1", "must be >= 0"),
    Bad("zero_gt0", BASE + "duration_s = 0\n", "scenario.duration_s", "0", "must be > 0"),
    Bad("below_min", BASE + "[pool]\ndepth_m = 0.5\n", "pool.depth_m", "0.5", "must be >= 1"),
    Bad("array_element_range", BASE + "[pool]\nsize_m = [8.0, 1.0]\n", "pool.size_m[1]", "1.0", "> 1.5"),
    Bad(
        "wrong_array_length",
        BASE + "[pool]\ncenter_m = [1, 2, 3]\n",
        "pool.center_m",
        "[1, 2, 3]",
        "must be an array of 2",
    ),
    Bad("not_an_array", BASE + "[pool]\nsize_m = 3.0\n", "pool.size_m", "3.0", "must be an array"),
    Bad(
        "array_element_type",
        BASE + '[vehicle]\ninitial_state = [0, 0, 0, 0, 0, "x"]\n',
        "vehicle.initial_state[5]",
        "'x'",
        "must be a number",
    ),
    Bad(
        "choice",
        BASE + ONE_OBSTACLE + 'shape = "cube"\n',
        "obstacles.0.shape",
        "'cube'",
        "must be one of 'sphere', 'cylinder'",
    ),
    Bad("nan", BASE + "[vehicle]\nd11 = nan\n", "vehicle.d11", "nan", "not nan"),
    Bad(
        "nan_in_array",
        BASE + "[disturbance]\namplitude = [nan, 0.0, 0.0]\n",
        "disturbance.amplitude[0]",
        "nan",
        "not nan",
    ),
    Bad("inf_not_allowed", BASE + "[vehicle]\nm11 = inf\n", "vehicle.m11", "inf", "must be finite"),
    Bad(
        "minus_inf_activation",
        BASE + ONE_OBSTACLE + "activation_distance_m = -inf\n",
        "obstacles.0.activation_distance_m",
        "-inf",
        "must be finite",
    ),
    Bad(
        "timestep_too_large",
        BASE + "[physics]\ntimestep_s = 0.02\n",
        "physics.timestep_s",
        "0.02",
        "must be <= 0.01",
    ),
    Bad(
        "too_few_waypoints",
        BASE + "[path]\nwaypoints = [[0.0, 0.0]]\n",
        "path.waypoints",
        "0.0, 0.0",  # the message shows it as a Python list of tuples, [(0.0, 0.0)]
        "needs at least 2 entries",
    ),
    Bad(
        "waypoint_outside_pool",
        BASE + "[path]\nwaypoints = [[0.0, 0.0], [50.0, 0.0]]\n",
        "path.waypoints[1]",
        "[50.0, 0.0]",
        "waypoints must lie inside the pool",
    ),
    Bad(
        "start_outside_pool",
        BASE + "[vehicle]\ninitial_state = [50.0, 0.0, 0.0, 0.0, 0.0, 0.0]\n",
        "vehicle.initial_state",
        "[50.0, 0.0, 0.0, 0.0, 0.0, 0.0]",
        "the start must lie inside the pool",
    ),
    Bad(
        "obstacle_outside_pool",
        BASE + "[[obstacles]]\nposition_m = [40.0, 3.0]\n",
        "obstacles.0.position_m",
        "[40.0, 3.0]",
        "obstacles must start inside the pool",
    ),
    Bad(
        "safety_radius_below_radius",
        BASE + ONE_OBSTACLE + "radius_m = 0.4\nsafety_radius_m = 0.3\n",
        "obstacles.0.safety_radius_m",
        "0.3",
        "must be >= radius_m (0.4)",
    ),
    Bad(
        "sphere_too_big_for_depth",
        BASE + ONE_OBSTACLE + "radius_m = 1.5\nsafety_radius_m = 2.0\n",
        "obstacles.0.radius_m",
        "1.5",
        "a sphere must fit under the surface",
    ),
    Bad(
        "duplicate_obstacle_names",
        BASE + ONE_OBSTACLE + '[[obstacles]]\nname = "a"\nposition_m = [4.0, 4.0]\n',
        "obstacles.1.name",
        "'a'",
        "obstacle names must be unique",
    ),
    Bad(
        "name_clashes_with_default_name",
        BASE + '[[obstacles]]\n[[obstacles]]\nname = "obstacle_0"\nposition_m = [1.0, 1.0]\n',
        "obstacles.1.name",
        "'obstacle_0'",
        "obstacle names must be unique",
    ),
    Bad(
        "obstacles_not_array_of_tables",
        BASE + "[obstacles]\nradius_m = 0.2\n",
        "obstacles",
        "{'radius_m': 0.2}",
        "must be an array of tables",
    ),
    Bad(
        "missing_scenario_table",
        "[vehicle]\nd11 = 1.0\n",
        "scenario.name",
        None,
        "needs a [scenario] table with its name",
    ),
    Bad(
        "override_without_dot",
        BASE,
        "vehicle",
        "1",
        "override keys look like section.key",
        {"vehicle": 1},
    ),
    Bad(
        "override_empty_part",
        BASE,
        "vehicle.",
        "1",
        "override keys look like section.key",
        {"vehicle.": 1},
    ),
    Bad(
        "override_too_deep",
        BASE,
        "vehicle.d11.x",
        "1",
        "override keys look like section.key",
        {"vehicle.d11.x": 1},
    ),
    Bad(
        "override_bad_obstacle_index",
        BASE + ONE_OBSTACLE,
        "obstacles.x.radius_m",
        "0.3",
        "obstacle overrides look like obstacles.N.key",
        {"obstacles.x.radius_m": 0.3},
    ),
    Bad(
        "override_missing_obstacle",
        BASE + ONE_OBSTACLE,
        "obstacles.5.radius_m",
        "0.3",
        "the scenario has 1 obstacle(s)",
        {"obstacles.5.radius_m": 0.3},
    ),
    Bad(
        "override_unknown_section",
        BASE,
        "bogus.key",
        "1",
        "unknown section; allowed: scenario",
        {"bogus.key": 1},
    ),
    Bad(
        "override_unknown_key",
        BASE,
        "vehicle.bogus_key",
        "1",
        "unknown key; allowed: m11",
        {"vehicle.bogus_key": "1"},
    ),
    Bad(
        "override_bad_value",
        BASE,
        "vehicle.d11",
        "-5.0",
        "must be >= 0",
        {"vehicle.d11": "-5"},
    ),
    Bad(
        "camera_mode",
        BASE + '[sensors.camera]\nmode = "stereo"\n',
        "sensors.camera.mode",
        "'stereo'",
        "must be one of 'ideal', 'rendered'",
    ),
    Bad(
        "camera_too_wide",
        BASE + "[sensors.camera]\nwidth = 4000\n",
        "sensors.camera.width",
        "4000",
        "must be <= 1280",
    ),
    Bad(
        "camera_not_4_3",
        BASE + "[sensors.camera]\nwidth = 960\nheight = 960\n",
        "sensors.camera.width",
        "960",
        "framed for a 4:3 image",
    ),
    Bad(
        "camera_rate_off_the_step",
        BASE + "[sensors.camera]\nrate_hz = 30.0\n",
        "sensors.camera.rate_hz",
        "30.0",
        "its period must be a whole number of physics.timestep_s (0.002 s)",
    ),
    Bad(
        "control_period_off_the_step",
        BASE + "[controller]\nts_s = 0.201\n",
        "controller.ts_s",
        "0.201",
        "its period must be a whole number of physics.timestep_s",
    ),
    Bad(
        "sonar_mode",
        BASE + '[sensors.sonar]\nmode = "sidescan"\n',
        "sensors.sonar.mode",
        "'sidescan'",
        "must be one of 'ideal', 'scanning'",
    ),
    Bad(
        "sonar_step_and_period",
        BASE + '[sensors.sonar]\nmode = "scanning"\nstep_deg = 1.8\nscan_period_s = 3.0\n',
        "sensors.sonar.step_deg",
        "1.8",
        "set either step_deg or scan_period_s",
    ),
    Bad(
        "sonar_sector_not_whole_steps",
        BASE + '[sensors.sonar]\nmode = "scanning"\nsector_deg = 120.0\nstep_deg = 1.8\n',
        "sensors.sonar.step_deg",
        "1.8",
        "is not a whole number of step_deg",
    ),
    Bad(
        "sonar_period_too_short",
        BASE + '[sensors.sonar]\nmode = "scanning"\nscan_period_s = 0.05\n',
        "sensors.sonar.scan_period_s",
        "0.05",
        "outside [0.1, 10] deg",
    ),
]


def test_bad_cases_are_many_and_distinct() -> None:
    assert len(BAD) >= 12
    assert len({b.id for b in BAD}) == len(BAD)


@pytest.mark.parametrize("bad", BAD, ids=lambda b: b.id)
def test_bad_input_raises_scenario_error(tmp_path: Path, bad: Bad) -> None:
    path = tmp_path / "bad.toml"
    if bad.text is not None:
        path.write_text(bad.text, encoding="utf-8")
    with pytest.raises(ScenarioError) as info:
        load_scenario(path, bad.overrides)
    assert_one_line_message(info.value, path, bad.key, bad.value, bad.allowed)


def test_invalid_toml_message_gives_the_line(tmp_path: Path) -> None:
    path = write(tmp_path, BASE + "[vehicle\n")
    with pytest.raises(ScenarioError, match=r"line 3"):
        load_scenario(path)


def test_unreadable_file_is_a_scenario_error(tmp_path: Path) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(tmp_path)  # a directory
    assert_one_line_message(info.value, tmp_path, None, None, "is a directory")


def test_file_is_not_utf8(tmp_path: Path) -> None:
    path = tmp_path / "latin1.toml"
    path.write_bytes(b'[scenario]\nname = "caf\xe9"\n')
    with pytest.raises(ScenarioError) as info:
        load_scenario(path)
    assert_one_line_message(info.value, path, None, None, "is not UTF-8 text (byte 22: 0xe9)")


@pytest.mark.parametrize(
    ("key", "value", "rigid"), [("m11", 50, "57.5"), ("m22", 50, "57.5"), ("m33", 0.001, "1.00466")]
)
def test_inertia_below_rigid_body_is_rejected_when_the_world_is_built(
    key: str, value: float, rigid: str, tmp_path: Path
) -> None:
    """Loading needs no MuJoCo, so the inertias' rigid-body bounds (from the compiled model) are
    checked when the world is built, with the one-line message, and by twin run before any
    output is written (exit 2)."""
    from twin.physics.world import build_world

    sc = load_scenario(PAPER_1OBS, {f"vehicle.{key}": value})  # loads: no compiled model yet
    with pytest.raises(ScenarioError) as info:
        build_world(sc)
    assert_one_line_message(info.value, PAPER_1OBS, f"vehicle.{key}", f"{value:g}", "rigid-body value")
    assert rigid in str(info.value)
    if key == "m11":  # the command as a user runs it (one of the three is enough)
        out = tmp_path / "out"
        res = run_twin("run", str(PAPER_1OBS), "--set", f"vehicle.{key}={value}", "--out", str(out))
        assert res.returncode == 2 and res.stderr.strip() == f"twin: {info.value}", res.stderr
        assert not out.exists()


def test_paper_inertias_build() -> None:
    from twin.physics.world import build_world

    world = build_world(load_scenario(PAPER_1OBS))
    assert len(world.obstacle_body_ids) == 1


# Inputs that once escaped as exceptions other than ScenarioError.
def test_huge_integer_is_a_scenario_error(tmp_path: Path) -> None:
    path = write(tmp_path, BASE + "[vehicle]\nd11 = 1" + "0" * 400 + "\n")
    with pytest.raises(ScenarioError):
        load_scenario(path)


def test_non_ascii_digit_obstacle_index_is_a_scenario_error() -> None:
    with pytest.raises(ScenarioError):
        load_scenario(PAPER_1OBS, {"obstacles.\u00b2.radius_m": 0.3})


def test_obstacle_override_on_malformed_obstacles_is_a_scenario_error(tmp_path: Path) -> None:
    path = write(tmp_path, BASE + "[obstacles]\nradius_m = 0.2\n")
    with pytest.raises(ScenarioError):
        load_scenario(path, {"obstacles.0.radius_m": 0.3})


# ---------------------------------------------------------------------------------------------
# Overrides


def test_string_overrides_are_parsed_as_toml() -> None:
    sc = load_scenario(
        POOL_LINE,
        {
            "vehicle.d11": "60",
            "disturbance.enabled": "false",
            "pool.size_m": "[8, 6]",
            "scenario.seed": "7",
            "scenario.name": '"quoted"',
        },
    )
    assert sc.vehicle.d11 == 60.0 and isinstance(sc.vehicle.d11, float)
    assert sc.disturbance.enabled is False
    assert sc.pool.size_m == (8.0, 6.0)
    assert sc.scenario.seed == 7
    assert sc.scenario.name == "quoted"


def test_string_override_that_is_not_toml_is_a_bare_string() -> None:
    assert load_scenario(POOL_LINE, {"scenario.name": "my-run.2"}).scenario.name == "my-run.2"
    assert load_scenario(POOL_LINE, {"sensors.camera.mode": "rendered"}).sensors.camera.mode == "rendered"


def test_python_overrides_are_accepted_directly() -> None:
    sc = load_scenario(
        POOL_LINE,
        {
            "vehicle.d11": 60,
            "disturbance.enabled": False,
            "pool.size_m": (8, 6),
            "path.waypoints": [[0, 0], [1.5, 0.5]],
            "scenario.name": "direct",
        },
    )
    assert sc.vehicle.d11 == 60.0
    assert sc.disturbance.enabled is False
    assert sc.pool.size_m == (8.0, 6.0)
    assert sc.path.waypoints == ((0.0, 0.0), (1.5, 0.5))
    assert sc.scenario.name == "direct"


def test_override_of_obstacle_field() -> None:
    sc = load_scenario(PAPER_1OBS, {"obstacles.0.radius_m": "0.3", "obstacles.0.velocity_mps": [0.0, 0.1]})
    assert sc.obstacles[0].radius_m == 0.3
    assert sc.obstacles[0].velocity_mps == (0.0, 0.1)
    assert sc.obstacles[0].name == "crossing"


def test_override_creates_a_missing_section() -> None:
    # pool_line.toml has no [physics] table.
    assert load_scenario(POOL_LINE, {"physics.timestep_s": 0.005}).physics.timestep_s == 0.005


def test_overrides_do_not_leak_between_loads() -> None:
    load_scenario(PAPER_1OBS, {"vehicle.d11": 1.0})
    assert load_scenario(PAPER_1OBS).vehicle.d11 == 53.0


@pytest.mark.parametrize("key", ["vehicle.bogus", "obstacles.0.bogus", "pool.sizes_m"])
def test_override_of_unknown_key_names_the_key(key: str) -> None:
    with pytest.raises(ScenarioError) as info:
        load_scenario(PAPER_1OBS, {key: "1"})
    assert_one_line_message(info.value, PAPER_1OBS, key, "1", "unknown key")


# ---------------------------------------------------------------------------------------------
# Property test


@settings(max_examples=150, deadline=None)
@given(x=st.floats(allow_nan=True, allow_infinity=True, allow_subnormal=True), as_string=st.booleans())
@example(x=0.0, as_string=False)
@example(x=-0.0, as_string=True)
@example(x=5e-324, as_string=True)
@example(x=-5e-324, as_string=False)
@example(x=1.7976931348623157e308, as_string=True)
@example(x=math.nan, as_string=False)
@example(x=math.inf, as_string=True)
@example(x=-math.inf, as_string=False)
def test_d11_override_is_taken_or_rejected(x: float, as_string: bool) -> None:
    """vehicle.d11 = x is kept exactly iff x is in its range [0, 1000]; otherwise only ScenarioError."""
    valid = math.isfinite(x) and 0 <= x <= 1000
    value: Any = repr(x) if as_string else x
    try:
        sc = load_scenario(PAPER_1OBS, {"vehicle.d11": value})
    except ScenarioError as err:
        assert not valid, f"{x!r} rejected: {err}"
        assert_one_line_message(err, PAPER_1OBS, "vehicle.d11", None, "must be")
        return
    assert valid, f"{x!r} accepted"
    assert sc.vehicle.d11 == x
