"""The ``twin`` command.

    twin run SCENARIO.toml [--out DIR] [--seed N] [--set key=value ...] [--no-record] [--connect [URL]]
    twin drive SCENARIO.toml [--seconds S] [--fins LEFT RIGHT] [--seed N] [--set key=value ...]
    twin study STUDY.toml [--out DIR] [--workers N] [--seeds N] [--ray [ADDRESS]] [--record]
    twin plot DIR

``run`` runs the paper's closed loop headless and writes DIR/summary.json,
DIR/timeseries.csv and DIR/recording.rrd (Rerun; ``--no-record`` skips it,
``--connect`` streams it live to a viewer). ``drive`` is an open-loop drive: it holds the given fin
frequencies and prints where the vehicle went. Exit codes: 0 after a completed
run whatever its outcome, 2 bad input (one line), 1 internal error.
"""

from __future__ import annotations

import argparse
import math
import os
import sys
import tempfile
import time
from collections.abc import Sequence
from pathlib import Path

from twin.outputs import summary_text, terminal_bar, timeseries_text, write_atomic
from twin.scenario import ScenarioError, load_scenario


def _parse_sets(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise ScenarioError(f"--set {item!r}: expected key=value, e.g. --set vehicle.d11=60")
        out[key.strip()] = value.strip()
    return out


def _cmd_drive(args: argparse.Namespace) -> int:
    from twin.sim import Twin

    sc = load_scenario(args.scenario, _parse_sets(args.set))
    tw = Twin(sc)
    tw.reset(seed=args.seed)
    left, right = args.fins
    tw.set_fin_frequencies(left, right)
    start = tw.truth()
    wall0 = time.perf_counter()
    tw.advance(args.seconds)
    wall = time.perf_counter() - wall0
    x, y, psi, u, v, r = tw.truth()
    print(f"scenario   {sc.scenario.name} (seed {tw.seed})")
    print(f"fins       left {left:g} Hz, right {right:g} Hz for {tw.time:.1f} s")
    print(f"start      x {start[0]:.3f} m, y {start[1]:.3f} m, psi {math.degrees(start[2]):.1f} deg")
    print(f"end        x {x:.3f} m, y {y:.3f} m, psi {math.degrees(psi):.1f} deg")
    print(f"velocity   u {u:.3f} m/s, v {v:.3f} m/s, r {r:.3f} rad/s")
    print(f"moved      {math.hypot(x - start[0], y - start[1]):.3f} m")
    print(f"contacts   obstacles {tw.contact_counts['obstacles']}, walls {tw.contact_counts['walls']}")
    print(f"wall time  {wall:.2f} s ({tw.time / max(wall, 1e-9):.0f}x real time)")
    return 0


class _SimProgress:
    """tqdm's bar over simulated seconds, fed by the loop's ``progress(t, duration)`` callback."""

    def __init__(self, duration_s: float) -> None:
        self.bar = terminal_bar(round(duration_s), "sim s")

    def __call__(self, t: float, duration: float) -> None:
        self.bar.update(max(0, round(t) - self.bar.n))

    def close(self) -> None:
        self.bar.close()


def _cmd_run(args: argparse.Namespace) -> int:
    from twin.loop import ClosedLoop

    sc = load_scenario(args.scenario, _parse_sets(args.set))
    out = Path(args.out) if args.out else Path("runs") / sc.scenario.name
    if out.exists() and not out.is_dir():
        raise ScenarioError(f"--out {out}: exists and is not a directory")
    record = not args.no_record
    if args.connect is not None:
        from twin.recording import DEFAULT_VIEWER_URL, check_viewer

        try:
            check_viewer(args.connect or DEFAULT_VIEWER_URL)
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None
    progress = _SimProgress(sc.scenario.duration_s) if sys.stderr.isatty() else None
    recorder, rrd_tmp, done = None, None, False
    created = not out.exists()
    try:
        if record or args.connect is not None:
            from twin.recording import Recorder

            if record:
                out.mkdir(parents=True, exist_ok=True)
                # Written under a temporary name and renamed when the run is done: an interrupted
                # run leaves no half-written recording.rrd.
                fd, name = tempfile.mkstemp(dir=out, prefix=".recording.rrd.")
                os.close(fd)
                rrd_tmp = Path(name)
            recorder = Recorder(sc, path=rrd_tmp, connect=args.connect)
        result = ClosedLoop(sc, seed=args.seed).run(progress, recorder)
        done = True
    finally:
        if recorder is not None:
            try:
                recorder.close()
            except RuntimeError as exc:  # a live viewer that went away mid-run: say so, keep the file
                print(f"twin: warning: the recording was not fully delivered: {exc}", file=sys.stderr)
        if rrd_tmp is not None:
            if done:
                os.chmod(rrd_tmp, 0o644)
                os.replace(rrd_tmp, out / "recording.rrd")
            else:
                rrd_tmp.unlink(missing_ok=True)
                if created and not any(out.iterdir()):
                    out.rmdir()
    if progress is not None:
        progress.close()
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(out / "timeseries.csv", timeseries_text(result.columns, result.rows))
    write_atomic(out / "summary.json", summary_text(result.summary))
    s = result.summary
    clearance = "n/a" if s["clearance_m"] is None else f"{s['clearance_m']:.3f} m"
    print(
        f"{s['scenario']} seed {s['seed']}: success={s['success']} reached_goal={s['reached_goal']} "
        f"collisions={s['collisions']} contacts={s['contacts']} clearance={clearance} "
        f"cross_track_mean={s['cross_track_m']['mean']:.3f} m nmpc_median={s['nmpc_ms']['median']:.1f} ms "
        f"failures={s['nmpc_failures']} sim={s['sim_s']:.1f} s realtime={s['realtime_factor']:.0f}x -> {out}"
    )
    return 0


def _cmd_study(args: argparse.Namespace) -> int:
    from twin.study import load_study, run_study

    if args.workers is not None and args.workers < 1:
        raise ScenarioError(f"--workers {args.workers}: must be >= 1")
    study = load_study(args.study, seeds=args.seeds)
    out = Path(args.out) if args.out else Path("runs") / "studies" / study.name
    ray_address = False if args.ray is None else (args.ray or None)
    outcome = run_study(
        study,
        out,
        workers=args.workers,
        ray_address=ray_address,
        record=args.record,
        progress=sys.stderr.isatty(),
    )
    print(
        f"{study.name}: {outcome.total} runs, {outcome.skipped} already done, {outcome.ran} run now, "
        f"{outcome.failed} failed, {outcome.lost} lost -> {out}/results.csv, {out}/report.md"
    )
    return 1 if outcome.lost else 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from twin.plot import cmd_plot

    return cmd_plot(args)


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: {message}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="twin", description="UBVMS digital twin")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run the closed loop headless")
    run.add_argument("scenario", help="scenario TOML file")
    run.add_argument("--out", default=None, help="output directory (default runs/<scenario name>)")
    run.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    run.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key"
    )
    run.add_argument("--no-record", action="store_true", help="do not write DIR/recording.rrd")
    run.add_argument(
        "--connect",
        nargs="?",
        const="",
        default=None,
        metavar="URL",
        help="stream the recording live to a Rerun viewer (default: Rerun's own gRPC address)",
    )
    run.set_defaults(func=_cmd_run)
    drive = sub.add_parser("drive", help="open-loop drive at fixed fin frequencies")
    drive.add_argument("scenario", help="scenario TOML file")
    drive.add_argument("--seconds", type=float, default=20.0, help="simulated seconds (default 20)")
    drive.add_argument(
        "--fins",
        type=float,
        nargs=2,
        default=(12.0, 11.0),
        metavar=("LEFT", "RIGHT"),
        help="fin frequencies (Hz)",
    )
    drive.add_argument("--seed", type=int, default=None, help="seed (default: the scenario's)")
    drive.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key"
    )
    drive.set_defaults(func=_cmd_drive)
    study = sub.add_parser("study", help="run a study: scenarios x a grid of overrides x seeds")
    study.add_argument("study", help="study TOML file")
    study.add_argument("--out", default=None, help="output directory (default runs/studies/<study name>)")
    study.add_argument(
        "--workers", type=int, default=None, help="parallel runs (default: the number of cores)"
    )
    study.add_argument("--seeds", type=int, default=None, metavar="N", help="only the first N seeds")
    study.add_argument(
        "--ray",
        nargs="?",
        const="",
        default=None,
        metavar="ADDRESS",
        help="run on Ray: no value starts or joins a local Ray; 'auto' or an address, an existing cluster",
    )
    study.add_argument("--record", action="store_true", help="keep one recording.rrd per run")
    study.set_defaults(func=_cmd_study)
    plot = sub.add_parser("plot", help="the paper's figures from one run's timeseries.csv")
    plot.add_argument("dir", help="a run's output directory (twin run --out, or a study's runs/<run id>)")
    plot.set_defaults(func=_cmd_plot)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``twin`` command; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"twin: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        return 130


if __name__ == "__main__":
    sys.exit(main())
