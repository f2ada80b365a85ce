"""The rendered overhead camera (sensors/camera.py): real MuJoCo frames, real OpenCV detection.

Pose accuracy is checked against the truth the frames were rendered from; the ROI against the
full frame it claims to be a window of; the marker's geoms against OpenCV's own dictionary.
"""

from __future__ import annotations

import copy
import math

import cv2
import mujoco
import numpy as np
import pytest
from conftest import ROOT

from sensors.camera import (
    MARKER_CELLS,
    MARKER_DICTIONARY,
    MARKER_SIZE_M,
    CameraParams,
    OverheadCamera,
    camera_tessellation,
    free_kept_render_contexts,
    marker_pattern,
    overhead_scene,
    visual_digest,
)
from twin.physics.sim import Twin
from twin.scenario import load_scenario


def _twin(name: str, overrides: dict | None = None) -> Twin:
    tw = Twin(load_scenario(ROOT / "scenarios" / f"{name}.toml", overrides))
    tw.reset(0)
    return tw


def _place(tw: Twin, x: float, y: float, psi: float) -> None:
    m, d = tw.model, tw.data
    for joint, value in zip(("x", "y", "yaw"), (x, y, psi), strict=True):
        d.qpos[m.joint(f"ubvms/{joint}").qposadr[0]] = value
    mujoco.mj_forward(m, d)


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


def test_marker_geoms_are_the_dictionary_marker() -> None:
    """Rasterise the black cell geoms of the vehicle model and compare with cv2.aruco's marker."""
    tw = _twin("paper_curve_1obs")
    m = tw.model
    cell = MARKER_SIZE_M / MARKER_CELLS
    grid = np.zeros((MARKER_CELLS, MARKER_CELLS), bool)
    n = 0
    for g in range(m.ngeom):
        name = mujoco.mj_id2name(m, mujoco.mjtObj.mjOBJ_GEOM, g) or ""
        if not name.startswith("ubvms/marker_cell_"):
            continue
        n += 1
        (x, y, _), (hx, hy, _) = m.geom_pos[g], m.geom_size[g]
        for i in range(MARKER_CELLS):
            for j in range(MARKER_CELLS):
                cx, cy = (2.5 - i) * cell, (2.5 - j) * cell  # row 0 at the bow, column 0 to port
                if abs(cx - x) < hx and abs(cy - y) < hy:
                    assert not grid[i, j], "overlapping cells"
                    grid[i, j] = True
    assert n > 0
    np.testing.assert_array_equal(grid, marker_pattern())


@pytest.mark.parametrize(
    ("scenario", "overrides"),
    [
        ("paper_curve_1obs", None),
        # The pool experiment's cylinder reaches the surface and would hide the marker: move it away.
        ("pool_line", {"obstacles.0.position_m": "[-1.5, -1.5]"}),
    ],
)
@pytest.mark.slow
def test_pose_error_over_random_poses(scenario: str, overrides: dict | None) -> None:
    """The issue's bar: RMS below 1 cm and 1 degree over at least 50 random poses at the default
    resolution (measured: 0.3 mm / 0.17 deg in the 14 x 13 m pool)."""
    tw = _twin(scenario, overrides)
    sc = tw.scenario
    cam = OverheadCamera(tw.model, tw.data, CameraParams(), np.random.default_rng(1))
    rng = np.random.default_rng(7)
    (cx, cy), (lx, ly) = sc.pool.center_m, sc.pool.size_m
    errors = []
    try:
        for _ in range(60):
            x = rng.uniform(cx - lx / 2 + 0.7, cx + lx / 2 - 0.7)
            y = rng.uniform(cy - ly / 2 + 0.7, cy + ly / 2 - 0.7)
            psi = rng.uniform(-math.pi, math.pi)
            _place(tw, x, y, psi)
            pose = cam.measure_now()
            assert pose is not None, f"marker not found at ({x:.2f}, {y:.2f}, {psi:.2f})"
            errors.append([pose[0] - x, pose[1] - y, _wrap(pose[2] - psi)])
    finally:
        cam.close()
    e = np.array(errors)
    rms_pos = math.sqrt(np.mean(e[:, 0] ** 2 + e[:, 1] ** 2))
    rms_psi = math.degrees(math.sqrt(np.mean(e[:, 2] ** 2)))
    assert rms_pos < 0.01, f"position RMS {rms_pos * 1000:.2f} mm"
    assert rms_psi < 1.0, f"heading RMS {rms_psi:.3f} deg"
    assert cam.detections == 60 and cam.misses == 0


def test_roi_frame_is_a_window_of_the_full_frame() -> None:
    """The off-axis ROI frustum renders exactly the pixels of the full frame it stands for."""
    tw = _twin("paper_curve_1obs")
    _place(tw, 2.0, 1.0, 0.7)
    cam = OverheadCamera(tw.model, tw.data, CameraParams(image_noise_std=0.0), np.random.default_rng(0))
    try:
        full = cam.render_full()
        side = cam._roi_side
        window = (517, 611, side, side)
        part = cam.render(window)
        with pytest.raises(ValueError, match="tracking window"):
            cam.render((517, 611, side + 1, side + 1))
    finally:
        cam.close()
    c0, r0, w, h = window
    diff = np.abs(part.astype(int) - full[r0 : r0 + h, c0 : c0 + w].astype(int))
    assert diff.max() <= 3 and diff.mean() < 0.01
    assert full.std() > 5.0  # a real image, not a blank


def _plain_frame(tw: Twin, params: CameraParams, rng: np.random.Generator) -> np.ndarray:
    """The full frame the plain way: mujoco.Renderer at the model's tessellation, a new array at
    every step, the noise from rng.normal (the camera's reference)."""
    renderer = mujoco.Renderer(tw.model, params.height, params.width)
    try:
        overhead_scene(renderer, tw.model, tw.data, mujoco.MjData(tw.model))
        rgb = renderer.render()
    finally:
        renderer.close()
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    if params.blur_sigma_px > 0.0:
        grey = cv2.GaussianBlur(grey, (0, 0), params.blur_sigma_px)
    noise = rng.normal(0.0, params.image_noise_std, grey.shape).astype(np.float32)
    return np.clip(grey.astype(np.float32) + noise, 0.0, 255.0).astype(np.uint8)


@pytest.mark.parametrize("blur", [0.0, 1.0])
def test_preallocated_frame_path_gives_the_plain_frame(blur: float) -> None:
    """With the model's own tessellation the camera's frame (its own render context, buffers
    reused, noise drawn in place) is the plain path's frame to the bit, noise included; the
    tracking window's frame equals its window of the same full frame's arithmetic."""
    tw = _twin("paper_curve_1obs")
    _place(tw, 2.0, 1.0, 0.7)
    params = CameraParams(outline_tol_px=0.0, image_noise_std=3.0, blur_sigma_px=blur)
    cam = OverheadCamera(tw.model, tw.data, params, np.random.default_rng(5))
    try:
        assert cam.tessellation == (tw.model.vis.quality.numslices, tw.model.vis.quality.numstacks)
        for _ in range(2):  # the second frame reuses the buffers
            got = cam._degrade(cam._frame(cam._full, None)).copy()
        side = cam._roi_side
        window = (517, 611, side, side)
        rgb = cam.render(window)
        state = copy.deepcopy(cam._rng)
        roi = cam._degrade(cam._frame(cam._roi, window))
    finally:
        cam.close()
    ref_rng = np.random.default_rng(5)
    _plain_frame(tw, params, ref_rng)  # the first frame's noise
    np.testing.assert_array_equal(got, _plain_frame(tw, params, ref_rng))
    grey = cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY)
    if blur > 0.0:
        grey = cv2.GaussianBlur(grey, (0, 0), blur)
    noise = state.normal(0.0, params.image_noise_std, grey.shape).astype(np.float32)
    np.testing.assert_array_equal(roi, np.clip(grey.astype(np.float32) + noise, 0.0, 255.0).astype(np.uint8))


def test_camera_tessellation_changes_no_marker_pixel_and_no_pose() -> None:
    """The camera's coarser round geoms move their outlines by at most a pixel; the marker
    (boxes) is drawn exactly as at the model's tessellation, so the poses are the same."""
    tw = _twin("paper_curve_1obs")
    q = tw.model.vis.quality
    fine = OverheadCamera(tw.model, tw.data, CameraParams(outline_tol_px=0.0), np.random.default_rng(2))
    lean = OverheadCamera(tw.model, tw.data, CameraParams(), np.random.default_rng(2))
    rng = np.random.default_rng(8)
    try:
        assert fine.tessellation == (q.numslices, q.numstacks)
        assert lean.tessellation < fine.tessellation  # the 14 x 13 m pool: (14, 8) of (28, 16)
        for _ in range(8):
            x, y, psi = rng.uniform(0.0, 7.0), rng.uniform(0.0, 9.0), rng.uniform(-math.pi, math.pi)
            _place(tw, x, y, psi)
            for _ in range(2):  # a full frame, then a tracking window
                a, b = fine.measure_now(), lean.measure_now()
                assert a is not None and b is not None
                np.testing.assert_array_equal(a, b)
            # The marker plate's pixels: its 0.48 m square's projection less 2 cm (1.4 px) and a
            # pixel at the edges.
            c, s = math.cos(psi), math.sin(psi)
            plate = [(x + c * u - s * v, y + s * u + c * v) for u, v in ((0.22, 0.22), (-0.22, 0.22))]
            plate += [(2 * x - px, 2 * y - py) for px, py in plate]
            px = np.round([_project(fine, p) for p in plate]).astype(np.int32)
            mask = np.zeros((fine.params.height, fine.params.width), np.uint8)
            cv2.fillConvexPoly(mask, px, 1)
            mask = cv2.erode(mask, np.ones((3, 3), np.uint8)).astype(bool)
            img_a, img_b = fine.render_full(), lean.render_full()
            assert mask.sum() > 800  # about 30 px square
            np.testing.assert_array_equal(img_a[mask], img_b[mask])
            assert np.any(img_a[~mask] != img_b[~mask])  # the hull and the rest did change
    finally:
        fine.close()
        lean.close()


def _project(cam: OverheadCamera, xy: tuple[float, float]) -> tuple[float, float]:
    """A point of the marker plane in the camera's pixel coordinates (OpenCV's)."""
    p = np.array([xy[0], xy[1], cam.plane_z]) - cam._cam_pos
    d = cam._r_world_cv.T @ p
    return tuple(cam.principal_px + cam.focal_px * d[:2] / d[2])


def test_tessellation_follows_the_camera_scale() -> None:
    """A camera closer to the water (the 8 x 4 m pool) sees the hull larger: finer facets. No
    tolerance keeps the model's tessellation; a coarse one gives the floor of 8 x 4."""
    far = _twin("paper_curve_1obs")
    cam = OverheadCamera(far.model, far.data, CameraParams(), np.random.default_rng(0))
    high = cam.tessellation
    cam.close()
    tw = _twin("pool_line", {"obstacles.0.position_m": "[-1.5, -1.5]"})
    q = tw.model.vis.quality
    cam = OverheadCamera(tw.model, tw.data, CameraParams(), np.random.default_rng(0))
    try:
        near = cam.tessellation
        now = mujoco.MjData(tw.model)
        mujoco.mj_forward(tw.model, now)
        args = (tw.model, now, cam._cam_id, cam.focal_px)
        assert camera_tessellation(*args, 0.0) == (q.numslices, q.numstacks)
        assert camera_tessellation(*args, 100.0) == (8, 4)
        assert camera_tessellation(*args, 0.5) >= near >= camera_tessellation(*args, 2.0)
    finally:
        cam.close()
    assert near > high  # (20, 10) against (14, 8) where the camera is higher


def test_detector_limits_keep_opencvs_corners() -> None:
    """The detectors drop candidate contours too short or too long to be the marker: the same
    corners as OpenCV's default parameters, on noisy and blurred frames, in the tracking window
    and in the full frame."""
    tw = _twin("paper_curve_1obs")
    params = CameraParams(image_noise_std=8.0, blur_sigma_px=1.0)
    cam = OverheadCamera(tw.model, tw.data, params, np.random.default_rng(4))
    plain = cv2.aruco.DetectorParameters()
    plain.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_CONTOUR
    ref = cv2.aruco.ArucoDetector(cv2.aruco.getPredefinedDictionary(MARKER_DICTIONARY), plain)
    rng = np.random.default_rng(9)
    found = 0
    try:
        for k in range(12):
            x, y, psi = rng.uniform(0.0, 7.0), rng.uniform(0.0, 9.0), rng.uniform(-math.pi, math.pi)
            _place(tw, x, y, psi)
            cam._last_px = None
            cam.measure_now()  # a full frame places the window
            view, det = (cam._full, cam._full_detector) if k < 3 else (cam._roi, cam._roi_detector)
            window = None if view is cam._full else cam._window()
            grey = cam._degrade(cam._frame(view, window))
            a, b = cam._detect(grey, det), cam._detect(grey, ref)
            assert (a is None) == (b is None)
            if a is not None:
                np.testing.assert_array_equal(a, b)
                found += 1
    finally:
        cam.close()
    assert found >= 10


def _shots(tw: Twin) -> tuple[list[np.ndarray], list]:
    """Full frames, tracking windows and measured poses of one camera at three poses."""
    cam = OverheadCamera(tw.model, tw.data, CameraParams(), np.random.default_rng(7))
    try:
        images, poses = [], []
        for x, y, psi in ((2.0, 1.0, 0.7), (2.05, 1.02, 0.72), (9.0, 8.0, -2.5)):
            _place(tw, x, y, psi)
            images.append(cam.render_full())
            images.append(cam.render((517, 611, cam._roi_side, cam._roi_side)))
            poses.append(cam.measure_now())
    finally:
        cam.close()
    return images, poses


def test_kept_render_contexts_draw_what_new_ones_draw() -> None:
    """A camera takes the render contexts the last camera of the same visuals gave back (another
    seed's world: another model), and draws and measures with them exactly what new contexts
    give; a world whose visuals differ (another pool) makes its own."""
    from sensors import camera

    free_kept_render_contexts()
    made = camera._VIEWS.made
    first = _twin("paper_curve_1obs")
    new_images, new_poses = _shots(first)
    assert camera._VIEWS.made == made + 2  # the full frame's and the tracking window's
    second = _twin("paper_curve_1obs")
    second.reset(1)  # another seed: the native plugins' draws, a new model
    assert second.model is not first.model
    assert visual_digest(second.model) == visual_digest(first.model)
    reused = camera._VIEWS.reused
    kept_images, kept_poses = _shots(second)
    assert camera._VIEWS.made == made + 2 and camera._VIEWS.reused == reused + 2
    assert all(np.array_equal(a, b) for a, b in zip(new_images, kept_images, strict=True))
    assert all(p is not None for p in new_poses)
    assert all(np.array_equal(a, b) for a, b in zip(new_poses, kept_poses, strict=True))
    assert new_images[0].std() > 5.0  # real frames, not blanks
    other = _twin("pool_line")  # an 8 x 4 m pool: another floor, another context
    assert visual_digest(other.model) != visual_digest(first.model)
    _shots(other)
    assert camera._VIEWS.made == made + 4
    changed = copy.copy(first.model)
    changed.tex_data[0] ^= 1  # one texel's bit: a context made for the old texture would lie
    assert visual_digest(changed) != visual_digest(first.model)
    free_kept_render_contexts()


def test_tracking_uses_the_roi_and_recovers_from_a_jump() -> None:
    tw = _twin("paper_curve_1obs")
    cam = OverheadCamera(tw.model, tw.data, CameraParams(), np.random.default_rng(0))
    try:
        for k in range(5):  # moving slowly: the window follows
            _place(tw, 1.0 + 0.03 * k, 2.0, 0.3)
            assert cam.measure_now() is not None
        assert cam.full_frames == 1  # only the first frame needed the whole image
        _place(tw, 6.0, 7.0, -2.0)  # far outside the window: falls back to the full frame
        pose = cam.measure_now()
        assert pose is not None and abs(pose[0] - 6.0) < 0.01
        assert cam.full_frames == 2
    finally:
        cam.close()


def test_a_frame_without_the_marker_is_a_miss() -> None:
    """Heavy blur wipes out the 5 px cells: no pose, counted as a miss, and delivered as one."""
    tw = _twin("paper_curve_1obs")
    _place(tw, 2.0, 1.0, 0.0)
    cam = OverheadCamera(tw.model, tw.data, CameraParams(blur_sigma_px=6.0), np.random.default_rng(0))
    try:
        cam.capture(1.0)
        assert cam.deliver(1.0 + cam.params.latency_s / 2) == []  # not yet: latency
        (m,) = cam.deliver(1.0 + cam.params.latency_s)
    finally:
        cam.close()
    assert m.pose is None and m.t_capture == 1.0
    assert cam.misses == 1 and cam.detections == 0 and cam.frames == 1


def test_noise_and_blur_degrade_but_stay_within_a_centimetre() -> None:
    """Sensor noise of 8 grey levels and 1 px blur: still found, still sub-centimetre."""
    tw = _twin("paper_curve_1obs")
    params = CameraParams(image_noise_std=8.0, blur_sigma_px=1.0, roi_px=0)
    cam = OverheadCamera(tw.model, tw.data, params, np.random.default_rng(3))
    rng = np.random.default_rng(11)
    errs = []
    try:
        for _ in range(20):
            x, y, psi = rng.uniform(0.0, 7.0), rng.uniform(0.0, 9.0), rng.uniform(-math.pi, math.pi)
            _place(tw, x, y, psi)
            pose = cam.measure_now()
            if pose is not None:
                errs.append(math.hypot(pose[0] - x, pose[1] - y))
    finally:
        cam.close()
    assert len(errs) >= 18
    assert math.sqrt(np.mean(np.square(errs))) < 0.01


def test_resolution_beyond_the_offscreen_buffer_is_refused() -> None:
    tw = _twin("paper_curve_1obs")
    with pytest.raises(ValueError, match="offscreen buffer"):
        OverheadCamera(tw.model, tw.data, CameraParams(width=2000), np.random.default_rng(0))


# ---------------------------------------------------------------------- the occlusion fault


def _strip_px(cam: OverheadCamera, x: float, y: float, psi: float, fraction: float) -> np.ndarray:
    """The occluder's corners in the full image, from the pose the test placed (the truth):
    ``fraction`` of the black square's side from its stern edge (body -x), across its width."""
    h, c, s = MARKER_SIZE_M / 2, math.cos(psi), math.sin(psi)
    uv = [(-h, h), (-h + fraction * MARKER_SIZE_M, h), (-h + fraction * MARKER_SIZE_M, -h), (-h, -h)]
    return np.array([_project(cam, (x + c * u - s * v, y + s * u + c * v)) for u, v in uv])


def _polygon_mask(shape: tuple[int, int], px: np.ndarray, grow_px: float) -> np.ndarray:
    """Pixels whose centres lie inside the convex polygon ``px`` grown by ``grow_px``."""
    rows, cols = np.mgrid[: shape[0], : shape[1]]
    inside = np.ones(shape, bool)
    centre = px.mean(axis=0)
    for a, b in zip(px, np.roll(px, -1, axis=0), strict=True):
        n = np.array([b[1] - a[1], a[0] - b[0]]) / math.hypot(*(b - a))
        n = n if n @ (centre - a) < 0 else -n  # outward
        inside &= (cols - a[0]) * n[0] + (rows - a[1]) * n[1] <= grow_px
    return inside


def _counters(cam: OverheadCamera) -> np.ndarray:
    return np.array([cam.frames, cam.detections, cam.misses, cam.occluded_frames, cam.full_frames])


def test_no_occlusion_is_the_camera_without_the_fault() -> None:
    """occlusion_fraction = 0 (the default, or set): the same poses to the bit, the same random
    draws, the same counters, and the occluder is never computed."""
    tw = _twin("paper_curve_1obs")
    plain = OverheadCamera(tw.model, tw.data, CameraParams(), np.random.default_rng(3))
    zero = OverheadCamera(tw.model, tw.data, CameraParams(), np.random.default_rng(3))
    zero.occlusion_fraction = 0.3
    zero.occlusion_fraction = 0.0

    def never(*_: object) -> np.ndarray:
        raise AssertionError("occluder computed at occlusion_fraction = 0")

    zero.occluder_px = never  # type: ignore[method-assign]
    rng = np.random.default_rng(8)
    try:
        for _ in range(3):
            x, y, psi = rng.uniform(0.0, 7.0), rng.uniform(0.0, 9.0), rng.uniform(-math.pi, math.pi)
            for dx in (0.0, 0.01):  # a jump (the full frame), then a step (the tracking window)
                _place(tw, x + dx, y, psi)
                a, b = plain.measure_now(), zero.measure_now()
                assert a is not None and b is not None
                np.testing.assert_array_equal(a, b)
        assert plain._rng.bit_generator.state == zero._rng.bit_generator.state
        for name in ("frames", "detections", "misses", "full_frames"):
            assert getattr(plain, name) == getattr(zero, name)
        assert plain.full_frames == 3 and zero.occluded_frames == 0
        with pytest.raises(ValueError, match="occlusion_fraction"):
            zero.occlusion_fraction = 1.5
    finally:
        plain.close()
        zero.close()


def test_occlusion_severity_follows_the_marker_geometry() -> None:
    """The strip against the marker's cells (a cell is 1/6 of the side). 0.05 (2 cm) lies on the
    stern border row: still found, but the floor-grey strip is a gap in the black border, so the
    square's stern edge moves bowward by up to the strip (the centre by up to half of it, 1 cm,
    plus half a pixel): a surge error toward the bow, no sway error. 0.5 hides the border row
    and half the bits: every frame is a miss, in the tracking window and the full frame.
    Measured over 20 poses (a full frame and a tracking window each): 0.05 found in 40 of 40
    (6.0 mm RMS, 10 mm at most), 0.1 in 30 (19.6 mm), 0.15 and more in none."""
    tw = _twin("paper_curve_1obs")
    cam = OverheadCamera(tw.model, tw.data, CameraParams(), np.random.default_rng(1))
    half_px_m = 0.5 * MARKER_SIZE_M / cam.marker_px
    rng = np.random.default_rng(12)
    poses = [(rng.uniform(0.0, 7.0), rng.uniform(0.0, 9.0), rng.uniform(-math.pi, math.pi)) for _ in range(3)]
    try:
        for fraction in (0.0, 0.05, 0.5):
            cam.occlusion_fraction = fraction
            before = _counters(cam)
            surge, sway = [], []
            for x, y, psi in poses:
                _place(tw, x, y, psi)
                cam._last_px = None
                for _ in range(2):  # the full frame, then the tracking window
                    pose = cam.measure_now()
                    if pose is not None:
                        c, s = math.cos(psi), math.sin(psi)
                        ex, ey = pose[0] - x, pose[1] - y
                        surge.append(c * ex + s * ey)
                        sway.append(-s * ex + c * ey)
            frames, found, missed, occluded, full = _counters(cam) - before
            assert frames == 6 and found + missed == frames
            assert occluded == (frames if fraction > 0.0 else 0)
            if fraction == 0.0:
                assert missed == 0 and full == 3
                assert max(map(abs, surge + sway)) < 0.002
            elif fraction == 0.05:
                assert missed == 0 and full == 3
                assert all(0.001 < e < fraction * MARKER_SIZE_M / 2 + half_px_m for e in surge)
                assert max(map(abs, sway)) < 0.005
            else:
                assert found == 0 and missed == frames and full == frames  # every miss tries the full frame
    finally:
        cam.close()


def test_occluder_is_painted_on_the_marker() -> None:
    """The pixels the occluder changes lie on the marker's projected square and are those of its
    stern strip (projected from the placed pose, pixel centres inside); the tracking window's
    painted pixels are the full frame's in that window. Painting draws no random numbers: two
    cameras of one seed add the same noise, so the images differ only where it was painted."""
    tw = _twin("paper_curve_1obs")
    x, y, psi = 2.3, 6.1, 2.4
    _place(tw, x, y, psi)
    plain, occl = (OverheadCamera(tw.model, tw.data, CameraParams(), np.random.default_rng(6)) for _ in "ab")
    occl._last_px = np.array(_project(occl, (x, y)))  # the tracking window around the marker
    window = occl._window()
    assert window is not None
    fractions = (0.05, 0.3)
    images = []
    try:
        for fraction in fractions:
            occl.occlusion_fraction = fraction
            for win in (None, window):
                a = plain._degrade(plain._frame(plain._full if win is None else plain._roi, win)).copy()
                view = occl._frame(occl._full if win is None else occl._roi, win)
                images.append((a, occl._degrade(view, occl.occluder_px(win)).copy()))
        assert plain._rng.bit_generator.state == occl._rng.bit_generator.state
    finally:
        plain.close()
        occl.close()
    square = _strip_px(occl, x, y, psi, 1.0)  # the whole black square
    c0, r0, cols, rows = window
    for k, fraction in enumerate(fractions):
        (full_a, full_b), (roi_a, roi_b) = images[2 * k : 2 * k + 2]
        painted = full_a != full_b
        strip = _strip_px(occl, x, y, psi, fraction)
        assert not np.any(painted & ~_polygon_mask(painted.shape, square, 1.0))  # on the marker
        # The pixels whose centres lie in the strip, as the renderer draws, and no other.
        np.testing.assert_array_equal(painted, _polygon_mask(painted.shape, strip, 0.0))
        depth, across = (float(np.hypot(*(strip[j] - strip[j - 1]))) for j in (1, 2))
        assert depth == pytest.approx(fraction * across)
        assert abs(painted.sum() - depth * across) < 0.5 * (depth + across)  # the strip's area
        assert np.all((full_b[painted] >= 160) & (full_b[painted] <= 180))  # OCCLUDER_GREY, noise std 2
        np.testing.assert_array_equal(roi_a != roi_b, painted[r0 : r0 + rows, c0 : c0 + cols])


# ---------------------------------------------------------------------- the pose from the corners


def test_pose_in_plain_floats_is_numpys_pose() -> None:
    """The pose from the corners (its arithmetic in Python floats) is the NumPy formula's to the
    bit: rays on the marker plane, the axes' mean heading, the corners' mean; random squares all
    over the image, the model's camera and tilted ones."""
    tw = _twin("paper_curve_1obs")
    cam = OverheadCamera(tw.model, tw.data, CameraParams(roi_px=0), np.random.default_rng(0))
    cam.close()  # the geometry needs no rendering

    def numpy_pose(corners: np.ndarray) -> np.ndarray:
        rays = cam.pixel_rays(corners)
        lam = (cam.plane_z - cam._cam_pos[2]) / rays[:, 2]
        p = cam._cam_pos[None, :2] + lam[:, None] * rays[:, :2]
        bow = 0.5 * (p[0] + p[1]) - 0.5 * (p[3] + p[2])
        port = 0.5 * (p[0] + p[3]) - 0.5 * (p[1] + p[2])
        a = math.atan2(bow[1], bow[0])
        b = math.atan2(port[1], port[0]) - math.pi / 2
        c = p.mean(axis=0)
        return np.array([c[0], c[1], math.atan2(math.sin(a) + math.sin(b), math.cos(a) + math.cos(b))])

    rng = np.random.default_rng(13)
    square = np.array([[-1.0, -1.0], [1.0, -1.0], [1.0, 1.0], [-1.0, 1.0]])
    for k in range(3000):
        if k == 1000:  # tilted cameras, elsewhere
            cam._cam_pos = cam._cam_pos + rng.normal(0.0, 1.0, 3)
        if k >= 1000:
            cam._r_world_cv = np.linalg.qr(rng.normal(size=(3, 3)))[0]
        psi, side = rng.uniform(-math.pi, math.pi), rng.uniform(5.0, 60.0)
        rot = np.array([[math.cos(psi), -math.sin(psi)], [math.sin(psi), math.cos(psi)]])
        corners = rng.uniform(0.0, 1280.0, 2) + 0.5 * side * square @ rot.T + rng.normal(0.0, 0.3, (4, 2))
        np.testing.assert_array_equal(cam._pose_from_corners(corners), numpy_pose(corners))
