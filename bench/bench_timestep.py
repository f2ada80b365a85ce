"""Would a coarser physics step keep the twin's fidelity? The paper's model against the twin at
several ``physics.timestep_s``.

    python bench/bench_timestep.py [--steps 0.002 0.004 0.005 0.01] [--seconds 60]

The fidelity test's case (tests/test_fidelity.py): steps and sinusoids in f_u and f_r over
60 s with the paper's disturbance, the twin (Euler, its default) against scipy's DOP853 on the
paper's eq. 1-3 (rtol 1e-11), each input held over a physics step as the twin holds it. Printed
per step: the largest position error (mm) and heading error (deg) over the run, against the
bound of 5 mm and 0.1 deg, and the physics' wall time for the run (s). The reference
integration is the test's own (imported from it, so the two cannot drift apart).
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(ROOT / "tests"))

import test_fidelity as fid  # noqa: E402  (the test's reference model and inputs)

from twin import Twin  # noqa: E402
from twin.scenario import scenario_from_dict  # noqa: E402


def errors(dt: float, seconds: float) -> tuple[float, float, float]:
    """(max position error m, max heading error deg, wall s of the twin's steps) at step dt."""
    sc = scenario_from_dict(
        {"scenario": {"name": "fidelity"}, "physics": {"timestep_s": dt}, "disturbance": {"enabled": True}}
    )
    tw = Twin(sc)
    tw.reset(seed=0)
    n = round(seconds / dt)
    traj = [tw.truth()]
    t0 = time.perf_counter()
    for k in range(n):
        tw.set_body_force(*fid.steps_and_sines(k * dt))
        tw.step()
        traj.append(tw.truth())
    wall = time.perf_counter() - t0
    twin = np.array(traj)
    ts = np.arange(n + 1) * dt
    ref = fid.reference_trajectory(ts, fid.paper_disturbance)
    pos = np.hypot(twin[:, 0] - ref[:, 0], twin[:, 1] - ref[:, 1]).max()
    head = np.degrees(np.abs(twin[:, 2] - ref[:, 2])).max()
    return float(pos), float(head), wall


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--steps", type=float, nargs="+", default=[0.002, 0.004, 0.005, 0.01])
    parser.add_argument("--seconds", type=float, default=60.0)
    args = parser.parse_args()
    cols = ("physics.timestep_s", "position error (mm)", "heading error (deg)", "within 5 mm / 0.1 deg")
    print("| " + " | ".join((*cols, "physics wall (s)")) + " |")
    print("|---|---|---|---|---|")
    for dt in args.steps:
        pos, head, wall = errors(dt, args.seconds)
        ok = "yes" if pos < 0.005 and head < 0.1 else "no"
        print(f"| {dt:g} | {pos * 1000:.2f} | {head:.3f} | {ok} | {wall:.2f} |", flush=True)


if __name__ == "__main__":
    main()
