"""Physics throughput: bare ``mj_step``, the Python force path and the native plugins in chunks.

    python bench/bench_physics.py [SCENARIO.toml] [--seconds 60] [--integrator euler|rk4]

All loops run in this process on the same scenario, interleaved, best of ``--repeats``:

* bare ``mj_step``: MuJoCo alone on the world without any fluid force (the vehicle in a
  vacuum), in chunks of 10 steps (``mj_step(nstep=10)``);
* python: ``physics.fluid = "python"``, the reference: twin/physics/fluid.py's force and
  twin/physics/obstacles.py's motion in Python around every single ``mj_step``;
* plugin, chunks of 10: ``physics.fluid = "plugin"`` (the default): the fluid forces, obstacle
  motion, contact episodes and divergence checks inside MuJoCo, advanced 10 steps a call, which
  is what the closed loop does between two 50 Hz metrics samples;
* plugin, one call: the whole span in one ``mj_step(nstep=n)``.

Target: the plugin in chunks at >= 70 % of bare ``mj_step``'s steps/s.
"""

from __future__ import annotations

import argparse
import time
from collections.abc import Callable

import mujoco

from twin import Twin, load_scenario

CHUNK = 10
TARGET = 0.70


def run(scenario: str, seconds: float, repeats: int, integrator: str) -> dict[str, float]:
    """Steps/s of each loop (best of ``repeats``, interleaved)."""
    over = {"physics.integrator": integrator}
    py = Twin(load_scenario(scenario, {**over, "physics.fluid": "python"}))
    pl = Twin(load_scenario(scenario, {**over, "physics.fluid": "plugin"}))
    dt = py.model.opt.timestep
    n = round(seconds / dt) // CHUNK * CHUNK
    model = py.model  # no plugins: bare MuJoCo
    data = mujoco.MjData(model)

    def bare() -> None:
        mujoco.mj_resetData(model, data)
        data.ctrl[:2] = (14.0, 12.0)
        for _ in range(n // CHUNK):
            mujoco.mj_step(model, data, nstep=CHUNK)

    def python_path() -> None:
        py.reset(seed=0)
        py.set_fin_frequencies(14.0, 12.0)
        py.advance_steps(n)

    def plugin_chunks() -> None:
        pl.reset(seed=0)
        pl.set_fin_frequencies(14.0, 12.0)
        for _ in range(n // CHUNK):
            pl.advance_steps(CHUNK)

    def plugin_one_call() -> None:
        pl.reset(seed=0)
        pl.set_fin_frequencies(14.0, 12.0)
        pl.advance_steps(n)

    loops: dict[str, Callable[[], None]] = {
        "bare mj_step": bare,
        "python": python_path,
        f"plugin, chunks of {CHUNK}": plugin_chunks,
        "plugin, one call": plugin_one_call,
    }
    best = dict.fromkeys(loops, float("inf"))
    for _ in range(repeats):
        for name, fn in loops.items():
            t0 = time.perf_counter()
            fn()
            best[name] = min(best[name], time.perf_counter() - t0)
    return {name: n / t for name, t in best.items()}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default="scenarios/paper_curve_3obs.toml")
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per repeat")
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--integrator", choices=("euler", "rk4"), default="euler")
    args = parser.parse_args()
    rates = run(args.scenario, args.seconds, args.repeats, args.integrator)
    print(
        f"physics: {args.scenario}, {args.seconds:g} s simulated at 2 ms, {args.integrator}, "
        f"best of {args.repeats}, interleaved in one process"
    )
    print(f"{'loop':<22}{'steps/s':>12}{'x real time':>13}{'/ bare':>9}")
    bare = rates["bare mj_step"]
    for name, r in rates.items():
        print(f"{name:<22}{r:>12,.0f}{r * 0.002:>13.0f}{r / bare:>9.2f}")
    ratio = rates[f"plugin, chunks of {CHUNK}"] / bare
    verdict = "meets" if ratio >= TARGET else "MISSES"
    print(f"plugin in chunks / bare mj_step = {ratio:.2f}: {verdict} the target of >= {TARGET:.2f}")


if __name__ == "__main__":
    main()
