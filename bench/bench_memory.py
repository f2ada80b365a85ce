"""Memory over many runs in one worker process: RSS, the Python heap, open files, threads and GL
contexts after every 20 runs.

    python bench/bench_memory.py [SCENARIO.toml] [--runs 200] [--every 20] [--seconds 3]
                                 [--camera rendered|ideal] [--record] [--no-store] [--tracemalloc]

The runs are a study's jobs, made as ``twin study`` makes them (a study file with the scenario,
its duration cut to ``--seconds`` simulated seconds and the camera mode in [fixed], one seed a
run from 1000), and run one after the other in this process by ``twin.study.run_job``: the
function a study's worker process calls for every job it is given (a local pool's worker and a
Ray worker alike). Each job's outputs are then written as the study's driver writes them
(``twin.study.store``, into a temporary directory; ``--no-store``: the worker's part alone).
The default scenario runs the realistic sensors: the rendered overhead camera (two EGL contexts
a run) and the scanning sonar (ray casting); ``--record`` also writes each run's Rerun
recording, as ``twin study --record`` does.

After every ``--every`` runs, measured in place (nothing is collected first: the process is left
as a worker leaves it):

* RSS: VmRSS from /proc/self/status;
* the Python heap: pymalloc's blocks in use (``sys.getallocatedblocks``), and with
  ``--tracemalloc`` the traced size (tracemalloc slows the runs about 1.8x);
* open file descriptors (/proc/self/fd) and threads (/proc/self/task);
* what is still alive from earlier runs (gc's tracked objects, counted, not collected): GL
  contexts not freed, the camera's views and cameras, MuJoCo renderers, and the runs' worlds
  (``Twin``); a world alive after its run waits for the cycle collector, with its MjModel and
  MjData.

Reported: the table, the growth per ``--every`` runs after the first block (the first runs warm
up: libraries' caches, the allocator's arenas, the EGL display), and one JSON line appended to
bench/results/bench_memory.jsonl. At the end one full collection (``gc.collect``) shows how much
of the RSS was garbage the cycle collector had not reached. Target: memory flat, i.e. the RSS
after the last run at most ``ALLOWANCE_MB`` above its value after the first block, whatever the
number of runs, no file descriptor or thread more than after the first block, no GL context,
camera or world left alive from a finished run.
"""

from __future__ import annotations

import argparse
import datetime
import gc
import itertools
import json
import os
import platform
import subprocess
import sys
import tempfile
import time
import tracemalloc
from pathlib import Path

from twin.study import load_study, run_job, store

ROOT = Path(__file__).resolve().parent.parent
RESULTS = ROOT / "bench" / "results" / "bench_memory.jsonl"
# RSS growth after the first block still called flat, however many runs: tests/test_long_runs.py's
# bound over its 20 runs, which leaves room for two of glibc malloc's one-off steps (~9.4 MiB each,
# measured: the camera's noise buffer moving from a mapping of its own to the heap). A leak grows
# with the runs: one overhead camera left open costs ~200 MB, a run's world left to the cycle
# collector 4-9 MB a run (measured; see there).
ALLOWANCE_MB = 25.0


def rss_mb() -> float:
    """Resident set size (MB, as /proc/self/status reports it)."""
    with open("/proc/self/status", encoding="ascii") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    raise RuntimeError("no VmRSS in /proc/self/status")


def open_fds() -> int:
    """Open file descriptors (the listing's own descriptor left out)."""
    return len(os.listdir("/proc/self/fd")) - 1


def threads() -> int:
    return len(os.listdir("/proc/self/task"))


def alive() -> dict[str, int]:
    """Objects of finished runs still in memory, counted among gc's tracked objects (nothing is
    collected): open GL contexts, the camera's views and cameras, renderers, worlds."""
    from sensors import camera
    from sensors.camera import OverheadCamera, _View
    from twin.physics.sim import Twin

    # The views the process keeps for its next camera are counted apart ("kept", at most the
    # pool's bound), with their GL contexts.
    kept = camera._VIEWS
    counts = {"gl_open": 0, "views": 0, "kept": len(kept), "cameras": 0, "renderers": 0, "twins": 0}
    for o in gc.get_objects():
        t = type(o)
        if t.__name__ == "GLContext" and t.__module__.startswith("mujoco"):
            counts["gl_open"] += getattr(o, "_context", None) is not None and not kept.holds(o)
        elif t is _View:
            counts["views"] += not kept.holds(o)
        elif t is OverheadCamera:
            counts["cameras"] += 1
        elif t.__name__ == "Renderer" and t.__module__.startswith("mujoco"):
            counts["renderers"] += 1
        elif t is Twin:
            counts["twins"] += 1
    return counts


def sample(runs: int, wall_s: float) -> dict:
    row = {
        "runs": runs,
        "rss_mb": round(rss_mb(), 1),
        "py_blocks": sys.getallocatedblocks(),
        "fds": open_fds(),
        "threads": threads(),
        **alive(),
        "gen2_collections": gc.get_stats()[2]["collections"],
        "wall_s": round(wall_s, 1),
    }
    if tracemalloc.is_tracing():
        row["traced_mb"] = round(tracemalloc.get_traced_memory()[0] / 1e6, 2)
    return row


def study_file(directory: Path, scenario: Path, runs: int, seconds: float, camera: str) -> Path:
    """A study of ``runs`` seeds of ``scenario``, cut to ``seconds``, with this camera."""
    scen = str(scenario.resolve()).replace("\\", "/")
    body = (
        f'[study]\nname = "bench_memory"\ndescription = "bench: memory over consecutive runs"\n'
        f'scenarios = ["{scen}"]\nseeds = {runs}\n\n'
        f'[fixed]\nscenario.duration_s = {seconds!r}\nsensors.camera.mode = "{camera}"\n'
    )
    path = directory / "bench_memory.toml"
    path.write_text(body, encoding="utf-8")
    return path


def git_revision() -> str:
    try:
        rev = subprocess.run(
            ["git", "rev-parse", "--short", "HEAD"], capture_output=True, text=True, cwd=ROOT, check=True
        ).stdout.strip()
        dirty = subprocess.run(["git", "status", "--porcelain"], capture_output=True, text=True, cwd=ROOT)
        return rev + ("-dirty" if dirty.stdout.strip() else "")
    except (OSError, subprocess.CalledProcessError):
        return "unknown"


def print_row(r: dict, prev: dict | None) -> None:
    grow = f"{r['rss_mb'] - prev['rss_mb']:+9.1f}" if prev is not None else f"{'':>9}"
    traced = f"{r['traced_mb']:>8.2f}" if "traced_mb" in r else ""
    print(
        f"{r['runs']:>5}{r['rss_mb']:>9.1f}{grow}{r['py_blocks']:>10}{r['fds']:>5}{r['threads']:>5}"
        f"{r['gl_open']:>5}{r['views']:>6}{r['cameras']:>5}{r['renderers']:>5}{r['twins']:>6}"
        f"{r['gen2_collections']:>6}{r['wall_s']:>8.1f}{traced}",
        flush=True,
    )


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default=str(ROOT / "scenarios" / "paper_curve_2obs.toml"))
    parser.add_argument("--runs", type=int, default=200, help="consecutive runs in this process")
    parser.add_argument("--every", type=int, default=20, help="measure after every this many runs")
    parser.add_argument("--seconds", type=float, default=3.0, help="simulated seconds per run")
    parser.add_argument("--camera", choices=("rendered", "ideal"), default="rendered")
    parser.add_argument("--record", action="store_true", help="record every run (twin study --record)")
    parser.add_argument("--no-store", action="store_true", help="do not write the runs' outputs")
    parser.add_argument("--tracemalloc", action="store_true", help="also trace the Python heap (slow)")
    parser.add_argument("--no-save", action="store_true", help=f"do not append to {RESULTS.name}")
    args = parser.parse_args()
    if args.runs < 2 * args.every:
        parser.error("--runs must be at least twice --every (a warm-up block and one to compare)")

    print(
        f"scenario {args.scenario}, {args.runs} runs of {args.seconds:g} s in this process "
        f"(twin.study.run_job{'' if args.no_store else ' + store'}), camera {args.camera}, "
        f"record {'on' if args.record else 'off'}, measured every {args.every} runs"
    )
    head = f"{'runs':>5}{'RSS MB':>9}{'+MB':>9}{'py blks':>10}{'fds':>5}{'thr':>5}{'GL':>5}{'views':>6}"
    head += f"{'cams':>5}{'rndr':>5}{'twins':>6}{'gen2':>6}{'wall s':>8}"
    print(head + ("  trac MB" if args.tracemalloc else ""))
    if args.tracemalloc:
        tracemalloc.start()
    rows = [sample(0, 0.0)]
    print_row(rows[0], None)
    failed = []
    with tempfile.TemporaryDirectory(prefix="bench-memory-") as tmp:
        study = study_file(Path(tmp), Path(args.scenario), args.runs, args.seconds, args.camera)
        jobs = load_study(study).jobs(args.record)
        out = Path(tmp) / "out"
        t0 = time.perf_counter()
        for i, job in enumerate(jobs, 1):
            res = run_job(job)
            if "error" in res:
                failed.append(res["error"])
            if not args.no_store:
                store(out, res)
            del res
            if i % args.every == 0 or i == len(jobs):
                rows.append(sample(i, time.perf_counter() - t0))
                print_row(rows[-1], rows[-2])
        collected = gc.collect()
        after_gc = sample(len(jobs), time.perf_counter() - t0)
    print(
        f"after gc.collect() ({collected} objects): RSS {after_gc['rss_mb']:.1f} MB "
        f"({after_gc['rss_mb'] - rows[-1]['rss_mb']:+.1f}), worlds alive {after_gc['twins']}, "
        f"GL contexts open {after_gc['gl_open']}"
    )
    if failed:
        print(f"{len(failed)} run(s) failed, the first: {failed[0]}")

    blocks = rows[1:]
    first, last = blocks[0], blocks[-1]
    total = last["rss_mb"] - first["rss_mb"]
    per_block = total * args.every / (last["runs"] - first["runs"])
    worst = max(b["rss_mb"] - a["rss_mb"] for a, b in itertools.pairwise(blocks))
    left = {k: last[k] for k in ("gl_open", "views", "cameras", "renderers")}
    print(
        f"growth after the first {args.every} runs: {per_block:+.2f} MB per {args.every} runs on average "
        f"({per_block / args.every:+.3f} MB a run), worst block {worst:+.1f} MB; "
        f"fds {first['fds']} -> {last['fds']}, threads {first['threads']} -> {last['threads']}, "
        f"py blocks {first['py_blocks']} -> {last['py_blocks']}"
    )
    flat = (
        total < ALLOWANCE_MB
        and last["fds"] <= first["fds"]
        and last["threads"] <= first["threads"]
        and not any(left.values())
        and last["twins"] == 0
    )
    print(
        f"target: RSS growth from run {first['runs']} to run {last['runs']} below {ALLOWANCE_MB:g} MB "
        f"(measured {total:+.1f} MB), no fd, thread, GL context or world left from a finished run: "
        f"{'met' if flat else 'NOT met'}"
    )
    if not args.no_save:
        line = {
            "bench": "bench_memory",
            "date": datetime.datetime.now(datetime.UTC).isoformat(timespec="seconds"),
            "git": git_revision(),
            "host": platform.node(),
            "cpus": os.cpu_count(),
            "python": platform.python_version(),
            "scenario": Path(args.scenario).name,
            "runs": args.runs,
            "every": args.every,
            "seconds": args.seconds,
            "camera": args.camera,
            "record": args.record,
            "store": not args.no_store,
            "failed_runs": len(failed),
            "rows": rows,
            "after_gc_collect": after_gc,
            "growth_mb_per_block": round(per_block, 2),
            "worst_block_mb": round(worst, 1),
            "growth_mb_after_first_block": round(total, 1),
            "allowance_mb": ALLOWANCE_MB,
            "flat": flat,
        }
        RESULTS.parent.mkdir(parents=True, exist_ok=True)
        with open(RESULTS, "a", encoding="utf-8") as f:
            f.write(json.dumps(line) + "\n")
        print(f"appended to {RESULTS.relative_to(ROOT)}")


if __name__ == "__main__":
    main()
