"""The course's starter scripts and notebooks, replayed call by call (their public
interface and simulation recipe), and ``pset4 data`` writing the course's own Q2E and Q3D files.

The references here are written out independently: a plain loop of the starter's recipe
with ``np.random.seed`` and ``np.random.multivariate_normal`` and its own projection
through K, filterpy's Kalman filters, and torch's own slicing for the sampler.
"""

import os
import subprocess
import sys
from pathlib import Path

import matplotlib

from stages import p2_mono as p2_stage
from stages import p3_stereo as p3_stage

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402
import pytest  # noqa: E402

import p2  # noqa: E402
import p3  # noqa: E402
import pset4.paths  # noqa: E402

ROOT = Path(__file__).resolve().parents[1]
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
DT = 0.1
A = np.block([[np.eye(3), DT * np.eye(3)], [np.zeros((3, 3)), 0.8 * np.eye(3)]])
Q = np.diag([0.0, 0.0, 0.0, 0.05, 0.05, 0.05])
R_MONO = np.diag([5.0, 5.0])
R_STEREO = np.array([[5.0, 0.0, 5.0], [0.0, 5.0, 0.0], [5.0, 0.0, 10.0]])
P0 = np.array([0.5, 0.0, 5.0])


def mono_h(x):
    """(u, v) = first two entries of K p over its third."""
    p = K @ x[:3]
    return p[:2] / p[2]


def stereo_h(x):
    """(u_L, v_L, d_L): the left pixel and u_L - u_R, the right camera at +0.2 m along x."""
    left = K @ x[:3]
    right = K @ (x[:3] - np.array([0.2, 0.0, 0.0]))
    return np.array([left[0] / left[2], left[1] / left[2], left[0] / left[2] - right[0] / right[2]])


def recipe(seed, h, R, T=100):
    """The starter's simulation as a plain loop on numpy's seeded global generator."""
    np.random.seed(seed)  # noqa: NPY002 (the starter's own call)
    x = np.concatenate([P0, np.zeros(3)])
    states = [x]
    observations = [h(x) + np.random.multivariate_normal(np.zeros(len(R)), R)]  # noqa: NPY002
    for _ in range(1, T):
        w = np.random.multivariate_normal(np.zeros(6), Q)  # noqa: NPY002
        x = A @ x + w
        v = np.random.multivariate_normal(np.zeros(len(R)), R)  # noqa: NPY002
        states.append(x)
        observations.append(h(x) + v)
    return np.array(states), np.array(observations)


@pytest.fixture
def global_rng():
    """Leave numpy's global generator as the test found it."""
    state = np.random.get_state()  # noqa: NPY002
    yield
    np.random.set_state(state)  # noqa: NPY002


# --------------------------------------------------------------------------- problem 2


def test_q2_static_methods_and_shapes():
    Q2 = p2.Q2_solution
    np.testing.assert_array_equal(Q2.system_matrix(), A)
    np.testing.assert_array_equal(Q2.process_noise_covariance(), Q)
    np.testing.assert_array_equal(Q2.observation_noise_covariance(), R_MONO)
    x = np.array([0.3, -0.1, 4.0, 0.1, 0.2, 0.3])
    assert Q2.observation(x).shape == (2,)
    np.testing.assert_allclose(Q2.observation(x), mono_h(x), rtol=1e-13)
    assert Q2.observation_state_jacobian(x).shape == (2, 6)


@pytest.mark.parametrize("module, seed, h, R", [(p2, 402, mono_h, R_MONO),
                                                (p3, 315, stereo_h, R_STEREO)])
def test_seeded_global_simulation_follows_the_starters_recipe(global_rng, module, seed, h, R):
    solution = module.Q3_solution() if module is p3 else module.Q2_solution()
    np.random.seed(seed)  # noqa: NPY002 (what the starter's script does)
    states, observations = solution.simulation()
    after = np.random.rand()  # noqa: NPY002 (the same number of draws as the recipe)
    expected_states, expected_observations = recipe(seed, h, R)
    expected_after = np.random.rand()  # noqa: NPY002
    assert states.shape == (100, 6) and observations.shape == (100, len(R))
    np.testing.assert_array_equal(states, expected_states)
    np.testing.assert_allclose(observations, expected_observations, rtol=0, atol=1e-12)
    assert after == expected_after
    np.testing.assert_array_equal(states[0], np.concatenate([P0, np.zeros(3)]))  # not sampled


def test_explicit_generator_uses_the_same_recipe():
    rng = np.random.default_rng(5)
    states, observations = p2.Q2_solution(np.random.default_rng(5)).simulation(20)
    x = np.concatenate([P0, np.zeros(3)])
    expected = [mono_h(x) + rng.multivariate_normal(np.zeros(2), R_MONO)]
    for t in range(1, 20):
        x = A @ x + rng.multivariate_normal(np.zeros(6), Q)
        np.testing.assert_array_equal(states[t], x)
        expected.append(mono_h(x) + rng.multivariate_normal(np.zeros(2), R_MONO))
    np.testing.assert_allclose(observations, expected, rtol=0, atol=1e-12)
    # An int seeds a generator of its own: the same seed, the same run.
    np.testing.assert_array_equal(p2.Q2_solution(3).simulation(5)[1],
                                  p2.Q2_solution(3).simulation(5)[1])


def test_q2_ekf_returns_the_four_arrays_of_the_starter(global_rng):
    from filterpy.kalman import ExtendedKalmanFilter

    np.random.seed(402)  # noqa: NPY002
    solution = p2.Q2_solution()
    states, observations = solution.simulation(T=100)
    filtered = solution.EKF(observations[1:])
    assert isinstance(filtered, tuple) and len(filtered) == 4
    assert all(isinstance(a, np.ndarray) for a in filtered)
    means, covs, obs_means, obs_covs = filtered
    assert means.shape == (99, 6) and covs.shape == (99, 6, 6)
    assert obs_means.shape == (99, 2) and obs_covs.shape == (99, 2, 2)
    # The starter's EKF: x_0 ~ N((p0, 0), blockdiag(0.01 I3, 0)).
    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=2)
    ekf.x, ekf.P = np.concatenate([P0, np.zeros(3)]), np.diag([0.01] * 3 + [0.0] * 3)
    ekf.F, ekf.Q, ekf.R = A, Q, R_MONO
    for t, z in enumerate(observations[1:]):
        ekf.predict()
        ekf.update(z, p2.Q2_solution.observation_state_jacobian, mono_h)
        np.testing.assert_allclose(means[t], ekf.x, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(covs[t], ekf.P, rtol=1e-8, atol=1e-12)


def test_q3_overrides_the_model_and_keeps_the_filter(global_rng):
    Q3 = p3.Q3_solution
    assert issubclass(Q3, p2.Q2_solution)
    np.testing.assert_array_equal(Q3.observation_noise_covariance(), R_STEREO)
    x = np.array([0.3, -0.1, 4.0, 0.1, 0.2, 0.3])
    np.testing.assert_allclose(Q3.observation(x), stereo_h(x), rtol=1e-12)
    assert Q3.observation_state_jacobian(x).shape == (3, 6)
    np.random.seed(315)  # noqa: NPY002
    solution = Q3()
    _, observations = solution.simulation()
    means, covs, obs_means, obs_covs = solution.EKF(observations[1:])
    assert means.shape == (99, 6) and covs.shape == (99, 6, 6)
    assert obs_means.shape == (99, 3) and obs_covs.shape == (99, 3, 3)


# --------------------------------------------------------------------------- plot_helper


def test_plot_helper_draws_on_an_agg_axis(global_rng):
    from plot_helper import draw_2d, draw_3d

    np.random.seed(402)  # noqa: NPY002
    solution = p2.Q2_solution()
    _, observations = solution.simulation()
    means, covs, obs_means, obs_covs = solution.EKF(observations[1:])
    fig, ax = plt.subplots()
    patch = draw_2d(ax, obs_covs[10], obs_means[10])
    assert patch in ax.patches
    np.testing.assert_allclose(patch.center, obs_means[10])
    fig3 = plt.figure()
    ax3 = fig3.add_subplot(projection="3d")
    wire = draw_3d(ax3, covs[10, :3, :3], means[10, :3])
    points = np.concatenate(wire._segments3d)
    np.testing.assert_allclose(points.mean(axis=0), means[10, :3], atol=0.1)
    plt.close(fig)
    plt.close(fig3)


# --------------------------------------------------------------------------- problem 4


def test_q4_kf_signature_with_a_known_r(monkeypatch):
    from filterpy.kalman import KalmanFilter

    from p4 import Q4_solution

    R = np.diag([0.01, 0.02, 0.04])
    monkeypatch.setattr(Q4_solution, "observation_noise_covariance", staticmethod(lambda: R))
    rng = np.random.default_rng(8)
    truth = np.concatenate([P0, np.zeros(3)]) + np.cumsum(rng.normal(0, 0.05, (31, 6)), axis=0)
    observations = truth[1:, :3] + rng.multivariate_normal(np.zeros(3), R, 30)
    mu_0, sigma_0 = np.concatenate([P0, np.zeros(3)]), np.diag([0.01] * 3 + [0.0] * 3)
    solution = Q4_solution()
    means, covs, obs_means, obs_covs = solution.KF(observations, mu_0, sigma_0, False)
    assert means.shape == (31, 6) and covs.shape == (31, 6, 6)
    assert obs_means.shape == (30, 3) and obs_covs.shape == (30, 3, 3)
    np.testing.assert_array_equal(means[0], mu_0)
    np.testing.assert_array_equal(covs[0], sigma_0)
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x, kf.P, kf.F, kf.Q, kf.R, kf.H = mu_0.copy(), sigma_0.copy(), A, Q, R, np.eye(3, 6)
    for t, z in enumerate(observations):
        kf.predict()
        kf.update(z)
        np.testing.assert_allclose(means[t + 1], kf.x, rtol=1e-9, atol=1e-10)
        np.testing.assert_allclose(covs[t + 1], kf.P, rtol=1e-8, atol=1e-12)
    # remove_outliers=True drops a planted outlier: that step only predicts.
    monkeypatch.setattr(Q4_solution, "outlier_gate", staticmethod(lambda: 16.27))
    bad = observations.copy()
    bad[12] += 5.0
    means_g, covs_g, _, _ = solution.KF(bad, mu_0, sigma_0, True)
    np.testing.assert_allclose(means_g[13], A @ means_g[12])
    np.testing.assert_allclose(covs_g[13], A @ covs_g[12] @ A.T + Q, rtol=1e-12)


# --------------------------------------------------------------------------- problem 1

P1_SCRIPT = """
import sys
sys.modules["common"] = None  # the notebook runs without the package installed
import torch
from problems import StereoRandomFlip, bilinear_sampler, generate_image_left, generate_image_right
torch.manual_seed(0)
img = torch.rand(2, 3, 4, 9)  # 0-1 coordinates: disp 0.5 is (W - 1) / 2 = 4 pixels
out = bilinear_sampler(img, torch.ones_like(img) * 0.5)  # the starter's own test
assert out.shape == img.shape, out.shape
assert torch.equal(out[..., :5], img[..., 4:]), "half the 0-1 range to the left"
assert torch.all(out[..., 5:] == 0), "zeros enter from the border"
disp = torch.full((2, 1, 4, 9), 0.25)
assert torch.equal(generate_image_right(img, disp)[..., :7], img[..., 2:])
assert torch.equal(generate_image_left(img, disp)[..., 2:], img[..., :7])
left, right = StereoRandomFlip()._flip(img[0], img[1])
assert torch.equal(left, img[1].flip(-1)) and torch.equal(right, img[0].flip(-1))
out = StereoRandomFlip(probability=1.0)({"left_image": img[0], "right_image": img[1]})
assert torch.equal(out["left_image"], img[1].flip(-1))
try:
    bilinear_sampler(img, torch.zeros(2, 2, 4, 9))
except ValueError as error:
    assert "disp: expected shape" in str(error), error
else:
    raise AssertionError("no ValueError for a disparity of 2 channels")
print("ok")
"""


def test_p1_problems_imports_inside_p1_without_common():
    """The course's notebook: ``from problems import ...`` from inside p1/, with no
    PYTHONPATH and a ``common`` that cannot be imported."""
    env = {"PATH": os.environ.get("PATH", ""), "PYTHONDONTWRITEBYTECODE": "1",
           "OMP_NUM_THREADS": "1"}
    result = subprocess.run([sys.executable, "-c", P1_SCRIPT], cwd=ROOT / "p1",
                            capture_output=True, text=True, env=env, timeout=120)
    assert result.returncode == 0, result.stderr[-2000:]
    assert result.stdout.strip() == "ok"


def test_bilinear_sampler_takes_one_disparity_per_channel():
    import torch

    from p1.problems import bilinear_sampler

    torch.manual_seed(1)
    img = torch.rand(2, 3, 5, 11)  # disp 0.5 is (W - 1) / 2 = 5 pixels
    out = bilinear_sampler(img, torch.ones_like(img) * 0.5)
    torch.testing.assert_close(out[..., :6], img[..., 5:])
    assert torch.all(out[..., 6:] == 0)
    disp = torch.zeros_like(img)
    disp[:, 1] = 0.1  # channel 1 shifts by one pixel, the others stay
    out = bilinear_sampler(img, disp)
    torch.testing.assert_close(out[:, 0], img[:, 0])
    torch.testing.assert_close(out[:, 1, :, :10], img[:, 1, :, 1:])


class StarterFlip:
    """The starter's StereoRandomFlip, written out: numpy's global coin, torchvision's mirror."""

    def __init__(self):
        from torchvision import transforms

        self.transform = transforms.RandomHorizontalFlip(p=1)

    def __call__(self, datum):
        if np.random.rand() < 0.5:  # noqa: NPY002 (the starter's own call)
            return {"left_image": self.transform(datum["right_image"]),
                    "right_image": self.transform(datum["left_image"])}
        return datum


def test_stereo_random_flip_follows_numpys_seed_as_the_starter_does(global_rng):
    import torch
    from torchvision import transforms

    from p1.problems import StereoRandomFlip

    left, right = torch.rand(3, 4, 6), torch.rand(3, 4, 6)
    datum = {"left_image": left, "right_image": right}
    flip = StereoRandomFlip()
    assert isinstance(flip.transform, transforms.RandomHorizontalFlip) and flip.transform.p == 1
    np.random.seed(0)  # noqa: NPY002
    torch.manual_seed(123)  # torch's seed must not matter
    flipped = [k for k in range(1, 11) if flip(datum) is not datum]
    assert flipped == [5, 7, 10]
    starter = StarterFlip()
    for seed in (0, 1, 2):
        np.random.seed(seed)  # noqa: NPY002
        ours = [flip(datum) for _ in range(30)]
        np.random.seed(seed)  # noqa: NPY002
        theirs = [starter(datum) for _ in range(30)]
        for a, b in zip(ours, theirs):
            assert torch.equal(a["left_image"], b["left_image"])
            assert torch.equal(a["right_image"], b["right_image"])


# --------------------------------------------------------------------------- pset4 data


def test_pset4_data_writes_the_courses_q2e_and_q3d(tmp_path, monkeypatch, global_rng):
    monkeypatch.setattr(pset4.paths, "DATA_DIR", tmp_path)
    p2_stage.generate_data()
    p3_stage.generate_data(directory=tmp_path)
    for name, seed, h, R in (("Q2E", 402, mono_h, R_MONO), ("Q3D", 315, stereo_h, R_STEREO)):
        states = np.load(tmp_path / f"{name}_state.npy")
        measurements = np.load(tmp_path / f"{name}_measurement.npy")
        expected_states, expected_measurements = recipe(seed, h, R)
        assert states.shape == (99, 6) and measurements.shape == (99, len(R))
        assert states.dtype == measurements.dtype == np.float64
        np.testing.assert_array_equal(states, expected_states[1:])  # rows t = 1..99
        np.testing.assert_allclose(measurements, expected_measurements[1:], rtol=0, atol=1e-12)
    assert p2.DATA_SEED == 402 and p3.DATA_SEED == 315


def test_writing_the_data_leaves_the_global_generator_alone(tmp_path, monkeypatch, global_rng):
    monkeypatch.setattr(pset4.paths, "DATA_DIR", tmp_path)
    np.random.seed(9)  # noqa: NPY002
    expected = np.random.rand()  # noqa: NPY002
    np.random.seed(9)  # noqa: NPY002
    p2_stage.generate_data()
    p3_stage.generate_data(directory=tmp_path)
    assert np.random.rand() == expected  # noqa: NPY002
