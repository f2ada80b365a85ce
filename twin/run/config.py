"""The scenario resolved for the vehicle's software: :func:`autopilot_config` turns a scenario's
``[controller]`` section (and the sonar's association settings) into the autopilot's
:class:`~controllers.autopilot.AutopilotConfig`. It imports no MuJoCo: the vehicle's computer
reads its settings without the simulator (the plant's fin values come from the model file
itself, twin.scenario.model_file).
"""

from __future__ import annotations

from controllers.allocation import FinMap
from controllers.autopilot import AutopilotConfig
from controllers.eso import EsoGains
from controllers.model import ModelParams
from controllers.nmpc import NmpcConfig
from controllers.tracking import TrackingConfig
from twin.scenario import Scenario
from twin.scenario.model_file import plant_fins

# A real sonar may report objects that are not obstacles; the NMPC gets this many spare slots.
SPARE_OBSTACLE_SLOTS = 1


def controller_model(sc: Scenario) -> ModelParams:
    """The NMPC/ESO model: the controller section's values, the plant's where unset."""
    c, v = sc.controller, sc.vehicle
    return ModelParams(
        *(
            getattr(c, k) if getattr(c, k) is not None else getattr(v, k)
            for k in ("m11", "m22", "m33", "d11", "d22", "d33")
        )
    )


def control_steps(sc: Scenario) -> int:
    """Physics steps in one control period Ts (at least one)."""
    return max(1, round(sc.controller.ts_s / sc.physics.timestep_s))


def pool_walls(sc: Scenario) -> tuple[float, float, float, float]:
    """The pool's inner faces [x_min, x_max, y_min, y_max] (m, world): known to the vehicle, as
    the scanning sonar's wall mask knows them."""
    (lx, ly), (cx, cy) = sc.pool.size_m, sc.pool.center_m
    return (cx - lx / 2, cx + lx / 2, cy - ly / 2, cy + ly / 2)


def obstacle_slots(sc: Scenario) -> int:
    """How many tracks the NMPC takes: one per obstacle, and a spare with the scanning sonar."""
    if sc.sensors.sonar.mode == "scanning":
        return max(1, len(sc.obstacles) + SPARE_OBSTACLE_SLOTS)
    return max(1, len(sc.obstacles))


def autopilot_config(sc: Scenario) -> AutopilotConfig:
    """The scenario's ``[controller]`` section (and the sonar's association settings) resolved
    for the autopilot: model and fin values left unset are the plant's."""
    c, dt = sc.controller, sc.physics.timestep_s
    plant = plant_fins(sc.vehicle)
    fins = FinMap(
        c.fin_gain_n_per_hz or plant.gain_n_per_hz,
        c.fin_lever_arm_m or plant.lever_arm_m,
        plant.max_hz,
    )
    gains = (
        EsoGains.printed(lam=c.eso_lambda)
        if c.eso_gains == "printed"
        else EsoGains.bandwidth(*c.eso_bandwidth_rad_s, lam=c.eso_lambda)
    )
    son = sc.sensors.sonar
    scanning = son.mode == "scanning"
    slots = obstacle_slots(sc)
    ts = control_steps(sc) * dt  # the loop's Ts, a whole number of physics steps
    return AutopilotConfig(
        model=controller_model(sc),
        fins=fins,
        eso_gains=gains,
        tracking=TrackingConfig(
            accel_std=c.kf_accel_std,
            meas_std_m=c.kf_meas_std_m,
            r_th_m=c.r_th_m,
            growth=c.r_th_growth,
            r_th_max_m=c.r_th_max_m,
            maneuver_nis=c.kf_maneuver_nis,
            radius_rule=c.r_th_rule,
            radius_sigma=c.r_th_sigma,
            init_velocity_std=c.kf_start_velocity_std,
            reach_speed_mps=c.r_th_reach_speed_mps,
            start_gap_period_s=ts if c.kf_start_gap_noise == "filter" else None,
        ),
        nmpc=NmpcConfig(
            ts_s=ts,
            horizon=c.np,
            moves=c.nc,
            qx=c.qx,
            qu=c.qu,
            q_c=c.q_c,
            q_cp=c.q_cp,
            k=c.k,
            solver=c.solver,
            max_obstacles=slots,
            q_wall=c.q_wall,
            wall_distance_m=c.wall_distance_m,
            wall_k=c.wall_k,
            walls=pool_walls(sc),
        ),
        use_eso=c.use_eso,
        use_prior=c.use_prior,
        reference_lead_m=c.reference_lead_m,
        gate_m=son.gate_m,
        gate_sigma=son.gate_sigma,
        # A scanning sonar's tracks not seen for track_timeout_scans scans are dropped; the ideal
        # sonar's are kept (an obstacle out of range keeps its growing r_th).
        track_timeout_s=son.track_timeout_scans * son.device().scan_period_s if scanning else None,
        obstacle_slots=slots,
        max_failed_solves=c.max_failed_solves,
        pose_timeout_s=c.pose_timeout_s,
        enforce_wall_deadline=c.enforce_wall_deadline,
        degraded_mode=c.degraded_mode,
    )
