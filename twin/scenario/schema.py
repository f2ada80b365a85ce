"""Scenario files: TOML in, frozen typed dataclasses out.

A scenario is one TOML file with the sections below (each optional except
``[scenario]``; every key has a default, documented on its field). Unknown
sections or keys, wrong types and out-of-range values raise
:class:`ScenarioError`, whose one-line message names the file, the key, the
value and what is allowed. Every number has a bounded range and the rules over
several keys are checked at load time, so the work of an accepted run is known
before it starts (:func:`work_estimate`); :func:`settings_table` lists them all.

Overrides use dotted keys, ``section.key=value`` (and ``obstacles.N.key`` for
the N-th obstacle, counting from 0). A string value is read as a TOML value
(``3``, ``1.5``, ``true``, ``[1, 2]``, ``"text"``, ``[{t_s = 2.0, elbow = -1.0}]``); if that
fails it is taken as a bare string.
"""

from __future__ import annotations

import dataclasses
import math
import os
import re
import stat
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import TYPE_CHECKING, Any

if TYPE_CHECKING:
    from sensors.sonar import SonarParams

__all__ = [
    "ARM_RANGES",
    "ArmTarget",
    "CurrentConfig",
    "DisturbanceConfig",
    "ManipulatorConfig",
    "ObstacleConfig",
    "PathConfig",
    "PhysicsConfig",
    "PoolConfig",
    "Scenario",
    "ScenarioError",
    "ScenarioMeta",
    "VehicleConfig",
    "load_scenario",
]


class ScenarioError(ValueError):
    """A scenario file or override is invalid. The message is one line."""


Bound = float | tuple[float, ...] | None


def _f(
    default: Any,
    doc: str,
    *,
    ge: Bound = None,
    gt: Bound = None,
    le: Bound = None,
    choices: tuple[str, ...] | None = None,
    min_len: int | None = None,
    max_len: int | None = None,
    pattern: str | None = None,
    allow_inf: bool = False,
) -> Any:
    """A dataclass field with its documentation and allowed range.

    ``ge``, ``gt`` and ``le`` bound every number of the value; a tuple gives one bound per
    element of a fixed-length array. ``max_len`` bounds an array's entries or a string's
    characters; ``pattern`` is a regular expression a string must match in full.
    """
    meta = {
        "doc": doc,
        "ge": ge,
        "gt": gt,
        "le": le,
        "choices": choices,
        "min_len": min_len,
        "max_len": max_len,
        "pattern": pattern,
        "allow_inf": allow_inf,
    }
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for defaults")
    return field(default=default, metadata=meta)


# Names that become file or entity paths (runs/<scenario name>, obstacles/<name>): letters,
# digits, '.', '_' and '-', starting with a letter or digit, so none can climb out of runs/ or
# hide as a dot file.
SAFE_NAME = r"[A-Za-z0-9][A-Za-z0-9._-]{0,63}"
SEED_MAX = 2**32 - 1
MAX_DURATION_S = 3600.0
MAX_OBSTACLES = 10
# max(m11, m22) / min(m11, m22): the anisotropic added mass is applied explicitly from the last
# step's acceleration, which diverges at any time step beyond 2 (measured: 1.91 stable, 2.09 not).
MAX_INERTIA_RATIO = 1.9
MIN_SEGMENT_M = 0.01  # consecutive waypoints closer than this make a zero-length path segment
MAX_RENDERED_HZ = 60.0  # a real overhead camera's rate at most; every frame is rendered
MIN_PING_S = 0.001  # a scanning sonar pings at most 1000 times a simulated second
# timeseries_columns (twin/loop.py): 30 base + 5 arm columns, 10 per obstacle (tests check this).
_TIMESERIES_BASE_COLUMNS = 35
_TIMESERIES_OBSTACLE_COLUMNS = 10


@dataclass(frozen=True)
class ScenarioMeta:
    """``[scenario]``: what the run is."""

    name: str = _f(
        "unnamed",
        "short name, used in outputs (runs/<name>): 1-64 of A-Z a-z 0-9 . _ -, not starting with . _ -",
        pattern=SAFE_NAME,
    )
    description: str = _f("", "free text, at most 4096 characters", max_len=4096)
    seed: int = _f(0, "the one seed; every noisy component gets its own generator from it", ge=0, le=SEED_MAX)
    duration_s: float = _f(120.0, "simulated time limit of a run (s)", gt=0.0, le=MAX_DURATION_S)


@dataclass(frozen=True)
class PhysicsConfig:
    """``[physics]``: the time step, the integrator and where the fluid forces are computed."""

    timestep_s: float = _f(0.002, "MuJoCo time step (s)", ge=0.0005, le=0.01)
    integrator: str = _f(
        "euler",
        "MuJoCo integrator: euler (fast; exact to < 1 mm for the stowed arm) or rk4 (2.5x slower; "
        "also conserves momentum while the arm moves fast)",
        choices=("euler", "rk4"),
    )
    fluid: str = _f(
        "plugin",
        "where the fluid forces and obstacle motion are computed: plugin (the native MuJoCo plugins, "
        "physics in chunks between events) or python (the reference: twin/fluid.py and "
        "twin/obstacles.py after every physics step)",
        choices=("plugin", "python"),
    )


@dataclass(frozen=True)
class PoolConfig:
    """``[pool]``: the tank the vehicle swims in (world frame, z up, floor at z = 0)."""

    size_m: tuple[float, float] = _f(
        (14.0, 10.0), "inner length along x and width along y (m)", gt=1.5, le=100.0
    )
    center_m: tuple[float, float] = _f((3.5, 3.8), "centre of the floor (m)", ge=-1000.0, le=1000.0)
    depth_m: float = _f(2.0, "water depth (m); the vehicle swims at half depth", ge=1.0, le=20.0)


@dataclass(frozen=True)
class VehicleConfig:
    """``[vehicle]``: the plant. Defaults are the paper's (PAPER.md sections 1-2, SI units)."""

    m11: float = _f(
        57.5,
        "surge inertia incl. added mass (kg); 55 vehicle + 2.5 arm; at least the model's rigid mass",
        gt=0.0,
        le=1000.0,
    )
    m22: float = _f(
        61.3, "sway inertia incl. added mass (kg); at least the model's rigid mass", gt=0.0, le=1000.0
    )
    m33: float = _f(
        1.15,
        "yaw inertia incl. added inertia (kg m^2); at least the model's rigid inertia",
        gt=0.0,
        le=100.0,
    )
    d11: float = _f(53.0, "linear surge damping (N s/m)", ge=0.0, le=1000.0)
    d22: float = _f(58.0, "linear sway damping (N s/m)", ge=0.0, le=1000.0)
    d33: float = _f(3.1, "linear yaw damping (N m s/rad)", ge=0.0, le=100.0)
    radius_m: float = _f(0.3, "radius for collision checks (m), paper section 4.1", gt=0.0, le=2.0)
    initial_state: tuple[float, float, float, float, float, float] = _f(
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        "[x m, y m, psi rad, u m/s, v m/s, r rad/s] at reset; x, y inside the pool, |psi| <= 100, "
        "|u|, |v| <= 2, |r| <= 2",
        ge=(-1000.0, -1000.0, -100.0, -2.0, -2.0, -2.0),
        le=(1000.0, 1000.0, 100.0, 2.0, 2.0, 2.0),
    )
    fin_gain_n_per_hz: float | None = _f(
        None, "thrust per fin per Hz (N/Hz); unset = the model file's", gt=0.0, le=100.0
    )
    fin_lever_arm_m: float | None = _f(
        None, "effective lateral offset of fin thrust (m); unset = the model file's", gt=0.0, le=2.0
    )
    fin_time_constant_s: float | None = _f(
        None, "first-order thrust build-up lag (s); unset = the model file's", ge=0.001, le=10.0
    )
    fin_max_hz: float | None = _f(
        None, "fin frequency limit (Hz); unset = the model file's", gt=0.0, le=100.0
    )


@dataclass(frozen=True)
class CurrentConfig:
    """``[current]``: uniform water current in the world frame.

    v_c(t) = velocity_mps + amplitude_mps * sin(2 pi t / period_s).
    """

    velocity_mps: tuple[float, float] = _f((0.0, 0.0), "mean current (m/s, world x and y)", ge=-2.0, le=2.0)
    amplitude_mps: tuple[float, float] = _f((0.0, 0.0), "amplitude of its oscillation (m/s)", ge=-2.0, le=2.0)
    period_s: float = _f(120.0, "period of the oscillation (s)", ge=1.0, le=1e5)


@dataclass(frozen=True)
class DisturbanceConfig:
    """``[disturbance]``: tau_d(t) in the body frame (N, N, N m), PAPER.md section 2.

    tau_d = amplitude * sin(frequency * t + phase) + band-limited random part.
    """

    enabled: bool = _f(True, "switch the whole disturbance on or off")
    amplitude: tuple[float, float, float] = _f(
        (0.5, 0.4, 0.3), "sinusoid amplitudes (N, N, N m): the paper's", ge=-100.0, le=100.0
    )
    frequency_rad_s: tuple[float, float, float] = _f(
        (0.075, 0.075, 0.09), "sinusoid angular frequencies (rad/s): the paper's", ge=0.0, le=100.0
    )
    phase_rad: tuple[float, float, float] = _f((0.0, 0.0, 0.0), "sinusoid phases (rad)", ge=-100.0, le=100.0)
    random_std: tuple[float, float, float] = _f(
        (0.0, 0.0, 0.0), "std of the band-limited random part (N, N, N m)", ge=0.0, le=100.0
    )
    random_bandwidth_hz: float = _f(0.1, "upper frequency of the random part (Hz)", gt=0.0, le=10.0)


@dataclass(frozen=True)
class PathConfig:
    """``[path]``: the planner's waypoints (world frame)."""

    waypoints: tuple[tuple[float, float], ...] = _f(
        ((0.0, 0.0), (2.0, 0.0)),
        "2 to 1000 [x, y] points (m) inside the pool, consecutive points at least 0.01 m apart",
        ge=-1000.0,
        le=1000.0,
        min_len=2,
        max_len=1000,
    )
    desired_speed_mps: float = _f(0.2, "desired surge speed along the path (m/s)", gt=0.0, le=2.0)
    goal_tolerance_m: float = _f(
        0.3, "distance to the path's end that counts as reached (m)", gt=0.0, le=10.0
    )


@dataclass(frozen=True)
class ObstacleConfig:
    """``[[obstacles]]``: a kinematically moved obstacle (PAPER.md sections 5 and 7); at most
    10 of them.

    Once active, it moves at velocity_mps + w, w ~ N(0, noise_std_mps^2) per axis,
    redrawn every noise_interval_s.
    """

    name: str = _f(
        "",
        "optional name (1-64 of A-Z a-z 0-9 . _ -, not starting with . _ -); default obstacle_N",
        pattern=f"(?:{SAFE_NAME})?",
    )
    shape: str = _f("sphere", "geometry", choices=("sphere", "cylinder"))
    position_m: tuple[float, float] = _f(
        (0.0, 0.0), "start position (m, world x and y), inside the pool", ge=-1000.0, le=1000.0
    )
    radius_m: float = _f(0.2, "physical radius (m)", gt=0.0, le=2.0)
    safety_radius_m: float = _f(
        0.5, "expanded radius for safety checks (m), paper: 0.5; >= radius_m", gt=0.0, le=5.0
    )
    velocity_mps: tuple[float, float] = _f((0.0, 0.0), "mean velocity once active (m/s)", ge=-2.0, le=2.0)
    noise_std_mps: float = _f(0.02, "std of the velocity noise per axis (m/s)", ge=0.0, le=1.0)
    noise_interval_s: float = _f(
        1.0, "how often the velocity noise is redrawn (s)", ge=0.01, le=MAX_DURATION_S
    )
    activation_distance_m: float = _f(
        3.0,
        "starts moving when the vehicle centre comes this close (m); inf = from t = 0",
        gt=0.0,
        le=100.0,
        allow_inf=True,
    )


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: the paper's stack (PAPER.md sections 3-6). Model and fin values left
    unset are the plant's, so a model mismatch is always a deliberate setting."""

    use_eso: bool = _f(
        True, "feed ESO velocities and disturbances to the NMPC (off: differentiated pose, no d)"
    )
    use_prior: bool = _f(True, "predict obstacles over the horizon with the KF velocity (off: hold them)")
    solver: str = _f(
        "ipopt",
        "NMPC solver (controllers/nmpc.py), all giving IPOPT's input to ~1e-6: ipopt (the paper's, "
        "the reference); sqp (CasADi sqpmethod + qrqp, in-process, ~2x faster); sqp_codegen (the "
        "same generated as C, compiled once per problem structure and cached in $UBVMS_CACHE_DIR "
        "or ~/.cache/ubvms-twin, ~15x faster at Nc = 1, ~8x at Nc = 5; needs a C compiler the "
        "first time). At Nc = 25 none is faster than ipopt",
        choices=("ipopt", "sqp", "sqp_codegen"),
    )
    ts_s: float = _f(0.2, "control period Ts (s)", ge=0.01, le=2.0)
    np: int = _f(25, "prediction horizon Np (stages)", ge=1, le=200)
    nc: int = _f(1, "free input moves Nc (1 = the paper's move blocking)", ge=1, le=200)
    qx: tuple[float, float, float, float, float, float] = _f(
        (55.0, 55.0, 5.0, 1.0, 800.0, 5.0), "state error weights [x, y, psi, u, v, r]", ge=0.0, le=1e6
    )
    qu: tuple[float, float] = _f((10.0, 25.0), "input increment weights [f_u, f_r]", ge=0.0, le=1e6)
    q_c: float = _f(300.0, "collision weight at the obstacle's current estimate, per stage", ge=0.0, le=1e6)
    q_cp: float = _f(300.0, "collision weight at its predicted position, per stage", ge=0.0, le=1e6)
    k: float = _f(10.0, "logistic sharpness of the collision cost (1/m)", gt=0.0, le=1000.0)
    r_th_m: float = _f(1.0, "base safety radius r_th (m)", gt=0.0, le=10.0)
    r_th_growth: float = _f(10.0, "r_th,i = r_th + growth * delta_i (paper: 10)", ge=0.0, le=1000.0)
    r_th_max_m: float = _f(
        math.inf,
        "upper bound of r_th,i (m); inf = the paper's unbounded growth",
        allow_inf=True,
        gt=0.0,
        le=100.0,
    )
    q_wall: float = _f(
        0.0,
        "weight of each pool wall's logistic cost, per stage, on the distance from the vehicle's "
        "centre to the wall (not the paper's: 0 = its NMPC, which knows no walls)",
        ge=0.0,
        le=1e6,
    )
    wall_distance_m: float = _f(
        0.8,
        "distance from the vehicle's centre to a wall where its cost is q_wall / 2 (m; the hull's "
        "corner is 0.59 m from the centre)",
        gt=0.0,
        le=10.0,
    )
    wall_k: float = _f(20.0, "logistic sharpness of the wall cost (1/m)", gt=0.0, le=1000.0)
    r_th_rule: str = _f(
        "paper",
        "how r_th,i grows with a track's position variance delta_i (m^2): paper, r_th + r_th_growth "
        "* delta_i; sigma, r_th + r_th_sigma * sqrt(delta_i) (that many standard deviations, m)",
        choices=("paper", "sigma"),
    )
    r_th_sigma: float = _f(2.0, "standard deviations added to r_th for r_th_rule = sigma", ge=0.0, le=20.0)
    r_th_reach_speed_mps: float = _f(
        0.0,
        "r_th,i grows at least by this speed x the time since the track's last measurement (m/s; "
        "an obstacle that may start moving unseen; 0 = the paper's, off)",
        ge=0.0,
        le=10.0,
    )
    kf_start_gap_noise: str = _f(
        "held",
        "the two-scan start's velocity variance for the change over the gap dt: held, (kf_accel_std "
        "dt / 2)^2 (an acceleration held over the half gap); filter, kf_accel_std^2 Ts dt / 2 (the "
        "filter's own white acceleration, predicted every Ts)",
        choices=("held", "filter"),
    )
    kf_start_velocity_std: float = _f(
        0.2, "velocity std of a new track until its second look starts its velocity (m/s)", gt=0.0, le=10.0
    )
    reference_lead_m: float = _f(
        0.0,
        "how far the horizon reference may run ahead of the closest path point (m); 0 = the paper's "
        "closest-point target, which never passes a static obstacle on the path (set e.g. 2.0 then; "
        "it makes the vehicle cut corners)",
        ge=0.0,
        le=20.0,
    )
    eso_gains: str = _f(
        "bandwidth", "ESO gains: printed (the paper's l1..l9) or bandwidth", choices=("printed", "bandwidth")
    )
    eso_bandwidth_rad_s: tuple[float, float, float] = _f(
        (1.2, 0.8, 0.8),
        "ESO bandwidths [yaw, surge, sway] (rad/s) for eso_gains = bandwidth",
        gt=0.0,
        le=20.0,
    )
    eso_lambda: float = _f(1.0, "tanh slope lambda of the ESOs", gt=0.0, le=100.0)
    kf_accel_std: float = _f(0.05, "KF white-acceleration process noise (m/s^2)", gt=0.0, le=10.0)
    kf_meas_std_m: float = _f(0.05, "KF position measurement noise (m)", gt=0.0, le=10.0)
    kf_maneuver_nis: float | None = _f(
        None,
        "restart a track from its last two measurements when a measurement's normalised innovation "
        "squared exceeds this (13.8 = chi-square 99.9 %, 2 dof); unset = off",
        gt=0.0,
        le=1e6,
    )
    m11: float | None = _f(None, "model surge inertia (kg); unset = the plant's", gt=0.0, le=1000.0)
    m22: float | None = _f(None, "model sway inertia (kg); unset = the plant's", gt=0.0, le=1000.0)
    m33: float | None = _f(None, "model yaw inertia (kg m^2); unset = the plant's", gt=0.0, le=100.0)
    d11: float | None = _f(None, "model surge damping (N s/m); unset = the plant's", ge=0.0, le=1000.0)
    d22: float | None = _f(None, "model sway damping (N s/m); unset = the plant's", ge=0.0, le=1000.0)
    d33: float | None = _f(None, "model yaw damping (N m s/rad); unset = the plant's", ge=0.0, le=100.0)
    fin_gain_n_per_hz: float | None = _f(
        None, "believed fin gain (N/Hz); unset = the plant's", gt=0.0, le=100.0
    )
    fin_lever_arm_m: float | None = _f(
        None, "believed fin lever arm (m); unset = the plant's", gt=0.0, le=2.0
    )
    max_failed_solves: int = _f(
        5,
        "failed or late NMPC solves in a row (each applies the previous plan's next input) after "
        "which the fins stop until a solve succeeds in time",
        ge=1,
        le=10000,
    )
    pose_timeout_s: float = _f(
        1.0,
        "the fins stop while the last pose is older than this (s); the ESO coasts before",
        gt=0.0,
        le=3600.0,
    )
    enforce_wall_deadline: bool = _f(
        False,
        "also take a solve whose measured wall time exceeds Ts as late (this machine's timing, so "
        "runs are no longer repeatable); off: every solve is timed and overruns only counted",
    )


@dataclass(frozen=True)
class CameraConfig:
    """``[sensors.camera]``: the overhead pose camera. ``ideal`` reports the true pose plus
    Gaussian noise; ``rendered`` renders the pool's overhead camera offscreen and measures the
    pose from the vehicle's ArUco marker in the image (sensors/camera.py)."""

    mode: str = _f(
        "ideal",
        "ideal: truth + Gaussian noise; rendered: MuJoCo frames + ArUco",
        choices=("ideal", "rendered"),
    )
    rate_hz: float | None = _f(None, "frame rate (Hz); unset: 50 ideal, 10 rendered", ge=1.0, le=500.0)
    latency_s: float | None = _f(
        None, "capture to delivery (s); unset: 0 ideal, 0.05 rendered", ge=0.0, le=1.0
    )
    noise_std: tuple[float, float, float] = _f(
        (0.002, 0.002, 0.0035), "ideal: pose noise std [x m, y m, psi rad]", ge=0.0, le=1.0
    )
    width: int = _f(
        1280, "rendered: image width (px), 4:3 with height, 640 to the offscreen 1280", ge=640, le=1280
    )
    height: int = _f(960, "rendered: image height (px), 480 to the offscreen 960", ge=480, le=960)
    image_noise_std: float = _f(2.0, "rendered: Gaussian pixel noise (8-bit grey levels)", ge=0.0, le=60.0)
    blur_sigma_px: float = _f(0.0, "rendered: Gaussian optical blur sigma (px); 0 = sharp", ge=0.0, le=10.0)
    roi_px: int = _f(
        128, "rendered: least side of the tracking window (px); 0 = always the full frame", ge=0, le=1280
    )

    @property
    def frame_rate_hz(self) -> float:
        """The frame rate in effect (Hz)."""
        return self.rate_hz if self.rate_hz is not None else (50.0 if self.mode == "ideal" else 10.0)

    @property
    def delay_s(self) -> float:
        """The latency in effect (s)."""
        return self.latency_s if self.latency_s is not None else (0.0 if self.mode == "ideal" else 0.05)


@dataclass(frozen=True)
class SonarConfig:
    """``[sensors.sonar]``: the obstacle sonar. ``ideal`` reports every obstacle within range
    (true position + noise) once per scan period; ``scanning`` is a mechanically scanning imaging
    sonar (Ping360 / Micron-like, sensors/sonar.py) whose scan period follows from range, step and
    sector; set either ``step_deg`` or ``scan_period_s`` (the step is then derived)."""

    mode: str = _f(
        "ideal", "ideal: truth + noise per scan; scanning: ray-cast pings", choices=("ideal", "scanning")
    )
    scan_period_s: float | None = _f(
        None,
        "time per scan (s); unset: 2 ideal, derived from the step when scanning",
        ge=0.05,
        le=600.0,
    )
    range_m: float | None = _f(None, "maximum range (m); unset: 8 ideal, 4 scanning", ge=0.5, le=50.0)
    noise_std_m: float = _f(0.05, "ideal: position noise std per axis (m)", ge=0.0, le=5.0)
    step_deg: float | None = _f(
        None, "scanning: head step per ping (deg); unset: 3.6 (4 grad)", ge=0.1, le=10.0
    )
    sector_deg: float = _f(
        360.0, "scanning: sector centred on the bow (deg); 360 = full turns", gt=0.0, le=360.0
    )
    beam_h_deg: float = _f(2.0, "scanning: horizontal beam width (deg)", gt=0.0, le=30.0)
    beam_v_deg: float = _f(25.0, "scanning: vertical beam width (deg)", gt=0.0, le=90.0)
    rays_h: int = _f(3, "scanning: rays across the beam horizontally", ge=1, le=50)
    rays_v: int = _f(7, "scanning: rays across the beam vertically", ge=1, le=50)
    sound_speed_mps: float = _f(1500.0, "scanning: speed of sound (m/s)", ge=1300.0, le=1700.0)
    ping_overhead_s: float = _f(
        0.0223, "scanning: per-ping overhead (s); Ping360: 10 s per turn at 1 grad, 2 m", ge=0.0, le=1.0
    )
    bin_m: float = _f(0.025, "scanning: range bin (m)", ge=0.001, le=1.0)
    range_noise_std_m: float = _f(0.01, "scanning: additive range noise std (m)", ge=0.0, le=1.0)
    range_noise_frac: float = _f(0.005, "scanning: multiplicative range noise std (fraction)", ge=0.0, le=0.5)
    wall_margin_m: float = _f(
        0.35, "scanning: echoes this close to the pool's walls are walls (m)", ge=0.0, le=5.0
    )
    cluster_eps_m: float = _f(0.3, "scanning: echoes closer than this form one object (m)", gt=0.0, le=5.0)
    min_returns: int = _f(2, "scanning: echoes an object needs to be reported", ge=1, le=1000)
    delivery: str = _f(
        "scan",
        "scanning: when the detector reports an object: scan, all at the end of each scan; object, "
        "each as soon as the beam has passed it (two beam widths with no echo from it)",
        choices=("scan", "object"),
    )
    gate_m: float = _f(
        1.0, "scanning: a detection farther than this from every track starts a new one (m)", gt=0.0, le=20.0
    )
    gate_sigma: float = _f(
        0.0,
        "scanning: the gate grows by this many of the track's position standard deviations (0: gate_m alone)",
        ge=0.0,
        le=20.0,
    )
    track_timeout_scans: float = _f(
        3.0, "scanning: a track not seen for this many scan periods is dropped", gt=0.0, le=1000.0
    )

    @property
    def ideal_period_s(self) -> float:
        """The ideal sonar's delivery period (s)."""
        return self.scan_period_s if self.scan_period_s is not None else 2.0

    @property
    def max_range_m(self) -> float:
        """The range in effect (m)."""
        return self.range_m if self.range_m is not None else (8.0 if self.mode == "ideal" else 4.0)

    def device(self) -> SonarParams:
        """The scanning sonar's device parameters: the step as set, or derived from
        ``scan_period_s``, or 3.6 deg.

        Raises:
            ValueError: the settings give no whole number of steps per sector, or the wanted
                scan period needs a step the head cannot make.
        """
        from sensors.sonar import SonarParams  # the device model lives with the sensor

        kw = dict(
            range_m=self.max_range_m,
            sector_deg=self.sector_deg,
            beam_h_deg=self.beam_h_deg,
            beam_v_deg=self.beam_v_deg,
            rays_h=self.rays_h,
            rays_v=self.rays_v,
            sound_speed_mps=self.sound_speed_mps,
            ping_overhead_s=self.ping_overhead_s,
            bin_m=self.bin_m,
            range_noise_std_m=self.range_noise_std_m,
            range_noise_frac=self.range_noise_frac,
        )
        if self.scan_period_s is not None:
            return SonarParams.with_scan_period(self.scan_period_s, **kw)
        return SonarParams(step_deg=self.step_deg if self.step_deg is not None else 3.6, **kw)


@dataclass(frozen=True)
class SensorsConfig:
    """``[sensors]``: what the controller is told."""

    camera: CameraConfig = field(default_factory=CameraConfig)
    sonar: SonarConfig = field(default_factory=SonarConfig)


Window = tuple[float, float]  # [from s, until s] of simulated time; until may be inf


@dataclass(frozen=True)
class CameraFaults:
    """``[faults.camera]``: what the overhead camera's link and view throw at the vehicle. Each
    draw comes from its own generator split from the seed (twin/faults.py)."""

    drop_probability: float = _f(0.0, "each frame is lost on the link with this probability", ge=0.0, le=1.0)
    latency_spike_probability: float = _f(
        0.0, "each frame arrives latency_spike_s late with this probability (out of order)", ge=0.0, le=1.0
    )
    latency_spike_s: float = _f(0.5, "the extra delay of a late frame (s)", gt=0.0, le=60.0)
    blackout_window_s: tuple[float, float] | None = _f(
        None,
        "[from, until] (s): no frame arrives in this window; unset = none",
        ge=0.0,
        le=MAX_DURATION_S,
        allow_inf=True,
    )
    occlusion_fraction: float = _f(
        0.0,
        "rendered camera only: this fraction of the marker's side covered from its stern edge by a "
        "strip of the floor's grey (a cable, the arm) in every frame of occlusion_window_s",
        ge=0.0,
        le=1.0,
    )
    occlusion_window_s: tuple[float, float] | None = _f(
        None,
        "[from, until] (s) of the occlusion; unset = the whole run",
        ge=0.0,
        le=MAX_DURATION_S,
        allow_inf=True,
    )


@dataclass(frozen=True)
class SonarFaults:
    """``[faults.sonar]``: what the sonar's head, link and the water throw at the vehicle."""

    miss_probability: float = _f(
        0.0, "each scan is lost whole (no echo of it arrives) with this probability", ge=0.0, le=1.0
    )
    clutter_per_scan: float = _f(
        0.0,
        "false returns per scan (Poisson mean), each an echo at a random bearing and a range "
        "uniform in [0.3 m, range]",
        ge=0.0,
        le=100.0,
    )
    blind_sector_deg: tuple[float, float] | None = _f(
        None,
        "[from, to] head angle (deg, body frame, + to port, counter-clockwise from 'from' to 'to') "
        "where the sonar sees nothing; unset = none",
        ge=-180.0,
        le=180.0,
    )
    stuck_window_s: tuple[float, float] | None = _f(
        None,
        "[from, until] (s): the head stops turning (pings go on at one angle; the ideal sonar "
        "completes no scan); unset = none",
        ge=0.0,
        le=MAX_DURATION_S,
        allow_inf=True,
    )


@dataclass(frozen=True)
class FinFaults:
    """``[faults.fins]``: a fin that stalls and thrust that is lost."""

    stuck_fin: str = _f("none", "the fin that sticks from stuck_from_s", choices=("none", "left", "right"))
    stuck_hz: float = _f(0.0, "the frequency the stuck fin keeps (Hz; 0 = stalled)", ge=-100.0, le=100.0)
    stuck_from_s: float = _f(0.0, "when the fin sticks (s)", ge=0.0, le=MAX_DURATION_S)
    thrust_gain: float = _f(
        1.0, "both fins' thrust times this from thrust_loss_from_s (1 = none)", ge=0.0, le=1.0
    )
    thrust_loss_from_s: float = _f(0.0, "when the thrust is lost (s)", ge=0.0, le=MAX_DURATION_S)


@dataclass(frozen=True)
class WaterFaults:
    """``[faults.water]``: a current step or gust the ESOs' disturbance bound does not assume."""

    current_step_mps: tuple[float, float] = _f(
        (0.0, 0.0),
        "added to the water current in current_step_window_s (m/s, world x and y)",
        ge=-2.0,
        le=2.0,
    )
    current_step_window_s: tuple[float, float] = _f(
        (0.0, math.inf),
        "[from, until] (s): a step from 'from'; a gust when 'until' is finite",
        ge=0.0,
        le=MAX_DURATION_S,
        allow_inf=True,
    )


@dataclass(frozen=True)
class SolverFaults:
    """``[faults.solver]``: the vehicle computer's NMPC failing (handled by the autopilot:
    controller.max_failed_solves)."""

    max_iter: int | None = _f(
        None, "every solve in max_iter_window_s is cut at this many iterations; unset = none", ge=1, le=1000
    )
    max_iter_window_s: tuple[float, float] | None = _f(
        None,
        "[from, until] (s) of the iteration limit; unset = the whole run",
        ge=0.0,
        le=MAX_DURATION_S,
        allow_inf=True,
    )
    nan_probability: float = _f(
        0.0,
        "each solve gets a NaN in its parameters (the state estimate) with this probability",
        ge=0.0,
        le=1.0,
    )
    slow_probability: float = _f(
        0.0, "each solve takes slow_solve_s (past the deadline Ts) with this probability", ge=0.0, le=1.0
    )
    slow_solve_s: float = _f(
        0.5,
        "how long a slow solve takes (s of the vehicle's computer); must exceed controller.ts_s",
        gt=0.0,
        le=60.0,
    )


@dataclass(frozen=True)
class FaultsConfig:
    """``[faults]``: faults injected at run time, all off by default (twin/faults.py). Each
    fires over a time window or with a probability, from its own generator split from the seed;
    summary.json's ``faults`` object counts what fired and what the autopilot did."""

    camera: CameraFaults = field(default_factory=CameraFaults)
    sonar: SonarFaults = field(default_factory=SonarFaults)
    fins: FinFaults = field(default_factory=FinFaults)
    water: WaterFaults = field(default_factory=WaterFaults)
    solver: SolverFaults = field(default_factory=SolverFaults)


@dataclass(frozen=True)
class RecordingConfig:
    """``[recording]``: what ``twin run`` writes to its Rerun recording (twin/recording.py)."""

    camera_rate_hz: float = _f(1.0, "overhead camera frames per simulated second; 0 = none", ge=0.0, le=50.0)
    camera_width: int = _f(640, "width of the recorded frames (px), 4:3, at most 1280", ge=64, le=1280)
    jpeg_quality: int = _f(80, "JPEG quality of the recorded frames (1-100)", ge=1, le=100)


# The manipulator's servo ranges (rad; gripper: finger opening, m): models/ubvms/ubvms.xml, where
# the arm's position actuators inherit their joints' ranges and the gripper's is its ctrlrange
# (tests/test_manipulator.py checks these against the compiled model).
ARM_RANGES: dict[str, tuple[float, float]] = {
    "shoulder_yaw": (-1.57, 1.57),
    "shoulder_pitch": (-1.75, 0.2),
    "elbow": (-2.9, 0.1),
    "wrist_roll": (-3.14, 3.14),
    "gripper": (0.0, 0.03),
}


@dataclass(frozen=True)
class ArmTarget:
    """One ``[manipulator] schedule`` entry: at ``t_s`` the arm's servos get these position
    targets; a joint left out keeps its target. Zero is the stowed pose."""

    t_s: float = _f(
        0.0,
        "simulated time the targets are applied at (s); entries in increasing order",
        ge=0.0,
        le=MAX_DURATION_S,
    )
    shoulder_yaw: float | None = _f(
        None, "shoulder yaw target (rad, [-1.57, 1.57], about the vertical); unset = unchanged"
    )
    shoulder_pitch: float | None = _f(
        None, "shoulder pitch target (rad, [-1.75, 0.2], - = forward, out in front); unset = unchanged"
    )
    elbow: float | None = _f(None, "elbow target (rad, [-2.9, 0.1], - = unfolding); unset = unchanged")
    wrist_roll: float | None = _f(None, "wrist roll target (rad, [-3.14, 3.14]); unset = unchanged")
    gripper: float | None = _f(None, "finger opening target (m, [0, 0.03]); unset = unchanged")

    def joints(self) -> dict[str, float]:
        """The targets this entry sets, by joint (the keywords of ``Twin.set_arm_targets``)."""
        return {j: getattr(self, j) for j in ARM_RANGES if getattr(self, j) is not None}


@dataclass(frozen=True)
class ManipulatorConfig:
    """``[manipulator]``: a schedule of joint targets for the arm's position servos during a run
    (twin/loop.py). Each servo follows its target through a 0.5 s first-order smoothing. The arm's
    reaction on the hull is a disturbance the controller's model does not know. Entries past
    ``scenario.duration_s`` are never applied."""

    schedule: tuple[ArmTarget, ...] = _f(
        (),
        "entries {t_s = ..., <joint> = ...}, t_s strictly increasing; each names at least one of "
        "shoulder_yaw, shoulder_pitch, elbow, wrist_roll, gripper; empty = stowed all run",
        max_len=1000,
    )


@dataclass(frozen=True)
class Scenario:
    """A whole scenario. ``source`` is the file it came from (for messages)."""

    scenario: ScenarioMeta = field(default_factory=ScenarioMeta)
    physics: PhysicsConfig = field(default_factory=PhysicsConfig)
    pool: PoolConfig = field(default_factory=PoolConfig)
    vehicle: VehicleConfig = field(default_factory=VehicleConfig)
    current: CurrentConfig = field(default_factory=CurrentConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    path: PathConfig = field(default_factory=PathConfig)
    controller: ControllerConfig = field(default_factory=ControllerConfig)
    sensors: SensorsConfig = field(default_factory=SensorsConfig)
    recording: RecordingConfig = field(default_factory=RecordingConfig)
    manipulator: ManipulatorConfig = field(default_factory=ManipulatorConfig)
    faults: FaultsConfig = field(default_factory=FaultsConfig)
    obstacles: tuple[ObstacleConfig, ...] = ()
    source: str = "<memory>"

    def obstacle_name(self, i: int) -> str:
        """The name of obstacle i (its configured name or ``obstacle_i``)."""
        return self.obstacles[i].name or f"obstacle_{i}"


_SECTION_TYPES: dict[str, type] = {
    "scenario": ScenarioMeta,
    "physics": PhysicsConfig,
    "pool": PoolConfig,
    "vehicle": VehicleConfig,
    "current": CurrentConfig,
    "disturbance": DisturbanceConfig,
    "path": PathConfig,
    "controller": ControllerConfig,
    "sensors": SensorsConfig,
    "recording": RecordingConfig,
    "manipulator": ManipulatorConfig,
    "faults": FaultsConfig,
}


_CONTROL = {c: f"\\x{c:02x}" for c in (*range(0x20), 0x7F)} | {
    0x09: "\\t",
    0x0A: "\\n",
    0x0D: "\\r",
    0x85: "\\x85",
    0x2028: "\\u2028",
    0x2029: "\\u2029",
}
MAX_SHOWN = 200  # characters of a value echoed in a message


def one_line(text: str) -> str:
    """``text`` with every control character (and Unicode line separator) escaped, so that a
    message always prints as one line whatever a user put in a key, a value or a path."""
    return text.translate(_CONTROL)


def shown(value: Any) -> str:
    """A value as a message echoes it: strings quoted, control characters escaped, at most
    MAX_SHOWN characters."""
    text = repr(value) if isinstance(value, str) else str(value)
    if len(text) > MAX_SHOWN:
        text = text[: MAX_SHOWN - 3] + "..."
    return one_line(text)


def _fail(src: str, key: str, value: Any, allowed: str) -> ScenarioError:
    return ScenarioError(one_line(f"{src}: {key} = {shown(value)}: {allowed}"))


def _coerce(value: Any, tp: Any, src: str, key: str) -> Any:
    """Convert a TOML value to the annotated type, or raise ScenarioError."""
    origin = typing.get_origin(tp)
    if origin in (types.UnionType, typing.Union):
        args = [a for a in typing.get_args(tp) if a is not type(None)]
        return _coerce(value, args[0], src, key)
    if tp is bool:
        if not isinstance(value, bool):
            raise _fail(src, key, value, "must be true or false")
        return value
    if tp is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise _fail(src, key, value, "must be an integer")
        return value
    if tp is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise _fail(src, key, value, "must be a number")
        try:
            out = float(value)
        except OverflowError:
            raise _fail(src, key, value, "must be a number within float range") from None
        if math.isnan(out):
            raise _fail(src, key, value, "must be a number, not nan")
        return out
    if tp is str:
        if not isinstance(value, str):
            raise _fail(src, key, value, "must be a string")
        return value
    if origin is tuple:
        args = typing.get_args(tp)
        if not isinstance(value, (list, tuple)):
            raise _fail(src, key, value, f"must be an array ({_describe(tp)})")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], src, f"{key}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise _fail(src, key, value, f"must be an array of {len(args)} ({_describe(tp)})")
        return tuple(
            _coerce(v, a, src, f"{key}[{i}]") for i, (v, a) in enumerate(zip(value, args, strict=True))
        )
    if dataclasses.is_dataclass(tp):
        return _build(tp, value, src, key)
    raise TypeError(f"unsupported field type {tp!r}")  # a programming error, not user input


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        args = typing.get_args(tp)
        if len(args) == 2 and args[1] is Ellipsis:
            return f"[{_describe(args[0])}, ...]"
        return "[" + ", ".join(_describe(a) for a in args) + "]"
    if dataclasses.is_dataclass(tp):
        return "table"
    return getattr(tp, "__name__", str(tp))


def _scalars(value: Any) -> list[float]:
    """Every number inside a (nested) tuple, for range checks."""
    if isinstance(value, tuple):
        return [x for v in value for x in _scalars(v)]
    return [value] if isinstance(value, (int, float)) and not isinstance(value, bool) else []


def _bound(bound: Any, i: int) -> float | None:
    """The bound of element i: one bound for all, or one per element."""
    return bound[i] if isinstance(bound, tuple) else bound


def _check_range(value: Any, meta: dict, src: str, key: str) -> None:
    if value is None:
        return
    if meta["choices"] is not None and value not in meta["choices"]:
        raise _fail(src, key, value, "must be one of " + ", ".join(repr(c) for c in meta["choices"]))
    if meta["min_len"] is not None and len(value) < meta["min_len"]:
        raise _fail(src, key, _show(value), f"needs at least {meta['min_len']} entries")
    if meta["max_len"] is not None and len(value) > meta["max_len"]:
        what = "characters" if isinstance(value, str) else "entries"
        raise _fail(src, key, _show(value), f"has {len(value)} {what}; at most {meta['max_len']}")
    if meta["pattern"] is not None and not re.fullmatch(meta["pattern"], value):
        raise _fail(
            src,
            key,
            value,
            "must be 1-64 of A-Z a-z 0-9 . _ - starting with a letter or digit (it becomes a path)",
        )
    flat = isinstance(value, tuple) and not any(isinstance(v, tuple) for v in value)
    for i, x in enumerate(_scalars(value)):
        j = i if flat else 0  # per-element bounds apply to flat fixed-length arrays
        name = f"{key}[{i}]" if flat else key
        if isinstance(x, float) and math.isinf(x):  # (an int of any size is finite)
            if x > 0 and meta["allow_inf"]:
                continue
            raise _fail(src, key, _show(value), "must be finite")
        gt, ge, le = (_bound(meta[b], j) for b in ("gt", "ge", "le"))
        if gt is not None and not x > gt:
            raise _fail(src, name, x, f"must be > {_num(gt)}{_range_hint(meta, j)}")
        if ge is not None and not x >= ge:
            raise _fail(src, name, x, f"must be >= {_num(ge)}{_range_hint(meta, j)}")
        if le is not None and not x <= le:
            raise _fail(src, name, x, f"must be <= {_num(le)}{_range_hint(meta, j)}")


def _num(bound: float) -> str:
    return str(bound) if isinstance(bound, int) else f"{bound:g}"


def _range_hint(meta: dict, i: int = 0) -> str:
    text = range_text(meta, i)
    return f" (allowed: {text})" if text else ""


def range_text(meta: dict, i: int = 0) -> str:
    """The allowed interval of a field (element i of a per-element bound), e.g. ``(0, 3600]``;
    empty for a field without numeric bounds."""
    gt, ge, le = (_bound(meta.get(b), i) for b in ("gt", "ge", "le"))
    if gt is None and ge is None and le is None:
        return ""
    lo = f"({_num(gt)}" if gt is not None else (f"[{_num(ge)}" if ge is not None else "(-inf")
    hi = f"{_num(le)}]" if le is not None else "inf)"
    if meta.get("allow_inf"):
        hi = hi + " or inf"
    return f"{lo}, {hi}"


def _show(value: Any) -> Any:
    return [_show(v) for v in value] if isinstance(value, tuple) else value


def _build(cls: type, table: Any, src: str, prefix: str) -> Any:
    """Build a config dataclass from a TOML table, checking keys, types and ranges."""
    if not isinstance(table, dict):
        raise _fail(src, prefix, table, "must be a table")
    hints = typing.get_type_hints(cls)
    fields = {f.name: f for f in dataclasses.fields(cls)}
    for k in table:
        if k not in fields:
            raise _fail(src, f"{prefix}.{k}", table[k], "unknown key; allowed: " + ", ".join(fields))
    kwargs = {}
    for name, f in fields.items():
        if name not in table:
            continue
        key = f"{prefix}.{name}"
        value = _coerce(table[name], hints[name], src, key)
        if f.metadata:  # nested tables carry no range
            _check_range(value, f.metadata, src, key)
        kwargs[name] = value
    return cls(**kwargs)


def _parse_override_value(value: Any) -> Any:
    if not isinstance(value, str):
        return value
    try:
        return toml_loads(f"v = {value}", "")["v"]
    except ScenarioError:
        return value


def _apply_override(raw: dict, dotted: str, value: Any, src: str) -> None:
    parts = dotted.split(".")
    if len(parts) < 2 or any(p == "" for p in parts):
        raise _fail(src, dotted, value, "override keys look like section.key or obstacles.N.key")
    section = parts[0]
    if section == "obstacles":
        obstacles = raw.setdefault("obstacles", [])
        if len(parts) != 3 or not (parts[1].isascii() and parts[1].isdigit()):
            raise _fail(src, dotted, value, "obstacle overrides look like obstacles.N.key")
        if not isinstance(obstacles, list) or not all(isinstance(o, dict) for o in obstacles):
            raise _fail(src, "obstacles", obstacles, "must be an array of tables [[obstacles]]")
        idx = int(parts[1])
        if idx >= len(obstacles):
            raise _fail(src, dotted, value, f"the scenario has {len(obstacles)} obstacle(s)")
        obstacles[idx][parts[2]] = _parse_override_value(value)
        return
    if section not in _SECTION_TYPES:
        raise _fail(
            src, dotted, value, "unknown section; allowed: " + ", ".join([*_SECTION_TYPES, "obstacles"])
        )
    cls: Any = _SECTION_TYPES[section]
    for part in parts[1:-1]:  # intermediate parts must name nested tables, e.g. sensors.camera
        hint = typing.get_type_hints(cls).get(part)
        if hint is None or not dataclasses.is_dataclass(hint):
            raise _fail(src, dotted, value, "override keys look like section.key (or section.table.key)")
        cls = hint
    if dataclasses.is_dataclass(typing.get_type_hints(cls).get(parts[-1])):
        raise _fail(src, dotted, value, "names a table; override one of its keys")
    table = raw
    for depth, part in enumerate(parts[:-1]):
        table = table.setdefault(part, {})
        if not isinstance(table, dict):
            raise _fail(src, ".".join(parts[: depth + 1]), table, "must be a table")
    table[parts[-1]] = _parse_override_value(value)


def scenario_from_dict(raw: dict, src: str = "<memory>") -> Scenario:
    """Validate a parsed TOML document into a :class:`Scenario`."""
    for k in raw:
        if k not in _SECTION_TYPES and k != "obstacles":
            raise _fail(
                src, k, raw[k], "unknown section; allowed: " + ", ".join([*_SECTION_TYPES, "obstacles"])
            )
    _require_name(raw, src)
    parts = {name: _build(cls, raw.get(name, {}), src, name) for name, cls in _SECTION_TYPES.items()}
    obstacles_raw = raw.get("obstacles", [])
    if not isinstance(obstacles_raw, list):
        raise _fail(src, "obstacles", obstacles_raw, "must be an array of tables [[obstacles]]")
    obstacles = tuple(_build(ObstacleConfig, t, src, f"obstacles.{i}") for i, t in enumerate(obstacles_raw))
    sc = Scenario(**parts, obstacles=obstacles, source=src)
    _check_consistency(sc)
    return sc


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
        raise _fail(
            sc.source,
            "sensors.camera.rate_hz",
            cam.rate_hz,
            f"a rendered camera takes at most {MAX_RENDERED_HZ:g} Hz (each frame is rendered and "
            "searched for the marker, up to 0.5 s a frame here); the ideal camera takes up to 500",
        )
    if cam.width * 3 != cam.height * 4:
        raise _fail(
            sc.source,
            "sensors.camera.width",
            cam.width,
            f"with height {cam.height}: the overhead camera is framed for a 4:3 image (e.g. 1280 x 960)",
        )
    son = sc.sensors.sonar
    if son.mode != "scanning":
        return
    if son.scan_period_s is not None and son.step_deg is not None:
        raise _fail(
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
        raise _fail(sc.source, f"sensors.sonar.{key}", value, str(exc).split(": ", 1)[-1]) from None
    ping = son.device().ping_time_s
    if ping < MIN_PING_S:
        raise _fail(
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
            raise _fail(
                sc.source,
                key,
                {"t_s": entry.t_s},
                "an entry must name at least one of " + ", ".join(ARM_RANGES),
            )
        if prev is not None and not entry.t_s > prev:
            raise _fail(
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
                raise _fail(
                    sc.source,
                    f"{key}.{j}",
                    value,
                    f"must be within the joint's range [{lo:g}, {hi:g}] {unit}",
                )


def _check_controller(sc: Scenario) -> None:
    c, src = sc.controller, sc.source
    if c.nc > c.np:
        raise _fail(
            src, "controller.nc", c.nc, f"must be <= controller.np ({c.np}): free moves within the horizon"
        )
    if c.r_th_max_m < c.r_th_m:
        raise _fail(
            src, "controller.r_th_max_m", c.r_th_max_m, f"must be >= controller.r_th_m ({c.r_th_m:g})"
        )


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
            raise _fail(
                sc.source,
                f"vehicle.{key}",
                value,
                f"must be >= the model's rigid-body value {rigid:.6g} {unit} (added mass cannot be negative)",
            )


def _check_vehicle(sc: Scenario) -> None:
    """The rigid-body bounds of the inertias, and m11 and m22 within MAX_INERTIA_RATIO of each
    other (their difference is applied explicitly)."""
    from twin.world import vehicle_rigid_inertia  # compiles the model once per process

    check_rigid_inertia(sc, *vehicle_rigid_inertia())
    v = sc.vehicle
    hi, lo = max(v.m11, v.m22), min(v.m11, v.m22)
    if hi > MAX_INERTIA_RATIO * lo:
        key = "m22" if v.m22 >= v.m11 else "m11"
        raise _fail(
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
            raise _fail(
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
    columns = _TIMESERIES_BASE_COLUMNS + _TIMESERIES_OBSTACLE_COLUMNS * len(sc.obstacles)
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
            raise _fail(src, f"faults.{key}", list(w), "must be [from, until] with until > from (s)")
    if f.camera.occlusion_fraction > 0.0 and sc.sensors.camera.mode != "rendered":
        raise _fail(
            src,
            "faults.camera.occlusion_fraction",
            f.camera.occlusion_fraction,
            'needs sensors.camera.mode = "rendered": the ideal camera has no image to occlude',
        )
    sector = f.sonar.blind_sector_deg
    if sector is not None and sector[0] == sector[1]:
        raise _fail(src, "faults.sonar.blind_sector_deg", list(sector), "from and to must differ (deg)")
    if f.solver.slow_probability > 0.0 and not f.solver.slow_solve_s > sc.controller.ts_s:
        raise _fail(
            src,
            "faults.solver.slow_solve_s",
            f.solver.slow_solve_s,
            f"must exceed controller.ts_s ({sc.controller.ts_s:g} s): a slow solve misses its deadline",
        )


def _check_consistency(sc: Scenario) -> None:
    """Checks that involve more than one key."""
    src, pool = sc.source, sc.pool
    if len(sc.obstacles) > MAX_OBSTACLES:
        raise _fail(src, "obstacles", f"[{len(sc.obstacles)} tables]", f"at most {MAX_OBSTACLES} obstacles")
    _check_clocks(sc)
    _check_sensors(sc)
    _check_manipulator(sc)
    _check_controller(sc)
    _check_faults(sc)
    _check_path(sc)
    _check_vehicle(sc)
    start = sc.vehicle.initial_state[:2]
    if not _inside_pool(pool, start, sc.vehicle.radius_m):
        raise _fail(
            src,
            "vehicle.initial_state",
            list(sc.vehicle.initial_state),
            "the start must lie inside the pool [pool]",
        )
    for i, wp in enumerate(sc.path.waypoints):
        if not _inside_pool(pool, wp, 0.0):
            raise _fail(src, f"path.waypoints[{i}]", list(wp), "waypoints must lie inside the pool [pool]")
    names = set()
    for i, ob in enumerate(sc.obstacles):
        if not _inside_pool(pool, ob.position_m, ob.radius_m):
            raise _fail(
                src,
                f"obstacles.{i}.position_m",
                list(ob.position_m),
                "obstacles must start inside the pool [pool]",
            )
        if ob.safety_radius_m < ob.radius_m:
            raise _fail(
                src,
                f"obstacles.{i}.safety_radius_m",
                ob.safety_radius_m,
                f"must be >= radius_m ({ob.radius_m:g})",
            )
        if ob.shape == "sphere" and ob.radius_m > pool.depth_m / 2:
            raise _fail(
                src,
                f"obstacles.{i}.radius_m",
                ob.radius_m,
                "a sphere must fit under the surface at half depth",
            )
        name = sc.obstacle_name(i)
        if name in names:
            raise _fail(src, f"obstacles.{i}.name", name, "obstacle names must be unique")
        names.add(name)


MAX_FILE_BYTES = 1 << 20  # scenario and study files: 1 MiB, far above any real one


def read_input_file(path: str | Path, what: str = "scenario") -> str:
    """The text of a scenario or study file: a regular file of at most MAX_FILE_BYTES, UTF-8
    with or without a byte-order mark. Checked before reading, so ``/dev/zero``, a FIFO or a
    directory is refused at once.

    Raises:
        ScenarioError: one line naming the file and what is wrong.
    """
    src = one_line(str(path))
    if str(path) == "":
        raise ScenarioError(f"'': no {what} file named (an empty path)")
    try:
        st = os.stat(path)
    except FileNotFoundError:
        if os.path.islink(path):
            raise ScenarioError(f"{src}: is a link to nowhere (a dangling symlink)") from None
        raise ScenarioError(f"{src}: no such {what} file") from None
    except OSError as exc:
        raise ScenarioError(f"{src}: cannot read: {exc.strerror or exc}") from None
    if stat.S_ISDIR(st.st_mode):
        raise ScenarioError(f"{src}: is a directory, not a {what} file")
    if not stat.S_ISREG(st.st_mode):
        raise ScenarioError(f"{src}: is not a regular file (a device, FIFO or socket); give a {what} file")
    if st.st_size > MAX_FILE_BYTES:
        raise ScenarioError(
            f"{src}: is {st.st_size} bytes; a {what} file may have at most {MAX_FILE_BYTES} bytes"
        )
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_FILE_BYTES + 1)
    except OSError as exc:
        raise ScenarioError(f"{src}: cannot read: {exc.strerror or exc}") from None
    if len(data) > MAX_FILE_BYTES:  # grew since the stat
        raise ScenarioError(f"{src}: a {what} file may have at most {MAX_FILE_BYTES} bytes")
    try:
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as exc:
        raise ScenarioError(f"{src}: is not UTF-8 text (byte {exc.start}: {data[exc.start]:#04x})") from None


def toml_loads(text: str, src: str) -> dict:
    """Parse TOML text (a leading byte-order mark is dropped).

    Raises:
        ScenarioError: not valid TOML, or nested too deeply for the parser, in one line.
    """
    try:
        return tomllib.loads(text.removeprefix("\ufeff"))
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(one_line(f"{src}: not valid TOML: {exc}")) from None
    except RecursionError:  # tomllib recurses per level of nested arrays or tables
        raise ScenarioError(f"{src}: not valid TOML here: arrays or tables nested too deeply") from None


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Load and validate a scenario TOML file.

    Args:
        path: the TOML file (at most MAX_FILE_BYTES, UTF-8 with or without a BOM).
        overrides: ``{"section.key": value}``; string values are parsed as TOML values.

    Raises:
        ScenarioError: a missing or unreadable file, bad TOML, or an invalid key or value.
    """
    text = read_input_file(path, "scenario")
    return scenario_from_text(text, one_line(str(path)), overrides)


def scenario_from_text(text: str, src: str = "<memory>", overrides: dict[str, Any] | None = None) -> Scenario:
    """Validate a scenario given as TOML text (``src`` names it in messages), with overrides as
    :func:`load_scenario` takes them. A study ships the text to its workers, so a Ray node needs
    no copy of the scenario files. The text itself must name the scenario (``[scenario] name``):
    overrides change a scenario, they do not make one.

    Raises:
        ScenarioError: bad TOML, or an invalid key or value.
    """
    src = one_line(src)
    raw = toml_loads(text, src)
    _require_name(raw, src)
    for key, value in (overrides or {}).items():
        _apply_override(raw, key, value, f"{src} (override)")
    return scenario_from_dict(raw, src)


def _require_name(raw: dict, src: str) -> None:
    meta = raw.get("scenario")
    if not isinstance(meta, dict) or "name" not in meta:
        raise _fail(
            src,
            "scenario.name",
            None,
            'a scenario needs a [scenario] table with its name, e.g. name = "run1"',
        )


def _default_text(f: dataclasses.Field) -> str:
    if f.default is not dataclasses.MISSING:
        v = f.default
    else:
        return ""
    if v is None:
        return "unset"
    if isinstance(v, str):
        return f'"{v}"' if v else '""'
    if isinstance(v, bool):
        return "true" if v else "false"
    if isinstance(v, tuple):
        return json_text(v) if len(str(v)) <= 40 else "(see file)"
    return f"{v:g}" if isinstance(v, float) else str(v)


def json_text(v: Any) -> str:
    """A default as TOML would spell it (arrays in brackets)."""
    if isinstance(v, tuple):
        return "[" + ", ".join(json_text(x) for x in v) + "]"
    return f"{v:g}" if isinstance(v, float) else str(v)


def _allowed_text(meta: dict, tp: Any) -> str:
    if meta.get("choices"):
        return ", ".join(f"`{c}`" for c in meta["choices"])
    if meta.get("pattern"):
        empty = " (or empty)" if meta["pattern"].endswith("?") else ""
        return "1-64 of `A-Z a-z 0-9 . _ -`, first a letter or digit" + empty
    if tp is str and meta.get("max_len") is not None:
        return f"at most {meta['max_len']} characters"
    if tp is bool:
        return "`true`, `false`"
    parts = []
    per_element = [b for b in (meta.get("gt"), meta.get("ge"), meta.get("le")) if isinstance(b, tuple)]
    if per_element:
        parts.append(" ".join(range_text(meta, i) for i in range(len(per_element[0]))))
    elif range_text(meta):
        parts.append(range_text(meta))
    if meta.get("min_len") is not None or meta.get("max_len") is not None:
        parts.append(f"{meta.get('min_len') or 0}-{meta.get('max_len') or 'any'} entries")
    return "; ".join(parts) or "any"


def settings_table() -> str:
    """Every scenario key with its default, its allowed values and its meaning, as the README's
    markdown table (tests/test_hostile.py checks that the README holds exactly this)."""
    rows = ["| key | default | allowed | meaning |", "|---|---|---|---|"]

    def add(prefix: str, cls: type) -> None:
        hints = typing.get_type_hints(cls)
        for f in dataclasses.fields(cls):
            if dataclasses.is_dataclass(hints[f.name]):
                add(f"{prefix}.{f.name}", hints[f.name])
                continue
            meta = f.metadata
            allowed = _allowed_text(meta, hints[f.name])
            if cls is ArmTarget and f.name in ARM_RANGES:
                allowed = "[{:g}, {:g}]".format(*ARM_RANGES[f.name])
            doc = meta["doc"].replace("|", "/")
            rows.append(f"| `{prefix}.{f.name}` | `{_default_text(f)}` | {allowed} | {doc} |")

    for name, cls in _SECTION_TYPES.items():
        add(name, cls)
    add("manipulator.schedule[i]", ArmTarget)
    add("obstacles.N", ObstacleConfig)
    return "\n".join(rows) + "\n"
