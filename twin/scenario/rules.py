"""The rules over more than one key, checked when a scenario is loaded (no MuJoCo), and the work
a run of an accepted scenario costs at most (:func:`work_estimate`).

The one check that needs the compiled model (the inertias against the model's rigid-body values,
:func:`check_rigid_inertia`) runs when the world is built and in a study's pre-check.
"""

from __future__ import annotations

import math

from twin.scenario.engine import ScenarioError, fail, one_line, shown
from twin.scenario.schema import (
    ARM_RANGES,
    MAX_INERTIA_RATIO,
    MAX_OBSTACLES,
    MAX_RENDERED_HZ,
    MIN_PING_S,
    MIN_SEGMENT_M,
    TIMESERIES_BASE_COLUMNS,
    TIMESERIES_OBSTACLE_COLUMNS,
    PoolConfig,
    Scenario,
)


def _inside_pool(pool: PoolConfig, xy: tuple[float, float], margin: float) -> bool:
    return all(abs(xy[i] - pool.center_m[i]) <= pool.size_m[i] / 2 - margin for i in range(2))


def _check_clocks(sc: Scenario) -> None:
    """Every clock ticks on physics steps: its period must be a whole number of them, whether
    the rate is set or a default (a default that does not fit is refused like a set one)."""
    dt = sc.physics.timestep_s
    cam, son = sc.sensors.camera, sc.sensors.sonar
    periods = [("controller.ts_s", sc.controller.ts_s, sc.controller.ts_s)]
    cam_value = cam.rate_hz if cam.rate_hz is not None else f"unset ({cam.frame_rate_hz:g} Hz for {cam.mode})"
    periods.append(("sensors.camera.rate_hz", cam_value, 1.0 / cam.frame_rate_hz))
    if son.mode == "ideal":
        son_value = son.scan_period_s if son.scan_period_s is not None else "unset (2 s for ideal)"
        periods.append(("sensors.sonar.scan_period_s", son_value, son.ideal_period_s))
    for key, value, period in periods:
        n = period / dt
        if round(n) < 1 or abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise ScenarioError(
                one_line(
                    f"{sc.source}: {key} = {value if isinstance(value, str) else shown(value)}: its "
                    f"period must be a whole number of physics.timestep_s ({dt:g} s)"
                )
            )


def _check_sensors(sc: Scenario) -> None:
    cam = sc.sensors.camera
    if cam.mode == "rendered" and cam.frame_rate_hz > MAX_RENDERED_HZ:
        raise fail(
            sc.source,
            "sensors.camera.rate_hz",
            cam.rate_hz,
            f"a rendered camera takes at most {MAX_RENDERED_HZ:g} Hz (each frame is rendered and "
            "searched for the marker, up to 0.5 s a frame here); the ideal camera takes up to 500",
        )
    if cam.width * 3 != cam.height * 4:
        raise fail(
            sc.source,
            "sensors.camera.width",
            cam.width,
            f"with height {cam.height}: the overhead camera is framed for a 4:3 image (e.g. 1280 x 960)",
        )
    son = sc.sensors.sonar
    if son.mode != "scanning":
        return
    if son.scan_period_s is not None and son.step_deg is not None:
        raise fail(
            sc.source,
            "sensors.sonar.step_deg",
            son.step_deg,
            "set either step_deg or scan_period_s (the step is then derived), not both",
        )
    try:
        son.device()
    except ValueError as exc:
        key = "scan_period_s" if son.scan_period_s is not None else "step_deg"
        value = son.scan_period_s if son.scan_period_s is not None else son.step_deg or 3.6
        raise fail(sc.source, f"sensors.sonar.{key}", value, str(exc).split(": ", 1)[-1]) from None
    ping = son.device().ping_time_s
    if ping < MIN_PING_S:
        raise fail(
            sc.source,
            "sensors.sonar.ping_overhead_s",
            son.ping_overhead_s,
            f"a ping takes {ping * 1e3:.3g} ms (2 range_m / sound_speed_mps + ping_overhead_s); "
            f"at least {MIN_PING_S * 1e3:g} ms, so at most {1 / MIN_PING_S:g} pings a second",
        )


def _check_manipulator(sc: Scenario) -> None:
    prev = None
    for i, entry in enumerate(sc.manipulator.schedule):
        key = f"manipulator.schedule[{i}]"
        joints = entry.joints()
        if not joints:
            raise fail(
                sc.source,
                key,
                {"t_s": entry.t_s},
                "an entry must name at least one of " + ", ".join(ARM_RANGES),
            )
        if prev is not None and not entry.t_s > prev:
            raise fail(
                sc.source,
                f"{key}.t_s",
                entry.t_s,
                f"must be > the previous entry's t_s ({prev:g} s): entries in increasing time order",
            )
        prev = entry.t_s
        for j, value in joints.items():
            lo, hi = ARM_RANGES[j]
            if not lo <= value <= hi:
                unit = "m" if j == "gripper" else "rad"
                raise fail(
                    sc.source,
                    f"{key}.{j}",
                    value,
                    f"must be within the joint's range [{lo:g}, {hi:g}] {unit}",
                )


def _check_controller(sc: Scenario) -> None:
    c, src = sc.controller, sc.source
    if c.nc > c.np:
        raise fail(
            src, "controller.nc", c.nc, f"must be <= controller.np ({c.np}): free moves within the horizon"
        )
    if c.r_th_max_m < c.r_th_m:
        raise fail(src, "controller.r_th_max_m", c.r_th_max_m, f"must be >= controller.r_th_m ({c.r_th_m:g})")


def check_rigid_inertia(sc: Scenario, mass: float, izz: float) -> None:
    """``vehicle.m11``, ``m22`` >= the model's rigid mass ``mass`` (kg) and ``m33`` >= its rigid
    yaw inertia ``izz`` (kg m^2): the inertias include the added mass, which cannot be negative.

    Raises:
        ScenarioError: one line naming the key.
    """
    v = sc.vehicle
    for key, value, rigid, unit in (
        ("m11", v.m11, mass, "kg"),
        ("m22", v.m22, mass, "kg"),
        ("m33", v.m33, izz, "kg m^2"),
    ):
        if value < rigid - 1e-9:
            raise fail(
                sc.source,
                f"vehicle.{key}",
                value,
                f"must be >= the model's rigid-body value {rigid:.6g} {unit} (added mass cannot be negative)",
            )


def _check_vehicle(sc: Scenario) -> None:
    """m11 and m22 within MAX_INERTIA_RATIO of each other (their difference is applied
    explicitly). Their rigid-body bounds need the compiled model: :func:`check_rigid_inertia`,
    when the world is built."""
    v = sc.vehicle
    hi, lo = max(v.m11, v.m22), min(v.m11, v.m22)
    if hi > MAX_INERTIA_RATIO * lo:
        key = "m22" if v.m22 >= v.m11 else "m11"
        raise fail(
            sc.source,
            f"vehicle.{key}",
            hi,
            f"must be <= {MAX_INERTIA_RATIO:g} x the other of m11, m22 ({lo:g} kg): the twin applies their "
            "difference explicitly, which diverges beyond 2x",
        )


def _check_path(sc: Scenario) -> None:
    wps = sc.path.waypoints
    for i in range(1, len(wps)):
        if math.hypot(wps[i][0] - wps[i - 1][0], wps[i][1] - wps[i - 1][1]) < MIN_SEGMENT_M:
            raise fail(
                sc.source,
                f"path.waypoints[{i}]",
                list(wps[i]),
                f"is within {MIN_SEGMENT_M:g} m of the previous waypoint {list(wps[i - 1])}: consecutive "
                "waypoints must differ",
            )


def work_estimate(sc: Scenario) -> dict[str, int]:
    """What a run of ``sc`` costs at most, known before it starts: physics steps, control cycles
    (NMPC solves), NMPC decision variables per solve, camera frames (and how many of them are
    rendered offscreen and searched for the marker), sonar pings, sonar rays (ray casts),
    time-series values (rows x columns, 8 bytes each in memory) and recorded frames."""
    dur, dt = sc.scenario.duration_s, sc.physics.timestep_s
    c, son = sc.controller, sc.sensors.sonar
    if son.mode == "scanning":
        dev = son.device()
        pings = math.ceil(dur / dev.ping_time_s)
        rays = pings * son.rays_h * son.rays_v
    else:
        pings = math.ceil(dur / son.ideal_period_s)
        rays = 0
    cycles = math.floor(dur / c.ts_s) + 1
    columns = TIMESERIES_BASE_COLUMNS + TIMESERIES_OBSTACLE_COLUMNS * len(sc.obstacles)
    return {
        "physics_steps": round(dur / dt),
        "control_cycles": cycles,
        "nmpc_variables": c.np * 6 + c.nc * 2,
        "camera_frames": math.floor(dur * sc.sensors.camera.frame_rate_hz) + 1,
        "rendered_frames": (
            math.floor(dur * sc.sensors.camera.frame_rate_hz) + 1
            if sc.sensors.camera.mode == "rendered"
            else 0
        ),
        "sonar_pings": pings,
        "sonar_rays": rays,
        "timeseries_values": cycles * columns,
        "recorded_frames": math.floor(dur * sc.recording.camera_rate_hz) + 1,
    }


def _check_faults(sc: Scenario) -> None:
    f, src = sc.faults, sc.source
    windows = (
        ("camera.blackout_window_s", f.camera.blackout_window_s),
        ("camera.occlusion_window_s", f.camera.occlusion_window_s),
        ("sonar.stuck_window_s", f.sonar.stuck_window_s),
        ("water.current_step_window_s", f.water.current_step_window_s),
        ("solver.max_iter_window_s", f.solver.max_iter_window_s),
    )
    for key, w in windows:
        if w is not None and not w[1] > w[0]:
            raise fail(src, f"faults.{key}", list(w), "must be [from, until] with until > from (s)")
    if f.camera.occlusion_fraction > 0.0 and sc.sensors.camera.mode != "rendered":
        raise fail(
            src,
            "faults.camera.occlusion_fraction",
            f.camera.occlusion_fraction,
            'needs sensors.camera.mode = "rendered": the ideal camera has no image to occlude',
        )
    sector = f.sonar.blind_sector_deg
    if sector is not None and sector[0] == sector[1]:
        raise fail(src, "faults.sonar.blind_sector_deg", list(sector), "from and to must differ (deg)")
    if f.solver.slow_probability > 0.0 and not f.solver.slow_solve_s > sc.controller.ts_s:
        raise fail(
            src,
            "faults.solver.slow_solve_s",
            f.solver.slow_solve_s,
            f"must exceed controller.ts_s ({sc.controller.ts_s:g} s): a slow solve misses its deadline",
        )


def check_rules(sc: Scenario) -> None:
    """Checks that involve more than one key."""
    src, pool = sc.source, sc.pool
    if len(sc.obstacles) > MAX_OBSTACLES:
        raise fail(src, "obstacles", f"[{len(sc.obstacles)} tables]", f"at most {MAX_OBSTACLES} obstacles")
    _check_clocks(sc)
    _check_sensors(sc)
    _check_manipulator(sc)
    _check_controller(sc)
    _check_faults(sc)
    _check_path(sc)
    _check_vehicle(sc)
    start = sc.vehicle.initial_state[:2]
    if not _inside_pool(pool, start, sc.vehicle.radius_m):
        raise fail(
            src,
            "vehicle.initial_state",
            list(sc.vehicle.initial_state),
            "the start must lie inside the pool [pool]",
        )
    for i, wp in enumerate(sc.path.waypoints):
        if not _inside_pool(pool, wp, 0.0):
            raise fail(src, f"path.waypoints[{i}]", list(wp), "waypoints must lie inside the pool [pool]")
    names = set()
    for i, ob in enumerate(sc.obstacles):
        if not _inside_pool(pool, ob.position_m, ob.radius_m):
            raise fail(
                src,
                f"obstacles.{i}.position_m",
                list(ob.position_m),
                "obstacles must start inside the pool [pool]",
            )
        if ob.safety_radius_m < ob.radius_m:
            raise fail(
                src,
                f"obstacles.{i}.safety_radius_m",
                ob.safety_radius_m,
                f"must be >= radius_m ({ob.radius_m:g})",
            )
        if ob.shape == "sphere" and ob.radius_m > pool.depth_m / 2:
            raise fail(
                src,
                f"obstacles.{i}.radius_m",
                ob.radius_m,
                "a sphere must fit under the surface at half depth",
            )
        name = sc.obstacle_name(i)
        if name in names:
            raise fail(src, f"obstacles.{i}.name", name, "obstacle names must be unique")
        names.add(name)
