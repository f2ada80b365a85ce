"""Python side of the ``ubvms.obstacle`` and ``ubvms.monitor`` plugins (twin/physics/native/obstacles.cc).

The plugins do inside ``mj_step`` what Twin.step does in Python after every step: move each
obstacle exactly as twin/physics/obstacles.py MovingObstacle.update (``ubvms.obstacle``, one instance
per obstacle), and count contact episodes and check the vehicle's velocity bounds exactly as
Twin._count_contacts and Twin.step (``ubvms.monitor``, one instance). Both are model-level
instances (attached to no element); the library must be loaded before a spec using them is
compiled (twin.physics.native.load()).

This module makes their attributes (config dicts of strings), adds them to an MjSpec and reads
their states. Layouts (obstacles.cc's header comment has the whole story):

``ubvms.obstacle`` attributes: ``mocap_body``, ``start`` ("x y"), ``activation_distance``
(number or "inf"), ``interval``, ``velocities`` ("vx0 vy0 vx1 vy1 ...": the activation draw,
then one per interval; past the last one the last is held), ``x_joint``, ``y_joint``.
State (OBSTACLE_NSTATE = 26; the first OBSTACLE_LIVE = 13 are live, the rest a copy the
reset callback keeps): 0 active, 1 activated_at (NaN before), 2 segment t0, 3-4 segment p0,
5 segment index (-1 before activation), 6-7 velocity, 8-9 position, 10 sync (0 reset,
1 placed by mj_forward, 2 advanced), 11 time of that placement, 12 held (MuJoCo reset the data
for a bad value; the state from before is held).

``ubvms.monitor`` attributes: ``vehicle_body``, ``wall_geoms`` and ``obstacle_bodies``
(whitespace-separated names), ``contact_gap``, ``x_joint``, ``y_joint``, ``yaw_joint``,
``max_speed``, ``max_yaw_rate``. State (2 L, L = 14 + n_obstacles + 2 n_pairs, n_pairs = n_walls +
n_obstacles; [0, L) live): 0 obstacle episodes, 1 wall episodes, 2 in contact, 3 diverged
(0 no, 1 velocity bounds, 2 MuJoCo reset the data), 4 its time, 5 speed, 6 yaw rate, 7-8 x, y,
9 time after the last advance, 10 time of the last mj_forward, 11 restored, 12 n_walls,
13 n_obstacles, 14.. episodes per obstacle, then n_pairs touching flags (walls first), then
n_pairs last-touch times (NaN never).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import NamedTuple

import mujoco
import numpy as np

from twin.physics.native import load, plugin_slot
from twin.scenario import ObstacleConfig

OBSTACLE_PLUGIN = "ubvms.obstacle"
MONITOR_PLUGIN = "ubvms.monitor"

# The twin's defaults (twin/physics/world.py VEHICLE_PREFIX, twin/physics/sim.py CONTACT_GAP_S
# and DIVERGED_*); the plugins have the same defaults.
X_JOINT, Y_JOINT, YAW_JOINT = "ubvms/x", "ubvms/y", "ubvms/yaw"
VEHICLE_BODY = "ubvms/hull"
CONTACT_GAP_S = 1.0
MAX_SPEED_MPS = 50.0
MAX_YAW_RATE_RAD_S = 100.0

# Extra draws past the duration's worth (a run ends a step or two after its duration).
EXTRA_DRAWS = 2

# The attributes the plugins declare, in their order (obstacles.cc).
OBSTACLE_ATTRIBUTES = (
    "mocap_body",
    "start",
    "activation_distance",
    "interval",
    "velocities",
    "x_joint",
    "y_joint",
)
MONITOR_ATTRIBUTES = (
    "vehicle_body",
    "wall_geoms",
    "obstacle_bodies",
    "contact_gap",
    "x_joint",
    "y_joint",
    "yaw_joint",
    "max_speed",
    "max_yaw_rate",
)

OBSTACLE_LIVE = 13
OBSTACLE_NSTATE = 2 * OBSTACLE_LIVE
(_ACTIVE, _ACTIVATED_AT, _T0, _P0X, _P0Y, _INDEX, _VX, _VY, _PX, _PY, _SYNC, _SYNC_TIME, _HELD) = range(
    OBSTACLE_LIVE
)
(
    _N_OBSTACLES,
    _N_WALLS,
    _IN_CONTACT,
    _DIVERGED,
    _DIV_TIME,
    _DIV_SPEED,
    _DIV_YAW_RATE,
    _DIV_X,
    _DIV_Y,
    _T_ADVANCE,
    _T_FORWARD,
    _RESTORED,
    _N_WALL_GEOMS,
    _N_OBSTACLE_BODIES,
    _PER_OBSTACLE,
) = range(15)


class ObstacleState(NamedTuple):
    """One obstacle as its plugin has it: MovingObstacle's position, velocity, active,
    activated_at."""

    position: tuple[float, float]  # m, world
    velocity: tuple[float, float]  # m/s, world; zero until active
    active: bool
    activated_at: float | None  # s; None until active


class Divergence(NamedTuple):
    """The first step after which the vehicle's velocity left the bounds."""

    time_s: float  # d.time after that step (what Twin._divergence reports)
    speed_mps: float  # planar speed, hypot of the x and y slides' velocities
    yaw_rate_rad_s: float
    x_m: float
    y_m: float


class MonitorState(NamedTuple):
    """The monitor's read-out: Twin.contact_counts, contacts_per_obstacle, in_contact()."""

    counts: dict[str, int]  # {"obstacles": n, "walls": n} episodes
    per_obstacle: list[int]  # episodes per obstacle, in obstacle_bodies order
    in_contact: bool  # the vehicle touches a wall or an obstacle now
    divergence: Divergence | None  # velocity bounds; None if not left
    # MuJoCo reset the data for a bad qpos/qvel/qacc: the start time (s) of the step that failed
    # (Twin._divergence's t_before); the counts are those from before it. None if not.
    mujoco_reset_s: float | None


# ------------------------------------------------------------------------------- configs


def _num(x: float) -> str:
    return repr(float(x))  # shortest round-trip text; the plugin parses it exactly


def _names(names: Sequence[str], what: str) -> str:
    for n in names:
        if not n or any(c.isspace() for c in n):
            raise ValueError(f"{what}: {n!r}: names must be non-empty and without whitespace")
    return " ".join(names)


def draw_velocities(
    cfg: ObstacleConfig, rng: np.random.Generator, duration_s: float
) -> list[tuple[float, float]]:
    """The velocities a MovingObstacle with this ``cfg`` and ``rng`` would take over a run of
    ``duration_s`` (s): its activation draw, then one per noise interval, ``EXTRA_DRAWS`` more.

    Consumes ``rng`` exactly as MovingObstacle._draw_velocity does, one ``normal(0, std,
    size=2)`` per draw; with noise_std_mps = 0 it draws nothing and returns one velocity (the
    plugin holds the last one).
    """
    if not (duration_s >= 0.0 and math.isfinite(duration_s)):
        raise ValueError(f"draw_velocities: duration_s = {duration_s}: must be finite and >= 0")
    v0 = cfg.velocity_mps
    if not cfg.noise_std_mps > 0:
        return [(v0[0] + 0.0, v0[1] + 0.0)]  # MovingObstacle's w = (0.0, 0.0)
    n = 1 + math.ceil(duration_s / cfg.noise_interval_s) + EXTRA_DRAWS
    out = []
    for _ in range(n):
        w = rng.normal(0.0, cfg.noise_std_mps, size=2)
        out.append((v0[0] + float(w[0]), v0[1] + float(w[1])))
    return out


def obstacle_config(
    cfg: ObstacleConfig,
    rng: np.random.Generator,
    duration_s: float,
    mocap_body: str,
    x_joint: str = X_JOINT,
    y_joint: str = Y_JOINT,
) -> dict[str, str]:
    """The ``ubvms.obstacle`` attributes of one obstacle: ``cfg``'s start, activation distance
    and interval, and its velocities drawn from ``rng`` (see :func:`draw_velocities`; ``rng``
    must be the generator Twin.reset would give the MovingObstacle, twin.rng.component_rng(seed,
    "obstacle/<name>"), fresh)."""
    draws = draw_velocities(cfg, rng, duration_s)
    return {
        "mocap_body": _names([mocap_body], "mocap_body"),
        "start": f"{_num(cfg.position_m[0])} {_num(cfg.position_m[1])}",
        "activation_distance": _num(cfg.activation_distance_m),
        "interval": _num(cfg.noise_interval_s),
        "velocities": " ".join(f"{_num(vx)} {_num(vy)}" for vx, vy in draws),
        "x_joint": _names([x_joint], "x_joint"),
        "y_joint": _names([y_joint], "y_joint"),
    }


def monitor_config(
    wall_geoms: Sequence[str],
    obstacle_bodies: Sequence[str],
    vehicle_body: str = VEHICLE_BODY,
    contact_gap_s: float = CONTACT_GAP_S,
    max_speed_mps: float = MAX_SPEED_MPS,
    max_yaw_rate_rad_s: float = MAX_YAW_RATE_RAD_S,
    x_joint: str = X_JOINT,
    y_joint: str = Y_JOINT,
    yaw_joint: str = YAW_JOINT,
) -> dict[str, str]:
    """The ``ubvms.monitor`` attributes. ``wall_geoms``: the walls' geom names (twin/physics/world.py
    WALL_NAMES, in World.wall_geom_ids order); ``obstacle_bodies``: the obstacles' body names
    (in World.obstacle_body_ids order: the per-obstacle counts follow it); ``vehicle_body``: the
    body whose root identifies the vehicle's geoms (Twin.__init__'s hull)."""
    if not (contact_gap_s >= 0.0 and math.isfinite(contact_gap_s)):
        raise ValueError(f"monitor_config: contact_gap_s = {contact_gap_s}: must be finite and >= 0")
    if not (max_speed_mps > 0 and max_yaw_rate_rad_s > 0):
        raise ValueError("monitor_config: max_speed_mps and max_yaw_rate_rad_s must be > 0")
    return {
        "vehicle_body": _names([vehicle_body], "vehicle_body"),
        "wall_geoms": _names(list(wall_geoms), "wall_geoms"),
        "obstacle_bodies": _names(list(obstacle_bodies), "obstacle_bodies"),
        "contact_gap": _num(contact_gap_s),
        "max_speed": _num(max_speed_mps),
        "max_yaw_rate": _num(max_yaw_rate_rad_s),
        "x_joint": _names([x_joint], "x_joint"),
        "y_joint": _names([y_joint], "y_joint"),
        "yaw_joint": _names([yaw_joint], "yaw_joint"),
    }


def _add(spec: mujoco.MjSpec, plugin: str, name: str, config: dict[str, str]) -> mujoco.MjsPlugin:
    load()
    keys = OBSTACLE_ATTRIBUTES if plugin == OBSTACLE_PLUGIN else MONITOR_ATTRIBUTES
    unknown = sorted(set(config) - set(keys))
    if unknown:
        raise ValueError(f"{plugin}: unknown attribute(s) {', '.join(unknown)}; it has: {' '.join(keys)}")
    spec.activate_plugin(plugin)  # <extension><plugin plugin="..."/>; again is harmless
    instance = spec.add_plugin(name=name, plugin_name=plugin, active=True)
    instance.config = {str(k): str(v) for k, v in config.items()}
    return instance


def add_obstacle_plugin(spec: mujoco.MjSpec, name: str, config: dict[str, str]) -> mujoco.MjsPlugin:
    """Add a model-level ``ubvms.obstacle`` instance named ``name`` (e.g. the obstacle's body
    name) with ``config`` (:func:`obstacle_config`) to ``spec``. Its instance id in the compiled
    model: :func:`instance_id`."""
    return _add(spec, OBSTACLE_PLUGIN, name, config)


def add_monitor_plugin(
    spec: mujoco.MjSpec, config: dict[str, str], name: str = "ubvms/monitor"
) -> mujoco.MjsPlugin:
    """Add the model-level ``ubvms.monitor`` instance with ``config`` (:func:`monitor_config`)."""
    return _add(spec, MONITOR_PLUGIN, name, config)


# ------------------------------------------------------------------------------- readers


_SLOTS: dict[str, int] = {}


def _slot(plugin: str) -> int:
    if plugin not in _SLOTS:
        slot = plugin_slot(plugin)
        if slot < 0:
            return slot  # not registered (yet): not cached
        _SLOTS[plugin] = slot
    return _SLOTS[plugin]


def instance_id(model: mujoco.MjModel, name: str, plugin: str | None = None) -> int:
    """The id of the plugin instance named ``name`` in ``model`` (checked to be a ``plugin``
    instance when given).

    Raises:
        ValueError: no such instance, or not of that plugin.
    """
    i = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_PLUGIN, name)
    if i < 0:
        raise ValueError(f"the model has no plugin instance {name!r}")
    if plugin is not None and int(model.plugin[i]) != _slot(plugin):
        raise ValueError(f"plugin instance {name!r} is not a {plugin} instance")
    return int(i)


def _state(model: mujoco.MjModel, data: mujoco.MjData, instance: int, plugin: str) -> np.ndarray:
    if not 0 <= instance < model.nplugin or int(model.plugin[instance]) != _slot(plugin):
        raise ValueError(f"plugin instance {instance} is not a {plugin} instance")
    adr = int(model.plugin_stateadr[instance])
    return data.plugin_state[adr : adr + int(model.plugin_statenum[instance])]


def obstacle_state(model: mujoco.MjModel, data: mujoco.MjData, instance: int) -> ObstacleState:
    """The obstacle's position, velocity, active flag and activation time, from its plugin's
    state (what MovingObstacle's attributes would say after the same updates)."""
    s = _state(model, data, instance, OBSTACLE_PLUGIN)
    active = bool(s[_ACTIVE])
    return ObstacleState(
        position=(float(s[_PX]), float(s[_PY])),
        velocity=(float(s[_VX]), float(s[_VY])),
        active=active,
        activated_at=float(s[_ACTIVATED_AT]) if active else None,
    )


def obstacle_segment(model: mujoco.MjModel, data: mujoco.MjData, instance: int) -> int:
    """Index of the draw the obstacle moves with: -1 until active; from len(draws) on, the run
    has outlasted its draws and the last one is held."""
    return int(_state(model, data, instance, OBSTACLE_PLUGIN)[_INDEX])


def monitor_state(model: mujoco.MjModel, data: mujoco.MjData, instance: int) -> MonitorState:
    """Counts, per-obstacle counts, in-contact flag and divergence records of the monitor (what
    Twin.contact_counts, contacts_per_obstacle, in_contact() and Twin.step's checks say after the
    same steps)."""
    s = _state(model, data, instance, MONITOR_PLUGIN)
    n_obstacles = int(s[_N_OBSTACLE_BODIES])
    kind = int(s[_DIVERGED])
    div = None
    if kind == 1:
        div = Divergence(
            float(s[_DIV_TIME]),
            float(s[_DIV_SPEED]),
            float(s[_DIV_YAW_RATE]),
            float(s[_DIV_X]),
            float(s[_DIV_Y]),
        )
    return MonitorState(
        counts={"obstacles": int(s[_N_OBSTACLES]), "walls": int(s[_N_WALLS])},
        per_obstacle=[int(v) for v in s[_PER_OBSTACLE : _PER_OBSTACLE + n_obstacles]],
        in_contact=bool(s[_IN_CONTACT]),
        divergence=div,
        mujoco_reset_s=float(s[_DIV_TIME]) if kind == 2 else None,
    )


def reset_monitor(model: mujoco.MjModel, data: mujoco.MjData, instance: int) -> None:
    """Clear the monitor's counts and records as its reset callback does. mj_resetData already
    does it: this is for clearing them without a reset."""
    s = _state(model, data, instance, MONITOR_PLUGIN)
    live = s.size // 2
    n_walls, n_obstacles = int(s[_N_WALL_GEOMS]), int(s[_N_OBSTACLE_BODIES])
    s[:_N_WALL_GEOMS] = 0.0
    s[_PER_OBSTACLE:live] = 0.0
    s[_DIV_TIME : _T_FORWARD + 1] = math.nan
    s[live - (n_walls + n_obstacles) : live] = math.nan


def monitor_divergence_view(model: mujoco.MjModel, data: mujoco.MjData, instance: int) -> np.ndarray:
    """A one-element view into the monitor's state: its divergence kind (0 none, 1 velocity
    bounds, 2 MuJoCo reset the data), for a check after every chunk that costs no allocation.
    Valid as long as ``data`` lives."""
    s = _state(model, data, instance, MONITOR_PLUGIN)
    return s[_DIVERGED : _DIVERGED + 1]


def obstacle_state_index(model: mujoco.MjModel, instance: int) -> list[int]:
    """Indices into ``data.plugin_state`` of the obstacle's [x, y, vx, vy] (m, m/s; world), so
    that one gather reads every obstacle (Twin.obstacle_states)."""
    if not 0 <= instance < model.nplugin or int(model.plugin[instance]) != _slot(OBSTACLE_PLUGIN):
        raise ValueError(f"plugin instance {instance} is not a {OBSTACLE_PLUGIN} instance")
    adr = int(model.plugin_stateadr[instance])
    return [adr + _PX, adr + _PY, adr + _VX, adr + _VY]
