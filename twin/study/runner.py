"""Running a study: every job not done yet, in a local process pool or on Ray, each run's outputs
written atomically as it finishes, so a study stopped at any point resumes with nothing lost
and nothing run twice.

One job is one (scenario, cell, seed). The same function (:func:`run_job`) runs each job in a
local process pool or on a Ray cluster (``--ray``: a local Ray, ``auto``, a cluster's GCS
``HOST:PORT`` or a Ray Client ``ray://HOST:PORT``); it returns the run's outputs and the driver
writes them, so a cluster needs no shared file system. Each finished run is written atomically
to ``DIR/runs/<run id>/`` (``summary.json`` last: its presence marks the run as done;
``error.json`` for a run that raised). A study started again with the same command and DIR runs
only what is missing. ``DIR/study.json`` pins the study's definition: the same DIR with another
study is refused. ``DIR/results.csv`` (one row per run) and ``DIR/report.md`` with
``DIR/figures/`` are rebuilt from the run directories at the end (twin.study.report).

One driver writes a DIR at a time: it holds an exclusive lock on ``DIR/.twin.lock``
(:class:`DirLock`, ``fcntl.flock``) for its lifetime, and a second ``twin study`` on the same DIR
refuses before it touches anything. A run that cannot be stored (a full disk, a quota, a file size
limit, any other OSError) ends the study with one line saying how many runs are done and that the
same command resumes (:class:`StudyStorageError`); the runs stored before it are whole.
"""

from __future__ import annotations

import errno
import fcntl
import json
import os
import re
import shutil
import signal
import sys
import tempfile
import threading
import time
import traceback
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from twin.io.outputs import check_output_path, summary_text, terminal_bar, timeseries_text, write_atomic
from twin.scenario import ScenarioError, one_line, scenario_from_text
from twin.study.report import write_results
from twin.study.spec import Job, Study

STUDY_OUTPUTS = ("study.json", "results.csv", "cells.csv", "report.md")
LOCK_NAME = ".twin.lock"  # in an output directory: held (flock) by the command writing it
RECORDING_TASKS_PER_WORKER = 20  # recorded runs a local worker process does before it is renewed


_NMPC_POOL: Any = None  # this worker process's kept NMPCs (controllers.autopilot.NmpcPool)


def _nmpc_pool() -> Any:
    """The worker's NmpcPool, made on first use: a worker builds IPOPT's problem or loads the
    generated solver once per configuration, not once per run (the runs are the same, bit for
    bit: tests/test_closed_loop.py)."""
    global _NMPC_POOL
    if _NMPC_POOL is None:
        from controllers.autopilot import NmpcPool

        _NMPC_POOL = NmpcPool()
    return _NMPC_POOL


def run_job(job: Job) -> dict:
    """Run one job and return its outputs (nothing is written here: the driver writes them, so
    the same function serves a local pool and a Ray cluster without a shared file system).

    Returns ``{"run_id", "summary", "timeseries", "recording"}`` (summary dict, CSV text, ``.rrd``
    bytes or None) for a completed run, or ``{"run_id", "error"}`` (one line) for a run that raised.
    """
    try:
        from twin.run.loop import ClosedLoop

        sc = scenario_from_text(job.scenario_text, job.scenario_file, dict(job.overrides))
        recorder, rrd_path = None, None
        if job.record:
            import tempfile

            from twin.io.recording import Recorder

            fd, name = tempfile.mkstemp(prefix="twin-study-", suffix=".rrd")
            os.close(fd)
            rrd_path = Path(name)
            recorder = Recorder(
                sc,
                path=rrd_path,
                seed=job.seed,
                scenario_text=job.scenario_text,
                overrides=dict(job.overrides),
            )
        try:
            result = ClosedLoop(sc, seed=job.seed, make_nmpc=_nmpc_pool()).run(None, recorder)
            if recorder is not None:
                recorder.close(result.summary)
                recorder = None
            rrd = rrd_path.read_bytes() if rrd_path is not None else None
        finally:
            if recorder is not None:
                recorder.close()
            if rrd_path is not None:
                rrd_path.unlink(missing_ok=True)
        return {
            "run_id": job.run_id,
            "summary": result.summary,
            "timeseries": timeseries_text(result.columns, result.rows),
            "recording": rrd,
        }
    except Exception as exc:  # a run that raises is a failed row, never the end of the study
        last = traceback.extract_tb(exc.__traceback__)[-1] if exc.__traceback__ else None
        where = f" ({Path(last.filename).name}:{last.lineno})" if last else ""
        msg = " ".join(f"{type(exc).__name__}: {exc}".split())
        return {"run_id": job.run_id, "error": (msg + where)[:500]}


def store(out: Path, res: dict) -> None:
    """Write one job's outputs into ``out/runs/<run id>/``: staged in a hidden sibling and moved
    in, ``summary.json`` (or ``error.json``) last: its presence is what marks the run as done.

    Raises:
        OSError: an output could not be written (a full disk, say); its ``filename`` is the file
            in the run directory (or the run directory) that was being written, and nothing of
            this run is left behind (the staging directory is removed).
    """
    runs = out / "runs"
    d = runs / res["run_id"]
    target = d  # what is being written, for the error: the run directory, then each file
    try:
        runs.mkdir(parents=True, exist_ok=True)
        stage = Path(tempfile.mkdtemp(prefix=f".{res['run_id'][:40]}.", dir=runs))
    except OSError as exc:
        raise OSError(exc.errno, exc.strerror, str(target)) from exc
    try:
        files: list[tuple[str, str | bytes]] = []
        if "error" in res:
            files.append(("error.json", json.dumps({"run_id": res["run_id"], "error": res["error"]}) + "\n"))
        else:
            files.append(("timeseries.csv", res["timeseries"]))
            if res.get("recording") is not None:
                files.append(("recording.rrd", res["recording"]))
            files.append(("summary.json", summary_text(res["summary"])))
        for name, data in files:
            target = d / name
            write_atomic(stage / name, data)
        target = d
        if not os.path.lexists(d):
            os.chmod(stage, 0o755)
            os.rename(stage, d)  # the run directory appears whole
            return
        for name, _ in files:  # an earlier attempt's directory (a failed run retried)
            os.replace(stage / name, d / name)
        if "error" not in res:
            (d / "error.json").unlink(missing_ok=True)
    except OSError as exc:  # OSError(errno, ...) keeps the subclass (FileNotFoundError, ...)
        raise OSError(exc.errno, exc.strerror, str(target)) from exc
    finally:
        shutil.rmtree(stage, ignore_errors=True)


def _done(out: Path, job: Job) -> bool:
    d = out / "runs" / job.run_id
    return (d / "summary.json").is_file() or (d / "error.json").is_file()


def _clean_temporaries(out: Path) -> None:
    """A study killed mid-write leaves dot-named temporary files; they are never outputs."""
    runs = out / "runs"
    if runs.is_dir():
        for tmp in runs.glob(".*"):  # a run staged and never moved in
            if tmp.is_dir() and not tmp.is_symlink():
                shutil.rmtree(tmp, ignore_errors=True)
        for tmp in runs.glob("*/.*"):
            tmp.unlink(missing_ok=True)
    for tmp in out.glob(".*"):
        # Locks are live (this driver's own, or a `twin run`'s beside its new directory): kept.
        if tmp.is_file() and not tmp.name.endswith(LOCK_NAME):
            tmp.unlink(missing_ok=True)


# ------------------------------------------------------------------- one writer per directory
class DirectoryBusy(ScenarioError):
    """Another ``twin`` command holds the lock of the output directory (exit 2, one line)."""


class DirLock:
    """An exclusive advisory lock on a lock file, held while one command writes an output
    directory, so that a second command on the same directory refuses at once instead of
    running everything again beside the first.

    The lock is ``fcntl.flock`` on an open file: the kernel releases it when its holder exits,
    however it exits (SIGKILL included), so a lock file left by a dead process never blocks.
    The file holds the holder's pid and command, for the second command's message. It is
    removed on :meth:`release` while still locked; :meth:`acquire` checks after locking that the
    file it locked is still the one at ``path`` (one removed meanwhile by a holder that was
    finishing is opened afresh), so two commands never both hold "the" lock.
    """

    def __init__(self, path: Path, fd: int) -> None:
        self.path, self._fd = path, fd

    @classmethod
    def acquire(cls, path: Path, command: str, flag: str, out: Path) -> DirLock:
        """Lock ``path`` (created if missing; its directory must exist) for ``command``.

        Args:
            path: the lock file.
            command: what holds it, for another command's message (``twin study``).
            flag, out: the flag and directory a message names (``--out DIR``).

        Raises:
            DirectoryBusy: another process holds it; one line naming ``out``, the command and
                its pid. Nothing is written then (the existing lock file is only opened).
            ScenarioError: the lock file cannot be created (one line).
        """
        where = f"{flag} {one_line(str(out))}"
        while True:
            try:
                fd = os.open(path, os.O_RDWR | os.O_CREAT | os.O_CLOEXEC, 0o644)
            except OSError as exc:
                raise ScenarioError(f"{where}: cannot write there: {exc.strerror or exc}") from None
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                holder = _lock_holder(fd)
                os.close(fd)
                raise DirectoryBusy(
                    f"{where}: another {holder} is running on this directory; wait for it to end, "
                    f"or use another {flag}"
                ) from None
            except OSError as exc:  # a file system without locks: say so rather than run unguarded
                os.close(fd)
                raise ScenarioError(
                    f"{where}: cannot lock {one_line(path.name)} there: {exc.strerror or exc}"
                ) from None
            try:
                same = os.path.samestat(os.fstat(fd), os.stat(path))
            except FileNotFoundError:
                same = False
            if same:
                break
            os.close(fd)  # a finishing holder removed that file after this one opened it: again
        try:
            os.ftruncate(fd, 0)
            os.write(fd, f"{os.getpid()} {command}\n".encode())
        except OSError:  # a full disk: the lock holds all the same, only its message lacks the pid
            pass
        return cls(path, fd)

    def release(self) -> None:
        """Remove the lock file (while still holding it) and unlock. Releasing twice does nothing."""
        if self._fd < 0:
            return
        try:
            if os.path.samestat(os.fstat(self._fd), os.stat(self.path)):
                os.unlink(self.path)
        except OSError:  # removed by hand meanwhile: nothing to remove
            pass
        os.close(self._fd)
        self._fd = -1


def _lock_holder(fd: int) -> str:
    """The holder a lock file names, for a message: "`twin study` (pid 123)"; or "`twin`
    command" while it names none (its holder has just locked it and not yet written it)."""
    try:
        text = os.pread(fd, 200, 0).decode("utf-8", "replace").split()
    except OSError:
        text = []
    if len(text) >= 2 and text[0].isdigit():
        return f"`{one_line(' '.join(text[1:]))}` (pid {text[0]})"
    return "`twin` command"


def lock_out(out: Path, command: str, flag: str = "--out") -> DirLock:
    """Create ``out`` if missing and take its lock (``out/.twin.lock``) for ``command``.

    Raises:
        DirectoryBusy: another command writes ``out`` (nothing is written into it then).
        ScenarioError: ``out`` cannot be created or locked.
    """
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as exc:
        raise ScenarioError(
            f"{flag} {one_line(str(out))}: cannot write there: {exc.strerror or exc}"
        ) from None
    return DirLock.acquire(out / LOCK_NAME, command, flag, out)


# ---------------------------------------------------------------------------- storage errors
class StudyStorageError(ScenarioError):
    """A study's output could not be written (a full disk, a quota, a file size limit, or any
    other OSError): one line naming DIR, the file, the runs done and how to resume."""


# Errors a user clears by making room; what to do about each, before running the command again.
ROOM = {
    errno.ENOSPC: "free some space on its file system",
    errno.EDQUOT: "free some space within the disk quota",
    errno.EFBIG: "raise the file size limit (ulimit -f)",
}


def storage_message(flag_out: str, what: str, exc: OSError) -> str:
    """``--out DIR: cannot write WHAT: No space left on device`` (one line; the start of every
    message about an output that could not be written)."""
    return f"{flag_out}: cannot write {one_line(what)}: {one_line(exc.strerror or str(exc))}"


def _storage_error(out: Path, what: str, exc: OSError, done: int, total: int) -> StudyStorageError:
    room = ROOM.get(exc.errno or 0)
    then = f"{room}, then run" if room else "run"
    return StudyStorageError(
        f"{storage_message(f'--out {out}', what, exc)}; {done} of {total} runs are done and kept; "
        f"{then} the same command again to resume"
    )


class _StoreFailed(Exception):
    """A run's outputs could not be stored: ends the study (raised through the executor)."""

    def __init__(self, run_id: str, error: OSError) -> None:
        super().__init__(run_id, error)
        self.run_id, self.error = run_id, error


# ------------------------------------------------------------------------------------ executors
def _watch_parent() -> None:
    """Worker initializer: ignore Ctrl-C (the driver handles it) and exit as soon as the driver
    is gone (killed with SIGKILL, say), so no orphan goes on computing a run nobody will store."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    parent = os.getppid()

    def watch() -> None:
        while True:
            time.sleep(0.5)
            if os.getppid() != parent:
                os._exit(1)

    threading.Thread(target=watch, daemon=True).start()


def _local(jobs: list[Job], workers: int, on_result: Callable[[dict], None]) -> None:
    import multiprocessing
    from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait

    # spawn: a fork after rendering hangs the child's renderer (measured: the child's renderer never returns).
    ctx = multiprocessing.get_context("spawn")
    # rerun-sdk keeps each recording's blueprint stream for the life of the process (about 1.5 MB
    # a recorded run, bench/bench_memory.py --record): workers that record are renewed.
    renew = RECORDING_TASKS_PER_WORKER if any(j.record for j in jobs) else None
    pool = ProcessPoolExecutor(
        max_workers=workers, mp_context=ctx, initializer=_watch_parent, max_tasks_per_child=renew
    )
    try:
        pending = {pool.submit(run_job, j) for j in jobs}
        while pending:
            done, pending = wait(pending, return_when=FIRST_COMPLETED)
            for fut in done:
                on_result(fut.result())
    finally:
        for proc in list(getattr(pool, "_processes", {}).values()):
            proc.terminate()  # on Ctrl-C or an error: do not wait for the runs in flight
        pool.shutdown(wait=True, cancel_futures=True)


RAY_GCS_PROBE = "/ray.rpc.NodeInfoGcsService/GetClusterId"  # a unary call every GCS serves
# A call the Ray Client server (its proxier) answers before any session exists: ClusterInfo with
# type PING (ray_client.proto: ClusterInfoRequest field 1, ClusterInfoType.PING = 6).
RAY_CLIENT_PROBE = "/ray.rpc.RayletDriver/ClusterInfo"
RAY_CLIENT_PING = 6
RAY_CHECK_S = 5.0
# Sessions ray.init tries to open before giving up. The Ray Client server starts one process per
# session, and with gRPC's fork handlers on (the default) that process sometimes dies at its start
# (measured: 1 in 8 to 1 in 3 on a 2-core machine; Ray 2.61, grpcio 1.86): Ray then reports
# "Initialization failure from server" (ConnectionAbortedError), and the next session starts.
RAY_CLIENT_ATTEMPTS = 2
GRPC_UNIMPLEMENTED = "12"  # a gRPC server that serves no such method
# The Ray Client session check_ray_address opened for run_study ({"address": ...}; empty: none):
# _ray runs the study in it and closes it.
_RAY_CLIENT: dict[str, str] = {}


def _ray_client_ping() -> bytes:
    """ClusterInfoRequest(type=PING), serialized: by Ray's generated class, else by hand (two
    bytes: field 1's key, wire type varint, then the value)."""
    try:
        from ray.core.generated import ray_client_pb2 as pb
    except ImportError:
        return bytes([0x08, RAY_CLIENT_PING])
    return pb.ClusterInfoRequest(type=pb.ClusterInfoType.PING).SerializeToString()


def check_ray_address(address: str, timeout_s: float = RAY_CHECK_S, connect: bool = True) -> None:
    """``--ray ADDRESS``, checked before anything is written: ``auto``, ``HOST:PORT`` (a
    cluster's GCS, which must answer a real GCS call within ``timeout_s``: Ray itself would wait
    for minutes on anything else) or ``ray://HOST:PORT`` (Ray Client: the server must answer a
    ClusterInfo PING, the call Ray's client opens with, within ``timeout_s``).

    For a Ray Client address that answers, ``connect`` then opens the session (``ray.init``):
    Ray can still refuse it there (no or a wrong authentication token, another Ray or Python
    version, a server that cannot start the session), and that too must come before anything is
    written. The study then runs in that session (``_ray`` closes it).

    Raises:
        ScenarioError: one line naming ``--ray`` and the address.
    """
    from twin.io.grpc_probe import GrpcStatus, NoAnswer, WrongAnswer, grpc_call

    if address == "auto":
        return
    where = f"--ray {one_line(address)}"
    m = re.fullmatch(r"(ray://)?(\[[0-9A-Fa-f:.]+\]|[A-Za-z0-9._-]+):([0-9]{1,5})", address)
    if m is None or not 1 <= int(m.group(3)) <= 65535:
        raise ScenarioError(
            f"{where}: must be nothing (a local Ray), auto, HOST:PORT (a cluster's GCS, e.g. "
            "10.0.0.5:6379) or ray://HOST:PORT (Ray Client)"
        )
    host, port, client = m.group(2).strip("[]"), int(m.group(3)), bool(m.group(1))
    what, path = ("Ray Client server", RAY_CLIENT_PROBE) if client else ("Ray cluster's GCS", RAY_GCS_PROBE)
    message = _ray_client_ping() if client else b""  # GetClusterId: an empty request
    try:
        grpc_call(host, port, path, timeout_s, message=message)
    except GrpcStatus as exc:
        # UNIMPLEMENTED: a gRPC server, but not Ray's. Any other status is Ray's answer (with
        # token authentication, UNAUTHENTICATED to a call without a token).
        if exc.code == GRPC_UNIMPLEMENTED:
            raise ScenarioError(f"{where}: a gRPC server answers there, but not a {what}") from None
    except (NoAnswer, WrongAnswer) as exc:
        how = f": {one_line(str(exc))}" if str(exc) else ""
        raise ScenarioError(
            f"{where}: something listens there but does not answer as a {what} within {timeout_s:g} s{how}"
        ) from None
    except OSError as exc:
        who = "Ray Client server" if client else "Ray cluster"
        raise ScenarioError(f"{where}: no {who} listens there ({exc.strerror or exc})") from None
    if client and connect:
        _connect_ray_client(_import_ray(), address)


def _reason(exc: BaseException) -> str:
    """An exception Ray raised, as one line: a server's traceback shrinks to its first and last
    lines (``Initialization failure from server: ... RuntimeError: ...``)."""
    lines = [line.strip() for line in str(exc).splitlines() if line.strip()]
    if len(lines) > 2 and any(line.startswith("Traceback") for line in lines):
        lines = [lines[0], lines[-1]]
    return one_line(f"{type(exc).__name__}: {' '.join(lines)}" if lines else type(exc).__name__)[:600]


def _connect_ray_client(ray: Any, address: str) -> None:
    """Open the Ray Client session at ``address`` (``ray://HOST:PORT``) for a study, unless one
    is open already (this module's to the same address, or the caller's own).

    Raises:
        ScenarioError: Ray refused the session; one line naming ``--ray`` and the address.
    """
    import logging
    import warnings

    if ray.is_initialized():
        if not _RAY_CLIENT or _RAY_CLIENT["address"] == address:
            return  # ours already, or a session of the caller's: the study runs in it
        ray.shutdown()  # ours, to another address (a study whose --out was refused)
        _RAY_CLIENT.clear()
    try:
        import grpc

        rpc_error: tuple[type[BaseException], ...] = (grpc.RpcError,)
    except ImportError:  # ray.init says Ray Client needs ray[client] (a ValueError)
        rpc_error = ()
    chatty = logging.getLogger("ray.client_builder")  # logs the ray.init arguments it passes on
    level = chatty.level
    chatty.setLevel(logging.WARNING)
    try:
        for attempt in range(1, RAY_CLIENT_ATTEMPTS + 1):
            try:
                with warnings.catch_warnings():
                    warnings.simplefilter("ignore")  # Ray's own "connection timed out" advice
                    ray.init(address=address, log_to_driver=False)
                break
            except (OSError, RuntimeError, ValueError, ray.exceptions.RayError, *rpc_error) as exc:
                # OSError: ConnectionError (a timeout), ConnectionAbortedError (the server could
                # not start the session), AuthenticationError (the token); RuntimeError: another
                # Ray or Python version; ValueError: no ray[client]; grpc.RpcError: the server
                # broke off.
                _shutdown_quietly(ray)
                if isinstance(exc, ConnectionAbortedError) and attempt < RAY_CLIENT_ATTEMPTS:
                    continue  # the server's own session process died starting: it starts another
                raise ScenarioError(
                    f"--ray {one_line(address)}: cannot open a Ray Client session there: {_reason(exc)}"
                ) from None
    finally:
        chatty.setLevel(level)
    _RAY_CLIENT["address"] = address


def _shutdown_quietly(ray: Any) -> None:
    try:
        ray.shutdown()
    except Exception:  # a session that never opened: nothing to close
        pass


class RayMissing(ScenarioError):
    """``--ray`` without Ray installed."""


def _import_ray() -> Any:
    """Ray, or RayMissing with the line saying how to install it."""
    try:
        import ray
    except ImportError:
        raise RayMissing(
            "--ray: Ray is not installed; install it with: pip install -e '.[cluster]'"
        ) from None
    return ray


def _ray(jobs: list[Job], address: str | None, workers: int, on_result: Callable[[dict], None]) -> int:
    """Run on Ray; returns the number of jobs lost to dead workers (rerun by the next start).

    A Ray Client address (``ray://``) runs in the session check_ray_address opened (or opens it
    here, when it did not); the tasks run on the cluster's workers, which import run_job from
    this package (it must be installed there).
    """
    ray = _import_ray()
    client = bool(address) and address.startswith("ray://")
    if client:
        ours = bool(_RAY_CLIENT) or not ray.is_initialized()
        _connect_ray_client(ray, address)
        started_here = ours
    else:
        started_here = not ray.is_initialized()
    if started_here and not client:
        kwargs: dict[str, Any] = {"include_dashboard": False, "log_to_driver": False}
        try:
            if address:  # 'auto' or an address: an existing cluster
                ray.init(address=address, **kwargs)
            else:  # start or join a local Ray
                # Ray runs its workers at nice 15 by default: beside any other load on this
                # machine they then get almost no CPU (measured: a run 17x slower). A Ray started
                # here for a study runs its workers at the driver's priority.
                os.environ.setdefault("RAY_worker_niceness", "0")
                try:
                    ray.init(num_cpus=workers, **kwargs)
                except ValueError:  # a local cluster is running already: join it as it is
                    ray.init(**kwargs)
        except ConnectionError as exc:
            raise ScenarioError(f"--ray {address}: cannot connect to a Ray cluster: {exc}") from None
    lost = 0
    try:
        # Workers that record are renewed, as in the local pool (0: never). Through Ray Client
        # the options (max_calls too) go to ray.remote on the server's side.
        renew = RECORDING_TASKS_PER_WORKER if any(j.record for j in jobs) else 0
        remote = ray.remote(num_cpus=1, max_retries=2, max_calls=renew)(run_job)
        pending = [remote.remote(j) for j in jobs]
        while pending:
            done, pending = ray.wait(pending, num_returns=1)
            for ref in done:
                try:
                    res = ray.get(ref)
                except ray.exceptions.RayError as exc:  # the worker died: not the run's fault
                    lost += 1
                    print(f"twin: warning: a Ray worker was lost ({type(exc).__name__})", file=sys.stderr)
                    continue
                on_result(res)
    finally:
        if started_here:
            _RAY_CLIENT.clear()
            ray.shutdown()
    return lost


# ------------------------------------------------------------------------------------ the study
@dataclass
class StudyOutcome:
    """What ``run_study`` did: jobs in the study, already done, run now, failed, lost."""

    total: int
    skipped: int
    ran: int
    failed: int
    lost: int
    out: Path


def _check_out(study: Study, out: Path) -> None:
    """Refuse an ``out`` that cannot take ``study`` (read only: nothing is written).

    The lock file, and a ``study.json`` being written (its dot-named temporary), are no sign of
    something else in the directory: a driver that has just started, or was killed as it
    started, leaves them.

    Raises:
        ScenarioError: one line naming ``--out`` and what is wrong.
    """
    pin = out / "study.json"
    check_output_path(out, STUDY_OUTPUTS)
    if os.path.lexists(out / "runs") and not os.path.isdir(out / "runs"):
        raise ScenarioError(
            f"--out {one_line(str(out))}: runs is not a directory; it is in the way of the runs"
        )
    if pin.is_file():
        try:
            old = json.loads(pin.read_text(encoding="utf-8"))
        except (OSError, json.JSONDecodeError) as exc:
            raise ScenarioError(f"--out {out}: study.json is unreadable ({exc}); use another --out") from None
        if old.get("identity") != study.identity():
            raise ScenarioError(
                f"--out {out}: holds study {old.get('identity', {}).get('name')!r} made from a different "
                f"study file or scenario ({old.get('source')}); use another --out or remove it"
            )
    elif out.is_dir() and any(
        p.name != LOCK_NAME and not p.name.startswith(".study.json.") for p in out.iterdir()
    ):
        raise ScenarioError(f"--out {out}: is not empty and holds no study; use an empty or new directory")


def _pin(study: Study, out: Path) -> None:
    """Create ``out`` if missing and write ``study.json`` (raises OSError)."""
    out.mkdir(parents=True, exist_ok=True)
    write_atomic(
        out / "study.json",
        json.dumps({"source": study.source, "identity": study.identity()}, indent=1) + "\n",
    )


def prepare_out(study: Study, out: Path) -> None:
    """Create ``out`` (or check an existing one belongs to this study) and pin ``study.json``.

    It takes no lock: :func:`run_study` holds ``out``'s lock around it.

    Raises:
        ScenarioError: ``out`` is not this study's, or cannot be written (one line).
    """
    _check_out(study, out)
    try:
        _pin(study, out)
    except OSError as exc:
        raise ScenarioError(storage_message(f"--out {out}", "study.json", exc)) from None


def run_study(
    study: Study,
    out: Path,
    workers: int | None = None,
    ray_address: str | bool | None = False,
    record: bool = False,
    progress: bool = False,
) -> StudyOutcome:
    """Run every missing job of ``study`` into ``out`` and write results.csv and report.md.

    ``out`` is locked for the whole call (:func:`lock_out`): a second driver on it refuses
    before it writes, cleans or runs anything.

    Args:
        workers: parallel runs (default: the number of cores).
        ray_address: False for the local pool; None for a local Ray; ``"auto"`` or an address.
        record: keep one ``recording.rrd`` per run.
        progress: show tqdm's bar (runs done / total, failures, ETA).

    Raises:
        DirectoryBusy: another driver is running on ``out``.
        StudyStorageError: an output could not be written (a full disk, say); the runs stored
            before are whole, and the same call resumes.
        ScenarioError: bad input (one line), before anything is written.
    """
    workers = workers or os.cpu_count() or 1
    jobs = study.jobs(record)
    use_ray = ray_address is not False
    if use_ray:
        _import_ray()  # checked before anything is written
        if ray_address:
            check_ray_address(ray_address)
    # Checked once before the lock, so that a directory that is not this study's gets no lock
    # file, and again under it (another driver may have changed it in between).
    _check_out(study, out)
    lock = lock_out(out, "twin study")
    try:
        _check_out(study, out)
        return _run_locked(study, out, jobs, workers, ray_address, use_ray, progress)
    finally:
        lock.release()


def _run_locked(
    study: Study,
    out: Path,
    jobs: list[Job],
    workers: int,
    ray_address: str | bool | None,
    use_ray: bool,
    progress: bool,
) -> StudyOutcome:
    """run_study's work, with ``out`` checked and locked."""

    def done() -> int:
        return sum(_done(out, j) for j in jobs)

    try:
        _pin(study, out)
    except OSError as exc:
        raise _storage_error(out, "study.json", exc, done(), len(jobs)) from None
    _clean_temporaries(out)
    # Seed-major order: a study stopped part-way has the same seeds done in every cell, so its
    # partial report compares like with like. The order changes nothing in any run.
    rank = {seed: i for i, seed in enumerate(study.seeds)}
    todo = sorted((j for j in jobs if not _done(out, j)), key=lambda j: rank[j.seed])
    failed = sum((out / "runs" / j.run_id / "error.json").is_file() for j in jobs)
    bar = None
    if progress:
        bar = terminal_bar(len(jobs), "run", study.name, initial=len(jobs) - len(todo))
        bar.set_postfix(failed=failed)
    counts = {"ran": 0, "failed": failed}

    def on_result(res: dict) -> None:
        try:
            store(out, res)
        except OSError as exc:  # the study ends here: the executor stops its runs in flight
            raise _StoreFailed(res["run_id"], exc) from exc
        counts["ran"] += 1
        if "error" in res:
            counts["failed"] += 1
            print(f"twin: run {res['run_id']} failed: {res['error']}", file=sys.stderr)
        if bar is not None:
            bar.update(1)
            bar.set_postfix(failed=counts["failed"])

    lost = 0
    try:
        if todo:
            if use_ray:
                lost = _ray(todo, ray_address or None, workers, on_result)
            else:
                _local(todo, min(workers, len(todo)), on_result)
    except BaseException as exc:
        if bar is not None:
            bar.close()
        try:  # the results of the runs stored so far, as after an interruption
            write_results(study, out)
        except OSError:  # likely on a full disk: the first failure is the one to report
            pass
        if isinstance(exc, _StoreFailed):
            what = _relative(Path(exc.error.filename or out / "runs" / exc.run_id), out)
            raise _storage_error(out, what, exc.error, done(), len(jobs)) from None
        raise
    if bar is not None:
        bar.close()
    try:
        write_results(study, out)
    except OSError as exc:
        what = "the results (results.csv, cells.csv, report.md, figures/)"
        raise _storage_error(out, what, exc, done(), len(jobs)) from None
    return StudyOutcome(len(jobs), len(jobs) - len(todo), counts["ran"], counts["failed"], lost, out)


def _relative(path: Path, out: Path) -> str:
    """``path`` as it lies under ``out`` (``runs/<run id>/timeseries.csv``), else as it is."""
    try:
        return path.relative_to(out).as_posix()
    except ValueError:
        return str(path)
