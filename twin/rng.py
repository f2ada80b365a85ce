"""One seed per scenario, one generator per noisy component.

Each component's generator is derived from the scenario seed and the
component's *name*, not from a spawn order, so adding a component never
changes the random stream of another one.
"""

from __future__ import annotations

import zlib

import numpy as np


def component_rng(seed: int, name: str) -> np.random.Generator:
    """The generator of component ``name`` for scenario seed ``seed``."""
    key = zlib.crc32(name.encode("utf-8"))
    return np.random.default_rng(np.random.SeedSequence(entropy=seed, spawn_key=(key,)))
