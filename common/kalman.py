"""The one Kalman filter loop of problems 2, 3 and 4, generic in the model.

A *model* is any object with the methods of the autograder's classes:
``system_matrix()`` (n, n), ``process_noise_covariance()`` (n, n),
``observation_noise_covariance()`` (m, m), ``observation(x)`` (..., n) -> (..., m)
and ``observation_state_jacobian(x)`` (..., n) -> (..., m, n). A linear model
(problem 4) is the special case of a constant Jacobian, and then the loop is the
ordinary Kalman filter; otherwise it is the extended Kalman filter.

Everything is batched by numpy broadcasting: observations of shape (N, m) or
(B, N, m) go through the same code. A row of NaN is a missing measurement: that
step only predicts. Updates use the Joseph form and linear solves, never an
inverse.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np
from scipy.stats import chi2

from common.checks import check_shape


@dataclass(frozen=True)
class FilterResult:
    """Per-step output of :func:`run_filter`; leading dims (...,) are the batch.

    means (..., N, n) and covs (..., N, n, n): posterior after step t = 1..N.
    predicted_obs_means (..., N, m), predicted_obs_covs (..., N, m, m): h(x̂⁻) and
    S = H P⁻ Hᵀ + R before the update. nis (..., N): rᵀ S⁻¹ r of the innovation r
    (NaN where the measurement is missing). accepted (..., N): whether the step
    used its measurement.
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


def solve_spd(S: np.ndarray, rhs: np.ndarray) -> np.ndarray:
    """Solve S X = rhs for a batch of small symmetric positive-definite S (..., m, m).

    rhs (..., m, k). A Cholesky factorisation and two triangular solves, written out
    over the (tiny) dimension m and vectorised over the batch: numpy's batched LAPACK
    solve costs about a microsecond per 2 x 2 system, which dominated the filter step.
    """
    m = S.shape[-1]
    L = [[None] * m for _ in range(m)]
    for j in range(m):
        L[j][j] = np.sqrt(S[..., j, j] - sum(L[j][k] ** 2 for k in range(j)))
        for i in range(j + 1, m):
            L[i][j] = (S[..., i, j] - sum(L[i][k] * L[j][k] for k in range(j))) / L[j][j]
    diag = [L[i][i][..., None] for i in range(m)]
    y = []
    for i in range(m):
        y.append((rhs[..., i, :] - sum(L[i][k][..., None] * y[k] for k in range(i))) / diag[i])
    x = [None] * m
    for i in reversed(range(m)):
        x[i] = (y[i] - sum(L[k][i][..., None] * x[k] for k in range(i + 1, m))) / diag[i]
    return np.stack(x, axis=-2)


@functools.lru_cache
def _identity(n: int) -> np.ndarray:
    """I_n, made once and read-only (a filter step is short enough for np.eye to show)."""
    eye = np.eye(n)
    eye.setflags(write=False)
    return eye


def predict(mean, cov, A, AT, Q):
    """Prediction x⁻ = A x, P⁻ = A P Aᵀ + Q for means (..., n) and covariances (..., n, n)."""
    return mean @ AT, A @ cov @ AT + Q


def update(model, mean, cov, z, missing, R, threshold, solve=np.linalg.solve):
    """One measurement update of N(mean (..., n), cov (..., n, n)) with z (..., m).

    Returns ``(mean, cov, z_hat, S, nis, used)``: the posterior (the prediction where the
    measurement is ``missing`` (...) or its NIS exceeds ``threshold``), the predicted
    measurement h(x⁻) and its covariance S = H P⁻ Hᵀ + R, the NIS rᵀ S⁻¹ r, and whether
    the measurement was used. The covariance update is the Joseph form
    (I - K H) P (I - K H)ᵀ + K R Kᵀ, symmetric and positive for any gain.
    """
    n = mean.shape[-1]
    z_hat = model.observation(mean)
    H = model.observation_state_jacobian(mean)
    PHt = cov @ np.swapaxes(H, -1, -2)
    S = H @ PHt + R
    residual = z - z_hat
    if missing is not None:
        residual = np.where(missing[..., None], 0.0, residual)
    # One solve gives the gain K = P Hᵀ S⁻¹ = (S⁻¹ H P)ᵀ and S⁻¹ r for the NIS.
    solved = solve(S, np.concatenate([np.swapaxes(PHt, -1, -2), residual[..., None]], -1))
    gain = np.swapaxes(solved[..., :n], -1, -2)
    nis = (residual * solved[..., n]).sum(axis=-1)
    used = nis <= threshold
    if missing is not None:
        used &= ~missing
    I_KH = _identity(n) - gain @ H
    cov_post = I_KH @ cov @ np.swapaxes(I_KH, -1, -2) + gain @ R @ np.swapaxes(gain, -1, -2)
    mean_post = mean + (gain @ residual[..., None])[..., 0]
    # Without gating or missing rows every measurement is used: skip the selection.
    if (missing is not None or threshold < np.inf) and not used.all():
        mean_post = np.where(used[..., None], mean_post, mean)
        cov_post = np.where(used[..., None, None], cov_post, cov)
    return mean_post, cov_post, z_hat, S, nis, used


def run_filter(model, observations, mean0, cov0, gate_probability: float | None = None):
    """Filter ``observations`` (N, m) or (B, N, m) from the prior N(mean0, cov0).

    ``mean0`` (n,) or (B, n) and ``cov0`` (n, n) or (B, n, n) describe the state at
    t = 0; the observations are those of t = 1..N. With ``gate_probability`` (for
    example 0.999) a measurement whose NIS exceeds the chi-square quantile of that
    probability is rejected and the step keeps the prediction. Returns a
    :class:`FilterResult`.
    """
    A = np.asarray(model.system_matrix(), dtype=float)
    Q = np.asarray(model.process_noise_covariance(), dtype=float)
    R = np.asarray(model.observation_noise_covariance(), dtype=float)
    n, m = A.shape[0], R.shape[0]
    z, missing = check_observations(observations, m)
    batch = z.shape[:-2]
    mean = np.broadcast_to(check_shape("mean0", mean0, (n,), allow_batch=True), batch + (n,))
    cov = np.broadcast_to(check_shape("cov0", cov0, (n, n), allow_batch=True), batch + (n, n))
    threshold = np.inf if gate_probability is None else gate_threshold(m, gate_probability)
    # LAPACK's solve has the lower call overhead for a few systems, solve_spd the lower
    # cost per system for many.
    solve = solve_spd if int(np.prod(batch)) > 32 else np.linalg.solve
    any_missing = bool(missing.any())
    AT = A.T
    steps = z.shape[-2]
    means, covs = np.empty(batch + (steps, n)), np.empty(batch + (steps, n, n))
    obs_means, obs_covs = np.empty(batch + (steps, m)), np.empty(batch + (steps, m, m))
    nis, accepted = np.empty(batch + (steps,)), np.empty(batch + (steps,), dtype=bool)
    for t in range(steps):
        mean, cov = predict(mean, cov, A, AT, Q)
        (mean, cov, obs_means[..., t, :], obs_covs[..., t, :, :], nis[..., t],
         accepted[..., t]) = update(model, mean, cov, z[..., t, :],
                                    missing[..., t] if any_missing else None, R, threshold, solve)
        means[..., t, :], covs[..., t, :, :] = mean, cov
    nis[missing] = np.nan
    return FilterResult(means, covs, obs_means, obs_covs, nis, accepted)
