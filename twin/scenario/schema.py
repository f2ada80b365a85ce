"""The scenario's sections: every key a typed, documented field with its allowed values.

A scenario is one TOML file with the sections below (each optional except ``[scenario]``;
every key has a default, documented on its field). :mod:`twin.scenario.loader` builds a
:class:`Scenario` from a file, :mod:`twin.scenario.rules` checks the rules over several keys,
:func:`twin.scenario.table.settings_table` lists every key. No MuJoCo here: loading a scenario
builds no world.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

from controllers.degraded import DEAD_RECKONING_SPEED_ERROR_MPS, DEGRADED_MODES
from controllers.model import ModelParams
from sensors.sonar_params import SonarParams
from twin.scenario.engine import SAFE_NAME, setting

SEED_MAX = 2**32 - 1
MAX_DURATION_S = 3600.0
MAX_OBSTACLES = 10
# The paper's planar parameters (eq. 2), the [vehicle] defaults: one source, controllers.model.
PAPER = ModelParams()
# max(m11, m22) / min(m11, m22): the anisotropic added mass is applied explicitly from the last
# step's acceleration, which diverges at any time step beyond 2 (measured: 1.91 stable, 2.09 not).
MAX_INERTIA_RATIO = 1.9
MIN_SEGMENT_M = 0.01  # consecutive waypoints closer than this make a zero-length path segment
MAX_RENDERED_HZ = 60.0  # a real overhead camera's rate at most; every frame is rendered
MIN_PING_S = 0.001  # a scanning sonar pings at most 1000 times a simulated second
# timeseries_columns (twin/run/loop.py): 30 base + 5 arm columns, 10 per obstacle (tests check this).
TIMESERIES_BASE_COLUMNS = 35
TIMESERIES_OBSTACLE_COLUMNS = 10


@dataclass(frozen=True)
class ScenarioMeta:
    """``[scenario]``: what the run is."""

    name: str = setting(
        "unnamed",
        "short name, used in outputs (runs/<name>): 1-64 of A-Z a-z 0-9 . _ -, not starting with . _ -",
        pattern=SAFE_NAME,
    )
    description: str = setting("", "free text, at most 4096 characters", max_len=4096)
    seed: int = setting(
        0, "the one seed; every noisy component gets its own generator from it", ge=0, le=SEED_MAX
    )
    duration_s: float = setting(120.0, "simulated time limit of a run (s)", gt=0.0, le=MAX_DURATION_S)


@dataclass(frozen=True)
class PhysicsConfig:
    """``[physics]``: the time step, the integrator and where the fluid forces are computed."""

    timestep_s: float = setting(0.002, "MuJoCo time step (s)", ge=0.0005, le=0.01)
    integrator: str = setting(
        "euler",
        "MuJoCo integrator: euler (fast; exact to < 1 mm for the stowed arm) or rk4 (2.5x slower; "
        "also conserves momentum while the arm moves fast)",
        choices=("euler", "rk4"),
    )
    fluid: str = setting(
        "plugin",
        "where the fluid forces and obstacle motion are computed: plugin (the native MuJoCo plugins, "
        "physics in chunks between events) or python (the reference: twin/physics/fluid.py and "
        "twin/physics/obstacles.py after every physics step)",
        choices=("plugin", "python"),
    )


@dataclass(frozen=True)
class PoolConfig:
    """``[pool]``: the tank the vehicle swims in (world frame, z up, floor at z = 0)."""

    size_m: tuple[float, float] = setting(
        (14.0, 10.0), "inner length along x and width along y (m)", gt=1.5, le=100.0
    )
    center_m: tuple[float, float] = setting((3.5, 3.8), "centre of the floor (m)", ge=-1000.0, le=1000.0)
    depth_m: float = setting(2.0, "water depth (m); the vehicle swims at half depth", ge=1.0, le=20.0)


@dataclass(frozen=True)
class VehicleConfig:
    """``[vehicle]``: the plant. Defaults are the paper's (docs/method.md §1-§2, SI units)."""

    m11: float = setting(
        PAPER.m11,
        "surge inertia incl. added mass (kg); 55 vehicle + 2.5 arm; at least the model's rigid mass",
        gt=0.0,
        le=1000.0,
    )
    m22: float = setting(
        PAPER.m22, "sway inertia incl. added mass (kg); at least the model's rigid mass", gt=0.0, le=1000.0
    )
    m33: float = setting(
        PAPER.m33,
        "yaw inertia incl. added inertia (kg m^2); at least the model's rigid inertia",
        gt=0.0,
        le=100.0,
    )
    d11: float = setting(PAPER.d11, "linear surge damping (N s/m)", ge=0.0, le=1000.0)
    d22: float = setting(PAPER.d22, "linear sway damping (N s/m)", ge=0.0, le=1000.0)
    d33: float = setting(PAPER.d33, "linear yaw damping (N m s/rad)", ge=0.0, le=100.0)
    radius_m: float = setting(0.3, "radius for collision checks (m), paper section 4.1", gt=0.0, le=2.0)
    initial_state: tuple[float, float, float, float, float, float] = setting(
        (0.0, 0.0, 0.0, 0.0, 0.0, 0.0),
        "[x m, y m, psi rad, u m/s, v m/s, r rad/s] at reset; x, y inside the pool, |psi| <= 100, "
        "|u|, |v| <= 2, |r| <= 2",
        ge=(-1000.0, -1000.0, -100.0, -2.0, -2.0, -2.0),
        le=(1000.0, 1000.0, 100.0, 2.0, 2.0, 2.0),
    )
    fin_gain_n_per_hz: float | None = setting(
        None, "thrust per fin per Hz (N/Hz); unset = the model file's", gt=0.0, le=100.0
    )
    fin_lever_arm_m: float | None = setting(
        None, "effective lateral offset of fin thrust (m); unset = the model file's", gt=0.0, le=2.0
    )
    fin_time_constant_s: float | None = setting(
        None, "first-order thrust build-up lag (s); unset = the model file's", ge=0.001, le=10.0
    )
    fin_max_hz: float | None = setting(
        None, "fin frequency limit (Hz); unset = the model file's", gt=0.0, le=100.0
    )


@dataclass(frozen=True)
class CurrentConfig:
    """``[current]``: uniform water current in the world frame.

    v_c(t) = velocity_mps + amplitude_mps * sin(2 pi t / period_s).
    """

    velocity_mps: tuple[float, float] = setting(
        (0.0, 0.0), "mean current (m/s, world x and y)", ge=-2.0, le=2.0
    )
    amplitude_mps: tuple[float, float] = setting(
        (0.0, 0.0), "amplitude of its oscillation (m/s)", ge=-2.0, le=2.0
    )
    period_s: float = setting(120.0, "period of the oscillation (s)", ge=1.0, le=1e5)


@dataclass(frozen=True)
class DisturbanceConfig:
    """``[disturbance]``: tau_d(t) in the body frame (N, N, N m), docs/method.md §2.

    tau_d = amplitude * sin(frequency * t + phase) + band-limited random part.
    """

    enabled: bool = setting(True, "switch the whole disturbance on or off")
    amplitude: tuple[float, float, float] = setting(
        (0.5, 0.4, 0.3), "sinusoid amplitudes (N, N, N m): the paper's", ge=-100.0, le=100.0
    )
    frequency_rad_s: tuple[float, float, float] = setting(
        (0.075, 0.075, 0.09), "sinusoid angular frequencies (rad/s): the paper's", ge=0.0, le=100.0
    )
    phase_rad: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), "sinusoid phases (rad)", ge=-100.0, le=100.0
    )
    random_std: tuple[float, float, float] = setting(
        (0.0, 0.0, 0.0), "std of the band-limited random part (N, N, N m)", ge=0.0, le=100.0
    )
    random_bandwidth_hz: float = setting(0.1, "upper frequency of the random part (Hz)", gt=0.0, le=10.0)


@dataclass(frozen=True)
class PathConfig:
    """``[path]``: the planner's waypoints (world frame)."""

    waypoints: tuple[tuple[float, float], ...] = setting(
        ((0.0, 0.0), (2.0, 0.0)),
        "2 to 1000 [x, y] points (m) inside the pool, consecutive points at least 0.01 m apart",
        ge=-1000.0,
        le=1000.0,
        min_len=2,
        max_len=1000,
    )
    desired_speed_mps: float = setting(0.2, "desired surge speed along the path (m/s)", gt=0.0, le=2.0)
    goal_tolerance_m: float = setting(
        0.3, "distance to the path's end that counts as reached (m)", gt=0.0, le=10.0
    )


@dataclass(frozen=True)
class ObstacleConfig:
    """``[[obstacles]]``: a kinematically moved obstacle (docs/method.md §5, §12.11-§12.12); at most
    10 of them.

    Once active, it moves at velocity_mps + w, w ~ N(0, noise_std_mps^2) per axis,
    redrawn every noise_interval_s.
    """

    name: str = setting(
        "",
        "optional name (1-64 of A-Z a-z 0-9 . _ -, not starting with . _ -); default obstacle_N",
        pattern=f"(?:{SAFE_NAME})?",
    )
    shape: str = setting("sphere", "geometry", choices=("sphere", "cylinder"))
    position_m: tuple[float, float] = setting(
        (0.0, 0.0), "start position (m, world x and y), inside the pool", ge=-1000.0, le=1000.0
    )
    radius_m: float = setting(0.2, "physical radius (m)", gt=0.0, le=2.0)
    safety_radius_m: float = setting(
        0.5, "expanded radius for safety checks (m), paper: 0.5; >= radius_m", gt=0.0, le=5.0
    )
    velocity_mps: tuple[float, float] = setting(
        (0.0, 0.0), "mean velocity once active (m/s)", ge=-2.0, le=2.0
    )
    noise_std_mps: float = setting(0.02, "std of the velocity noise per axis (m/s)", ge=0.0, le=1.0)
    noise_interval_s: float = setting(
        1.0, "how often the velocity noise is redrawn (s)", ge=0.01, le=MAX_DURATION_S
    )
    activation_distance_m: float = setting(
        3.0,
        "starts moving when the vehicle centre comes this close (m); inf = from t = 0",
        gt=0.0,
        le=100.0,
        allow_inf=True,
    )


@dataclass(frozen=True)
class ControllerConfig:
    """``[controller]``: the paper's stack (docs/method.md §4-§9). Model and fin values left
    unset are the plant's, so a model mismatch is always a deliberate setting."""

    use_eso: bool = setting(
        True, "feed ESO velocities and disturbances to the NMPC (off: differentiated pose, no d)"
    )
    use_prior: bool = setting(
        True, "predict obstacles over the horizon with the KF velocity (off: hold them)"
    )
    solver: str = setting(
        "sqp_codegen",
        "NMPC solver (controllers/nmpc.py), all giving IPOPT's input to ~1e-6: sqp_codegen (the "
        "default: CasADi's sqpmethod + qrqp generated as C, compiled once per problem structure "
        "and cached in $UBVMS_CACHE_DIR or ~/.cache/ubvms-twin, ~15x faster than ipopt at Nc = 1, "
        "~8x at Nc = 5; needs a C compiler the first time); sqp (the same in-process, ~2x "
        "faster); ipopt (the paper's, the reference). At Nc = 25 none is faster than ipopt",
        choices=("ipopt", "sqp", "sqp_codegen"),
    )
    ts_s: float = setting(0.2, "control period Ts (s)", ge=0.01, le=2.0)
    np: int = setting(25, "prediction horizon Np (stages)", ge=1, le=200)
    nc: int = setting(1, "free input moves Nc (1 = the paper's move blocking)", ge=1, le=200)
    qx: tuple[float, float, float, float, float, float] = setting(
        (55.0, 55.0, 5.0, 1.0, 800.0, 5.0), "state error weights [x, y, psi, u, v, r]", ge=0.0, le=1e6
    )
    qu: tuple[float, float] = setting((10.0, 25.0), "input increment weights [f_u, f_r]", ge=0.0, le=1e6)
    q_c: float = setting(
        300.0, "collision weight at the obstacle's current estimate, per stage", ge=0.0, le=1e6
    )
    q_cp: float = setting(300.0, "collision weight at its predicted position, per stage", ge=0.0, le=1e6)
    k: float = setting(10.0, "logistic sharpness of the collision cost (1/m)", gt=0.0, le=1000.0)
    r_th_m: float = setting(1.0, "base safety radius r_th (m)", gt=0.0, le=10.0)
    r_th_growth: float = setting(10.0, "r_th,i = r_th + growth * delta_i (paper: 10)", ge=0.0, le=1000.0)
    r_th_max_m: float = setting(
        math.inf,
        "upper bound of r_th,i (m); inf = the paper's unbounded growth",
        allow_inf=True,
        gt=0.0,
        le=100.0,
    )
    q_wall: float = setting(
        0.0,
        "weight of each pool wall's logistic cost, per stage, on the distance from the vehicle's "
        "centre to the wall (not the paper's: 0 = its NMPC, which knows no walls)",
        ge=0.0,
        le=1e6,
    )
    wall_distance_m: float = setting(
        0.8,
        "distance from the vehicle's centre to a wall where its cost is q_wall / 2 (m; the hull's "
        "corner is 0.59 m from the centre)",
        gt=0.0,
        le=10.0,
    )
    wall_k: float = setting(20.0, "logistic sharpness of the wall cost (1/m)", gt=0.0, le=1000.0)
    r_th_rule: str = setting(
        "paper",
        "how r_th,i grows with a track's position variance delta_i (m^2): paper, r_th + r_th_growth "
        "* delta_i; sigma, r_th + r_th_sigma * sqrt(delta_i) (that many standard deviations, m)",
        choices=("paper", "sigma"),
    )
    r_th_sigma: float = setting(
        2.0, "standard deviations added to r_th for r_th_rule = sigma", ge=0.0, le=20.0
    )
    r_th_reach_speed_mps: float = setting(
        0.0,
        "r_th,i grows at least by this speed x the time since the track's last measurement (m/s; "
        "an obstacle that may start moving unseen; 0 = the paper's, off)",
        ge=0.0,
        le=10.0,
    )
    kf_start_gap_noise: str = setting(
        "held",
        "the two-scan start's velocity variance for the change over the gap dt: held, (kf_accel_std "
        "dt / 2)^2 (an acceleration held over the half gap); filter, kf_accel_std^2 Ts dt / 2 (the "
        "filter's own white acceleration, predicted every Ts)",
        choices=("held", "filter"),
    )
    kf_start_velocity_std: float = setting(
        0.2, "velocity std of a new track until its second look starts its velocity (m/s)", gt=0.0, le=10.0
    )
    reference_lead_m: float = setting(
        0.0,
        "how far the horizon reference may run ahead of the closest path point (m); 0 = the paper's "
        "closest-point target, which never passes a static obstacle on the path (set e.g. 2.0 then; "
        "it makes the vehicle cut corners)",
        ge=0.0,
        le=20.0,
    )
    eso_gains: str = setting(
        "bandwidth", "ESO gains: printed (the paper's l1..l9) or bandwidth", choices=("printed", "bandwidth")
    )
    eso_bandwidth_rad_s: tuple[float, float, float] = setting(
        (1.2, 0.8, 0.8),
        "ESO bandwidths [yaw, surge, sway] (rad/s) for eso_gains = bandwidth",
        gt=0.0,
        le=20.0,
    )
    eso_lambda: float = setting(1.0, "tanh slope lambda of the ESOs", gt=0.0, le=100.0)
    kf_accel_std: float = setting(0.05, "KF white-acceleration process noise (m/s^2)", gt=0.0, le=10.0)
    kf_meas_std_m: float = setting(0.05, "KF position measurement noise (m)", gt=0.0, le=10.0)
    kf_maneuver_nis: float | None = setting(
        None,
        "restart a track from its last two measurements when a measurement's normalised innovation "
        "squared exceeds this (13.8 = chi-square 99.9 %, 2 dof); unset = off",
        gt=0.0,
        le=1e6,
    )
    m11: float | None = setting(None, "model surge inertia (kg); unset = the plant's", gt=0.0, le=1000.0)
    m22: float | None = setting(None, "model sway inertia (kg); unset = the plant's", gt=0.0, le=1000.0)
    m33: float | None = setting(None, "model yaw inertia (kg m^2); unset = the plant's", gt=0.0, le=100.0)
    d11: float | None = setting(None, "model surge damping (N s/m); unset = the plant's", ge=0.0, le=1000.0)
    d22: float | None = setting(None, "model sway damping (N s/m); unset = the plant's", ge=0.0, le=1000.0)
    d33: float | None = setting(None, "model yaw damping (N m s/rad); unset = the plant's", ge=0.0, le=100.0)
    fin_gain_n_per_hz: float | None = setting(
        None, "believed fin gain (N/Hz); unset = the plant's", gt=0.0, le=100.0
    )
    fin_lever_arm_m: float | None = setting(
        None, "believed fin lever arm (m); unset = the plant's", gt=0.0, le=2.0
    )
    max_failed_solves: int = setting(
        5,
        "failed or late NMPC solves in a row (each applies the previous plan's next input) after "
        "which the fins stop until a solve succeeds in time (degraded_mode = avoid: the evasive plan)",
        ge=1,
        le=10000,
    )
    pose_timeout_s: float = setting(
        1.0,
        "the fins stop while the last pose is older than this (s; degraded_mode = avoid: dead "
        "reckoning); the ESO coasts before",
        gt=0.0,
        le=3600.0,
    )
    degraded_mode: str = setting(
        "stop",
        "what the two limits above do: stop, the fins stop (the paper's); avoid, dead reckoning on "
        "the ESO while the pose is older than pose_timeout_s (the NMPC solves on, every r_th grown "
        f"by {DEAD_RECKONING_SPEED_ERROR_MPS} m/s x the pose's age), and after the failed solves a "
        "short evasive plan: of a few inputs held for 3 s on the model, the one that stays outside "
        "every track's predicted safety circle and gets nearest the path ahead (without the ESO "
        "an old pose still stops the fins)",
        choices=DEGRADED_MODES,
    )
    enforce_wall_deadline: bool = setting(
        False,
        "also take a solve whose measured wall time exceeds Ts as late (this machine's timing, so "
        "runs are no longer repeatable); off: every solve is timed and overruns only counted",
    )


@dataclass(frozen=True)
class CameraConfig:
    """``[sensors.camera]``: the overhead pose camera. ``ideal`` reports the true pose plus
    Gaussian noise; ``rendered`` renders the pool's overhead camera offscreen and measures the
    pose from the vehicle's ArUco marker in the image (sensors/camera.py)."""

    mode: str = setting(
        "ideal",
        "ideal: truth + Gaussian noise; rendered: MuJoCo frames + ArUco",
        choices=("ideal", "rendered"),
    )
    rate_hz: float | None = setting(None, "frame rate (Hz); unset: 50 ideal, 10 rendered", ge=1.0, le=500.0)
    latency_s: float | None = setting(
        None, "capture to delivery (s); unset: 0 ideal, 0.05 rendered", ge=0.0, le=1.0
    )
    noise_std: tuple[float, float, float] = setting(
        (0.002, 0.002, 0.0035), "ideal: pose noise std [x m, y m, psi rad]", ge=0.0, le=1.0
    )
    width: int = setting(
        1280, "rendered: image width (px), 4:3 with height, 640 to the offscreen 1280", ge=640, le=1280
    )
    height: int = setting(960, "rendered: image height (px), 480 to the offscreen 960", ge=480, le=960)
    image_noise_std: float = setting(
        2.0, "rendered: Gaussian pixel noise (8-bit grey levels)", ge=0.0, le=60.0
    )
    blur_sigma_px: float = setting(
        0.0, "rendered: Gaussian optical blur sigma (px); 0 = sharp", ge=0.0, le=10.0
    )
    roi_px: int = setting(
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

    mode: str = setting(
        "ideal", "ideal: truth + noise per scan; scanning: ray-cast pings", choices=("ideal", "scanning")
    )
    scan_period_s: float | None = setting(
        None,
        "time per scan (s); unset: 2 ideal, derived from the step when scanning",
        ge=0.05,
        le=600.0,
    )
    range_m: float | None = setting(None, "maximum range (m); unset: 8 ideal, 4 scanning", ge=0.5, le=50.0)
    noise_std_m: float = setting(0.05, "ideal: position noise std per axis (m)", ge=0.0, le=5.0)
    step_deg: float | None = setting(
        None, "scanning: head step per ping (deg); unset: 3.6 (4 grad)", ge=0.1, le=10.0
    )
    sector_deg: float = setting(
        360.0, "scanning: sector centred on the bow (deg); 360 = full turns", gt=0.0, le=360.0
    )
    beam_h_deg: float = setting(2.0, "scanning: horizontal beam width (deg)", gt=0.0, le=30.0)
    beam_v_deg: float = setting(25.0, "scanning: vertical beam width (deg)", gt=0.0, le=90.0)
    rays_h: int = setting(3, "scanning: rays across the beam horizontally", ge=1, le=50)
    rays_v: int = setting(7, "scanning: rays across the beam vertically", ge=1, le=50)
    sound_speed_mps: float = setting(1500.0, "scanning: speed of sound (m/s)", ge=1300.0, le=1700.0)
    ping_overhead_s: float = setting(
        0.0223, "scanning: per-ping overhead (s); Ping360: 10 s per turn at 1 grad, 2 m", ge=0.0, le=1.0
    )
    bin_m: float = setting(0.025, "scanning: range bin (m)", ge=0.001, le=1.0)
    range_noise_std_m: float = setting(0.01, "scanning: additive range noise std (m)", ge=0.0, le=1.0)
    range_noise_frac: float = setting(
        0.005, "scanning: multiplicative range noise std (fraction)", ge=0.0, le=0.5
    )
    wall_margin_m: float = setting(
        0.35, "scanning: echoes this close to the pool's walls are walls (m)", ge=0.0, le=5.0
    )
    cluster_eps_m: float = setting(
        0.3, "scanning: echoes closer than this form one object (m)", gt=0.0, le=5.0
    )
    min_returns: int = setting(2, "scanning: echoes an object needs to be reported", ge=1, le=1000)
    delivery: str = setting(
        "scan",
        "scanning: when the detector reports an object: scan, all at the end of each scan; object, "
        "each as soon as the beam has passed it (two beam widths with no echo from it)",
        choices=("scan", "object"),
    )
    gate_m: float = setting(
        1.0, "scanning: a detection farther than this from every track starts a new one (m)", gt=0.0, le=20.0
    )
    gate_sigma: float = setting(
        0.0,
        "scanning: the gate grows by this many of the track's position standard deviations (0: gate_m alone)",
        ge=0.0,
        le=20.0,
    )
    track_timeout_scans: float = setting(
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
    draw comes from its own generator split from the seed (twin/run/faults.py)."""

    drop_probability: float = setting(
        0.0, "each frame is lost on the link with this probability", ge=0.0, le=1.0
    )
    latency_spike_probability: float = setting(
        0.0, "each frame arrives latency_spike_s late with this probability (out of order)", ge=0.0, le=1.0
    )
    latency_spike_s: float = setting(0.5, "the extra delay of a late frame (s)", gt=0.0, le=60.0)
    blackout_window_s: tuple[float, float] | None = setting(
        None,
        "[from, until] (s): no frame arrives in this window; unset = none",
        ge=0.0,
        le=MAX_DURATION_S,
        allow_inf=True,
    )
    occlusion_fraction: float = setting(
        0.0,
        "rendered camera only: this fraction of the marker's side covered from its stern edge by a "
        "strip of the floor's grey (a cable, the arm) in every frame of occlusion_window_s",
        ge=0.0,
        le=1.0,
    )
    occlusion_window_s: tuple[float, float] | None = setting(
        None,
        "[from, until] (s) of the occlusion; unset = the whole run",
        ge=0.0,
        le=MAX_DURATION_S,
        allow_inf=True,
    )


@dataclass(frozen=True)
class SonarFaults:
    """``[faults.sonar]``: what the sonar's head, link and the water throw at the vehicle."""

    miss_probability: float = setting(
        0.0, "each scan is lost whole (no echo of it arrives) with this probability", ge=0.0, le=1.0
    )
    clutter_per_scan: float = setting(
        0.0,
        "false returns per scan (Poisson mean), each an echo at a random bearing and a range "
        "uniform in [0.3 m, range]",
        ge=0.0,
        le=100.0,
    )
    blind_sector_deg: tuple[float, float] | None = setting(
        None,
        "[from, to] head angle (deg, body frame, + to port, counter-clockwise from 'from' to 'to') "
        "where the sonar sees nothing; unset = none",
        ge=-180.0,
        le=180.0,
    )
    stuck_window_s: tuple[float, float] | None = setting(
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

    stuck_fin: str = setting(
        "none", "the fin that sticks from stuck_from_s", choices=("none", "left", "right")
    )
    stuck_hz: float = setting(0.0, "the frequency the stuck fin keeps (Hz; 0 = stalled)", ge=-100.0, le=100.0)
    stuck_from_s: float = setting(0.0, "when the fin sticks (s)", ge=0.0, le=MAX_DURATION_S)
    thrust_gain: float = setting(
        1.0, "both fins' thrust times this from thrust_loss_from_s (1 = none)", ge=0.0, le=1.0
    )
    thrust_loss_from_s: float = setting(0.0, "when the thrust is lost (s)", ge=0.0, le=MAX_DURATION_S)


@dataclass(frozen=True)
class WaterFaults:
    """``[faults.water]``: a current step or gust the ESOs' disturbance bound does not assume."""

    current_step_mps: tuple[float, float] = setting(
        (0.0, 0.0),
        "added to the water current in current_step_window_s (m/s, world x and y)",
        ge=-2.0,
        le=2.0,
    )
    current_step_window_s: tuple[float, float] = setting(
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

    max_iter: int | None = setting(
        None, "every solve in max_iter_window_s is cut at this many iterations; unset = none", ge=1, le=1000
    )
    max_iter_window_s: tuple[float, float] | None = setting(
        None,
        "[from, until] (s) of the iteration limit; unset = the whole run",
        ge=0.0,
        le=MAX_DURATION_S,
        allow_inf=True,
    )
    nan_probability: float = setting(
        0.0,
        "each solve gets a NaN in its parameters (the state estimate) with this probability",
        ge=0.0,
        le=1.0,
    )
    slow_probability: float = setting(
        0.0, "each solve takes slow_solve_s (past the deadline Ts) with this probability", ge=0.0, le=1.0
    )
    slow_solve_s: float = setting(
        0.5,
        "how long a slow solve takes (s of the vehicle's computer); must exceed controller.ts_s",
        gt=0.0,
        le=60.0,
    )


@dataclass(frozen=True)
class FaultsConfig:
    """``[faults]``: faults injected at run time, all off by default (twin/run/faults.py). Each
    fires over a time window or with a probability, from its own generator split from the seed;
    summary.json's ``faults`` object counts what fired and what the autopilot did."""

    camera: CameraFaults = field(default_factory=CameraFaults)
    sonar: SonarFaults = field(default_factory=SonarFaults)
    fins: FinFaults = field(default_factory=FinFaults)
    water: WaterFaults = field(default_factory=WaterFaults)
    solver: SolverFaults = field(default_factory=SolverFaults)


@dataclass(frozen=True)
class RecordingConfig:
    """``[recording]``: what ``twin run`` writes to its Rerun recording (twin/io/recording.py)."""

    camera_rate_hz: float = setting(
        1.0, "overhead camera frames per simulated second; 0 = none", ge=0.0, le=50.0
    )
    camera_width: int = setting(640, "width of the recorded frames (px), 4:3, at most 1280", ge=64, le=1280)
    jpeg_quality: int = setting(80, "JPEG quality of the recorded frames (1-100)", ge=1, le=100)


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

    t_s: float = setting(
        0.0,
        "simulated time the targets are applied at (s); entries in increasing order",
        ge=0.0,
        le=MAX_DURATION_S,
    )
    shoulder_yaw: float | None = setting(
        None, "shoulder yaw target (rad, [-1.57, 1.57], about the vertical); unset = unchanged"
    )
    shoulder_pitch: float | None = setting(
        None, "shoulder pitch target (rad, [-1.75, 0.2], - = forward, out in front); unset = unchanged"
    )
    elbow: float | None = setting(None, "elbow target (rad, [-2.9, 0.1], - = unfolding); unset = unchanged")
    wrist_roll: float | None = setting(None, "wrist roll target (rad, [-3.14, 3.14]); unset = unchanged")
    gripper: float | None = setting(None, "finger opening target (m, [0, 0.03]); unset = unchanged")

    def joints(self) -> dict[str, float]:
        """The targets this entry sets, by joint (the keywords of ``Twin.set_arm_targets``)."""
        return {j: getattr(self, j) for j in ARM_RANGES if getattr(self, j) is not None}


@dataclass(frozen=True)
class ManipulatorConfig:
    """``[manipulator]``: a schedule of joint targets for the arm's position servos during a run
    (twin/run/loop.py). Each servo follows its target through a 0.5 s first-order smoothing. The arm's
    reaction on the hull is a disturbance the controller's model does not know. Entries past
    ``scenario.duration_s`` are never applied."""

    schedule: tuple[ArmTarget, ...] = setting(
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


SECTIONS: dict[str, type] = {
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
