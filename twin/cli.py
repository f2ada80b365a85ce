"""The ``twin`` command.

    twin run SCENARIO.toml [--out DIR] [--seed N] [--set key=value ...] [--no-record] [--connect [URL]]
    twin drive SCENARIO.toml [--seconds S] [--fins LEFT RIGHT] [--seed N] [--set key=value ...]
    twin study STUDY.toml [--out DIR] [--workers N] [--seeds N] [--ray [ADDRESS]] [--record]
    twin plot DIR
    twin bench-env SCENARIO.toml [--episodes N] [--first-seed S] [--policy NAME] [--set key=value ...]
    twin keys [PREFIX]
    twin --version

``run`` runs the paper's closed loop headless and writes DIR/summary.json,
DIR/timeseries.csv and DIR/recording.rrd (Rerun; ``--no-record`` skips it,
``--connect`` streams it live to a viewer). ``bench-env`` scores the learning environment's
baseline policies (twin/env.py: the paper's autopilot and a random one) over N seeds.
``drive`` is an open-loop drive: it holds the given fin frequencies and prints where the
vehicle went. ``keys`` prints the scenario keys (all, or those under a prefix) with their
defaults, allowed values and meanings (docs/scenarios.md's table). Exit codes: 0 after a completed
run whatever its outcome, 2 bad input (one line), 1 internal error. An output directory another
``twin run`` or ``twin study`` is writing (each holds a lock on it), and an output that cannot be
written (a full disk, a quota, a file size limit), are exit 2 with one line too: the first
touches nothing, the second keeps nothing half-written (a study keeps its whole runs and resumes).
"""

from __future__ import annotations

import argparse
import math
import os
import signal
import sys
import threading
import time
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING

from twin.io.outputs import (
    OutputDir,
    check_output_path,
    summary_text,
    terminal_bar,
    timeseries_text,
    write_atomic,
)
from twin.scenario import (
    MAX_DURATION_S,
    SEED_MAX,
    ScenarioError,
    load_scenario,
    one_line,
    read_input_file,
    scenario_from_text,
    shown,
)

if TYPE_CHECKING:
    from twin.study.runner import DirLock

RUN_OUTPUTS = ("summary.json", "timeseries.csv", "recording.rrd")
MAX_WORKERS = 256


def _parse_sets(items: Sequence[str]) -> dict[str, str]:
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ScenarioError(f"--set {shown(item)}: expected key=value, e.g. --set vehicle.d11=60")
        out[key.strip()] = value.strip()
    return out


def _number(text: str, kind: type, lo: float, hi: float, what: str) -> float:
    """A flag's number, or argparse's one-line error naming the value and the allowed range."""
    try:
        value = kind(text)
    except (ValueError, OverflowError):
        raise argparse.ArgumentTypeError(f"{shown(text)}: must be {what}") from None
    if not (lo <= value <= hi):  # also refuses nan
        raise argparse.ArgumentTypeError(f"{shown(text)}: must be {what}")
    return value


def seed_flag(text: str) -> int:
    """``--seed``: an integer in [0, 2^32 - 1], as ``scenario.seed``."""
    return int(_number(text, int, 0, SEED_MAX, f"an integer in [0, {SEED_MAX}]"))


def seconds_flag(text: str) -> float:
    """``twin drive --seconds``: simulated seconds in (0, 3600], as ``scenario.duration_s``."""
    value = _number(text, float, 0.0, MAX_DURATION_S, f"a number of seconds in (0, {MAX_DURATION_S:g}]")
    if value <= 0.0:
        raise argparse.ArgumentTypeError(
            f"{shown(text)}: must be a number of seconds in (0, {MAX_DURATION_S:g}]"
        )
    return value


def fin_flag(text: str) -> float:
    """``twin drive --fins``: a fin frequency (Hz), finite; the model's limit is checked later."""
    return _number(text, float, -100.0, 100.0, "a fin frequency in [-100, 100] Hz")


def workers_flag(text: str) -> int:
    """``twin study --workers``: parallel runs in [1, 256]."""
    return int(_number(text, int, 1, MAX_WORKERS, f"an integer in [1, {MAX_WORKERS}]"))


def seeds_flag(text: str) -> int:
    """``twin study --seeds``: the first N seeds, N in [1, 100000]."""
    from twin.study import MAX_SEEDS

    return int(_number(text, int, 1, MAX_SEEDS, f"an integer in [1, {MAX_SEEDS}]"))


def _check_gl() -> None:
    """MuJoCo reads MUJOCO_GL when it is first imported, and refuses a value it does not know
    with a RuntimeError: say so as bad input, before anything runs."""
    try:
        import mujoco  # noqa: F401
    except RuntimeError as exc:
        raise ScenarioError(
            f"MUJOCO_GL={shown(os.environ.get('MUJOCO_GL', ''))}: {exc}; offscreen rendering here "
            "needs egl (or osmesa)"
        ) from None


def _out_flag(text: str | None, default: Path) -> Path:
    if text is None:
        return default
    if text.strip() == "":
        raise ScenarioError(f"--out {text!r}: must name a directory (it is empty)")
    return Path(text)


def _cmd_drive(args: argparse.Namespace) -> int:
    from twin.physics.sim import PhysicsDiverged, Twin

    sc = load_scenario(args.scenario, _parse_sets(args.set))
    tw = Twin(sc)
    tw.reset(seed=args.seed)
    left, right = args.fins
    lim = tw.world.fins.max_hz
    for side, hz in (("LEFT", left), ("RIGHT", right)):
        if abs(hz) > lim:
            raise ScenarioError(
                f"--fins {left:g} {right:g}: {side} = {hz:g} Hz is beyond the fins' limit of "
                f"+-{lim:g} Hz (vehicle.fin_max_hz)"
            )
    tw.set_fin_frequencies(left, right)
    start = tw.truth()
    wall0 = time.perf_counter()
    try:
        tw.advance(args.seconds)
    except PhysicsDiverged as exc:
        print(
            f"twin: the physics diverged at t = {exc.time_s:.3f} s: {one_line(exc.reason)}", file=sys.stderr
        )
        return 0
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


def _run_lock_path(out: Path) -> Path | None:
    """Where ``twin run --out DIR`` holds its lock: in DIR if it exists (the run stages inside
    it and renames each file in), else beside it in its parent (the run stages there and renames
    the staging directory to DIR at the end); None while the parent does not exist (no run can
    be under way on DIR then: a run creates the parents first)."""
    if os.path.isdir(out):
        from twin.study.runner import LOCK_NAME

        return out / LOCK_NAME
    if os.path.isdir(out.parent):
        return out.parent / f".{out.name}.twin.lock"
    return None


def _lock_run(out: Path) -> DirLock | None:
    """Take ``twin run``'s lock on ``out`` (a DirLock), or None if its place does not exist yet.

    Raises:
        ScenarioError: another command writes ``out`` (DirectoryBusy), or the lock file cannot
            be created; one line.
    """
    from twin.study.runner import DirLock

    path = _run_lock_path(out)
    return None if path is None else DirLock.acquire(path, "twin run", "--out", out)


def _cannot_write(out: Path, name: str, exc: OSError) -> ScenarioError:
    """One line: the run's output ``name`` could not be written, nothing was kept, what to do."""
    from twin.study.runner import ROOM, storage_message

    room = ROOM.get(exc.errno or 0)
    then = f"; {room}, then run it again" if room else ""
    return ScenarioError(
        f"{storage_message(f'--out {out}', str(out / name), exc)}; nothing of this run was kept{then}"
    )


def _cmd_run(args: argparse.Namespace) -> int:
    sets = _parse_sets(args.set)
    # Read once: the recording carries the very text the run was loaded from.
    scenario_text = read_input_file(args.scenario, "scenario")
    sc = scenario_from_text(scenario_text, str(args.scenario), sets)
    out = _out_flag(args.out, Path("runs") / sc.scenario.name)
    check_output_path(out, RUN_OUTPUTS)
    record = not args.no_record
    if args.connect is not None:
        from twin.io.recording import DEFAULT_VIEWER_URL, check_viewer

        try:
            check_viewer(args.connect or DEFAULT_VIEWER_URL)
        except ValueError as exc:
            raise ScenarioError(str(exc)) from None
    # One run writes DIR at a time: a second refuses here, at once, before it builds or stages
    # anything (the lock file goes again whatever happens next).
    lock = _lock_run(out)
    try:
        from twin.run.loop import ClosedLoop  # the vehicle's software (CasADi, SciPy): after the checks

        loop = ClosedLoop(sc, seed=args.seed)  # builds the world: a scenario error comes before any output
        staged = OutputDir(out, RUN_OUTPUTS)  # from here on, any failure leaves nothing behind
    except BaseException:
        if lock is not None:
            lock.release()
        raise
    progress = None
    writing = None  # the output being written: an OSError then is about it, not the run
    try:
        if lock is None:  # DIR's parents did not exist: OutputDir has just made them
            lock = _lock_run(out)
        progress = _SimProgress(sc.scenario.duration_s) if sys.stderr.isatty() else None
        recorder = None
        if record or args.connect is not None:
            from twin.io.recording import Recorder

            recorder = Recorder(
                sc,
                path=staged.path("recording.rrd") if record else None,
                connect=args.connect,
                seed=loop.seed,
                scenario_text=scenario_text,
                overrides=sets,
            )
        result = None
        unwritten = None  # why Rerun could not write recording.rrd whole
        unwritable: OSError | None = None  # why recording.rrd could not be written (a full disk)
        try:
            result = loop.run(progress, recorder)
        finally:
            if recorder is not None:
                try:
                    recorder.close(result.summary if result is not None else None)
                except OSError as exc:  # the file alone, written at close
                    unwritable = exc
                except RuntimeError as exc:
                    # With no viewer, or Rerun naming its file writer, the file is what failed
                    # (a full disk, say): it is incomplete. Else a live viewer that went away
                    # mid-run: say so, keep the file.
                    if record and (args.connect is None or "file-writer" in str(exc).lower()):
                        unwritten = one_line(str(exc))
                    else:
                        print(
                            f"twin: warning: the recording was not fully delivered: {one_line(str(exc))}",
                            file=sys.stderr,
                        )
        if unwritable is not None:
            raise _cannot_write(out, "recording.rrd", unwritable)
        if unwritten is not None:
            raise _cannot_write(
                out, "recording.rrd", OSError(None, f"Rerun's file writer failed ({unwritten})")
            )
        writing = "recording.rrd"
        if record:
            os.chmod(staged.path("recording.rrd"), 0o644)
        writing = "timeseries.csv"
        write_atomic(staged.path("timeseries.csv"), timeseries_text(result.columns, result.rows))
        writing = "summary.json"
        write_atomic(staged.path("summary.json"), summary_text(result.summary))
        writing = ""  # moving them into DIR
        staged.commit()
        writing = None
    except BaseException as exc:
        if lock is not None:  # first: a lock file beside DIR is in a parent discard may remove
            lock.release()
            lock = None
        staged.discard()
        if isinstance(exc, OSError) and writing is not None:
            raise _cannot_write(out, writing, exc) from None
        raise
    finally:
        if lock is not None:
            lock.release()
        if progress is not None:
            progress.close()
    s = result.summary
    if s.get("status") == "diverged":
        print(
            f"twin: the physics diverged at t = {s['diverged_at_s']:.3f} s: "
            f"{one_line(str(s['divergence']))}; "
            'the run ended there (summary.json status "diverged")',
            file=sys.stderr,
        )
    clearance = "n/a" if s["clearance_m"] is None else f"{s['clearance_m']:.3f} m"
    nmpc = s["nmpc_ms"]["median"]
    print(
        f"{s['scenario']} seed {s['seed']}: status={s.get('status', 'completed')} success={s['success']} "
        f"reached_goal={s['reached_goal']} collisions={s['collisions']} contacts={s['contacts']} "
        f"clearance={clearance} cross_track_mean={s['cross_track_m']['mean']:.3f} m "
        f"nmpc_median={'n/a' if nmpc is None or nmpc != nmpc else f'{nmpc:.1f} ms'} "
        f"failures={s['nmpc_failures']} sim={s['sim_s']:.1f} s "
        f"realtime={s['realtime_factor'] or 0:.0f}x -> {one_line(str(out))}"
    )
    return 0


def _cmd_study(args: argparse.Namespace) -> int:
    from twin.study import load_study, run_study

    study = load_study(args.study, seeds=args.seeds)
    out = _out_flag(args.out, Path("runs") / "studies" / study.name)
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
        f"{outcome.failed} failed, {outcome.lost} lost -> {one_line(str(out))}/results.csv, "
        f"{one_line(str(out))}/report.md"
    )
    return 1 if outcome.lost else 0


def _cmd_bench_env(args: argparse.Namespace) -> int:
    from twin import env as twin_env

    sets = _parse_sets(args.set)
    gym_env = twin_env.GymEnv(args.scenario, overrides=sets)  # a scenario error: exit 2, one line
    seeds = range(args.first_seed, args.first_seed + args.episodes)
    if seeds[-1] > SEED_MAX:
        raise ScenarioError(
            f"--first-seed {args.first_seed} --episodes {args.episodes}: seeds beyond {SEED_MAX}"
        )
    policies = twin_env.POLICIES if args.policy == "all" else (args.policy,)
    task = gym_env.task
    print(
        f"scenario {task.scenario.scenario.name}: {args.episodes} episodes a policy, "
        f"seeds {seeds[0]}-{seeds[-1]}, Ts {task.ts_s:g} s, maximum return {task.n_steps} "
        f"(one per control cycle of the {task.scenario.scenario.duration_s:g} s run)",
        flush=True,
    )
    try:
        scores = [twin_env.evaluate(gym_env, p, seeds) for p in policies]
    finally:
        gym_env.close()
    print(twin_env.score_table(scores))
    return 0


def _cmd_keys(args: argparse.Namespace) -> int:
    import difflib

    from twin.scenario.table import settings_rows, table_row

    rows = settings_rows()
    prefix = args.prefix.rstrip(".")
    chosen = [r for r in rows if not prefix or r[0] == prefix or r[0].startswith(prefix + ".")]
    if not chosen:
        names = sorted({r[0] for r in rows} | {r[0].rsplit(".", 1)[0] for r in rows})
        near = difflib.get_close_matches(prefix, names, n=1, cutoff=0.6)
        hint = f" (did you mean {near[0]}?)" if near else ""
        sections = ", ".join(sorted({r[0].split(".")[0] for r in rows}))
        raise ScenarioError(
            f"twin keys {shown(args.prefix)}: no scenario key is it or starts with it{hint}; "
            f"sections: {sections}"
        )
    print("| key | default | allowed | meaning |\n|---|---|---|---|")
    for r in chosen:
        print(table_row(r))
    return 0


def _cmd_plot(args: argparse.Namespace) -> int:
    from twin.io.plot import cmd_plot

    return cmd_plot(args)


class _Terminated(KeyboardInterrupt):
    """SIGTERM, raised in the main thread so that a run unwinds and cleans up as on Ctrl-C."""


def _terminate(signum: int, frame: object) -> None:
    raise _Terminated


class _Parser(argparse.ArgumentParser):
    """argparse with a one-line error and exit code 2."""

    def error(self, message: str) -> None:  # type: ignore[override]
        self.exit(2, f"{self.prog}: {one_line(message)}\n")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="twin", description="UBVMS digital twin")
    parser.add_argument("--version", action="version", version=f"twin {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)
    run = sub.add_parser("run", help="run the closed loop headless")
    run.add_argument("scenario", help="scenario TOML file")
    run.add_argument("--out", default=None, help="output directory (default runs/<scenario name>)")
    run.add_argument(
        "--seed", type=seed_flag, default=None, help=f"seed in [0, {SEED_MAX}] (default: the scenario's)"
    )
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
    drive.add_argument(
        "--seconds", type=seconds_flag, default=20.0, help="simulated seconds in (0, 3600] (default 20)"
    )
    drive.add_argument(
        "--fins",
        type=fin_flag,
        nargs=2,
        default=(12.0, 11.0),
        metavar=("LEFT", "RIGHT"),
        help="fin frequencies (Hz), within the fins' limit (vehicle.fin_max_hz)",
    )
    drive.add_argument(
        "--seed", type=seed_flag, default=None, help=f"seed in [0, {SEED_MAX}] (default: the scenario's)"
    )
    drive.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key"
    )
    drive.set_defaults(func=_cmd_drive)
    study = sub.add_parser("study", help="run a study: scenarios x a grid of overrides x seeds")
    study.add_argument("study", help="study TOML file")
    study.add_argument("--out", default=None, help="output directory (default runs/studies/<study name>)")
    study.add_argument(
        "--workers",
        type=workers_flag,
        default=None,
        help="parallel runs, 1-256 (default: the number of cores)",
    )
    study.add_argument(
        "--seeds", type=seeds_flag, default=None, metavar="N", help="only the first N seeds (1-100000)"
    )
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
    bench = sub.add_parser("bench-env", help="score the learning environment's baseline policies")
    bench.add_argument("scenario", help="scenario TOML file")
    bench.add_argument(
        "--episodes",
        type=seeds_flag,
        default=10,
        metavar="N",
        help="episodes a policy, 1-100000 (default 10)",
    )
    bench.add_argument(
        "--first-seed",
        type=seed_flag,
        default=1000,
        metavar="S",
        help="the first episode's seed (default 1000)",
    )
    bench.add_argument(
        "--policy", choices=("all", "autopilot", "random"), default="all", help="which policy (default all)"
    )
    bench.add_argument(
        "--set", action="append", default=[], metavar="KEY=VALUE", help="override a scenario key"
    )
    bench.set_defaults(func=_cmd_bench_env)
    keys = sub.add_parser("keys", help="the scenario keys: default, allowed values, meaning")
    keys.add_argument(
        "prefix", nargs="?", default="", help="a section, table or key, e.g. controller or sensors.sonar"
    )
    keys.set_defaults(func=_cmd_keys)
    return parser


def _version() -> str:
    """The installed package's version (ubvms-twin)."""
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("ubvms-twin")
    except PackageNotFoundError:  # run from a source tree that was never installed
        return "unknown (not installed)"


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point of the ``twin`` command; returns the exit code."""
    parser = build_parser()
    args = parser.parse_args(argv)
    previous = None
    if args.command not in ("plot", "keys"):  # run, drive, study and bench-env step MuJoCo
        try:
            _check_gl()
        except ScenarioError as exc:
            print(f"twin: {one_line(str(exc))}", file=sys.stderr)
            return 2
    if threading.current_thread() is threading.main_thread():
        previous = signal.signal(signal.SIGTERM, _terminate)
    try:
        return args.func(args)
    except ScenarioError as exc:
        print(f"twin: {one_line(str(exc))}", file=sys.stderr)
        return 2
    except _Terminated:
        print("twin: terminated", file=sys.stderr)
        return 143
    except KeyboardInterrupt:
        print("twin: interrupted", file=sys.stderr)
        return 130
    except BrokenPipeError:  # the reader of stdout went away (twin keys | head): nothing to say
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 0
    finally:
        if previous is not None:
            signal.signal(signal.SIGTERM, previous)


if __name__ == "__main__":
    sys.exit(main())
