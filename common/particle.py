"""A bootstrap particle filter: the yardstick for the extended Kalman filters.

For the fly's model (linear dynamics, nonlinear camera observation, Gaussian
noise) the posterior mean is the minimum mean-square-error estimate; a particle
filter with many particles approximates it, so an EKF whose RMSE is close to the
particle filter's is close to the best any filter can do.

The filter is generic in the *model* of :mod:`common.kalman` (it uses
``system_matrix``, ``process_noise_covariance``, ``observation_noise_covariance``
and ``observation``; no Jacobian), so problems 2 and 3 share it. Each step
propagates every particle through x' = A x + w, w ~ N(0, Q) (the *bootstrap*
proposal), weights it by the Gaussian likelihood N(z; h(x'), R), and resamples
(systematic resampling) when the effective sample size falls below a fraction
of the particle count.

It is batched in numpy over runs and particles: a chunk of runs is one array
(n, runs, P), stored component-major so that every elementwise operation runs
over contiguous memory; the model sees the (runs, P, n) view it expects. Every
run draws from its own random stream, spawned from one seed, so a run's result
depends only on the seed and its index, not on the chunking.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.checks import check_covariance, check_finite, check_shape
from common.kalman import check_model, check_observations
from common.progress import progress_bar


@dataclass(frozen=True)
class ParticleResult:
    """Per-step output of :func:`bootstrap_filter`; the leading dims (...,) are the batch.

    means (..., N, n) and covs (..., N, n, n): the weighted particle mean and
    covariance of the posterior after step t = 1..N (before any resampling).
    effective_sizes (..., N): 1 / sum(w²) of the normalised weights after the
    update. resampled (..., N): whether the step resampled afterwards.
    """

    means: np.ndarray
    covs: np.ndarray
    effective_sizes: np.ndarray
    resampled: np.ndarray


def noise_factor(cov: np.ndarray, tolerance: float = 1e-12) -> np.ndarray:
    """A factor L (n, r) with L Lᵀ = cov for a symmetric PSD ``cov`` (n, n), r = its rank.

    Columns of zero variance are dropped, so only the random numbers that matter are
    drawn (the fly's Q has rank 3 of 6).
    """
    cov = np.asarray(cov, dtype=float)
    values, vectors = np.linalg.eigh(0.5 * (cov + cov.T))
    keep = values > tolerance * max(values.max(), 0.0)
    factor = vectors[:, keep] * np.sqrt(values[keep])
    factor[np.abs(factor) < tolerance * max(np.abs(factor).max(initial=0.0), 1.0)] = 0.0
    return factor


def effective_sample_size(weights: np.ndarray) -> np.ndarray:
    """1 / sum(w²) over the last axis of normalised weights (..., P); shape (...)."""
    return 1.0 / np.sum(weights**2, axis=-1)


def systematic_resample(weights: np.ndarray, offsets: np.ndarray) -> np.ndarray:
    """Systematic resampling of normalised weights (B, P): indices (B, P) into the particles.

    ``offsets`` (B,) are uniform draws u_b in [0, 1), one per row. The P points
    (j + u_b) / P, j = 0..P-1, pick particle i when they fall in its cumulative-weight
    interval [c_{i-1}, c_i); so particle i is copied ceil(P c_i - u) - ceil(P c_{i-1} - u)
    times (floor or ceil of P w_i), and the indices come out sorted. O(B P), no search.
    """
    weights = check_shape("weights", weights, (None, None))
    offsets = check_shape("offsets", offsets, (weights.shape[0],))
    rows, count = weights.shape
    cumulative = np.cumsum(weights, axis=1)
    cumulative[:, -1] = 1.0  # guard against round-off: the counts of a row sum to P
    edges = np.ceil(count * cumulative - offsets[:, None])
    copies = np.diff(edges, axis=1, prepend=0.0).astype(np.int64)  # ceil(-u) = 0
    return np.repeat(np.tile(np.arange(count), rows), copies.ravel()).reshape(rows, count)


def apply_matrix(matrix: np.ndarray, components: np.ndarray) -> np.ndarray:
    """``matrix`` (a, b) times component-major vectors (b, ...) -> (a, ...), skipping zeros.

    Equal to ``np.tensordot(matrix, components, 1)``; the fly's A and Q factor are
    sparse, and elementwise passes over contiguous memory beat a BLAS call on the
    (6, 6) x (6, many) shape.
    """
    out = np.zeros((matrix.shape[0],) + components.shape[1:])
    for i, j in zip(*np.nonzero(matrix)):
        out[i] += matrix[i, j] * components[j]
    return out


def whitened_squared_norm(residual: np.ndarray, chol: np.ndarray) -> np.ndarray:
    """rᵀ R⁻¹ r (...) for residuals r (..., m), with R = L Lᵀ and ``chol`` = L (m, m) lower.

    Solves L y = r by forward substitution, one component at a time (m is 2 or 3),
    and returns |y|².
    """
    m = chol.shape[0]
    solved = []
    total = 0.0
    for k in range(m):
        y = residual[..., k].copy()
        for j in range(k):
            y -= chol[k, j] * solved[j]
        y /= chol[k, k]
        solved.append(y)
        total = total + y * y
    return total


def bootstrap_filter(
    model,
    observations,
    mean0,
    cov0,
    particles: int = 20_000,
    seed: int | np.random.SeedSequence = 0,
    resample_below: float = 0.5,
    support=None,
    chunk_particles: int = 250_000,
    progress: bool = False,
) -> ParticleResult:
    """Bootstrap particle filter over ``observations`` (N, m) or (B, N, m) of t = 1..N.

    The prior at t = 0 is N(``mean0`` (n,) or (B, n), ``cov0`` (n, n) or (B, n, n)),
    as for :func:`common.kalman.run_filter`. ``particles``: P per run. ``seed``: an int
    or ``SeedSequence``; run b draws from the b-th stream spawned from it, so a seed
    gives the same result every time. The cloud is resampled (systematically) when
    the effective sample size drops below ``resample_below`` · P (1.0: every step).
    ``support``: optional function of particles (..., n) returning a bool mask (...)
    of states where ``model.observation`` is defined (a camera sees only points with
    z > 0); particles outside it get zero weight and are never passed to the model.
    A row of NaN is a missing measurement (predict only). If every particle of a run
    has zero likelihood the step keeps the prediction. Runs are processed in chunks
    of about ``chunk_particles`` particles (memory about 20 · chunk · n floats);
    ``progress`` shows a tqdm bar over chunks and steps.
    """
    if particles < 1:
        raise ValueError(f"particles: expected a positive count, got {particles}")
    A, _, R = check_model(model)  # A finite, Q and R symmetric PSD, as for run_filter
    n, m = A.shape[0], R.shape[0]
    z, missing = check_observations(observations, m)
    batch, steps = z.shape[:-2], z.shape[-2]
    mean0 = check_finite("mean0", check_shape("mean0", mean0, (n,), allow_batch=True))
    cov0 = check_covariance("cov0", cov0, n, allow_batch=True)
    mean0, cov0 = np.broadcast_to(mean0, batch + (n,)), np.broadcast_to(cov0, batch + (n, n))
    runs = int(np.prod(batch, dtype=int))
    z, missing = z.reshape(runs, steps, m), missing.reshape(runs, steps)
    mean0, cov0 = mean0.reshape(runs, n), cov0.reshape(runs, n, n)
    sequence = seed if isinstance(seed, np.random.SeedSequence) else np.random.SeedSequence(seed)
    generators = [np.random.default_rng(s) for s in sequence.spawn(runs)]

    means = np.empty((runs, steps, n))
    covs = np.empty((runs, steps, n, n))
    sizes = np.empty((runs, steps))
    resampled = np.zeros((runs, steps), dtype=bool)
    per_chunk = max(1, chunk_particles // particles)
    chunks = [slice(lo, min(lo + per_chunk, runs)) for lo in range(0, runs, per_chunk)]
    with progress_bar(total=len(chunks) * steps, desc="particle filter (run chunks x steps)",
                      enabled=progress, leave=False) as bar:
        for rows in chunks:
            out = (means[rows], covs[rows], sizes[rows], resampled[rows])
            _filter_chunk(model, z[rows], missing[rows], mean0[rows], cov0[rows], particles,
                          generators[rows], resample_below, support, out, bar)
    return ParticleResult(
        means.reshape(batch + (steps, n)),
        covs.reshape(batch + (steps, n, n)),
        sizes.reshape(batch + (steps,)),
        resampled.reshape(batch + (steps,)),
    )


def _normals(generators, count: int, particles: int) -> np.ndarray:
    """Standard normals (count, runs, P), each run's from its own generator."""
    return np.stack([g.standard_normal((count, particles)) for g in generators], axis=1)


def _filter_chunk(model, z, missing, mean0, cov0, particles, generators, resample_below,
                  support, out, bar):
    """Run the filter on one chunk of runs; write into the views ``out`` = (means, covs, ...)."""
    means, covs, sizes, resampled = out
    A = np.asarray(model.system_matrix(), dtype=float)
    Q = np.asarray(model.process_noise_covariance(), dtype=float)
    R = np.asarray(model.observation_noise_covariance(), dtype=float)
    n, runs, steps = A.shape[0], z.shape[0], z.shape[1]
    q_factor = noise_factor(Q)
    r_chol = np.linalg.cholesky(0.5 * (R + R.T))

    values, vectors = np.linalg.eigh(0.5 * (cov0 + np.swapaxes(cov0, -1, -2)))
    factor0 = vectors * np.sqrt(np.clip(values, 0.0, None))[:, None, :]  # (runs, n, n)
    cloud = mean0.T[:, :, None] + np.einsum("rij,jrp->irp", factor0,
                                            _normals(generators, n, particles))
    log_w = np.full((runs, particles), -np.log(particles))
    for t in range(steps):
        cloud = apply_matrix(A, cloud)
        if q_factor.shape[1]:
            cloud += apply_matrix(q_factor, _normals(generators, q_factor.shape[1], particles))
        if not missing[:, t].all():
            increment = _log_likelihood(model, cloud, z[:, t], r_chol, support)
            log_w = log_w + np.where(missing[:, t, None], 0.0, increment)
        peak = log_w.max(axis=-1, keepdims=True)
        dead = ~np.isfinite(peak)  # no particle explains the measurement: keep the prediction
        log_w = np.where(dead, 0.0, log_w)
        peak = np.where(dead, 0.0, peak)
        weights = np.exp(log_w - peak)
        total = weights.sum(axis=-1, keepdims=True)
        weights /= total
        log_w = log_w - peak - np.log(total)

        mean = np.matmul(cloud.transpose(1, 0, 2), weights[:, :, None])[..., 0]  # (runs, n)
        centred = cloud - mean.T[:, :, None]
        weighted = centred * weights
        means[:, t] = mean
        covs[:, t] = np.matmul(weighted.transpose(1, 0, 2), centred.transpose(1, 2, 0))
        sizes[:, t] = effective_sample_size(weights)

        offsets = np.array([g.random() for g in generators])
        resample = sizes[:, t] < resample_below * particles
        resampled[:, t] = resample
        if resample.any():
            index = np.tile(np.arange(particles), (runs, 1))
            index[resample] = systematic_resample(weights[resample], offsets[resample])
            flat = (index + particles * np.arange(runs)[:, None]).ravel()
            cloud = np.take(cloud.reshape(n, -1), flat, axis=1).reshape(cloud.shape)
            log_w = np.where(resample[:, None], -np.log(particles), log_w)
        bar.update()


def _log_likelihood(model, cloud, measurement, r_chol, support):
    """log N(z; h(x), R) + const per particle, (runs, P); -inf outside ``support``.

    ``cloud`` (n, runs, P) component-major; ``measurement`` (runs, m).
    """
    m = r_chol.shape[0]
    view = np.moveaxis(cloud, 0, -1)  # (runs, P, n), as the model expects
    valid = None if support is None else np.asarray(support(view), dtype=bool)
    if valid is None or valid.all():
        predicted = np.asarray(model.observation(view), dtype=float)
        valid = None
    else:
        predicted = np.zeros(view.shape[:-1] + (m,))
        predicted[valid] = model.observation(view[valid])
    residual = measurement[:, None, :] - predicted
    log_lik = -0.5 * whitened_squared_norm(residual, r_chol)
    if valid is not None:
        log_lik = np.where(valid, log_lik, -np.inf)
    return np.where(np.isnan(log_lik), -np.inf, log_lik)
