"""The scanning sonar (sensors/sonar.py) on the real MuJoCo world: ranges and bearings against
independent geometry, the scan clock, walls, obstacle detection, self-echoes, determinism."""

from __future__ import annotations

import copy
import math
import tomllib

import mujoco
import numpy as np
import pytest
from conftest import ROOT

import sensors.sonar as sonar_mod
from sensors.sonar import Ping, ScanningSonar, SonarDetector, SonarParams
from twin.physics.sim import Twin
from twin.scenario import scenario_from_dict

RAW = tomllib.loads((ROOT / "scenarios" / "paper_curve_1obs.toml").read_text(encoding="utf-8"))
# The sonar site in the hull frame (models/ubvms/ubvms.xml); the hull origin swims at half depth.
HEAD_OFFSET = (0.36, 0.0, 0.29)
RADIUS = 0.25
# The pool of paper_curve_1obs: x in [-3.5, 10.5], y in [-1.4, 11.6], 2 m deep.
CENTRE = (3.5, 5.1)
NOISELESS = {"range_noise_std_m": 0.0, "range_noise_frac": 0.0}
# Ranges and bearings against geometry: a fine ray grid (0.4 deg across, 1 deg vertically) makes
# the nearest ray pass within 0.5 deg of the nearest surface point, which moves its hit less
# than 2 mm at 3.5 m: what remains is the bin's quantisation (half a bin).
FINE = {"rays_h": 5, "rays_v": 25, **NOISELESS}
# The overhead camera's pose noise (scenarios' [sensors.camera]): the pose the detector believes.
CAMERA_STD = np.array([0.002, 0.002, 0.0035])


def make_twin(obstacles=(), state=(*CENTRE, 0.0)) -> Twin:
    """The paper pool with static spheres of radius RADIUS at ``obstacles`` (x, y), no disturbance."""
    raw = copy.deepcopy(RAW)
    raw["disturbance"]["enabled"] = False
    # The tests move obstacles by their mocap poses (move_obstacle): the Python reference path
    # keeps them there; the native obstacle plugin owns the positions in its state and writes
    # them back at every mj_forward.
    raw["physics"]["fluid"] = "python"
    raw["vehicle"]["initial_state"] = [*state, 0.0, 0.0, 0.0]
    raw["obstacles"] = [
        {
            "name": f"ob{i}",
            "shape": "sphere",
            "position_m": list(p),
            "radius_m": RADIUS,
            "safety_radius_m": 0.5,
            "velocity_mps": [0.0, 0.0],
            "noise_std_mps": 0.0,
            "activation_distance_m": math.inf,
        }
        for i, p in enumerate(obstacles)
    ]
    tw = Twin(scenario_from_dict(raw))
    tw.reset(0)
    return tw


def place(tw: Twin, x: float, y: float, psi: float) -> None:
    """Put the vehicle at rest at (x, y, psi) and recompute the kinematics."""
    m, d = tw.model, tw.data
    for j, v in zip(("x", "y", "yaw"), (x, y, psi), strict=True):
        d.qpos[m.joint("ubvms/" + j).qposadr[0]] = v
    d.qvel[:] = 0.0
    mujoco.mj_forward(m, d)


def move_obstacle(tw: Twin, i: int, x: float, y: float) -> None:
    tw.data.mocap_pos[tw.world.obstacle_mocap_ids[i], :2] = (x, y)
    mujoco.mj_forward(tw.model, tw.data)


def head_of(x: float, y: float, psi: float, depth: float = 2.0) -> np.ndarray:
    """The sonar head in the world from the pose and the model's offsets (not from MuJoCo)."""
    ox, oy, oz = HEAD_OFFSET
    c, s = math.cos(psi), math.sin(psi)
    return np.array([x + c * ox - s * oy, y + s * ox + c * oy, depth / 2 + oz])


def one_scan(sonar: ScanningSonar) -> list[Ping]:
    """The pings of the next scan, with the world held still (no physics needed for rays)."""
    pings: list[Ping] = []
    while not (pings and pings[-1].end_of_scan):
        pings.extend(sonar.step(sonar.next_ping_time))
    return pings


def wrap(a: float) -> float:
    return (a + math.pi) % (2 * math.pi) - math.pi


def detector_for(tw: Twin) -> SonarDetector:
    pool = tw.scenario.pool
    return SonarDetector(pool.center_m, pool.size_m)


def drive(tw, sonar, det, seconds, pose_rng=None, force=(0.0, 0.0)):
    """Step the physics for ``seconds``; feed each ping to the detector with the pose believed at
    its time (truth, plus camera noise with ``pose_rng``). Returns (pings, detections per scan)."""
    tw.set_body_force(*force)
    pings, scans = [], []
    for _ in range(round(seconds / tw.model.opt.timestep)):
        tw.step()
        for p in sonar.step(tw.time):
            pose = tw.truth()[:3]
            if pose_rng is not None:
                pose = pose + pose_rng.normal(0.0, 1.0, 3) * CAMERA_STD
            det.add(p, tuple(pose))
            pings.append(p)
            if p.end_of_scan:
                scans.append(det.finish_scan())
    return pings, scans


# ------------------------------------------------------------------ 1. range and bearing
# (vehicle heading rad, obstacle bearing from the head deg relative to the bow, horizontal
# distance from the head m): several headings, bearings across the sector, 1.2-3.5 m.
SECTOR_CASES = [(0.0, 0.0, 2.0), (0.3, 40.0, 2.5), (2.0, -65.0, 3.0), (-2.5, 80.0, 3.5), (1.0, -20.0, 1.2)]
CIRCLE_CASES = [(0.5, 150.0, 2.2), (-1.0, -120.0, 3.2), (3.0, 179.0, 2.0), (-0.7, 95.0, 3.4)]


@pytest.mark.parametrize(
    ("sector_deg", "cases"), [(180.0, SECTOR_CASES), (360.0, CIRCLE_CASES)], ids=["sector", "circle"]
)
def test_nearest_echo_range_and_bearing_match_the_geometry(sector_deg, cases) -> None:
    tw = make_twin(obstacles=[(CENTRE[0] + 2.0, CENTRE[1])])
    p = SonarParams(sector_deg=sector_deg, **FINE)
    sonar = ScanningSonar(tw.model, tw.data, p, np.random.default_rng(1))
    x, y = CENTRE
    for psi, bearing_deg, dist in cases:
        place(tw, x, y, psi)
        head = head_of(x, y, psi)
        np.testing.assert_allclose(tw.data.site_xpos[tw.model.site("ubvms/sonar").id], head, atol=1e-9)
        b = psi + math.radians(bearing_deg)
        centre = np.array([head[0] + dist * math.cos(b), head[1] + dist * math.sin(b), 1.0])
        move_obstacle(tw, 0, centre[0], centre[1])
        surface = float(np.linalg.norm(centre - head)) - RADIUS  # the nearest point, in 3D
        pings = one_scan(sonar)
        assert len(pings) == p.pings_per_scan
        echoing = [q for q in pings if len(q.ranges_m)]
        assert echoing, f"case {psi, bearing_deg, dist}: no echo"
        nearest = min(float(q.ranges_m[0]) for q in echoing)
        assert abs(nearest - surface) <= p.bin_m, (psi, bearing_deg, dist, nearest, surface)
        # Nothing else echoes: every echoing ping's beam touches the sphere's silhouette.
        reach = math.asin(RADIUS / dist) + math.radians(p.beam_h_deg / 2)
        assert all(abs(wrap(q.angle_rad - math.radians(bearing_deg))) < reach for q in echoing)
        # The bearing: the pings whose nearest echo is in the nearest bin, the strongest there
        # (ties: the middle one). A ping one step off still reaches the nearest point with its
        # edge rays (beam_h / 2 off its axis), so its nearest bin can tie with the centre ping's.
        best = [q for q in echoing if abs(q.ranges_m[0] - nearest) < 1e-9]
        top = max(q.strength[0] for q in best)
        strongest = [q for q in best if q.strength[0] == top]
        pick = strongest[len(strongest) // 2]
        err = abs(wrap(pick.angle_rad - math.radians(bearing_deg)))
        assert err <= math.radians(p.step_deg + p.beam_h_deg / 2), (psi, bearing_deg, math.degrees(err))


def test_range_noise_has_the_configured_statistics() -> None:
    # One thin ray at the east wall, 3 m ahead of the head, 1 mm bins: the measured ranges'
    # mean is the distance and their std is sqrt(std^2 + (frac * r)^2).
    tw = make_twin()
    wall_x = CENTRE[0] + 7.0
    place(tw, wall_x - 3.0 - HEAD_OFFSET[0], CENTRE[1], 0.0)
    p = SonarParams(
        sector_deg=0.2, step_deg=0.1, beam_h_deg=0.01, beam_v_deg=0.01, rays_h=1, rays_v=1, bin_m=0.001
    )
    sonar = ScanningSonar(tw.model, tw.data, p, np.random.default_rng(5))
    n = 3000
    r = np.array([sonar.step(sonar.next_ping_time)[0].ranges_m for _ in range(n)]).ravel()
    assert len(r) == n  # one bin per ping
    sigma = math.hypot(p.range_noise_std_m, p.range_noise_frac * 3.0)
    assert abs(r.mean() - 3.0) < 4 * sigma / math.sqrt(n)
    assert abs(r.std() / sigma - 1.0) < 0.06


def test_echoes_beyond_the_range_are_dropped() -> None:
    tw = make_twin()
    wall_x = CENTRE[0] + 7.0
    p = SonarParams(sector_deg=3.6, step_deg=1.8, **NOISELESS)
    for gap, expect in ((3.9, True), (4.1, False)):
        place(tw, wall_x - gap - HEAD_OFFSET[0], CENTRE[1], 0.0)
        pings = one_scan(ScanningSonar(tw.model, tw.data, p, np.random.default_rng(0)))
        ranges = np.concatenate([q.ranges_m for q in pings])
        assert (len(ranges) > 0) == expect, gap
        assert np.all(ranges <= p.range_m)
        if expect:
            assert abs(ranges.min() - gap) <= p.bin_m


def test_pings_see_the_current_state_not_the_last_kinematics() -> None:
    # mj_step leaves site_xpos one step behind qpos; the sonar recomputes the kinematics of the
    # current qpos itself: a vehicle moved without mj_forward is seen where it now is.
    tw = make_twin()
    wall_x = CENTRE[0] + 7.0
    p = SonarParams(sector_deg=3.6, step_deg=1.8, **NOISELESS)
    place(tw, wall_x - 2.0 - HEAD_OFFSET[0], CENTRE[1], 0.0)
    tw.data.qpos[tw.model.joint("ubvms/x").qposadr[0]] += 0.5
    pings = one_scan(ScanningSonar(tw.model, tw.data, p, np.random.default_rng(0)))
    assert abs(min(q.ranges_m.min() for q in pings) - 1.5) <= p.bin_m


# ------------------------------------------------------------------ 2. scan period
def test_period_formula_matches_the_ping360_figure() -> None:
    # Ping360: about 10 s per full turn at 1 grad (0.9 deg) steps and 2 m range.
    p = SonarParams(sector_deg=360.0, step_deg=0.9, range_m=2.0)
    assert p.pings_per_scan == 400
    assert abs(p.scan_period_s - 10.0) < 0.2
    assert p.ping_time_s == pytest.approx(2 * 2.0 / 1500.0 + 0.0223)


@pytest.mark.parametrize(
    "params",
    [
        SonarParams(),
        SonarParams(sector_deg=360.0, step_deg=3.6),
        SonarParams.with_scan_period(1.0, sector_deg=90.0),
        SonarParams.with_scan_period(2.0, sector_deg=360.0, range_m=6.0),
    ],
    ids=["sector-default", "circle", "sector-1s", "circle-2s"],
)
def test_measured_scan_period_in_simulated_time(params) -> None:
    tw = make_twin()
    sonar = ScanningSonar(tw.model, tw.data, params, np.random.default_rng(0))
    dt = tw.model.opt.timestep
    fired = []  # (the time step() was called with, the ping)
    while sonar.scans < 3:
        tw.step()
        fired.extend((tw.time, q) for q in sonar.step(tw.time))
    pings = [q for _, q in fired]
    ends = np.array([q.t for q in pings if q.end_of_scan])
    assert len(ends) == 3
    np.testing.assert_allclose(np.diff(ends), params.scan_period_s, rtol=0, atol=1e-9)
    assert ends[0] == pytest.approx(params.scan_period_s, abs=1e-9)
    assert len(pings) == 3 * params.pings_per_scan == sonar.pings
    # Nominal stamps, fired at the first physics step at or after them.
    np.testing.assert_allclose([q.t for q in pings], params.ping_time_s * np.arange(1, len(pings) + 1))
    assert all(-1e-9 <= t - q.t < dt + 1e-9 for t, q in fired)
    # The head moves one step per ping, never pings an angle twice in a row (the sweep's end is
    # the next sweep's start), and covers the whole sector in every scan.
    angles = np.array([q.angle_rad for q in pings])
    steps = np.abs([wrap(a) for a in np.diff(angles)])
    np.testing.assert_allclose(steps, math.radians(params.step_deg), atol=1e-9)
    n = params.pings_per_scan
    for k in range(3):
        scan = np.degrees(angles[k * n : (k + 1) * n])
        if params.full_circle:
            assert len(np.unique(np.round(scan % 360.0, 6))) == n
        else:
            half = params.sector_deg / 2
            assert np.all(np.abs(scan) <= half + 1e-9)
            edge = half if k % 2 == 0 else -half  # out to port, back to starboard
            assert scan[-1] == pytest.approx(edge)
            assert abs(scan[0] - edge) == pytest.approx(params.sector_deg - params.step_deg)


@pytest.mark.parametrize("sector_deg", [180.0, 360.0])
@pytest.mark.parametrize("period", [1.0, 2.0, 3.7, 10.0])
def test_with_scan_period_gives_the_period_within_one_ping(sector_deg, period) -> None:
    p = SonarParams.with_scan_period(period, sector_deg=sector_deg)
    assert abs(p.scan_period_s - period) <= p.ping_time_s
    assert p.sector_deg == sector_deg
    assert p.pings_per_scan * p.step_deg == pytest.approx(sector_deg)


def test_with_scan_period_rejects_steps_outside_limits() -> None:
    with pytest.raises(ValueError, match="outside"):
        SonarParams.with_scan_period(0.3, sector_deg=360.0)  # ~11 pings: a 33 deg step
    with pytest.raises(ValueError, match="outside"):
        SonarParams.with_scan_period(200.0)  # ~7000 pings: a 0.03 deg step
    with pytest.raises(ValueError, match="whole number"):
        SonarParams(sector_deg=100.0, step_deg=1.8)


# ------------------------------------------------------------------ 3. walls
# Near walls and in corners (pool x in [-3.5, 10.5], y in [-1.4, 11.6]): (x, y, psi, sector).
WALL_CASES = [
    (9.8, 5.1, 0.0, 180.0),  # facing the east wall, head 0.34 m from it
    (9.6, 10.7, math.pi / 4, 180.0),  # facing the north-east corner
    (3.5, -0.9, 0.0, 180.0),  # along the south wall, 0.5 m from it: grazing echoes
    (-2.7, -0.6, math.pi / 4, 360.0),  # south-west corner behind, full circle
    (-1.0, 5.1, math.pi, 180.0),  # facing the west wall 2.14 m ahead
]


def test_walls_never_become_obstacles() -> None:
    tw = make_twin()
    pose_rng = np.random.default_rng(11)
    for x, y, psi, sector in WALL_CASES:
        place(tw, x, y, psi)
        sonar = ScanningSonar(tw.model, tw.data, SonarParams(sector_deg=sector), np.random.default_rng(2))
        det = detector_for(tw)
        head = head_of(x, y, psi)
        # The nearest wall from the head, for the raw-echo check.
        gap = min(head[0] + 3.5, 10.5 - head[0], head[1] + 1.4, 11.6 - head[1])
        for _ in range(2):
            pings = one_scan(sonar)
            for q in pings:
                pose = np.array([x, y, psi]) + pose_rng.normal(0.0, 1.0, 3) * CAMERA_STD
                det.add(q, tuple(pose))
            assert det.finish_scan() == [], (x, y, psi)
            ranges = np.concatenate([q.ranges_m for q in pings])
            # The raw pings do see the walls, the nearest one at its distance.
            assert len(ranges) > 50, (x, y, psi)
            assert abs(ranges.min() - gap) < 3 * SonarParams().bin_m, (x, y, psi, ranges.min(), gap)
        assert det.wall_points == det.points > 0


def test_walls_never_become_obstacles_while_driving() -> None:
    # Towards the south-east corner and turning to port along the east wall, with camera noise on
    # the believed pose: the scan smears with the motion, the wall margin still holds.
    tw = make_twin(state=(8.3, -0.3, 0.2))
    sonar = ScanningSonar(tw.model, tw.data, SonarParams(), np.random.default_rng(3))
    det = detector_for(tw)
    pings, scans = drive(tw, sonar, det, 9.0, np.random.default_rng(4), force=(12.0, 0.6))
    assert len(scans) == 3
    assert all(s == [] for s in scans)
    assert det.wall_points > 100
    assert sum(len(q.ranges_m) for q in pings) == det.points
    assert abs(tw.truth()[2] - 0.2) > 0.5  # the vehicle did turn


# ------------------------------------------------------------------ 4. detector
def test_static_obstacle_detected_at_its_centre() -> None:
    for (bx, by), psi in (((6.0, 6.0), 0.3), ((1.5, 3.0), -1.8), ((3.0, 8.2), 1.2)):
        tw = make_twin(obstacles=[(bx, by)], state=(*CENTRE, psi))
        sonar = ScanningSonar(tw.model, tw.data, SonarParams(), np.random.default_rng(6))
        det = detector_for(tw)
        for _ in range(2):
            for q in one_scan(sonar):
                det.add(q, tuple(tw.truth()[:3]))
            found = det.finish_scan()
            assert len(found) == 1, (bx, by, found)
            d = found[0]
            assert math.hypot(d.x - bx, d.y - by) < 0.1, (bx, by, d)
            assert abs(d.radius_m - RADIUS) < 0.1
            assert d.n_returns >= 2
            assert 0.0 < d.t <= sonar.next_ping_time


def test_obstacle_detected_from_a_moving_vehicle() -> None:
    ob = (4.6, 5.7)
    tw = make_twin(obstacles=[ob], state=(1.0, 5.1, 0.0))
    sonar = ScanningSonar(tw.model, tw.data, SonarParams(), np.random.default_rng(7))
    det = detector_for(tw)
    _, scans = drive(tw, sonar, det, 8.5, np.random.default_rng(8), force=(10.0, 0.0))
    assert tw.truth()[0] > 1.8  # it moved about a metre
    np.testing.assert_allclose(tw.obstacle_states()[0, :2], ob)
    assert len(scans) == 3
    for found in scans:
        assert len(found) == 1
        assert math.hypot(found[0].x - ob[0], found[0].y - ob[1]) < 0.1, found


def test_two_obstacles_give_two_detections() -> None:
    obs = [(6.0, 4.35), (6.0, 5.85)]  # 1.5 m apart, both about 2.6 m ahead
    tw = make_twin(obstacles=obs, state=(*CENTRE, 0.0))
    sonar = ScanningSonar(tw.model, tw.data, SonarParams(), np.random.default_rng(9))
    det = detector_for(tw)
    for q in one_scan(sonar):
        det.add(q, tuple(tw.truth()[:3]))
    found = det.finish_scan()
    assert len(found) == 2
    for ox, oy in obs:
        assert min(math.hypot(d.x - ox, d.y - oy) for d in found) < 0.1, found
    assert det.detections == 2 and det.scans == 1


def test_object_delivery_reports_each_obstacle_once_the_beam_has_left_it() -> None:
    """delivery = "object": the same detections as at the end of the scan, each reported a few
    pings after the beam's last echo from it, not when the scan ends."""
    obs = [(6.0, 4.35), (3.2, 7.6)]  # ahead and to port: seen at different head angles
    tw = make_twin(obstacles=obs, state=(*CENTRE, 0.0))
    params = SonarParams(sector_deg=360.0, step_deg=3.6)
    release = math.ceil(2.0 * params.beam_h_deg / params.step_deg)
    sonar = ScanningSonar(tw.model, tw.data, params, np.random.default_rng(9))
    at_end, early = (
        detector_for(tw),
        SonarDetector(tw.scenario.pool.center_m, tw.scenario.pool.size_m, release_pings=release),
    )
    released: list[tuple[int, object]] = []
    last_echo: dict[int, int] = {}
    pings = one_scan(sonar)
    for k, q in enumerate(pings):
        at_end.add(q, tuple(tw.truth()[:3]))
        early.add(q, tuple(tw.truth()[:3]))
        released += [(k, d) for d in early.release()]
        if len(q.ranges_m):
            head = head_of(*tw.truth()[:3])
            b = tw.truth()[2] + q.angle_rad
            for i, (ox, oy) in enumerate(obs):
                # an echo from obstacle i: the beam's bearing within its angular radius
                ang = math.atan2(oy - head[1], ox - head[0])
                if abs(wrap(b - ang)) < math.asin(RADIUS / math.hypot(ox - head[0], oy - head[1])) + 0.05:
                    last_echo[i] = k
    rest = early.finish_scan()
    full = at_end.finish_scan()
    assert len(full) == 2 and len(released) == 2 and rest == []
    for k, d in released:
        i = min(range(2), key=lambda j: math.hypot(d.x - obs[j][0], d.y - obs[j][1]))
        # the same position and stamp as the end-of-scan detection of that obstacle
        twin_d = min(full, key=lambda f: math.hypot(f.x - d.x, f.y - d.y))
        assert math.hypot(d.x - twin_d.x, d.y - twin_d.y) < 1e-12 and d.t == twin_d.t
        assert last_echo[i] < k <= last_echo[i] + release  # right after the beam left it
        assert k < len(pings) - 5  # long before the scan ends
    assert early.detections == at_end.detections == 2


# ------------------------------------------------------------------ 5. own geoms
def test_own_geoms_never_echo(monkeypatch) -> None:
    # Arm raised into the beam; nothing else within range (the walls are 6.5 m away).
    tw = make_twin()
    tw.set_arm_targets(shoulder_pitch=-1.75, elbow=0.0, shoulder_yaw=0.0)
    tw.advance(3.0)
    p = SonarParams(sector_deg=360.0, step_deg=3.6)
    pings = one_scan(ScanningSonar(tw.model, tw.data, p, np.random.default_rng(0)))
    ranges = np.concatenate([q.ranges_m for q in pings])
    assert not np.any(ranges < 0.3)
    # The same scan with the vehicle's groups let through echoes at centimetres (the head sits
    # inside the hull's collision box): the check above does test the exclusion.
    monkeypatch.setattr(sonar_mod, "_ECHO_GROUPS", np.ones(6, dtype=np.uint8))
    pings = one_scan(ScanningSonar(tw.model, tw.data, p, np.random.default_rng(0)))
    assert np.any(np.concatenate([q.ranges_m for q in pings]) < 0.3)


# ------------------------------------------------------------------ 6. determinism
def _signature(pings: list[Ping]) -> list[tuple]:
    return [(q.t, q.angle_rad, q.ranges_m.tolist(), q.strength.tolist(), q.end_of_scan) for q in pings]


def test_same_seed_same_pings() -> None:
    runs = []
    for seed in (21, 21, 22):
        tw = make_twin(obstacles=[(6.0, 6.0)], state=(*CENTRE, 0.3))
        sonar = ScanningSonar(tw.model, tw.data, SonarParams(), np.random.default_rng(seed))
        runs.append(_signature(one_scan(sonar)))
    assert runs[0] == runs[1]
    assert runs[0] != runs[2]


def test_noise_is_drawn_for_every_ray() -> None:
    # With and without an echo in the beam, the sonar consumes the same random numbers.
    states = []
    for ob in ((6.0, 6.0), (-3.0, 11.0)):  # in the sector / out of range
        tw = make_twin(obstacles=[ob], state=(*CENTRE, 0.3))
        rng = np.random.default_rng(30)
        returns = ScanningSonar(tw.model, tw.data, SonarParams(), rng)
        one_scan(returns)
        states.append((returns.returns > 0, rng.random()))
    assert states[0][0] and not states[1][0]
    assert states[0][1] == states[1][1]


# ------------------------------------------------------------------ 7. the per-ping path
def _direct_ping(sonar: ScanningSonar, k: int, dist: np.ndarray, rng: np.random.Generator):
    """Ping k's beam (world, (nray, 3)) and echoes (ranges, strengths) computed directly: the
    head angle's rotation applied at the ping, every range bin counted (the reference)."""
    p = sonar.params
    angle = sonar.head_angle(k)
    c, s = math.cos(angle), math.sin(angle)
    dh = sonar_mod._beam_directions(p)
    local = np.stack([c * dh[0] - s * dh[1], s * dh[0] + c * dh[1], dh[2]])
    beam = (sonar._scratch.site_xmat[sonar._site].reshape(3, 3) @ local).T
    z = rng.standard_normal((2, dh.shape[1]))
    r = dist * (1.0 + p.range_noise_frac * z[0]) + p.range_noise_std_m * z[1]
    hit = (dist >= 0.0) & (r >= 0.0) & (r <= p.range_m)
    counts = np.bincount((r[hit] / p.bin_m).astype(np.int64), minlength=math.ceil(p.range_m / p.bin_m) + 1)
    bins = np.flatnonzero(counts)
    return beam, (bins + 0.5) * p.bin_m, counts[bins]


@pytest.mark.parametrize(("sector_deg", "step_deg"), [(360.0, 3.6), (90.0, 1.8)], ids=["circle", "sector"])
def test_precomputed_bundles_and_binning_match_the_direct_computation(sector_deg, step_deg) -> None:
    """The head's bundles are rotated once per head position and the echoes counted over the
    rays that hit: the same rays and the same pings, to the bit, as rotating and binning every
    ray at every ping, over a scan and a half with echoes from walls and an obstacle."""
    tw = make_twin(obstacles=[(CENTRE[0] + 2.0, CENTRE[1] + 0.5)], state=(CENTRE[0] + 4.0, CENTRE[1], 0.4))
    sonar = ScanningSonar(
        tw.model, tw.data, SonarParams(sector_deg=sector_deg, step_deg=step_deg), np.random.default_rng(4)
    )
    n = sonar.params.pings_per_scan
    echoes = 0
    for k in range(n + n // 2):
        before = copy.deepcopy(sonar._rng)
        (ping,) = sonar.step(sonar.next_ping_time)
        beam, ranges, strength = _direct_ping(sonar, k, sonar._dist, before)
        np.testing.assert_array_equal(sonar._vec.reshape(-1, 3), beam)
        np.testing.assert_array_equal(ping.ranges_m, ranges)
        np.testing.assert_array_equal(ping.strength, strength)
        assert ping.strength.dtype == strength.dtype and ping.angle_rad == sonar.head_angle(k)
        echoes += len(ranges)
    assert echoes > 50  # walls and the obstacle were in the beam
