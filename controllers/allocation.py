"""Allocation: tau = [f_u, 0, f_r] <-> left/right ribbon-fin frequencies (docs/method.md §9).

The paper maps the computed forces to the fin frequencies "by scale factors":
thrust per fin is k f, the two fins push along body x at lateral offsets +-a:

    f_u = F_L + F_R,   f_r = a (F_R - F_L),   F = k f,   |f| <= f_max
"""

from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class FinMap:
    """The fin model as the controller believes it."""

    gain_n_per_hz: float  # k: thrust per fin per Hz (N/Hz)
    lever_arm_m: float  # a: effective lateral offset of fin thrust (m)
    max_hz: float  # fin frequency limit (Hz)

    @property
    def max_thrust_n(self) -> float:
        """Thrust of one fin at the frequency limit (N)."""
        return self.gain_n_per_hz * self.max_hz

    def to_frequencies(self, f_u: float, f_r: float) -> tuple[float, float]:
        """(left, right) fin frequencies (Hz) for surge force f_u (N) and yaw moment f_r (N m),
        each clipped to +-max_hz."""
        f_left = (f_u / 2.0 - f_r / (2.0 * self.lever_arm_m)) / self.gain_n_per_hz
        f_right = (f_u / 2.0 + f_r / (2.0 * self.lever_arm_m)) / self.gain_n_per_hz
        lim = self.max_hz
        return min(max(f_left, -lim), lim), min(max(f_right, -lim), lim)

    def to_wrench(self, left_hz: float, right_hz: float) -> tuple[float, float]:
        """(f_u N, f_r N m) produced by steady fin frequencies (Hz)."""
        f_l, f_r = self.gain_n_per_hz * left_hz, self.gain_n_per_hz * right_hz
        return f_l + f_r, self.lever_arm_m * (f_r - f_l)
