"""How a closed-loop run's cost grows with its work: obstacles, NMPC horizon, sonar rays, pixels.

    python bench/bench_scaling.py [SCENARIO.toml] [--seconds 30] [--repeats 3]
                                  [--axes obstacles horizon sonar camera] [--out docs/figures]

One axis at a time, the scenario (default ``scenarios/paper_curve_2obs.toml``) runs closed-loop
with ``controller.solver = "sqp_codegen"``, seed 101, for ``--seconds`` simulated seconds (the goal
test is moved out of reach, as in bench/bench_sensors.py, so every run covers the same time):

* ``obstacles``: 1, 2 (the scenario's), 3, 5 and 10 obstacles, ideal sensors. The first ones are
  the scenario's own, nearest the start first (1 keeps the one met first); the others are added
  where the vehicle does not go (2 m or more from the path and its start) and drift at 0.02 m/s
  towards the pool's centre. The NMPC gets one obstacle slot per obstacle
  (twin.run.config.obstacle_slots): the problem grows with them;
* ``horizon``: Np = 10, 25 (the scenario's), 50, ideal sensors;
* ``sonar``: the scanning sonar's rays per ping, 1 x 1, 3 x 7 (the default), 5 x 15, 9 x 31,
  with the ideal camera;
* ``camera``: the rendered camera at 640 x 480, 960 x 720 and 1280 x 960 (the default and the
  largest: the model's offscreen buffer, models/pool/pool.xml), with the ideal sonar.

Every setting first runs 1 s untimed: sqp_codegen compiles a new problem structure (a new Np or
slot count) on its first use, and the first frames warm the renderer. Then ``--repeats`` rounds
go over the axis's settings. The repeats do the same work, so each time reported is the least
over them (the least disturbed by the machine's other load; the median total shows how much it
disturbed), as wall milliseconds per simulated second: in total and split by the run summary's
``timing`` parts (physics, solver, camera, sonar, other; each part's least, so they add up to at
most the total), with the ratio to the axis's default setting, the process's CPU time per
simulated second (all threads: what the run costs without the waits for a core on a busy
machine) and the time to build the run (world, renderer, NMPC from cached code). All runs are in
this process, one after another. One markdown table per axis is printed and one PNG per axis is
written to ``--out``/scaling_<axis>.png (stacked bars of the parts).
"""

from __future__ import annotations

import argparse
import copy
import math
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import matplotlib
import numpy as np

from controllers.autopilot import PATH_EXTENSION_M
from controllers.guidance import SplinePath
from twin.run.config import obstacle_slots
from twin.run.loop import ClosedLoop
from twin.scenario import Scenario, scenario_from_dict, toml_loads

ROOT = Path(__file__).resolve().parent.parent
SEED = 101  # no test uses it
SOLVER = {"controller.solver": '"sqp_codegen"'}
IDEAL_CAMERA = {"sensors.camera.mode": '"ideal"'}
IDEAL_SONAR = {"sensors.sonar.mode": '"ideal"'}
PARTS = ("physics_s", "solver_s", "camera_s", "sonar_s", "other_s")
PART_NAMES = {p: p.removesuffix("_s") for p in PARTS}
PART_COLOURS = {
    "physics_s": "tab:blue",
    "solver_s": "tab:orange",
    "camera_s": "tab:green",
    "sonar_s": "tab:red",
    "other_s": "tab:gray",
}
WARMUP_S = 1.0  # simulated seconds of the untimed first run of each setting
# Added obstacles: how far from the path (and the start) and from each other they start (m), and
# how far from the walls (m); their drift towards the pool's centre (m/s): slow, so that in a
# 30-60 s run they move 0.6-1.2 m and stay well away from the path.
EXTRA_PATH_CLEARANCE_M = 2.0
EXTRA_SPACING_M = 1.5
EXTRA_WALL_MARGIN_M = 1.0
EXTRA_SPEED_MPS = 0.02


@dataclass(frozen=True)
class Setting:
    """One point of an axis: the parsed scenario and the overrides that make it."""

    label: str
    raw: dict
    overrides: dict[str, str]
    default: bool = False


@dataclass(frozen=True)
class Axis:
    """One axis: its settings, in increasing work."""

    name: str
    title: str
    work_label: str  # the x axis of the figure, with its unit
    settings: tuple[Setting, ...]
    # What the table's last column says about a run beyond its timing: (header, cell).
    detail: tuple[str, Callable[[Scenario, dict], str]]


@dataclass
class Measured:
    """A setting's run (or its repeats as one): the summary's times (s) and what it did."""

    setting: Setting
    sim_s: float
    wall_s: float
    build_s: float  # constructing the ClosedLoop (world, renderer, NMPC; compiled code cached)
    # The process's CPU time over the run (all threads, s): unlike the wall time it leaves out the
    # waits for a core on a machine busy with other work, so it says what the run itself costs.
    cpu_s: float
    parts: dict[str, float]
    detail: str
    runs: list[float] = field(default_factory=list)  # every timed repeat's wall s

    def median_ms_per_s(self) -> float:
        """The repeats' median wall milliseconds per simulated second: how noisy the machine was."""
        return float(np.median(self.runs)) / self.sim_s * 1000.0

    def ms_per_s(self, part: str | None = None) -> float:
        """Wall milliseconds per simulated second, in total or in one ``timing`` part."""
        s = self.wall_s if part is None else self.parts[part]
        return s / self.sim_s * 1000.0

    def cpu_ms_per_s(self) -> float:
        """CPU milliseconds (all threads) per simulated second."""
        return self.cpu_s / self.sim_s * 1000.0


def _extra_obstacles(raw: dict, count: int) -> list[dict]:
    """``count`` obstacles where the vehicle does not go: on a grid over the pool, 2 m or more
    from the path (with its extension: the goal is never reached) and the start, spread out by
    taking each time the grid point farthest from those already placed (the scenario's own
    obstacles first), so the choice is deterministic and the same for every run."""
    pool = raw.get("pool", {})
    (lx, ly), (cx, cy) = pool.get("size_m", (14.0, 10.0)), pool.get("center_m", (3.5, 3.8))
    m = EXTRA_WALL_MARGIN_M
    grid = np.array(
        [
            (x, y)
            for x in np.arange(cx - lx / 2 + m, cx + lx / 2 - m + 1e-9, 0.5)
            for y in np.arange(cy - ly / 2 + m, cy + ly / 2 - m + 1e-9, 0.5)
        ]
    )
    path = SplinePath(raw["path"]["waypoints"], extension_m=PATH_EXTENSION_M)
    dense = np.array([path.point(s)[:2] for s in np.linspace(0.0, path.length, 400)])
    start = np.array(raw.get("vehicle", {}).get("initial_state", [0.0] * 6)[:2], dtype=float)
    to_path = np.min(np.linalg.norm(grid[:, None, :] - dense[None, :, :], axis=2), axis=1)
    free = grid[(to_path >= EXTRA_PATH_CLEARANCE_M) & (np.linalg.norm(grid - start, axis=1) >= 2.0)]
    placed = [np.array(o["position_m"], dtype=float) for o in raw.get("obstacles", [])]
    out = []
    for i in range(count):
        d = np.min([np.linalg.norm(free - p, axis=1) for p in placed], axis=0) if placed else None
        j = int(np.argmax(d)) if d is not None else 0
        if d is not None and d[j] < EXTRA_SPACING_M:
            raise ValueError(f"the pool has room for {i} added obstacles, {count} wanted")
        p = free[j]
        to_centre = np.array([cx, cy]) - p
        v = EXTRA_SPEED_MPS * to_centre / max(1e-9, float(np.linalg.norm(to_centre)))
        out.append(
            {
                "name": f"extra_{i}",
                "shape": "sphere",
                "position_m": [round(float(p[0]), 3), round(float(p[1]), 3)],
                "radius_m": 0.25,
                "safety_radius_m": 0.5,
                "velocity_mps": [round(float(v[0]), 4), round(float(v[1]), 4)],
                "noise_std_mps": 0.0,
                "noise_interval_s": 1.0,
                "activation_distance_m": math.inf,  # drifting from t = 0
            }
        )
        placed.append(p)
    return out


def with_obstacles(raw: dict, n: int) -> dict:
    """The parsed scenario with ``n`` obstacles: its own first (nearest the start first), then
    added ones.

    Raises:
        ValueError: the pool has no room for the added ones.
    """
    start = np.array(raw.get("vehicle", {}).get("initial_state", [0.0] * 6)[:2], dtype=float)
    # Nearest the start first: with fewer obstacles than the scenario's, the ones kept are those
    # the vehicle meets first, so every setting has the same encounter in a short run.
    own = sorted(
        raw.get("obstacles", []), key=lambda o: float(np.linalg.norm(np.array(o["position_m"]) - start))
    )
    return {**raw, "obstacles": own[:n] + _extra_obstacles(raw, max(0, n - len(own)))}


def _solve_detail(sc: Scenario, summary: dict) -> str:
    return f"{summary['nmpc_ms']['median']:.2f}"


def _sonar_detail(sc: Scenario, summary: dict) -> str:
    son = summary["sensors"]["sonar"]
    return f"{son['pings']} x {sc.sensors.sonar.rays_h * sc.sensors.sonar.rays_v}"


def _camera_detail(sc: Scenario, summary: dict) -> str:
    cam = summary["sensors"]["camera"]
    return f"{cam['frames']} ({cam['full_frames']} full)"


def axes(path: Path) -> dict[str, Axis]:
    """The four axes for the scenario at ``path``."""
    raw = toml_loads(path.read_text(encoding="utf-8"), str(path))
    own = len(raw.get("obstacles", []))
    ideal = {**IDEAL_CAMERA, **IDEAL_SONAR}
    base_np = raw.get("controller", {}).get("np", 25)
    return {
        "obstacles": Axis(
            "obstacles",
            "Number of obstacles (ideal sensors)",
            "obstacles (each one NMPC obstacle slot)",
            tuple(
                Setting(f"{n}", with_obstacles(raw, n), ideal, default=n == own)
                for n in sorted({1, own, 3, 5, 10})
            ),
            ("median solve ms", _solve_detail),
        ),
        "horizon": Axis(
            "horizon",
            "NMPC horizon Np (ideal sensors)",
            "prediction horizon Np (stages of Ts = 0.2 s)",
            tuple(
                Setting(f"Np = {n}", raw, {**ideal, "controller.np": str(n)}, default=n == base_np)
                for n in (10, 25, 50)
            ),
            ("median solve ms", _solve_detail),
        ),
        "sonar": Axis(
            "sonar",
            "Scanning sonar: rays per ping (ideal camera)",
            "rays per ping (rays_h x rays_v)",
            tuple(
                Setting(
                    f"{h} x {v}",
                    raw,
                    {
                        **IDEAL_CAMERA,
                        "sensors.sonar.mode": '"scanning"',
                        "sensors.sonar.rays_h": str(h),
                        "sensors.sonar.rays_v": str(v),
                    },
                    default=(h, v) == (3, 7),
                )
                for h, v in ((1, 1), (3, 7), (5, 15), (9, 31))
            ),
            ("pings x rays", _sonar_detail),
        ),
        "camera": Axis(
            "camera",
            "Rendered camera: resolution (ideal sonar)",
            "image size (width x height, px)",
            tuple(
                Setting(
                    f"{w} x {h}",
                    raw,
                    {
                        **IDEAL_SONAR,
                        "sensors.camera.mode": '"rendered"',
                        "sensors.camera.width": str(w),
                        "sensors.camera.height": str(h),
                    },
                    default=(w, h) == (1280, 960),
                )
                # 1280 x 960 is the default and the model's offscreen buffer (pool.xml), the most.
                for w, h in ((640, 480), (960, 720), (1280, 960))
            ),
            ("frames", _camera_detail),
        ),
    }


def _scenario(s: Setting, src: str, seconds: float) -> Scenario:
    # A 1 nm goal tolerance: the goal is never reached, so every run covers the same time.
    ov = {**SOLVER, **s.overrides, "scenario.duration_s": repr(seconds), "path.goal_tolerance_m": "1e-9"}
    return scenario_from_dict(copy.deepcopy(s.raw), src, ov)  # a copy: overrides go into it


def _timed(s: Setting, src: str, seconds: float, detail: Callable[[Scenario, dict], str]) -> Measured:
    """One timed run of a setting."""
    sc = _scenario(s, src, seconds)
    t0 = time.perf_counter()
    loop = ClosedLoop(sc, seed=SEED)
    build = time.perf_counter() - t0
    c0 = time.process_time()
    summary = loop.run().summary
    cpu = time.process_time() - c0
    parts = {p: float(summary["timing"][p]) for p in PARTS}
    return Measured(s, summary["sim_s"], summary["wall_s"], build, cpu, parts, detail(sc, summary))


def _least(runs: list[Measured]) -> Measured:
    """The repeats of one setting as one: each time the least over them.

    The repeats do the same work (same scenario, same seed: the same steps, solves, frames and
    pings), so whatever one took beyond the least is the machine's other load: the least of
    each part is its least disturbed measure, and the parts add up to at most the least total.
    """
    first = runs[0]
    return Measured(
        first.setting,
        first.sim_s,
        min(r.wall_s for r in runs),
        min(r.build_s for r in runs),
        min(r.cpu_s for r in runs),
        {p: min(r.parts[p] for r in runs) for p in PARTS},
        first.detail,
        [r.wall_s for r in runs],
    )


def measure(axis: Axis, src: str, seconds: float, repeats: int) -> list[Measured]:
    """Each setting's ``repeats`` timed runs as one (:func:`_least`), after an untimed 1 s run.

    The repeats go round the settings (all settings once, then again) rather than one setting
    after another: a change in the machine's other load then falls on every setting alike.
    """
    for s in axis.settings:
        ClosedLoop(_scenario(s, src, WARMUP_S), seed=SEED).run()  # compiles, warms the renderer
    runs: list[list[Measured]] = [[] for _ in axis.settings]
    for _ in range(repeats):
        for i, s in enumerate(axis.settings):
            m = _timed(s, src, seconds, axis.detail[1])
            runs[i].append(m)
            print(
                f"  {axis.name} {s.label}: {m.ms_per_s():.1f} ms/s wall, {m.cpu_ms_per_s():.1f} CPU",
                flush=True,
            )
    return [_least(r) for r in runs]


def table(axis: Axis, rows: list[Measured], slots: list[int] | None) -> str:
    """The axis's markdown table: ms of wall per simulated second, in total and per part."""
    ref = next((r for r in rows if r.setting.default), rows[0])
    cols = ["setting"] + (["NMPC slots"] if slots is not None else [])
    cols += ["total ms/s", "median total", *(f"{PART_NAMES[p]} ms/s" for p in PARTS), "x default"]
    cols += ["CPU ms/s", "CPU x default", "build s", axis.detail[0]]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for i, r in enumerate(rows):
        label = r.setting.label + (" (default)" if r.setting.default else "")
        cells = [label] + ([str(slots[i])] if slots is not None else [])
        cells += [
            f"{r.ms_per_s():.1f}",
            f"{r.median_ms_per_s():.1f}",
            *(f"{r.ms_per_s(p):.1f}" for p in PARTS),
        ]
        cells += [f"{r.ms_per_s() / ref.ms_per_s():.2f}", f"{r.cpu_ms_per_s():.1f}"]
        cells += [f"{r.cpu_ms_per_s() / ref.cpu_ms_per_s():.2f}", f"{r.build_s:.2f}", r.detail]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(axis: Axis, rows: list[Measured], seconds: float, repeats: int, out: Path) -> Path:
    """Stacked bars of the parts (ms of wall per simulated s) against the axis's settings."""
    matplotlib.use("Agg")  # no display: figures go to files; set before pyplot is imported
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6.4, 4.0), layout="constrained")
    x = np.arange(len(rows))
    bottom = np.zeros(len(rows))
    for p in PARTS:
        h = np.array([r.ms_per_s(p) for r in rows])
        if not h.any():
            continue  # a part with no time on this axis (e.g. the ideal camera's) stays out of the key
        ax.bar(x, h, bottom=bottom, color=PART_COLOURS[p], label=PART_NAMES[p], width=0.6)
        bottom += h
    for xi, top in zip(x, bottom, strict=True):
        ax.annotate(f"{top:.0f}", (xi, top), ha="center", va="bottom", fontsize=8)
    ax.set_xticks(x, [r.setting.label + (" *" if r.setting.default else "") for r in rows])
    ax.set_xlabel(axis.work_label + "; * = default")
    ax.set_ylabel("wall time per simulated second (ms/s)")
    ax.set_title(
        f"{axis.title}\n{seconds:g} s simulated, sqp_codegen, seed {SEED}, least of {repeats} runs per part",
        fontsize=10,
    )
    ax.set_ylim(0, bottom.max() * 1.12)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    ax.grid(axis="y", alpha=0.3)
    path = out / f"scaling_{axis.name}.png"
    fig.savefig(path, dpi=120)
    plt.close(fig)
    return path


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "scenario",
        nargs="?",
        type=Path,
        default=ROOT / "scenarios/paper_curve_2obs.toml",
        help="the scenario TOML (default: scenarios/paper_curve_2obs.toml)",
    )
    parser.add_argument("--seconds", type=float, default=30.0, help="simulated seconds per timed run")
    parser.add_argument(
        "--repeats", type=int, default=3, help="timed runs per setting; the least times are kept"
    )
    parser.add_argument(
        "--axes",
        nargs="+",
        choices=("obstacles", "horizon", "sonar", "camera"),
        default=["obstacles", "horizon", "sonar", "camera"],
    )
    parser.add_argument("--out", type=Path, default=ROOT / "docs/figures", help="figure directory")
    args = parser.parse_args()
    args.out.mkdir(parents=True, exist_ok=True)
    src = str(args.scenario)
    all_axes = axes(args.scenario)
    print(
        f"scenario {args.scenario.name}, {args.seconds:g} s simulated per run, least of {args.repeats}, "
        f"solver sqp_codegen, seed {SEED}; wall ms per simulated s"
    )
    for name in args.axes:
        axis = all_axes[name]
        rows = measure(axis, src, args.seconds, args.repeats)
        slots = (
            [obstacle_slots(_scenario(s, src, args.seconds)) for s in axis.settings]
            if name == "obstacles"
            else None
        )
        print(f"\n### {axis.title}\n\n{table(axis, rows, slots)}\n", flush=True)
        print(f"figure: {figure(axis, rows, args.seconds, args.repeats, args.out)}\n", flush=True)


if __name__ == "__main__":
    main()
