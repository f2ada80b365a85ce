"""The learning environment's cost per step, side by side with ``twin run``'s loop in one process.

    python bench/bench_env.py [--scenario scenarios/paper_curve_1obs.toml] [--duration 30]
                              [--repeats 3] [--seed 3000]

For each sensor set (the scenario's own: rendered camera + scanning sonar; and ideal camera +
ideal sonar, a cheap training set), interleaved ``--repeats`` times on held-out seed 3000 (no
test, study or tuning uses it), the scenario cut to ``--duration`` simulated seconds:

* ``twin run``: ``ClosedLoop(...).run()`` with the paper's autopilot, control cycles per second;
* ``env + autopilot``: a GymEnv episode with twin.env.AutopilotPolicy (the same work through
  the environment's interface: the ratio is the interface's overhead);
* ``env + random``: a GymEnv episode with twin.env.RandomPolicy (what a learner pays per step,
  without the NMPC).

Steps are timed without the set-up, which is reported apart: ``ClosedLoop(...)`` for ``twin run``
(world, instruments, autopilot), ``env.reset(seed)`` for the environment (a new world per seed).

Prints the medians (steps/s) and the ratios to ``twin run``; appends one JSON line to
bench/results/bench_env.jsonl.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "bench_env.jsonl"
SENSOR_SETS = {
    "scenario's": {},
    "ideal": {"sensors.camera.mode": "ideal", "sensors.sonar.mode": "ideal"},
}


def _twin_run(path: Path, overrides: dict, seed: int) -> tuple[int, float, float]:
    from twin.run.loop import ClosedLoop
    from twin.scenario import load_scenario

    sc = load_scenario(path, overrides)
    t0 = time.perf_counter()
    loop = ClosedLoop(sc, seed=seed)  # the world, the instruments and the autopilot (its NMPC)
    t1 = time.perf_counter()
    res = loop.run()
    return len(res.rows), time.perf_counter() - t1, t1 - t0


def _env_episode(path: Path, overrides: dict, seed: int, policy: str) -> tuple[int, float, float]:
    import twin.env as te

    env = te.GymEnv(path, overrides=overrides)
    act = te.AutopilotPolicy(env) if policy == "autopilot" else te.RandomPolicy(env, seed=seed)
    if isinstance(act, te.AutopilotPolicy):
        _ = act.planner.nmpc  # built here, as ClosedLoop builds its autopilot's before run()
    t0 = time.perf_counter()
    obs, _ = env.reset(seed=seed)  # a new world per seed (the plugins hold the seed's draws)
    t1 = time.perf_counter()
    steps, done = 0, False
    while not done:
        obs, _, term, trunc, _ = env.step(act(obs))
        steps += 1
        done = term or trunc
    wall = time.perf_counter() - t1
    env.close()
    return steps, wall, t1 - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", type=Path, default=ROOT / "scenarios" / "paper_curve_1obs.toml")
    ap.add_argument("--duration", type=float, default=30.0)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--seed", type=int, default=3000)
    args = ap.parse_args()
    kinds = {
        "twin run": lambda p, o, s: _twin_run(p, o, s),
        "env + autopilot": lambda p, o, s: _env_episode(p, o, s, "autopilot"),
        "env + random": lambda p, o, s: _env_episode(p, o, s, "random"),
    }
    # Warm-up: the generated solver's build and load, the renderer's first context.
    _env_episode(args.scenario, {"scenario.duration_s": 2.0}, args.seed, "autopilot")
    out: dict = {}
    for label, sensors in SENSOR_SETS.items():
        over = {"scenario.duration_s": args.duration, **sensors}
        rates: dict[str, list[float]] = {k: [] for k in kinds}
        setups: dict[str, list[float]] = {k: [] for k in kinds}
        for _ in range(args.repeats):
            for kind, fn in kinds.items():
                steps, wall, setup = fn(args.scenario, over, args.seed)
                rates[kind].append(steps / wall)
                setups[kind].append(setup)
        med = {k: statistics.median(v) for k, v in rates.items()}
        setup = {k: statistics.median(v) for k, v in setups.items()}
        ref = med["twin run"]
        out[label] = {
            k: {"steps_per_s": round(v, 1), "ratio": round(v / ref, 3), "setup_s": round(setup[k], 3)}
            for k, v in med.items()
        }
        print(f"\nsensors: {label} ({args.duration:g} s of {args.scenario.stem}, seed {args.seed})")
        for k, v in med.items():
            what = "env.reset()" if k.startswith("env") else "ClosedLoop()"
            print(f"  {k:<16} {v:8.1f} steps/s   {v / ref:5.2f}x twin run   {what} {setup[k]:.2f} s")
    RESULTS.parent.mkdir(parents=True, exist_ok=True)
    with RESULTS.open("a", encoding="utf-8") as f:
        line = {
            "date": time.strftime("%Y-%m-%d %H:%M:%S"),
            "machine": platform.node(),
            "scenario": args.scenario.stem,
            "duration_s": args.duration,
            "seed": args.seed,
            "repeats": args.repeats,
            "results": out,
        }
        f.write(json.dumps(line) + "\n")


if __name__ == "__main__":
    main()
