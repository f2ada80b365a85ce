"""``twin study --ray ray://HOST:PORT`` (Ray Client) against a real Ray head, and against things
that are not a Ray Client server; at the end, ``--connect`` with rerun 0.47's ``/relay`` URL.

The Ray head runs in a temporary directory with its own ports and its own authentication token
(Ray 2.61 has token authentication on by default; the token goes to the head and to the study
through ``RAY_AUTH_TOKEN``, so nothing is written to ``~/.ray``). It is stopped by ending every
process of its session (``ray stop`` would stop every Ray on the machine).
"""

from __future__ import annotations

import os
import re
import secrets
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
from conftest import ROOT
from test_connect import (  # the listeners and the Rerun server --connect is checked against
    _serve,
    _silent,
    rerun_server,  # noqa: F401 (a fixture)
    web_server_port,  # noqa: F401 (a fixture)
)

from twin.scenario import ScenarioError
from twin.study import TIMING_COLUMNS, check_ray_address, read_results
from twin.study.runner import RAY_CHECK_S

SCENARIO = (ROOT / "scenarios" / "paper_curve_1obs.toml").as_posix()
RAY_CLI = Path(sys.executable).parent / "ray"
NOT_RAY_CLIENT = "something listens there but does not answer as a Ray Client server"
SLACK_S = 15.0  # the twin command's start (Python, the study, Ray's import) on a slow, shared machine

# 2 cells x 2 seeds on a shortened scenario with the ideal sensors: 4 runs of 4 s.
TINY = f"""
[study]
name = "tiny_client"
description = "2 cells, 2 seeds, 4 s runs"
scenarios = ["{SCENARIO}"]
seeds = 2

[fixed]
sensors.camera.mode = "ideal"
sensors.sonar.mode = "ideal"
scenario.duration_s = 4.0

[grid]
controller.use_prior = [true, false]
"""


def _twin(*args: str, env: dict[str, str] | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    """The ``twin`` command as a user runs it (conftest.run_twin, with an environment)."""
    return subprocess.run(
        [sys.executable, "-m", "twin.cli", *args],
        capture_output=True,
        text=True,
        cwd=ROOT,
        env=env,
        timeout=timeout,
    )


def _comparable(rows: list[dict[str, str]]) -> list[dict[str, str]]:
    """results.csv rows sorted by run id, without the wall-clock columns (as tests/test_study.py)."""
    out = [{k: v for k, v in r.items() if k not in TIMING_COLUMNS} for r in rows]
    return sorted(out, key=lambda r: r["run_id"])


def _free_ports(n: int) -> list[int]:
    """n distinct ports nothing listens on (all bound at once, then released)."""
    socks = [socket.socket() for _ in range(n)]
    try:
        for s in socks:
            s.bind(("127.0.0.1", 0))
        return [s.getsockname()[1] for s in socks]
    finally:
        for s in socks:
            s.close()


def _one_line(res: subprocess.CompletedProcess) -> str:
    lines = res.stderr.strip().splitlines()
    assert len(lines) == 1, res.stderr
    return lines[0]


# ------------------------------------------------------------------ a real Ray head


def _session(sid: int) -> list[int]:
    """The live (not zombie) processes of session sid."""
    pids = []
    for entry in os.listdir("/proc"):
        if not entry.isdigit():
            continue
        try:
            stat = Path(f"/proc/{entry}/stat").read_text()
            if os.getsid(int(entry)) == sid and stat.rsplit(")", 1)[1].split()[0] != "Z":
                pids.append(int(entry))
        except (OSError, IndexError):
            continue  # gone meanwhile
    return pids


def _end_session(sid: int, grace_s: float = 5.0) -> None:
    """SIGTERM every process of session sid (the Ray head's), then SIGKILL what is left (the GCS
    and the autoscaler's monitor outlast a SIGTERM by more than 10 s)."""
    for sig in (signal.SIGTERM, signal.SIGKILL):
        for pid in _session(sid):
            try:
                os.kill(pid, sig)
            except OSError:
                pass
        deadline = time.monotonic() + grace_s
        while _session(sid) and time.monotonic() < deadline:
            time.sleep(0.2)
    assert not _session(sid), f"Ray processes left: {_session(sid)}"


@pytest.fixture(scope="module")
def ray_head() -> Iterator[tuple[int, dict[str, str]]]:
    """A Ray head with a Ray Client server on 127.0.0.1; yields (its port, the environment that
    holds the head's token)."""
    pytest.importorskip("ray")
    if not RAY_CLI.exists():
        pytest.skip("the ray command comes with ray")
    temp = Path(tempfile.mkdtemp(prefix="twin-ray-"))  # short: Ray's socket paths are limited
    env = {k: v for k, v in os.environ.items() if not k.startswith("RAY_")}
    env.update(RAY_AUTH_TOKEN=secrets.token_hex(32), RAY_USAGE_STATS_ENABLED="0")
    gcs, client, dashboard, agent = _free_ports(4)
    log = temp / "ray-start.log"
    with open(log, "wb") as out:
        head = subprocess.Popen(
            [
                str(RAY_CLI),
                "start",
                "--head",
                f"--port={gcs}",
                f"--ray-client-server-port={client}",
                f"--dashboard-port={dashboard}",  # the job API's server runs even without a dashboard
                f"--dashboard-agent-listen-port={agent}",
                "--num-cpus=2",
                "--include-dashboard=false",
                "--disable-usage-stats",
                f"--temp-dir={temp}",
            ],
            cwd=temp,
            # gRPC's fork handlers (on by default) sometimes kill the process the Ray Client server
            # starts for a session, at its start (twin retries once; each failure costs 30-40 s).
            env={**env, "GRPC_ENABLE_FORK_SUPPORT": "0"},
            stdout=out,
            stderr=subprocess.STDOUT,
            start_new_session=True,  # its daemons stay in this session: ended together below
        )
    try:
        head.wait(timeout=120)
        assert head.returncode == 0, log.read_text(errors="replace")[-3000:]
        deadline = time.monotonic() + 60
        while True:  # until the Ray Client server answers
            try:
                check_ray_address(f"ray://127.0.0.1:{client}", timeout_s=2, connect=False)
                break
            except ScenarioError:
                assert time.monotonic() < deadline, "the Ray Client server did not come up"
                time.sleep(0.5)
        yield client, env
    finally:
        try:
            _end_session(head.pid)
        finally:
            shutil.rmtree(temp, ignore_errors=True)


@pytest.fixture(scope="module")
def tiny_local(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """The tiny study in the local process pool (as tests/test_study.py's tiny_local)."""
    base = tmp_path_factory.mktemp("tiny_local")
    (base / "tiny.toml").write_text(TINY, encoding="utf-8")
    res = _twin("study", str(base / "tiny.toml"), "--out", str(base / "out"), "--workers", "2")
    assert res.returncode == 0, res.stderr
    return base / "out"


@pytest.mark.slow
def test_a_ray_client_study_gives_the_same_results(
    ray_head: tuple[int, dict[str, str]], tiny_local: Path, tmp_path: Path
) -> None:
    """The same study through Ray Client (tasks on the head's workers) gives the same
    results.csv as the local pool, row order and wall-clock columns aside."""
    port, env = ray_head
    study = tmp_path / "tiny.toml"
    study.write_text(TINY, encoding="utf-8")
    res = _twin(
        "study", str(study), "--ray", f"ray://127.0.0.1:{port}", "--out", str(tmp_path / "out"), env=env
    )
    assert res.returncode == 0, res.stderr
    assert "4 runs, 0 already done, 4 run now, 0 failed, 0 lost" in res.stdout
    ray_rows = _comparable(read_results(tmp_path / "out" / "results.csv"))
    assert ray_rows == _comparable(read_results(tiny_local / "results.csv"))
    assert len(ray_rows) == 4 and all(r["status"] == "ok" for r in ray_rows)


@pytest.mark.slow
def test_the_ray_client_server_passes_the_check_and_is_no_gcs(ray_head: tuple[int, dict[str, str]]) -> None:
    """Its ClusterInfo PING is answered without a session (here: UNAUTHENTICATED, no token sent);
    the same port given as a GCS (no ray://) serves no GCS call."""
    port, _ = ray_head
    check_ray_address(f"ray://127.0.0.1:{port}", connect=False)
    with pytest.raises(ScenarioError) as exc:
        check_ray_address(f"127.0.0.1:{port}")
    assert str(exc.value) == (
        f"--ray 127.0.0.1:{port}: a gRPC server answers there, but not a Ray cluster's GCS"
    )


@pytest.mark.slow
def test_a_session_ray_refuses_is_one_line_and_nothing_is_written(
    ray_head: tuple[int, dict[str, str]], tmp_path: Path
) -> None:
    """A Ray Client server that answers but refuses the session (here: a wrong token) is bad
    input before anything is written, not a traceback after study.json."""
    port, env = ray_head
    study = tmp_path / "tiny.toml"
    study.write_text(TINY, encoding="utf-8")
    address = f"ray://127.0.0.1:{port}"
    res = _twin(
        "study", str(study), "--ray", address, "--out", str(tmp_path / "out"),
        env={**env, "RAY_AUTH_TOKEN": "not-the-token"}, timeout=120,
    )  # fmt: skip
    assert res.returncode == 2, res.stderr
    line = _one_line(res)
    assert line.startswith(f"twin: --ray {address}: cannot open a Ray Client session there: "), line
    assert "AuthenticationError" in line
    assert res.stdout == ""
    assert not (tmp_path / "out").exists()


# ------------------------------------------------------------------ not a Ray Client server


def _grpc_unimplemented(conn: socket.socket) -> None:
    """A gRPC server (HTTP/2, h2's server side) that serves no method: grpc-status 12."""
    import h2.config
    import h2.connection
    import h2.events

    h2c = h2.connection.H2Connection(h2.config.H2Configuration(client_side=False))
    conn.settimeout(10)
    try:
        h2c.initiate_connection()
        conn.sendall(h2c.data_to_send())
        while data := conn.recv(65536):
            for ev in h2c.receive_data(data):
                if isinstance(ev, h2.events.RequestReceived):
                    answer = [(":status", "200"), ("content-type", "application/grpc"), ("grpc-status", "12")]
                    h2c.send_headers(ev.stream_id, answer, end_stream=True)  # trailers only
            conn.sendall(h2c.data_to_send())
    except Exception:  # the client hung up, or the test ended
        pass


@pytest.fixture
def listener(request: pytest.FixtureRequest) -> Iterator[int]:
    """A port with: a silent listener, a web server, nothing, or a gRPC server that is not Ray's."""
    kind = request.param
    if kind == "web":
        yield request.getfixturevalue("web_server_port")
    elif kind == "nothing":
        yield _free_ports(1)[0]
    else:
        yield from _serve(_silent if kind == "silent" else _grpc_unimplemented)


@pytest.mark.parametrize(
    ("listener", "expected"),
    [
        ("silent", rf"{NOT_RAY_CLIENT} within {RAY_CHECK_S:g} s"),
        (
            "web",
            rf"{NOT_RAY_CLIENT} within {RAY_CHECK_S:g} s: it answered .*, not with an HTTP/2 SETTINGS frame",
        ),
        ("nothing", r"no Ray Client server listens there \(.+\)"),
        ("grpc", r"a gRPC server answers there, but not a Ray Client server"),
    ],
    indirect=["listener"],
    ids=["silent", "web", "nothing", "grpc"],
)
def test_anything_but_a_ray_client_server_is_bad_input(listener: int, expected: str, tmp_path: Path) -> None:
    """Exit 2, one line naming --ray and the address, within the check's 5 s, nothing written
    (Ray's own client would retry for a minute or more)."""
    study = tmp_path / "tiny.toml"
    study.write_text(TINY, encoding="utf-8")
    address = f"ray://127.0.0.1:{listener}"
    t0 = time.monotonic()
    res = _twin("study", str(study), "--ray", address, "--out", str(tmp_path / "out"), timeout=120)
    elapsed = time.monotonic() - t0
    assert res.returncode == 2, res.stderr
    line = _one_line(res)
    assert re.fullmatch(rf"twin: --ray {re.escape(address)}: {expected}", line), line
    assert res.stdout == ""
    assert elapsed < RAY_CHECK_S + SLACK_S, f"refused after {elapsed:.1f} s"
    assert not (tmp_path / "out").exists()
    assert sorted(p.name for p in tmp_path.iterdir()) == ["tiny.toml"]


# ------------------------------------------------------------------ --connect: rerun 0.47's /relay URL


def test_a_relay_url_passes_check_viewer_against_a_headless_rerun(rerun_server: int) -> None:  # noqa: F811
    """A plain ``rerun`` 0.47 prints rerun+http://127.0.0.1:9876/relay: a headless ``rerun --save``
    server passes check_viewer at that path (and /relay/), as at /proxy (tests/test_connect.py)."""
    from twin.io.recording import check_viewer

    check_viewer(f"rerun+http://127.0.0.1:{rerun_server}/relay", timeout_s=1.0)
    check_viewer(f"rerun+http://localhost:{rerun_server}/relay/", timeout_s=1.0)
