"""Physics throughput: the twin's steps per second next to bare ``mj_step`` on the same model.

    python bench/bench_physics.py [SCENARIO.toml] [--seconds 60]

Both loops run in this process, one after the other, on the same compiled
model: the ratio is what the twin's fluid forces, obstacle motion and contact
bookkeeping cost on top of MuJoCo. Target: >= 25,000 twin steps/s at 2 ms
(the physics of a 60 s run in under 1.5 s).
"""

from __future__ import annotations

import argparse
import time

import mujoco

from twin import Twin, load_scenario


def _best_of(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default="scenarios/paper_curve_3obs.toml")
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--integrator", choices=("euler", "rk4"), default="euler")
    args = parser.parse_args()

    sc = load_scenario(args.scenario, {"physics.integrator": args.integrator})
    tw = Twin(sc)
    dt = sc.physics.timestep_s
    n = round(args.seconds / dt)

    def twin_run() -> None:
        tw.reset(seed=0)
        tw.set_fin_frequencies(14.0, 12.0)
        tw.advance(args.seconds)

    model = tw.model
    data = mujoco.MjData(model)

    def bare_run() -> None:
        mujoco.mj_resetData(model, data)
        data.ctrl[:2] = (14.0, 12.0)
        step = mujoco.mj_step
        for _ in range(n):
            step(model, data)

    t_twin = _best_of(twin_run, args.repeats)
    t_bare = _best_of(bare_run, args.repeats)
    print(
        f"scenario {sc.scenario.name}: {n} steps of {dt * 1000:g} ms "
        f"({args.seconds:g} s simulated), {args.integrator}, best of {args.repeats}"
    )
    print(f"{'loop':<12}{'steps/s':>12}{'wall s':>10}{'x real time':>14}")
    for name, t in (("bare mj_step", t_bare), ("twin", t_twin)):
        print(f"{name:<12}{n / t:>12,.0f}{t:>10.3f}{args.seconds / t:>14.0f}")
    print(f"twin / bare wall-time ratio: {t_twin / t_bare:.2f}")
    target = 25_000
    verdict = "meets" if n / t_twin >= target else "MISSES"
    print(f"twin {verdict} the target of {target:,} steps/s")


if __name__ == "__main__":
    main()
