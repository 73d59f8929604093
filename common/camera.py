"""The pinhole camera of the problem set (camera frame: x right, y down, z forward, metres)."""

from __future__ import annotations

import numpy as np

#: Intrinsics: focal length f = 500 px, principal point (320, 240); images are 640 x 480.
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
FOCAL = K[0, 0]
CX, CY = K[0, 2], K[1, 2]
WIDTH, HEIGHT = 640, 480
#: Stereo baseline (m): the right camera sits at +b along x.
BASELINE = 0.2


def project(points: np.ndarray) -> np.ndarray:
    """Pixel coordinates (..., 2) = (u column, v row) of camera-frame points (..., 3) in metres."""
    z = points[..., 2]
    return np.stack([FOCAL * points[..., 0] / z + CX, FOCAL * points[..., 1] / z + CY], axis=-1)


def project_jacobian(points: np.ndarray) -> np.ndarray:
    """d(u, v)/d(x, y, z), shape (..., 2, 3), of ``project`` at points (..., 3)."""
    x, y, z = points[..., 0], points[..., 1], points[..., 2]
    zero = np.zeros_like(z)
    return np.stack(
        [
            np.stack([FOCAL / z, zero, -FOCAL * x / z**2], axis=-1),
            np.stack([zero, FOCAL / z, -FOCAL * y / z**2], axis=-1),
        ],
        axis=-2,
    )
