"""The scanning sonar's device parameters (Ping360 / Tritech Micron class): range, head step,
sector, beam and timing, and the scan period that follows from them.

Pure arithmetic (no MuJoCo): a scenario's sonar settings are checked with it when the scenario
is loaded, without building a world (sensors/sonar.py is the instrument itself).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

# Limits for with_scan_period: below 0.1 deg a scan takes minutes, above 10 deg the beam
# (a few degrees wide) leaves gaps between pings.
_MIN_STEP_DEG, _MAX_STEP_DEG = 0.1, 10.0


def _ping_time_s(range_m: float, sound_speed_mps: float, ping_overhead_s: float) -> float:
    return 2.0 * range_m / sound_speed_mps + ping_overhead_s


@dataclass(frozen=True)
class SonarParams:
    """The sonar's configuration. Defaults: a Ping360 at 4 m range sweeping the front half.

    ``sector_deg`` must be a whole number of ``step_deg`` so that every sweep ends exactly on
    the sector edge (and every scan has the same pings and period);
    :meth:`with_scan_period` always gives such a step.
    """

    range_m: float = 4.0  # maximum range (m)
    step_deg: float = 1.8  # head step per ping (deg); Ping360 steps in gradians, 1.8 deg = 2 grad
    sector_deg: float = 180.0  # scanned sector centred on the bow (deg); 360 = full circle
    beam_h_deg: float = 2.0  # horizontal beam width (deg)
    beam_v_deg: float = 25.0  # vertical beam width (deg)
    rays_h: int = 3  # rays across the beam horizontally
    rays_v: int = 7  # rays across the beam vertically
    sound_speed_mps: float = 1500.0  # speed of sound in water (m/s)
    # Per-ping overhead (motor step, transmit, transfer, s): the Ping360 needs ~10 s per 360 deg
    # at 1 grad steps and 2 m range, i.e. 400 pings of 2 * 2 / 1500 + 0.0223 s.
    ping_overhead_s: float = 0.0223
    bin_m: float = 0.025  # range bin size (m)
    range_noise_std_m: float = 0.01  # additive range noise std (m)
    range_noise_frac: float = 0.005  # multiplicative range noise std (fraction of range)

    def __post_init__(self) -> None:
        positive = ("range_m", "step_deg", "sector_deg", "beam_h_deg", "beam_v_deg")
        positive += ("sound_speed_mps", "bin_m")
        for name in positive:
            value = getattr(self, name)
            if not (math.isfinite(value) and value > 0.0):
                raise ValueError(f"SonarParams: {name} = {value}: must be finite and > 0")
        for name in ("ping_overhead_s", "range_noise_std_m", "range_noise_frac"):
            value = getattr(self, name)
            if not (math.isfinite(value) and value >= 0.0):
                raise ValueError(f"SonarParams: {name} = {value}: must be finite and >= 0")
        for name in ("rays_h", "rays_v"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise ValueError(f"SonarParams: {name} = {value!r}: must be an integer >= 1")
        if self.sector_deg > 360.0:
            raise ValueError(f"SonarParams: sector_deg = {self.sector_deg}: must be <= 360")
        ratio = self.sector_deg / self.step_deg
        if round(ratio) < 1 or abs(ratio - round(ratio)) > 1e-6 * max(1.0, ratio):
            raise ValueError(
                f"SonarParams: sector_deg = {self.sector_deg:g} is not a whole number of "
                f"step_deg = {self.step_deg:g} ({ratio:.4g} steps)"
            )

    @property
    def full_circle(self) -> bool:
        """True when the head turns continuously instead of sweeping a sector."""
        return self.sector_deg >= 360.0

    @property
    def ping_time_s(self) -> float:
        """Time per ping (s): the echo's round trip at full range plus the overhead."""
        return _ping_time_s(self.range_m, self.sound_speed_mps, self.ping_overhead_s)

    @property
    def pings_per_scan(self) -> int:
        """Pings in one sweep of the sector (or one full turn)."""
        return round(self.sector_deg / self.step_deg)

    @property
    def scan_period_s(self) -> float:
        """Time of one scan (s)."""
        return self.pings_per_scan * self.ping_time_s

    @classmethod
    def with_scan_period(cls, scan_period_s: float, **kw: object) -> SonarParams:
        """Parameters whose scan takes about ``scan_period_s`` (s), within one ping time.

        The head step is derived: n = round(period / ping_time) pings, step = sector / n.
        ``kw`` sets any other field.

        Raises:
            ValueError: the derived step is outside [0.1, 10] deg, or ``kw`` sets step_deg.
        """
        if "step_deg" in kw:
            raise ValueError("SonarParams.with_scan_period: step_deg is derived from the period; omit it")
        if not (math.isfinite(scan_period_s) and scan_period_s > 0.0):
            raise ValueError(f"SonarParams.with_scan_period: scan_period_s = {scan_period_s}: must be > 0")
        # Every other field checked first, with a stand-in step that fits any sector.
        probe = cls(**{**kw, "step_deg": float(kw.get("sector_deg", cls.sector_deg))})
        ping, sector = probe.ping_time_s, probe.sector_deg
        n = round(scan_period_s / ping)
        step = sector / n if n >= 1 else math.inf
        if not (_MIN_STEP_DEG <= step <= _MAX_STEP_DEG):
            raise ValueError(
                f"SonarParams.with_scan_period: a {scan_period_s:g} s scan of {sector:g} deg at "
                f"{ping * 1e3:.1f} ms per ping needs a {step:.3g} deg step, outside "
                f"[{_MIN_STEP_DEG:g}, {_MAX_STEP_DEG:g}] deg"
            )
        return cls(**kw, step_deg=step)
