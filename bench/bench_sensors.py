"""Real-time factor of a closed-loop run with the realistic sensors next to the ideal ones.

    python bench/bench_sensors.py [SCENARIO.toml] [--seconds 60] [--repeats 2]

The same scenario and seed run here, in this process, once with its realistic sensors
(rendered overhead camera + ArUco, scanning sonar) and once with the ideal ones, each for
``--seconds`` simulated seconds (the goal test is moved out of reach so both run the whole
time). Reported: simulated seconds per wall second of each, their ratio, and where the
realistic run's extra time goes (camera frames, sonar pings). Target: the realistic run at
10x real time or more on this machine.
"""

from __future__ import annotations

import argparse
import time

from twin import load_scenario
from twin.run.loop import ClosedLoop

IDEAL = {"sensors.camera.mode": '"ideal"', "sensors.sonar.mode": '"ideal"'}
REALISTIC = {"sensors.camera.mode": '"rendered"', "sensors.sonar.mode": '"scanning"'}


def _run(path: str, seconds: float, overrides: dict[str, str]) -> tuple[float, dict]:
    # The goal is never reached (zero tolerance, and the extension is long enough at 0.2 m/s),
    # so both runs cover the same simulated time.
    ov = {"scenario.duration_s": str(seconds), "path.goal_tolerance_m": "1e-9", **overrides}
    loop = ClosedLoop(load_scenario(path, ov), seed=0)
    t0 = time.perf_counter()
    res = loop.run()
    wall = time.perf_counter() - t0
    return res.summary["sim_s"] / wall, res.summary


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default="scenarios/paper_curve_1obs.toml")
    parser.add_argument("--seconds", type=float, default=60.0, help="simulated seconds per run")
    parser.add_argument("--repeats", type=int, default=2, help="best of this many runs each")
    parser.add_argument(
        "--solver", default=None, help="controller.solver for both runs (default: the scenario's)"
    )
    args = parser.parse_args()
    solver = {"controller.solver": f'"{args.solver}"'} if args.solver else {}

    best = {}
    for name, ov in (("ideal", IDEAL), ("realistic", REALISTIC)):
        runs = [_run(args.scenario, args.seconds, {**ov, **solver}) for _ in range(args.repeats)]
        best[name] = max(runs, key=lambda r: r[0])
    rt_i, rt_r, s_r = best["ideal"][0], best["realistic"][0], best["realistic"][1]
    cam, son = s_r["sensors"]["camera"], s_r["sensors"]["sonar"]
    print(
        f"scenario {args.scenario}, {args.seconds:g} s simulated, best of {args.repeats}, "
        f"solver {args.solver or 'as in the scenario'}"
    )
    print(f"  ideal sensors:     {rt_i:6.1f}x real time")
    print(
        f"  realistic sensors: {rt_r:6.1f}x real time  ({cam['frames']} frames, {cam['full_frames']} full, "
        f"{son['pings']} pings, {son['scans']} scans)"
    )
    print(f"  ratio realistic / ideal: {rt_r / rt_i:.2f}")
    extra_ms = (1.0 / rt_r - 1.0 / rt_i) * s_r["sim_s"] * 1000.0
    per_frame = extra_ms / max(1, cam["frames"])
    print(f"  extra wall time of the realistic sensors: {per_frame:.2f} ms per camera frame (sonar included)")
    print(f"  target >= 10x real time with realistic sensors: {'met' if rt_r >= 10.0 else 'NOT met'}")


if __name__ == "__main__":
    main()
