"""The rendered overhead camera's wall time per frame, before and after, side by side.

    python bench/bench_camera.py [SCENARIO.toml] [--frames 300] [--baseline REV]
                                 [--variant FIELD=VALUE[,...]]... [--breakdown]
    python bench/bench_camera.py [SCENARIO.toml] --setup ROUNDS

One twin of the scenario; the vehicle is placed along the scenario's path at 0.2 m/s (10 frames
a second: 2 cm a frame), weaving 0.15 m across it and yawing with the weave, the obstacles
crossing at -0.15 m/s once the vehicle is within 3 m (as in the paper scenarios). Cameras of
the same seed measure every frame, in turn (the order alternating), in this process:

* before: sensors/camera.py of git revision ``--baseline`` (HEAD: the camera as committed);
* after: this tree's camera, as configured by default;
* each ``--variant``: "after" with those ``CameraParams`` fields, e.g. ``box_quads=1`` or
  ``roi_px=96`` (other pixels or other noise: for comparison only).

Without git there is no "before" column: the ratios are to "after". Each frame's time is split as
``OverheadCamera.measure_now`` spends it:

* render: kinematics, scene update, drawing and read-out (``_frame``);
* degrade: grey conversion, blur, pixel noise (``_degrade``);
* detect: ArUco detection with corner refinement (``_detect``);
* pose: corner rays on the marker plane (``_pose_from_corners``);
* other: the rest of ``measure_now`` (the window, the counters).

Printed: wall ms per frame of each (mean over the frames; and the median frame's total, which
the machine's other load moves less), CPU ms per frame (all the process's threads: llvmpipe
rasterises and OpenCV detects on two), the ratios to before, and whether each camera measured
before's poses to the bit. ``--breakdown`` first times one tracking window frame's drawing
under variants of its scene (all geoms, floor only, empty, untextured floor, headlight only),
split into ``mjr_render`` (the CPU renderer transforming and binning the triangles) and
``mjr_readPixels`` (waiting for their rasterisation).

``--setup ROUNDS`` times a run's camera set-up instead: each round builds a new seed's world
(a new model, as a study's next run does) and on it a camera with new render contexts (the kept
ones freed first) and one that takes the contexts the last camera gave back, in turn (the order
alternating); printed: the median seconds of each and their ratio.
"""

from __future__ import annotations

import argparse
import dataclasses
import importlib.util
import math
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from types import ModuleType

import mujoco
import numpy as np

from controllers.guidance import SplinePath
from sensors.camera import CameraParams, OverheadCamera, _View, free_kept_render_contexts
from twin.physics.sim import Twin
from twin.run.instruments import camera_params
from twin.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
FRAME_S = 0.1  # 10 frames a second, the scenarios' camera rate
SPEED_MPS = 0.2  # the paper's desired speed
OBSTACLE_MPS = -0.15  # along x, the paper's obstacles
ACTIVATION_M = 3.0  # obstacles start moving when the vehicle is this close
PHASES = ("render", "degrade", "detect", "pose", "other", "total")


def _baseline(rev: str) -> ModuleType | None:
    """sensors/camera.py of git revision ``rev`` as a module, or None if git cannot give it."""
    try:
        cmd = ["git", "show", f"{rev}:sensors/camera.py"]
        src = subprocess.run(cmd, cwd=ROOT, capture_output=True, check=True, text=True).stdout
    except (OSError, subprocess.CalledProcessError):
        return None
    path = Path(tempfile.mkdtemp(prefix="bench_camera_")) / "baseline_camera.py"
    path.write_text(src, encoding="utf-8")
    spec = importlib.util.spec_from_file_location("baseline_camera", path)
    assert spec is not None and spec.loader is not None
    mod = importlib.util.module_from_spec(spec)
    sys.modules[spec.name] = mod  # dataclasses look their module up
    spec.loader.exec_module(mod)
    return mod


def _poses(tw: Twin, frames: int) -> list[tuple[float, float, float, np.ndarray]]:
    """(x m, y m, psi rad, mocap positions) of each frame: along the path, weaving across it."""
    path = SplinePath(tw.scenario.path.waypoints)
    mocap0 = tw.data.mocap_pos.copy()
    moving_since = [math.inf] * len(mocap0)
    out = []
    for k in range(frames):
        t = k * FRAME_S
        x, y, psi = path.point(SPEED_MPS * t)
        weave = 0.15 * math.sin(0.4 * t)  # across the path (m); its yaw: the weave's slope
        x, y = x - weave * math.sin(psi), y + weave * math.cos(psi)
        psi += math.atan(0.15 * 0.4 * math.cos(0.4 * t) / SPEED_MPS)
        mocap = mocap0.copy()
        for i, p in enumerate(mocap0):
            if math.isinf(moving_since[i]) and math.hypot(p[0] - x, p[1] - y) < ACTIVATION_M:
                moving_since[i] = t
            mocap[i, 0] += OBSTACLE_MPS * max(0.0, t - moving_since[i])
        out.append((x, y, psi, mocap))
    return out


def _place(tw: Twin, x: float, y: float, psi: float, mocap: np.ndarray) -> None:
    m, d = tw.model, tw.data
    for joint, value in zip(("x", "y", "yaw"), (x, y, psi), strict=True):
        d.qpos[m.joint(f"ubvms/{joint}").qposadr[0]] = value
    d.mocap_pos[:] = mocap
    mujoco.mj_forward(m, d)


def _timed(cam: OverheadCamera, wall: dict[str, float], cpu: dict[str, float]) -> None:
    """Time the camera's phases into ``wall`` and ``cpu`` (s; CPU time of all the process's
    threads, llvmpipe's and OpenCV's included), by wrapping its methods on the instance."""
    for method, phase in (
        ("_frame", "render"),
        ("_degrade", "degrade"),
        ("_detect", "detect"),
        ("_pose_from_corners", "pose"),
    ):
        inner = getattr(cam, method)

        def wrapper(*args: object, _inner: Callable = inner, _phase: str = phase) -> object:
            t0, c0 = time.perf_counter(), time.process_time()
            try:
                return _inner(*args)
            finally:
                wall[_phase] += time.perf_counter() - t0
                cpu[_phase] += time.process_time() - c0

        setattr(cam, method, wrapper)


def _table(
    title: str, spent: dict[str, dict[str, float]], frames: int
) -> tuple[list[tuple[str, int]], list[tuple[str, int]]]:
    """One row per phase: ms per frame of each camera, then each one's ratio to the first's; the
    columns (name, width) for more rows."""
    names = list(spent)
    ref = names[0]
    cols = [(name, max(10, len(name)) + 2) for name in names]
    ratios = [(name, len(name) + len(ref) + 5) for name in names[1:]]
    head = "".join(f"{n:>{w}s}" for n, w in cols) + "".join(f"{n + ' / ' + ref:>{w}s}" for n, w in ratios)
    print(f"  {title:16s}{head}")
    for phase in PHASES:
        ms = {name: 1e3 * spent[name][phase] / frames for name in names}
        row = "".join(f"{ms[n]:{w}.2f}" for n, w in cols)
        row += "".join(f"{ms[n] / ms[ref]:{w}.2f}" for n, w in ratios)
        print(f"  {phase:16s}{row}")
    return cols, ratios


def _load_scene(
    view: _View, now: mujoco.MjData, window: tuple[int, int, int, int], full: tuple[int, int]
) -> None:
    """``view.render``'s scene update without its drawing: ``now``'s geoms seen through
    ``window``'s frustum (as sensors/camera.py's ``_View.render``; ``_breakdown`` checks that
    the two draw the same pixels)."""
    mujoco.mjv_updateScene(
        view._model, now, view._option, None, view._camera, mujoco.mjtCatBit.mjCAT_ALL, view.scene
    )
    c0, r0, cols, rows = window
    w, h = full
    for cam in view.scene.camera:
        top = cam.frustum_top
        pix = 2.0 * top / h
        left = -top * w / h + c0 * pix
        right = left + cols * pix
        cam.frustum_center = 0.5 * (left + right)
        cam.frustum_width = 0.5 * (right - left)
        cam.frustum_top = top - r0 * pix
        cam.frustum_bottom = top - (r0 + rows) * pix


def _draw(view: _View) -> tuple[float, float]:
    """Draw ``view``'s scene into ``rgb_up``: the seconds in ``mjr_render`` (the CPU renderer
    transforming and binning the triangles) and in ``mjr_readPixels`` (waiting for their
    rasterisation)."""
    view._gl.make_current()
    t0 = time.perf_counter()
    mujoco.mjr_render(view._rect, view.scene, view._con)
    t1 = time.perf_counter()
    mujoco.mjr_readPixels(view.rgb_up, None, view._rect, view._con)
    return t1 - t0, time.perf_counter() - t1


def _breakdown(tw: Twin, cam: OverheadCamera, rounds: int = 15, n: int = 20) -> None:
    """One tracking-window frame's drawing under variants of its scene, interleaved (the machine's
    other load hits them all alike), medians of ``rounds`` batches of ``n`` frames."""
    cam.measure_now()
    window = cam._window()
    if window is None:
        print("breakdown: the marker is not in view")
        return
    view: _View = cam._roi
    full = (cam.params.width, cam.params.height)
    now = cam._scratch  # the last frame's kinematics
    floor = mujoco.mj_name2id(tw.model, mujoco.mjtObj.mjOBJ_GEOM, "floor")
    frame = view.render(now, window, full).copy()
    _load_scene(view, now, window, full)
    _draw(view)
    assert np.array_equal(view.rgb_up, frame), "_load_scene no longer loads _View.render's scene"
    frame_geoms = view.scene.ngeom

    def scene(keep: str, untextured: bool = False, nlight: int | None = None) -> Callable[[], None]:
        def load() -> None:
            _load_scene(view, now, window, full)
            sc = view.scene
            assert sc.geoms[0].objid == floor  # the world's geoms come first, the floor first of them
            if keep == "floor":
                sc.ngeom = 1
            elif keep == "empty":
                sc.ngeom = 0
            if untextured:
                sc.geoms[0].matid = -1
            if nlight is not None:
                sc.nlight = nlight

        return load

    variants = {
        "all geoms": scene("all"),
        "floor only": scene("floor"),
        "empty scene": scene("empty"),
        "all geoms, untextured floor": scene("all", untextured=True),
        "all geoms, headlight only": scene("all", nlight=1),
    }
    times: dict[str, list[tuple[float, float]]] = defaultdict(list)
    for _ in range(rounds):
        for name, load in variants.items():
            render_s = read_s = 0.0
            for _ in range(n):
                load()
                dr, dp = _draw(view)
                render_s, read_s = render_s + dr, read_s + dp
            times[name].append((render_s / n, read_s / n))
    print(
        f"one tracking-window frame ({view.width} x {view.height} = {view.width * view.height} px, "
        f"{frame_geoms} geoms in the scene; "
        f"the full frame: {full[0] * full[1]} px), ms, medians of {rounds} x {n}:"
    )
    print(f"  {'scene':32s} {'mjr_render':>10s} {'readPixels':>10s} {'sum':>7s}")
    for name, t in times.items():
        render_ms, read_ms = (1e3 * float(np.median(c)) for c in zip(*t, strict=True))
        print(f"  {name:32s} {render_ms:10.2f} {read_ms:10.2f} {render_ms + read_ms:7.2f}")
    print()


def _setup(scenario: str, rounds: int) -> None:
    """A camera's set-up on a new seed's world, with new render contexts and with kept ones."""
    sc = load_scenario(scenario)
    params = camera_params(sc)
    spent: dict[str, list[float]] = defaultdict(list)
    for k in range(rounds):
        for how in ("new", "kept") if k % 2 == 0 else ("kept", "new"):
            tw = Twin(sc, seed=1000 + 2 * k + (how == "kept"))  # a new model, as a study's next run
            if how == "new":
                free_kept_render_contexts()
            else:  # the contexts the last camera of these visuals gave back
                OverheadCamera(tw.model, tw.data, params, np.random.default_rng(0)).close()
            t0 = time.perf_counter()
            cam = OverheadCamera(tw.model, tw.data, params, np.random.default_rng(0))
            spent[how].append(time.perf_counter() - t0)
            cam.close()
    new, kept = (float(np.median(spent[h])) for h in ("new", "kept"))
    print(f"{scenario}: a camera's set-up on a new seed's world, median of {rounds} rounds")
    print(f"  new render contexts  {new:.3f} s")
    print(f"  kept render contexts {kept:.3f} s  ({kept / new:.3f}x)")


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default="scenarios/paper_curve_2obs.toml")
    parser.add_argument("--frames", type=int, default=300, help="frames (10 a second of motion)")
    parser.add_argument(
        "--variant",
        action="append",
        default=[],
        metavar="FIELD=VALUE[,...]",
        help="add 'after' with these CameraParams fields (repeatable), e.g. box_quads=1",
    )
    parser.add_argument("--breakdown", action="store_true", help="time one window frame's scene variants")
    parser.add_argument("--seed", type=int, default=0, help="the cameras' noise seed")
    parser.add_argument(
        "--baseline", default="HEAD", help="git revision whose sensors/camera.py is 'before' (default HEAD)"
    )
    parser.add_argument("--setup", type=int, metavar="ROUNDS", help="time a run's camera set-up instead")
    args = parser.parse_args()
    if args.setup:
        _setup(args.scenario, args.setup)
        return

    tw = Twin(load_scenario(args.scenario))
    tw.reset(0)
    base = camera_params(tw.scenario)  # the scenario's camera, as a run builds it
    cams: dict[str, OverheadCamera] = {}
    old = _baseline(args.baseline)
    if old is not None:  # the camera of that revision, with the same settings
        fields = {f.name for f in dataclasses.fields(old.CameraParams)}
        params = old.CameraParams(**{k: v for k, v in vars(base).items() if k in fields})
        cams["before"] = old.OverheadCamera(tw.model, tw.data, params, np.random.default_rng(args.seed))
    else:
        print(f"(sensors/camera.py of {args.baseline} unreadable: no before; ratios to after)")
    configs: dict[str, dict] = {"after": {}}
    types = {f.name: f.type for f in dataclasses.fields(CameraParams)}
    conv = {"int": int, "float": float, "bool": lambda v: v.lower() in ("1", "true", "yes")}
    for i, variant in enumerate(args.variant, 1):
        kw = dict(item.split("=", 1) for item in variant.split(","))
        configs[f"variant {i}"] = {k: conv[types[k]](v) for k, v in kw.items()}
        print(f"variant {i}: after with {variant}")
    for name, kw in configs.items():
        params = dataclasses.replace(base, **kw)
        cams[name] = OverheadCamera(tw.model, tw.data, params, np.random.default_rng(args.seed))
    poses = _poses(tw, args.frames)
    try:
        if args.breakdown:
            _place(tw, *poses[0])
            _breakdown(tw, cams["after"])
            for cam in cams.values():
                cam._last_px = None  # every camera starts from a full frame
        wall = {name: defaultdict(float) for name in cams}
        cpu = {name: defaultdict(float) for name in cams}
        for name, cam in cams.items():
            _timed(cam, wall[name], cpu[name])
        measured: dict[str, list[np.ndarray | None]] = defaultdict(list)
        frame_s: dict[str, list[float]] = defaultdict(list)  # each frame's total (s)
        full_before = {name: cam.full_frames for name, cam in cams.items()}
        names = list(cams)
        for k, state in enumerate(poses):
            _place(tw, *state)
            for name in names if k % 2 == 0 else names[::-1]:  # alternate who goes first
                t0, c0 = time.perf_counter(), time.process_time()
                measured[name].append(cams[name].measure_now())
                dt = time.perf_counter() - t0
                wall[name]["total"] += dt
                cpu[name]["total"] += time.process_time() - c0
                frame_s[name].append(dt)
        for spent in (*wall.values(), *cpu.values()):
            spent["other"] = spent["total"] - sum(spent[p] for p in PHASES[:4])
    finally:
        for cam in cams.values():
            cam.close()

    ref = names[0]
    full = cams[ref].full_frames - full_before[ref]
    side = cams[ref]._roi_side
    print(
        f"{args.scenario}: {args.frames} frames, {full} of them full frames, the rest "
        f"{side} x {side} px tracking windows of the {base.width} x {base.height} image"
    )
    cols, ratios = _table("wall ms/frame", wall, args.frames)
    med = {name: 1e3 * float(np.median(frame_s[name])) for name in cams}
    row = "".join(f"{med[n]:{w}.2f}" for n, w in cols) + "".join(
        f"{med[n] / med[ref]:{w}.2f}" for n, w in ratios
    )
    print(f"  {'median frame':16s}{row}")
    _table("CPU ms/frame", cpu, args.frames)
    for name in names[1:]:
        same = all(
            (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))
            for a, b in zip(measured[ref], measured[name], strict=True)
        )
        found = sum(p is not None for p in measured[name])
        print(f"  {name}: {found} poses, the same as {ref}'s to the bit: {'yes' if same else 'NO'}")


if __name__ == "__main__":
    main()
