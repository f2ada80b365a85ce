"""What recording costs: a closed-loop run writing its Rerun recording next to the same run
without one.

    python bench/bench_recording.py [SCENARIO.toml] [--seconds 60] [--repeats 2]

Both run in this process on the scenario's own sensors, for ``--seconds`` simulated seconds
(the goal moved out of reach). Reported: real-time factors, their ratio (target: recording
slows a run by at most 2x), the recording's size (target: under 20 MB for 60 s), whether
``rerun rrd verify`` accepts it, and its chunk count against what Rerun's own optimizer
(``rerun rrd optimize``) makes of the same file (target: at most 1.5x). How long the file takes
to load in Rerun's web viewer: ``bench/view_recording.py``.
"""

from __future__ import annotations

import argparse
import subprocess
import tempfile
import time
from pathlib import Path

from twin import load_scenario
from twin.io.recording import Recorder, chunk_count, rerun_cli
from twin.run.loop import ClosedLoop

RERUN_CLI = rerun_cli() or "rerun"


def _run(path: str, seconds: float, rrd: Path | None) -> float:
    ov = {"scenario.duration_s": str(seconds), "path.goal_tolerance_m": "1e-9"}
    sc = load_scenario(path, ov)
    loop = ClosedLoop(sc, seed=0)
    recorder = Recorder(sc, path=rrd) if rrd is not None else None
    t0 = time.perf_counter()
    res = loop.run(recorder=recorder)
    if recorder is not None:
        recorder.close()
    return res.summary["sim_s"] / (time.perf_counter() - t0)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("scenario", nargs="?", default="scenarios/paper_curve_1obs.toml")
    parser.add_argument("--seconds", type=float, default=60.0)
    parser.add_argument("--repeats", type=int, default=2)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        rrd = Path(tmp) / "recording.rrd"
        plain = max(_run(args.scenario, args.seconds, None) for _ in range(args.repeats))
        recorded = max(_run(args.scenario, args.seconds, rrd) for _ in range(args.repeats))
        size_mb = rrd.stat().st_size / 1e6
        verify = subprocess.run([RERUN_CLI, "rrd", "verify", str(rrd)], capture_output=True, text=True)
        opt = Path(tmp) / "optimized.rrd"
        subprocess.run(
            [RERUN_CLI, "rrd", "optimize", str(rrd), "-o", str(opt)], capture_output=True, check=True
        )
        ours, best = chunk_count(rrd), chunk_count(opt)
    print(f"scenario {args.scenario}, {args.seconds:g} s simulated, best of {args.repeats}")
    print(f"  --no-record: {plain:6.1f}x real time")
    print(f"  recording:   {recorded:6.1f}x real time, {size_mb:.1f} MB")
    print(f"  slow-down: {plain / recorded:.2f}x (target <= 2x); size target < 20 MB")
    print(f"  rerun rrd verify: {'ok' if verify.returncode == 0 else 'FAILED: ' + verify.stderr.strip()}")
    print(f"  chunks: {ours}, rerun rrd optimize makes {best}: {ours / best:.2f}x (target <= 1.5x)")


if __name__ == "__main__":
    main()
