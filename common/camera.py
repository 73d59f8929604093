"""The pinhole camera of the problem set, and the one home of projection and back-projection.

Camera frame: x right, y down, z forward, metres; pixels (u column, v row), pixel centres
at integers. A :class:`PinholeCamera` (fx, fy, cx, cy) maps a point p = (x, y, z) to

    u = fx x / z + cx,   v = fy y / z + cy,

and back, a pixel (u, v) at depth z to x = (u - cx) z / fx, y = (v - cy) z / fy (like
kornia's ``project_points`` / ``unproject_points``). ``CAMERA`` is the problem set's K
(f = 500 px, principal point (320, 240), 640 x 480 images); problem 4's detector fits
its own mapping from the labels to the image, a ``PinholeCamera`` with fy < 0 for the
course's labels, whose y points up (``fit_pinhole``). The image of a sphere, an ellipse,
is :func:`silhouette_ellipse`; its exact pixel extent :func:`sphere_extent`.
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from common.checks import check_shape

#: Intrinsics: focal length f = 500 px, principal point (320, 240); images are 640 x 480.
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
FOCAL = K[0, 0]
CX, CY = K[0, 2], K[1, 2]
WIDTH, HEIGHT = 640, 480
#: Stereo baseline (m): the right camera sits at +b along x.
BASELINE = 0.2


@dataclass(frozen=True)
class PinholeCamera:
    """u = fx x / z + cx, v = fy y / z + cy (px; points in metres). Defaults: the set's K."""

    fx: float = float(FOCAL)
    fy: float = float(FOCAL)
    cx: float = float(CX)
    cy: float = float(CY)

    @classmethod
    def from_mapping(cls, mapping) -> PinholeCamera:
        """The camera of a mapping holding at least fx, fy, cx, cy (e.g. a checkpoint's)."""
        return cls(**{key: float(mapping[key]) for key in ("fx", "fy", "cx", "cy")})

    def as_dict(self) -> dict:
        """{"fx", "fy", "cx", "cy"} as plain floats (JSON, checkpoints)."""
        return asdict(self)

    def matrix(self) -> np.ndarray:
        """The intrinsic matrix (3, 3) [[fx, 0, cx], [0, fy, cy], [0, 0, 1]]."""
        return np.array([[self.fx, 0.0, self.cx], [0.0, self.fy, self.cy], [0.0, 0.0, 1.0]])

    def project(self, points) -> np.ndarray:
        """Pixels (..., 2) = (u, v) of points (..., 3) m; z = 0 gives inf or nan, no warning.

        Computed as K p divided by its third entry, (fx x + cx z) / z, the order in which the
        course's files were made: the starter's simulation under seed 402 then gives its
        Q2E measurements to the last bit.
        """
        p = np.asarray(points, dtype=float)
        pixels = np.empty(p.shape[:-1] + (2,))
        with np.errstate(divide="ignore", invalid="ignore"):
            pixels[..., 0] = (self.fx * p[..., 0] + self.cx * p[..., 2]) / p[..., 2]
            pixels[..., 1] = (self.fy * p[..., 1] + self.cy * p[..., 2]) / p[..., 2]
        return pixels

    def jacobian(self, points) -> np.ndarray:
        """d(u, v)/d(x, y, z), shape (..., 2, 3), of :meth:`project` at points (..., 3)."""
        p = np.asarray(points, dtype=float)
        inverse_depth = 1.0 / p[..., 2]
        J = np.zeros(p.shape[:-1] + (2, 3))
        J[..., 0, 0] = self.fx * inverse_depth
        J[..., 1, 1] = self.fy * inverse_depth
        J[..., 0, 2] = -self.fx * p[..., 0] * inverse_depth**2
        J[..., 1, 2] = -self.fy * p[..., 1] * inverse_depth**2
        return J

    def back_project(self, u, v, z):
        """(x, y) m of pixel (u, v) at depth z m: x = (u - cx) z / fx, y = (v - cy) z / fy.

        Elementwise on arrays or torch tensors of one shape (the detector back-projects
        its tensors through it); returns ``(x, y)`` of that shape and type.
        """
        return (u - self.cx) * z / self.fx, (v - self.cy) * z / self.fy

    def unproject(self, pixels, depth) -> np.ndarray:
        """Points (..., 3) m of pixels (..., 2) = (u, v) at depths (...) m; inverts ``project``."""
        uv = np.asarray(pixels, dtype=float)
        z = np.broadcast_to(np.asarray(depth, dtype=float), uv.shape[:-1])
        x, y = self.back_project(uv[..., 0], uv[..., 1], z)
        return np.stack([x, y, z], axis=-1)


#: The problem set's camera, K.
CAMERA = PinholeCamera()


def project(points: np.ndarray, camera: PinholeCamera = CAMERA) -> np.ndarray:
    """Pixel coordinates (..., 2) = (u column, v row) of camera-frame points (..., 3) in metres."""
    return camera.project(points)


def project_jacobian(points: np.ndarray, camera: PinholeCamera = CAMERA) -> np.ndarray:
    """d(u, v)/d(x, y, z), shape (..., 2, 3), of ``project`` at points (..., 3)."""
    return camera.jacobian(points)


def unproject(pixels, depth, camera: PinholeCamera = CAMERA) -> np.ndarray:
    """Camera-frame points (..., 3) m of pixels (..., 2) at depths (...) m (``project``⁻¹)."""
    return camera.unproject(pixels, depth)


def silhouette_ellipse(centre, radius: float,
                       camera: PinholeCamera = CAMERA) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The image of a sphere, an ellipse: (centre (..., 2) px, semi-major (...), semi-minor (...)).

    Camera-frame sphere centre c (..., 3) m, ``radius`` r m, square pixels (f = fx; the
    camera's fy must be ±fx). At angle theta from the optical axis, subtending the
    half-angle alpha (sin alpha = r / |c|), the extreme rays of the radial plane meet
    the image at radial distances f tan(theta ∓ alpha) from the principal point, so
    the centre lies at f (tan(theta + alpha) + tan(theta - alpha)) / 2 along the radial
    direction (slightly outside project(c)), the semi-major axis is
    f (tan(theta + alpha) - tan(theta - alpha)) / 2 and the semi-minor axis
    f sin(alpha) / sqrt(cos² theta - sin² alpha).
    """
    c = np.asarray(centre, dtype=float)
    if abs(abs(camera.fy) - abs(camera.fx)) > 1e-9 * abs(camera.fx):
        raise ValueError(f"camera: expected square pixels (|fy| = |fx|), got fx = {camera.fx},"
                         f" fy = {camera.fy}")
    f = abs(camera.fx)
    direction_sign = np.array([np.sign(camera.fx), np.sign(camera.fy)])
    distance = np.linalg.norm(c, axis=-1)
    lateral = np.hypot(c[..., 0], c[..., 1])
    theta, alpha = np.arctan2(lateral, c[..., 2]), np.arcsin(radius / distance)
    radial = 0.5 * f * (np.tan(theta + alpha) + np.tan(theta - alpha))
    direction = np.where(lateral[..., None] > 0, c[..., :2] / np.maximum(lateral, 1e-12)[..., None],
                         0.0)
    principal = np.array([camera.cx, camera.cy])
    centre_px = principal + radial[..., None] * direction * direction_sign
    major = 0.5 * f * (np.tan(theta + alpha) - np.tan(theta - alpha))
    minor = f * np.sin(alpha) / np.sqrt(np.cos(theta) ** 2 - np.sin(alpha) ** 2)
    return centre_px, major, minor


def sphere_extent(centre, radius: float, camera: PinholeCamera = CAMERA) -> np.ndarray:
    """Exact pixel extent (..., 4) = (u_min, u_max, v_min, v_max) of a sphere's image.

    Camera-frame centres (..., 3) m, z > r; ``camera`` with fx, fy > 0. The extreme rays
    in the x–z (y–z) plane are the tangents from the camera centre to the circle of
    radius r around (x, z) ((y, z)): angles atan2(x, z) ± asin(r / |(x, z)|). Not
    clipped to the image.
    """
    c = np.asarray(centre, dtype=float)
    out = []
    for lateral, focal, principal in ((c[..., 0], camera.fx, camera.cx),
                                      (c[..., 1], camera.fy, camera.cy)):
        mid = np.arctan2(lateral, c[..., 2])
        spread = np.arcsin(np.minimum(radius / np.hypot(lateral, c[..., 2]), 1.0))
        out += [focal * np.tan(mid - spread) + principal, focal * np.tan(mid + spread) + principal]
    return np.stack(out, axis=-1)


def robust_line(x: np.ndarray, y: np.ndarray, intercept: bool = True,
                rounds: int = 4) -> tuple[np.ndarray, np.ndarray]:
    """Least-squares y = a x (+ b), ``rounds`` times: fit the inliers, then keep the points
    within 4 robust sigmas (1.4826 times their median absolute residual) of that fit.

    x, y (N,); ``rounds=0`` is plain least squares over all points. Returns (coefficients
    (2,) = (a, b) (b = 0 without ``intercept``), the last inlier mask (N,) bool).
    """
    keep = np.ones(len(x), dtype=bool)
    design = np.stack([x, np.ones_like(x)] if intercept else [x], axis=1)
    if rounds == 0:
        coef = np.linalg.lstsq(design, y, rcond=None)[0]
    for _ in range(rounds):  # fit the inliers, then find them again
        coef = np.linalg.lstsq(design[keep], y[keep], rcond=None)[0]
        residual = y - design @ coef
        sigma = 1.4826 * np.median(np.abs(residual[keep])) + 1e-9
        keep = np.abs(residual) <= 4.0 * sigma
    coef = np.append(coef, 0.0) if not intercept else coef
    return coef, keep


def fit_pinhole(pixels, points, rounds: int = 0) -> tuple[PinholeCamera, np.ndarray]:
    """Fit u = fx x / z + cx and v = fy y / z + cy to pixels (N, 2) of points (N, 3) m.

    Each axis is a line in x / z (y / z), fitted by :func:`robust_line` (``rounds`` of
    4-sigma rejection; 0: plain least squares). Returns (camera, inliers (N, 2) bool: of
    the u fit and of the v fit). N >= 2 and z != 0 are the caller's to ensure.
    """
    uv, p = np.asarray(pixels, dtype=float), np.asarray(points, dtype=float)
    (fx, cx), in_u = robust_line(p[:, 0] / p[:, 2], uv[:, 0], rounds=rounds)
    (fy, cy), in_v = robust_line(p[:, 1] / p[:, 2], uv[:, 1], rounds=rounds)
    return (PinholeCamera(fx=float(fx), fy=float(fy), cx=float(cx), cy=float(cy)),
            np.stack([in_u, in_v], axis=-1))


#: (u_L, v_L, d_L) -> right-image pixel (u_R, v_R) = (u_L - d_L, v_L).
RIGHT_IMAGE_MAP = np.array([[1.0, 0.0, -1.0], [0.0, 1.0, 0.0]])


def to_right_image(mean, cov=None):
    """Map stereo measurement means (..., 3) and covariances (..., 3, 3) to the right image.

    z_R = (u_R, v_R) = (u_L - d_L, v_L) = M z with M = ``RIGHT_IMAGE_MAP`` (2, 3); the
    covariance maps as M S Mᵀ (exact: the map is linear). Returns ``mean_R (..., 2)`` and,
    when ``cov`` is given, ``(mean_R, cov_R (..., 2, 2))``.
    """
    mean = check_shape("mean", mean, (3,), allow_batch=True)
    mean_right = mean @ RIGHT_IMAGE_MAP.T
    if cov is None:
        return mean_right
    cov = check_shape("cov", cov, (3, 3), allow_batch=True)
    return mean_right, RIGHT_IMAGE_MAP @ cov @ RIGHT_IMAGE_MAP.T
