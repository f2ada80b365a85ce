"""How close a run comes to its limit: its wall time over the time in physics and solves.

    python bench/bench_limit.py [SCENARIO.toml ...] [--seed 101] [--solver sqp_codegen]
                                [--sensors ideal realistic] [--steps 20000]

Every shipped scenario (default: all of ``scenarios/*.toml``) runs once with the ideal camera
and sonar and once with the realistic ones (the rendered camera and the scanning sonar), in this
process, with ``controller.solver`` set to ``--solver``. Each run's summary.json ``timing`` says
where its wall time went; printed per run:

* ideal sensors: wall / (physics_s + solver_s), target at most 1.5;
* realistic sensors: wall / (physics_s + solver_s + camera_s + sonar_s), target at most 1.3;

and the parts themselves, in seconds. A recording is not made (``twin run --no-record``'s cost).

Then the physics against MuJoCo's own floor, side by side on the same model and state:
``mj_step`` of the scene as built, and of the same model with contacts disabled
(``mjDSBL_CONTACT``), best of 3 over ``--steps`` steps each. Target: at most 1.5.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import mujoco
from bench_sensors import IDEAL, REALISTIC  # the same two sensor sets (this directory is on sys.path)

from twin import load_scenario
from twin.physics.sim import Twin
from twin.run.loop import ClosedLoop

ROOT = Path(__file__).resolve().parent.parent
SENSORS = {"ideal": IDEAL, "realistic": REALISTIC}
TARGET = {"ideal": 1.5, "realistic": 1.3}


def limit_of(summary: dict, sensors: str) -> float:
    """The run's wall time over the time of what it cannot do without: physics and solves, and
    with realistic sensors the instruments too."""
    t = summary["timing"]
    floor = t["physics_s"] + t["solver_s"]
    if sensors == "realistic":
        floor += t["camera_s"] + t["sonar_s"]
    return summary["wall_s"] / floor


def step_ratio(path: Path, steps: int) -> tuple[float, float]:
    """us per ``mj_step`` of the scene, with its contacts and with them disabled (best of 3)."""
    tw = Twin(load_scenario(path), 0)
    m = tw.model
    out = []
    for flags in (0, int(mujoco.mjtDisableBit.mjDSBL_CONTACT)):
        d = mujoco.MjData(m)
        mujoco.mj_copyData(d, m, tw.data)
        saved = m.opt.disableflags
        m.opt.disableflags = saved | flags
        best = float("inf")
        for _ in range(3):
            t0 = time.perf_counter()
            mujoco.mj_step(m, d, steps)
            best = min(best, time.perf_counter() - t0)
        m.opt.disableflags = saved
        out.append(best / steps * 1e6)
    return out[0], out[1]


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenarios", nargs="*", type=Path, help="default: every scenarios/*.toml")
    parser.add_argument("--seed", type=int, default=101, help="the runs' seed (no test uses 101)")
    parser.add_argument("--solver", default="sqp_codegen", help="controller.solver of every run")
    parser.add_argument("--sensors", nargs="+", choices=sorted(SENSORS), default=["ideal", "realistic"])
    parser.add_argument("--steps", type=int, default=20000, help="mj_step calls per physics timing")
    args = parser.parse_args()
    paths = args.scenarios or sorted((ROOT / "scenarios").glob("*.toml"))

    cols = ("scenario", "sensors", "sim s", "wall s", "physics s", "solver s", "camera s", "sonar s")
    cols += ("other s", "limit ratio", "target")
    print("| " + " | ".join(cols) + " |")
    print("|" + "---|" * len(cols))
    worst = {k: 0.0 for k in args.sensors}
    for path in paths:
        for sensors in args.sensors:
            ov = {**SENSORS[sensors], "controller.solver": f'"{args.solver}"'}
            summary = ClosedLoop(load_scenario(path, ov), seed=args.seed).run().summary
            t = summary["timing"]
            ratio = limit_of(summary, sensors)
            worst[sensors] = max(worst[sensors], ratio)
            print(
                f"| {path.stem} | {sensors} | {summary['sim_s']:.1f} | {summary['wall_s']:.2f} "
                f"| {t['physics_s']:.2f} | {t['solver_s']:.2f} | {t['camera_s']:.2f} "
                f"| {t['sonar_s']:.2f} | {t['other_s']:.2f} | {ratio:.2f} | {TARGET[sensors]} |",
                flush=True,
            )
    for sensors, ratio in worst.items():
        verdict = "met" if ratio <= TARGET[sensors] else "not met"
        print(f"worst {sensors}: {ratio:.2f} (target at most {TARGET[sensors]}: {verdict})")

    full, bare = step_ratio(paths[0], args.steps)
    print(
        f"\nmj_step of {paths[0].stem}: {full:.1f} us with contacts, {bare:.1f} us with contacts "
        f"disabled: {full / bare:.2f}x (target at most 1.5)"
    )


if __name__ == "__main__":
    main()
