"""Mechanically scanning imaging sonar (Blue Robotics Ping360 / Tritech Micron class).

A single narrow fan beam (wide vertically, narrow horizontally) on a motorised head: every
ping measures the echoes along one bearing, then the head steps on. The head either sweeps a
sector centred on the bow back and forth (one sweep = one scan) or turns continuously (360 deg,
one turn = one scan).

:class:`ScanningSonar` casts each ping's beam as a bundle of MuJoCo rays against the pool walls,
floor and obstacles (geom groups 0 and 1 only: the vehicle's own geoms, the sites and the water
surface are no acoustic reflectors) and reports range bins that echoed, as the instrument does.
:class:`SonarDetector` turns a scan's echoes into obstacle positions using the pose the vehicle
believed at each ping and the known pool map.

Frames: world z up; head angle relative to the bow, counter-clockwise (to port) positive.
Units: m, s, rad unless a name says ``_deg``.
"""

from __future__ import annotations

import math
from collections import deque
from dataclasses import dataclass

import mujoco
import numpy as np

from sensors.sonar_params import SonarParams

# The geom groups an acoustic ray may hit: 0 = pool walls and obstacles, 1 = pool floor.
# 2/3 (the vehicle's visual/collision geoms) are excluded: the head sits inside the hull's
# collision box, so including them would make every ping echo at a few centimetres.
_ECHO_GROUPS = np.array([1, 1, 0, 0, 0, 0], dtype=np.uint8)
# Ping times are nominal multiples of the ping time, the caller's clock is a sum of physics
# steps: allow for its rounding so that a ping due at 0.2 s fires at t = 0.19999999999 s.
_TIME_EPS_S = 1e-9


@dataclass(frozen=True)
class Ping:
    """One ping's echoes."""

    t: float  # the ping's nominal time (s): exact multiples of ping_time_s from the start
    angle_rad: float  # head angle relative to the bow (rad), + = counter-clockwise (to port)
    ranges_m: np.ndarray  # ranges (bin centres, m) of the range bins that echoed, ascending
    strength: np.ndarray  # how many of the beam's rays returned in each of those bins (int)
    end_of_scan: bool  # True for the last ping of a scan (a sweep of the sector, or a full turn)


def _beam_directions(p: SonarParams) -> np.ndarray:
    """Unit ray directions in the head frame at head angle 0, shape (3, rays_h * rays_v).

    Rays sit at the centres of equal cells of the beam (midpoint rule), so the bundle samples
    the beam's footprint evenly and one ray points along the axis when the count is odd.
    """
    az = math.radians(p.beam_h_deg) * ((np.arange(p.rays_h) + 0.5) / p.rays_h - 0.5)
    el = math.radians(p.beam_v_deg) * ((np.arange(p.rays_v) + 0.5) / p.rays_v - 0.5)
    a, e = np.meshgrid(az, el, indexing="ij")
    a, e = a.ravel(), e.ravel()
    return np.stack([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])


class ScanningSonar:
    """A mechanically scanning sonar on a site of the vehicle.

    The head starts at the starboard sector edge (-sector/2; the stern for 360 deg) at t = 0
    and pings once per ``ping_time_s`` after stepping: ping k (k = 0, 1, ...) is due at
    t_k = (k + 1) * ping_time_s, at head position k + 1. A sector scan sweeps to port, then
    back; the edge angles are pinged once, as the last ping of a sweep. Every scan therefore
    has ``pings_per_scan`` pings and ends exactly every ``scan_period_s``.

    The world is read, never written: each ping recomputes the kinematics of the current
    ``data.qpos`` / mocap poses in a private MjData (mj_step leaves ``site_xpos`` one step
    behind ``qpos``), so the rays leave the site where it is now and meet the obstacles where
    they are now.

    Counters: ``pings``, ``scans`` (completed), ``returns`` (range bins that echoed, summed).

    ``hold_head`` (a stuck head, a fault): while True the head does not step; the pings go on
    at its angle and the scan under way completes that many pings later.
    """

    def __init__(
        self,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        params: SonarParams,
        rng: np.random.Generator,
        site: str = "ubvms/sonar",
    ) -> None:
        self.model = model
        self.data = data
        self.params = params
        self._rng = rng
        self._site = model.site(site).id
        self._scratch = mujoco.MjData(model)
        self._dirs_head = _beam_directions(params)  # (3, nray), head frame at angle 0
        self._nray = self._dirs_head.shape[1]
        self._ping_time = params.ping_time_s
        self._n = params.pings_per_scan
        self._step_rad = math.radians(params.step_deg)
        self._start_rad = -math.radians(params.sector_deg) / 2.0
        # The bundle in the site frame at each head position (0 .. n; a full turn uses 0 .. n-1):
        # the head angle's rotation about z, done once instead of at every ping.
        dh = self._dirs_head
        self._local = np.empty((self._n + 1, 3, self._nray))
        for pos in range(self._n + 1):
            c, s = math.cos(self._angle(pos)), math.sin(self._angle(pos))
            self._local[pos, 0] = c * dh[0] - s * dh[1]
            self._local[pos, 1] = s * dh[0] + c * dh[1]
            self._local[pos, 2] = dh[2]
        self._world = np.empty((3, self._nray))  # the bundle in the world, one ray per column
        self._vec = np.empty(3 * self._nray)  # ... and as mj_multiRay takes it, one ray per row
        self._vec_rows = self._vec.reshape(self._nray, 3)
        self._geomid = np.empty(self._nray, dtype=np.int32)
        self._dist = np.empty(self._nray)
        self.pings = 0
        self.scans = 0
        self.returns = 0
        self.hold_head = False
        self._held = 0  # pings fired with the head held (it steps once per other ping)

    def _angle(self, pos: int) -> float:
        return self._start_rad + pos * self._step_rad

    def _head_position(self, k: int) -> int:
        m = k + 1  # head position index: the head starts at position 0 and steps before pinging
        if self.params.full_circle:
            return m % self._n  # angles in [-pi, pi)
        phase = m % (2 * self._n)  # triangle wave: out to the port edge, back to starboard
        return phase if phase <= self._n else 2 * self._n - phase

    def head_angle(self, k: int) -> float:
        """Head angle (rad, relative to the bow, + to port) of ping k (0-based)."""
        return self._angle(self._head_position(k))

    @property
    def next_ping_time(self) -> float:
        """Nominal time (s) of the next ping."""
        return (self.pings + 1) * self._ping_time

    @property
    def next_ping_s(self) -> float:
        """The nominal time of the next ping (s)."""
        return (self.pings + 1) * self._ping_time

    def step(self, t: float) -> list[Ping]:
        """Fire the pings due by the simulated time ``t`` (s), normally zero or one.

        Called after every physics step. Each ping is cast from the sonar site's current world
        position, with directions from the hull's current true attitude plus the head angle,
        and stamped with its nominal time (the cast happens at the first call with
        t >= the nominal time, i.e. up to one physics step later).
        """
        out: list[Ping] = []
        while t >= (self.pings + 1) * self._ping_time - _TIME_EPS_S:
            if not out:
                self._refresh_kinematics()
            out.append(self._ping())
        return out

    def _refresh_kinematics(self) -> None:
        src, dst = self.data, self._scratch
        dst.qpos[:] = src.qpos
        dst.mocap_pos[:] = src.mocap_pos
        dst.mocap_quat[:] = src.mocap_quat
        mujoco.mj_kinematics(self.model, dst)

    def _ping(self) -> Ping:
        p = self.params
        if self.hold_head:
            self._held += 1
        k = self.pings - self._held  # the head's steps so far, less one
        pos = self._head_position(k) if k >= 0 else 0
        d = self._scratch
        # Head frame -> site frame (the head position's rotation, precomputed) -> world (site_xmat).
        np.matmul(d.site_xmat[self._site].reshape(3, 3), self._local[pos], out=self._world)
        self._vec_rows[:] = self._world.T
        mujoco.mj_multiRay(
            self.model,
            d,
            d.site_xpos[self._site],
            self._vec,
            _ECHO_GROUPS,
            1,  # static geoms too: the walls and the floor belong to the world body
            -1,
            self._geomid,
            self._dist,
            None,
            self._nray,
            p.range_m,
        )
        # Noise for every ray, hit or not, so that the random stream does not depend on the scene.
        z_frac, z_add = self._rng.standard_normal((2, self._nray)).tolist()
        # Range bins that echoed, counted over the few rays that hit (a Python loop over one beam's
        # rays costs less than a dozen numpy calls; the same float arithmetic, element by element).
        frac, std, rmax, bin_m = p.range_noise_frac, p.range_noise_std_m, p.range_m, p.bin_m
        counts: dict[int, int] = {}
        for dist, zf, za in zip(self._dist.tolist(), z_frac, z_add, strict=True):
            if dist >= 0.0:
                r = dist * (1.0 + frac * zf) + std * za
                if 0.0 <= r <= rmax:
                    b = int(r / bin_m)
                    counts[b] = counts.get(b, 0) + 1
        bins = sorted(counts)
        self.pings += 1
        end = not self.hold_head and (self.pings - self._held) % self._n == 0
        if end:
            self.scans += 1
        self.returns += len(bins)
        return Ping(
            t=self.pings * self._ping_time,
            angle_rad=self._angle(pos),
            ranges_m=(np.array(bins, dtype=np.intp) + 0.5) * bin_m,
            strength=np.array([counts[b] for b in bins], dtype=np.intp),
            end_of_scan=end,
        )


@dataclass(frozen=True)
class SonarDetection:
    """An obstacle seen in one scan."""

    x: float  # world position estimate of the obstacle centre (m)
    y: float
    t: float  # stamp: mean time of the pings that saw it (s)
    n_returns: int  # range bins that formed it
    radius_m: float  # estimated radius from the cluster's extent across the beam (m)


class SonarDetector:
    """Obstacles from a scan's echoes, with the pool map known.

    Echoes are placed in the world with the vehicle's believed pose at each ping; echoes
    near the known walls are dropped, the rest is clustered (single linkage) and each compact
    cluster becomes one obstacle. Ranges are slant ranges placed in the horizontal plane (the
    instrument cannot tell an echo's elevation); for an obstacle centred dz below the head at
    horizontal distance d this overestimates the distance by about dz^2 / (2 d).

    Counters: ``scans``, ``points`` (echo bins added), ``wall_points`` (of those, dropped as
    walls), ``detections``.
    """

    def __init__(
        self,
        pool_center_m: tuple[float, float],
        pool_size_m: tuple[float, float],
        sonar_offset_m: tuple[float, float] = (0.36, 0.0),
        wall_margin_m: float = 0.35,
        cluster_eps_m: float = 0.3,
        min_returns: int = 2,
        max_radius_m: float = 1.0,
        bin_m: float = SonarParams.bin_m,
        release_pings: int | None = None,
    ) -> None:
        """``sonar_offset_m``: the head in the body frame (x forward, y to port, m);
        ``bin_m``: the sonar's range bin (m), the smallest radius reported;
        ``release_pings``: None reports a scan's objects when the scan ends (``finish_scan``);
        a number lets ``release`` report each object as soon as that many pings have passed
        since the last one that echoed from it (the beam has left it)."""
        self.pool_center_m = (float(pool_center_m[0]), float(pool_center_m[1]))
        self.pool_size_m = (float(pool_size_m[0]), float(pool_size_m[1]))
        self.sonar_offset_m = (float(sonar_offset_m[0]), float(sonar_offset_m[1]))
        self.wall_margin_m = float(wall_margin_m)
        self.cluster_eps_m = float(cluster_eps_m)
        self.min_returns = int(min_returns)
        self.max_radius_m = float(max_radius_m)
        self.bin_m = float(bin_m)
        if release_pings is not None and release_pings < 1:
            raise ValueError(f"SonarDetector: release_pings = {release_pings}: must be >= 1")
        self.release_pings = release_pings
        # One row per echo bin: point x, y; head x, y; ping time; ping number.
        self._rows: list[np.ndarray] = []
        self._n_pings = 0
        self.scans = 0
        self.points = 0
        self.wall_points = 0
        self.detections = 0

    def add(self, ping: Ping, pose: tuple[float, float, float]) -> None:
        """Add a ping's echoes, placed with the vehicle pose (x m, y m, psi rad) believed at the
        ping's time (as a real system does: the vehicle's motion during a scan smears the scan
        only as much as that belief is wrong)."""
        self._n_pings += 1
        n = len(ping.ranges_m)
        if n == 0:
            return
        x, y, psi = (float(v) for v in pose)
        c, s = math.cos(psi), math.sin(psi)
        ox, oy = self.sonar_offset_m
        hx, hy = x + c * ox - s * oy, y + s * ox + c * oy
        b = psi + ping.angle_rad
        r = np.asarray(ping.ranges_m, dtype=float)
        rows = np.empty((n, 6))
        rows[:, 0] = hx + r * math.cos(b)
        rows[:, 1] = hy + r * math.sin(b)
        rows[:, 2] = hx
        rows[:, 3] = hy
        rows[:, 4] = ping.t
        rows[:, 5] = self._n_pings
        self._rows.append(rows)
        self.points += n

    def _drop_walls(self, rows: np.ndarray) -> np.ndarray:
        """The rows not within ``wall_margin_m`` of the pool walls (nor outside the pool); the
        others are counted in ``wall_points``."""
        (cx, cy), (lx, ly) = self.pool_center_m, self.pool_size_m
        m = self.wall_margin_m
        inside = (np.abs(rows[:, 0] - cx) < lx / 2 - m) & (np.abs(rows[:, 1] - cy) < ly / 2 - m)
        self.wall_points += int(len(rows) - np.count_nonzero(inside))
        return rows[inside]

    def release(self) -> list[SonarDetection]:
        """The objects the beam has passed (``release_pings`` pings with no echo from them since
        the last), reported now and taken out of the scan; [] when ``release_pings`` is None.
        An object the scan's end cuts (a full turn's seam, a sector's edge) is reported by
        ``finish_scan`` as before."""
        if self.release_pings is None or not self._rows:
            return []
        if self._rows[0][0, 5] > self._n_pings - self.release_pings:
            # Even the oldest pending echo is recent, so every cluster is still in the beam:
            # nothing to cluster yet (this runs at every ping).
            return []
        rows = self._drop_walls(np.concatenate(self._rows))
        if not len(rows):
            self._rows = []
            return []
        done, keep = [], np.ones(len(rows), dtype=bool)
        for idx in _single_linkage(rows[:, :2], self.cluster_eps_m):
            if rows[idx, 5].max() > self._n_pings - self.release_pings:
                continue  # the beam may still be on it
            keep[idx] = False
            if len(idx) >= self.min_returns:
                det = self._detection(rows[idx])
                if det is not None:
                    done.append(det)
        self._rows = [rows[keep]] if keep.any() else []
        self.detections += len(done)
        return done

    def finish_scan(self) -> list[SonarDetection]:
        """The scan's obstacles, one detection per cluster; clears the scan.

        Points within ``wall_margin_m`` of the pool walls (or outside the pool) are dropped;
        the rest are clustered by single linkage within ``cluster_eps_m``; clusters with fewer
        than ``min_returns`` points or an extent (largest point distance) over
        ``2 * max_radius_m`` are dropped. The echoes come from the obstacle's near surface, so
        the centre lies one radius behind the nearest echo along the line of sight; the radius
        is half the cluster's width across the line of sight, at least ``bin_m``.
        """
        self.scans += 1
        rows = self._drop_walls(np.concatenate(self._rows) if self._rows else np.empty((0, 6)))
        self._rows = []
        out = []
        for idx in _single_linkage(rows[:, :2], self.cluster_eps_m):
            if len(idx) < self.min_returns:
                continue
            det = self._detection(rows[idx])
            if det is not None:
                out.append(det)
        self.detections += len(out)
        return out

    def _detection(self, rows: np.ndarray) -> SonarDetection | None:
        pts, heads = rows[:, :2], rows[:, 2:4]
        diff = pts[:, None, :] - pts[None, :, :]
        if np.sqrt(np.max(np.einsum("ijk,ijk->ij", diff, diff))) > 2.0 * self.max_radius_m:
            return None  # a wall we do not know, the floor or several obstacles: not one obstacle
        head = heads.mean(axis=0)  # the viewpoint: the head moves a little during a scan
        los = pts.mean(axis=0) - head
        dist = math.hypot(los[0], los[1])
        if dist == 0.0:
            return None
        u = los / dist
        across = (pts - head) @ np.array([-u[1], u[0]])
        radius = max(0.5 * float(across.max() - across.min()), self.bin_m)
        near = float(np.min(np.hypot(pts[:, 0] - heads[:, 0], pts[:, 1] - heads[:, 1])))
        centre = head + (near + radius) * u
        return SonarDetection(
            x=float(centre[0]),
            y=float(centre[1]),
            t=float(np.mean(np.unique(rows[:, 4]))),
            n_returns=len(rows),
            radius_m=radius,
        )


def _single_linkage(pts: np.ndarray, eps: float) -> list[np.ndarray]:
    """Connected components of the graph linking points closer than ``eps`` (m); O(n^2) time,
    O(n) memory (a scan leaves at most a few hundred points once the walls are dropped)."""
    n = len(pts)
    label = np.full(n, -1, dtype=np.int64)
    clusters = []
    eps2 = eps * eps
    for seed in range(n):
        if label[seed] >= 0:
            continue
        label[seed] = len(clusters)
        members = [seed]
        queue = deque([seed])
        while queue:
            i = queue.popleft()
            d2 = np.sum((pts - pts[i]) ** 2, axis=1)
            new = np.flatnonzero((d2 <= eps2) & (label < 0))
            label[new] = label[seed]
            members.extend(new.tolist())
            queue.extend(new.tolist())
        clusters.append(np.array(sorted(members)))
    return clusters
