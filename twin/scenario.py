"""Scenario files: TOML in, frozen typed dataclasses out.

A scenario is one TOML file with the sections below (each optional except
``[scenario]``; every key has a default, documented on its field). Unknown
sections or keys, wrong types and out-of-range values raise
:class:`ScenarioError`, whose one-line message names the file, the key, the
value and what is allowed.

Overrides use dotted keys, ``section.key=value`` (and ``obstacles.N.key`` for
the N-th obstacle, counting from 0). A string value is read as a TOML value
(``3``, ``1.5``, ``true``, ``[1, 2]``, ``"text"``, ``[{t_s = 2.0, elbow = -1.0}]``); if that
fails it is taken as a bare string.
"""

from __future__ import annotations

import dataclasses
import math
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


def _f(
    default: Any,
    doc: str,
    *,
    ge: float | None = None,
    gt: float | None = None,
    le: float | None = None,
    choices: tuple[str, ...] | None = None,
    min_len: int | None = None,
    allow_inf: bool = False,
) -> Any:
    """A dataclass field with its documentation and allowed range."""
    meta = {
        "doc": doc,
        "ge": ge,
        "gt": gt,
        "le": le,
        "choices": choices,
        "min_len": min_len,
        "allow_inf": allow_inf,
    }
    if isinstance(default, (list, dict)):
        raise TypeError("use tuples for defaults")
    return field(default=default, metadata=meta)


@dataclass(frozen=True)
class ScenarioMeta:
    """``[scenario]``: what the run is."""

    name: str = _f("unnamed", "short name, used in outputs")
    description: str = _f("", "free text")
    seed: int = _f(0, "the one seed; every noisy component gets its own generator from it", ge=0)
    duration_s: float = _f(120.0, "simulated time limit of a run (s)", gt=0.0)


@dataclass(frozen=True)
class PhysicsConfig:
    """``[physics]``: the integrator."""

    timestep_s: float = _f(0.002, "MuJoCo time step (s)", gt=0.0, le=0.01)
    integrator: str = _f(
        "euler",
        "MuJoCo integrator: euler (fast; exact to < 1 mm for the stowed arm) or rk4 (2.5x slower; "
        "also conserves momentum while the arm moves fast)",
        choices=("euler", "rk4"),
    )


@dataclass(frozen=True)
class PoolConfig:
    """``[pool]``: the tank the vehicle swims in (world frame, z up, floor at z = 0)."""

    size_m: tuple[float, float] = _f((14.0, 10.0), "inner length along x and width along y (m)", gt=1.5)
    center_m: tuple[float, float] = _f((3.5, 3.8), "centre of the floor (m)")
    depth_m: float = _f(2.0, "water depth (m); the vehicle swims at half depth", ge=1.0, le=20.0)


@dataclass(frozen=True)
class VehicleConfig:
    """``[vehicle]``: the plant. Defaults are the paper's (PAPER.md sections 1-2, SI units)."""

    m11: float = _f(57.5, "surge inertia incl. added mass (kg); 55 vehicle + 2.5 arm", gt=0.0)
    m22: float = _f(61.3, "sway inertia incl. added mass (kg)", gt=0.0)
    m33: float = _f(1.15, "yaw inertia incl. added inertia (kg m^2)", gt=0.0)
    d11: float = _f(53.0, "linear surge damping (N s/m)", ge=0.0)
    d22: float = _f(58.0, "linear sway damping (N s/m)", ge=0.0)
    d33: float = _f(3.1, "linear yaw damping (N m s/rad)", ge=0.0)
    radius_m: float = _f(0.3, "radius for collision checks (m), paper section 4.1", gt=0.0)
    initial_state: tuple[float, float, float, float, float, float] = _f(
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0), "[x m, y m, psi rad, u m/s, v m/s, r rad/s] at reset"
    )
    fin_gain_n_per_hz: float | None = _f(
        None, "thrust per fin per Hz (N/Hz); unset = the model file's", gt=0.0
    )
    fin_lever_arm_m: float | None = _f(
        None, "effective lateral offset of fin thrust (m); unset = the model file's", gt=0.0
    )
    fin_time_constant_s: float | None = _f(
        None, "first-order thrust build-up lag (s); unset = the model file's", gt=0.0
    )
    fin_max_hz: float | None = _f(None, "fin frequency limit (Hz); unset = the model file's", gt=0.0)


@dataclass(frozen=True)
class CurrentConfig:
    """``[current]``: uniform water current in the world frame.

    v_c(t) = velocity_mps + amplitude_mps * sin(2 pi t / period_s).
    """

    velocity_mps: tuple[float, float] = _f((0.0, 0.0), "mean current (m/s, world x and y)")
    amplitude_mps: tuple[float, float] = _f((0.0, 0.0), "amplitude of its oscillation (m/s)")
    period_s: float = _f(120.0, "period of the oscillation (s)", gt=0.0)


@dataclass(frozen=True)
class DisturbanceConfig:
    """``[disturbance]``: tau_d(t) in the body frame (N, N, N m), PAPER.md section 2.

    tau_d = amplitude * sin(frequency * t + phase) + band-limited random part.
    """

    enabled: bool = _f(True, "switch the whole disturbance on or off")
    amplitude: tuple[float, float, float] = _f(
        (0.5, 0.4, 0.3), "sinusoid amplitudes (N, N, N m): the paper's"
    )
    frequency_rad_s: tuple[float, float, float] = _f(
        (0.075, 0.075, 0.09), "sinusoid angular frequencies (rad/s): the paper's", ge=0.0
    )
    phase_rad: tuple[float, float, float] = _f((0.0, 0.0, 0.0), "sinusoid phases (rad)")
    random_std: tuple[float, float, float] = _f(
        (0.0, 0.0, 0.0), "std of the band-limited random part (N, N, N m)", ge=0.0
    )
    random_bandwidth_hz: float = _f(0.1, "upper frequency of the random part (Hz)", gt=0.0)


@dataclass(frozen=True)
class PathConfig:
    """``[path]``: the planner's waypoints (world frame)."""

    waypoints: tuple[tuple[float, float], ...] = _f(
        ((0.0, 0.0), (2.0, 0.0)), "at least two [x, y] points (m)", min_len=2
    )
    desired_speed_mps: float = _f(0.2, "desired surge speed along the path (m/s)", gt=0.0)
    goal_tolerance_m: float = _f(0.3, "distance to the path's end that counts as reached (m)", gt=0.0)


@dataclass(frozen=True)
class ObstacleConfig:
    """``[[obstacles]]``: a kinematically moved obstacle (PAPER.md sections 5 and 7).

    Once active, it moves at velocity_mps + w, w ~ N(0, noise_std_mps^2) per axis,
    redrawn every noise_interval_s.
    """

    name: str = _f("", "optional name; default obstacle_N")
    shape: str = _f("sphere", "geometry", choices=("sphere", "cylinder"))
    position_m: tuple[float, float] = _f((0.0, 0.0), "start position (m, world x and y)")
    radius_m: float = _f(0.2, "physical radius (m)", gt=0.0)
    safety_radius_m: float = _f(0.5, "expanded radius for safety checks (m), paper: 0.5", gt=0.0)
    velocity_mps: tuple[float, float] = _f((0.0, 0.0), "mean velocity once active (m/s)")
    noise_std_mps: float = _f(0.02, "std of the velocity noise per axis (m/s)", ge=0.0)
    noise_interval_s: float = _f(1.0, "how often the velocity noise is redrawn (s)", gt=0.0)
    activation_distance_m: float = _f(
        3.0,
        "starts moving when the vehicle centre comes this close (m); inf = from t = 0",
        gt=0.0,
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
    solver: str = _f("ipopt", "NLP solver: the paper's IPOPT", choices=("ipopt",))
    ts_s: float = _f(0.2, "control period Ts (s)", gt=0.0)
    np: int = _f(25, "prediction horizon Np (stages)", ge=1)
    nc: int = _f(1, "free input moves Nc (1 = the paper's move blocking)", ge=1)
    qx: tuple[float, float, float, float, float, float] = _f(
        (55.0, 55.0, 5.0, 1.0, 800.0, 5.0), "state error weights [x, y, psi, u, v, r]", ge=0.0
    )
    qu: tuple[float, float] = _f((10.0, 25.0), "input increment weights [f_u, f_r]", ge=0.0)
    q_c: float = _f(300.0, "collision weight at the obstacle's current estimate, per stage", ge=0.0)
    q_cp: float = _f(300.0, "collision weight at its predicted position, per stage", ge=0.0)
    k: float = _f(10.0, "logistic sharpness of the collision cost (1/m)", gt=0.0)
    r_th_m: float = _f(1.0, "base safety radius r_th (m)", gt=0.0)
    r_th_growth: float = _f(10.0, "r_th,i = r_th + growth * delta_i (paper: 10)", ge=0.0)
    r_th_max_m: float = _f(
        math.inf, "upper bound of r_th,i (m); inf = the paper's unbounded growth", gt=0.0, allow_inf=True
    )
    reference_lead_m: float = _f(
        0.0,
        "how far the horizon reference may run ahead of the closest path point (m); 0 = the paper's "
        "closest-point target, which never passes a static obstacle on the path (set e.g. 2.0 then; "
        "it makes the vehicle cut corners)",
        ge=0.0,
    )
    eso_gains: str = _f(
        "bandwidth", "ESO gains: printed (the paper's l1..l9) or bandwidth", choices=("printed", "bandwidth")
    )
    eso_bandwidth_rad_s: tuple[float, float, float] = _f(
        (1.2, 0.8, 0.8), "ESO bandwidths [yaw, surge, sway] (rad/s) for eso_gains = bandwidth", gt=0.0
    )
    eso_lambda: float = _f(1.0, "tanh slope lambda of the ESOs", gt=0.0)
    kf_accel_std: float = _f(0.04, "KF white-acceleration process noise (m/s^2)", gt=0.0)
    kf_meas_std_m: float = _f(0.05, "KF position measurement noise (m)", gt=0.0)
    kf_maneuver_nis: float | None = _f(
        None,
        "restart a track from its last two measurements when a measurement's normalised innovation "
        "squared exceeds this (13.8 = chi-square 99.9 %, 2 dof); unset = off",
        gt=0.0,
    )
    m11: float | None = _f(None, "model surge inertia (kg); unset = the plant's", gt=0.0)
    m22: float | None = _f(None, "model sway inertia (kg); unset = the plant's", gt=0.0)
    m33: float | None = _f(None, "model yaw inertia (kg m^2); unset = the plant's", gt=0.0)
    d11: float | None = _f(None, "model surge damping (N s/m); unset = the plant's", ge=0.0)
    d22: float | None = _f(None, "model sway damping (N s/m); unset = the plant's", ge=0.0)
    d33: float | None = _f(None, "model yaw damping (N m s/rad); unset = the plant's", ge=0.0)
    fin_gain_n_per_hz: float | None = _f(None, "believed fin gain (N/Hz); unset = the plant's", gt=0.0)
    fin_lever_arm_m: float | None = _f(None, "believed fin lever arm (m); unset = the plant's", gt=0.0)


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
    rate_hz: float | None = _f(None, "frame rate (Hz); unset: 50 ideal, 10 rendered", gt=0.0, le=500.0)
    latency_s: float | None = _f(
        None, "capture to delivery (s); unset: 0 ideal, 0.05 rendered", ge=0.0, le=1.0
    )
    noise_std: tuple[float, float, float] = _f(
        (0.002, 0.002, 0.0035), "ideal: pose noise std [x m, y m, psi rad]", ge=0.0
    )
    width: int = _f(
        1280, "rendered: image width (px), 4:3 with height, 640 to the offscreen 1280", ge=640, le=1280
    )
    height: int = _f(960, "rendered: image height (px), 480 to the offscreen 960", ge=480, le=960)
    image_noise_std: float = _f(2.0, "rendered: Gaussian pixel noise (8-bit grey levels)", ge=0.0, le=60.0)
    blur_sigma_px: float = _f(0.0, "rendered: Gaussian optical blur sigma (px); 0 = sharp", ge=0.0, le=10.0)
    roi_px: int = _f(128, "rendered: least side of the tracking window (px); 0 = always the full frame", ge=0)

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
        None, "time per scan (s); unset: 2 ideal, derived from the step when scanning", gt=0.0
    )
    range_m: float | None = _f(None, "maximum range (m); unset: 8 ideal, 4 scanning", gt=0.0, le=50.0)
    noise_std_m: float = _f(0.05, "ideal: position noise std per axis (m)", ge=0.0)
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
    sound_speed_mps: float = _f(1500.0, "scanning: speed of sound (m/s)", gt=0.0)
    ping_overhead_s: float = _f(
        0.0223, "scanning: per-ping overhead (s); Ping360: 10 s per turn at 1 grad, 2 m", ge=0.0
    )
    bin_m: float = _f(0.025, "scanning: range bin (m)", ge=0.001, le=1.0)
    range_noise_std_m: float = _f(0.01, "scanning: additive range noise std (m)", ge=0.0)
    range_noise_frac: float = _f(0.005, "scanning: multiplicative range noise std (fraction)", ge=0.0)
    wall_margin_m: float = _f(0.35, "scanning: echoes this close to the pool's walls are walls (m)", ge=0.0)
    cluster_eps_m: float = _f(0.3, "scanning: echoes closer than this form one object (m)", gt=0.0)
    min_returns: int = _f(2, "scanning: echoes an object needs to be reported", ge=1)
    gate_m: float = _f(
        1.0, "scanning: a detection farther than this from every track starts a new one (m)", gt=0.0
    )
    track_timeout_scans: float = _f(
        3.0, "scanning: a track not seen for this many scan periods is dropped", gt=0.0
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

    t_s: float = _f(0.0, "simulated time the targets are applied at (s); entries in increasing order", ge=0.0)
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
}


def _fail(src: str, key: str, value: Any, allowed: str) -> ScenarioError:
    shown = value if not isinstance(value, str) else repr(value)
    return ScenarioError(f"{src}: {key} = {shown}: {allowed}")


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


def _check_range(value: Any, meta: dict, src: str, key: str) -> None:
    if value is None:
        return
    if meta["choices"] is not None and value not in meta["choices"]:
        raise _fail(src, key, value, "must be one of " + ", ".join(repr(c) for c in meta["choices"]))
    if meta["min_len"] is not None and len(value) < meta["min_len"]:
        raise _fail(src, key, _show(value), f"needs at least {meta['min_len']} entries")
    for x in _scalars(value):
        if math.isinf(x) and not (x > 0 and meta["allow_inf"]):
            raise _fail(src, key, _show(value), "must be finite")
        if meta["gt"] is not None and not x > meta["gt"]:
            raise _fail(src, key, _show(value), f"must be > {meta['gt']:g}")
        if meta["ge"] is not None and not x >= meta["ge"]:
            raise _fail(src, key, _show(value), f"must be >= {meta['ge']:g}")
        if meta["le"] is not None and not x <= meta["le"]:
            raise _fail(src, key, _show(value), f"must be <= {meta['le']:g}")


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
        return tomllib.loads(f"v = {value}")["v"]
    except tomllib.TOMLDecodeError:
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
    if "scenario" not in raw:
        raise _fail(src, "scenario", None, "a [scenario] table with at least name is required")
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
    """Every clock ticks on physics steps: its period must be a whole number of them."""
    dt = sc.physics.timestep_s
    cam, son = sc.sensors.camera, sc.sensors.sonar
    periods = [("controller.ts_s", sc.controller.ts_s, sc.controller.ts_s)]
    if cam.rate_hz is not None:
        periods.append(("sensors.camera.rate_hz", cam.rate_hz, 1.0 / cam.rate_hz))
    if son.mode == "ideal" and son.scan_period_s is not None:
        periods.append(("sensors.sonar.scan_period_s", son.scan_period_s, son.scan_period_s))
    for key, value, period in periods:
        n = period / dt
        if round(n) < 1 or abs(n - round(n)) > 1e-6 * max(1.0, n):
            raise _fail(
                sc.source, key, value, f"its period must be a whole number of physics.timestep_s ({dt:g} s)"
            )


def _check_sensors(sc: Scenario) -> None:
    cam = sc.sensors.camera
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


def _check_consistency(sc: Scenario) -> None:
    """Checks that involve more than one key."""
    _check_clocks(sc)
    _check_sensors(sc)
    _check_manipulator(sc)
    src, pool = sc.source, sc.pool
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


def load_scenario(path: str | Path, overrides: dict[str, Any] | None = None) -> Scenario:
    """Load and validate a scenario TOML file.

    Args:
        path: the TOML file.
        overrides: ``{"section.key": value}``; string values are parsed as TOML values.

    Raises:
        ScenarioError: a missing or unreadable file, bad TOML, or an invalid key or value.
    """
    src = str(path)
    try:
        text = Path(path).read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ScenarioError(f"{src}: no such scenario file") from None
    except (OSError, UnicodeDecodeError) as exc:
        raise ScenarioError(f"{src}: cannot read: {exc}") from None
    return scenario_from_text(text, src, overrides)


def scenario_from_text(text: str, src: str = "<memory>", overrides: dict[str, Any] | None = None) -> Scenario:
    """Validate a scenario given as TOML text (``src`` names it in messages), with overrides as
    :func:`load_scenario` takes them. A study ships the text to its workers, so a Ray node needs
    no copy of the scenario files.

    Raises:
        ScenarioError: bad TOML, or an invalid key or value.
    """
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise ScenarioError(f"{src}: not valid TOML: {exc}") from None
    for key, value in (overrides or {}).items():
        _apply_override(raw, key, value, f"{src} (override)")
    return scenario_from_dict(raw, src)
