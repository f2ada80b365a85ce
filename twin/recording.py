"""Rerun recordings of a run: the 3D scene, the camera, and the paper's plots on one timeline.

One explicit ``rr.RecordingStream`` per run, written to ``DIR/recording.rrd`` and/or streamed to
a viewer (``--connect``). Time is the ``sim_time`` timeline (a duration, s of simulated time).

Entities:

- ``world/pool/*``, ``world/path`` (static): floor, walls, the reference path;
- ``world/vehicle`` (Transform3D per control cycle) with the static hull shape under it, and
  ``world/arm`` (the manipulator's links, world frame);
- ``world/obstacles/truth|estimate|r_th``: true obstacles (their physical radius), Kalman
  estimates, and the robust radius r_th as circles;
- ``world/nmpc/prediction`` and ``world/nmpc/obstacles``: the NMPC's predicted trajectory over
  the horizon and the obstacles' predicted positions;
- ``world/sonar/beam|returns``: the last ping's beam and the echoes of the last cycle's pings;
- ``world/measured_pose``: the camera's pose measurement (an arrow along the measured heading);
- ``camera/image``: overhead frames as JPEG at ``[recording] camera_rate_hz``;
- ``plots/...``: x, y, psi against the reference; u, v, r against the ESO; each tau_d against its
  estimate (paper Fig. 6); f_u, f_r (Fig. 7); fin frequencies (Fig. 10b); KF obstacle velocity
  against the truth (Fig. 8); clearance per obstacle; NMPC solve time; ``plots/arm/<joint>``:
  each manipulator joint's measured position against its servo target (rad; gripper m).

A default blueprint puts the 3D scene large on the left, the camera and the plots beside it.
"""

from __future__ import annotations

import math
from pathlib import Path

import cv2
import mujoco
import numpy as np
import rerun as rr
import rerun.blueprint as rrb

from sensors.camera import current_kinematics, overhead_scene
from twin.scenario import Scenario
from twin.world import ARM_ACTUATORS, VEHICLE_PREFIX, WALL_NAMES

APPLICATION_ID = "ubvms_twin"
DEFAULT_VIEWER_URL = "rerun+http://127.0.0.1:9876/proxy"  # where a plain `rerun` listens
FLUSH_TIMEOUT_S = 30.0
VIEWER_CHECK_TIMEOUT_S = 3.0  # check_viewer: how long a viewer has to answer before a run starts
VIEWER_SCHEMES = {"rerun+http": False, "rerun+https": True, "rerun": True}  # scheme -> TLS
# The gRPC method rr.GrpcSink streams a recording with (Rerun's message proxy).
WRITE_MESSAGES = "/rerun.sdk_comms.v1alpha1.MessageProxyService/WriteMessages"
TIMELINE = "sim_time"
ARM_BODIES = ("arm_base", "upper_arm", "forearm", "wrist")
CIRCLE_SEGMENTS = 48

# Time series: entity -> the timeseries columns it plots, in order (the loop's column names).
SERIES = {
    "plots/pose/x": ("x", "x_ref"),
    "plots/pose/y": ("y", "y_ref"),
    "plots/pose/psi": ("psi", "psi_ref"),
    "plots/pose/cross_track": ("cross_track",),
    "plots/velocity/u": ("u", "u_hat"),
    "plots/velocity/v": ("v", "v_hat"),
    "plots/velocity/r": ("r", "r_hat"),
    "plots/disturbance/tau_du": ("tau_du", "tau_du_hat"),
    "plots/disturbance/tau_dv": ("tau_dv", "tau_dv_hat"),
    "plots/disturbance/tau_dr": ("tau_dr", "tau_dr_hat"),
    "plots/input/f_u": ("f_u",),
    "plots/input/f_r": ("f_r",),
    "plots/fins": ("fin_left_hz", "fin_right_hz"),
    "plots/nmpc_ms": ("nmpc_ms",),
}
# The manipulator: entity -> the timeseries column of the joint's measured position; its plot
# also carries the servo's target (the commanded ctrl, not a timeseries column).
ARM_SERIES = {f"plots/arm/{j}": f"arm_{j}" for j in ARM_ACTUATORS}
TRUTH_COLOUR = (40, 40, 40)
ESTIMATE_COLOUR = (230, 90, 20)


def obstacle_series(i: int) -> dict[str, tuple[str, ...]]:
    """The per-obstacle plots: KF velocity against the truth (Fig. 8) and the clearance."""
    return {
        f"plots/obstacle{i}/vx": (f"obs{i}_vx", f"obs{i}_vx_est"),
        f"plots/obstacle{i}/vy": (f"obs{i}_vy", f"obs{i}_vy_est"),
        f"plots/clearance/obs{i}": (f"obs{i}_clearance",),
    }


def _circle(cx: float, cy: float, r: float, z: float) -> np.ndarray:
    a = np.linspace(0.0, 2.0 * math.pi, CIRCLE_SEGMENTS + 1)
    return np.column_stack((cx + r * np.cos(a), cy + r * np.sin(a), np.full_like(a, z)))


class Recorder:
    """Writes one run to Rerun. Create it, ``start`` it with the loop, feed it, ``close`` it.

    Args:
        sc: the scenario (pool, obstacles, recording settings).
        path: the .rrd file to write, or None.
        connect: a viewer's gRPC URL to stream to, "" for Rerun's default address, or None.
    """

    def __init__(self, sc: Scenario, path: Path | None = None, connect: str | None = None) -> None:
        if path is None and connect is None:
            raise ValueError("Recorder needs a file, a viewer to connect to, or both")
        self.sc = sc
        self.rec = rr.RecordingStream(APPLICATION_ID)
        sinks: list = []
        if path is not None:
            sinks.append(rr.FileSink(str(path)))
        if connect is not None:
            sinks.append(rr.GrpcSink(connect or DEFAULT_VIEWER_URL))
        self.rec.set_sinks(*sinks, default_blueprint=self.blueprint())
        self.frame_period_s = (
            1.0 / sc.recording.camera_rate_hz if sc.recording.camera_rate_hz > 0 else math.inf
        )
        self._next_frame_t = 0.0
        self._renderer: mujoco.Renderer | None = None
        self._returns: list[np.ndarray] = []
        self._beam: np.ndarray | None = None
        self.frames = 0
        self.rows = 0

    # ------------------------------------------------------------------ layout

    def blueprint(self) -> rrb.Blueprint:
        """The 3D scene large; the camera and the plots beside it."""
        n_obs = len(self.sc.obstacles)
        plots = [
            rrb.TimeSeriesView(origin="plots/pose", name="pose vs reference"),
            rrb.TimeSeriesView(origin="plots/velocity", name="velocity vs ESO"),
            rrb.TimeSeriesView(origin="plots/disturbance", name="disturbance vs ESO (Fig. 6)"),
            rrb.TimeSeriesView(origin="plots/input", name="f_u, f_r (Fig. 7)"),
            rrb.TimeSeriesView(origin="plots/fins", name="fin frequencies (Fig. 10b)"),
        ]
        plots += [
            rrb.TimeSeriesView(origin=f"plots/obstacle{i}", name=f"obstacle {i} velocity (Fig. 8)")
            for i in range(n_obs)
        ]
        if n_obs:
            plots.append(rrb.TimeSeriesView(origin="plots/clearance", name="clearance"))
        plots.append(rrb.TimeSeriesView(origin="plots/arm", name="arm joints vs targets"))
        plots.append(rrb.TimeSeriesView(origin="plots/nmpc_ms", name="NMPC solve time (ms)"))
        return rrb.Blueprint(
            rrb.Horizontal(
                rrb.Spatial3DView(origin="world", name="scene"),
                rrb.Vertical(
                    rrb.Spatial2DView(origin="camera", name="overhead camera"),
                    rrb.Tabs(*plots),
                    row_shares=[1, 1],
                ),
                column_shares=[3, 2],
            ),
            collapse_panels=True,
        )

    # ------------------------------------------------------------------ static scene

    def start(self, model: mujoco.MjModel, path_xy: np.ndarray, vehicle_z: float) -> None:
        """Log what never changes: frames, the pool, the reference path, series styles."""
        rec, sc = self.rec, self.sc
        self._model = model
        self._vehicle_z = vehicle_z
        self._data = mujoco.MjData(model)
        rec.log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        # The pool and the hull as the compiled model has them (twin/world.py sizes the pool).
        floor = model.geom("floor")
        rec.log(
            "world/pool/floor",
            rr.Boxes3D(centers=[floor.pos], half_sizes=[floor.size], colors=[(150, 190, 210)]),
            static=True,
        )
        walls = [model.geom(w) for w in WALL_NAMES]
        rec.log(
            "world/pool/walls",
            rr.Boxes3D(
                centers=[w.pos for w in walls], half_sizes=[w.size for w in walls], colors=[(200, 215, 220)]
            ),
            static=True,
        )
        self._arm_ids = [model.body(VEHICLE_PREFIX + b).id for b in ARM_BODIES]
        z = vehicle_z
        rec.log(
            "world/path",
            rr.LineStrips3D(
                [np.column_stack((path_xy, np.full(len(path_xy), z)))], colors=[(30, 160, 60)], radii=[0.01]
            ),
            static=True,
        )
        rec.log(
            "world/vehicle/hull",
            rr.Ellipsoids3D(
                half_sizes=[model.geom(VEHICLE_PREFIX + "hull").size],
                colors=[(237, 140, 31)],
                fill_mode="solid",
            ),
            static=True,
        )
        series = dict(SERIES)
        for i in range(len(sc.obstacles)):
            series.update(obstacle_series(i))
        for entity, cols in series.items():
            colours = [TRUTH_COLOUR, ESTIMATE_COLOUR][: len(cols)]
            rec.log(entity, rr.SeriesLines(names=list(cols), colors=colours), static=True)
        self._series = series
        self._arm_act = [model.actuator(VEHICLE_PREFIX + a).id for a in ARM_ACTUATORS]
        for entity, col in ARM_SERIES.items():
            rec.log(
                entity,
                rr.SeriesLines(names=[col, f"{col}_target"], colors=[TRUTH_COLOUR, ESTIMATE_COLOUR]),
                static=True,
            )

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
        self._beam = np.array(
            [
                [ox, oy, z],
                [
                    ox + self.sc.sensors.sonar.max_range_m * math.cos(a),
                    oy + self.sc.sensors.sonar.max_range_m * math.sin(a),
                    z,
                ],
            ]
        )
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
        rec.set_time(TIMELINE, duration=float(row["t"]))
        z = self._vehicle_z
        rec.log(
            "world/vehicle",
            rr.Transform3D(
                translation=[row["x"], row["y"], z],
                rotation=rr.RotationAxisAngle(axis=[0, 0, 1], radians=row["psi"]),
            ),
        )
        now = current_kinematics(self._model, data, self._data)
        links = now.xpos[self._arm_ids]
        rec.log("world/arm", rr.LineStrips3D([links], colors=[(160, 160, 170)], radii=[0.02]))
        if math.isfinite(row["x_meas"]):
            rec.log(
                "world/measured_pose",
                rr.Arrows3D(
                    origins=[[row["x_meas"], row["y_meas"], z + 0.35]],
                    vectors=[[0.4 * math.cos(row["psi_meas"]), 0.4 * math.sin(row["psi_meas"]), 0.0]],
                    colors=[(20, 120, 230)],
                ),
            )
        n_obs = len(obstacle_radii)
        if n_obs:
            truth = np.array([[row[f"obs{i}_x"], row[f"obs{i}_y"], z] for i in range(n_obs)])
            rec.log(
                "world/obstacles/truth",
                rr.Points3D(truth, radii=list(obstacle_radii), colors=[(210, 50, 50)]),
            )
            est = [(row[f"obs{i}_x_est"], row[f"obs{i}_y_est"], row[f"obs{i}_r_th"]) for i in range(n_obs)]
            seen = [e for e in est if math.isfinite(e[0])]
            rec.log(
                "world/obstacles/estimate",
                rr.Points3D([[e[0], e[1], z] for e in seen], radii=[0.05], colors=[ESTIMATE_COLOUR]),
            )
            rec.log(
                "world/obstacles/r_th",
                rr.LineStrips3D([_circle(e[0], e[1], e[2], z) for e in seen], colors=[ESTIMATE_COLOUR]),
            )
        if x_pred is not None:
            rec.log(
                "world/nmpc/prediction",
                rr.LineStrips3D(
                    [np.column_stack((x_pred[:, :2], np.full(len(x_pred), z)))], colors=[(120, 40, 200)]
                ),
            )
        rec.log(
            "world/nmpc/obstacles",
            rr.LineStrips3D(
                [np.column_stack((p[:, :2], np.full(len(p), z))) for p in obstacles_pred],
                colors=[(200, 120, 200)],
            ),
        )
        if self._beam is not None:
            rec.log("world/sonar/beam", rr.LineStrips3D([self._beam], colors=[(40, 200, 200)]))
            pts = np.vstack(self._returns) if self._returns else np.zeros((0, 3))
            rec.log("world/sonar/returns", rr.Points3D(pts, radii=[0.02], colors=[(40, 200, 200)]))
            self._returns = []
        for entity, cols in self._series.items():
            rec.log(entity, rr.Scalars([row[c] for c in cols]))
        for (entity, col), act in zip(ARM_SERIES.items(), self._arm_act, strict=True):
            rec.log(entity, rr.Scalars([row[col], float(data.ctrl[act])]))
        self.rows += 1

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

    def close(self) -> None:
        """Flush and release the sinks and the renderer.

        Raises:
            RuntimeError: the data could not be delivered within FLUSH_TIMEOUT_S (a viewer that
                went away mid-run); the file sink, if any, is complete regardless.
        """
        try:
            self.rec.flush(timeout_sec=FLUSH_TIMEOUT_S)
        finally:
            if self._renderer is not None:
                self._renderer.close()
                self._renderer = None
            self.rec.disconnect()


def viewer_address(url: str) -> tuple[str, int, bool]:
    """(host, port, tls) of a Rerun viewer's gRPC URL such as rerun+http://127.0.0.1:9876/proxy.

    The schemes are Rerun's: ``rerun+http`` (cleartext), ``rerun+https`` and ``rerun`` (TLS); the
    path is the message proxy's, ``/proxy`` (what ``rr.GrpcSink`` accepts).

    Raises:
        ValueError: not such a URL with a host and a port; the message names --connect and url.
    """
    from urllib.parse import urlsplit

    bad = f"--connect {url}: expected a Rerun gRPC URL like {DEFAULT_VIEWER_URL}"
    try:
        parts = urlsplit(url)
        host, port = parts.hostname, parts.port  # .port raises ValueError on a bad or out-of-range port
    except ValueError:
        raise ValueError(bad) from None
    if parts.scheme not in VIEWER_SCHEMES or not host or not port or parts.path.rstrip("/") != "/proxy":
        raise ValueError(bad)
    return host, port, VIEWER_SCHEMES[parts.scheme]


def check_viewer(url: str, timeout_s: float = VIEWER_CHECK_TIMEOUT_S) -> None:
    """Fail early, before a run starts, unless a Rerun viewer answers at url within timeout_s.

    "Answers" means: it accepts the connection, speaks HTTP/2 (gRPC's transport) and serves an
    empty call of the message proxy's WriteMessages (what ``rr.GrpcSink`` streams with) with
    ``grpc-status 0`` (see twin/grpc_probe.py). Anything else that listens there (a web server, a
    silent socket, another gRPC service) would otherwise pass a TCP check and leave the run
    waiting at the final flush.

    Raises:
        ValueError: a malformed URL, nothing listening there, or something listening that does
            not answer as a Rerun viewer; one line naming --connect and url.
    """
    from twin.grpc_probe import NoAnswer, WrongAnswer, grpc_call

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
