"""The hand-off from the instruments to the vehicle's software, on the instruments' clocks.

``PoseSensing`` runs the overhead camera (ideal or rendered) and feeds the ESOs with each
frame at its capture time, integrated with the inputs that were applied over the frame
interval; the controller reads the last measured pose carried to the present with the ESO's
velocity (a constant-velocity prediction over the latency, and over missed frames).
``ObstacleSensing`` runs the sonar (ideal or scanning) and feeds the Kalman tracks when a
scan completes (PAPER.md Algorithm 1, step 7).

Both keep the figures ``summary.json`` reports under ``sensors``. The truth enters here only
for those figures (pose error, false tracks), never the estimates.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import numpy as np

from controllers.eso import ExtendedStateObserver
from controllers.tracking import ObstacleTracker
from sensors.camera import CameraParams, OverheadCamera
from sensors.ideal import IdealPoseCamera, IdealSonar
from sensors.sonar import Ping, ScanningSonar, SonarDetector
from twin.rng import component_rng
from twin.scenario import Scenario
from twin.sim import Twin

# A new track whose first detection is farther than this from every true obstacle is false.
FALSE_TRACK_DISTANCE_M = 1.0
SONAR_SITE = "ubvms/sonar"


class PoseSensing:
    """Camera frames -> ESO, with the ESO's state kept at the last frame's capture time."""

    def __init__(self, sc: Scenario, tw: Twin, eso: ExtendedStateObserver, seed: int) -> None:
        cfg = sc.sensors.camera
        self.mode = cfg.mode
        rng = component_rng(seed, "sensors/camera")
        if cfg.mode == "ideal":
            self.camera: IdealPoseCamera | OverheadCamera = IdealPoseCamera(
                cfg.noise_std, rng, pose_fn=tw.truth, latency_s=cfg.delay_s
            )
        else:
            params = CameraParams(
                width=cfg.width,
                height=cfg.height,
                latency_s=cfg.delay_s,
                image_noise_std=cfg.image_noise_std,
                blur_sigma_px=cfg.blur_sigma_px,
                roi_px=cfg.roi_px,
            )
            self.camera = OverheadCamera(tw.model, tw.data, params, rng)
        self.eso = eso
        self.initialised = False
        self.t_eso = 0.0  # the time the ESO state refers to: the last frame's capture time
        self.last_pose = np.full(3, np.nan)  # the last measured pose
        self.t_measured = 0.0  # its capture time
        self._truth_at: dict[float, np.ndarray] = {}
        self._inputs: list[tuple[float, tuple[float, float]]] = [(0.0, (0.0, 0.0))]  # (since, input)
        self._errors: list[np.ndarray] = []

    def capture(self, t: float, truth: np.ndarray) -> None:
        """A frame is due at t (s)."""
        self._truth_at[t] = truth[:3].copy()
        self.camera.capture(t)

    def note_input(self, t: float, tau: np.ndarray) -> None:
        """The applied [f_u N, f_r N m] changed at time t (s). Frames arrive late; the ESO is
        integrated over each frame interval with the inputs that were applied then."""
        self._inputs.append((float(t), (float(tau[0]), float(tau[1]))))

    def _segments(self, a: float, b: float) -> list[tuple[float, float, float]]:
        """(f_u, f_r, duration) pieces of the applied input over [a, b] (s); forgets older inputs."""
        ins = self._inputs
        while len(ins) > 1 and ins[1][0] <= a:
            ins.pop(0)
        out = []
        for i, (t0, (f_u, f_r)) in enumerate(ins):
            t1 = ins[i + 1][0] if i + 1 < len(ins) else math.inf
            lo, hi = max(a, t0), min(b, t1)
            if hi > lo:
                out.append((f_u, f_r, hi - lo))
        return out

    def deliver(self, t: float) -> None:
        """Feed the frames delivered by t (s) to the ESO."""
        for m in self.camera.deliver(t):
            truth = self._truth_at.pop(m.t_capture)
            if m.pose is None:
                if self.initialised:
                    for f_u, f_r, d in self._segments(self.t_eso, m.t_capture):
                        self.eso.coast(f_u, f_r, d)
                    self.t_eso = m.t_capture
                continue
            e = m.pose - truth
            e[2] = (e[2] + math.pi) % (2.0 * math.pi) - math.pi
            self._errors.append(e)
            self.last_pose = m.pose.copy()
            self.t_measured = m.t_capture
            if not self.initialised:
                self.eso.reset(*m.pose)
                self.initialised = True
            elif m.t_capture > self.t_eso:
                self.eso.update_segments(*m.pose, self._segments(self.t_eso, m.t_capture))
            self.t_eso = m.t_capture

    def state_now(self, t: float) -> tuple[np.ndarray, np.ndarray]:
        """The last measured pose, carried from its capture time to t (s) with the ESO's velocity
        estimate, and that velocity: (pose (3,), velocity (3,)). With no latency and frames on
        the control clock this is the measured pose itself."""
        pose, vel = self.last_pose, self.eso.velocity
        dt = t - self.t_measured
        if dt > 0.0:
            c, s = math.cos(pose[2]), math.sin(pose[2])
            pose = pose + dt * np.array([c * vel[0] - s * vel[1], s * vel[0] + c * vel[1], vel[2]])
        return pose, vel

    def figures(self) -> dict:
        """The camera's figures for ``summary.json``."""
        e = np.array(self._errors) if self._errors else np.full((1, 3), np.nan)
        rms = np.sqrt(np.mean(e**2, axis=0))
        cam = self.camera
        out = {
            "mode": self.mode,
            "frames": int(cam.frames),
            "detections": int(cam.detections),
            "misses": int(cam.misses),
            "pose_rms": {"x_m": float(rms[0]), "y_m": float(rms[1]), "psi_deg": float(math.degrees(rms[2]))},
        }
        if isinstance(cam, OverheadCamera):
            out["full_frames"] = int(cam.full_frames)
        return out

    def close(self) -> None:
        if isinstance(self.camera, OverheadCamera):
            self.camera.close()


class ObstacleSensing:
    """Sonar -> Kalman tracks. ``held`` keeps each track's last sonar-updated position (the
    paper's "without priori" obstacle)."""

    def __init__(self, sc: Scenario, tw: Twin, tracker: ObstacleTracker, seed: int) -> None:
        cfg = sc.sensors.sonar
        self.cfg = cfg
        self.mode = cfg.mode
        self.tw = tw
        self.tracker = tracker
        self.held: dict[int, np.ndarray] = {}
        # Called with (ping, believed pose) for every ping placed in the world (the recording).
        self.on_ping: Callable[[Ping, tuple[float, float, float]], None] | None = None
        self.false_tracks = 0
        self.detections = 0
        # The head in the body frame (x forward, y to port, m), as the vehicle's calibration knows it.
        self.sonar_offset_m = tuple(float(v) for v in tw.model.site(SONAR_SITE).pos[:2])
        rng = component_rng(seed, "sensors/sonar")
        if cfg.mode == "ideal":
            self.sonar: IdealSonar | ScanningSonar = IdealSonar(cfg.noise_std_m, cfg.max_range_m, rng)
            self.scan_period_s = cfg.ideal_period_s
            self._n_scan = max(1, round(self.scan_period_s / sc.physics.timestep_s))
        else:
            params = cfg.device()
            self.sonar = ScanningSonar(tw.model, tw.data, params, rng, site=SONAR_SITE)
            self.detector = SonarDetector(
                sc.pool.center_m,
                sc.pool.size_m,
                sonar_offset_m=self.sonar_offset_m,
                wall_margin_m=cfg.wall_margin_m,
                cluster_eps_m=cfg.cluster_eps_m,
                min_returns=cfg.min_returns,
                bin_m=cfg.bin_m,
            )
            self.scan_period_s = params.scan_period_s
        self.pings = 0

    def step(self, k: int, t: float, pose: PoseSensing) -> None:
        """After physics step k at time t (s): run the sonar; update the tracks when a scan is done."""
        if isinstance(self.sonar, IdealSonar):
            if k % self._n_scan or k == 0:
                return
            truth = self.tw.truth()
            found = self.sonar.scan((truth[0], truth[1]), self.tw.obstacle_states()[:, :2])
            self.detections += len(found)
            if found:
                self.tracker.update(found, t)
                for i in found:
                    self.held[i] = self.tracker.tracks[i].position.copy()
            return
        for ping in self.sonar.step(t):
            self.pings += 1
            if pose.initialised:
                # The pose the vehicle believes at the ping's time: how a real system places echoes.
                p, _ = pose.state_now(ping.t)
                believed = (float(p[0]), float(p[1]), float(p[2]))
                self.detector.add(ping, believed)
                if self.on_ping is not None:
                    self.on_ping(ping, believed)
            if ping.end_of_scan:
                self._finish_scan(t)

    def _finish_scan(self, t: float) -> None:
        found = self.detector.finish_scan()
        self.detections += len(found)
        if found:
            before = set(self.tracker.tracks)
            ids = self.tracker.associate([(d.x, d.y, d.t) for d in found], self.cfg.gate_m)
            truth = self.tw.obstacle_states()[:, :2]
            for d, oid in zip(found, ids, strict=True):
                self.held[oid] = self.tracker.tracks[oid].position.copy()
                if oid not in before:
                    near = np.min(np.hypot(truth[:, 0] - d.x, truth[:, 1] - d.y)) if len(truth) else math.inf
                    self.false_tracks += bool(near > FALSE_TRACK_DISTANCE_M)
        for oid in self.tracker.drop_stale(t, self.cfg.track_timeout_scans * self.scan_period_s):
            self.held.pop(oid, None)

    def figures(self) -> dict:
        """The sonar's figures for ``summary.json``."""
        return {
            "mode": self.mode,
            "pings": int(self.pings) if self.mode == "scanning" else None,
            "scans": int(self.sonar.scans),
            "detections": int(self.detections),
            "false_tracks": int(self.false_tracks),
            "scan_period_s": float(self.scan_period_s),
        }
