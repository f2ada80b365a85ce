"""Rerun recordings (twin/io/recording.py), read back with Rerun's own reader (rerun.chunk.RrdReader).

The recording must hold every entity the issue lists with the expected number of rows, and the
vehicle positions it logged must equal the run's time series file.
"""

from __future__ import annotations

import csv
import json
import os
import signal
import socket
import subprocess
import time
import uuid
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from conftest import ROOT, run_twin
from rerun.chunk import RrdReader

from twin.io.recording import ARM_BODIES, chunk_count, plots, rerun_cli, series

SIXTY_S = ("--set", "scenario.duration_s=60", "--set", "path.goal_tolerance_m=1e-9")
RERUN_CLI = rerun_cli()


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


@pytest.mark.slow
def test_every_entity_is_there_with_its_rows(sixty_second_run) -> None:
    rrd, ents, ts = sixty_second_run
    n = len(ts["t"])
    assert n == 301  # 60 s at Ts = 0.2 s, both ends
    static = [
        "world",
        "world/pool/floor",
        "world/pool/walls",
        "world/path",
        "docs/scenario",
        "docs/overrides",
    ]
    # The vehicle as the MJCF draws it: the hull's visual geoms and each arm body's.
    static += [
        f"world/vehicle/{g}" for g in ("hull", "keel", "head", "fin_left", "fin_right", "sonar", "marker")
    ]
    for e in static:
        assert ents[e]["static"], e
    for b in ARM_BODIES:  # every arm body has its geoms under it
        assert any(k.startswith(f"world/arm/{b}/") and v["static"] for k, v in ents.items()), b
    per_cycle = [
        "world/vehicle",
        *(f"world/arm/{b}" for b in ARM_BODIES),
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
    for e in series(1):
        assert ents[e]["static"] and ents[e]["rows"] == n + 1, (e, ents[e]["rows"])  # style + one per cycle
    # Overhead frames: 1 per simulated second by default, JPEG.
    img = ents["camera/image"]
    assert img["rows"] == 61
    assert all(m == ["image/jpeg"] for m in img["cols"]["EncodedImage:media_type"])
    assert bytes(img["cols"]["EncodedImage:blob"][10][0][:2]) == b"\xff\xd8"  # a JPEG's magic
    # Under 20 MB for 60 s (measured: about 1 MB).
    assert rrd.stat().st_size < 20e6


def _scalars(ents: dict, entity: str) -> np.ndarray:
    """An entity's logged scalars, in time order (one row per cycle)."""
    e = ents[entity]
    vals = np.array([s for s in e["cols"]["Scalars:scalars"] if s is not None], dtype=float)
    return vals[np.argsort(e["cols"]["sim_time"])]


@pytest.mark.slow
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
    # The hull's orientation is the heading: its quaternion's yaw is psi.
    q = np.array(v["cols"]["Transform3D:quaternion"], dtype=float).reshape(-1, 4)[order]  # x, y, z, w
    yaw = np.arctan2(2 * (q[:, 3] * q[:, 2] + q[:, 0] * q[:, 1]), 1 - 2 * (q[:, 1] ** 2 + q[:, 2] ** 2))
    np.testing.assert_allclose(np.angle(np.exp(1j * (yaw - ts["psi"]))), 0.0, atol=1e-4)
    # The plots carry the same numbers: the position error, the ESO's surge velocity, the
    # clearance with its safety line, the solve time with Ts.
    np.testing.assert_allclose(_scalars(ents, "plots/position/x_err")[:, 0], ts["x"] - ts["x_ref"], atol=4e-5)
    np.testing.assert_allclose(
        _scalars(ents, "plots/velocity/u"), np.column_stack((ts["u"], ts["u_hat"])), atol=1e-5
    )
    np.testing.assert_allclose(_scalars(ents, "plots/clearance/obs0")[:, 0], ts["obs0_clearance"], atol=1e-5)
    assert np.all(_scalars(ents, "plots/clearance/safety") == 0.0)
    assert np.all(_scalars(ents, "plots/nmpc/ts") == 200.0)  # Ts in ms


@pytest.mark.slow
def test_each_plot_pairs_truth_and_estimate_in_one_hue(sixty_second_run) -> None:
    """Within a plot every channel has its own hue; a channel's estimate is its hue, lighter."""
    _, ents, _ = sixty_second_run
    for p in plots(1, 0.2):
        hues = []
        for c in p.channels:
            style = ents[c.entity]["cols"]
            colours = [int(x) for x in style["SeriesLines:colors"][0]]
            assert style["SeriesLines:names"][0] == list(c.names), c.entity
            rgb = [((x >> 24) & 255, (x >> 16) & 255, (x >> 8) & 255) for x in colours]  # RGBA packed
            hues.append(rgb[0])
            for est in rgb[1:]:  # lighter: nearer white in every channel, same ordering of r, g, b
                assert all(e >= t for e, t in zip(est, rgb[0], strict=True)) and est != rgb[0], c.entity
                assert np.argsort(est).tolist() == np.argsort(rgb[0]).tolist() or len(set(est)) < 3, c.entity
            widths = style["SeriesLines:widths"][0]
            assert all(w < widths[0] for w in widths[1:]), c.entity
        assert len(set(hues)) == len(hues), p.name


def read_blueprint(path: Path) -> dict:
    """The recording's (last) blueprint as plain data: ``root`` (the container tree of nested
    ``(kind, [children])`` with views as dicts), ``views`` by name, and the panels' states."""
    reader = RrdReader(str(path))
    stores = reader.blueprints()
    assert stores, "no blueprint in the recording"
    parts: dict[str, dict] = defaultdict(dict)
    for chunk in reader.stream(store=stores[-1]).to_chunks():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if ":" in name:
                parts[str(chunk.entity_path).lstrip("/")][name] = batch.column(name).to_pylist()[-1]
    kinds = {1: "tabs", 2: "horizontal", 3: "vertical", 4: "grid"}

    def view(key: str) -> dict:
        p, sub = parts[key], lambda s: parts.get(f"{key}/{s}", {})
        rng = sub("TimeAxis").get("TimeAxis:view_range")
        return {
            "class": p["ViewBlueprint:class_identifier"][0],
            "name": p["ViewBlueprint:display_name"][0],
            "origin": p["ViewBlueprint:space_origin"][0],
            "contents": sub("ViewContents")["ViewContents:query"],
            "time_range_s": None if rng is None else (rng[0]["start"] / 1e9, rng[0]["end"] / 1e9),
            "y_range": (sub("ScalarAxis").get("ScalarAxis:range") or [None])[0],
            "legend_visible": (sub("PlotLegend").get("PlotLegend:visible") or [None])[0],
            "eye": sub("EyeControls3D"),
        }

    views: dict[str, dict] = {}

    def node(key: str):
        if key.startswith("view/"):
            v = view(key)
            views[v["name"]] = v
            return v
        c = parts[key]
        return (
            kinds[c["ContainerBlueprint:container_kind"][0]],
            [node(k) for k in c["ContainerBlueprint:contents"]],
        )

    (root_id,) = parts["viewport"]["ViewportBlueprint:root_container"]
    root = node(f"container/{uuid.UUID(bytes=bytes(root_id))}")
    panel = {p: parts[p] for p in ("time_panel", "blueprint_panel", "selection_panel") if p in parts}
    return {"root": root, "views": views, "panels": panel}


@pytest.mark.slow
def test_the_blueprint_shows_scene_camera_and_every_plot_at_once(sixty_second_run) -> None:
    """Read back from the file: no plot hides behind a tab, each plot holds its channels, spans
    the whole run on its time axis and leaves room above its data for the legend."""
    rrd, ents, ts = sixty_second_run
    bp = read_blueprint(rrd)
    kind, (left, grid) = bp["root"]
    assert kind == "horizontal"
    assert left[0] == "vertical" and left[1][0]["class"] == "3D" and left[1][0]["origin"] == "world"
    tabs = left[1][1]
    assert tabs[0] == "tabs" and tabs[1][0]["class"] == "2D" and tabs[1][0]["origin"] == "camera"
    assert {v["origin"] for v in tabs[1][1:]} == {"docs/summary", "docs/scenario", "docs/overrides"}
    assert grid[0] == "grid"
    shown = grid[1]
    expected = plots(1, 0.2)
    assert len({p.name for p in expected}) == len(expected)  # a name says which plot it is
    assert max(len(p.name) for p in plots(3, 0.2)) <= 14  # whole in a grid cell's title bar
    assert [v["name"] for v in shown] == [p.name for p in expected]
    t_end = float(ts["t"][-1])
    for v, p in zip(shown, expected, strict=True):
        assert v["class"] == "TimeSeries" and v["contents"] == [c.entity for c in p.channels], p.name
        assert v["time_range_s"] == pytest.approx((0.0, t_end), abs=1e-6), p.name  # the whole run
        assert v["legend_visible"] is True, p.name
        data = np.concatenate([_scalars(ents, c.entity).ravel() for c in p.channels])
        data = data[np.isfinite(data)]
        lo, hi = v["y_range"]
        assert lo <= data.min() and data.max() <= hi, p.name
        # The legend's band: at least a sixth of the axis above the highest value (one line).
        assert (hi - data.max()) >= 0.18 * (hi - lo), p.name
    # The eye looks down on the pool from above its floor, not at the sky.
    eye = left[1][0]["eye"]
    pos, target = np.array(eye["EyeControls3D:position"][0]), np.array(eye["EyeControls3D:look_target"][0])
    down = (target - pos) / np.linalg.norm(target - pos)
    assert down[2] < -0.6  # steeper than about 37 degrees
    assert bp["panels"]["time_panel"]["TimePanelBlueprint:state"] == [3]  # expanded
    assert bp["panels"]["blueprint_panel"]["PanelBlueprint:state"] == [2]  # collapsed (1 hidden, 3 expanded)


@pytest.mark.slow
def test_the_recording_says_what_made_it(sixty_second_run) -> None:
    """Named after the scenario and seed; the scenario file, the overrides and summary.json in it."""
    rrd, ents, _ = sixty_second_run
    props = defaultdict(dict)
    reader = RrdReader(str(rrd))
    for chunk in reader.stream(store=reader.recordings()[0]).to_chunks():
        path = str(chunk.entity_path).lstrip("/")
        if path.startswith("__properties"):
            batch = chunk.to_record_batch()
            for name in batch.schema.names:
                if not name.startswith("rerun.") and "time" not in name:
                    props[path][name] = batch.column(name).to_pylist()[-1]
    assert props["__properties"]["RecordingInfo:name"] == ["paper_curve_1obs seed 0"]
    run = props["__properties/run"]
    assert run["scenario"] == ["paper_curve_1obs"] and run["seed"] == [0]
    assert json.loads(run["overrides"][0]) == {"scenario.duration_s": "60", "path.goal_tolerance_m": "1e-9"}
    text = ents["docs/scenario"]["cols"]["TextDocument:text"][0][0]
    assert (ROOT / "scenarios/paper_curve_1obs.toml").read_text() in text
    summary_text = ents["docs/summary"]["cols"]["TextDocument:text"][0][0]
    summary = json.loads(summary_text.split("```json\n", 1)[1].rsplit("\n```", 1)[0])
    on_disk = json.loads((rrd.parent / "summary.json").read_text())
    assert summary["clearance_m"] == pytest.approx(on_disk["clearance_m"])
    assert summary["cross_track_m"] == pytest.approx(on_disk["cross_track_m"])
    assert props["__properties/summary"]["success"] == [on_disk["success"]]


@pytest.mark.slow
@pytest.mark.skipif(RERUN_CLI is None, reason="the rerun CLI comes with rerun-sdk")
def test_rerun_verifies_the_file_and_its_chunks_are_near_optimal(sixty_second_run, tmp_path: Path) -> None:
    """``rerun rrd verify`` passes; Rerun's own optimizer cannot merge the chunks much further."""
    rrd, _, _ = sixty_second_run
    res = subprocess.run([RERUN_CLI, "rrd", "verify", str(rrd)], capture_output=True, text=True, timeout=120)
    assert res.returncode == 0, res.stderr
    opt = tmp_path / "optimized.rrd"
    res = subprocess.run(
        [RERUN_CLI, "rrd", "optimize", str(rrd), "-o", str(opt)], capture_output=True, timeout=120
    )
    assert res.returncode == 0, res.stderr
    ours, best = chunk_count(rrd), chunk_count(opt)
    assert ours <= 1.5 * best, (ours, best)


@pytest.mark.slow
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


@pytest.mark.slow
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


def test_geoms_become_rerun_primitives_at_their_poses() -> None:
    """MuJoCo's capsule is centred on its geom, Rerun's starts at its origin: the ends must agree;
    a mesh's vertices land where MuJoCo places them; materials give the colours."""
    import mujoco

    from twin.io.recording import geom_archetype

    xml = """<mujoco><asset>
      <mesh name="tet" vertex="0 0 0  1 0 0  0 1 0  0 0 1"/>
      <material name="red" rgba="1 0 0 1"/></asset>
      <worldbody><body pos="0 0 0">
        <geom name="cap" type="capsule" size="0.1 0.5" pos="1 2 3" euler="90 0 0" material="red"/>
        <geom name="m" type="mesh" mesh="tet" pos="0 0 1"/>
      </body></worldbody></mujoco>"""
    model = mujoco.MjModel.from_xml_string(xml)
    cap = geom_archetype(model, model.geom("cap").id)
    start = np.array(cap.translations.as_arrow_array().to_pylist()[0])
    length = cap.lengths.as_arrow_array().to_pylist()[0]
    xyzw = np.array(cap.quaternions.as_arrow_array().to_pylist()[0])
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, np.r_[xyzw[3], xyzw[:3]])
    end = start + rot.reshape(3, 3)[:, 2] * length
    # euler 90 deg about x turns the capsule's axis to -y: its ends are at y = 2 -/+ 0.5.
    np.testing.assert_allclose(sorted([start[1], end[1]]), [1.5, 2.5], atol=1e-6)
    np.testing.assert_allclose([start[0], start[2], end[0], end[2]], [1, 3, 1, 3], atol=1e-6)
    assert length == pytest.approx(1.0)
    assert cap.colors.as_arrow_array().to_pylist()[0] >> 8 == 0xFF0000  # the material's red
    mesh = geom_archetype(model, model.geom("m").id)
    verts = np.array(mesh.vertex_positions.as_arrow_array().to_pylist())
    # MuJoCo recentres a mesh on its centroid and turns it to its principal axes, moving the
    # geom to compensate: drawn in the body's frame, the vertices are the file's, shifted by pos.
    want = np.array([[0, 0, 1], [1, 0, 1], [0, 1, 1], [0, 0, 2]], dtype=float)
    verts = np.round(verts, 5) + 0.0  # -0.0 and 1e-8 noise would break the sort
    got = verts[np.lexsort(verts.T[::-1])]
    np.testing.assert_allclose(got, want[np.lexsort(want.T[::-1])], atol=1e-5)


@pytest.mark.slow
def test_the_travelled_track_is_there_at_every_time_cursor(sixty_second_run) -> None:
    """world/track holds the vehicle's true track up to each logged time (every simulated second
    and once more at the end), its points the run's own positions a few centimetres apart: at the
    end-of-run cursor the whole path the vehicle took, its avoidance included, is in view."""
    _, ents, ts = sixty_second_run
    e = ents["world/track"]
    assert not e["static"] and e["rows"] == 61 + 1, e["rows"]  # t = 0, 1, ..., 60 s and the end
    times = np.array(e["cols"]["sim_time"])
    strips = e["cols"]["LineStrips3D:strips"]
    pos = np.column_stack((ts["x"], ts["y"]))
    for t_log, strip in zip(times, strips, strict=True):
        xy = np.array(strip[0], dtype=float)[:, :2]
        upto = pos[ts["t"] <= t_log + 1e-6]
        # it ends where the vehicle was then, and every point is one of the run's positions
        np.testing.assert_allclose(xy[-1], upto[-1], atol=2e-5)
        gaps = np.min(np.hypot(*(xy[:, None, :] - upto[None, :, :]).transpose(2, 0, 1)), axis=1)
        assert gaps.max() < 2e-5, gaps.max()
        steps = np.hypot(*np.diff(xy[:-1], axis=0).T)
        assert steps.size == 0 or steps.min() >= 0.02 - 1e-6
    final = np.array(strips[int(np.argmax(times))][0], dtype=float)[:, :2]
    np.testing.assert_allclose(final[0], pos[0], atol=2e-5)
    travelled = float(np.sum(np.hypot(*np.diff(final, axis=0).T)))
    assert travelled == pytest.approx(float(np.sum(np.hypot(*np.diff(pos, axis=0).T))), rel=0.02)
