"""common.camera: one projection/back-projection pair, the sphere's image, the mapping's fit.

References: finite differences for the Jacobian; the projections of points sampled on
the sphere's surface for its image (extent and ellipse), independent of the tangent-cone
formulas; noise-free synthetic data for the fit.
"""

import numpy as np
import pytest
import torch
from hypothesis import given, settings
from hypothesis import strategies as st

from common.camera import (
    CAMERA,
    K,
    PinholeCamera,
    fit_pinhole,
    project,
    project_jacobian,
    silhouette_ellipse,
    sphere_extent,
    unproject,
)

cameras = st.builds(PinholeCamera,
                    fx=st.floats(100, 2000), fy=st.sampled_from([1, -1]).map(float),
                    cx=st.floats(-500, 500), cy=st.floats(-500, 500)).map(
    lambda c: PinholeCamera(c.fx, c.fy * c.fx, c.cx, c.cy))
points = st.tuples(st.floats(-5, 5), st.floats(-5, 5), st.floats(0.1, 50)).map(np.array)


def test_the_default_camera_is_k():
    np.testing.assert_array_equal(CAMERA.matrix(), K)
    assert PinholeCamera.from_mapping({"fx": 500, "fy": 500, "cx": 320, "cy": 240, "k": 1}) \
        == CAMERA
    assert CAMERA.as_dict() == {"fx": 500.0, "fy": 500.0, "cx": 320.0, "cy": 240.0}


@settings(max_examples=40, deadline=None)
@given(cameras, points)
def test_unproject_inverts_project_and_matches_the_matrix(camera, p):
    pixels = camera.project(p)
    homogeneous = camera.matrix() @ p
    np.testing.assert_allclose(pixels, homogeneous[:2] / homogeneous[2], rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(camera.unproject(pixels, p[2]), p, rtol=1e-9, atol=1e-9)


@settings(max_examples=30, deadline=None)
@given(cameras, points)
def test_jacobian_matches_central_differences(camera, p):
    h = 1e-6 * max(1.0, abs(p[2]))
    numeric = np.stack([(camera.project(p + h * e) - camera.project(p - h * e)) / (2 * h)
                        for e in np.eye(3)], axis=-1)
    np.testing.assert_allclose(camera.jacobian(p), numeric, rtol=1e-5, atol=1e-5)


def test_module_functions_use_k_and_batch():
    p = np.random.default_rng(0).normal(size=(4, 5, 3)) + [0, 0, 6]
    np.testing.assert_array_equal(project(p), CAMERA.project(p))
    np.testing.assert_array_equal(project_jacobian(p), CAMERA.jacobian(p))
    np.testing.assert_allclose(unproject(project(p), p[..., 2]), p)


def test_back_project_takes_tensors():
    camera = PinholeCamera(480.0, -510.0, 300.0, 250.0)
    u, v, z = torch.tensor([10.0, 400.0]), torch.tensor([20.0, 300.0]), torch.tensor([2.0, 7.0])
    x, y = camera.back_project(u, v, z)
    assert isinstance(x, torch.Tensor)
    np.testing.assert_allclose(camera.project(torch.stack([x, y, z], -1).numpy()),
                               torch.stack([u, v], -1).numpy(), rtol=1e-5)


def _surface_pixels(centre, radius, camera, n=200_000):
    """Projections of n points spread over the sphere's surface (the visible and hidden
    sides project into the same silhouette)."""
    d = np.random.default_rng(1).normal(size=(n, 3))
    return camera.project(centre + radius * d / np.linalg.norm(d, axis=1, keepdims=True))


@pytest.mark.parametrize("centre", [(0.0, 0.0, 3.0), (1.2, -0.7, 2.5), (-2.0, 1.5, 4.0)])
@pytest.mark.parametrize("camera", [CAMERA, PinholeCamera(500.0, -500.0, 320.0, 240.0)])
def test_sphere_image_against_projected_surface_points(centre, camera):
    centre, radius = np.array(centre), 0.2
    pixels = _surface_pixels(centre, radius, camera)
    if camera.fy > 0:  # the extent formula is for fx, fy > 0
        extent = sphere_extent(centre, radius, camera)
        sampled = [pixels[:, 0].min(), pixels[:, 0].max(), pixels[:, 1].min(), pixels[:, 1].max()]
        np.testing.assert_allclose(sampled, extent, atol=0.05)
        assert sampled[0] >= extent[0] - 1e-9 and sampled[1] <= extent[1] + 1e-9
    ellipse_centre, major, minor = silhouette_ellipse(centre, radius, camera)
    offset = pixels - ellipse_centre
    radial = centre[:2] * np.sign([camera.fx, camera.fy])
    axis = radial / np.linalg.norm(radial) if np.linalg.norm(radial) else np.array([1.0, 0.0])
    along, across = offset @ axis, offset @ np.array([-axis[1], axis[0]])
    level = (along / major) ** 2 + (across / minor) ** 2
    assert level.max() == pytest.approx(1.0, abs=2e-3)  # every point inside, the rim reached


def test_silhouette_refuses_non_square_pixels():
    with pytest.raises(ValueError, match="square pixels"):
        silhouette_ellipse([0, 0, 3.0], 0.2, PinholeCamera(500.0, 400.0, 320.0, 240.0))


@settings(max_examples=25, deadline=None)
@given(cameras, st.integers(0, 2**32 - 1))
def test_fit_recovers_the_camera_despite_outliers(camera, seed):
    rng = np.random.default_rng(seed)
    p = rng.uniform([-2, -2, 1], [2, 2, 10], size=(200, 3))
    pixels = camera.project(p)
    exact, inliers = fit_pinhole(pixels, p)
    assert inliers.all()
    for key, value in camera.as_dict().items():
        assert getattr(exact, key) == pytest.approx(value, rel=1e-8, abs=1e-6)
    wrong = rng.random(200) < 0.1
    pixels[wrong] += rng.uniform(50, 300, size=(wrong.sum(), 2))
    robust, inliers = fit_pinhole(pixels, p, rounds=4)
    for key, value in camera.as_dict().items():
        assert getattr(robust, key) == pytest.approx(value, rel=1e-6, abs=1e-4)
    assert not inliers[wrong].any()
