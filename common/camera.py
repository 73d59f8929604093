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
    pixels = np.empty(points.shape[:-1] + (2,))
    inverse_depth = 1.0 / points[..., 2]
    pixels[..., 0] = FOCAL * points[..., 0] * inverse_depth + CX
    pixels[..., 1] = FOCAL * points[..., 1] * inverse_depth + CY
    return pixels


def project_jacobian(points: np.ndarray) -> np.ndarray:
    """d(u, v)/d(x, y, z), shape (..., 2, 3), of ``project`` at points (..., 3)."""
    inverse_depth = 1.0 / points[..., 2]
    J = np.zeros(points.shape[:-1] + (2, 3))
    J[..., 0, 0] = J[..., 1, 1] = FOCAL * inverse_depth
    J[..., 0, 2] = -FOCAL * points[..., 0] * inverse_depth**2
    J[..., 1, 2] = -FOCAL * points[..., 1] * inverse_depth**2
    return J
