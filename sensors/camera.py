"""The overhead pose camera: offscreen-rendered frames -> ArUco marker -> (x, y, psi).

The pool's camera (`overhead` in models/pool/pool.xml) looks straight down. Frames are
rendered by MuJoCo (``mujoco.Renderer``, EGL on the CPU) at the camera's resolution; the
pose comes from the image alone: OpenCV finds the vehicle's ArUco marker (DICT_4X4_50 id 0,
0.4 m, on top of the hull; see models/ubvms/ubvms.xml),
refines its corners from the marker's contour,
and each corner's viewing ray is intersected with the marker plane. The intrinsics (focal
length from the vertical field of view, principal point at the image centre) and the
camera's pose come from the MuJoCo model, as a calibrated camera's would; the marker plane
height is the vehicle's known depth.

Region of interest. Machine-vision cameras read out a window of the sensor (ROI/AOI) at
full pixel density; the tracker here does the same. After a detection the next frame
renders only a square around the last marker position (``roi_px``, or more if the marker
needs it), through an off-axis
frustum that is exactly that window of the full image (pixel for pixel), which costs a
fraction of a full frame on a CPU renderer. A frame whose ROI misses the marker falls back
to the full frame at once (counted in ``full_frames``).

Measurements are stamped with their capture time and delivered ``latency_s`` later; a frame
in which the marker is not found is delivered as a miss (pose None): the ESO coasts.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import cv2
import mujoco
import numpy as np

from sensors.measurements import PoseMeasurement

MARKER_DICTIONARY = cv2.aruco.DICT_4X4_50
MARKER_ID = 0
MARKER_SIZE_M = 0.4  # black square, border included (models/ubvms/ubvms.xml)
MARKER_CELLS = 6  # 4 x 4 bits + a one-cell border
MARKER_SITE = "ubvms/marker"
CAMERA_NAME = "overhead"


def current_kinematics(model: mujoco.MjModel, data: mujoco.MjData, scratch: mujoco.MjData) -> mujoco.MjData:
    """``scratch`` holding the geometry of ``data``'s current state, for rendering.

    After ``mj_step`` the geom and site poses in ``data`` still belong to the state before the
    step (kinematics run at the start of a step), one step behind ``qpos``; a frame rendered from
    them would show the vehicle 2 ms late (0.8 mm at full speed). The twin's data is never
    written: the state is copied and its kinematics computed in ``scratch``.
    """
    scratch.qpos[:] = data.qpos
    scratch.mocap_pos[:] = data.mocap_pos
    scratch.mocap_quat[:] = data.mocap_quat
    scratch.time = data.time
    mujoco.mj_kinematics(model, scratch)
    mujoco.mj_camlight(model, scratch)
    return scratch


def overhead_scene(
    renderer: mujoco.Renderer,
    model: mujoco.MjModel,
    data: mujoco.MjData,
    scratch: mujoco.MjData,
    camera: int | str = CAMERA_NAME,
) -> None:
    """Load ``renderer``'s scene with the overhead camera's view of ``data``'s current state.

    A diffusely lit indoor pool seen from above: no shadow map (50 ms a frame on the CPU
    renderer for a shadow 1 m below the marker), no reflections, no sky.
    """
    renderer.update_scene(current_kinematics(model, data, scratch), camera=camera)
    flags = renderer.scene.flags
    flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
    flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
    flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False


def marker_pattern(marker_id: int = MARKER_ID) -> np.ndarray:
    """The marker's cells as OpenCV draws them: (6, 6) bool, True = black, row 0 = top."""
    d = cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY)
    return cv2.aruco.generateImageMarker(d, marker_id, MARKER_CELLS, borderBits=1) < 128


@dataclass(frozen=True)
class CameraParams:
    """The overhead camera's settings (``[sensors.camera]`` with mode = "rendered"). The frame
    clock is the caller's: it calls ``capture`` when a frame is due."""

    width: int = 1280  # image width (px); the model's offscreen buffer bounds it
    height: int = 960  # image height (px)
    latency_s: float = 0.05  # capture to delivery (s): exposure, read-out, link, detection
    image_noise_std: float = 2.0  # Gaussian pixel noise (8-bit grey levels)
    blur_sigma_px: float = 0.0  # Gaussian optical blur (px); 0 = sharp
    roi_px: int = 128  # least side of the tracking window (px); 0 = always the full frame


class OverheadCamera:
    """Renders the overhead camera from the twin's MjData and measures the vehicle's pose."""

    def __init__(
        self, model: mujoco.MjModel, data: mujoco.MjData, params: CameraParams, rng: np.random.Generator
    ) -> None:
        self.model, self.data, self.params = model, data, params
        self._rng = rng
        cam_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_CAMERA, CAMERA_NAME)
        site_id = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, MARKER_SITE)
        if cam_id < 0 or site_id < 0:
            raise ValueError(f"the model has no camera {CAMERA_NAME!r} or no site {MARKER_SITE!r}")
        w, h = params.width, params.height
        vis = model.vis.global_
        if w > vis.offwidth or h > vis.offheight:
            raise ValueError(
                f"sensors.camera.width x height = {w} x {h}: allowed up to the model's offscreen buffer "
                f"{vis.offwidth} x {vis.offheight}"
            )
        self._cam_id = cam_id
        # Calibration from the model: a pinhole with square pixels; MuJoCo's frustum spans the
        # image edges, so the optical axis is at (w/2, h/2) in edge coordinates, i.e. at
        # (w/2 - 1/2, h/2 - 1/2) in OpenCV's pixel-centre coordinates.
        self.focal_px = (h / 2.0) / math.tan(math.radians(float(model.cam_fovy[cam_id])) / 2.0)
        self.principal_px = np.array([w / 2.0 - 0.5, h / 2.0 - 0.5])
        self._scratch = mujoco.MjData(model)
        now = current_kinematics(model, data, self._scratch)
        self._cam_pos = now.cam_xpos[cam_id].copy()
        # Camera axes in the world: MuJoCo's camera looks along -z with y up; OpenCV's looks along
        # +z with y down.
        self._r_world_cv = now.cam_xmat[cam_id].reshape(3, 3) @ np.diag([1.0, -1.0, -1.0])
        self.plane_z = float(now.site_xpos[site_id][2])  # the vehicle's known depth: the marker plane
        det_params = cv2.aruco.DetectorParameters()
        # Corners from lines fitted to the marker's contour: with cells about 5 px wide a sub-pixel
        # corner window reaches into the neighbouring cells. Measured over 40 random poses at
        # 1280 x 960 in the 14 x 13 m pool: 0.39 mm / 0.15 deg RMS (contour), 2.5 mm / 1.03 deg
        # (CORNER_REFINE_SUBPIX), 1.8 mm / 0.45 deg (none).
        det_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
        self._detector = cv2.aruco.ArucoDetector(
            cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY), det_params
        )
        self._full = mujoco.Renderer(model, h, w)
        # The window must hold the marker at any heading with a margin for the detector: at
        # least 2 sqrt(2) marker sides (its diagonal twice). A camera closer to the water (a
        # small pool) sees a bigger marker and gets a bigger window.
        self.marker_px = MARKER_SIZE_M * self.focal_px / (self._cam_pos[2] - self.plane_z)
        need = math.ceil(2.0 * math.sqrt(2.0) * self.marker_px) + 16
        roi = min(max(params.roi_px, need), w, h) if params.roi_px > 0 else 0
        self._roi_side = roi
        self._roi = mujoco.Renderer(model, roi, roi) if roi > 0 else None
        self._last_px: np.ndarray | None = None  # last marker centre (px), where the ROI goes
        self._pending: deque[PoseMeasurement] = deque()
        self.frames = 0
        self.detections = 0
        self.misses = 0
        self.full_frames = 0

    # ------------------------------------------------------------------ frames

    def _render(self, renderer: mujoco.Renderer, window: tuple[int, int, int, int] | None) -> np.ndarray:
        """Render the camera; ``window`` = (col0, row0, cols, rows) of the full image, or None."""
        overhead_scene(renderer, self.model, self.data, self._scratch, self._cam_id)
        if window is not None:
            c0, r0, cols, rows = window
            h, w = self.params.height, self.params.width
            for cam in renderer.scene.camera:
                top = cam.frustum_top  # at the near plane; the full image spans [-top, top] vertically
                pix = 2.0 * top / h
                left = -top * w / h + c0 * pix
                right = left + cols * pix
                cam.frustum_center = 0.5 * (left + right)
                cam.frustum_width = 0.5 * (right - left)  # MuJoCo's frustum width is the half-width
                cam.frustum_top = top - r0 * pix
                cam.frustum_bottom = top - (r0 + rows) * pix
        return renderer.render()

    def render_full(self) -> np.ndarray:
        """The whole frame as the camera sees it (RGB, uint8), without noise: for recordings."""
        return self._render(self._full, None).copy()

    def _degrade(self, rgb: np.ndarray) -> np.ndarray:
        """Optics and sensor: blur, then Gaussian pixel noise, as an 8-bit grey image."""
        grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
        p = self.params
        if p.blur_sigma_px > 0.0:
            grey = cv2.GaussianBlur(grey, (0, 0), p.blur_sigma_px)
        if p.image_noise_std > 0.0:
            noisy = grey.astype(np.float32) + self._rng.normal(0.0, p.image_noise_std, grey.shape).astype(
                np.float32
            )
            grey = np.clip(noisy, 0.0, 255.0).astype(np.uint8)
        return grey

    def _detect(self, grey: np.ndarray) -> np.ndarray | None:
        """The marker's four corners (4, 2) in the image it was found in, or None."""
        corners, ids, _ = self._detector.detectMarkers(grey)
        if ids is None:
            return None
        for c, i in zip(corners, ids.ravel(), strict=True):
            if int(i) == MARKER_ID:
                return c.reshape(4, 2).astype(float)
        return None

    def _window(self) -> tuple[int, int, int, int] | None:
        if self._roi is None or self._last_px is None:
            return None
        s = self._roi_side
        c0 = int(np.clip(round(self._last_px[0] - s / 2), 0, self.params.width - s))
        r0 = int(np.clip(round(self._last_px[1] - s / 2), 0, self.params.height - s))
        return c0, r0, s, s

    def measure_now(self) -> np.ndarray | None:
        """Render a frame of the current state and measure the pose: [x m, y m, psi rad] or None."""
        corners = None
        window = self._window()
        if window is not None:
            corners = self._detect(self._degrade(self._render(self._roi, window)))
            if corners is not None:
                corners = corners + np.array(window[:2], dtype=float)
        if corners is None:
            self.full_frames += 1
            corners = self._detect(self._degrade(self._render(self._full, None)))
        self.frames += 1
        if corners is None:
            self.misses += 1
            self._last_px = None
            return None
        self.detections += 1
        self._last_px = corners.mean(axis=0)
        return self._pose_from_corners(corners)

    # ------------------------------------------------------------------ geometry

    def pixel_rays(self, px: np.ndarray) -> np.ndarray:
        """World-frame viewing directions (n, 3) of pixels (n, 2) in OpenCV coordinates."""
        px = np.atleast_2d(np.asarray(px, dtype=float))
        d_cv = np.column_stack(((px - self.principal_px) / self.focal_px, np.ones(len(px))))
        return d_cv @ self._r_world_cv.T

    def _pose_from_corners(self, corners: np.ndarray) -> np.ndarray:
        """Intersect the corner rays with the marker plane; centre and heading from the square.

        OpenCV orders the corners top-left, top-right, bottom-right, bottom-left of the marker's
        own image; on the hull row 0 lies toward the bow and column 0 to port (ubvms.xml), so
        top-left is the bow-port corner.
        """
        rays = self.pixel_rays(corners)
        lam = (self.plane_z - self._cam_pos[2]) / rays[:, 2]
        p = self._cam_pos[None, :2] + lam[:, None] * rays[:, :2]  # (4, 2) world corners
        bow = 0.5 * (p[0] + p[1]) - 0.5 * (p[3] + p[2])  # stern -> bow: body +x
        port = 0.5 * (p[0] + p[3]) - 0.5 * (p[1] + p[2])  # starboard -> port: body +y
        a = math.atan2(bow[1], bow[0])
        b = math.atan2(port[1], port[0]) - math.pi / 2
        psi = math.atan2(math.sin(a) + math.sin(b), math.cos(a) + math.cos(b))  # mean of the two axes
        c = p.mean(axis=0)
        return np.array([c[0], c[1], psi])

    # ------------------------------------------------------------------ the sensor's clock

    def capture(self, t: float) -> None:
        """Take a frame of the current state at time t (s); it is delivered latency_s later."""
        pose = self.measure_now()
        self._pending.append(PoseMeasurement(t, t + self.params.latency_s, pose))

    @property
    def next_delivery_s(self) -> float:
        """When the oldest frame not yet delivered is due (s); inf when none is pending."""
        return self._pending[0].t_deliver if self._pending else math.inf

    def deliver(self, t: float) -> list[PoseMeasurement]:
        """The measurements whose delivery time has come by t (s), oldest first."""
        out = []
        while self._pending and self._pending[0].t_deliver <= t + 1e-9:
            out.append(self._pending.popleft())
        return out

    def close(self) -> None:
        """Free the renderers' GL contexts."""
        self._full.close()
        if self._roi is not None:
            self._roi.close()
