"""A Rao-Blackwellised particle filter: the reference posterior of problems 2 and 3.

Given the depth trajectory (pz, vz)_{0..t}, the fly's model is linear-Gaussian in the rest
of the state, s = (px, py, vx, vy): the process acts on each axis separately (A and Q are
block-diagonal between (pz, vz) and s), and a pinhole measurement is affine in (px, py)
once pz is known (u = f px / pz + cx, v = f py / pz + cy; the stereo disparity f b / pz does
not involve s at all). So particles carry only (pz, vz), and each particle carries the
exact Kalman posterior N(μ_i, Σ_i) of s given its depth trajectory (Schön, Gustafsson and
Nordlund, "Marginalized particle filters for mixed linear/nonlinear state-space models",
IEEE TSP 2005). A particle's weight is the Kalman filter's marginal likelihood
N(z; C_i μ_i⁻ + c_i, C_i Σ_i⁻ C_iᵀ + R) of the measurement. The bootstrap filter of
:mod:`common.particle` samples all six dimensions; sampling two removes the sampling
error of the four linear ones (the Rao-Blackwell theorem) and keeps the weights far more
even, since one pixel says little about depth.

The filter is generic in the *model* of :mod:`common.kalman`; it checks the structure it
relies on (the block-diagonal A, Q and prior; h affine in s given the rest) and refuses
a model without it. Arrays are component-major, (k, M) and (k, k, M) over M = runs x
particles, so every operation is a pass over contiguous memory. Each run draws from its
own stream, spawned from one seed.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.checks import check_covariance, check_finite, check_shape
from common.kalman import check_model, check_observations
from common.particle import effective_sample_size, noise_factor, systematic_resample

#: The sampled ("nonlinear") state components, (pz, vz), and the Kalman ("linear") ones,
#: (px, py, vx, vy), of the fly's state (px, py, pz, vx, vy, vz).
SAMPLED = (2, 5)
LINEAR = (0, 1, 3, 4)


@dataclass(frozen=True)
class ReferenceResult:
    """Per-step output of :func:`rao_blackwellised_filter`; leading (...,) is the batch.

    means (..., N, n) and covs (..., N, n, n): the posterior mean and covariance after step
    t = 1..N (mixture moments: the particles' Kalman covariances plus the spread of their
    means). effective_sizes (..., N): 1 / sum(w²) after the update.
    """

    means: np.ndarray
    covs: np.ndarray
    effective_sizes: np.ndarray


def check_conditionally_linear(model, cov0, sampled=SAMPLED, linear=LINEAR,
                               probe=None) -> None:
    """Refuse (``ValueError``) a model whose structure the filter does not have.

    A, Q and ``cov0`` (n, n) must have zero blocks between ``sampled`` and ``linear``
    indices, and h must be affine in the linear components at the states ``probe``
    (k, n) (default: a few points around (0.5, 0, 5), in front of the camera).
    """
    A, Q, _ = check_model(model)
    s, lin = np.asarray(sampled), np.asarray(linear)
    for name, matrix in (("system_matrix()", A), ("process_noise_covariance()", Q),
                         ("cov0", cov0)):
        coupling = max(np.abs(matrix[np.ix_(s, lin)]).max(), np.abs(matrix[np.ix_(lin, s)]).max())
        if coupling > 0:
            raise ValueError(f"{name}: expected no coupling between the sampled components "
                             f"{tuple(sampled)} and the linear ones {tuple(linear)}, got an "
                             f"entry of {coupling:.3g}")
    if probe is None:
        rng = np.random.default_rng(0)
        probe = np.array([0.5, 0.0, 5.0, 0.0, 0.0, 0.0]) + rng.normal(0, 0.5, (4, A.shape[0]))
    c, C = affine_observation(model, probe[:, s].T, sampled, linear, A.shape[0])
    values = np.random.default_rng(1).normal(0, 1, (len(probe), len(lin)))
    x = probe.copy()
    x[:, lin] = values
    predicted = c.T + np.einsum("ijk,jk->ki", C, values.T)
    actual = np.asarray(model.observation(x))
    error = np.abs(predicted - actual).max()
    if error > 1e-6 * max(1.0, np.abs(actual).max()):
        raise ValueError(f"observation(x): expected h affine in the components {tuple(linear)} "
                         f"given the others, got a deviation of {error:.3g} from affine")


def affine_observation(model, sampled_values, sampled, linear, n):
    """h(x) = C s + c at fixed sampled components: ``(c (m, M), C (m, len(linear), M))``.

    ``sampled_values`` (len(sampled), M) component-major. c = h(x with s = 0); column j of
    C is h(x with s = e_j) - c (exact for an affine h).
    """
    count = sampled_values.shape[1]
    x = np.zeros((count, n))
    x[:, list(sampled)] = sampled_values.T
    c = np.asarray(model.observation(x), dtype=float)
    columns = []
    for j in linear:
        x[:, j] = 1.0
        columns.append(np.asarray(model.observation(x), dtype=float) - c)
        x[:, j] = 0.0
    C = np.stack(columns, axis=-1).transpose(1, 2, 0)
    return np.ascontiguousarray(c.T), np.ascontiguousarray(C)


def cholesky_lower(S: np.ndarray) -> np.ndarray:
    """Lower Cholesky factors (m, m, M) of symmetric positive-definite S (m, m, M).

    Written out over the small m and vectorised over M; a non-positive pivot gives NaN
    (the caller gives such a particle zero weight).
    """
    m = S.shape[0]
    L = np.zeros_like(S)
    for j in range(m):
        pivot = S[j, j] - (L[j, :j] ** 2).sum(axis=0)
        with np.errstate(invalid="ignore"):
            L[j, j] = np.sqrt(np.where(pivot > 0, pivot, np.nan))
        for i in range(j + 1, m):
            L[i, j] = (S[i, j] - (L[i, :j] * L[j, :j]).sum(axis=0)) / L[j, j]
    return L


def triangular_solve(L: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve L y = rhs for lower-triangular L (m, m, M) and rhs (m, k, M) or (m, M)."""
    y = []
    for i in range(L.shape[0]):
        value = rhs[i] - sum(L[i, k] * y[k] for k in range(i))
        y.append(value / L[i, i])
    return np.stack(y)


def rao_blackwellised_filter(model, observations, mean0, cov0, particles: int = 2000,
                             seed: int | np.random.SeedSequence = 0,
                             resample_below: float = 0.5, sampled=SAMPLED,
                             linear=LINEAR) -> ReferenceResult:
    """Rao-Blackwellised particle filter over ``observations`` (N, m) or (B, N, m), t = 1..N.

    The prior at t = 0 is N(``mean0`` (n,), ``cov0`` (n, n)) (one prior for the batch).
    ``particles``: P per run; each run draws from its own stream spawned from ``seed``.
    Resamples (systematically) when the effective size falls below ``resample_below`` · P.
    Particles with pz <= 0 (behind the camera) get zero weight. A row of NaN is a missing
    measurement (predict only). Returns a :class:`ReferenceResult`. Memory: about
    30 · B · P floats.
    """
    if isinstance(particles, bool) or not isinstance(particles, (int, np.integer)) \
            or particles < 1:
        raise ValueError(f"particles: expected a positive integer count, got {particles!r}")
    A, Q, R = check_model(model)
    n, m = A.shape[0], R.shape[0]
    z, missing = check_observations(observations, m)
    batch, steps = z.shape[:-2], z.shape[-2]
    mean0 = check_finite("mean0", check_shape("mean0", mean0, (n,)))
    cov0 = check_covariance("cov0", cov0, n)
    check_conditionally_linear(model, cov0, sampled, linear)
    runs = int(np.prod(batch, dtype=int))
    z, missing = z.reshape(runs, steps, m), missing.reshape(runs, steps)
    sequence = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    generators = [np.random.default_rng(s) for s in sequence.spawn(runs)]
    s_idx, l_idx = list(sampled), list(linear)
    A_s, A_l = A[np.ix_(s_idx, s_idx)], A[np.ix_(l_idx, l_idx)]
    Q_l = Q[np.ix_(l_idx, l_idx)]
    q_factor = noise_factor(Q[np.ix_(s_idx, s_idx)])
    P, M = particles, runs * particles

    def normals(count):
        """Standard normals (count, M), run-major, each run's from its own stream."""
        return np.concatenate([g.standard_normal((count, P)) for g in generators], axis=1)

    factor0 = noise_factor(cov0[np.ix_(s_idx, s_idx)])
    cloud = mean0[s_idx, None] + factor0 @ normals(factor0.shape[1])  # (2, M)
    mu = np.repeat(mean0[l_idx, None], M, axis=1)  # (k, M)
    sigma = np.repeat(cov0[np.ix_(l_idx, l_idx)][..., None], M, axis=2)  # (k, k, M)
    log_w = np.full((runs, P), -np.log(P))
    means, covs = np.empty((runs, steps, n)), np.empty((runs, steps, n, n))
    sizes = np.empty((runs, steps))
    for t in range(steps):
        cloud = A_s @ cloud
        if q_factor.shape[1]:
            cloud += q_factor @ normals(q_factor.shape[1])
        mu = A_l @ mu
        sigma = np.einsum("ij,jkm,lk->ilm", A_l, sigma, A_l) + Q_l[..., None]
        observed = ~missing[:, t]
        if observed.any():
            mu, sigma, increment = _kalman_update(model, cloud, mu, sigma, z[:, t], R, s_idx,
                                                  l_idx, n, P)
            increment = np.where(observed[:, None], increment.reshape(runs, P), 0.0)
            log_w = log_w + increment
        peak = log_w.max(axis=1, keepdims=True)
        dead = ~np.isfinite(peak)  # no particle explains the measurement: keep the prediction
        log_w = np.where(dead, -np.log(P), log_w)
        peak = np.where(dead, -np.log(P), peak)
        weights = np.exp(log_w - peak)
        weights /= weights.sum(axis=1, keepdims=True)
        log_w = np.log(weights)
        means[:, t], covs[:, t] = _mixture_moments(cloud, mu, sigma, weights, s_idx, l_idx, n)
        sizes[:, t] = effective_sample_size(weights)
        resample = sizes[:, t] < resample_below * P
        offsets = np.array([g.random() for g in generators])
        if resample.any():
            index = np.tile(np.arange(P), (runs, 1))
            index[resample] = systematic_resample(weights[resample], offsets[resample])
            flat = (index + P * np.arange(runs)[:, None]).ravel()
            cloud, mu, sigma = cloud[:, flat], mu[:, flat], sigma[:, :, flat]
            log_w = np.where(resample[:, None], -np.log(P), log_w)
    return ReferenceResult(means.reshape(batch + (steps, n)), covs.reshape(batch + (steps, n, n)),
                           sizes.reshape(batch + (steps,)))


def _kalman_update(model, cloud, mu, sigma, measurement, R, s_idx, l_idx, n, P):
    """Each particle's Kalman update of N(mu (k, M), sigma (k, k, M)) with its own C, c.

    ``measurement`` (runs, m). Returns the posterior (mu, sigma) and the log marginal
    likelihood (M,) (up to a constant; -inf behind the camera or for a bad S).
    """
    m = R.shape[0]
    front = cloud[0] > 0  # pz of every particle (SAMPLED[0] is the depth)
    safe = np.where(front, cloud[0], 1.0)
    c, C = affine_observation(model, np.stack([safe, cloud[1]]), s_idx, l_idx, n)
    z = np.repeat(measurement.T, P, axis=1)  # (m, M)
    sigma_Ct = np.einsum("ijm,kjm->ikm", sigma, C)  # Σ Cᵀ (k, m, M)
    S = np.einsum("ijm,jkm->ikm", C, sigma_Ct) + R[..., None]
    residual = z - c - np.einsum("ijm,jm->im", C, mu)
    L = cholesky_lower(S)
    white = triangular_solve(L, residual)  # L⁻¹ r (m, M)
    log_det = 2.0 * np.log(np.abs(np.stack([L[i, i] for i in range(m)]))).sum(axis=0)
    log_lik = -0.5 * ((white**2).sum(axis=0) + log_det)
    log_lik = np.where(front & np.isfinite(log_lik), log_lik, -np.inf)
    # With G = L⁻¹ C Σ (m, k, M): K r = Gᵀ L⁻¹ r and K S Kᵀ = Gᵀ G, for K = Σ Cᵀ S⁻¹.
    G = triangular_solve(L, sigma_Ct.transpose(1, 0, 2))  # L⁻¹ C Σ (m, k, M)
    mu_post = mu + np.einsum("jim,jm->im", G, white)
    sigma_post = sigma - np.einsum("jim,jkm->ikm", G, G)
    sigma_post = 0.5 * (sigma_post + sigma_post.transpose(1, 0, 2))
    bad = ~np.isfinite(log_lik)
    if bad.any():  # keep such particles finite; their weight is zero
        mu_post[:, bad], sigma_post[:, :, bad] = mu[:, bad], sigma[:, :, bad]
    return mu_post, sigma_post, log_lik


def _mixture_moments(cloud, mu, sigma, weights, s_idx, l_idx, n):
    """Mean (runs, n) and covariance (runs, n, n) of the weighted mixture of the particles."""
    runs, P = weights.shape
    full = np.empty((n, runs, P))
    full[s_idx] = cloud.reshape(len(s_idx), runs, P)
    full[l_idx] = mu.reshape(len(l_idx), runs, P)
    mean = np.einsum("irp,rp->ri", full, weights)
    centred = full - mean.T[:, :, None]
    cov = np.einsum("irp,jrp,rp->rij", centred, centred, weights)
    inner = np.einsum("ijrp,rp->rij", sigma.reshape(len(l_idx), len(l_idx), runs, P), weights)
    cov[np.ix_(np.arange(runs), l_idx, l_idx)] += inner
    return mean, cov


def monte_carlo_fraction(replica_means: np.ndarray, states: np.ndarray) -> np.ndarray:
    """The reference's own Monte Carlo error as a fraction of its MSE, per axis (n,).

    ``replica_means`` (K, runs, N, n): K >= 2 independent runs of the reference on the same
    measurements; ``states`` (runs, N, n) the truth. The Monte Carlo variance V is the
    unbiased variance across the K replicas, averaged over runs and steps; the MSE is that
    of one replica against the truth, averaged over the replicas. One replica's MSE is the
    exact posterior mean's MSE plus V, so V / MSE is the share that is sampling error.
    """
    replica_means = check_shape("replica_means", replica_means, (None, None, None, None))
    if replica_means.shape[0] < 2 or replica_means.shape[1:] != np.shape(states):
        raise ValueError(f"replica_means: expected shape (K >= 2, *states.shape) = (K, "
                         f"{np.shape(states)}), got {replica_means.shape}")
    variance = replica_means.var(axis=0, ddof=1).mean(axis=(0, 1))
    mse = ((replica_means - states) ** 2).mean(axis=(0, 1, 2))
    return variance / mse
