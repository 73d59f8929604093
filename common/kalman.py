"""The one Kalman filter loop of problems 2, 3 and 4, generic in the model.

A *model* is any object with the methods of the autograder's classes:
``system_matrix()`` (n, n), ``process_noise_covariance()`` (n, n),
``observation_noise_covariance()`` (m, m), ``observation(x)`` (..., n) -> (..., m)
and ``observation_state_jacobian(x)`` (..., n) -> (..., m, n). A linear model
(problem 4) is the special case of a constant Jacobian, and then the loop is the
ordinary Kalman filter; otherwise it is the extended Kalman filter.

Observations of shape (N, m) (one trajectory) or (B, N, m) (a batch) go through the
same loop and the same step functions; a batch runs as batch-last arrays (see below),
with no Python loop over trajectories. A row of NaN is a missing measurement: that
step only predicts. Updates use the Joseph form and linear solves, never an inverse.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack
from scipy.stats import chi2

from common.checks import check_shape


@dataclass(frozen=True)
class FilterResult:
    """Per-step output of :func:`run_filter`; a leading (B,) is the batch, if any.

    means ([B,] N, n) and covs ([B,] N, n, n): posterior after step t = 1..N.
    predicted_obs_means ([B,] N, m), predicted_obs_covs ([B,] N, m, m): h(x̂⁻) and
    S = H P⁻ Hᵀ + R before the update. nis ([B,] N): rᵀ S⁻¹ r of the innovation r
    (NaN where the measurement is missing). accepted ([B,] N): whether the step
    used its measurement. With a batch the arrays are views of time-major storage.
    """

    means: np.ndarray
    covs: np.ndarray
    predicted_obs_means: np.ndarray
    predicted_obs_covs: np.ndarray
    nis: np.ndarray
    accepted: np.ndarray


def gate_threshold(dim: int, probability: float) -> float:
    """Chi-square quantile: a correct measurement's NIS stays below it with ``probability``."""
    return float(chi2.ppf(probability, dim))


def check_observations(observations, dim: int) -> tuple[np.ndarray, np.ndarray]:
    """Validate (N, dim) or (B, N, dim) observations; return them and the missing mask.

    A row that is entirely NaN is missing. Any other non-finite value (inf, a
    partly-NaN row) raises ``ValueError``.
    """
    z = np.asarray(observations, dtype=float)
    if z.ndim not in (2, 3) or z.shape[-1] != dim:
        raise ValueError(f"observations: expected shape (N, {dim}) or (B, N, {dim}), got {z.shape}")
    nan = np.isnan(z)
    missing = nan.all(axis=-1)
    bad = ~np.isfinite(z) & ~missing[..., None]
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(bad)[0][:-1])
        raise ValueError(
            f"observations: expected finite values or a whole row of NaN (missing), "
            f"got {z[index]} at index {index}"
        )
    return z, missing


# The filter step works on one trajectory as plain arrays (a mean (n,), a covariance
# (n, n)) or on B trajectories as batch-last arrays (a mean (n, B), a covariance
# (n, n, B)). Batch-last, every small-matrix product is one einsum whose inner loop runs
# over the contiguous batch, instead of one BLAS call per trajectory (about 0.2 µs each).
# ``x.swapaxes(0, 1)`` is the matrix transpose in both layouts.


def _matmul(X, Y):
    """X Y for matrices X (i, j) and Y (j, k), or batch-last (i, j, B) and (j, k, B)."""
    return X @ Y if X.ndim == 2 else np.einsum("ijb,jkb->ikb", X, Y)


def _matvec(X, v):
    """X v for a matrix X (i, j) and a vector v (j,), or batch-last (i, j, B) and (j, B)."""
    return X @ v if X.ndim == 2 else np.einsum("ijb,jb->ib", X, v)


def solve_spd(S: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve S X = rhs for small symmetric positive-definite S (m, m) or (m, m, B).

    rhs (m, k) or (m, k, B), like S. Both cases are Cholesky solves: LAPACK's for one
    system (its cheapest call), and for a batch a Cholesky factorisation and two
    triangular solves written out over the (tiny) m and vectorised over the batch
    (numpy's batched LAPACK solve costs about a microsecond per 2 x 2 system, which
    would dominate the filter step). Raises ``numpy.linalg.LinAlgError`` when an S is not
    positive definite (or not finite), naming the first such trajectory.
    """
    if S.ndim == 2:
        _, x, info = lapack.dposv(S, rhs)
        if info or not np.isfinite(x).all():
            raise np.linalg.LinAlgError(f"S is not positive definite: {S.tolist()}")
        return x
    m = S.shape[0]
    L = [[None] * m for _ in range(m)]
    for j in range(m):
        pivot = S[j, j] - sum(L[j][k] ** 2 for k in range(j))
        if not (pivot > 0).all():  # also catches NaN
            first = int(np.flatnonzero(~(pivot > 0))[0])
            raise np.linalg.LinAlgError(f"S is not positive definite for trajectory {first}: "
                                        f"{S[..., first].tolist()}")
        L[j][j] = np.sqrt(pivot)
        for i in range(j + 1, m):
            L[i][j] = (S[i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    y = []
    for i in range(m):
        y.append((rhs[i] - sum(L[i][k] * y[k] for k in range(i))) / L[i][i])
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (y[i] - sum(L[k][i] * x[k] for k in range(i + 1, m))) / L[i][i]
    return np.stack(x)


def predict(mean, cov, A, Q):
    """x⁻ = A x, P⁻ = A P Aᵀ + Q for a mean (n[, B]) and a covariance (n, n[, B]).

    A (n, n); Q (n, n), or (n, n, 1) with a batch.
    """
    if cov.ndim == 2:
        return A @ mean, A @ cov @ A.T + Q
    # einsum, not BLAS: threaded BLAS spends more on synchronising than on these products.
    cov_prior = np.einsum("lk,ikb->ilb", A, np.einsum("ij,jkb->ikb", A, cov))
    rows, cols = np.nonzero(Q[..., 0])  # add only Q's nonzero entries (here the velocity's)
    cov_prior[rows, cols] += Q[rows, cols]
    return A @ mean, cov_prior


def update(model, mean, cov, z, missing, R, threshold):
    """One measurement update of N(mean (n[, B]), cov (n, n[, B])) with z (m[, B]).

    ``missing`` (a bool, or (B,) with a batch) or None marks absent measurements; R (m, m),
    or (m, m, 1) with a batch. Returns ``(mean, cov, z_hat, S, nis, used)``: the posterior
    (the prediction where the measurement is missing or its NIS exceeds ``threshold``), the
    predicted measurement h(x⁻) (m[, B]) and its covariance S = H P⁻ Hᵀ + R (m, m[, B]),
    the NIS rᵀ S⁻¹ r ([B]) and whether the measurement was used ([B]). The update is
    the Joseph form (I - K H) P (I - K H)ᵀ + K R Kᵀ, a covariance for any gain (symmetric
    up to rounding: a test checks that the rounding does not grow).
    """
    batched = mean.ndim == 2
    states = mean.T if batched else mean  # the model takes states (..., n)
    z_hat = model.observation(states)
    H = model.observation_state_jacobian(states)
    if batched:
        z_hat, H = z_hat.T, np.ascontiguousarray(H.transpose(1, 2, 0))
    PHt = _matmul(cov, H.swapaxes(0, 1))
    S = _matmul(H, PHt) + R
    residual = z - z_hat
    if missing is not None:
        residual = np.where(missing, 0.0, residual)
    # One solve gives the gain K = P Hᵀ S⁻¹ = (S⁻¹ H P)ᵀ and S⁻¹ r for the NIS.
    solved = solve_spd(S, np.concatenate([PHt.swapaxes(0, 1), residual[:, None]], axis=1))
    gain, S_inv_residual = solved[:, :-1].swapaxes(0, 1), solved[:, -1]
    nis = (residual * S_inv_residual).sum(axis=0)
    used = nis <= threshold
    if missing is not None:
        used &= ~missing
    # The Joseph form with products of rank m instead of n: with X = (I - K H) P = P - K (P Hᵀ)ᵀ,
    # X (I - K H)ᵀ + K R Kᵀ = X + (K R - X Hᵀ) Kᵀ, exactly, for any gain K.
    KHP = _matmul(gain, PHt.swapaxes(0, 1))
    X = np.subtract(cov, KHP, out=KHP)
    cov_post = _matmul(_matmul(gain, R) - _matmul(X, H.swapaxes(0, 1)), gain.swapaxes(0, 1))
    cov_post += X
    mean_post = mean + _matvec(gain, residual)
    # Without gating or missing rows every measurement is used: skip the selection.
    if (missing is not None or threshold < np.inf) and not used.all():
        mean_post = np.where(used, mean_post, mean)
        cov_post = np.where(used, cov_post, cov)
    return mean_post, cov_post, z_hat, S, nis, used


def run_filter(model, observations, mean0, cov0, *, nis_gate: float | None = None):
    """Filter ``observations`` (N, m) or (B, N, m) from the prior N(mean0, cov0).

    ``mean0`` (n,) or (B, n) and ``cov0`` (n, n) or (B, n, n) describe the state at
    t = 0; the observations are those of t = 1..N. With ``nis_gate``, an NIS threshold
    (for example ``gate_threshold(m, 0.999)``), a measurement whose NIS exceeds it is
    rejected and the step keeps the prediction. Returns a :class:`FilterResult`; with
    a batch its arrays are views of time-major storage (not C-contiguous).
    """
    A = np.asarray(model.system_matrix(), dtype=float)
    Q = np.asarray(model.process_noise_covariance(), dtype=float)
    R = np.asarray(model.observation_noise_covariance(), dtype=float)
    n, m = A.shape[0], R.shape[0]
    z, missing = check_observations(observations, m)
    batch, steps = z.shape[:-2], z.shape[-2]
    mean = np.broadcast_to(check_shape("mean0", mean0, (n,), allow_batch=True), batch + (n,))
    cov = np.broadcast_to(check_shape("cov0", cov0, (n, n), allow_batch=True), batch + (n, n))
    threshold = np.inf if nis_gate is None else float(nis_gate)
    if not threshold >= 1:  # also catches NaN
        raise ValueError(f"nis_gate: expected an NIS threshold >= 1 such as "
                         f"gate_threshold({m}, 0.999), got {nis_gate}")
    if batch:  # move the batch last
        z = np.ascontiguousarray(z.transpose(1, 2, 0))
        missing = missing.T
        mean, cov = np.ascontiguousarray(mean.T), np.ascontiguousarray(cov.transpose(1, 2, 0))
        Q, R = Q[..., None], R[..., None]
    missing = np.ascontiguousarray(missing) if missing.any() else None
    # Time-major storage (steps, [B,] ...): each step writes contiguous blocks.
    lead = (steps,) + batch
    means, covs = np.empty(lead + (n,)), np.empty(lead + (n, n))
    obs_means, obs_covs = np.empty(lead + (m,)), np.empty(lead + (m, m))
    nis, accepted = np.empty(lead), np.empty(lead, dtype=bool)

    def batch_first(x):
        """A batch-last array (..., B) as (B, ...); nothing to do for one trajectory."""
        return x.transpose((x.ndim - 1,) + tuple(range(x.ndim - 1))) if batch else x

    for t in range(steps):
        mean, cov = predict(mean, cov, A, Q)
        mean, cov, z_hat, S, nis[t], accepted[t] = update(
            model, mean, cov, z[t], None if missing is None else missing[t], R, threshold)
        means[t], covs[t] = batch_first(mean), batch_first(cov)
        obs_means[t], obs_covs[t] = batch_first(z_hat), batch_first(S)
    if missing is not None:
        nis[missing] = np.nan
    outputs = (means, covs, obs_means, obs_covs, nis, accepted)
    if not batch:
        return FilterResult(*outputs)
    # A copy to batch-major order would cost about a third of the filter: return views.
    return FilterResult(*(x.swapaxes(0, 1) for x in outputs))
