"""Path guidance: the reference the NMPC tracks (docs/method.md §7).

The planner's waypoints are joined by a natural cubic spline in x and y over the chord-length
parameter, then resampled into equal-arc-length segments. The vehicle takes the closest path point
as its target and the reference advances along the path from there over the horizon; the yaw
reference is the tangent angle.

Beyond the last waypoint the path continues as a straight extension along the end tangent
(docs/method.md §12.19): a horizon that ends at the goal makes the NMPC slow down and hover there, so
the reference must run past the end, and the goal test accepts having passed it.

Units: metres for positions and arc lengths, radians for angles.
"""

from __future__ import annotations

import math
from bisect import bisect_left, bisect_right
from collections.abc import Sequence

import numpy as np
from scipy.interpolate import CubicSpline

from controllers.model import ModelParams

# Consecutive waypoints closer than this would give a zero chord, i.e. a repeated knot of the
# chord-length parameter, which the spline cannot represent.
_MIN_CHORD_M = 1e-6
# Dense sampling step for the arc-length table. 1 mm keeps the trapezoidal arc length and the
# linear s -> t inversion far below a millimetre of error on vehicle-sized curvature.
_DENSE_STEP_M = 1e-3
_MIN_DENSE_PER_CHORD = 64


def _wrap(angle: np.ndarray | float) -> np.ndarray | float:
    """Wrap angle(s) (rad) to [-pi, pi)."""
    return (np.asarray(angle) + np.pi) % (2.0 * np.pi) - np.pi


def _wrap1(angle: float) -> float:
    """``_wrap`` of one angle (rad) in Python floats: the same operations, the same bits."""
    return (angle + math.pi) % (2.0 * math.pi) - math.pi


class SplinePath:
    """A natural cubic spline through waypoints, parameterised by arc length, with a straight tail.

    Arc length s (m) runs from 0 at the first waypoint to ``length`` at the last one and on to
    ``length + extension_m`` along the straight extension.
    """

    length: float  # arc length of the path proper (m), without the extension

    def __init__(
        self,
        waypoints: Sequence[tuple[float, float]],
        segment_length_m: float = 0.02,
        extension_m: float = 5.0,
    ) -> None:
        """Build the path.

        Args:
            waypoints: (x, y) points (m) the path passes through, in order; at least 2, no two
                consecutive ones equal.
            segment_length_m: target length (m) of the equal-arc-length segments used by
                ``closest``; the actual length divides the path into a whole number of segments.
            extension_m: length (m) of the straight continuation beyond the last waypoint.

        Raises:
            ValueError: for fewer than 2 waypoints, non-finite or malformed waypoints, repeated
                consecutive waypoints, or non-positive segment length / negative extension.
        """
        try:
            wp = np.asarray(waypoints, dtype=float)
        except (TypeError, ValueError) as exc:
            raise ValueError(f"waypoints must be a sequence of (x, y) pairs: {exc}") from exc
        if wp.size == 0:
            wp = wp.reshape(0, 2)  # an empty list is "too few waypoints", not a shape error
        if wp.ndim != 2 or wp.shape[1] != 2:
            raise ValueError(
                f"waypoints must be a sequence of (x, y) pairs, got an array of shape {wp.shape}"
            )
        if wp.shape[0] < 2:
            raise ValueError(f"a path needs at least 2 waypoints, got {wp.shape[0]}")
        if not np.all(np.isfinite(wp)):
            raise ValueError("waypoints must be finite")
        if not segment_length_m > 0.0:
            raise ValueError(f"segment_length_m must be positive, got {segment_length_m}")
        if not extension_m >= 0.0:
            raise ValueError(f"extension_m must be non-negative, got {extension_m}")
        chords = np.hypot(*np.diff(wp, axis=0).T)
        repeated = np.flatnonzero(chords < _MIN_CHORD_M)
        if repeated.size:
            i = int(repeated[0])
            raise ValueError(
                f"waypoints {i} and {i + 1} coincide ({tuple(wp[i])}); consecutive waypoints must differ"
            )

        # Chord-length parameter: t advances by the straight distance between waypoints, so t is
        # close to arc length and the spline does not overshoot where waypoints are unevenly spaced.
        knots = np.concatenate(([0.0], np.cumsum(chords)))
        # Natural ends (zero curvature at both ends); with 2 waypoints this is the straight line.
        self._spline = CubicSpline(knots, wp, axis=0, bc_type="natural")
        self._d_spline = self._spline.derivative()

        # Arc length by dense sampling: s(t) = integral |r'(t)| dt, trapezoidal on a ~1 mm grid,
        # each chord interval sampled separately so the knots are on the grid.
        pieces = []
        for t0, t1, chord in zip(knots[:-1], knots[1:], chords, strict=True):
            m = max(_MIN_DENSE_PER_CHORD, math.ceil(chord / _DENSE_STEP_M))
            pieces.append(np.linspace(t0, t1, m, endpoint=False))
        t_dense = np.concatenate([*pieces, knots[-1:]])
        d_dense = self._d_spline(t_dense)
        speed = np.hypot(d_dense[:, 0], d_dense[:, 1])
        s_dense = np.concatenate(([0.0], np.cumsum(0.5 * (speed[1:] + speed[:-1]) * np.diff(t_dense))))
        self._t_dense = t_dense
        self._s_dense = s_dense
        # Unwrapped tangent angle along the path: the branch of 2 pi that makes psi continuous.
        self._psi_dense = np.unwrap(np.arctan2(d_dense[:, 1], d_dense[:, 0]))
        self.length = float(s_dense[-1])
        self._pieces = _Pieces(self._spline, self._d_spline, s_dense, t_dense, self._psi_dense)

        # End point and end tangent define the straight extension.
        self._end = wp[-1].copy()
        self._end_psi = float(self._psi_dense[-1])
        self._end_dir = np.array([math.cos(self._end_psi), math.sin(self._end_psi)])
        self._extension = float(extension_m)
        self._s_max = self.length + self._extension

        # Equal-arc-length resampling: a whole number of segments of about segment_length_m.
        n_seg = max(1, round(self.length / segment_length_m))
        s_pts = np.linspace(0.0, self.length, n_seg + 1)
        if self._extension > 0.0:
            ds = self.length / n_seg
            n_ext = max(1, math.ceil(self._extension / ds))
            s_pts = np.concatenate((s_pts, np.linspace(self.length, self._s_max, n_ext + 1)[1:]))
        x_pts, y_pts, _ = self._eval(s_pts)
        self._s = s_pts  # arc length of each resampled point (m)
        self._xy = np.column_stack((x_pts, y_pts))  # resampled points (m)
        self._seg = np.diff(self._xy, axis=0)  # segment vectors (m)
        self._seg_len2 = np.einsum("ij,ij->i", self._seg, self._seg)  # squared segment lengths (m^2)
        # The same as Python lists, for the closest-point walk (no NumPy scalars per segment).
        self._lists = (
            self._s.tolist(),
            self._xy[:, 0].tolist(),
            self._xy[:, 1].tolist(),
            [tuple(v) for v in self._seg.tolist()],
            self._seg_len2.tolist(),
        )

    def _eval(self, s: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Vectorised (x, y, psi) at arc lengths s (m), s clipped to [0, length + extension].

        psi (rad) is continuous along the path (unwrapped), not wrapped to [-pi, pi).
        """
        # np.minimum / np.maximum: np.clip's bits at a fraction of its call cost.
        s = np.minimum(np.maximum(np.asarray(s, dtype=float), 0.0), self._s_max)
        if np.all(s <= self.length):
            return self._eval_on_path(s)  # the common case: no extension, no masks
        on_path = s <= self.length
        x = np.empty_like(s)
        y = np.empty_like(s)
        psi = np.empty_like(s)
        x[on_path], y[on_path], psi[on_path] = self._eval_on_path(s[on_path])
        beyond = s[~on_path] - self.length
        x[~on_path] = self._end[0] + beyond * self._end_dir[0]
        y[~on_path] = self._end[1] + beyond * self._end_dir[1]
        psi[~on_path] = self._end_psi
        return x, y, psi

    def _eval_on_path(self, sp: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """``_eval`` for arc lengths (m) on the path proper (0 <= s <= length)."""
        # Invert s(t) on the dense table, then evaluate the spline itself (not the polyline) so
        # the reference passes exactly through the waypoints.
        t = np.interp(sp, self._s_dense, self._t_dense)
        xy, d = self._pieces.values(t)
        # Exact tangent from the derivative, put on the 2 pi branch of the unwrapped table so psi
        # stays continuous however coarsely it is sampled.
        psi_table = np.interp(sp, self._s_dense, self._psi_dense)
        psi = psi_table + _wrap(np.arctan2(d[:, 1], d[:, 0]) - psi_table)
        return xy[:, 0], xy[:, 1], psi

    def point(self, s: float) -> tuple[float, float, float]:
        """Path point at arc length s (m), clipped to [0, length + extension].

        Returns:
            (x, y, psi_ref): position (m) and tangent angle (rad, wrapped to [-pi, pi)).
        """
        x, y, psi = self._eval1(s)
        return x, y, _wrap1(psi)

    def _eval1(self, s: float) -> tuple[float, float, float]:
        """``_eval`` at one arc length (m), in Python floats: the same operations in the same
        order, so the same bits, without NumPy's per-call cost (the control cycle asks for a
        few single points)."""
        s = min(max(float(s), 0.0), self._s_max)
        if s > self.length:
            beyond = s - self.length
            return (
                float(self._end[0] + beyond * self._end_dir[0]),
                float(self._end[1] + beyond * self._end_dir[1]),
                self._end_psi,
            )
        pc = self._pieces
        t = pc.interp_t(s)
        x, y, dx, dy = pc.value1(t)
        psi_table = pc.interp_psi(s)
        return x, y, psi_table + _wrap1(math.atan2(dy, dx) - psi_table)

    def closest(
        self, x: float, y: float, s_hint: float | None = None, window_m: float = 2.0
    ) -> tuple[float, float]:
        """Closest path point (extension included) to (x, y) (m).

        Args:
            x, y: query position (m).
            s_hint: arc length (m) near which to search, e.g. the previous closest point. A path
                that comes back near itself has several local minima; searching only within the
                window keeps the target on the branch the vehicle is on. None searches globally.
            window_m: half-width (m) of the search window around s_hint.

        Returns:
            (s, e): arc length (m) of the closest point, and the signed cross-track error (m):
            the offset of (x, y) perpendicular to the path tangent at s, positive when the point is
            left of the path direction. Before the start (s = 0) only the lateral part counts.
        """
        if s_hint is None:
            lo, hi = 0.0, self._s_max
        else:
            if not window_m >= 0.0:
                raise ValueError(f"window_m must be non-negative, got {window_m}")
            lo = min(max(s_hint - window_m, 0.0), self._s_max)
            hi = min(max(s_hint + window_m, 0.0), self._s_max)

        # Segments overlapping [lo, hi]; segment i runs from self._s[i] to self._s[i + 1].
        sl = self._lists[0]  # bisect on the list: np.searchsorted's index, without its call cost
        i0 = min(max(bisect_right(sl, lo) - 1, 0), len(sl) - 2)
        i1 = min(bisect_left(sl, hi), len(sl) - 1)
        i1 = max(i1, i0 + 1)
        if s_hint is None:
            s, fx, fy = self._closest_in(x, y, lo, hi, i0, i1)
        else:
            s, fx, fy = self._closest_from(x, y, lo, hi, i0, i1, s_hint)
        # Sign (and lateral part) from the path tangent at s: cross(tangent, p - foot).
        psi = self._eval1(s)[2]
        rx, ry = float(x) - fx, float(y) - fy
        e = float(math.cos(psi) * ry - math.sin(psi) * rx)
        return s, e

    def _closest_in(
        self, x: float, y: float, lo: float, hi: float, i0: int, i1: int
    ) -> tuple[float, float, float]:
        """The closest point (s m, foot x, y m) over all segments i0 <= i < i1 (vectorised)."""
        a = self._xy[i0:i1]
        seg = self._seg[i0:i1]
        s_a = self._s[i0:i1]
        s_len = self._s[i0 + 1 : i1 + 1] - s_a

        # Projection parameter on each segment, limited to the part of it inside the window.
        p = np.array([x, y], dtype=float)
        tau = np.einsum("ij,ij->i", p - a, seg) / self._seg_len2[i0:i1]
        tau_lo = np.clip((lo - s_a) / s_len, 0.0, 1.0)
        tau_hi = np.clip((hi - s_a) / s_len, 0.0, 1.0)
        tau = np.clip(tau, tau_lo, tau_hi)
        foot = a + tau[:, None] * seg
        dist2 = np.einsum("ij,ij->i", p - foot, p - foot)
        k = int(np.argmin(dist2))
        return float(s_a[k] + tau[k] * s_len[k]), float(foot[k, 0]), float(foot[k, 1])

    def _closest_from(
        self, x: float, y: float, lo: float, hi: float, i0: int, i1: int, s_hint: float
    ) -> tuple[float, float, float]:
        """The closest point (s m, foot x, y m) found by walking from the hint's segment to the
        nearest local minimum of the distance within segments i0 <= i < i1: O(1) a control
        cycle, since the vehicle moves a segment or two between cycles. Where the distance has
        one minimum in the window (the vehicle nearer the path than its radius of curvature) it
        is the window's closest point, to the bit, first segment on a tie (as ``_closest_in``'s
        argmin: tests/test_guidance.py)."""
        sl, xl, yl, sgl, l2l = self._lists
        x, y = float(x), float(y)

        def dist2(i: int) -> tuple[float, float, float, float]:
            s_a, s_len = sl[i], sl[i + 1] - sl[i]
            ax, ay = xl[i], yl[i]
            sx, sy = sgl[i]
            tau = ((x - ax) * sx + (y - ay) * sy) / l2l[i]
            if lo <= s_a and s_a + s_len <= hi:  # inside the window: the limits are 0 and 1
                tau = min(max(tau, 0.0), 1.0)
            else:
                t_lo = min(max((lo - s_a) / s_len, 0.0), 1.0)
                t_hi = min(max((hi - s_a) / s_len, 0.0), 1.0)
                tau = min(max(tau, t_lo), t_hi)
            fx, fy = ax + tau * sx, ay + tau * sy
            return (x - fx) * (x - fx) + (y - fy) * (y - fy), s_a + tau * s_len, fx, fy

        k = min(max(bisect_right(sl, s_hint) - 1, i0), i1 - 1)
        best = dist2(k)
        moved = False
        while k > i0:  # downhill to the left; on a tie too, to the first of equal segments
            left = dist2(k - 1)
            if left[0] > best[0]:
                break
            k, best, moved = k - 1, left, True
        while not moved and k < i1 - 1:  # else downhill to the right, strictly
            right = dist2(k + 1)
            if not right[0] < best[0]:
                break
            k, best = k + 1, right
        return best[1], best[2], best[3]

    def reference(self, s0: float, n: int, ds: float, psi_near: float = 0.0) -> np.ndarray:
        """Horizon reference ahead of arc length s0 (m).

        Args:
            s0: arc length (m) of the current target (the closest point).
            n: number of horizon stages.
            ds: arc-length advance (m) per stage, e.g. desired surge speed times the NMPC step.
            psi_near: heading (rad) the first row's psi is brought within pi of, e.g. the
                vehicle's unwrapped heading, so the two can be subtracted directly.

        Returns:
            (n, 3) array of [x (m), y (m), psi (rad)] at s0 + k*ds, k = 1..n (clipped to the end of
            the extension); psi continuous along the horizon (no 2 pi jumps).
        """
        s = s0 + ds * np.arange(1, n + 1)
        x, y, psi = self._eval(s)
        if n > 0:
            psi = psi + 2.0 * np.pi * np.round((psi_near - psi[0]) / (2.0 * np.pi))
        return np.column_stack((x, y, psi))

    def reached_end(self, x: float, y: float, s: float, tolerance_m: float) -> bool:
        """Goal test: True within tolerance_m (m) of the end point, or once s (m), the closest
        path point, has passed the end with (x, y) within tolerance_m of the path.

        Accepting a passed end matters: a vehicle a little off the path may never come within
        the tolerance of the end point, and with the extended reference it keeps going. A
        vehicle still evading when it passes the end (far off the path) has not arrived; it
        goes on along the extension until it is back on the path.
        """
        near = math.hypot(x - float(self._end[0]), y - float(self._end[1])) <= tolerance_m
        if near or s < self.length:
            return bool(near)
        px, py, _ = self.point(s)
        return bool(math.hypot(x - px, y - py) <= tolerance_m)


class _Pieces:
    """The path's cubic pieces evaluated without SciPy's per-call cost, to the same bits.

    SciPy's ``PPoly`` (what ``CubicSpline`` is) evaluates a piece at s = t - t_i as
    ``0 + c3 + c2 s + c1 s^2 + c0 s^3`` (powers built by repeated products, summed left to
    right), on the piece with t_i <= t < t_(i+1) (the last one closed); ``np.interp`` finds the
    table entry j with s_j <= s < s_(j+1) and gives y_j + slope (s - s_j), or y_j itself at an
    entry. This does the same arithmetic in the same order, vectorised (``values``) or in
    Python floats for one point (``value1``, ``interp_t``, ``interp_psi``), so the reference
    and the closest point are bit for bit those of the SciPy calls (tests/test_guidance.py).
    """

    def __init__(
        self,
        spline: CubicSpline,
        d_spline: CubicSpline,
        s_dense: np.ndarray,
        t_dense: np.ndarray,
        psi_dense: np.ndarray,
    ) -> None:
        self.knots = np.asarray(spline.x, dtype=float)
        self.c = np.asarray(spline.c, dtype=float)  # (4, pieces, 2), highest power first
        self.dc = np.asarray(d_spline.c, dtype=float)  # (3, pieces, 2)
        if self.c.shape[0] != 4 or self.dc.shape[0] != 3 or not np.array_equal(d_spline.x, spline.x):
            raise ValueError("expected a cubic spline and its derivative on the same knots")
        self.c0 = 0.0 + self.c[3]  # SciPy's sum starts from 0.0 (it also turns -0.0 into 0.0)
        self.dc0 = 0.0 + self.dc[2]
        self.last = self.c.shape[1] - 1
        # Python lists for the one-point path: bisect on a list, no NumPy scalars.
        self._knots = self.knots.tolist()
        self._coef = [
            (
                *self.c[:, i, 0].tolist(),
                *self.c[:, i, 1].tolist(),
                *self.dc[:, i, 0].tolist(),
                *self.dc[:, i, 1].tolist(),
            )
            for i in range(self.c.shape[1])
        ]
        self._s = s_dense.tolist()
        self._t = t_dense.tolist()
        self._psi = psi_dense.tolist()

    def values(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """(x, y) and (x', y') at parameters t, each (len(t), 2)."""
        # t >= knots[0] = 0 always (the dense table starts there); the last piece is closed.
        i = np.minimum(np.searchsorted(self.knots, t, side="right") - 1, self.last)
        s = (t - self.knots[i])[:, None]
        s2 = s * s
        s3 = s2 * s
        c = self.c[:, i, :]
        dc = self.dc[:, i, :]
        xy = self.c0[i] + c[2] * s + c[1] * s2 + c[0] * s3
        d = self.dc0[i] + dc[1] * s + dc[0] * s2
        return xy, d

    def value1(self, t: float) -> tuple[float, float, float, float]:
        """x, y, x', y' at one parameter t."""
        i = min(max(bisect_right(self._knots, t) - 1, 0), self.last)
        s = t - self._knots[i]
        s2 = s * s
        s3 = s2 * s
        a0, a1, a2, a3, b0, b1, b2, b3, da0, da1, da2, db0, db1, db2 = self._coef[i]
        x = 0.0 + a3 + a2 * s + a1 * s2 + a0 * s3
        y = 0.0 + b3 + b2 * s + b1 * s2 + b0 * s3
        dx = 0.0 + da2 + da1 * s + da0 * s2
        dy = 0.0 + db2 + db1 * s + db0 * s2
        return x, y, dx, dy

    @staticmethod
    def _interp(x: float, xp: list[float], fp: list[float]) -> float:
        """``np.interp(x, xp, fp)`` for one x (xp increasing), the same operations."""
        j = bisect_right(xp, x) - 1
        if j < 0:
            return fp[0]
        if j >= len(xp) - 1:
            return fp[-1]
        if xp[j] == x:
            return fp[j]
        slope = (fp[j + 1] - fp[j]) / (xp[j + 1] - xp[j])
        return slope * (x - xp[j]) + fp[j]

    def interp_t(self, s: float) -> float:
        """The spline parameter t at arc length s (the dense table)."""
        return self._interp(s, self._s, self._t)

    def interp_psi(self, s: float) -> float:
        """The unwrapped tangent angle of the dense table at arc length s (rad)."""
        return self._interp(s, self._s, self._psi)


def progress_target(s_closest: float, s_target: float, step_m: float, lead_m: float) -> float:
    """Arc length (m) where the horizon reference starts this cycle.

    With lead_m = 0 this is the paper's closest-point target. With lead_m > 0 the
    target advances by step_m (desired speed x Ts) each cycle but never more than
    lead_m ahead of the closest point, nor behind it: a vehicle that stops in front
    of an obstacle sees its reference move on, so waiting stops being cheaper than
    a detour (docs/method.md §7.2: closest-point guidance never passes a static
    obstacle on the path).
    """
    if lead_m <= 0.0:
        return s_closest
    return max(s_closest, min(s_target + step_m, s_closest + lead_m))


def horizon_reference(
    path_ref: np.ndarray, speed_mps: float, ts_s: float, model: ModelParams, sway_force_n: float = 0.0
) -> np.ndarray:
    """The NMPC's state reference [x, y, psi, u, v, r] over the horizon, one the vehicle can follow.

    The vehicle has no sway actuator, so while it turns at yaw rate r its sway settles at
    v = (tau_dv - m11 u r) / d22 (the sway row of eq. 1 in steady state), and to stay on the
    path its heading must lead the tangent by the sideslip angle beta = atan2(v, u). A
    reference with v = 0 and psi = tangent (the literal reading of the paper) asks for a state
    the vehicle cannot hold in a turn or under a sway disturbance; with Qv = 800 the NMPC then
    trades path error for less sway and runs on the outside of every curve (measured on the
    twin: 5 cm mean, -0.22 m x curvature, with no disturbance at all; 1.3 cm with this one).
    Sway is limited to 0.9 of the speed (a sideslip of 64 degrees), far beyond what the paper's
    disturbance needs.

    Args:
        path_ref: (n + 1, 3) path points [x m, y m, tangent rad] for stages 1..n+1, as from
            SplinePath.reference (the extra row gives the last stage's yaw rate).
        speed_mps: desired surge speed (m/s).
        ts_s: NMPC step (s).
        model: the controller's model (m11, d22 used).
        sway_force_n: estimated sway disturbance (N, body frame; 0 without an ESO).

    Returns:
        (n, 6) reference for stages 1..n; u and v make up speed_mps over ground.
    """
    path_ref = np.asarray(path_ref, dtype=float)
    r = np.diff(path_ref[:, 2]) / ts_s
    # The reference points advance at speed_mps along the path, so that is the vehicle's speed
    # over ground: u = sqrt(U^2 - v^2). v depends on u; the fixed point contracts with the factor
    # (m11 |r| / d22) |v| / u, far below 1 at the paper's rates (|v| << u), so 8 steps are plenty.
    u = np.full_like(r, speed_mps)
    v = np.zeros_like(r)
    if model.d22 > 0.0:  # without sway damping there is no steady sway: keep v = 0
        lo, hi = -0.9 * speed_mps, 0.9 * speed_mps
        for _ in range(8):  # np.minimum / np.maximum: np.clip's bits at a fraction of its call cost
            v = np.minimum(np.maximum((sway_force_n - model.m11 * u * r) / model.d22, lo), hi)
            u = np.sqrt(speed_mps**2 - v**2)
    beta = np.arctan2(v, u)
    xref = np.empty((len(r), 6))
    xref[:, :2] = path_ref[:-1, :2]
    xref[:, 2] = path_ref[:-1, 2] - beta
    xref[:, 3] = u
    xref[:, 4] = v
    xref[:, 5] = r
    return xref
