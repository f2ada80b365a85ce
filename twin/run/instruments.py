"""The instruments on their clocks: what they measure, and the figures summary.json reports.

``PoseSensing`` runs the overhead camera (ideal or rendered): frames are captured on the
camera's clock and delivered after its latency, as time-stamped poses (or None for a frame
that gave none). ``ObstacleSensing`` runs the sonar (ideal or scanning): an ideal scan
reports every obstacle in range; a scanning sonar's pings are placed in the world with the pose
the vehicle believes at each ping's time (a real system has nothing better), and a finished
scan is handed on as anonymous world-frame detections.

Neither touches the vehicle's software: twin/run/loop.py hands the measurements to the autopilot.
The truth enters here only for the figures (pose error, false tracks).
"""

from __future__ import annotations

import dataclasses
import heapq
import math
import time
from collections.abc import Callable

import numpy as np

from sensors.camera import CameraParams, OverheadCamera
from sensors.ideal import IdealPoseCamera, IdealSonar
from sensors.measurements import PoseMeasurement
from sensors.sonar import Ping, ScanningSonar, SonarDetector
from twin.physics.sim import Twin
from twin.rng import component_rng
from twin.run.faults import CameraFaultInjector, SonarFaultInjector
from twin.scenario import Scenario

# A new track whose first detection is farther than this from every true obstacle is false.
FALSE_TRACK_DISTANCE_M = 1.0
SONAR_SITE = "ubvms/sonar"

Detection = tuple[float, float, float]  # world x (m), y (m), time stamp (s)
BelievedPose = Callable[[float], tuple[np.ndarray, np.ndarray] | None]


def camera_params(sc: Scenario) -> CameraParams:
    """The rendered camera's settings of a scenario (``[sensors.camera]``)."""
    cfg = sc.sensors.camera
    return CameraParams(
        width=cfg.width,
        height=cfg.height,
        latency_s=cfg.delay_s,
        image_noise_std=cfg.image_noise_std,
        blur_sigma_px=cfg.blur_sigma_px,
        roi_px=cfg.roi_px,
    )


class PoseSensing:
    """The overhead camera: frames on its clock, delivered after its latency."""

    def __init__(self, sc: Scenario, tw: Twin, seed: int) -> None:
        cfg = sc.sensors.camera
        self.mode = cfg.mode
        self.faults = CameraFaultInjector(sc.faults, seed)
        self._late: list[tuple[float, float, PoseMeasurement]] = []  # (delivery, capture, frame)
        rng = component_rng(seed, "sensors/camera")
        if cfg.mode == "ideal":
            self.camera: IdealPoseCamera | OverheadCamera = IdealPoseCamera(
                cfg.noise_std, rng, pose_fn=tw.truth, latency_s=cfg.delay_s
            )
        else:
            self.camera = OverheadCamera(tw.model, tw.data, camera_params(sc), rng)
        self.last_pose = np.full(3, np.nan)  # the last measured pose (for the time series)
        self._truth_at: dict[float, np.ndarray] = {}
        self._errors: list[np.ndarray] = []
        self.wall_s = 0.0  # wall time in the camera's frames (s): render, image, detection, pose

    def capture(self, t: float, truth: np.ndarray) -> None:
        """A frame is due at t (s): taken, unless a fault loses it (it is then not rendered)."""
        if self.faults.lost(t):
            return
        if isinstance(self.camera, OverheadCamera):
            self.camera.occlusion_fraction = self.faults.occlusion(t)
        self._truth_at[t] = truth[:3].copy()
        t0 = time.perf_counter()
        if isinstance(self.camera, IdealPoseCamera):
            self.camera.capture(t, truth)  # the truth of this instant, already read
        else:
            self.camera.capture(t)
        self.wall_s += time.perf_counter() - t0

    @property
    def next_delivery_s(self) -> float:
        """When the next frame is delivered (s); inf when none is pending."""
        late = self._late[0][0] if self._late else math.inf
        return min(self.camera.next_delivery_s, late)

    def deliver(self, t: float) -> list[PoseMeasurement]:
        """The frames delivered by t (s), in the order they arrive (a late frame after the ones
        that overtook it); their pose errors are kept."""
        out = self.camera.deliver(t)
        if self.faults.cfg.latency_spike_probability > 0.0:
            ready = []
            for m in out:
                extra = self.faults.extra_delay_s()
                if extra > 0.0:
                    heapq.heappush(self._late, (m.t_deliver + extra, m.t_capture, m))
                else:
                    ready.append((m.t_deliver, m.t_capture, m))
            while self._late and self._late[0][0] <= t + 1e-9:
                ready.append(heapq.heappop(self._late))
            out = [m for _, _, m in sorted(ready, key=lambda e: (e[0], e[1]))]
        for m in out:
            truth = self._truth_at.pop(m.t_capture)
            if m.pose is not None:
                e = m.pose - truth
                e[2] = (e[2] + math.pi) % (2.0 * math.pi) - math.pi
                self._errors.append(e)
                self.last_pose = m.pose.copy()
        return out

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

    def fault_figures(self) -> dict:
        """The camera's faults that are on, and how often each fired (summary.json)."""
        return self.faults.figures()

    def close(self) -> None:
        if isinstance(self.camera, OverheadCamera):
            self.camera.close()


class ObstacleSensing:
    """The sonar: scans handed on as anonymous world-frame detections."""

    def __init__(self, sc: Scenario, tw: Twin, seed: int) -> None:
        cfg = sc.sensors.sonar
        self.cfg = cfg
        self.mode = cfg.mode
        self.tw = tw
        self.false_tracks = 0
        self.detections = 0
        self._ids_seen: set[int] = set()
        # The head in the body frame (x forward, y to port, m), as the vehicle's calibration knows it.
        self.sonar_offset_m = tuple(float(v) for v in tw.model.site(SONAR_SITE).pos[:2])
        rng = component_rng(seed, "sensors/sonar")
        self.faults = SonarFaultInjector(sc.faults, seed, cfg.max_range_m)
        self._ping_in_scan = 0  # the next ping's index in the scan under way
        if cfg.mode == "ideal":
            self.sonar: IdealSonar | ScanningSonar = IdealSonar(cfg.noise_std_m, cfg.max_range_m, rng)
            self.scan_period_s = cfg.ideal_period_s
            self.scan_steps = max(1, round(self.scan_period_s / sc.physics.timestep_s))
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
                # "object": reported once the beam is two beam widths past the last echo
                release_pings=(
                    max(1, math.ceil(2.0 * params.beam_h_deg / params.step_deg))
                    if cfg.delivery == "object"
                    else None
                ),
            )
            self.scan_period_s = params.scan_period_s
            self.scan_steps = 0
        self.pings = 0
        self.wall_s = 0.0  # wall time in the sonar (s): pings or ideal scans, and the scans' detector

    @property
    def ideal(self) -> bool:
        return isinstance(self.sonar, IdealSonar)

    def next_ping_s(self) -> float:
        """The scanning sonar's next ping (s); inf for the ideal sonar (it scans on steps)."""
        return self.sonar.next_ping_s if isinstance(self.sonar, ScanningSonar) else math.inf

    def ideal_scan(self, t: float) -> list[Detection] | None:
        """An ideal scan now, at t (s): every obstacle in range, true position plus noise; None
        when a fault keeps the scan from arriving (lost, or the head stuck)."""
        assert isinstance(self.sonar, IdealSonar)
        t0 = time.perf_counter()
        truth = self.tw.truth()
        found = self.sonar.scan((truth[0], truth[1]), self.tw.obstacle_states()[:, :2])
        self.wall_s += time.perf_counter() - t0
        points = [(float(x), float(y)) for x, y in found.values()]
        if self.faults.any:
            kept = self.faults.ideal_scan(t, truth, self.sonar_offset_m, points)
            if kept is None:
                return None
            points = kept
        self.detections += len(points)
        return [(x, y, t) for x, y in points]

    def pings_due(
        self, t: float, believed_pose: BelievedPose
    ) -> tuple[list[tuple[Ping, tuple[float, float, float]]], list[list[Detection]]]:
        """The scanning sonar's pings due by t (s), each placed with the pose the vehicle believes
        at its time (none before the first pose), and the scans they finished.

        Returns:
            (ping, believed pose) for every ping placed, and each finished scan's detections.
        """
        t0 = time.perf_counter()
        try:
            return self._pings_due(t, believed_pose)
        finally:
            self.wall_s += time.perf_counter() - t0

    def _pings_due(
        self, t: float, believed_pose: BelievedPose
    ) -> tuple[list[tuple[Ping, tuple[float, float, float]]], list[list[Detection]]]:
        assert isinstance(self.sonar, ScanningSonar)
        placed, scans = [], []
        faults = self.faults if self.faults.any else None
        if faults is not None:
            self.sonar.hold_head = faults.stuck_at(t)
        for ping in self.sonar.step(t):
            self.pings += 1
            if faults is not None:
                ping = self._faulty(ping, faults)
            bp = believed_pose(ping.t)
            if bp is not None:
                p = bp[0]
                believed = (float(p[0]), float(p[1]), float(p[2]))
                self.detector.add(ping, believed)
                placed.append((ping, believed))
                early = self.detector.release()  # [] unless delivery = "object"
                if early:
                    self.detections += len(early)
                    scans.append([(d.x, d.y, d.t) for d in early])
            if ping.end_of_scan:
                found = self.detector.finish_scan()
                self.detections += len(found)
                scans.append([(d.x, d.y, d.t) for d in found])
        return placed, scans

    def _faulty(self, ping: Ping, faults: SonarFaultInjector) -> Ping:
        """A scanning ping after the faults (a lost scan, the blind sector, clutter)."""
        if self._ping_in_scan == 0:
            faults.new_scan(self.sonar.params.pings_per_scan)
        if self.sonar.hold_head:
            faults.stuck += 1
        index = self._ping_in_scan
        self._ping_in_scan = 0 if ping.end_of_scan else index + 1
        p = self.sonar.params
        ranges, strength = faults.ping_echoes(
            index, ping.angle_rad, ping.ranges_m, ping.strength, p.bin_m, p.rays_h * p.rays_v
        )
        if ranges is ping.ranges_m:
            return ping
        return dataclasses.replace(ping, ranges_m=ranges, strength=strength)

    def fault_figures(self) -> dict:
        """The sonar's faults that are on, and how often each fired (summary.json)."""
        return self.faults.figures()

    def note_tracks(self, detections: list[Detection], ids: list[int]) -> None:
        """The track ids the vehicle gave a scan's detections: a new track whose first detection
        is far from every true obstacle counts as false."""
        truth = self.tw.obstacle_states()[:, :2]
        for (x, y, _), oid in zip(detections, ids, strict=True):
            if oid in self._ids_seen:
                continue
            self._ids_seen.add(oid)
            near = np.min(np.hypot(truth[:, 0] - x, truth[:, 1] - y)) if len(truth) else math.inf
            self.false_tracks += bool(near > FALSE_TRACK_DISTANCE_M)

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
