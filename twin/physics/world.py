"""Compose the MuJoCo world of a scenario: pool + vehicle + obstacles, with MjSpec.

The pool (models/pool/pool.xml) is resized to the scenario's ``[pool]``, the
vehicle (models/ubvms/ubvms.xml) is attached at half depth under the prefix
``ubvms/``, each obstacle becomes a mocap body, and the fin parameters and
added-mass armatures are set from ``[vehicle]``. Everything happens in memory.
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import mujoco
import numpy as np

from twin.physics import native
from twin.physics.fluid import AddedMassSplit, Current, Disturbance, FluidModel
from twin.physics.native import obstacles as native_obstacles
from twin.rng import component_rng
from twin.scenario import Scenario, check_rigid_inertia
from twin.scenario.model_file import POOL_XML, VEHICLE_XML, FinParams

VEHICLE_PREFIX = "ubvms/"
WALL_NAMES = ("wall_east", "wall_west", "wall_north", "wall_south")
WALL_THICKNESS_M = 0.2
# Overhead camera: image aspect (width/height) it is framed for, and the margin around the pool.
CAMERA_ASPECT = 4.0 / 3.0
CAMERA_MARGIN = 1.05
# Geom groups: 0 pool collision and obstacles, 1 pool floor, 2 vehicle visual, 3 vehicle collision,
# 4 sites, 5 water surface (a visual effect only: the sonar's rays and the camera skip it).
OBSTACLE_GROUP = 0
INTEGRATORS = {"euler": mujoco.mjtIntegrator.mjINT_EULER, "rk4": mujoco.mjtIntegrator.mjINT_RK4}
# Obstacle bodies and geoms are named OBSTACLE_PREFIX + the scenario's name, so that no
# obstacle name can clash with the pool's or the vehicle's.
OBSTACLE_PREFIX = "obstacle/"
ARM_JOINTS = ("shoulder_yaw", "shoulder_pitch", "elbow", "wrist_roll")
ARM_ACTUATORS = (*ARM_JOINTS, "gripper")


@dataclass(frozen=True)
class World:
    """A compiled scenario world and the ids the twin needs."""

    model: mujoco.MjModel
    split: AddedMassSplit
    fins: FinParams
    vehicle_depth_m: float
    obstacle_mocap_ids: tuple[int, ...]
    obstacle_body_ids: tuple[int, ...]
    wall_geom_ids: tuple[int, ...]
    # physics.fluid = "plugin": the plugin instances (twin/physics/native/); None and () otherwise.
    fluid_instance: int | None = None
    obstacle_instances: tuple[int, ...] = ()
    monitor_instance: int | None = None


def _name(local: str) -> str:
    return VEHICLE_PREFIX + local


def _resize_pool(spec: mujoco.MjSpec, sc: Scenario) -> None:
    (lx, ly), (cx, cy), depth = sc.pool.size_m, sc.pool.center_m, sc.pool.depth_m
    t = WALL_THICKNESS_M
    floor = spec.geom("floor")
    floor.pos = [cx, cy, -0.05]  # a 0.1 m box with its top face at z = 0
    floor.size = [lx / 2, ly / 2, 0.05]
    surface = spec.geom("water_surface")
    surface.pos = [cx, cy, depth]
    surface.size = [lx / 2, ly / 2, 0.001]
    hz = (depth + 0.2) / 2
    walls = {
        "wall_east": ([cx + lx / 2 + t / 2, cy, hz], [t / 2, ly / 2 + t, hz]),
        "wall_west": ([cx - lx / 2 - t / 2, cy, hz], [t / 2, ly / 2 + t, hz]),
        "wall_north": ([cx, cy + ly / 2 + t / 2, hz], [lx / 2 + t, t / 2, hz]),
        "wall_south": ([cx, cy - ly / 2 - t / 2, hz], [lx / 2 + t, t / 2, hz]),
    }
    for name, (pos, size) in walls.items():
        g = spec.geom(name)
        g.pos, g.size = pos, size
    cam = spec.camera("overhead")
    fovy = cam.fovy
    half = CAMERA_MARGIN * max(ly / 2, lx / 2 / CAMERA_ASPECT)
    cam.pos = [cx, cy, depth / 2 + half / math.tan(math.radians(fovy) / 2)]
    for light in ("sun", "fill"):
        lt = spec.light(light)
        lt.pos = [cx, cy, lt.pos[2]]


def _set_fins(spec: mujoco.MjSpec, sc: Scenario) -> None:
    v = sc.vehicle
    for side, sign in (("left", 1.0), ("right", -1.0)):
        act = spec.actuator(_name(f"fin_{side}"))
        if v.fin_gain_n_per_hz is not None:
            act.gainprm[0] = v.fin_gain_n_per_hz
        if v.fin_time_constant_s is not None:
            act.dynprm[0] = v.fin_time_constant_s
        if v.fin_max_hz is not None:
            act.ctrlrange = [-v.fin_max_hz, v.fin_max_hz]
        if v.fin_lever_arm_m is not None:
            site = spec.site(_name(f"fin_{side}"))
            site.pos = [site.pos[0], sign * v.fin_lever_arm_m, site.pos[2]]


def _add_obstacles(spec: mujoco.MjSpec, sc: Scenario) -> None:
    depth = sc.pool.depth_m
    for i, ob in enumerate(sc.obstacles):
        name = OBSTACLE_PREFIX + sc.obstacle_name(i)
        body = spec.worldbody.add_body(
            name=name, mocap=True, pos=[ob.position_m[0], ob.position_m[1], depth / 2]
        )
        if ob.shape == "sphere":
            gtype, size = mujoco.mjtGeom.mjGEOM_SPHERE, [ob.radius_m, 0.0, 0.0]
        else:  # a vertical cylinder from the floor to the surface
            gtype, size = mujoco.mjtGeom.mjGEOM_CYLINDER, [ob.radius_m, depth / 2, 0.0]
        # Bit 2 (like the walls): collides with the vehicle only.
        body.add_geom(
            name=name,
            type=gtype,
            size=size,
            contype=2,
            conaffinity=1,
            group=OBSTACLE_GROUP,
            rgba=[0.85, 0.2, 0.2, 1.0],
        )


def _add_plugins(spec: mujoco.MjSpec, sc: Scenario, seed: int) -> None:
    """The native plugins (twin/physics/native/): the fluid forces on the hull, one obstacle mover per
    obstacle and the contact/divergence monitor, with the seed's random draws as attributes,
    the same draws as the Python reference (twin/physics/fluid.py, twin/physics/obstacles.py) makes."""
    mass, izz = vehicle_rigid_inertia()  # the attached vehicle's, stowed (equal to the world's)
    check_rigid_inertia(sc, mass, izz)
    split = AddedMassSplit.from_vehicle(sc.vehicle, mass, izz)
    fluid = FluidModel(
        sc.vehicle,
        split,
        Current(sc.current),
        Disturbance(sc.disturbance, component_rng(seed, "disturbance")),
    )
    native.add_fluid_plugin(spec, _name("hull"), native.fluid_config(fluid))
    bodies = []
    for i, ob in enumerate(sc.obstacles):
        name = OBSTACLE_PREFIX + sc.obstacle_name(i)
        rng = component_rng(seed, f"obstacle/{sc.obstacle_name(i)}")
        cfg = native_obstacles.obstacle_config(ob, rng, sc.scenario.duration_s, mocap_body=name)
        native_obstacles.add_obstacle_plugin(spec, name, cfg)
        bodies.append(name)
    native_obstacles.add_monitor_plugin(spec, native_obstacles.monitor_config(WALL_NAMES, bodies))


def build_world(sc: Scenario, seed: int | None = None) -> World:
    """Compose and compile the scenario's world; ``seed`` (default the scenario's) gives the
    random draws of the native plugins (``physics.fluid = "plugin"``).

    Raises:
        ScenarioError: the scenario's inertias are below the model's rigid-body values
            (added mass cannot be negative).
    """
    native_mode = sc.physics.fluid == "plugin"
    spec = mujoco.MjSpec.from_file(str(POOL_XML))
    spec.option.timestep = sc.physics.timestep_s
    spec.option.integrator = INTEGRATORS[sc.physics.integrator]
    _resize_pool(spec, sc)
    vehicle = mujoco.MjSpec.from_file(str(VEHICLE_XML))
    depth_z = sc.pool.depth_m / 2
    frame = spec.worldbody.add_frame(pos=[0.0, 0.0, depth_z])
    spec.attach(vehicle, frame=frame, prefix=VEHICLE_PREFIX)
    _set_fins(spec, sc)
    _add_obstacles(spec, sc)
    if native_mode:
        _add_plugins(spec, sc, sc.scenario.seed if seed is None else int(seed))
    model = spec.compile()

    split = _added_mass(model, sc)
    ids = {j: model.joint(_name(j)).dofadr[0] for j in ("x", "y", "yaw")}
    model.dof_armature[ids["x"]] = split.a_iso
    model.dof_armature[ids["y"]] = split.a_iso
    model.dof_armature[ids["yaw"]] = split.a66

    obstacle_bodies = [OBSTACLE_PREFIX + sc.obstacle_name(i) for i in range(len(sc.obstacles))]
    fl = model.actuator(_name("fin_left"))
    fins = FinParams(
        gain_n_per_hz=float(fl.gainprm[0]),
        lever_arm_m=float(abs(model.site(_name("fin_left")).pos[1])),
        time_constant_s=float(fl.dynprm[0]),
        max_hz=float(fl.ctrlrange[1]),
    )
    return World(
        model=model,
        split=split,
        fins=fins,
        vehicle_depth_m=depth_z,
        obstacle_mocap_ids=tuple(int(model.body(b).mocapid[0]) for b in obstacle_bodies),
        obstacle_body_ids=tuple(model.body(b).id for b in obstacle_bodies),
        wall_geom_ids=tuple(model.geom(w).id for w in WALL_NAMES),
        fluid_instance=native.fluid_instance(model) if native_mode else None,
        obstacle_instances=tuple(
            native_obstacles.instance_id(model, b, native_obstacles.OBSTACLE_PLUGIN) for b in obstacle_bodies
        )
        if native_mode
        else (),
        monitor_instance=native_obstacles.instance_id(model, "ubvms/monitor", native_obstacles.MONITOR_PLUGIN)
        if native_mode
        else None,
    )


def rigid_body_inertia(model: mujoco.MjModel) -> tuple[float, float, np.ndarray]:
    """Rigid mass (kg), yaw inertia about the hinge (kg m^2) and centre of mass (m, world) of
    the whole vehicle in its default (stowed) configuration."""
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    hull = model.body(_name("hull")).id
    yaw = model.joint(_name("yaw")).dofadr[0]
    full = np.zeros((model.nv, model.nv))
    mujoco.mj_fullM(model, data, full)
    izz = full[yaw, yaw] - model.dof_armature[yaw]
    return float(model.body_subtreemass[hull]), float(izz), data.subtree_com[hull].copy()


@functools.lru_cache(maxsize=1)
def vehicle_rigid_inertia() -> tuple[float, float]:
    """The vehicle model's rigid mass (kg) and yaw inertia (kg m^2), stowed: the least
    ``vehicle.m11``/``m22`` and ``m33`` a scenario may give (the loader checks them)."""
    spec = mujoco.MjSpec()
    spec.attach(
        mujoco.MjSpec.from_file(str(VEHICLE_XML)), frame=spec.worldbody.add_frame(), prefix=VEHICLE_PREFIX
    )
    mass, izz, _ = rigid_body_inertia(spec.compile())
    return mass, izz


def _added_mass(model: mujoco.MjModel, sc: Scenario) -> AddedMassSplit:
    mass, izz, _ = rigid_body_inertia(model)
    check_rigid_inertia(sc, mass, izz)  # as the loader does, for a scenario built in code
    return AddedMassSplit.from_vehicle(sc.vehicle, mass, izz)
