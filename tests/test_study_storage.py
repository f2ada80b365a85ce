"""Output directories under stress, with real processes: one driver per directory (a second
`twin study` or `twin run` on a directory another one writes refuses at once and touches
nothing), and a full disk, made with a file size limit (RLIMIT_FSIZE) on the command's
process: one line, exit 2, nothing half-written, and the same command resumes."""

from __future__ import annotations

import os
import resource
import signal
import subprocess
import sys
import time
from collections.abc import Callable, Iterator
from pathlib import Path

import pytest
from conftest import ROOT, run_twin

from twin.study import LOCK_NAME, TIMING_COLUMNS, DirectoryBusy, DirLock, lock_out, read_results

SCENARIO = (ROOT / "scenarios" / "paper_curve_1obs.toml").as_posix()

# Two cases of 1 s and 6 s runs x two seeds, ideal sensors: 4 runs. The 1 s run's files are
# at most 3 kB, the 6 s run's timeseries.csv about 12 kB (measured: 2.6 kB and 12.3 kB).
STUDY = f"""
[study]
name = "storage"
description = "1 s and 6 s runs, two seeds"
scenarios = ["{SCENARIO}"]
seeds = [7, 8]

[fixed]
sensors.camera.mode = "ideal"
sensors.sonar.mode = "ideal"

[[case]]
label = "short"
scenario.duration_s = 1.0

[[case]]
label = "long"
scenario.duration_s = 6.0
"""
RUN_IDS = [f"paper_curve_1obs.case={case}.seed{seed}" for seed in (7, 8) for case in ("short", "long")]
# A file size limit between the short and the long runs' time series: with one worker the short
# run of seed 7 is stored, then the long one cannot be.
FILE_LIMIT = 6000  # bytes
# `twin run` writes on the ideal sensors for 4 s: its timeseries.csv is about 8 kB.
RUN_ARGS = [
    "--no-record", "--seed", "7", "--set", "scenario.duration_s=4",
    "--set", 'sensors.camera.mode="ideal"', "--set", 'sensors.sonar.mode="ideal"',
]  # fmt: skip

# Holds an output directory's lock as a driver does, until its stdin closes: "study DIR FILE"
# takes the study's lock and pins the study; "run DIR" takes `twin run`'s lock on DIR.
HOLDER = """
import sys
from pathlib import Path

from twin.cli import _lock_run
from twin.study import load_study, lock_out, prepare_out

out = Path(sys.argv[2])
if sys.argv[1] == "study":
    lock = lock_out(out, "twin study")
    prepare_out(load_study(sys.argv[3]), out)
else:
    lock = _lock_run(out)
print("held", flush=True)
sys.stdin.read()
"""


def _write(path: Path, text: str) -> Path:
    path.write_text(text, encoding="utf-8")
    return path


def _twin(*args: str | Path) -> list[str]:
    return [sys.executable, "-m", "twin.cli", *map(str, args)]


def _one_line(stderr: str) -> str:
    lines = stderr.strip().splitlines()
    assert len(lines) == 1, stderr
    return lines[0]


def _state(root: Path, skip: Callable[[str], bool] = lambda rel: False, mtimes: bool = True) -> dict:
    """Everything under ``root``: each file's bytes (and inode and mtime), each directory (and its
    mtime, which moves when anything is created or removed in it, even for a moment)."""
    out: dict[str, tuple] = {".": ("dir", root.stat().st_mtime_ns if mtimes else None)}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        if skip(rel):
            continue
        st = p.lstat()
        stamp = (st.st_mtime_ns, st.st_ino) if mtimes else None
        out[rel] = ("dir", stamp) if p.is_dir() else ("file", stamp, p.read_bytes())
    return out


def _comparable(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """results.csv rows sorted by run id, without the wall-clock columns."""
    out = [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]
    return sorted(out, key=lambda r: r["run_id"])


def _children(pid: int) -> list[int]:
    try:
        return [int(c) for c in Path(f"/proc/{pid}/task/{pid}/children").read_text().split()]
    except OSError:
        return []


def _file_size_limit(limit: int) -> Callable[[], None]:
    """A child's preexec_fn: files of at most ``limit`` bytes; a write beyond is EFBIG (SIGXFSZ,
    which would kill the process instead, ignored)."""

    def limit_files() -> None:
        signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
        hard = resource.getrlimit(resource.RLIMIT_FSIZE)[1]
        resource.setrlimit(resource.RLIMIT_FSIZE, (limit, hard))

    return limit_files


def _hold(*args: str | Path) -> subprocess.Popen:
    """A process holding a lock (HOLDER), once it says so."""
    proc = subprocess.Popen(
        [sys.executable, "-c", HOLDER, *map(str, args)],
        cwd=ROOT, stdin=subprocess.PIPE, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    line = proc.stdout.readline()
    assert line == "held\n", (line, proc.stderr.read() if proc.poll() is not None else "")
    return proc


@pytest.fixture
def study_file(tmp_path: Path) -> Path:
    return _write(tmp_path / "storage.toml", STUDY)


@pytest.fixture
def holder() -> Iterator[list[subprocess.Popen]]:
    """The test's holder processes, killed at the end."""
    procs: list[subprocess.Popen] = []
    yield procs
    for proc in procs:
        if proc.poll() is None:
            proc.kill()
        proc.wait()


# ---------------------------------------------------------------- one driver per directory
def test_a_held_study_directory_is_refused_at_once_and_left_as_it_was(
    tmp_path: Path, study_file: Path, holder: list[subprocess.Popen]
) -> None:
    """A process holds DIR's lock as a driver does (and has pinned the study); DIR has
    temporaries a starting driver would clean. `twin study` and `twin run` on DIR: exit 2, one
    line naming DIR, the holder's command and pid; nothing in DIR changed, not even for a moment
    (the directories' mtimes). The holder then dies without releasing: its lock file blocks
    nothing."""
    out = tmp_path / "out"
    holder.append(proc := _hold("study", out, study_file))
    _write(out / ".results.csv.x1y2", "a temporary of a killed driver")
    (out / "runs" / ".paper_curve_1obs.case=short.seed7.abc").mkdir(parents=True)
    before = _state(out)
    busy = f"--out {out}: another `twin study` (pid {proc.pid}) is running on this directory"
    res = run_twin("study", str(study_file), "--out", str(out), timeout=120)
    assert res.returncode == 2 and res.stdout == "", res
    assert busy in _one_line(res.stderr)
    assert _state(out) == before
    res = run_twin("run", SCENARIO, "--out", str(out), *RUN_ARGS, timeout=120)
    assert res.returncode == 2 and busy in _one_line(res.stderr), res
    assert _state(out) == before
    # Killed: the kernel drops its lock; the file it leaves is taken over.
    proc.kill()
    proc.wait()
    assert (out / LOCK_NAME).read_text() == f"{proc.pid} twin study\n"
    lock = lock_out(out, "twin study")
    assert (out / LOCK_NAME).read_text() == f"{os.getpid()} twin study\n"
    with pytest.raises(DirectoryBusy, match=rf"another `twin study` \(pid {os.getpid()}\)"):
        DirLock.acquire(out / LOCK_NAME, "twin study", "--out", out)  # a second open file: refused
    lock.release()
    assert not (out / LOCK_NAME).exists()


def test_a_second_twin_run_on_a_new_directory_refuses_and_creates_nothing(
    tmp_path: Path, holder: list[subprocess.Popen]
) -> None:
    """`twin run --out DIR` with DIR not there yet: its lock is beside DIR (the run stages beside
    it). A second run on DIR refuses at once; DIR does not appear, its parent is unchanged."""
    out = tmp_path / "new"
    holder.append(proc := _hold("run", out))
    before = _state(tmp_path)
    t0 = time.monotonic()
    res = run_twin("run", SCENARIO, "--out", str(out), *RUN_ARGS, timeout=120)
    assert res.returncode == 2, res
    line = _one_line(res.stderr)
    assert f"--out {out}: another `twin run` (pid {proc.pid}) is running on this directory" in line
    assert time.monotonic() - t0 < 60  # refused before the closed loop was built
    assert _state(tmp_path) == before and not out.exists()


@pytest.fixture(scope="module")
def two_drivers(tmp_path_factory: pytest.TempPathFactory) -> dict:
    """A real first `twin study` on DIR, and once it holds the lock and runs, a second one on the
    same DIR, with temporaries planted in DIR that the second would clean if it went that far.
    What each did, DIR's state around the second, and the first's clean results (the disk test
    compares with them)."""
    base = tmp_path_factory.mktemp("two_drivers")
    study = _write(base / "storage.toml", STUDY)
    out = base / "out"
    cmd = _twin("study", study, "--out", out, "--workers", "1")
    first = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    try:
        deadline = time.monotonic() + 300
        lock = out / LOCK_NAME
        # Held and past its start (its worker is up, so it has cleaned its temporaries).
        while not (
            lock.is_file() and lock.read_text() == f"{first.pid} twin study\n" and _children(first.pid)
        ):
            assert first.poll() is None, first.communicate()
            assert time.monotonic() < deadline
            time.sleep(0.05)
        planted = [out / ".report.md.k3j4", out / "runs" / ".planted.stage"]
        _write(planted[0], "a temporary of a killed driver")
        planted[1].mkdir(parents=True)
        # What the first may write meanwhile: its runs (and their staging directories).
        skip = lambda rel: rel == "runs" or (rel.startswith("runs/") and not rel.startswith("runs/.planted"))  # noqa: E731
        before = _state(out, skip)
        t0 = time.monotonic()
        second = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=300)
        second_s = time.monotonic() - t0
        first_running = first.poll() is None
        after = _state(out, skip)
        planted[0].unlink()
        planted[1].rmdir()
        stdout, stderr = first.communicate(timeout=600)
    finally:
        if first.poll() is None:
            first.kill()
            first.wait()
    return {
        "out": out, "first_pid": first.pid, "first": (first.returncode, stdout, stderr),
        "second": second, "second_s": second_s, "first_running": first_running,
        "before": before, "after": after,
    }  # fmt: skip


@pytest.mark.slow
def test_a_second_driver_refuses_and_the_first_runs_on_undisturbed(two_drivers: dict) -> None:
    out = two_drivers["out"]
    second = two_drivers["second"]
    assert second.returncode == 2 and second.stdout == "", second
    line = _one_line(second.stderr)
    assert line == (
        f"twin: --out {out}: another `twin study` (pid {two_drivers['first_pid']}) is running on "
        "this directory; wait for it to end, or use another --out"
    )
    assert two_drivers["second_s"] < 60  # at once: it loads the study, then refuses (a hang guard)
    # The second wrote, cleaned and ran nothing while the first went on.
    assert two_drivers["first_running"], "the first driver ended before the second: no overlap to test"
    assert two_drivers["after"] == two_drivers["before"]
    assert {".report.md.k3j4", "runs/.planted.stage"} <= set(two_drivers["after"])
    code, stdout, stderr = two_drivers["first"]
    assert code == 0, stderr
    assert "4 runs, 0 already done, 4 run now, 0 failed, 0 lost" in stdout
    rows = read_results(out / "results.csv")
    assert sorted(r["run_id"] for r in rows) == sorted(RUN_IDS)  # each run once
    assert all(r["status"] == "ok" for r in rows)
    assert not list(out.rglob(".*"))  # its lock file went with it


# ------------------------------------------------------------------------------- a full disk
@pytest.mark.slow
def test_a_study_on_a_full_disk_says_so_in_one_line_and_resumes(tmp_path: Path, two_drivers: dict) -> None:
    """The long run's time series is beyond the file size limit: one line (DIR, the file, the
    runs done of all, how to resume), exit 2; the short run before it is whole, nothing else is
    left. The same command without the limit runs only the rest, to the clean study's
    results.csv (the wall-clock columns aside)."""
    study = _write(tmp_path / "storage.toml", STUDY)
    out = tmp_path / "out"
    cmd = _twin("study", study, "--out", out, "--workers", "1")
    res = subprocess.run(
        cmd, cwd=ROOT, capture_output=True, text=True, timeout=600, preexec_fn=_file_size_limit(FILE_LIMIT)
    )
    assert res.returncode == 2 and res.stdout == "", res
    assert _one_line(res.stderr) == (
        f"twin: --out {out}: cannot write runs/paper_curve_1obs.case=long.seed7/timeseries.csv: File too "
        "large; 1 of 4 runs are done and kept; raise the file size limit (ulimit -f), then run the same "
        "command again to resume"
    )
    short = out / "runs" / "paper_curve_1obs.case=short.seed7"
    assert sorted(p.name for p in (out / "runs").iterdir()) == [short.name]
    assert sorted(p.name for p in short.iterdir()) == ["summary.json", "timeseries.csv"]
    assert [r["run_id"] for r in read_results(out / "results.csv")] == [short.name]  # what is done
    assert not list(out.rglob(".*"))  # no temporary, no lock
    stored = (short / "summary.json").stat().st_mtime_ns

    res = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True, timeout=600)
    assert res.returncode == 0, res.stderr
    assert "4 runs, 1 already done, 3 run now, 0 failed, 0 lost" in res.stdout
    assert (short / "summary.json").stat().st_mtime_ns == stored  # not run again
    clean = read_results(two_drivers["out"] / "results.csv")
    assert _comparable(read_results(out / "results.csv")) == _comparable(clean)
    assert not list(out.rglob(".*"))


def _run_beyond_the_limit(out: Path, args: list[str], unwritable: str) -> None:
    """`twin run --out OUT ARGS` under the file size limit: exit 2 with one line naming the
    output ``unwritable`` and saying nothing was kept."""
    res = subprocess.run(
        _twin("run", SCENARIO, "--out", out, *args),
        cwd=ROOT, capture_output=True, text=True, timeout=300, preexec_fn=_file_size_limit(FILE_LIMIT),
    )  # fmt: skip
    assert res.returncode == 2 and res.stdout == "", res
    assert _one_line(res.stderr) == (
        f"twin: --out {out}: cannot write {out / unwritable}: File too large; nothing of this "
        "run was kept; raise the file size limit (ulimit -f), then run it again"
    )


@pytest.mark.slow
def test_twin_run_on_a_full_disk_says_so_in_one_line_and_keeps_nothing(tmp_path: Path) -> None:
    """timeseries.csv beyond the file size limit, into an existing directory (an earlier run's
    summary and a file of the user's) and into a new one: one line naming DIR and the file, exit
    2, and everything as it was: no output of this run, no staging directory, no lock, no
    parent it made."""
    existing = tmp_path / "existing"
    existing.mkdir()
    _write(existing / "summary.json", '{"an": "earlier run"}\n')
    _write(existing / "notes.txt", "mine")
    before = _state(tmp_path, mtimes=False)
    for out in (existing, tmp_path / "new" / "run"):
        _run_beyond_the_limit(out, RUN_ARGS, "timeseries.csv")
        assert _state(tmp_path, mtimes=False) == before


@pytest.mark.slow
def test_twin_run_recording_on_a_full_disk_says_so_in_one_line_and_keeps_nothing(tmp_path: Path) -> None:
    """The recording beyond the file size limit (it is written first, whole, at the run's end):
    one line naming recording.rrd, exit 2, and nothing kept. (Rerun's own file writer, which
    wrote it before, could leave the command waiting for ever on a full disk.)"""
    out = tmp_path / "new" / "run"
    before = _state(tmp_path, mtimes=False)
    args = [a for a in RUN_ARGS if a != "--no-record"]
    _run_beyond_the_limit(out, args, "recording.rrd")
    assert _state(tmp_path, mtimes=False) == before
    # Without the limit the same command writes the recording, which Rerun's reader reads.
    res = subprocess.run(
        _twin("run", SCENARIO, "--out", out, *args), cwd=ROOT, capture_output=True, text=True
    )
    assert res.returncode == 0, res.stderr
    from twin.io.recording import chunk_count

    assert (out / "recording.rrd").stat().st_size > FILE_LIMIT and chunk_count(out / "recording.rrd") > 10
