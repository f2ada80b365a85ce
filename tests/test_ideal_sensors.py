"""The ideal instruments: truth plus Gaussian noise, the same stream however it is drawn."""

from __future__ import annotations

import numpy as np

from sensors.ideal import NOISE_BLOCK, IdealPoseCamera


def test_pose_noise_is_the_generators_stream_three_a_frame() -> None:
    """Frames across several noise blocks get exactly ``truth + normal(0, 1, 3) * std``, the
    draws of a generator asked three at a time (the camera's stream is not reordered by the
    block draws), and are delivered after the latency."""
    std = (0.01, 0.02, 0.003)
    cam = IdealPoseCamera(std, np.random.default_rng(5), latency_s=0.05)
    reference = np.random.default_rng(5)
    rng = np.random.default_rng(9)
    for k in range(2 * NOISE_BLOCK + 7):
        truth = rng.uniform(-5.0, 5.0, 6)
        cam.capture(0.02 * k, truth)
        want = truth[:3] + reference.normal(0.0, 1.0, 3) * np.asarray(std)
        (m,) = cam.deliver(0.02 * k + 0.05)
        assert m.t_capture == 0.02 * k
        assert np.array_equal(m.pose, want)
    assert cam.frames == cam.detections == 2 * NOISE_BLOCK + 7
