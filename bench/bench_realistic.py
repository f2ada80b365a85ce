"""The realistic sensors' cost per simulated second, before and after, and the real-time factor.

    python bench/bench_realistic.py [SCENARIO.toml] [--seconds 60] [--repeats 2] [--baseline REV]
                                    [--box-quads N]

A closed-loop run of the scenario with its realistic sensors (rendered overhead camera + ArUco,
scanning sonar), ``--seconds`` simulated seconds (the goal is moved out of reach so that every
run covers the same time), runs in this process once with the sensors of this tree ("after")
and once with those of git revision ``--baseline`` ("before": sensors/camera.py and
sensors/sonar.py as they were there, everything else this tree's), alternating, ``--repeats``
times each; the fastest run of each is reported (``--box-quads N`` adds a third: this tree's
camera with ``CameraParams.box_quads`` = N). The sensors' methods are timed in the run:

* camera render: kinematics, scene update, drawing and read-out of the frame;
* camera grey + noise: grey conversion, blur, pixel noise;
* camera detection: ArUco marker detection with corner refinement;
* sonar pings: the ray casts and echo binning of every ping;
* sonar detector: placing the echoes with the believed pose, clustering each scan;
* the rest: physics, controller (NMPC), the loop.

Printed: ms of wall time per simulated second of each, before / after, and the real-time factor
of each run. The issue's target: the run with realistic sensors at 20x real time or more. The
before run is skipped when the revision cannot be read (no git, a shallow clone).
"""

from __future__ import annotations

import argparse
import contextlib
import functools
import importlib.util
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable, Iterator
from pathlib import Path
from types import ModuleType

import twin.run.instruments as sensing
from twin import load_scenario
from twin.run.loop import ClosedLoop

ROOT = Path(__file__).resolve().parent.parent
BASELINE = "5d20e96"  # the last revision before the sensors' cost was cut
TARGET = 20.0
COMPONENTS = (
    "camera render",
    "camera grey + noise",
    "camera detection",
    "sonar pings",
    "sonar detector",
)
# The timed methods of each sensor implementation: (class name, method, component).
TIMED = {
    "after": (
        ("OverheadCamera", "_frame", "camera render"),
        ("OverheadCamera", "_degrade", "camera grey + noise"),
        ("OverheadCamera", "_detect", "camera detection"),
    ),
    "before": (
        ("OverheadCamera", "_render", "camera render"),
        ("OverheadCamera", "_degrade", "camera grey + noise"),
        ("OverheadCamera", "_detect", "camera detection"),
    ),
}
SONAR_TIMED = (
    ("ScanningSonar", "step", "sonar pings"),
    ("SonarDetector", "add", "sonar detector"),
    ("SonarDetector", "finish_scan", "sonar detector"),
)


def load_baseline(rev: str) -> tuple[ModuleType, ModuleType] | None:
    """sensors/camera.py and sensors/sonar.py of ``rev`` as modules, or None if git cannot."""
    mods = []
    tmp = Path(tempfile.mkdtemp(prefix="bench_realistic_"))
    for name in ("camera", "sonar"):
        try:
            cmd = ["git", "show", f"{rev}:sensors/{name}.py"]
            src = subprocess.run(cmd, cwd=ROOT, capture_output=True, check=True, text=True).stdout
        except (OSError, subprocess.CalledProcessError):
            return None
        path = tmp / f"baseline_{name}.py"
        path.write_text(src, encoding="utf-8")
        spec = importlib.util.spec_from_file_location(f"baseline_{name}", path)
        assert spec is not None and spec.loader is not None
        mod = importlib.util.module_from_spec(spec)
        sys.modules[spec.name] = mod  # dataclasses look their module up
        spec.loader.exec_module(mod)
        mods.append(mod)
    return mods[0], mods[1]


@contextlib.contextmanager
def sensors_of(camera: ModuleType, sonar: ModuleType, **camera_params: object) -> Iterator[None]:
    """twin/run/instruments.py builds its sensors from these modules while in the block (its camera
    parameters with ``camera_params`` on top)."""
    names = {"OverheadCamera": camera, "CameraParams": camera, "ScanningSonar": sonar, "SonarDetector": sonar}
    saved = {n: getattr(sensing, n) for n in names}
    try:
        for n, mod in names.items():
            setattr(sensing, n, getattr(mod, n))
        if camera_params:
            sensing.CameraParams = functools.partial(camera.CameraParams, **camera_params)
        yield
    finally:
        for n, v in saved.items():
            setattr(sensing, n, v)


@contextlib.contextmanager
def timed(methods: tuple[tuple[type, str, str], ...], totals: dict[str, float]) -> Iterator[None]:
    """Adds the wall time of every call of the methods to ``totals[component]`` (s)."""
    saved = []

    def wrap(fn: Callable, component: str) -> Callable:
        def timed_call(*args: object, **kw: object) -> object:
            t0 = time.perf_counter()
            try:
                return fn(*args, **kw)
            finally:
                totals[component] += time.perf_counter() - t0

        return timed_call

    try:
        for cls, name, component in methods:
            fn = cls.__dict__[name]
            saved.append((cls, name, fn))
            setattr(cls, name, wrap(fn, component))
        yield
    finally:
        for cls, name, fn in saved:
            setattr(cls, name, fn)


def run_once(
    scenario: str, seconds: float, camera: ModuleType, sonar: ModuleType, timing: str, **camera_params: object
) -> dict:
    """One closed-loop run with the sensors of ``camera`` / ``sonar`` (their methods timed as
    ``TIMED[timing]`` names them): its figures."""
    ov = {"scenario.duration_s": str(seconds), "path.goal_tolerance_m": "1e-9"}
    totals = dict.fromkeys(COMPONENTS, 0.0)
    methods = tuple(
        (getattr(mod, cls), name, comp)
        for mod, table in ((camera, TIMED[timing]), (sonar, SONAR_TIMED))
        for cls, name, comp in table
    )
    with sensors_of(camera, sonar, **camera_params):
        loop = ClosedLoop(load_scenario(scenario, ov), seed=0)
        with timed(methods, totals):
            t0 = time.perf_counter()
            s = loop.run().summary
            wall = time.perf_counter() - t0
    return {"wall": wall, "sim": s["sim_s"], "totals": totals, "summary": s}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper_curve_1obs.toml"))
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per run")
    parser.add_argument("--repeats", type=int, default=2, help="runs of each, the fastest reported")
    parser.add_argument("--baseline", default=BASELINE, help="git revision of the 'before' sensors")
    parser.add_argument("--box-quads", type=int, default=0, help="also run the camera with this box_quads")
    args = parser.parse_args()

    import sensors.camera as cam_now
    import sensors.sonar as son_now

    variants: dict[str, tuple[ModuleType, ModuleType, dict]] = {"after": (cam_now, son_now, {})}
    base = load_baseline(args.baseline)
    if base is not None:
        variants = {"before": (*base, {}), **variants}
    else:
        print(f"(revision {args.baseline} not readable with git: 'before' skipped)")
    if args.box_quads > 0:
        variants[f"quads={args.box_quads}"] = (cam_now, son_now, {"box_quads": args.box_quads})
    best: dict[str, dict] = {}
    for _ in range(args.repeats):
        for which, (cam, son, extra) in variants.items():
            timing = "before" if which == "before" else "after"
            r = run_once(args.scenario, args.seconds, cam, son, timing, **extra)
            if which not in best or r["wall"] < best[which]["wall"]:
                best[which] = r

    print(f"scenario {args.scenario}, {args.seconds:g} s simulated, fastest of {args.repeats} runs each")
    cols = list(best)
    ratio_head = "   before/after" if "before" in best and len(cols) > 1 else ""
    print(f"  {'ms of wall time per simulated second':38s}" + "".join(f"{c:>10s}" for c in cols) + ratio_head)
    for comp in (*COMPONENTS, "sensors total", "the rest", "run total"):
        vals = []
        for c in cols:
            r = best[c]
            sensors_s = sum(r["totals"].values())
            v = {"sensors total": sensors_s, "the rest": r["wall"] - sensors_s, "run total": r["wall"]}
            vals.append(1000.0 * v.get(comp, r["totals"].get(comp, 0.0)) / r["sim"])
        ratio = f"   {vals[0] / vals[1]:.2f}x" if "before" in best and len(vals) > 1 and vals[1] > 0 else ""
        print(f"  {comp:38s}" + "".join(f"{v:10.1f}" for v in vals) + ratio)
    for c in cols:
        s = best[c]["summary"]
        cam, son = s["sensors"]["camera"], s["sensors"]["sonar"]
        rms = cam["pose_rms"]
        print(
            f"  {c:7s}: {best[c]['sim'] / best[c]['wall']:5.1f}x real time; {cam['frames']} frames "
            f"({cam['full_frames']} full), {cam['detections']} detections, pose RMS "
            f"{rms['x_m'] * 1e3:.2f} / {rms['y_m'] * 1e3:.2f} mm / {rms['psi_deg']:.3f} deg; "
            f"{son['pings']} pings, {son['scans']} scans, {son['detections']} detections"
        )
    rt = best["after"]["sim"] / best["after"]["wall"]
    print(f"  target >= {TARGET:g}x real time with realistic sensors: {'met' if rt >= TARGET else 'NOT met'}")


if __name__ == "__main__":
    main()
