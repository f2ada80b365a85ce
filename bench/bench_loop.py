"""Closed-loop speed at scale: Table 2's wall time per solver, and the NMPC's input moves
Nc = 1, 5, 25 with the fast solver.

    python bench/bench_loop.py [--solvers ipopt sqp_codegen] [--table2-seeds 50]
                               [--nc-solver sqp_codegen] [--nc-seeds 10] [--skip-table2] [--skip-nc]

* Table 2: ``twin study scenarios/studies/table2.toml --workers 2`` at its 50 seeds (300 runs),
  the wall time of the whole command, once per solver (the study file as shipped, with
  ``controller.solver`` added to its [fixed] section), one after the other in this command;
* Nc: ``paper_curve_2obs`` and ``paper_curve_3obs`` on held-out seeds 3000-3009 (no test, study
  or tuning uses them), ideal and realistic sensors, Nc = 1, 5 and 25 (move blocking over the 25
  stages), as two studies on two workers: success, clearance, travelled / path length,
  cross-track, solve time. bench/bench_sensors.py gives the real-time factors.
"""

from __future__ import annotations

import argparse
import re
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
NC_SEEDS_FROM = 3000


def _study_file(directory: Path, name: str, body: str) -> Path:
    path = directory / f"{name}.toml"
    path.write_text(body, encoding="utf-8")
    return path


def run_study(study: Path, out: Path, flags: list[str], seeds: int | None = None) -> tuple[float, list[dict]]:
    """Run ``twin study STUDY --out OUT FLAGS [--seeds N]``; its wall time (s) and results.csv rows."""
    from twin.study import read_results

    cmd = [sys.executable, "-m", "twin.cli", "study", str(study), "--out", str(out), *flags]
    if seeds is not None:
        cmd += ["--seeds", str(seeds)]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, cwd=ROOT)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        print(proc.stderr[-2000:])
        raise SystemExit(f"{study.name} {' '.join(flags)} failed (exit {proc.returncode})")
    return wall, read_results(out / "results.csv")


def _run_study(study: Path, out: Path, workers: int, seeds: int | None = None) -> tuple[float, list[dict]]:
    """``run_study`` on ``workers`` local workers."""
    return run_study(study, out, ["--workers", str(workers)], seeds)


def table2_study(directory: Path, solver: str) -> Path:
    """scenarios/studies/table2.toml with ``solver`` as its solver and its scenarios' paths made
    absolute, written to ``directory/table2_<solver>.toml``."""
    src = (ROOT / "scenarios/studies/table2.toml").read_text(encoding="utf-8")
    scen = str(ROOT / "scenarios").replace("\\", "/")
    src = src.replace('"../paper_curve_', f'"{scen}/paper_curve_')
    # The shipped file pins the solver it was measured with: this run's replaces it.
    body = re.sub(r"(?m)^controller\.solver = .*$", f'controller.solver = "{solver}"', src, count=1)
    if body == src and f'controller.solver = "{solver}"' not in src:
        body = src.replace("[fixed]\n", f'[fixed]\ncontroller.solver = "{solver}"\n', 1)
    return _study_file(directory, f"table2_{solver}", body)


def table2(solvers: list[str], seeds: int, workers: int = 2) -> None:
    """Wall time of ``twin study table2.toml`` (``seeds`` seeds a row, 6 rows), per solver."""
    print(f"\nTable 2 ({6 * seeds} runs, {workers} workers, ideal sensors), wall time of the whole command")
    print(f"{'solver':<14}{'wall s':>9}{'runs':>6}{'success':>9}{'clear m':>9}{'nmpc ms med':>13}")
    walls = {}
    with tempfile.TemporaryDirectory() as tmp:
        for solver in solvers:
            study = table2_study(Path(tmp), solver)
            wall, rows = _run_study(study, Path(tmp) / f"out_{solver}", workers, seeds)
            ok = sum(r["success"] == "true" for r in rows)
            clear = statistics.mean(float(r["clearance_m"]) for r in rows)
            med = statistics.median(float(r["nmpc_ms.median"]) for r in rows)
            walls[solver] = wall
            print(f"{solver:<14}{wall:>9.1f}{len(rows):>6}{ok:>5}/{len(rows):<3}{clear:>9.3f}{med:>13.2f}")
    if seeds == 50:
        best = min(walls, key=walls.get)
        verdict = "meets" if walls[best] <= 120.0 else "MISSES"
        print(f"  fastest: {best}, {walls[best]:.0f} s: {verdict} the target of <= 120 s for 300 runs")


def nc_sweep(solver: str, seeds: int, workers: int = 2) -> None:
    """Closed-loop result at Nc = 1, 5, 25 on the 2- and 3-obstacle scenarios."""
    print(f"\nNc sweep, solver {solver}, held-out seeds {NC_SEEDS_FROM}-{NC_SEEDS_FROM + seeds - 1}")
    head = f"{'scenario':<18}{'sensors':<10}{'Nc':>4}{'success':>9}{'clear m':>9}{'trav/len':>10}"
    print(head + f"{'xtrack m':>10}{'solve ms med':>14}{'p95':>7}{'max':>10}")
    scen = str(ROOT / "scenarios").replace("\\", "/")
    sensors = {
        "ideal": 'sensors.camera.mode = "ideal"\nsensors.sonar.mode = "ideal"\n',
        "realistic": "",  # the scenarios' own: rendered camera, scanning sonar
    }
    with tempfile.TemporaryDirectory() as tmp:
        for label, fixed in sensors.items():
            body = (
                f'[study]\nname = "nc_{label}"\ndescription = "bench: Nc = 1, 5, 25"\n'
                f'scenarios = ["{scen}/paper_curve_2obs.toml", "{scen}/paper_curve_3obs.toml"]\n'
                f"seeds = {seeds}\nfirst_seed = {NC_SEEDS_FROM}\n\n"
                f'[fixed]\ncontroller.solver = "{solver}"\n{fixed}\n[grid]\ncontroller.nc = [1, 5, 25]\n'
            )
            _, rows = _run_study(_study_file(Path(tmp), f"nc_{label}", body), Path(tmp) / label, workers)
            for name in ("paper_curve_2obs", "paper_curve_3obs"):
                for nc in ("1", "5", "25"):
                    cell = [r for r in rows if r["scenario"] == name and r["controller.nc"] == nc]
                    ok = sum(r["success"] == "true" for r in cell)

                    def col(key: str, rows_: list[dict] = cell) -> list[float]:
                        return [float(r[key]) for r in rows_]

                    ratio = [t / p for t, p in zip(col("travelled_m"), col("path_length_m"), strict=True)]
                    print(
                        f"{name:<18}{label:<10}{nc:>4}{ok:>6}/{len(cell):<2}{statistics.mean(col('clearance_m')):>9.3f}"
                        f"{statistics.mean(ratio):>10.2f}{statistics.mean(col('cross_track_m.mean')):>10.3f}"
                        f"{statistics.median(col('nmpc_ms.median')):>14.2f}{max(col('nmpc_ms.p95')):>7.2f}"
                        f"{max(col('nmpc_ms.max')):>10.1f}"
                    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--solvers", nargs="+", default=["ipopt", "sqp_codegen"], help="Table 2's solvers")
    parser.add_argument("--table2-seeds", type=int, default=50)
    parser.add_argument("--nc-solver", default="sqp_codegen", help="the Nc sweep's solver")
    parser.add_argument("--nc-seeds", type=int, default=10)
    parser.add_argument("--skip-table2", action="store_true")
    parser.add_argument("--skip-nc", action="store_true")
    args = parser.parse_args()
    if not args.skip_table2:
        table2(args.solvers, args.table2_seeds)
    if not args.skip_nc:
        nc_sweep(args.nc_solver, args.nc_seeds)


if __name__ == "__main__":
    main()
