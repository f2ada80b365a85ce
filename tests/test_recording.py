"""Rerun recordings (twin/recording.py), read back with Rerun's own reader (rerun.chunk.RrdReader).

The recording must hold every entity the issue lists with the expected number of rows, and the
vehicle positions it logged must equal the run's time series file.
"""

from __future__ import annotations

import csv
import os
import shutil
import signal
import socket
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import run_twin
from rerun.chunk import RrdReader

from twin.recording import SERIES, obstacle_series

SIXTY_S = ("--set", "scenario.duration_s=60", "--set", "path.goal_tolerance_m=1e-9")
# The `rerun` command that rerun-sdk installs beside this interpreter (make test does not put the
# virtual environment's bin directory on PATH).
_BESIDE = Path(sys.executable).parent / "rerun"
RERUN_CLI = str(_BESIDE) if _BESIDE.exists() else shutil.which("rerun")


def _read(path: Path) -> dict[str, dict]:
    """Per entity: rows, whether static, and every column's values concatenated over chunks."""
    out: dict[str, dict] = defaultdict(lambda: {"rows": 0, "static": False, "cols": defaultdict(list)})
    for chunk in RrdReader(str(path)).stream().to_chunks():
        e = out[str(chunk.entity_path).lstrip("/")]
        e["rows"] += chunk.num_rows
        e["static"] = e["static"] or chunk.is_static
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.startswith("rerun.") or name == "log_time":
                continue
            col = batch.column(name)
            if name == "sim_time":
                e["cols"][name] += [v.value / 1e9 for v in col]  # durations in ns
            else:
                e["cols"][name] += col.to_pylist()
    return out


def _timeseries(path: Path) -> dict[str, np.ndarray]:
    with open(path) as f:
        rows = list(csv.reader(f))
    return {k: np.array([float(r[i]) for r in rows[1:]]) for i, k in enumerate(rows[0])}


@pytest.fixture(scope="module")
def sixty_second_run(tmp_path_factory) -> tuple[Path, dict, dict[str, np.ndarray]]:
    out = tmp_path_factory.mktemp("rec") / "run"
    res = run_twin("run", "scenarios/paper_curve_1obs.toml", "--out", str(out), *SIXTY_S)
    assert res.returncode == 0, res.stderr
    rrd = out / "recording.rrd"
    return rrd, _read(rrd), _timeseries(out / "timeseries.csv")


def test_every_entity_is_there_with_its_rows(sixty_second_run) -> None:
    rrd, ents, ts = sixty_second_run
    n = len(ts["t"])
    assert n == 301  # 60 s at Ts = 0.2 s, both ends
    static = ["world", "world/pool/floor", "world/pool/walls", "world/path", "world/vehicle/hull"]
    for e in static:
        assert ents[e]["static"], e
    per_cycle = [
        "world/vehicle",
        "world/arm",
        "world/measured_pose",
        "world/obstacles/truth",
        "world/obstacles/estimate",
        "world/obstacles/r_th",
        "world/nmpc/prediction",
        "world/nmpc/obstacles",
        "world/sonar/beam",
        "world/sonar/returns",
    ]
    for e in per_cycle:
        expect = n - 1 if e in ("world/measured_pose", "world/nmpc/prediction") else n  # no pose at t = 0
        if e.startswith("world/sonar"):
            expect = n - 1  # the first ping comes after t = 0
        assert ents[e]["rows"] == expect, (e, ents[e]["rows"])
    series = {**SERIES, **obstacle_series(0)}
    for e in series:
        assert ents[e]["static"] and ents[e]["rows"] == n + 1, (e, ents[e]["rows"])  # style + one per cycle
    # Overhead frames: 1 per simulated second by default, JPEG.
    img = ents["camera/image"]
    assert img["rows"] == 61
    assert all(m == ["image/jpeg"] for m in img["cols"]["EncodedImage:media_type"])
    assert bytes(img["cols"]["EncodedImage:blob"][10][0][:2]) == b"\xff\xd8"  # a JPEG's magic
    # Under 20 MB for 60 s (measured: about 3 MB).
    assert rrd.stat().st_size < 20e6


def test_logged_vehicle_positions_equal_the_timeseries(sixty_second_run) -> None:
    _, ents, ts = sixty_second_run
    v = ents["world/vehicle"]
    xyz = np.array(v["cols"]["Transform3D:translation"], dtype=float).reshape(-1, 3)
    t = np.array(v["cols"]["sim_time"])
    order = np.argsort(t)
    # The CSV holds 6 significant digits; Rerun holds float32.
    np.testing.assert_allclose(t[order], ts["t"], atol=1e-6)
    np.testing.assert_allclose(xyz[order, 0], ts["x"], atol=2e-5, rtol=1e-5)
    np.testing.assert_allclose(xyz[order, 1], ts["y"], atol=2e-5, rtol=1e-5)
    # The plots carry the same numbers: x against its reference.
    x = ents["plots/pose/x"]
    scal = np.array([s for s in x["cols"]["Scalars:scalars"] if s is not None], dtype=float)
    np.testing.assert_allclose(scal[:, 0], ts["x"][np.argsort(ts["t"])], atol=2e-5, rtol=1e-5)
    np.testing.assert_allclose(scal[:, 1], ts["x_ref"], atol=2e-5, rtol=1e-5)


def test_the_default_blueprint_is_in_the_file(sixty_second_run) -> None:
    rrd, _, _ = sixty_second_run
    assert RrdReader(str(rrd)).blueprints(), "no blueprint store in the recording"


def test_no_record_writes_no_recording(tmp_path: Path) -> None:
    out = tmp_path / "run"
    res = run_twin("run", "scenarios/pool_line.toml", "--out", str(out), "--no-record")
    assert res.returncode == 0, res.stderr
    assert (out / "summary.json").exists() and not (out / "recording.rrd").exists()
    assert not list(out.glob(".recording*"))


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.mark.skipif(RERUN_CLI is None, reason="the rerun CLI comes with rerun-sdk")
@pytest.mark.filterwarnings("ignore:RRD file has no footer")  # a server stopped mid-stream writes none
def test_connect_streams_to_a_live_viewer(tmp_path: Path) -> None:
    """A headless Rerun server (``rerun --save``) receives the stream while the run goes on."""
    port = _free_port()
    live = tmp_path / "live.rrd"
    server = subprocess.Popen(
        [RERUN_CLI, "--save", str(live), "--port", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,  # the rerun script starts the real viewer as its child: stop both
    )
    try:
        time.sleep(1.5)
        out = tmp_path / "run"
        url = f"rerun+http://127.0.0.1:{port}/proxy"
        res = run_twin("run", "scenarios/pool_line.toml", "--out", str(out), "--connect", url)
        assert res.returncode == 0, res.stderr
        time.sleep(1.0)
    finally:
        os.killpg(server.pid, signal.SIGTERM)
        server.wait(timeout=10)
    ts = _timeseries(out / "timeseries.csv")
    streamed, saved = _read(live), _read(out / "recording.rrd")
    assert streamed["world/vehicle"]["rows"] == saved["world/vehicle"]["rows"] == len(ts["t"])
    assert streamed["camera/image"]["rows"] == saved["camera/image"]["rows"] > 0


@pytest.mark.parametrize("url", ["rerun+http://127.0.0.1:{port}/proxy", "http://nohost"])
def test_connect_to_nothing_is_bad_input(tmp_path: Path, url: str) -> None:
    """No viewer listening (or no URL at all): one line, exit 2, nothing written, no hang."""
    out = tmp_path / "run"
    res = run_twin(
        "run", "scenarios/pool_line.toml", "--out", str(out), "--connect", url.format(port=_free_port())
    )
    assert res.returncode == 2, res.stderr
    assert len(res.stderr.strip().splitlines()) == 1 and "--connect" in res.stderr
    assert not out.exists()
