"""Does a study scale with its workers? Runs per minute on 1 and 2 local workers and on Ray.

    python bench/bench_study_scaling.py [--seeds 10] [--solver sqp_codegen] [--skip-ray]

Table 2's study file (scenarios/studies/table2.toml: ideal sensors, 3 scenarios x prior on/off)
at its first ``--seeds`` seeds, with its pinned ``controller.solver`` set to ``--solver``, run
by ``twin study`` three times one after the other in this command: ``--workers 1``,
``--workers 2``, and ``--ray --workers 2`` (a local Ray started by the command). Each is a fresh
output directory, so every run is done. Printed: wall time of the whole command, runs per
minute, a run's own wall time (summary ``wall_s``) and the share of the workers' time spent in
runs (the rest is start-up, hand-over and the tail), the speed-up from 1 to 2 workers (target
at least 1.8) and Ray's runs per minute against the local pool's at 2 workers (target within
10 %). The results of the three must be
equal (the machine's timings aside): the command checks it.

Then the full Table 2 (300 runs) on 2 workers, if ``--table2`` is given: its wall time (target
at most 3 minutes on this machine), and (without ``--skip-ray``) the same on Ray with 2 workers,
Ray's rate against the local pool's on a whole study.
"""

from __future__ import annotations

import argparse
import tempfile
from pathlib import Path

from bench_loop import run_study, table2_study  # the same runner and study (this directory is on sys.path)


def _method_figures(rows: list[dict]) -> list[dict]:
    from twin.study import TIMING_COLUMNS

    return sorted(
        ({k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows), key=lambda r: r["run_id"]
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument(
        "--seeds",
        type=int,
        default=10,
        help="seeds of Table 2 per row (6 runs a seed; fewer make the start-up a larger share)",
    )
    parser.add_argument("--solver", default="sqp_codegen")
    parser.add_argument("--skip-ray", action="store_true")
    parser.add_argument("--table2", action="store_true", help="also the whole of Table 2 on 2 workers")
    args = parser.parse_args()
    modes = [("1 worker", ["--workers", "1"]), ("2 workers", ["--workers", "2"])]
    if not args.skip_ray:
        modes.append(("Ray, 2 workers", ["--ray", "--workers", "2"]))
    with tempfile.TemporaryDirectory(prefix="bench-scaling-") as tmp:
        study = table2_study(Path(tmp), args.solver)
        run_study(study, Path(tmp) / "warm", ["--workers", "1"], 1)  # the solver's compile, once
        results = {}
        print("| how | runs | wall (s) | runs per minute | a run's wall (s, mean) | workers busy |")
        print("|---|---|---|---|---|---|")
        for name, flags in modes:
            wall, rows = run_study(
                study, Path(tmp) / name.replace(" ", "_").replace(",", ""), flags, args.seeds
            )
            results[name] = (wall, rows)
            # Where a worker's time went: in runs (the rest is start-up, hand-over and the tail,
            # when one worker has no run left to take).
            run_wall = sum(float(r["wall_s"]) for r in rows)
            workers = int(flags[flags.index("--workers") + 1])
            print(
                f"| {name} | {len(rows)} | {wall:.1f} | {60.0 * len(rows) / wall:.1f} | "
                f"{run_wall / len(rows):.2f} | {100.0 * run_wall / (workers * wall):.0f} % |",
                flush=True,
            )
        rate = {k: len(rows) / wall for k, (wall, rows) in results.items()}
        print(f"\n2 workers / 1 worker: {rate['2 workers'] / rate['1 worker']:.2f}x (target at least 1.8)")
        if "Ray, 2 workers" in rate:
            ray = rate["Ray, 2 workers"] / rate["2 workers"]
            print(f"Ray / local pool at 2 workers: {ray:.2f} (target 0.9 or more)")
        first = _method_figures(next(iter(results.values()))[1])
        same = all(_method_figures(rows) == first for _, rows in results.values())
        print(f"results equal across the three: {'yes' if same else 'NO'}")
        if args.table2:
            wall, rows = run_study(study, Path(tmp) / "table2", ["--workers", "2"], None)
            print(
                f"\nTable 2, {len(rows)} runs on 2 workers: {wall:.0f} s (target at most 180 s)", flush=True
            )
            if not args.skip_ray:  # Ray's start and stop (about 6 s here) weigh less on a whole study
                ray_wall, ray_rows = run_study(
                    study, Path(tmp) / "table2_ray", ["--ray", "--workers", "2"], None
                )
                print(
                    f"Table 2 on Ray, 2 workers: {ray_wall:.0f} s; Ray / local pool: {wall / ray_wall:.2f} "
                    f"(target 0.9 or more); results equal: "
                    f"{'yes' if _method_figures(ray_rows) == _method_figures(rows) else 'NO'}"
                )


if __name__ == "__main__":
    main()
