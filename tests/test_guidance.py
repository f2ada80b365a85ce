"""Guidance path (controllers/guidance.py) against independent facts.

The figures for the reconstructed paper path come from docs/method.md §12.28; the rest are closed
forms (straight line, circle) or scipy evaluated independently of the class.
"""

from __future__ import annotations

import itertools
import math

import numpy as np
import pytest
from scipy.integrate import quad, solve_ivp
from scipy.interpolate import CubicSpline

from controllers.guidance import SplinePath, horizon_reference
from controllers.model import ModelParams, state_derivative

# docs/method.md §12.28: our reconstruction of the paper's curved path.
PAPER_WAYPOINTS = [(0.0, 0.0), (2.0, 0.0), (4.0, 0.6), (5.6, 1.9), (6.3, 3.6), (6.0, 5.6), (5.2, 7.6)]


def _wrap(a: float) -> float:
    return (a + math.pi) % (2.0 * math.pi) - math.pi


@pytest.fixture(scope="module")
def paper_path() -> SplinePath:
    return SplinePath(PAPER_WAYPOINTS)


# --- the reconstructed paper path -------------------------------------------------------------


def test_paper_path_length(paper_path: SplinePath) -> None:
    assert paper_path.length == pytest.approx(12.2, abs=0.1)


def test_paper_path_length_matches_quadrature(paper_path: SplinePath) -> None:
    # Independent arc length: adaptive quadrature of |r'(t)| on a separately built spline.
    wp = np.array(PAPER_WAYPOINTS)
    knots = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(wp, axis=0).T))))
    d = CubicSpline(knots, wp, bc_type="natural").derivative()
    length = sum(
        quad(lambda t: float(np.hypot(*d(t))), a, b, epsabs=1e-10)[0] for a, b in itertools.pairwise(knots)
    )
    assert paper_path.length == pytest.approx(length, abs=1e-4)


def test_paper_path_passes_obstacle_start(paper_path: SplinePath) -> None:
    # 0.16 m from (6, 3) at arc length 7.4 m (37 s at 0.2 m/s, the paper's snapshot times).
    s, e = paper_path.closest(6.0, 3.0)
    assert abs(e) == pytest.approx(0.16, abs=0.02)
    assert s == pytest.approx(7.4, abs=0.15)
    # The same minimum by brute force over point(): closest() is a true minimum.
    pts = [paper_path.point(si)[:2] for si in np.linspace(0.0, paper_path.length, 2001)]
    assert abs(e) == pytest.approx(min(math.hypot(px - 6.0, py - 3.0) for px, py in pts), abs=2e-3)


def test_segments_equal_length(paper_path: SplinePath) -> None:
    # Resampled points are internal; their spacing is what "equal-length segments" means.
    xy = paper_path._xy
    spacing = np.hypot(*np.diff(xy, axis=0).T)
    assert spacing.max() <= 0.02 * 1.01
    n_proper = int(np.searchsorted(paper_path._s, paper_path.length))
    proper = spacing[:n_proper]
    assert proper.max() / proper.min() - 1.0 < 0.01
    assert spacing.max() / spacing.min() - 1.0 < 0.01  # extension too


def test_ends_and_waypoints_on_path(paper_path: SplinePath) -> None:
    x0, y0, psi0 = paper_path.point(0.0)
    assert (x0, y0) == pytest.approx(PAPER_WAYPOINTS[0], abs=1e-9)
    # Natural spline's start tangent, from a separately built scipy spline.
    wp = np.array(PAPER_WAYPOINTS)
    knots = np.concatenate(([0.0], np.cumsum(np.hypot(*np.diff(wp, axis=0).T))))
    dx, dy = CubicSpline(knots, wp, bc_type="natural")(0.0, 1)
    assert psi0 == pytest.approx(math.atan2(dy, dx), abs=1e-9)
    xe, ye, _ = paper_path.point(paper_path.length)
    assert (xe, ye) == pytest.approx(PAPER_WAYPOINTS[-1], abs=1e-9)
    for wx, wy in PAPER_WAYPOINTS:
        _, e = paper_path.closest(wx, wy)
        assert abs(e) < 1e-3


def test_point_clips(paper_path: SplinePath) -> None:
    assert paper_path.point(-3.0) == pytest.approx(paper_path.point(0.0))
    assert paper_path.point(1e3) == pytest.approx(paper_path.point(paper_path.length + 5.0))


def test_extension_follows_end_tangent(paper_path: SplinePath) -> None:
    xe, ye, psi_e = paper_path.point(paper_path.length)
    for d in (0.5, 2.0, 5.0):
        x, y, psi = paper_path.point(paper_path.length + d)
        assert (x, y) == pytest.approx((xe + d * math.cos(psi_e), ye + d * math.sin(psi_e)), abs=1e-9)
        assert psi == pytest.approx(psi_e, abs=1e-12)
    # A vehicle just past the goal still finds a target ahead (s > length), not the end point.
    s, _ = paper_path.closest(xe + 1.0 * math.cos(psi_e), ye + 1.0 * math.sin(psi_e))
    assert s == pytest.approx(paper_path.length + 1.0, abs=1e-6)


# --- straight two-point path: closed form -----------------------------------------------------


@pytest.fixture(scope="module")
def line() -> SplinePath:
    return SplinePath([(1.0, 1.0), (4.0, 5.0)], extension_m=5.0)  # length 5, direction (0.6, 0.8)


def test_line_length_and_heading(line: SplinePath) -> None:
    assert line.length == pytest.approx(5.0, abs=1e-9)
    for s in (0.0, 1.3, 5.0, 7.5):
        x, y, psi = line.point(s)
        assert (x, y) == pytest.approx((1.0 + 0.6 * s, 1.0 + 0.8 * s), abs=1e-9)
        assert psi == pytest.approx(math.atan2(0.8, 0.6), abs=1e-12)


@pytest.mark.parametrize("s_true", [0.37, 2.0, 4.99, 6.2, 9.5])
@pytest.mark.parametrize("e_true", [0.7, -0.7, 0.0, 2.5])
def test_line_closest_closed_form(line: SplinePath, s_true: float, e_true: float) -> None:
    # Point at s along the line plus e along the left normal (-0.8, 0.6).
    x = 1.0 + 0.6 * s_true - 0.8 * e_true
    y = 1.0 + 0.8 * s_true + 0.6 * e_true
    s, e = line.closest(x, y)
    assert s == pytest.approx(s_true, abs=1e-9)
    assert e == pytest.approx(e_true, abs=1e-9)
    s, e = line.closest(x, y, s_hint=s_true + 0.5)
    assert (s, e) == pytest.approx((s_true, e_true), abs=1e-9)


def test_line_closest_before_start_and_past_extension(line: SplinePath) -> None:
    s, e = line.closest(1.0 - 0.6 * 2.0 - 0.8 * 0.3, 1.0 - 0.8 * 2.0 + 0.6 * 0.3)  # 2 m behind the start
    assert s == 0.0
    assert e == pytest.approx(0.3, abs=1e-9)  # lateral offset only
    s, _ = line.closest(1.0 + 0.6 * 20.0, 1.0 + 0.8 * 20.0)
    assert s == pytest.approx(10.0, abs=1e-9)  # end of the extension


def test_line_window_limits_search(line: SplinePath) -> None:
    # The true foot is at s = 4, but the window [0, 2] only allows up to s = 2.
    s, _ = line.closest(1.0 + 0.6 * 4.0, 1.0 + 0.8 * 4.0, s_hint=1.0, window_m=1.0)
    assert s == pytest.approx(2.0, abs=1e-9)


# --- circle-like path: tangent, unwrapping, cross-track ---------------------------------------

R = 3.0


@pytest.fixture(scope="module")
def circle() -> SplinePath:
    # Counter-clockwise, 0 to 315 deg; the tangent crosses +-pi at 90 deg.
    th = np.linspace(0.0, 1.75 * math.pi, 22)
    return SplinePath([(R * math.cos(t), R * math.sin(t)) for t in th])


def test_circle_length(circle: SplinePath) -> None:
    assert circle.length == pytest.approx(1.75 * math.pi * R, rel=2e-3)


def test_circle_tangent(circle: SplinePath) -> None:
    for s in np.linspace(0.1 * circle.length, 0.9 * circle.length, 41):
        x, y, psi = circle.point(float(s))
        assert math.hypot(x, y) == pytest.approx(R, abs=2e-3)
        tangent = math.atan2(y, x) + math.pi / 2.0
        assert abs(_wrap(psi - tangent)) < math.radians(1.0)


def test_circle_reference_continuous_across_pi(circle: SplinePath) -> None:
    s0 = 0.5 * math.pi * R - 1.0  # 1 m before the tangent reaches +pi
    ref = circle.reference(s0, n=40, ds=0.05, psi_near=2.5)
    assert ref.shape == (40, 3)
    wrapped = np.array([circle.point(s0 + 0.05 * k)[2] for k in range(1, 41)])
    assert np.abs(np.diff(wrapped)).max() > math.pi  # point() does wrap here ...
    assert np.abs(np.diff(ref[:, 2])).max() < 0.05  # ... the horizon does not
    assert ref[-1, 2] > math.pi  # it keeps increasing through +pi
    # Same geometry as point(), psi equal modulo 2 pi.
    for k in (0, 20, 39):
        x, y, psi = circle.point(s0 + 0.05 * (k + 1))
        assert ref[k, :2] == pytest.approx((x, y), abs=1e-12)
        assert _wrap(ref[k, 2] - psi) == pytest.approx(0.0, abs=1e-9)


def test_reference_near_unwrapped_heading(circle: SplinePath) -> None:
    s0 = 2.0
    base = circle.reference(s0, n=5, ds=0.1)
    for turns in (-2, 1, 3):
        psi_near = base[0, 2] + 2.0 * math.pi * turns + 0.4
        ref = circle.reference(s0, n=5, ds=0.1, psi_near=psi_near)
        assert abs(ref[0, 2] - psi_near) <= math.pi
        assert ref[:, 2] - base[:, 2] == pytest.approx(np.full(5, 2.0 * math.pi * turns))


def test_reference_whole_circle_monotonic(circle: SplinePath) -> None:
    ref = circle.reference(0.0, n=200, ds=circle.length / 200)
    assert np.all(np.diff(ref[:, 2]) > 0.0)  # counter-clockwise: always turning left
    # 315 deg of turn less the natural ends' flattening: more than pi proves the unwrapping.
    turn = ref[-1, 2] - ref[0, 2]
    assert math.pi < turn < 2.0 * math.pi
    wrapped_turn = circle.point(circle.length)[2] - circle.point(circle.length / 200)[2]
    assert _wrap(turn - wrapped_turn) == pytest.approx(0.0, abs=1e-9)


def test_reference_coarse_steps_stay_continuous(circle: SplinePath) -> None:
    # Steps of 144 deg of turn: np.unwrap on sampled angles would be ambiguous, the path is not.
    ref = circle.reference(0.0, n=2, ds=0.8 * math.pi * R)
    assert ref[1, 2] - ref[0, 2] == pytest.approx(0.8 * math.pi, abs=0.05)


def test_circle_cross_track(circle: SplinePath) -> None:
    for th in (1.0, math.pi / 2.0, 3.0, 4.5):
        s, e = circle.closest(3.5 * math.cos(th), 3.5 * math.sin(th))
        assert e == pytest.approx(-0.5, abs=3e-3)  # outside a CCW circle = right of the path
        s_in, e_in = circle.closest(2.6 * math.cos(th), 2.6 * math.sin(th))
        assert e_in == pytest.approx(0.4, abs=3e-3)
        assert s_in == pytest.approx(s, abs=0.02)


# --- a path that loops back: the hint keeps the local branch ----------------------------------


def test_hairpin_hint_keeps_local_branch() -> None:
    # Out along y = 0, round a tight turn at x ~ 5, back along y = 1.
    path = SplinePath([(0.0, 0.0), (2.0, 0.0), (4.0, 0.0), (5.0, 0.5), (4.0, 1.0), (2.0, 1.0), (0.0, 1.0)])
    x_out, y_out, _ = path.point(2.0)  # on the outgoing branch
    qx, qy = x_out, y_out + 0.6  # 0.6 m left of it, nearer the return branch
    s_glob, e_glob = path.closest(qx, qy)
    s_loc, e_loc = path.closest(qx, qy, s_hint=1.9)
    assert s_glob > path.length / 2.0  # the global search jumps to the return branch
    assert s_loc == pytest.approx(2.0, abs=0.05)  # the hinted search stays outbound
    assert e_loc == pytest.approx(0.6, abs=0.01)
    assert 0.0 < e_glob < 0.6  # also left of the path there (return runs in -x), and closer


# --- goal test ---------------------------------------------------------------------------------


def test_reached_end(paper_path: SplinePath) -> None:
    xe, ye, _ = paper_path.point(paper_path.length)
    L = paper_path.length
    assert paper_path.reached_end(xe + 0.1, ye, L - 0.3, tolerance_m=0.2)  # within tolerance
    assert not paper_path.reached_end(xe + 0.3, ye, L - 0.3, tolerance_m=0.2)  # short, outside tolerance
    # Passed the end on the extension, off the end point but on the path: arrived.
    xa, ya, pa = paper_path.point(L + 1.5)
    off = (-math.sin(pa), math.cos(pa))  # unit normal, left of the path
    assert paper_path.reached_end(xa + 0.15 * off[0], ya + 0.15 * off[1], L + 1.5, tolerance_m=0.2)
    # Passed the end but still 0.5 m off the path (mid-evasion): not yet.
    assert not paper_path.reached_end(xa + 0.5 * off[0], ya + 0.5 * off[1], L + 1.5, tolerance_m=0.2)
    assert not paper_path.reached_end(0.0, 0.0, 0.0, tolerance_m=0.2)
    # Driving along the extension a little off the path: closest() then reached_end() fires.
    s, _ = paper_path.closest(*paper_path.point(L + 0.5)[:2], s_hint=L - 0.5)
    assert paper_path.reached_end(*paper_path.point(L + 0.5)[:2], s, tolerance_m=0.1)


# --- bad input ----------------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("waypoints", "match"),
    [
        ([], "at least 2"),
        ([(0.0, 0.0)], "at least 2"),
        ([(0.0, 0.0), (0.0, 0.0)], "coincide"),
        ([(0.0, 0.0), (1.0, 0.0), (1.0, 0.0), (2.0, 1.0)], "coincide"),
        ([(0.0, 0.0), (1.0, math.nan)], "finite"),
        ([(0.0, 0.0, 0.0), (1.0, 0.0, 0.0)], "pairs"),
    ],
)
def test_bad_waypoints(waypoints: list, match: str) -> None:
    with pytest.raises(ValueError, match=match):
        SplinePath(waypoints)


def test_bad_settings() -> None:
    with pytest.raises(ValueError, match="segment_length_m"):
        SplinePath([(0.0, 0.0), (1.0, 0.0)], segment_length_m=0.0)
    with pytest.raises(ValueError, match="extension_m"):
        SplinePath([(0.0, 0.0), (1.0, 0.0)], extension_m=-1.0)


def test_non_repeated_return_to_start_is_fine() -> None:
    # A closed loop repeats a waypoint but not consecutively: allowed.
    path = SplinePath([(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 0.0)])
    assert path.point(path.length)[:2] == pytest.approx((0.0, 0.0), abs=1e-9)


def _circle_reference(radius: float, speed: float, ts: float, n: int) -> np.ndarray:
    """Path points and tangents on a counter-clockwise circle about the origin, stages 1..n+1."""
    theta = speed * ts * np.arange(1, n + 2) / radius
    return np.column_stack((radius * np.cos(theta), radius * np.sin(theta), theta + math.pi / 2))


@pytest.mark.parametrize(("radius", "sway_force"), [(2.0, 0.0), (1.2, 0.0), (3.0, 0.4), (1.5, -0.4)])
def test_horizon_reference_is_a_state_the_vehicle_can_hold(radius: float, sway_force: float) -> None:
    """Started in the reference state with the inputs that balance surge and yaw, the paper's model
    (integrated by scipy) stays on the circle for the whole 5 s horizon; the naive reference
    (v = 0, psi = tangent) drifts off it by centimetres."""
    p, speed, ts, n = ModelParams(), 0.2, 0.2, 25
    d = (0.0, sway_force, 0.0)
    xref = horizon_reference(_circle_reference(radius, speed, ts, n), speed, ts, p, sway_force)
    assert xref.shape == (n, 6)
    u, v, r = xref[0, 3:]
    assert r == pytest.approx(speed / radius, rel=1e-9)
    np.testing.assert_allclose(np.hypot(xref[:, 3], xref[:, 4]), speed, rtol=1e-9)  # over ground
    # Course = heading + sideslip = the tangent.
    np.testing.assert_allclose(
        xref[:, 2] + np.arctan2(xref[:, 4], xref[:, 3]),
        np.arange(1, n + 1) * speed * ts / radius + math.pi / 2,
        atol=1e-12,
    )

    def drift(x0: np.ndarray) -> float:
        f_u = p.d11 * x0[3] - p.m22 * x0[4] * x0[5]  # surge and yaw rows in balance
        f_r = p.d33 * x0[5] - (p.m11 - p.m22) * x0[3] * x0[4]
        sol = solve_ivp(
            lambda t, s: state_derivative(s, (f_u, f_r), d, p), (0.0, 5.0), x0, rtol=1e-10, atol=1e-12
        )
        return float(np.max(np.abs(np.hypot(sol.y[0], sol.y[1]) - radius)))

    assert drift(xref[0]) < 2e-3
    naive = xref[0].copy()
    naive[2], naive[4] = xref[0, 2] + math.atan2(v, u), 0.0
    assert drift(naive) > 5 * drift(xref[0]) + 5e-3


def _scipy_eval(path: SplinePath, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, psi) on the path proper as SciPy's own spline calls give them: the reference for
    the path's fast evaluation (np.interp to invert the arc length, CubicSpline and its
    derivative called directly)."""
    t = np.interp(s, path._s_dense, path._t_dense)
    xy = path._spline(t)
    d = path._d_spline(t)
    table = np.interp(s, path._s_dense, path._psi_dense)
    psi = table + ((np.arctan2(d[:, 1], d[:, 0]) - table + np.pi) % (2.0 * np.pi) - np.pi)
    return xy[:, 0], xy[:, 1], psi


@pytest.mark.parametrize("name", ["paper_path", "circle", "line"])
def test_fast_evaluation_is_scipys_bit_for_bit(name: str, request: pytest.FixtureRequest) -> None:
    """The path's own piece evaluation (vectorised and one point at a time) gives exactly the
    bits of SciPy's CubicSpline calls: at random arc lengths, at the knots, the dense table's
    entries and both ends."""
    path: SplinePath = request.getfixturevalue(name)
    rng = np.random.default_rng(7)
    s = np.concatenate(
        (
            rng.uniform(0.0, path.length, 3000),
            path._s_dense[rng.integers(0, len(path._s_dense), 300)],
            np.interp(path._spline.x, path._t_dense, path._s_dense),
            [0.0, path.length],
        )
    )
    s = s[s <= path.length]
    want = _scipy_eval(path, s)
    got = path._eval(s)
    for a, b in zip(got, want, strict=True):
        assert np.array_equal(a, b)
    for i in range(0, len(s), 7):
        x, y, psi = path._eval1(float(s[i]))
        assert (x, y, psi) == (want[0][i], want[1][i], want[2][i])


@pytest.mark.parametrize("name", ["paper_path", "circle", "line"])
def test_closest_walk_is_the_window_search(name: str, request: pytest.FixtureRequest) -> None:
    """The closest-point walk from the hint gives the bits of the search over every segment in
    the window, for points up to 1 m off the path (closer than its radius of curvature) with the
    hint up to 0.1 m from the true closest point (a control cycle's progress)."""
    path: SplinePath = request.getfixturevalue(name)
    rng = np.random.default_rng(11)
    for _ in range(2000):
        s_true = rng.uniform(0.0, path.length + 1.0)
        px, py, psi = path.point(s_true)
        off = rng.uniform(-1.0, 1.0)
        x, y = px - off * math.sin(psi), py + off * math.cos(psi)
        hint = max(0.0, s_true + rng.uniform(-0.1, 0.1))
        lo, hi = max(hint - 2.0, 0.0), min(hint + 2.0, path._s_max)
        sl = path._lists[0]
        i0 = min(max(int(np.searchsorted(path._s, lo, side="right")) - 1, 0), len(sl) - 2)
        i1 = max(min(int(np.searchsorted(path._s, hi, side="left")), len(sl) - 1), i0 + 1)
        assert path._closest_from(x, y, lo, hi, i0, i1, hint) == path._closest_in(x, y, lo, hi, i0, i1)
