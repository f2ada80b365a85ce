"""Rerun recordings of a run: the 3D scene, the camera, and the plots on one timeline.

One explicit ``rr.RecordingStream`` per run, written to ``DIR/recording.rrd`` and/or streamed to
a viewer (``--connect``). Time is the ``sim_time`` timeline (a duration, s of simulated time).
The recording is named ``<scenario> seed <seed>`` and carries what made it: the scenario file,
the overrides and, at the end, ``summary.json`` (``docs/*`` text documents and the ``run`` and
``summary`` recording properties).

Entities:

- ``world/pool/floor|walls``, ``world/path`` (static): the pool (walls as transparent frames,
  so they hide nothing) and the reference path;
- ``world/vehicle`` (the hull body's Transform3D per control cycle) with the hull's visual geoms
  under it (``world/vehicle/hull``, ``head``, ``keel``, ``fin_left``, ... as the compiled MJCF
  has them), and ``world/arm/<body>`` (each manipulator body's world pose per cycle, its geoms
  under it): heading, fins and arm motion are visible;
- ``world/obstacles/truth|estimate|r_th``: true obstacles (solid, their physical radius), the
  Kalman estimates and the robust radius r_th as rings;
- ``world/nmpc/prediction`` and ``world/nmpc/obstacles``: the NMPC's predicted trajectory over
  the horizon and the obstacles' predicted positions;
- ``world/sonar/beam|returns``: the last ping's beam and the echoes of the last cycle's pings;
- ``world/measured_pose``: the camera's pose measurement (an arrow along the measured heading);
- ``world/track``: the vehicle's true track so far (a line strip, logged every TRACK_PERIOD_S and
  at the end), so the avoidance is visible at any time cursor, the end's included;
- ``camera/image``: overhead frames as JPEG at ``[recording] camera_rate_hz``;
- ``plots/<group>/<channel>``: one entity per channel (its truth, then its estimate or target,
  see PLOTS); one time-series view per quantity in one unit;
- ``docs/scenario``, ``docs/overrides``, ``docs/summary`` (static text documents).

The default blueprint (:func:`blueprint`) shows the 3D scene, the camera and every plot at once;
the final one, sent when the run ends, fits each plot's y axis to the data with room above it
for the legend and spans the whole run on the time axis.

Chunks: the stream batches rows per entity for the whole run when it only writes a file (a chunk
per entity, what ``rerun rrd optimize`` would make), and flushes once a second when it streams to
a live viewer.
"""

from __future__ import annotations

import datetime
import json
import math
import shutil
import sys
from collections.abc import Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import cv2
import mujoco
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from sensors.camera import current_kinematics, overhead_scene
from twin.io.outputs import write_atomic
from twin.physics.world import ARM_ACTUATORS, ARM_JOINTS, VEHICLE_PREFIX, WALL_NAMES
from twin.scenario import Scenario

APPLICATION_ID = "ubvms_twin"
DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/relay"  # what a plain `rerun` (0.47) prints
FLUSH_TIMEOUT_S = 30.0
VIEWER_CHECK_TIMEOUT_S = 3.0  # check_viewer: how long a viewer has to answer before a run starts
VIEWER_SCHEMES = {"rerun+http": False, "rerun+https": True, "rerun": True}  # scheme -> TLS
# The gRPC method rr.GrpcSink streams a recording with (rerun-sdk 0.47, for a /relay or /proxy URL
# alike). A 0.47 viewer serves it under this, its old name, and as MessageRelayService/WriteMessages.
WRITE_MESSAGES = "/rerun.sdk_comms.v1alpha1.MessageProxyService/WriteMessages"
TIMELINE = "sim_time"
ARM_BODIES = ("arm_base", "upper_arm", "forearm", "wrist", "finger_left", "finger_right")
VISUAL_GROUP = 2  # the vehicle's visual geoms (group 3 holds the collision shapes)
CIRCLE_SEGMENTS = 48
# The travelled track: a point each time the vehicle has moved this far (m), the strip so far
# logged this often (s of simulated time) and at the end: a 130 s run's track costs tens of kB.
TRACK_STEP_M = 0.02
TRACK_PERIOD_S = 1.0
# Batching: a file-only recording holds each entity's rows until the run ends (one chunk per
# entity; the bound keeps memory in check on long runs); a live viewer gets a flush a second.
FILE_BATCHING = rr.ChunkBatcherConfig(
    flush_tick=datetime.timedelta(days=1), flush_num_bytes=64 << 20, flush_num_rows=1 << 40
)
LIVE_BATCHING = rr.ChunkBatcherConfig(flush_tick=datetime.timedelta(seconds=1.0))

RGB = tuple[int, int, int]
# Channel hues (Tableau 10): the same physical channel keeps its hue across plots (surge blue,
# sway orange, yaw green), so u, tau_du and f_u read as one family.
BLUE, ORANGE, GREEN, RED = (31, 119, 180), (255, 127, 14), (44, 160, 44), (214, 39, 40)
PURPLE, BROWN, PINK, GREY = (148, 103, 189), (140, 86, 75), (227, 119, 194), (110, 110, 110)
OLIVE, CYAN = (188, 189, 34), (23, 190, 207)
OBSTACLE_HUES = (RED, PURPLE, BROWN, PINK, OLIVE, CYAN, BLUE, ORANGE, GREEN, GREY)
TRUTH_WIDTH, ESTIMATE_WIDTH = 2.5, 1.5


def lighter(c: RGB, f: float = 0.5) -> RGB:
    """The colour blended a fraction f toward white: an estimate beside its truth."""
    return tuple(round(v + (255 - v) * f) for v in c)  # type: ignore[return-value]


@dataclass(frozen=True)
class Channel:
    """One plotted channel: an entity with its truth line first, then the lines that estimate
    or command it (the same hue, lighter and thinner).

    ``columns`` are time-series columns, ``"a-b"`` for a difference of two, or ``"=v"`` for a
    constant (a limit such as Ts or the safety line); ``names`` are their legend entries.
    """

    entity: str
    columns: tuple[str, ...]
    names: tuple[str, ...]
    hue: RGB

    def colours(self) -> list[RGB]:
        return [self.hue] + [lighter(self.hue)] * (len(self.columns) - 1)

    def widths(self) -> list[float]:
        return [TRUTH_WIDTH] + [ESTIMATE_WIDTH] * (len(self.columns) - 1)


@dataclass(frozen=True)
class Plot:
    """One time-series view: one quantity in one unit, named with the unit."""

    name: str
    origin: str
    channels: tuple[Channel, ...]


def _c(entity: str, hue: RGB, *lines: tuple[str, str]) -> Channel:
    """A channel from (column, legend name) pairs, its truth first."""
    return Channel(entity, tuple(c for c, _ in lines), tuple(n for _, n in lines), hue)


def _one(name: str, entity: str, hue: RGB, *lines: tuple[str, str]) -> Plot:
    """A plot of one channel (the plot's origin is the channel's entity)."""
    return Plot(name, entity, (_c(entity, hue, *lines),))


def _joint(j: str) -> str:
    return j.removeprefix("shoulder_").replace("_", " ")


def plots(n_obstacles: int, ts_s: float) -> tuple[Plot, ...]:
    """Every plot of the recording, in the blueprint's order (three rows of the grid). The names
    are short (at most 14 characters) so that the grid's narrow title bars show them whole.

    The paper's figures: the disturbances are Fig. 6, f_u and f_r Fig. 7, the obstacle velocities
    Fig. 8, the fins Fig. 10b.
    """
    pos = "plots/position"
    out = [
        Plot(
            "path error (m)",
            pos,
            (
                _c(f"{pos}/x_err", BLUE, ("x-x_ref", "x - x_ref")),
                _c(f"{pos}/y_err", ORANGE, ("y-y_ref", "y - y_ref")),
                _c(f"{pos}/cross_track", GREEN, ("cross_track", "cross-track e")),
            ),
        ),
        Plot(
            "heading (rad)",
            "plots/heading",
            (
                _c("plots/heading/psi", GREEN, ("psi", "psi"), ("psi_meas", "psi camera")),
                _c("plots/heading/psi_ref", GREY, ("psi_ref", "psi_ref")),
            ),
        ),
        _one("surge u (m/s)", "plots/velocity/u", BLUE, ("u", "u"), ("u_hat", "u ESO")),
        _one("sway v (m/s)", "plots/velocity/v", ORANGE, ("v", "v"), ("v_hat", "v ESO")),
        _one("yaw r (rad/s)", "plots/velocity/r", GREEN, ("r", "r"), ("r_hat", "r ESO")),
    ]
    for ch, hue, unit in (("u", BLUE, "N"), ("v", ORANGE, "N"), ("r", GREEN, "N m")):
        d = f"tau_d{ch}"
        out.append(
            _one(
                f"{d} ({unit})",
                f"plots/disturbance/{d}",
                hue,
                (d, d),
                (f"{d}_hat", f"{d} ESO"),
            )
        )
    out += [
        _one("f_u (N)", "plots/input/f_u", BLUE, ("f_u", "f_u")),
        _one("f_r (N m)", "plots/input/f_r", GREEN, ("f_r", "f_r")),
        Plot(
            "fins (Hz)",
            "plots/fins",
            (
                _c("plots/fins/left", PURPLE, ("fin_left_hz", "left fin")),
                _c("plots/fins/right", BROWN, ("fin_right_hz", "right fin")),
            ),
        ),
    ]
    if n_obstacles:
        clear = [
            _c(f"plots/clearance/obs{i}", OBSTACLE_HUES[i], (f"obs{i}_clearance", f"obstacle {i}"))
            for i in range(n_obstacles)
        ]
        clear.append(_c("plots/clearance/safety", GREY, ("=0", "safety (0 m)")))
        out.append(Plot("clearance (m)", "plots/clearance", tuple(clear)))
    for i in range(n_obstacles):
        o = f"plots/obstacle{i}"
        vx = _c(f"{o}/vx", BLUE, (f"obs{i}_vx", "vx"), (f"obs{i}_vx_est", "vx KF"))
        vy = _c(f"{o}/vy", ORANGE, (f"obs{i}_vy", "vy"), (f"obs{i}_vy_est", "vy KF"))
        out.append(Plot(f"obs {i} v (m/s)", o, (vx, vy)))
    ts_ms = f"{ts_s * 1000.0:g}"
    solve = _c("plots/nmpc/solve", CYAN, ("nmpc_ms", "solve time"))
    out.append(
        Plot(
            "NMPC (ms)",
            "plots/nmpc",
            (solve, _c("plots/nmpc/ts", GREY, (f"={ts_ms}", f"Ts ({ts_ms} ms)"))),
        )
    )
    # The arm in two plots of two joints each, so that each legend (measured, target) stays short.
    for name, origin, pair in (
        ("shoulder (rad)", "plots/arm", ARM_JOINTS[:2]),
        ("forearm (rad)", "plots/arm", ARM_JOINTS[2:]),
    ):
        joints = tuple(
            _c(
                f"plots/arm/{j}",
                hue,
                (f"arm_{j}", _joint(j)),
                (f"arm_{j}_target", f"{_joint(j)} target"),
            )
            for j, hue in zip(pair, (BLUE, ORANGE), strict=True)
        )
        out.append(Plot(name, origin, joints))
    out.append(
        _one(
            "gripper (m)",
            "plots/arm/gripper",
            BROWN,
            ("arm_gripper", "gripper"),
            ("arm_gripper_target", "target"),
        )
    )
    return tuple(out)


def series(n_obstacles: int, ts_s: float = 0.2) -> dict[str, tuple[str, ...]]:
    """Every plotted entity -> its columns, in order (see Channel)."""
    return {c.entity: c.columns for p in plots(n_obstacles, ts_s) for c in p.channels}


def _value(row: Mapping[str, float], column: str) -> float:
    if column.startswith("="):
        return float(column[1:])
    if "-" in column:
        a, b = column.split("-")
        return row[a] - row[b]
    return row[column]


def _circle(cx: float, cy: float, r: float, z: float) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, CIRCLE_SEGMENTS + 1)
    return np.column_stack((cx + r * np.cos(a), cy + r * np.sin(a), np.full_like(a, z)))


def _xyzw(q_wxyz: np.ndarray) -> rr.Quaternion:
    """MuJoCo's (w, x, y, z) quaternion as Rerun's."""
    return rr.Quaternion(xyzw=[q_wxyz[1], q_wxyz[2], q_wxyz[3], q_wxyz[0]])


def geom_archetype(model: mujoco.MjModel, g: int) -> Any | None:
    """A MuJoCo geom as a Rerun primitive in its body's frame (its colour from its material),
    or None for a type without a primitive (planes, height fields)."""
    mat = model.geom_matid[g]
    rgba = model.mat_rgba[mat] if mat >= 0 else model.geom_rgba[g]
    colour = [round(255 * float(c)) for c in rgba[:3]]
    pos, quat, size = model.geom_pos[g], model.geom_quat[g], model.geom_size[g]
    q = _xyzw(quat)
    rot = np.empty(9)
    mujoco.mju_quat2Mat(rot, quat)
    rot = rot.reshape(3, 3)
    t = model.geom_type[g]
    if t == mujoco.mjtGeom.mjGEOM_BOX:
        return rr.Boxes3D(
            centers=[pos], half_sizes=[size], quaternions=[q], colors=[colour], fill_mode="solid"
        )
    if t == mujoco.mjtGeom.mjGEOM_ELLIPSOID:
        return rr.Ellipsoids3D(
            centers=[pos], half_sizes=[size], quaternions=[q], colors=[colour], fill_mode="solid"
        )
    if t == mujoco.mjtGeom.mjGEOM_SPHERE:
        return rr.Ellipsoids3D(centers=[pos], radii=[size[0]], colors=[colour], fill_mode="solid")
    if t == mujoco.mjtGeom.mjGEOM_CYLINDER:
        return rr.Cylinders3D(
            centers=[pos],
            lengths=[2 * size[1]],
            radii=[size[0]],
            quaternions=[q],
            colors=[colour],
            fill_mode="solid",
        )
    if t == mujoco.mjtGeom.mjGEOM_CAPSULE:
        # Rerun's capsule runs from its origin along +z; MuJoCo's is centred on the geom.
        start = pos - rot[:, 2] * size[1]
        return rr.Capsules3D(
            translations=[start],
            lengths=[2 * size[1]],
            radii=[size[0]],
            quaternions=[q],
            colors=[colour],
            fill_mode="solid",
        )
    if t == mujoco.mjtGeom.mjGEOM_MESH:
        m = model.geom_dataid[g]
        v0, nv = model.mesh_vertadr[m], model.mesh_vertnum[m]
        f0, nf = model.mesh_faceadr[m], model.mesh_facenum[m]
        verts = model.mesh_vert[v0 : v0 + nv] @ rot.T + pos
        return rr.Mesh3D(
            vertex_positions=verts, triangle_indices=model.mesh_face[f0 : f0 + nf], albedo_factor=colour
        )
    return None


def _short(model: mujoco.MjModel, g: int) -> str:
    name = model.geom(g).name.removeprefix(VEHICLE_PREFIX).removesuffix("_geom")
    return name or f"geom{g}"


def legend_headroom(lo: float, hi: float, n_lines: int) -> tuple[float, float]:
    """A y range that shows [lo, hi] below a free band for a legend of n_lines entries.

    The band grows with the legend: in the default grid at 1920 x 1080 a plot's data area is
    about 190 px high and a legend line takes 22 px, so the data keeps the lower part and the
    legend (RightTop) sits above it.
    """
    span = hi - lo
    if not math.isfinite(span):
        return (-1.0, 1.0)
    if span < 1e-9:  # a constant: centre it
        span = max(abs(hi), 1.0) * 0.1
        lo, hi = lo - span / 2, hi + span / 2
    band = min(0.7, (22.0 * n_lines + 16.0) / 190.0)  # a legend line: 22 px of a 190 px plot
    return (lo - 0.04 * span, hi + span * band / (1.0 - band))


def blueprint(
    sc: Scenario,
    t_end_s: float | None = None,
    y_ranges: Mapping[str, tuple[float, float]] | None = None,
    eye: tuple[tuple[float, float, float], tuple[float, float, float]] | None = None,
) -> rrb.Blueprint:
    """The layout a reviewer reads at a glance: the 3D scene above the overhead camera on the
    left, a grid of every plot on the right, the time panel open and the side panels closed.

    Args:
        sc: the scenario (how many obstacles, Ts).
        t_end_s: the run's end (s): every plot's time axis spans [0, t_end_s], whatever the
            cursor does. Default the scenario's duration.
        y_ranges: per plot name, the y range (legend room included); default auto.
        eye: (position, look target) of the 3D view's camera, world frame (m).
    """
    t_end = sc.scenario.duration_s if t_end_s is None else t_end_s
    whole_run = rrb.TimeAxis(
        view_range=rrb.TimeRange(
            start=rrb.TimeRangeBoundary.absolute(seconds=0.0),
            end=rrb.TimeRangeBoundary.absolute(seconds=float(t_end)),
        )
    )
    views = []
    for p in plots(len(sc.obstacles), sc.controller.ts_s):
        rng = (y_ranges or {}).get(p.name)
        views.append(
            rrb.TimeSeriesView(
                origin=p.origin,
                contents=[c.entity for c in p.channels],
                name=p.name,
                axis_x=whole_run,
                axis_y=rrb.ScalarAxis(range=rng) if rng is not None else None,
                plot_legend=rrb.PlotLegend(corner="RightTop", visible=True),
            )
        )
    eye_controls = None
    if eye is not None:
        eye_controls = rrb.EyeControls3D(
            kind="Orbital", position=eye[0], look_target=eye[1], eye_up=(0, 0, 1)
        )
    scene = rrb.Spatial3DView(
        origin="world", name="scene (true poses; NMPC plan, tracks, sonar)", eye_controls=eye_controls
    )
    side = rrb.Tabs(
        rrb.Spatial2DView(origin="camera", name="overhead camera"),
        rrb.TextDocumentView(origin="docs/summary", name="summary.json"),
        rrb.TextDocumentView(origin="docs/scenario", name="scenario"),
        rrb.TextDocumentView(origin="docs/overrides", name="overrides"),
        active_tab=0,
    )
    return rrb.Blueprint(
        rrb.Horizontal(
            rrb.Vertical(scene, side, row_shares=[3, 2]),
            rrb.Grid(*views, grid_columns=math.ceil(len(views) / 3), name="plots"),
            column_shares=[9, 16],
        ),
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        rrb.TimePanel(state="expanded", timeline=TIMELINE),
        auto_layout=False,
        auto_views=False,
    )


def default_eye(model: mujoco.MjModel) -> tuple[tuple[float, float, float], tuple[float, float, float]]:
    """A camera on the pool from behind its south wall, looking down at about 50 degrees: the
    whole floor fills the view, no sky (m, world frame)."""
    floor = model.geom("floor")
    cx, cy, cz = (float(v) for v in floor.pos)
    hx, hy = float(floor.size[0]), float(floor.size[1])
    return (cx, cy - 1.35 * hy, cz + 1.45 * max(hx, hy)), (cx, cy + 0.1 * hy, cz)


class Recorder:
    """Writes one run to Rerun. Create it, ``start`` it with the loop, feed it, ``close`` it.

    Args:
        sc: the scenario (pool, obstacles, recording settings).
        path: the .rrd file to write, or None.
        connect: a viewer's gRPC URL to stream to, "" for Rerun's default address, or None.
        seed: the run's seed (the recording's name); default the scenario's.
        scenario_text: the scenario file's TOML, carried in the recording (``docs/scenario``).
        overrides: the ``--set`` / study overrides applied to it (``docs/overrides``).
    """

    def __init__(
        self,
        sc: Scenario,
        path: Path | None = None,
        connect: str | None = None,
        *,
        seed: int | None = None,
        scenario_text: str | None = None,
        overrides: Mapping[str, Any] | None = None,
    ) -> None:
        if path is None and connect is None:
            raise ValueError("Recorder needs a file, a viewer to connect to, or both")
        self.sc = sc
        self.seed = sc.scenario.seed if seed is None else seed
        self.name = f"{sc.scenario.name} seed {self.seed}"
        self.rec = rr.RecordingStream(
            APPLICATION_ID, batcher_config=LIVE_BATCHING if connect is not None else FILE_BATCHING
        )
        self._path = path
        self._stream: rr.BinaryStream | None = None
        if connect is None:
            # A file alone is kept in memory (about 2 MB a run) and written whole at close, by
            # write_atomic: a full disk is then an OSError naming the file, where Rerun's own file
            # writer could leave the stream's disconnect waiting on it for ever (Rerun 0.47).
            self._stream = self.rec.binary_stream()
        else:
            sinks: list = [rr.FileSink(str(path))] if path is not None else []
            sinks.append(rr.GrpcSink(connect or DEFAULT_VIEWER_URL))
            # A live viewer gets a layout at once; the final one (fitted to the data) at close.
            self.rec.set_sinks(*sinks, default_blueprint=blueprint(sc))
        self.rec.send_recording_name(self.name)
        ov = {k: str(v) for k, v in (overrides or {}).items()}
        self.rec.send_property(
            "run",
            rr.AnyValues(
                scenario=sc.scenario.name,
                seed=int(self.seed),
                scenario_file=sc.source,
                overrides=json.dumps(ov, sort_keys=True),
            ),
        )
        if scenario_text is not None:
            self.rec.log(
                "docs/scenario",
                rr.TextDocument(
                    f"# {sc.source}\n\n```toml\n{scenario_text}\n```", media_type="text/markdown"
                ),
                static=True,
            )
        lines = "\n".join(f"- `{k} = {v}`" for k, v in sorted(ov.items())) or "none"
        self.rec.log(
            "docs/overrides",
            rr.TextDocument(f"# Overrides on {sc.source}\n\n{lines}", media_type="text/markdown"),
            static=True,
        )
        self.frame_period_s = (
            1.0 / sc.recording.camera_rate_hz if sc.recording.camera_rate_hz > 0 else math.inf
        )
        self._next_frame_t = 0.0
        self._renderer: mujoco.Renderer | None = None
        self._returns: list[np.ndarray] = []
        self._beam: np.ndarray | None = None
        self._plots = plots(len(sc.obstacles), sc.controller.ts_s)
        # Per plot name: the running [min, max] of what it shows (the final y ranges).
        self._extent = {p.name: [math.inf, -math.inf] for p in self._plots}
        self._t_last = 0.0
        self._track: list[tuple[float, float]] = []  # the true track's points (m, world)
        self._track_tip = (0.0, 0.0)  # where the vehicle was at the last cycle (m, world)
        self._next_track_t = 0.0
        self._eye: tuple | None = None
        self._closed = False
        self.frames = 0
        self.rows = 0

    # ------------------------------------------------------------------ static scene

    def start(self, model: mujoco.MjModel, path_xy: np.ndarray, vehicle_z: float) -> None:
        """Log what never changes: frames, the pool, the reference path, the vehicle's geoms,
        the series' styles."""
        rec = self.rec
        self._model = model
        self._vehicle_z = vehicle_z
        self._data = mujoco.MjData(model)
        self._eye = default_eye(model)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        floor = model.geom("floor")
        rec.log(
            "world/pool/floor",
            rr.Boxes3D(
                centers=[floor.pos], half_sizes=[floor.size], colors=[(170, 200, 215)], fill_mode="solid"
            ),
            static=True,
        )
        walls = [model.geom(w) for w in WALL_NAMES]
        rec.log(
            "world/pool/walls",
            rr.Boxes3D(
                centers=[w.pos for w in walls],
                half_sizes=[w.size for w in walls],
                colors=[(120, 140, 150, 60)],
                fill_mode="transparentfillmajorwireframe",
                radii=[0.01],
            ),
            static=True,
        )
        rec.log(
            "world/path",
            rr.LineStrips3D(
                [np.column_stack((path_xy, np.full(len(path_xy), vehicle_z)))],
                colors=[(30, 160, 60)],
                radii=[0.025],
            ),
            static=True,
        )
        # The vehicle as the compiled MJCF draws it: the hull body's visual geoms under
        # world/vehicle, each manipulator body under world/arm/<body>.
        self._hull_id = model.body(VEHICLE_PREFIX + "hull").id
        self._arm_ids = [model.body(VEHICLE_PREFIX + b).id for b in ARM_BODIES]
        parent = {self._hull_id: "world/vehicle"}
        parent.update({b: f"world/arm/{n}" for b, n in zip(self._arm_ids, ARM_BODIES, strict=True)})
        for g in range(model.ngeom):
            body = int(model.geom_bodyid[g])
            if body not in parent or model.geom_group[g] != VISUAL_GROUP:
                continue
            arch = geom_archetype(model, g)
            if arch is not None:
                rec.log(f"{parent[body]}/{_short(model, g)}", arch, static=True)
        for p in self._plots:
            for c in p.channels:
                rec.log(
                    c.entity,
                    rr.SeriesLines(names=list(c.names), colors=c.colours(), widths=c.widths()),
                    static=True,
                )
        self._arm_act = [model.actuator(VEHICLE_PREFIX + a).id for a in ARM_ACTUATORS]

    # ------------------------------------------------------------------ per cycle

    def ping(
        self,
        ping_angle_rad: float,
        ranges_m: np.ndarray,
        pose: tuple[float, float, float],
        offset: tuple[float, float],
    ) -> None:
        """One sonar ping placed with the believed pose: kept until the next control cycle."""
        x, y, psi = pose
        c, s = math.cos(psi), math.sin(psi)
        ox, oy = x + c * offset[0] - s * offset[1], y + s * offset[0] + c * offset[1]
        a = psi + ping_angle_rad
        z = self._vehicle_z
        reach = self.sc.sensors.sonar.max_range_m
        self._beam = np.array([[ox, oy, z], [ox + reach * math.cos(a), oy + reach * math.sin(a), z]])
        if len(ranges_m):
            r = np.asarray(ranges_m)
            self._returns.append(
                np.column_stack((ox + r * math.cos(a), oy + r * math.sin(a), np.full(len(r), z)))
            )

    def control(
        self,
        row: dict[str, float],
        data: mujoco.MjData,
        x_pred: np.ndarray | None,
        obstacles_pred: np.ndarray,
        obstacle_radii: tuple[float, ...],
    ) -> None:
        """One control cycle: the scene and every plot at ``row["t"]`` (the time series row)."""
        rec = self.rec
        t = float(row["t"])
        rec.set_time(TIMELINE, duration=t)
        self._t_last = t
        z = self._vehicle_z
        now = current_kinematics(self._model, data, self._data)
        rec.log(
            "world/vehicle",
            rr.Transform3D(translation=now.xpos[self._hull_id], quaternion=_xyzw(now.xquat[self._hull_id])),
        )
        for b, name in zip(self._arm_ids, ARM_BODIES, strict=True):
            rec.log(
                f"world/arm/{name}", rr.Transform3D(translation=now.xpos[b], quaternion=_xyzw(now.xquat[b]))
            )
        self._track_point(float(now.xpos[self._hull_id][0]), float(now.xpos[self._hull_id][1]), t)
        if math.isfinite(row["x_meas"]):
            rec.log(
                "world/measured_pose",
                rr.Arrows3D(
                    origins=[[row["x_meas"], row["y_meas"], z + 0.45]],
                    vectors=[[0.8 * math.cos(row["psi_meas"]), 0.8 * math.sin(row["psi_meas"]), 0.0]],
                    colors=[(20, 120, 230)],
                    radii=[0.03],
                ),
            )
        n_obs = len(obstacle_radii)
        if n_obs:
            truth = np.array([[row[f"obs{i}_x"], row[f"obs{i}_y"], z] for i in range(n_obs)])
            rec.log(
                "world/obstacles/truth",
                rr.Ellipsoids3D(
                    centers=truth,
                    radii=list(obstacle_radii),
                    colors=[OBSTACLE_HUES[i] for i in range(n_obs)],
                    fill_mode="solid",
                ),
            )
            est = [(row[f"obs{i}_x_est"], row[f"obs{i}_y_est"], row[f"obs{i}_r_th"]) for i in range(n_obs)]
            seen = [e for e in est if math.isfinite(e[0])]
            rec.log(
                "world/obstacles/estimate",
                rr.Points3D([[e[0], e[1], z] for e in seen], radii=[0.08], colors=[ORANGE]),
            )
            rec.log(
                "world/obstacles/r_th",
                rr.LineStrips3D([_circle(e[0], e[1], e[2], z) for e in seen], colors=[ORANGE], radii=[0.03]),
            )
        if x_pred is not None:
            rec.log(
                "world/nmpc/prediction",
                rr.LineStrips3D(
                    [np.column_stack((x_pred[:, :2], np.full(len(x_pred), z + 0.05)))],
                    colors=[(120, 40, 200)],
                    radii=[0.04],
                ),
            )
        rec.log(
            "world/nmpc/obstacles",
            rr.LineStrips3D(
                [np.column_stack((p[:, :2], np.full(len(p), z))) for p in obstacles_pred],
                colors=[(200, 120, 200)],
                radii=[0.03],
            ),
        )
        if self._beam is not None:
            rec.log("world/sonar/beam", rr.LineStrips3D([self._beam], colors=[CYAN], radii=[0.015]))
            pts = np.vstack(self._returns) if self._returns else np.zeros((0, 3))
            rec.log("world/sonar/returns", rr.Points3D(pts, radii=[0.06], colors=[(0, 150, 160)]))
            self._returns = []
        vals = dict(row)
        for j, act in zip(ARM_ACTUATORS, self._arm_act, strict=True):
            vals[f"arm_{j}_target"] = float(data.ctrl[act])  # the servo's target, not a CSV column
        for p in self._plots:
            ext = self._extent[p.name]
            for c in p.channels:
                v = [_value(vals, col) for col in c.columns]
                rec.log(c.entity, rr.Scalars(v))
                fin = [x for x in v if math.isfinite(x)]
                if fin:
                    ext[0], ext[1] = min(ext[0], *fin), max(ext[1], *fin)
        self.rows += 1

    def _track_point(self, x: float, y: float, t: float) -> None:
        """The vehicle at (x, y) (m) at t (s): a new point of the track once it has moved
        TRACK_STEP_M, and the track so far logged every TRACK_PERIOD_S."""
        last = self._track[-1] if self._track else None
        if last is None or math.hypot(x - last[0], y - last[1]) >= TRACK_STEP_M:
            self._track.append((x, y))
        self._track_tip = (x, y)
        if t >= self._next_track_t - 1e-9:
            self._log_track()
            self._next_track_t += TRACK_PERIOD_S

    def _log_track(self) -> None:
        """The track so far, up to where the vehicle is now."""
        points = self._track if self._track[-1] == self._track_tip else [*self._track, self._track_tip]
        xy = np.asarray(points, dtype=float).reshape(-1, 2)
        z = np.full(len(xy), self._vehicle_z + 0.02)
        self.rec.log("world/track", rr.LineStrips3D([np.column_stack((xy, z))], colors=[BLUE], radii=[0.02]))

    @property
    def next_frame_s(self) -> float:
        """When the next camera frame is to be recorded (s)."""
        return self._next_frame_t

    def frame_due(self, t: float) -> bool:
        """True when a camera frame should be recorded at t (s)."""
        return t + 1e-9 >= self._next_frame_t

    def frame(self, t: float, data: mujoco.MjData) -> None:
        """Render the overhead camera (the recording's own, noise-free) and log it as JPEG."""
        rc = self.sc.recording
        if self._renderer is None:
            w = rc.camera_width
            h = round(w * 3 / 4)
            self._renderer = mujoco.Renderer(self._model, h, w)
        overhead_scene(self._renderer, self._model, data, self._data)
        rgb = self._renderer.render()
        ok, jpeg = cv2.imencode(".jpg", rgb[:, :, ::-1], [cv2.IMWRITE_JPEG_QUALITY, rc.jpeg_quality])
        if not ok:
            raise RuntimeError("JPEG encoding of a camera frame failed")
        self.rec.set_time(TIMELINE, duration=float(t))
        self.rec.log("camera/image", rr.EncodedImage(contents=jpeg.tobytes(), media_type="image/jpeg"))
        self.frames += 1
        self._next_frame_t += self.frame_period_s

    def final_blueprint(self) -> rrb.Blueprint:
        """The layout fitted to what was recorded: the whole run on every time axis, each y axis
        over its data with room above for the legend."""
        ranges = {}
        for p in self._plots:
            lo, hi = self._extent[p.name]
            if lo <= hi:
                ranges[p.name] = legend_headroom(lo, hi, sum(len(c.columns) for c in p.channels))
        return blueprint(self.sc, max(self._t_last, 1e-3), ranges, self._eye)

    def close(self, summary: Mapping[str, Any] | None = None) -> None:
        """Carry the summary (if given) and the final layout, flush, release the sinks and the
        renderer, and write the file (a file alone: whole, atomically). Closing twice does
        nothing.

        Raises:
            RuntimeError: the data could not be delivered within FLUSH_TIMEOUT_S (a viewer that
                went away mid-run); the file sink, if any, is complete regardless.
            OSError: the file could not be written (a full disk, say); nothing is left under its
                name.
        """
        if self._closed:
            return
        self._closed = True
        data: bytes | None = None  # a file alone: the whole recording, read from memory
        try:
            if self._track:  # the whole track at the last cycle: the end's time cursor shows it all
                self.rec.set_time(TIMELINE, duration=self._t_last)
                self._log_track()
            if summary is not None:
                text = json.dumps(summary, indent=1, default=str)
                self.rec.log(
                    "docs/summary",
                    rr.TextDocument(f"# summary.json\n\n```json\n{text}\n```", media_type="text/markdown"),
                    static=True,
                )
                flat = {k: v for k, v in summary.items() if isinstance(v, (bool, int, float, str))}
                self.rec.send_property("summary", rr.AnyValues(**flat))
            self.rec.send_blueprint(self.final_blueprint(), make_active=True, make_default=True)
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
            if self._stream is not None:  # before the disconnect, which ends the stream
                data = self._stream.read(flush=True, flush_timeout_sec=FLUSH_TIMEOUT_S) or b""
        finally:
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None
            self.rec.disconnect()
            # Rerun keeps every recording stream alive until such a sweep (rerun-io/rerun#2116):
            # without it a worker that records run after run keeps 4 threads and 4 MB a run.
            del self.rec
            import rerun_bindings

            rerun_bindings.flush_and_cleanup_orphaned_recordings()
            self._stream = None
        if data is not None and self._path is not None:
            write_atomic(Path(self._path), data)


def rerun_cli() -> str | None:
    """The ``rerun`` command rerun-sdk installed beside this interpreter, else the one on PATH,
    else None (``make test`` does not put the virtual environment's bin directory on PATH)."""
    beside = Path(sys.executable).parent / "rerun"
    return str(beside) if beside.exists() else shutil.which("rerun")


def chunk_count(path: Path) -> int:
    """The chunks of a .rrd file's recording (its blueprint aside), read with Rerun's own reader."""
    from rerun.chunk import RrdReader

    reader = RrdReader(str(path))
    return sum(1 for _ in reader.stream(store=reader.recordings()[0]).to_chunks())


def viewer_address(url: str) -> tuple[str, int, bool]:
    """(host, port, tls) of a Rerun viewer's gRPC URL such as rerun+http://127.0.0.1:9876/relay.

    The schemes are Rerun's: ``rerun+http`` (cleartext), ``rerun+https`` and ``rerun`` (TLS); the
    path is the message relay's, ``/relay`` or ``/proxy`` (what ``rr.GrpcSink`` accepts; a plain
    ``rerun`` 0.47 prints the first, earlier versions the second), a trailing slash allowed.

    Raises:
        ValueError: not such a URL with a host and a port; the message names --connect and url.
    """
    from urllib.parse import urlsplit

    bad = f"--connect {url}: expected a Rerun gRPC URL like rerun+http://127.0.0.1:9876/proxy"
    try:
        parts = urlsplit(url)
        host, port = parts.hostname, parts.port  # .port raises ValueError on a bad or out-of-range port
    except ValueError:
        raise ValueError(bad) from None
    relay = parts.path.rstrip("/") in ("/relay", "/proxy")  # rerun 0.47's name, and the one before
    if parts.scheme not in VIEWER_SCHEMES or not host or not port or not relay:
        raise ValueError(bad)
    return host, port, VIEWER_SCHEMES[parts.scheme]


def check_viewer(url: str, timeout_s: float = VIEWER_CHECK_TIMEOUT_S) -> None:
    """Fail early, before a run starts, unless a Rerun viewer answers at url within timeout_s.

    "Answers" means: it accepts the connection, speaks HTTP/2 (gRPC's transport) and serves an
    empty call of the message proxy's WriteMessages (what ``rr.GrpcSink`` streams with) with
    ``grpc-status 0`` (see twin/io/grpc_probe.py). Anything else that listens there (a web server, a
    silent socket, another gRPC service) would otherwise pass a TCP check and leave the run
    waiting at the final flush.

    Raises:
        ValueError: a malformed URL, nothing listening there, or something listening that does
            not answer as a Rerun viewer; one line naming --connect and url.
    """
    from twin.io.grpc_probe import NoAnswer, WrongAnswer, grpc_call

    host, port, tls = viewer_address(url)
    what = "something listens there but does not answer as a Rerun viewer (gRPC over HTTP/2)"
    try:
        grpc_call(host, port, WRITE_MESSAGES, timeout_s, tls=tls)
    except NoAnswer:
        raise ValueError(f"--connect {url}: {what} within {timeout_s:g} s") from None
    except WrongAnswer as exc:
        raise ValueError(f"--connect {url}: {what}: {exc}") from None
    except OSError:
        raise ValueError(
            f"--connect {url}: no Rerun viewer is listening there (start one with `rerun`)"
        ) from None
