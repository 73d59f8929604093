"""Property-based tests of p2, p3 and ``run_filter``: shapes, dtypes, NaN/inf, scales, PSD-ness.

Each property states the correct result (an independent projection through K, central
differences, filterpy's EKF) or a ``ValueError`` naming the argument, the expected and the
actual value. The example counts come from the hypothesis profile (tests/conftest.py).
"""

import tempfile
from pathlib import Path

import numpy as np
import pytest
from filterpy.kalman import ExtendedKalmanFilter
from hypothesis import assume, given
from hypothesis import strategies as st
from hypothesis.extra.numpy import arrays

import p2
import p3
from common import process
from common.kalman import FilterDivergenceError, gate_threshold, run_filter
from pset4.errors import BadInputError
from stages import p2_mono as p2_stage
from stages import p3_stereo as p3_stage

Q2, Q3 = p2.Q2_solution, p3.Q3_solution
K = np.array([[500.0, 0.0, 320.0], [0.0, 500.0, 240.0], [0.0, 0.0, 1.0]])
X0 = process.INITIAL_MEAN
STARTER_P0 = np.diag([0.01] * 3 + [0.0] * 3)

finite = st.floats(-50, 50, allow_nan=False, allow_infinity=False)
depth = st.floats(0.05, 1e3, allow_nan=False, allow_infinity=False)
non_finite = st.sampled_from([np.nan, np.inf, -np.inf])
batch_shapes = st.lists(st.integers(1, 3), min_size=0, max_size=2).map(tuple)


@st.composite
def states_in_front(draw, shape=()):
    """States (*shape, 6) with finite x, y, velocities and depth z in [0.05, 1000] m."""
    x = draw(arrays(np.float64, shape + (6,), elements=finite))
    x[..., 2] = draw(arrays(np.float64, shape, elements=depth))
    return x


def projection(x):
    """(u, v) and the stereo (u_L, v_L, d_L) through K, written out; x (..., 6)."""
    p = x[..., :3] @ K.T
    u, v = p[..., 0] / p[..., 2], p[..., 1] / p[..., 2]
    return np.stack([u, v], -1), np.stack([u, v, 500.0 * 0.2 / x[..., 2]], -1)


# --------------------------------------------------------------------------- the models


@given(batch_shapes.flatmap(lambda shape: states_in_front(shape)), st.sampled_from([Q2, Q3]))
def test_observation_is_the_projection_with_its_shape(x, model):
    mono, stereo = projection(x)
    expected = mono if model is Q2 else stereo
    h = model.observation(x)
    assert h.shape == x.shape[:-1] + (expected.shape[-1],) and h.dtype == np.float64
    np.testing.assert_allclose(h, expected, rtol=1e-12, atol=1e-9)
    H = model.observation_state_jacobian(x)
    assert H.shape == x.shape[:-1] + (expected.shape[-1], 6) and H.dtype == np.float64
    assert np.all(H[..., 3:] == 0)


@given(states_in_front(), st.sampled_from([Q2, Q3]))
def test_jacobian_matches_central_differences(x, model):
    step = 1e-6 * x[2]
    numeric = np.stack([(model.observation(x + step * e) - model.observation(x - step * e))
                        / (2 * step) for e in np.eye(6)], axis=1)
    scale = np.abs(model.observation_state_jacobian(x)).max()
    np.testing.assert_allclose(model.observation_state_jacobian(x), numeric, rtol=1e-5,
                               atol=1e-6 * scale)


@given(states_in_front(), st.integers(0, 2), non_finite, st.sampled_from([Q2, Q3]),
       st.booleans())
def test_non_finite_positions_are_refused(x, axis, bad, model, jacobian):
    x[axis] = bad
    function = model.observation_state_jacobian if jacobian else model.observation
    message = r"x: expected (finite positions|every point in front)"
    with pytest.raises(ValueError, match=message):
        function(x)


@given(states_in_front(), st.floats(-1e6, 0.0), st.sampled_from([Q2, Q3]))
def test_points_behind_the_camera_are_refused(x, z, model):
    x[2] = z
    with pytest.raises(ValueError, match=r"x: expected every point in front of the camera "
                                         r"\(z > 0\), got z = "):
        model.observation(x)


@given(st.floats(1e-320, 1e-160), st.sampled_from([Q2, Q3]))
def test_depth_so_small_that_the_jacobian_overflows_is_refused(z, model):
    x = np.array([1.0, 1.0, z, 0, 0, 0])
    with pytest.raises(ValueError, match=r"x: expected a point far enough .* got depth z = "):
        model.observation_state_jacobian(x)


@given(st.integers(0, 9).filter(lambda n: n != 6), st.sampled_from([Q2, Q3]))
def test_a_state_of_the_wrong_size_or_kind_is_refused(size, model):
    with pytest.raises(ValueError, match=rf"x: expected shape \(\.\.\., 6\), got \({size},\)"):
        model.observation(np.ones(size))
    with pytest.raises(ValueError, match=r"x: expected an array of real numbers, got str"):
        model.observation_state_jacobian("a state")


def test_noise_covariances_are_symmetric_psd():
    for R in (Q2.observation_noise_covariance(), Q3.observation_noise_covariance(),
              p3.stereo_noise_covariance(2.5), Q2.process_noise_covariance()):
        np.testing.assert_array_equal(R, R.T)
        assert np.linalg.eigvalsh(R).min() >= 0


# --------------------------------------------------------------------------- simulation


@given(st.integers(1, 40), st.sampled_from([Q2, Q3]), st.integers(0, 2**32 - 1))
def test_simulation_shapes_and_dynamics(T, model, seed):
    states, observations = model(np.random.default_rng(seed)).simulation(T)
    m = model.observation_noise_covariance().shape[0]
    assert states.shape == (T, 6) and observations.shape == (T, m)
    assert states.dtype == observations.dtype == np.float64
    np.testing.assert_array_equal(states[0], X0)
    A = model.system_matrix()
    # Noise enters the velocity only: p_t = p_{t-1} + dt v_{t-1} to rounding.
    np.testing.assert_allclose(states[1:, :3], (states[:-1] @ A.T)[:, :3], rtol=0, atol=1e-12)


@given(st.one_of(st.integers(-5, 0), st.floats(-1, 100), st.just("100"), st.just(None),
                 st.just(True)))
def test_simulation_refuses_a_bad_number_of_steps(T):
    assume(not (isinstance(T, int) and not isinstance(T, bool) and T >= 1))
    with pytest.raises(ValueError, match=r"T: expected an integer number of steps >= 1"):
        Q2(0).simulation(T)


@pytest.mark.parametrize("model", [Q2, Q3])
@pytest.mark.parametrize("rng", [True, False, "abc", 1.5, -1, np.float64(3.0), [1, 2]])
def test_a_bad_rng_is_refused_naming_rng(model, rng):
    with pytest.raises(ValueError, match=r"^rng: expected None, a numpy Generator or "
                                         r"RandomState, or a seed \(an int >= 0\), got "):
        model(rng)


def test_a_torch_generator_is_refused_naming_rng():
    import torch

    with pytest.raises(ValueError, match=r"^rng: expected .* got Generator"):
        Q2(torch.Generator())


@pytest.mark.parametrize("seed", [0, 7, np.int64(7), np.uint8(3)])
def test_every_kind_of_seed_draws_what_default_rng_draws(seed):
    states = Q2(seed).simulation(5)[0]
    for rng in (np.random.default_rng(int(seed)), np.random.SeedSequence(int(seed))):
        np.testing.assert_array_equal(Q2(rng).simulation(5)[0], states)
    reference = np.random.default_rng(int(seed))
    reference.multivariate_normal(np.zeros(2), Q2.observation_noise_covariance())  # v_0
    w_1 = reference.multivariate_normal(np.zeros(6), Q2.process_noise_covariance())
    np.testing.assert_allclose(states[1], Q2.system_matrix() @ states[0] + w_1)


# --------------------------------------------------------------------------- the EKF


def filterpy_reference(model, observations, cov0):
    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=observations.shape[1])
    ekf.x, ekf.P = X0.copy(), cov0.copy()
    ekf.F, ekf.Q = model.system_matrix(), model.process_noise_covariance()
    ekf.R = model.observation_noise_covariance()
    means, covs = [], []
    for z in observations:
        ekf.predict()
        ekf.update(z, model.observation_state_jacobian, model.observation)
        means.append(ekf.x.copy())
        covs.append(ekf.P.copy())
    return np.array(means), np.array(covs)


@given(st.sampled_from([Q2, Q3]), st.integers(2, 15), st.integers(0, 2**32 - 1),
       st.sampled_from([None, "handout"]))
def test_ekf_equals_filterpy_and_covariances_are_symmetric_psd(model, T, seed, prior):
    _, observations = model(np.random.default_rng(seed)).simulation(T)
    cov0 = STARTER_P0 if prior is None else np.diag([0.1] * 3 + [0.0] * 3)
    kwargs = {} if prior is None else {"sigma_0": p2.HANDOUT_INITIAL_COV}
    means, covs, obs_means, obs_covs = model().EKF(observations[1:], **kwargs)
    ref_means, ref_covs = filterpy_reference(model, observations[1:], cov0)
    np.testing.assert_allclose(means, ref_means, rtol=1e-9, atol=1e-9)
    np.testing.assert_allclose(covs, ref_covs, rtol=1e-7, atol=1e-12)
    for P in (covs, obs_covs):
        np.testing.assert_array_equal(P, np.swapaxes(P, -1, -2))
        values = np.linalg.eigvalsh(P)
        assert np.all(values[..., 0] >= -1e-12 * values[..., -1])


def scaled_model(q_scale, r_scale):
    class Scaled(Q2):
        @staticmethod
        def process_noise_covariance():
            return q_scale * process.process_noise_covariance()

        @staticmethod
        def observation_noise_covariance():
            return r_scale * np.eye(2)

    return Scaled()


def in_front_measurements(steps, seed=0):
    """Measurements (steps, 2) px of a slow loop 4 to 6 m in front, with the real 5 px² noise."""
    t = process.DT * np.arange(1, steps + 1)
    x = np.zeros((steps, 6))
    x[:, 0], x[:, 1], x[:, 2] = np.sin(t / 5), np.cos(t / 7) - 1, 5 + np.sin(t / 3)
    noise = np.random.default_rng(seed).normal(0.0, np.sqrt(5.0), (steps, 2))
    return Q2.observation(x) + noise


def assert_symmetric_psd(covs):
    """Relative asymmetry <= 1e-12 and smallest eigenvalue >= -1e-12 x the largest, per step."""
    scale = np.abs(covs).max(axis=(-2, -1))
    asymmetry = np.abs(covs - np.swapaxes(covs, -1, -2)).max(axis=(-2, -1))
    assert np.all(asymmetry <= 1e-12 * scale), asymmetry.max()
    values = np.linalg.eigvalsh(covs)
    assert np.all(values[..., 0] >= -1e-12 * values[..., -1]), (values[..., 0] /
                                                                values[..., -1]).min()


@given(st.floats(-12, 6), st.floats(-12, 6), st.integers(0, 3))
def test_covariance_stays_symmetric_psd_for_noise_scales_1e_12_to_1e6(log_q, log_r, seed):
    # The filter's Q and R scaled from 1e-12 to 1e6 on measurements of the real sensor:
    # with R = 1e-12 I the unsymmetrised update broke S's positive-definiteness (~t = 360).
    model = scaled_model(10.0**log_q, 10.0**log_r)
    result = run_filter(model, in_front_measurements(600, seed), X0, STARTER_P0)
    assert_symmetric_psd(result.covs)
    assert_symmetric_psd(result.predicted_obs_covs)


@pytest.mark.parametrize("q_scale, r_scale", [(1.0, 1e-12), (1e6, 1e-12), (1e-12, 1e6)])
def test_covariance_stays_symmetric_psd_over_10000_steps(q_scale, r_scale):
    result = run_filter(scaled_model(q_scale, r_scale), in_front_measurements(10_000), X0,
                        STARTER_P0)
    assert result.covs.shape == (10_000, 6, 6)
    assert_symmetric_psd(result.covs)
    assert np.isfinite(result.means).all()


# --------------------------------------------------------------------------- run_filter inputs


def random_covariance(rng, n):
    root = rng.normal(size=(n, n))
    return root @ root.T + 0.1 * np.eye(n)


@given(st.integers(0, 2**32 - 1), st.floats(1e-6, 1e3), st.integers(0, 5))
def test_an_indefinite_prior_is_refused(seed, depth_of_negative, axis):
    rng = np.random.default_rng(seed)
    values, vectors = np.linalg.eigh(random_covariance(rng, 6))
    values[axis] = -depth_of_negative * values.max()
    cov0 = (vectors * values) @ vectors.T
    cov0 = (cov0 + cov0.T) / 2
    z = in_front_measurements(3)
    with pytest.raises(ValueError, match=r"cov0: expected a positive semi-definite matrix "
                                         r"\(eigenvalues >= 0\), got smallest eigenvalue -"):
        run_filter(Q2(), z, X0, cov0)


@given(st.integers(0, 2**32 - 1), st.floats(1e-7, 10.0), st.integers(0, 5), st.integers(0, 5))
def test_an_asymmetric_prior_is_refused(seed, relative, i, j):
    assume(i != j)
    cov0 = random_covariance(np.random.default_rng(seed), 6)
    cov0[i, j] += relative * np.abs(cov0).max()
    with pytest.raises(ValueError, match=r"cov0: expected a symmetric matrix .* got "
                                         r"\|C - Cᵀ\| = "):
        run_filter(Q2(), in_front_measurements(3), X0, cov0)


@given(st.integers(0, 5), st.integers(0, 5), non_finite, st.booleans())
def test_a_non_finite_prior_is_refused(i, j, bad, in_mean):
    mean0, cov0 = X0.copy(), STARTER_P0.copy()
    if in_mean:
        mean0[i] = bad
    else:
        cov0[i, j] = cov0[j, i] = bad
    name = "mean0" if in_mean else "cov0"
    with pytest.raises(ValueError, match=rf"{name}: expected finite values, got "):
        run_filter(Q2(), in_front_measurements(3), mean0, cov0)


@given(st.sampled_from(["Q", "R"]), st.sampled_from(["asymmetric", "indefinite", "nan"]))
def test_bad_model_noise_is_refused_naming_the_matrix(which, how):
    good = {"Q": process.process_noise_covariance(), "R": 5.0 * np.eye(2)}
    bad = good[which].copy()
    if how == "asymmetric":
        bad[3 if which == "Q" else 0, 4 if which == "Q" else 1] = 1.0
    elif how == "indefinite":
        bad[-1, -1] = -1.0
    else:
        bad[-1, -1] = np.nan
    matrices = {**good, which: bad}

    class Bad(Q2):
        @staticmethod
        def process_noise_covariance():
            return matrices["Q"]

        @staticmethod
        def observation_noise_covariance():
            return matrices["R"]

    name = "process_noise_covariance()" if which == "Q" else "observation_noise_covariance()"
    expected = {"asymmetric": "a symmetric matrix", "indefinite": "a positive semi-definite",
                "nan": "finite values"}[how]
    with pytest.raises(ValueError, match=rf"{name.replace('(', '[(]').replace(')', '[)]')}: "
                                         rf"expected {expected}"):
        run_filter(Bad(), in_front_measurements(3), X0, STARTER_P0)


@given(st.sampled_from([(6,), (6, 5), (5, 6), (2, 6, 6, 1)]), st.booleans())
def test_priors_of_the_wrong_shape_are_refused(shape, as_mean):
    z = in_front_measurements(3)
    if as_mean:
        bad = np.zeros(shape[:-1] + (shape[-1] - 1,))
        with pytest.raises(ValueError, match=r"mean0: expected shape \(\.\.\., 6\), got "):
            run_filter(Q2(), z, bad, STARTER_P0)
    else:
        assume(shape != (2, 6, 6, 1))
        with pytest.raises(ValueError, match=r"cov0: expected shape \(\.\.\., 6, 6\), got "):
            run_filter(Q2(), z, X0, np.zeros(shape))
    # A batch of priors that does not match the batch of observations.
    with pytest.raises(ValueError, match=r"mean0, cov0: expected shapes \(6,\) and \(6, 6\), "
                                         r"or a batch \(2,\) like the observations"):
        run_filter(Q2(), np.stack([z, z]), np.tile(X0, (3, 1)), STARTER_P0)


@given(st.integers(0, 4), st.sampled_from([2, 3]))
def test_an_empty_batch_is_refused_clearly(steps, m):
    model = Q2() if m == 2 else Q3()
    with pytest.raises(ValueError, match=rf"observations: expected a batch of at least one "
                                         rf"trajectory .* got shape \(0, {steps}, {m}\)"):
        run_filter(model, np.zeros((0, steps, m)), X0, STARTER_P0)


@given(st.sampled_from([Q2, Q3]), st.sampled_from(["indefinite", "asymmetric", "shape"]))
def test_ekf_names_its_own_argument_sigma_0(model, how):
    sigma_0 = {"indefinite": np.diag([1.0, 1, 1, 0, 0, -1]),
               "asymmetric": np.eye(6) + np.eye(6, k=1), "shape": np.eye(3)}[how]
    _, z = model(0).simulation(4)
    with pytest.raises(ValueError, match=r"^sigma_0: expected "):
        model().EKF(z[1:], sigma_0=sigma_0)


def test_observations_that_are_not_numbers_are_refused():
    with pytest.raises(ValueError, match="observations: expected an array of real numbers"):
        Q2().EKF(np.array([["a", "b"]] * 4))


def filterpy_reference_with_gaps(model, observations, cov0, missing):
    """filterpy's EKF that only predicts at the steps flagged in ``missing``."""
    ekf = ExtendedKalmanFilter(dim_x=6, dim_z=observations.shape[1])
    ekf.x, ekf.P = X0.copy(), cov0.copy()
    ekf.F, ekf.Q = model.system_matrix(), model.process_noise_covariance()
    ekf.R = model.observation_noise_covariance()
    means = []
    for z, gap in zip(observations, missing):
        ekf.predict()
        if not gap:
            ekf.update(z, model.observation_state_jacobian, model.observation)
        means.append(ekf.x.copy())
    return np.array(means)


@pytest.mark.parametrize("model", [Q2, Q3])
def test_masked_rows_of_a_masked_array_are_missing_measurements(model):
    _, observations = model(np.random.default_rng(4)).simulation(25)
    clean = observations[1:]
    z = clean.copy()
    missing = np.zeros(len(z), bool)
    missing[[3, 10, 11, 20]] = True
    z[missing] = z[missing] + 400.0  # wild values under the mask: never to be used
    masked = np.ma.masked_array(z, mask=np.repeat(missing[:, None], z.shape[1], axis=1))
    means = model().EKF(masked)[0]
    np.testing.assert_allclose(means, filterpy_reference_with_gaps(model, z, STARTER_P0, missing),
                               rtol=1e-9, atol=1e-9)
    # A masked array with nothing masked is its data.
    np.testing.assert_allclose(model().EKF(np.ma.masked_array(clean))[0],
                               filterpy_reference(model, clean, STARTER_P0)[0], rtol=1e-9,
                               atol=1e-9)


def test_masked_rows_are_missing_detections_of_the_q4_kf(monkeypatch):
    from filterpy.kalman import KalmanFilter

    import p4

    R = np.diag([0.01, 0.02, 0.04])
    monkeypatch.setattr(p4.Q4_solution, "observation_noise_covariance", staticmethod(lambda: R))
    rng = np.random.default_rng(11)
    z = X0[:3] + np.cumsum(rng.normal(0.0, 0.1, (20, 3)), axis=0)
    missing = np.zeros(20, bool)
    missing[[0, 7, 11]] = True
    z[missing] = 559.0  # wild values under the mask
    masked = np.ma.masked_array(z, mask=np.repeat(missing[:, None], 3, axis=1))
    means = p4.Q4_solution().KF(masked, X0, STARTER_P0, False)[0]
    kf = KalmanFilter(dim_x=6, dim_z=3)
    kf.x, kf.P, kf.H = X0.copy(), STARTER_P0.copy(), np.eye(3, 6)
    kf.F, kf.Q, kf.R = Q2.system_matrix(), Q2.process_noise_covariance(), R
    for t, (row, gap) in enumerate(zip(z, missing)):
        kf.predict()
        if not gap:
            kf.update(row)
        np.testing.assert_allclose(means[t + 1], kf.x, rtol=1e-9, atol=1e-10)


def test_a_partly_masked_row_is_refused_naming_it():
    _, observations = Q2(np.random.default_rng(5)).simulation(6)
    mask = np.zeros(observations[1:].shape, bool)
    mask[2, 0] = True
    with pytest.raises(ValueError, match=r"observations: expected finite values or a whole row "
                                         r"of NaN \(missing\), got \[ *nan .*\] at index \(2,\)"):
        Q2().EKF(np.ma.masked_array(observations[1:], mask=mask))


def test_a_tensor_that_requires_grad_gets_an_error_naming_the_argument():
    import torch

    x = torch.tensor(X0, requires_grad=True)
    with pytest.raises(ValueError, match=r"^x: expected an array of real numbers, got Tensor "
                                         r"\(.*requires grad"):
        Q2.observation(x)
    _, observations = Q2(np.random.default_rng(6)).simulation(4)
    with pytest.raises(ValueError, match=r"^observations: expected an array of real numbers"):
        Q2().EKF(torch.tensor(observations[1:], requires_grad=True))


# --------------------------------------------------------------------------- divergence


@pytest.mark.parametrize("row, runs, trajectory", [(0, None, 0), (5, None, 0), (20, 5, 3)])
def test_an_outlier_that_sends_the_estimate_behind_the_camera_names_step_and_trajectory(
        row, runs, trajectory):
    # u = 1e5 at row k (t = k + 1): that update moves the estimate behind the camera, so
    # the next step (t = k + 2) cannot predict a measurement.
    state = np.random.RandomState(315)
    z = np.stack([Q3(state).simulation(100)[1][1:] for _ in range(runs or 1)])
    z[trajectory, row, 0] = 1e5
    with pytest.raises(FilterDivergenceError) as caught:
        run_filter(Q3(), z if runs else z[0], X0, STARTER_P0)
    error = caught.value
    assert error.step == row + 2 and error.trajectory == trajectory
    text = str(error)
    assert f"step t = {row + 2} of 1..99" in text
    assert (f"trajectory {trajectory} of {runs}" if runs else "the one trajectory") in text
    assert "in front of the camera (z > 0), got z = -" in text
    assert f"the update at step t = {row + 1} (NIS " in text
    # The advice in the message works: the gate rejects the outlier and the filter goes on.
    assert "nis_gate=gate_threshold(3, 0.999) rejects it" in text
    result = run_filter(Q3(), z, X0, STARTER_P0, nis_gate=gate_threshold(3, 0.999))
    assert not result.accepted[trajectory, row] and np.isfinite(result.means).all()


def test_s_not_positive_definite_is_told_apart_from_a_non_finite_prediction():
    class Noiseless(Q2):
        @staticmethod
        def observation_noise_covariance():
            return np.zeros((2, 2))

    with pytest.raises(FilterDivergenceError, match=r"step t = 1 of 1\.\.3 .*S is not positive "
                                                    r"definite") as caught:
        run_filter(Noiseless(), in_front_measurements(3), X0, np.zeros((6, 6)))
    assert caught.value.step == 1

    class Overflowing(Q2):
        @staticmethod
        def observation(x):
            return np.full(np.shape(x)[:-1] + (2,), np.inf)

    class HugeJacobian(Q2):
        @staticmethod
        def observation_state_jacobian(x):
            H = np.zeros(np.shape(x)[:-1] + (2, 6))
            H[..., 0, 0], H[..., 1, 1] = 1e200, 1.0  # S = H P Hᵀ + R overflows to inf
            return H

    for model in (Overflowing(), HugeJacobian()):
        for z in (in_front_measurements(3), np.stack([in_front_measurements(3)] * 2)):
            with pytest.raises(FilterDivergenceError, match=r"step t = 1 .*a non-finite "
                                                            r"predicted measurement") as caught:
                with np.errstate(invalid="ignore", over="ignore"):
                    run_filter(model, z, X0, STARTER_P0)
            assert caught.value.step == 1 and caught.value.trajectory == 0


# --------------------------------------------------------------------------- data files


@given(st.sampled_from([p2, p3]),
       st.sampled_from(["shape", "strings", "nan", "inf", "rows", "garbage", "object"]))
def test_load_data_refuses_bad_files_naming_file_and_command(module, fault):
    m = 2 if module is p2 else 3
    states, measurements = np.zeros((99, 6)), np.full((99, m), 300.0)
    if fault == "shape":
        measurements = np.zeros((99, m + 1))
    elif fault == "strings":
        measurements = np.full((99, m), "a")
    elif fault in ("nan", "inf"):
        states[7, 2] = np.nan if fault == "nan" else np.inf
    elif fault == "rows":
        measurements = measurements[:98]
    with tempfile.TemporaryDirectory() as directory:
        directory = Path(directory)
        names = ("Q2E" if module is p2 else "Q3D") + "_state.npy", \
            ("Q2E" if module is p2 else "Q3D") + "_measurement.npy"
        np.save(directory / names[0], states)
        if fault == "garbage":
            (directory / names[1]).write_bytes(b"not an npy file")
        elif fault == "object":
            np.save(directory / names[1], np.array([{"a": 1}], dtype=object), allow_pickle=True)
        else:
            np.save(directory / names[1], measurements)
        with pytest.raises(BadInputError, match=r"pset4 data") as caught:
            (p2_stage if module is p2 else p3_stage).DATA.load(directory)
        assert caught.value.path.name in names


@given(st.sampled_from([np.float32, np.int64, np.float64]), st.integers(1, 120))
def test_load_data_accepts_real_arrays_as_float64(dtype, rows):
    with tempfile.TemporaryDirectory() as directory:
        directory = Path(directory)
        np.save(directory / "Q3D_state.npy", np.ones((rows, 6), dtype=dtype))
        np.save(directory / "Q3D_measurement.npy", np.ones((rows, 3), dtype=dtype))
        states, measurements = p3_stage.DATA.load(directory)
    assert states.dtype == measurements.dtype == np.float64
    assert states.shape == (rows, 6) and measurements.shape == (rows, 3)


# --------------------------------------------------------------------------- p3 helpers


@given(st.integers(0, 2**32 - 1), batch_shapes)
def test_to_right_image_maps_means_and_psd_covariances(seed, shape):
    rng = np.random.default_rng(seed)
    mean = rng.normal(300, 50, shape + (3,))
    root = rng.normal(size=shape + (3, 3))
    cov = root @ np.swapaxes(root, -1, -2)
    right, right_cov = p3.to_right_image(mean, cov)
    np.testing.assert_allclose(right, np.stack([mean[..., 0] - mean[..., 2], mean[..., 1]], -1))
    # Var(u_R) = Var(u_L) - 2 Cov(u_L, d) + Var(d): the covariance of a linear map.
    np.testing.assert_allclose(right_cov[..., 0, 0], cov[..., 0, 0] - 2 * cov[..., 0, 2]
                               + cov[..., 2, 2], rtol=1e-9, atol=1e-9)
    assert np.all(np.linalg.eigvalsh(right_cov)[..., 0] >= -1e-9 * np.abs(cov).max())
