"""The overhead pose camera: offscreen-rendered frames -> ArUco marker -> (x, y, psi).

The pool's camera (`overhead` in models/pool/pool.xml) looks straight down. Frames are
rendered by MuJoCo's OpenGL renderer (EGL on the CPU) at the camera's resolution; the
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

Rendering cost. On the CPU renderer (Mesa llvmpipe) a tracking-window frame's cost is mostly the
triangles drawn: at the model's 28 x 16 facets a thruster cylinder 6 px wide
cost half as much as the whole textured floor under the window. Each image size has its own GL and
MuJoCo render context (``_View``) whose round geoms (spheres, ellipsoids, cylinders, capsules)
are tessellated only as finely as this camera resolves them: every facet within
``outline_tol_px`` (1 px) of the true outline at the camera's scale (``camera_tessellation``:
14 x 8 in the 14 x 13 m pool). Boxes keep the model's subdivision (``box_quads`` = 0), so the
marker is drawn pixel for pixel as before and the poses do not change (tests/test_camera.py).
The context's offscreen buffer is the image's own size, the scene skips sites, and the frame,
its grey image and its noise live in preallocated buffers. The detector drops candidate
contours that are too short or too long to be the marker (``_CONTOUR_SIDES``).

Where a tracking window's 4-5 ms go (128 x 128 px of the 1280 x 960 image, the paper scene, a
shared 2-core machine; ``bench/bench_camera.py --breakdown``): half in ``mjr_render``, where
llvmpipe transforms, lights and bins the triangles on the calling thread, half in
``mjr_readPixels``, which waits for its threads to rasterise them. The vehicle is 70 % of it
(30 geoms; its boxes have 6 x 16 quads each, the marker's 13 among them, and the transparent
fins and flippers are drawn twice), the floor under the whole window a quarter (its trilinear
texture most of that), the frame itself (clear, read-out) 4 %. The walls and the obstacles out
of view are cheap: llvmpipe clips their triangles early. Dropping the geoms whose bounding sphere
lies outside the window's frustum was measured: exact (the same pixels, the same poses), but the
test cost more than it saved (0.04-0.07 ms a frame slower over 600 frames), so it is not done.
The rest is what the window shows; fewer of its triangles or pixels make another image
(``box_quads`` = 1: 1.1 ms less, poses moved by up to 0.3 mm; a smaller window: another
frustum, other rounding in a few pixels, other noise). The frame's other costs are the 16 384
normal draws (0.4 ms: the same numbers in the same order keep the poses), detection (0.9 ms)
and, in plain floats, the pose (0.1 ms).

Occlusion (a fault). ``occlusion_fraction`` > 0 lays a strip of uniform grey over the marker's
stern part, as a cable or the manipulator lying across it: that fraction of the black square's
side from its stern edge, across the square's width, at the square's true place in the frame
(``occluder_px``). It is painted on the rendered grey image before blur and noise (it is part of
the scene the optics and the sensor see), in both the tracking window and the full frame. 0 (the
default) is the camera without the fault: no extra work, the same random draws, the same poses.

Measurements are stamped with their capture time and delivered ``latency_s`` later; a frame
in which the marker is not found is delivered as a miss (pose None): the ESO coasts.
"""

from __future__ import annotations

import atexit
import copy
import hashlib
import math
from collections import OrderedDict, deque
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
# The occluder's grey level (8-bit): a cable or the arm over the marker seen as what lies around
# it, the pool floor or the hull. Rendered grey of the floor tiles 166 / 179 (the checker's two
# colours, both pools), of the orange hull beside the plate 125-217 (the spot light): 170, about
# the floor's mean. A constant, not a sample of the frame: no extra work, the same value in the
# window and the full frame. Against the marker's black (8) and white (255) it is neither: over
# the black border it is a gap in it, which the detector needs whole. (A near-black occluder, 40,
# merges with the border instead: measured the same poses to the bit up to 0.2 of the side, lost
# from 0.3.)
OCCLUDER_GREY = 170
# Geoms MuJoCo draws from its built-in tessellated meshes (vis.quality numslices x numstacks).
_ROUND_GEOMS = frozenset(
    int(t)
    for t in (
        mujoco.mjtGeom.mjGEOM_SPHERE,
        mujoco.mjtGeom.mjGEOM_CAPSULE,
        mujoco.mjtGeom.mjGEOM_ELLIPSOID,
        mujoco.mjtGeom.mjGEOM_CYLINDER,
    )
)
# The detector's candidates: a marker's outline has 4 x side contour points when its edges run
# along the pixel rows, 2 sqrt(2) x side at 45 degrees (the marker plane is parallel to the
# image: it has the same side everywhere). Contours outside [2, 8] sides (noise specks, the
# marker's own cells, the floor's tile lines) are dropped before the polygon fit; the marker
# never is. Measured: the same corners as OpenCV's defaults in all of 2000 tracking-window frames
# (noise 2-15 grey levels, blur 0-1.5 px, the 14 x 13 and 8 x 4 m pools), 1.4x-10x faster.
_CONTOUR_SIDES = (2.0, 8.0)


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


def camera_tessellation(
    model: mujoco.MjModel, now: mujoco.MjData, cam_id: int, focal_px: float, tol_px: float
) -> tuple[int, int]:
    """(numslices, numstacks) that draw every round geom the camera sees within ``tol_px`` of its
    true outline; never finer than the model's own ``vis.quality``; ``tol_px`` = 0 keeps it.

    A facet spanning the angle d leaves a chord r (1 - cos(d / 2)) inside a circle of radius r
    (px): the geom with the largest radius in pixels, seen from the camera at its current height
    (``now``: its kinematics), decides d. Slices span 2 pi, stacks pi (even: MuJoCo's half
    spheres and caps take numstacks / 2).
    """
    q = model.vis.quality
    slices, stacks = int(q.numslices), int(q.numstacks)
    if tol_px <= 0.0:
        return slices, stacks
    cam_z = float(now.cam_xpos[cam_id][2])
    opt = mujoco.MjvOption()
    r_px = 0.0
    for g in range(model.ngeom):
        kind, group = int(model.geom_type[g]), int(model.geom_group[g])
        if kind not in _ROUND_GEOMS or not (0 <= group < len(opt.geomgroup) and opt.geomgroup[group]):
            continue
        size = model.geom_size[g]
        r = float(max(size)) if kind == mujoco.mjtGeom.mjGEOM_ELLIPSOID else float(size[0])
        dist = cam_z - (float(now.geom_xpos[g][2]) + float(model.geom_rbound[g]))
        if dist > 0.0:
            r_px = max(r_px, r * focal_px / dist)
    if r_px <= tol_px:
        step = math.pi
    else:
        step = 2.0 * math.acos(1.0 - tol_px / r_px)
    need_slices = max(8, math.ceil(2.0 * math.pi / step))
    need_stacks = max(4, 2 * math.ceil(math.pi / (2.0 * step)))
    return min(slices, need_slices), min(stacks, need_stacks)


class _View:
    """One image size of the overhead camera: its own GL context, render context (offscreen
    buffer of exactly this size, the camera's tessellation), scene and preallocated buffers.

    ``render`` leaves the frame in ``rgb_up`` (RGB, bottom row first, as OpenGL reads it out);
    ``grey`` turns it into the top-down grey image the detector sees.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        cam_id: int,
        width: int,
        height: int,
        tessellation: tuple[int, int],
        box_quads: int = 0,
    ) -> None:
        self.width, self.height = width, height
        self._model = model
        self._gl = self._con = None
        # The render context's own copy of the model's visual settings: the twin's model (and the
        # recording's renderer) keep theirs.
        vis = copy.copy(model)
        vis.vis.global_.offwidth, vis.vis.global_.offheight = width, height
        vis.vis.quality.numslices, vis.vis.quality.numstacks = tessellation
        if box_quads > 0:
            vis.vis.quality.numquads = box_quads
        self._gl = mujoco.GLContext(width, height)
        self._gl.make_current()
        self._con = mujoco.MjrContext(vis, mujoco.mjtFontScale.mjFONTSCALE_100)
        mujoco.mjr_setBuffer(mujoco.mjtFramebuffer.mjFB_OFFSCREEN, self._con)
        self.key: tuple = ()  # what the render context was made for (_ViewPool)
        self.bind(model)
        self._option = mujoco.MjvOption()  # geom groups 0-2: pool, floor, vehicle visuals
        self._option.sitegroup[:] = 0  # sites are the modeller's markers, not surfaces
        self._camera = mujoco.MjvCamera()
        self._camera.type = mujoco.mjtCamera.mjCAMERA_FIXED
        self._camera.fixedcamid = cam_id
        self._rect = mujoco.MjrRect(0, 0, width, height)
        self.rgb_up = np.empty((height, width, 3), dtype=np.uint8)
        self._grey_up = np.empty((height, width), dtype=np.uint8)
        self.grey_buf = np.empty((height, width), dtype=np.uint8)
        # The sensor model's buffers (OverheadCamera._degrade), allocated on first use.
        self._bufs: dict[str, np.ndarray] = {}

    def bind(self, model: mujoco.MjModel) -> None:
        """Draw ``model`` from now on (a new scene): the render context stays, so ``model`` must
        have the visual assets and settings it was made from (``_ViewPool`` checks that)."""
        self._model = model
        self.scene = mujoco.MjvScene(model, maxgeom=model.ngeom + 100)
        flags = self.scene.flags
        flags[mujoco.mjtRndFlag.mjRND_SHADOW] = False
        flags[mujoco.mjtRndFlag.mjRND_REFLECTION] = False
        flags[mujoco.mjtRndFlag.mjRND_SKYBOX] = False

    def _buf(self, name: str, dtype: type) -> np.ndarray:
        b = self._bufs.get(name)
        if b is None:
            b = self._bufs[name] = np.empty((self.height, self.width), dtype=dtype)
        return b

    @property
    def blur_buf(self) -> np.ndarray:
        return self._buf("blur", np.uint8)

    @property
    def noise64(self) -> np.ndarray:
        return self._buf("noise64", np.float64)

    @property
    def noise32(self) -> np.ndarray:
        return self._buf("noise32", np.float32)

    def render(
        self, now: mujoco.MjData, window: tuple[int, int, int, int] | None, full_size: tuple[int, int]
    ) -> np.ndarray:
        """Render ``now`` (kinematics current); ``window`` = (col0, row0, cols, rows) of the full
        image of ``full_size`` = (width, height), or None for the whole image."""
        mujoco.mjv_updateScene(
            self._model, now, self._option, None, self._camera, mujoco.mjtCatBit.mjCAT_ALL, self.scene
        )
        if window is not None:
            c0, r0, cols, rows = window
            w, h = full_size
            for cam in self.scene.camera:
                top = cam.frustum_top  # at the near plane; the full image spans [-top, top] vertically
                pix = 2.0 * top / h
                left = -top * w / h + c0 * pix
                right = left + cols * pix
                cam.frustum_center = 0.5 * (left + right)
                cam.frustum_width = 0.5 * (right - left)  # MuJoCo's frustum width is the half-width
                cam.frustum_top = top - r0 * pix
                cam.frustum_bottom = top - (r0 + rows) * pix
        self._gl.make_current()
        mujoco.mjr_render(self._rect, self.scene, self._con)
        mujoco.mjr_readPixels(self.rgb_up, None, self._rect, self._con)
        return self.rgb_up

    def rgb(self) -> np.ndarray:
        """The last frame, top row first (a new array)."""
        return np.flipud(self.rgb_up).copy()

    def grey(self) -> np.ndarray:
        """The last frame as 8-bit grey, top row first (``grey_buf``, overwritten every frame)."""
        cv2.cvtColor(self.rgb_up, cv2.COLOR_RGB2GRAY, dst=self._grey_up)
        cv2.flip(self._grey_up, 0, dst=self.grey_buf)
        return self.grey_buf

    def close(self) -> None:
        """Free the render context (with its GL context current), then the GL context."""
        if self._con is not None and self._gl is not None:
            with self._gl.as_current():
                self._con.free()
        self._con = None
        if self._gl is not None:
            self._gl.free()
            self._gl = None

    def __del__(self) -> None:
        self.close()


# What a MuJoCo render context is made from: the model's textures, materials, meshes, height
# fields, skins and flexes, its planes (their grid lines are display lists) and its visual
# settings. Two models equal in all of these are drawn by the same context to the same pixels.
_VISUAL_PREFIXES = ("tex_", "mat_", "mesh_", "hfield_", "skin_", "flex_")
_VISUAL_GEOM = ("geom_type", "geom_size", "geom_dataid", "geom_matid")


def _struct_values(obj: object) -> list:
    return [(n, repr(getattr(obj, n))) for n in sorted(dir(obj)) if not n.startswith("_")]


def visual_digest(model: mujoco.MjModel) -> str:
    """A digest of everything a render context takes from ``model`` (and more: every texture,
    material, mesh, height-field, skin and flex array, the geoms' types, sizes and assets, and
    the visual settings), so that a context made for one model draws another with the same
    digest exactly as its own would."""
    h = hashlib.blake2b(digest_size=16)
    for name in sorted(n for n in dir(model) if n.startswith(_VISUAL_PREFIXES)) + list(_VISUAL_GEOM):
        value = getattr(model, name)
        if isinstance(value, np.ndarray):
            h.update(f"{name}{value.dtype}{value.shape}".encode())
            h.update(np.ascontiguousarray(value).tobytes())
    vis = model.vis
    for part in ("global_", "quality", "headlight", "map", "scale", "rgba"):
        h.update(repr(_struct_values(getattr(vis, part))).encode())
    return h.hexdigest()


class _ViewPool:
    """The render views a process keeps between cameras. Making a render context costs about
    0.9 s on the CPU renderer (its textures, 5 MB here, and display lists; measured on this
    project's 2-core machine), about a fifth of a rendered run; a study's runs of one scenario
    differ only in their seed, so a worker's next camera takes the last one's views instead.

    A view is kept for the exact context it holds (``visual_digest`` of the model, camera, size,
    tessellation, box subdivision) and taken only by a camera that would make the same one; the
    ``keep`` views last given back are kept, older ones freed. A kept view draws the same pixels
    as a new one (tests/test_camera.py)."""

    def __init__(self, keep: int = 4) -> None:
        self.keep = keep
        self._free: OrderedDict[int, _View] = OrderedDict()  # id(view) -> view, oldest first
        self.made = 0  # views made (render contexts created)
        self.reused = 0  # views taken from the kept ones

    def take(
        self,
        model: mujoco.MjModel,
        digest: str,
        cam_id: int,
        width: int,
        height: int,
        tessellation: tuple[int, int],
        box_quads: int,
    ) -> _View:
        """A view of ``model`` for these settings: a kept one if there is one, else a new one."""
        key = (digest, cam_id, width, height, tuple(tessellation), box_quads)
        for vid, view in reversed(self._free.items()):
            if view.key == key:
                del self._free[vid]
                view.bind(model)
                self.reused += 1
                return view
        view = _View(model, cam_id, width, height, tessellation, box_quads)
        view.key = key
        self.made += 1
        return view

    def give(self, view: _View) -> None:
        """Keep ``view`` for a later camera (freeing the oldest beyond ``keep``)."""
        if view._con is None or id(view) in self._free:
            return
        view._model = view.scene = None  # the model it drew is not kept alive by the pool
        self._free[id(view)] = view
        while len(self._free) > self.keep:
            self._free.popitem(last=False)[1].close()

    def __len__(self) -> int:
        return len(self._free)

    def holds(self, obj: object) -> bool:
        """Whether ``obj`` is a kept view or a kept view's GL context (for counting what a run
        left alive: these are the process's, not the run's)."""
        return any(obj is v or obj is v._gl for v in self._free.values())

    def clear(self) -> None:
        """Free every kept view's GL and render contexts."""
        while self._free:
            self._free.popitem(last=False)[1].close()


_VIEWS = _ViewPool()
atexit.register(_VIEWS.clear)  # before the GL library's own exit handlers (registered earlier)


def free_kept_render_contexts() -> None:
    """Free the render contexts this process keeps between cameras (a later camera makes new
    ones)."""
    _VIEWS.clear()


def _paint_convex(img: np.ndarray, corners: np.ndarray, value: int) -> None:
    """Paint ``value`` on the pixels of ``img`` whose centres lie inside the convex polygon
    ``corners`` (n, 2; OpenCV pixel coordinates), as MuJoCo's renderer draws (no multisampling:
    pool.xml).

    Not cv2.fillConvexPoly: it paints every pixel its outline passes through as well, about half
    a pixel all round; on a strip 1.4 px deep (5 % of the side) that is 60-85 % more pixels than
    the strip's area, and inset by half a pixel still a quarter too few at 45 degrees.
    """
    rows_n, cols_n = img.shape
    c0, r0 = np.maximum(np.floor(corners.min(axis=0)).astype(int), 0)
    c1, r1 = np.minimum(np.ceil(corners.max(axis=0)).astype(int) + 1, (cols_n, rows_n))
    if c0 >= c1 or r0 >= r1:
        return
    cols = np.arange(c0, c1, dtype=float)[None, :]
    rows = np.arange(r0, r1, dtype=float)[:, None]
    inside = np.ones((r1 - r0, c1 - c0), dtype=bool)
    centre = corners.mean(axis=0)
    for a, b in zip(corners, np.roll(corners, -1, axis=0), strict=True):
        nx, ny = b[1] - a[1], a[0] - b[0]  # a normal of the edge a -> b
        if nx * (centre[0] - a[0]) + ny * (centre[1] - a[1]) > 0.0:
            nx, ny = -nx, -ny  # outward
        inside &= (cols - a[0]) * nx + (rows - a[1]) * ny < 0.0
    img[r0:r1, c0:c1][inside] = value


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
    # Round geoms drawn within this many px of their true outline (camera_tessellation); 0 = the
    # model's own tessellation. The marker (boxes) is drawn the same either way.
    outline_tol_px: float = 1.0
    # Subdivisions of a box face per side (MuJoCo's numquads; they carry the per-vertex lighting
    # of the spot light over large faces); 0 = the model's (4). 1 draws a tracking window about
    # 1.5 ms faster here but moves grey levels by up to 1 on the marker: poses change by up to
    # 0.3 mm in 1 frame of 10, the same statistics over 20 held-out runs (the default keeps them).
    box_quads: int = 0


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
        self._site_id = site_id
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
        # The window must hold the marker at any heading with a margin for the detector: at
        # least 2 sqrt(2) marker sides (its diagonal twice). A camera closer to the water (a
        # small pool) sees a bigger marker and gets a bigger window. The marker plane is parallel
        # to the image: the marker has this size anywhere in the image.
        self.marker_px = MARKER_SIZE_M * self.focal_px / (self._cam_pos[2] - self.plane_z)
        need = math.ceil(2.0 * math.sqrt(2.0) * self.marker_px) + 16
        roi = min(max(params.roi_px, need), w, h) if params.roi_px > 0 else 0
        self._roi_side = roi
        self.tessellation = camera_tessellation(model, now, cam_id, self.focal_px, params.outline_tol_px)
        # The views (GL and render contexts) come from the process's kept ones where they fit.
        digest = visual_digest(model)
        self._full = _VIEWS.take(model, digest, cam_id, w, h, self.tessellation, params.box_quads)
        self._roi = (
            _VIEWS.take(model, digest, cam_id, roi, roi, self.tessellation, params.box_quads)
            if roi > 0
            else None
        )
        self._full_detector = self._make_detector(max(w, h))
        self._roi_detector = self._make_detector(roi) if roi > 0 else None
        self._last_px: np.ndarray | None = None  # last marker centre (px), where the ROI goes
        self._pending: deque[PoseMeasurement] = deque()
        self.frames = 0
        self.detections = 0
        self.misses = 0
        self.full_frames = 0
        self.occluded_frames = 0  # frames captured with occlusion_fraction > 0
        self.occlusion_fraction = 0.0

    @property
    def occlusion_fraction(self) -> float:
        """The fraction [0, 1] of the marker's side hidden from its stern edge (set by the harness
        before a capture); 0 = no occlusion."""
        return self._occlusion_fraction

    @occlusion_fraction.setter
    def occlusion_fraction(self, value: float) -> None:
        value = float(value)
        if not 0.0 <= value <= 1.0:
            raise ValueError(f"occlusion_fraction = {value}: allowed 0 to 1")
        self._occlusion_fraction = value

    def _make_detector(self, image_side_px: int) -> cv2.aruco.ArucoDetector:
        """The ArUco detector for images whose larger side is ``image_side_px``."""
        det_params = cv2.aruco.DetectorParameters()
        # Corners from lines fitted to the marker's contour: with cells about 5 px wide a sub-pixel
        # corner window reaches into the neighbouring cells. Measured over 40 random poses at
        # 1280 x 960 in the 14 x 13 m pool: 0.39 mm / 0.15 deg RMS (contour), 2.5 mm / 1.03 deg
        # (CORNER_REFINE_SUBPIX), 1.8 mm / 0.45 deg (none).
        det_params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
        # Candidate contours that cannot be the marker are dropped before the polygon fit
        # (OpenCV's limits are these rates times the image's larger side).
        lo, hi = (n * self.marker_px / image_side_px for n in _CONTOUR_SIDES)
        det_params.minMarkerPerimeterRate = max(det_params.minMarkerPerimeterRate, lo)
        det_params.maxMarkerPerimeterRate = min(det_params.maxMarkerPerimeterRate, hi)
        return cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY), det_params)

    # ------------------------------------------------------------------ frames

    def _frame(self, view: _View, window: tuple[int, int, int, int] | None) -> _View:
        """Render ``view`` of the current state; ``window`` = (col0, row0, cols, rows) of the full
        image, or None for the whole image."""
        now = current_kinematics(self.model, self.data, self._scratch)
        view.render(now, window, (self.params.width, self.params.height))
        return view

    def render(self, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """The frame as the camera sees it (RGB, uint8, a new array), without noise: the whole
        image, or a ``window`` (col0, row0, cols, rows) of the tracking window's size."""
        if window is None:
            return self._frame(self._full, None).rgb()
        if self._roi is None or window[2:] != (self._roi_side, self._roi_side):
            raise ValueError(f"window {window}: the tracking window is {self._roi_side} px square")
        return self._frame(self._roi, window).rgb()

    def render_full(self) -> np.ndarray:
        """The whole frame as the camera sees it (RGB, uint8), without noise."""
        return self.render(None)

    def _degrade(self, view: _View, occluder: np.ndarray | None = None) -> np.ndarray:
        """Optics and sensor: blur, then Gaussian pixel noise, as an 8-bit grey image (the view's
        buffer). The noise is N(0, std^2) from the camera's generator, drawn in place: the same
        numbers and the same image as ``rng.normal(0, std, shape)`` added in float32.

        ``occluder``: a convex polygon (n, 2) in this view's pixels (``occluder_px``) painted in
        OCCLUDER_GREY over the rendered image first, as an object in the scene; None = nothing."""
        grey = view.grey()
        if occluder is not None:
            _paint_convex(grey, occluder, OCCLUDER_GREY)
        p = self.params
        if p.blur_sigma_px > 0.0:
            cv2.GaussianBlur(grey, (0, 0), p.blur_sigma_px, dst=view.blur_buf)
            grey = view.blur_buf
        if p.image_noise_std > 0.0:
            z, noisy = view.noise64, view.noise32
            self._rng.standard_normal(out=z)
            # normal(0, std) draws 0 + std * standard_normal: the product in float64, then float32
            np.multiply(z, p.image_noise_std, out=noisy, casting="same_kind")
            noisy += grey
            # Clipped in float32, then truncated to 8 bits (as astype(uint8)) on the way out.
            np.clip(noisy, 0.0, 255.0, out=view.grey_buf, casting="unsafe")
            grey = view.grey_buf
        return grey

    def _detect(self, grey: np.ndarray, detector: cv2.aruco.ArucoDetector) -> np.ndarray | None:
        """The marker's four corners (4, 2) in the image it was found in, or None."""
        corners, ids, _ = detector.detectMarkers(grey)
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
        # Python's min/max on the rounded ints: np.clip's per-call cost is 20 us a coordinate here.
        c0 = min(max(round(float(self._last_px[0]) - s / 2), 0), self.params.width - s)
        r0 = min(max(round(float(self._last_px[1]) - s / 2), 0), self.params.height - s)
        return c0, r0, s, s

    def measure_now(self) -> np.ndarray | None:
        """Render a frame of the current state and measure the pose: [x m, y m, psi rad] or None."""
        corners = None
        occluded = self._occlusion_fraction > 0.0
        window = self._window()
        if window is not None:
            view = self._frame(self._roi, window)
            grey = self._degrade(view, self.occluder_px(window) if occluded else None)
            corners = self._detect(grey, self._roi_detector)
            if corners is not None:
                corners = corners + np.array(window[:2], dtype=float)
        if corners is None:
            self.full_frames += 1
            view = self._frame(self._full, None)
            corners = self._detect(
                self._degrade(view, self.occluder_px() if occluded else None), self._full_detector
            )
        self.frames += 1
        self.occluded_frames += int(occluded)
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

    def project_px(self, points: np.ndarray) -> np.ndarray:
        """World points (n, 3) in the full image's pixels (n, 2), OpenCV coordinates: the pinhole
        of ``pixel_rays`` the other way."""
        d_cv = (np.atleast_2d(np.asarray(points, dtype=float)) - self._cam_pos) @ self._r_world_cv
        return self.principal_px + self.focal_px * d_cv[:, :2] / d_cv[:, 2:3]

    def occluder_px(self, window: tuple[int, int, int, int] | None = None) -> np.ndarray:
        """The occluding strip's corners (4, 2) in pixels of the full image, or of ``window`` (col0,
        row0, cols, rows) of it, for the state of the last rendered frame.

        The strip covers ``occlusion_fraction`` of the black square's side (MARKER_SIZE_M, the
        square the detector finds; the cells of ubvms.xml) from its stern edge, across the
        square's width. It stays on the square: the white plate's quiet zone around it (0.04 m,
        2.9 px at 1280 x 960 in the 14 x 13 m pool) is left white. A band in OCCLUDER_GREY across
        the whole plate reads much like the hull next to it: measured over 20 poses, the same
        detection rates at every fraction (20, 15, 0 of 20 at 0.05, 0.1, 0.15). Corners from the
        marker site's pose in the frame's kinematics (``_frame``: the state the image shows), in
        the marker plane (the site: the cells' top face).
        """
        now = self._scratch  # current_kinematics of the last _frame
        h = MARKER_SIZE_M / 2.0
        bow = -h + self._occlusion_fraction * MARKER_SIZE_M  # body x of the strip's forward edge
        body = np.array([[-h, h, 0.0], [bow, h, 0.0], [bow, -h, 0.0], [-h, -h, 0.0]])
        world = now.site_xpos[self._site_id] + body @ now.site_xmat[self._site_id].reshape(3, 3).T
        px = self.project_px(world)
        if window is not None:
            px = px - np.array(window[:2], dtype=float)
        return px

    def _pose_from_corners(self, corners: np.ndarray) -> np.ndarray:
        """Intersect the corner rays with the marker plane; centre and heading from the square.

        OpenCV orders the corners top-left, top-right, bottom-right, bottom-left of the marker's
        own image; on the hull row 0 lies toward the bow and column 0 to port (ubvms.xml), so
        top-left is the bow-port corner.
        """
        # The rays, then the rest on four points in Python floats: the same IEEE operations in
        # the same order as NumPy's elementwise ones (and its sums over four rows), so the same
        # bits (tests/test_camera.py), without a dozen NumPy calls on 4 x 2 arrays.
        rays = self.pixel_rays(corners).tolist()
        ex, ey, ez = self._cam_pos.tolist()
        h = self.plane_z - ez
        p = [(ex + (h / rz) * rx, ey + (h / rz) * ry) for rx, ry, rz in rays]  # world corners
        (x0, y0), (x1, y1), (x2, y2), (x3, y3) = p
        bow = (0.5 * (x0 + x1) - 0.5 * (x3 + x2), 0.5 * (y0 + y1) - 0.5 * (y3 + y2))  # stern -> bow: +x
        port = (0.5 * (x0 + x3) - 0.5 * (x1 + x2), 0.5 * (y0 + y3) - 0.5 * (y1 + y2))  # starboard -> port
        a = math.atan2(bow[1], bow[0])
        b = math.atan2(port[1], port[0]) - math.pi / 2
        psi = math.atan2(math.sin(a) + math.sin(b), math.cos(a) + math.cos(b))  # mean of the two axes
        return np.array([(x0 + x1 + x2 + x3) / 4.0, (y0 + y1 + y2 + y3) / 4.0, psi])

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
        """Give the views back to the process's kept ones (the next camera of this model's
        visuals takes them; ``free_kept_render_contexts`` frees them). Idempotent."""
        for view in (self._full, self._roi):
            if view is not None:
                _VIEWS.give(view)
        self._full = self._roi = None
