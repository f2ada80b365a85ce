"""What the sensors hand to the vehicle's software: time-stamped measurements."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class PoseMeasurement:
    """One camera frame's result. ``pose`` is [x m, y m, psi rad], or None when the frame gave no
    pose (the marker was not found): the ESO then coasts over it."""

    t_capture: float  # s, when the frame was exposed
    t_deliver: float  # s, when it reaches the vehicle's software
    pose: np.ndarray | None
