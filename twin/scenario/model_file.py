"""What a scenario leaves to the model file: where the MJCF files are, and the ribbon fins'
values a scenario's unset ``vehicle.fin_*`` keys take (models/ubvms/ubvms.xml), read from the
file itself with the standard library's XML parser, so that the vehicle's software can be
configured without MuJoCo (twin.run.config). The compiled model holds the same numbers
(tests/test_models.py checks them against MuJoCo's own compile).
"""

from __future__ import annotations

import functools
import xml.etree.ElementTree as ET
from dataclasses import dataclass
from pathlib import Path

from twin.scenario.schema import VehicleConfig

MODELS_DIR = Path(__file__).resolve().parent.parent.parent / "models"
VEHICLE_XML = MODELS_DIR / "ubvms" / "ubvms.xml"
POOL_XML = MODELS_DIR / "pool" / "pool.xml"
SCENE_XML = MODELS_DIR / "ubvms" / "scene.xml"


@dataclass(frozen=True)
class FinParams:
    """The plant's fin model: thrust = gain * lagged frequency, at +-lever_arm."""

    gain_n_per_hz: float
    lever_arm_m: float
    time_constant_s: float
    max_hz: float

    @property
    def max_surge_force_n(self) -> float:
        """f_u with both fins at max frequency (N)."""
        return 2.0 * self.gain_n_per_hz * self.max_hz

    @property
    def max_yaw_moment_nm(self) -> float:
        """f_r with the fins at +-max frequency (N m)."""
        return 2.0 * self.gain_n_per_hz * self.max_hz * self.lever_arm_m


def _numbers(text: str | None, what: str) -> list[float]:
    if text is None:
        raise ValueError(f"{VEHICLE_XML}: {what} is missing")
    return [float(v) for v in text.split()]


@functools.lru_cache(maxsize=1)
def model_file_fins() -> FinParams:
    """The left fin's values as models/ubvms/ubvms.xml declares them (the right fin mirrors it):
    the actuator's gain (N/Hz), its first-order lag (s), the upper end of its control range
    (Hz) and the lateral offset of its site (m)."""
    root = ET.parse(VEHICLE_XML).getroot()
    act = root.find(".//actuator/general[@name='fin_left']")
    site = root.find(".//site[@name='fin_left']")
    if act is None or site is None:
        raise ValueError(f"{VEHICLE_XML}: no fin_left actuator or site")
    return FinParams(
        gain_n_per_hz=_numbers(act.get("gainprm"), "fin_left gainprm")[0],
        lever_arm_m=abs(_numbers(site.get("pos"), "fin_left site pos")[1]),
        time_constant_s=_numbers(act.get("dynprm"), "fin_left dynprm")[0],
        max_hz=_numbers(act.get("ctrlrange"), "fin_left ctrlrange")[1],
    )


def plant_fins(vehicle: VehicleConfig) -> FinParams:
    """The plant's fins: the scenario's ``vehicle.fin_*`` values, the model file's where unset
    (as twin.physics.world compiles them)."""
    fins = model_file_fins()

    def pick(value: float | None, default: float) -> float:
        return default if value is None else value

    return FinParams(
        gain_n_per_hz=pick(vehicle.fin_gain_n_per_hz, fins.gain_n_per_hz),
        lever_arm_m=pick(vehicle.fin_lever_arm_m, fins.lever_arm_m),
        time_constant_s=pick(vehicle.fin_time_constant_s, fins.time_constant_s),
        max_hz=pick(vehicle.fin_max_hz, fins.max_hz),
    )
