"""Why the paper's method fails at long scan periods: one line per run, from its time series.

    python bench/scan_period_analysis.py [--scenarios 1obs 2obs 3obs] [--periods 2.76 3.5 4.2 5]
                                         [--seeds 3100 3101 ...] [--set KEY=VALUE ...]

Each run: ideal camera, scanning sonar at the given scan period, ``controller.solver =
"sqp_codegen"`` (the same optimum as IPOPT, 15x faster), any ``--set`` overrides (e.g.
``controller.r_th_rule='"sigma"'``). Per run: success, the minimum clearance (m), wall
contacts, the time it took (s), travelled / path length; per obstacle (in the scenario's order):
when it started moving (s), when its track started (s) and the vehicle-obstacle distance then
(m), how far it had moved by its first look after it started (m), the largest r_th (m) and
r_th at the closest approach (m); the time the vehicle spent reversing (u < -0.02 m/s, s).
Held-out seeds 3100 and up by default: no test, study or tuning uses them.
"""

from __future__ import annotations

import argparse
import math
import statistics
import sys
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parent.parent
if str(ROOT) not in sys.path:
    sys.path.insert(0, str(ROOT))


def analyse(scenario: str, period: float, seed: int, overrides: dict[str, str]) -> dict:
    """One run and what its time series says (see the module docstring)."""
    from twin.run.loop import ClosedLoop
    from twin.scenario import load_scenario

    ov = {
        "sensors.camera.mode": '"ideal"',
        "sensors.sonar.mode": '"scanning"',
        "sensors.sonar.scan_period_s": repr(float(period)),
        "controller.solver": '"sqp_codegen"',
        **overrides,
    }
    path = ROOT / "scenarios" / f"paper_curve_{scenario}.toml"
    sc = load_scenario(path if path.exists() else ROOT / "scenarios" / f"{scenario}.toml", ov)
    loop = ClosedLoop(sc, seed=seed)
    res = loop.run()
    s, cols = res.summary, res.columns
    ts = {c: res.rows[:, i] for i, c in enumerate(cols)}
    t = ts["t"]
    out = {
        "success": bool(s["success"]),
        "reached": bool(s["reached_goal"]),
        "clearance": s["clearance_m"],
        "walls": int(loop.tw.contact_counts["walls"]),
        "sim_s": s["sim_s"],
        "ratio": s["travelled_m"] / s["path_length_m"],
        "reversing_s": float(np.sum(ts["u"] < -0.02) * sc.controller.ts_s),
        "obstacles": [],
    }
    for i, _ in enumerate(sc.obstacles):
        speed = np.hypot(ts[f"obs{i}_vx"], ts[f"obs{i}_vy"])
        moving = np.flatnonzero(speed > 1e-9)
        t_move = float(t[moving[0]]) if moving.size else math.nan
        tracked = np.flatnonzero(np.isfinite(ts[f"obs{i}_x_est"]))
        dist = np.hypot(ts["x"] - ts[f"obs{i}_x"], ts["y"] - ts[f"obs{i}_y"])
        o = {"t_move": t_move, "t_track": math.nan, "d_track": math.nan, "moved_unseen": math.nan}
        if tracked.size:
            k0 = tracked[0]
            o["t_track"], o["d_track"] = float(t[k0]), float(dist[k0])
        if moving.size:
            # The first track update after the start shows as a jump in the estimate's velocity.
            m0 = moving[0]
            x0, y0 = ts[f"obs{i}_x"][m0], ts[f"obs{i}_y"][m0]
            vx = ts[f"obs{i}_vx_est"]
            seen = [k for k in range(m0 + 1, len(t)) if np.isfinite(vx[k]) and abs(vx[k] - vx[k - 1]) > 1e-6]
            if seen:
                k = seen[0]
                o["moved_unseen"] = float(math.hypot(ts[f"obs{i}_x"][k] - x0, ts[f"obs{i}_y"][k] - y0))
        r = ts[f"obs{i}_r_th"]
        o["r_th_max"] = float(np.nanmax(r)) if np.any(np.isfinite(r)) else math.nan
        kc = int(np.argmin(dist))
        o["r_th_closest"] = float(r[kc])
        o["closest_t"] = float(t[kc])
        out["obstacles"].append(o)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--scenarios", nargs="+", default=["1obs", "2obs", "3obs"])
    parser.add_argument("--periods", nargs="+", type=float, default=[2.76, 3.5, 4.2, 5.0])
    parser.add_argument("--seeds", nargs="+", type=int, default=list(range(3100, 3105)))
    parser.add_argument("--set", nargs="*", default=[], metavar="KEY=VALUE", help="scenario overrides")
    args = parser.parse_args()
    overrides = dict(kv.split("=", 1) for kv in args.set)
    print(f"overrides: {overrides or 'none (the paper method)'}")
    for period in args.periods:
        for name in args.scenarios:
            runs = [analyse(name, period, seed, overrides) for seed in args.seeds]
            for seed, r in zip(args.seeds, runs, strict=True):
                obs = "  ".join(
                    f"[move {o['t_move']:.0f}s track {o['t_track']:.0f}s at {o['d_track']:.1f}m "
                    f"unseen {o['moved_unseen']:.2f}m r_th max {o['r_th_max']:.1f} "
                    f"closest {o['r_th_closest']:.1f}]"
                    for o in r["obstacles"]
                )
                verdict = "ok " if r["success"] else "BAD"
                print(
                    f"{period:4.2f}s {name} seed {seed}: {verdict} clear {r['clearance']:+.2f} "
                    f"walls {r['walls']} {r['sim_s']:5.1f}s x{r['ratio']:.2f} "
                    f"rev {r['reversing_s']:4.1f}s {obs}"
                )
            ok = sum(r["success"] for r in runs)
            clear = statistics.mean(r["clearance"] for r in runs)
            ratio = statistics.mean(r["ratio"] for r in runs)
            walls = sum(r["walls"] > 0 for r in runs)
            print(
                f"== {period:4.2f}s {name}: {ok}/{len(runs)} success, clearance mean {clear:+.3f}, "
                f"wall runs {walls}, travelled x{ratio:.2f}"
            )


if __name__ == "__main__":
    main()
