"""Closed-loop speed at scale: Table 2's wall time, and the NMPC's input moves Nc = 1, 5, 25
with the fast solver (bench/bench_sensors.py gives the real-time factors).

    python bench/bench_loop.py [--solver NAME] [--table2-seeds 50] [--nc-seeds 10] [--skip-table2]

* Table 2: ``twin study scenarios/studies/table2.toml --workers 2`` at its 50 seeds (300 runs),
  wall time of the whole command;
* Nc: ``paper_curve_2obs`` and ``paper_curve_3obs`` on held-out seeds 3000-3009 (no test, study
  or tuning uses them), ideal and realistic sensors, Nc = 1, 5 and 25 (move blocking over the 25
  stages): success, clearance, travelled / path length, cross-track, solve time.
"""

from __future__ import annotations

import argparse
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from twin.loop import ClosedLoop
from twin.scenario import load_scenario

ROOT = Path(__file__).resolve().parent.parent
IDEAL = {"sensors.camera.mode": '"ideal"', "sensors.sonar.mode": '"ideal"'}
NC_SEEDS_FROM = 3000


def table2(seeds: int, workers: int = 2) -> None:
    """Wall time of ``twin study table2.toml`` (``seeds`` seeds a row, 6 rows)."""
    with tempfile.TemporaryDirectory() as out:
        cmd = [sys.executable, "-m", "twin.cli", "study", str(ROOT / "scenarios/studies/table2.toml")]
        cmd += ["--out", out, "--workers", str(workers), "--seeds", str(seeds)]
        t0 = time.perf_counter()
        proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
        wall = time.perf_counter() - t0
        if proc.returncode != 0:
            print(proc.stderr[-2000:])
            raise SystemExit(f"table2 study failed (exit {proc.returncode})")
        runs = sum(1 for _ in Path(out).glob("runs/*/summary.json")) or 6 * seeds
    verdict = "meets" if seeds < 50 or wall <= 120.0 else "MISSES"
    print(f"\nTable 2: {6 * seeds} runs on {workers} workers in {wall:.1f} s wall ({runs} summaries)")
    print(f"  {verdict} the target of <= 120 s for 300 runs" if seeds == 50 else "  (not the 50-seed target)")


def nc_sweep(solver: str, seeds: int) -> None:
    """Closed-loop result at Nc = 1, 5, 25 on the 2- and 3-obstacle scenarios."""
    print(f"\nNc sweep, solver {solver}, held-out seeds {NC_SEEDS_FROM}-{NC_SEEDS_FROM + seeds - 1}")
    head = f"{'scenario':<18}{'sensors':<10}{'Nc':>4}{'success':>9}{'clear m':>9}{'trav/len':>10}"
    print(head + f"{'xtrack m':>10}{'solve ms med':>14}{'p95':>7}{'max':>7}")
    for name in ("paper_curve_2obs", "paper_curve_3obs"):
        for label, sensors in (("ideal", IDEAL), ("realistic", {})):
            for nc in (1, 5, 25):
                ok, clear, ratio, cross, med, p95, mx = 0, [], [], [], [], [], []
                for seed in range(NC_SEEDS_FROM, NC_SEEDS_FROM + seeds):
                    over = {"controller.solver": f'"{solver}"', "controller.nc": str(nc), **sensors}
                    s = ClosedLoop(load_scenario(ROOT / "scenarios" / f"{name}.toml", over), seed=seed).run()
                    s = s.summary
                    ok += bool(s["success"])
                    clear.append(s["clearance_m"])
                    ratio.append(s["travelled_m"] / s["path_length_m"])
                    cross.append(s["cross_track_m"]["mean"])
                    med.append(s["nmpc_ms"]["median"])
                    p95.append(s["nmpc_ms"]["p95"])
                    mx.append(s["nmpc_ms"]["max"])
                print(
                    f"{name:<18}{label:<10}{nc:>4}{ok:>6}/{seeds:<2}{statistics.mean(clear):>9.3f}"
                    f"{statistics.mean(ratio):>10.2f}{statistics.mean(cross):>10.3f}"
                    f"{statistics.median(med):>14.2f}{max(p95):>7.2f}{max(mx):>7.2f}"
                )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solver", default=None, help="the fast solver (default: the scenarios' own)")
    parser.add_argument("--table2-seeds", type=int, default=50)
    parser.add_argument("--nc-seeds", type=int, default=10)
    parser.add_argument("--skip-table2", action="store_true")
    args = parser.parse_args()
    fast = args.solver or load_scenario(ROOT / "scenarios" / "paper_curve_1obs.toml").controller.solver
    if not args.skip_table2:
        table2(args.table2_seeds)
    nc_sweep(fast, args.nc_seeds)


if __name__ == "__main__":
    main()
