"""Filters beside the graded EKF, all through the one loop :func:`common.kalman.run_filter`.

- ``iekf``: the iterated EKF (Bell and Cathey, 1993): the update relinearises h at its own
  estimate, a Gauss-Newton search for the MAP state; one iteration is the EKF.
- ``ukf``: the unscented Kalman filter (Julier and Uhlmann; the scaled sigma points of
  van der Merwe, as filterpy's ``MerweScaledSigmaPoints``). The process is linear, and the
  unscented transform of a linear map is exact, so its prediction is the Kalman one; the
  update draws 2n + 1 sigma points from the prediction N(x⁻, P⁻) (P⁻ includes Q).
- ``inverse_depth``: the EKF in inverse-depth coordinates y = (px/pz, py/pz, 1/pz, vx/pz,
  vy/pz, vz/pz), the camera's analogue of modified polar coordinates in bearing-only
  tracking (Aidala and Hammel, 1983; Civera, Davison and Montiel, 2008). The pinhole
  measurement is linear in y (u = f y0 + cx, v = f y1 + cy, disparity d = f b y2), so the
  update is exact; the nonlinearity moves into the prediction, which is mild over one
  step of 0.1 s. The depth, unobservable from one camera, is the one coordinate y2 whose
  uncertainty does not leak into the others. Means and covariances come back in the
  state x = (p, v) (:func:`from_inverse_depth`).

Each ``run_<name>(model, observations, mean0, cov0)`` returns a
:class:`common.kalman.FilterResult` in the state coordinates; ``FILTERS`` maps the names
(and ``ekf``) to them. Step functions take one trajectory (mean (n,), cov (n, n)) or a
batch-last batch (mean (n, B), cov (n, n, B)), like those of :mod:`common.kalman`.
"""

from __future__ import annotations

import functools

import numpy as np

from common.checks import check_shape
from common.kalman import (
    FilterDivergenceError,
    FilterResult,
    FilterSteps,
    _matmul,
    _matvec,
    _mirror_upper,
    predict,
    run_filter,
    solve_spd,
    update,
)
from common.reference import cholesky_lower

#: Index of the depth pz in the state (px, py, pz, vx, vy, vz).
DEPTH = 2


def _one_or_batch(step):
    """Let a batch-last step function take one trajectory: add a batch of one, strip it."""

    @functools.wraps(step)
    def wrapper(model, mean, cov, z, missing, R, threshold, **options):
        if mean.ndim == 2:
            return step(model, mean, cov, z, missing, R, threshold, **options)
        missing = None if missing is None else np.array([missing])
        out = step(model, mean[:, None], cov[..., None], z[:, None], missing, R[..., None],
                   threshold, **options)
        return tuple(x[..., 0] for x in out)

    return wrapper


def _model_call(function, states):
    """``function(states)`` with a ValueError (outside the model's domain) as a divergence."""
    try:
        return function(states)
    except ValueError as error:
        raise FilterDivergenceError(f"a state estimate is outside the model's domain "
                                    f"({error})") from None


def _gain_and_whitened(S, PHt, residual):
    """K = P Hᵀ S⁻¹ (n, m, B) and S⁻¹ r (m, B) by one Cholesky solve with S (m, m, B)."""
    rhs = np.concatenate([PHt.swapaxes(0, 1), residual[:, None]], axis=1)
    solved = solve_spd(S, rhs)
    return solved[:, :-1].swapaxes(0, 1), solved[:, -1]


def _joseph(cov, gain, H, R):
    """(I - K H) P (I - K H)ᵀ + K R Kᵀ, batch-last, exactly symmetric."""
    n = cov.shape[0]
    I_KH = np.eye(n)[..., None] - _matmul(gain, H)
    out = _matmul(_matmul(I_KH, cov), I_KH.swapaxes(0, 1)) + _matmul(_matmul(gain, R),
                                                                      gain.swapaxes(0, 1))
    _mirror_upper(out)
    return out


def _select(used, posterior, prior):
    """The posterior where ``used`` (B,), else the prior; arrays batch-last."""
    return np.where(used, posterior, prior)


# ----------------------------------------------------------------- iterated EKF


def _map_cost(model, x, mean, cov, observed, missing, R):
    """The update's MAP cost (B,) at states x (n, B), batch-last:
    (x - x⁻)ᵀ P⁻⁻¹ (x - x⁻) + (z - h(x))ᵀ R⁻¹ (z - h(x)); inf where h is undefined."""
    dx = x - mean
    prior = (dx * solve_spd(cov, dx[:, None])[:, 0]).sum(axis=0)
    try:
        h = model.observation(x.T).T
    except ValueError:  # some states outside the domain: evaluate one by one
        h = np.full((R.shape[0], x.shape[1]), np.nan)
        for b in range(x.shape[1]):
            try:
                h[:, b] = model.observation(x[:, b])
            except ValueError:
                pass
    residual = observed - h
    if missing is not None:
        residual = np.where(missing, 0.0, residual)
    cost = prior + (residual * np.linalg.solve(R[..., 0], residual)).sum(axis=0)
    return np.where(np.isfinite(cost), cost, np.inf)


#: Step lengths tried, in order, by the iterated EKF's line search.
STEP_LENGTHS = (1.0, 0.5, 0.25, 0.125)


@_one_or_batch
def iterated_update(model, mean, cov, z, missing, R, threshold, *, iterations: int = 3):
    """Iterated-EKF update, batch-last; arguments and returns as :func:`common.kalman.update`.

    Iteration 1 is the EKF update (z_hat, S and the NIS are its, at x⁻). Iteration i + 1
    relinearises at x_i, a Gauss-Newton step on the MAP cost (:func:`_map_cost`):
    x̃ = x⁻ + K_i (z - h(x_i) - H_i (x⁻ - x_i)), K_i = P⁻ H_iᵀ (H_i P⁻ H_iᵀ + R)⁻¹, taken as
    x_{i+1} = x_i + α (x̃ - x_i) with the first α of ``STEP_LENGTHS`` that lowers the cost
    (none: x_i is kept). Undamped, Gauss-Newton overshoots along the camera ray in the
    mono problem (measured: the mean NEES over 200 runs reaches thousands). The covariance
    is the Joseph form with the K, H of the last linearisation.
    """
    if isinstance(iterations, bool) or not isinstance(iterations, (int, np.integer)) \
            or iterations < 1:
        raise ValueError(f"iterations: expected an integer >= 1, got {iterations!r}")
    posterior, cov_post, z_hat, S, nis, used = update(model, mean, cov, z, missing, R, threshold)
    if iterations == 1:
        return posterior, cov_post, z_hat, S, nis, used
    observed = z if missing is None else np.where(missing, 0.0, z)
    x_i = posterior
    cost_i = _map_cost(model, x_i, mean, cov, observed, missing, R)
    for _ in range(iterations - 1):
        states = x_i.T
        h = _model_call(model.observation, states).T
        H = np.ascontiguousarray(_model_call(model.observation_state_jacobian,
                                             states).transpose(1, 2, 0))
        PHt = _matmul(cov, H.swapaxes(0, 1))
        S_i = _matmul(H, PHt) + R
        _mirror_upper(S_i)
        residual = observed - h - _matvec(H, mean - x_i)
        if missing is not None:
            residual = np.where(missing, 0.0, residual)
        gain, _ = _gain_and_whitened(S_i, PHt, residual)
        step = mean + _matvec(gain, residual) - x_i
        pending = np.ones(x_i.shape[1], dtype=bool)
        for alpha in STEP_LENGTHS:
            trial = x_i + alpha * step
            cost = _map_cost(model, trial, mean, cov, observed, missing, R)
            better = pending & (cost < cost_i)
            x_i = np.where(better, trial, x_i)
            cost_i = np.where(better, cost, cost_i)
            pending &= ~better
            if not pending.any():
                break
    cov_post = _joseph(cov, gain, H, R)
    return (_select(used, x_i, mean), _select(used, cov_post, cov), z_hat, S, nis, used)


# ----------------------------------------------------------------- unscented KF


def merwe_weights(n: int, alpha: float = 1.0, beta: float = 2.0, kappa: float = 0.0):
    """Scaled sigma-point weights: ``(Wm (2n+1,), Wc (2n+1,), scale)``, filterpy's formulas.

    λ = α² (n + κ) - n; Wm_0 = λ / (n + λ), Wc_0 = Wm_0 + 1 - α² + β, the others
    1 / (2 (n + λ)); the points are x ± sqrt(n + λ) L_j for P = L Lᵀ (``scale`` = n + λ).
    """
    lam = alpha**2 * (n + kappa) - n
    Wm = np.full(2 * n + 1, 0.5 / (n + lam))
    Wc = Wm.copy()
    Wm[0] = lam / (n + lam)
    Wc[0] = Wm[0] + 1.0 - alpha**2 + beta
    return Wm, Wc, n + lam


def sigma_points(mean, cov, scale: float) -> np.ndarray:
    """Sigma points (n, 2n + 1, B) of N(mean (n, B), cov (n, n, B)): x, x ± √scale L_j."""
    L = cholesky_lower(cov)
    if not np.isfinite(L).all():
        first = int(np.flatnonzero(~np.isfinite(L).reshape(-1, L.shape[-1]).all(axis=0))[0])
        raise FilterDivergenceError(f"the prediction's covariance is not positive definite "
                                    f"for trajectory {first}", trajectory=first)
    spread = np.sqrt(scale) * L
    return np.concatenate([mean[:, None], mean[:, None] + spread, mean[:, None] - spread], axis=1)


@_one_or_batch
def unscented_update(model, mean, cov, z, missing, R, threshold, *, alpha: float = 1.0,
                     beta: float = 2.0, kappa: float = 0.0):
    """Unscented update, batch-last; arguments and returns as :func:`common.kalman.update`.

    z_hat = Σ Wm h(χ_i), S = Σ Wc (h(χ_i) - z_hat)(...)ᵀ + R, P_xz = Σ Wc (χ_i - x⁻)(...)ᵀ,
    K = P_xz S⁻¹, x = x⁻ + K (z - z_hat), P = P⁻ - K S Kᵀ (filterpy's form).
    """
    n, B = mean.shape
    Wm, Wc, scale = merwe_weights(n, alpha, beta, kappa)
    chi = sigma_points(mean, cov, scale)  # (n, 2n+1, B)
    Z = _model_call(model.observation, chi.transpose(1, 2, 0)).transpose(2, 0, 1)  # (m, 2n+1, B)
    z_hat = np.einsum("s,isb->ib", Wm, Z)
    dZ = Z - z_hat[:, None]
    dX = chi - mean[:, None]
    S = np.einsum("s,isb,jsb->ijb", Wc, dZ, dZ) + R
    _mirror_upper(S)
    cross = np.einsum("s,isb,jsb->ijb", Wc, dX, dZ)  # P_xz (n, m, B)
    residual = z - z_hat
    if missing is not None:
        residual = np.where(missing, 0.0, residual)
    gain, whitened = _gain_and_whitened(S, cross, residual)
    nis = (residual * whitened).sum(axis=0)
    used = nis <= threshold
    if missing is not None:
        used &= ~missing
    cov_post = cov - _matmul(gain, cross.swapaxes(0, 1))  # K S Kᵀ = K P_xzᵀ
    _mirror_upper(cov_post)
    mean_post = mean + _matvec(gain, residual)
    return (_select(used, mean_post, mean), _select(used, cov_post, cov), z_hat, S, nis, used)


# ----------------------------------------------------------------- inverse depth


def inverse_depth(v) -> np.ndarray:
    """The involution v -> (v_k / v_2 for k != 2, 1 / v_2), (..., n) -> (..., n).

    From a state x = (px, py, pz, vx, vy, vz) (m, m/s; pz > 0) it gives inverse-depth
    coordinates y = (px/pz, py/pz, 1/pz, vx/pz, vy/pz, vz/pz) (1, 1, 1/m, 1/s, 1/s, 1/s),
    and from y it gives x back: the map is its own inverse. Requires v_2 > 0
    (``ValueError`` otherwise).
    """
    v = check_shape("v", v, (None,), allow_batch=True)
    depth = v[..., DEPTH]
    if not (depth > 0).all():
        raise ValueError(f"v: expected a positive depth component v[..., {DEPTH}] (pz > 0 or "
                         f"1/pz > 0), got {float(np.min(depth)):.4g}")
    out = v / depth[..., None]
    out[..., DEPTH] = 1.0 / depth
    return out


def inverse_depth_jacobian(v) -> np.ndarray:
    """d inverse_depth(v) / dv, (..., n, n): 1 / v_2 on the diagonal (k != 2), column 2
    -v_k / v_2² (k != 2) and -1 / v_2² at (2, 2)."""
    v = check_shape("v", v, (None,), allow_batch=True)
    n = v.shape[-1]
    depth = v[..., DEPTH]
    if not (depth > 0).all():
        raise ValueError(f"v: expected a positive depth component v[..., {DEPTH}], got "
                         f"{float(np.min(depth)):.4g}")
    J = np.zeros(v.shape + (n,))
    index = np.arange(n)
    J[..., index, index] = (1.0 / depth)[..., None]
    J[..., :, DEPTH] = -v / depth[..., None] ** 2
    J[..., DEPTH, DEPTH] = -1.0 / depth**2
    return J


def to_inverse_depth(mean, cov):
    """A Gaussian N(mean (..., n), cov (..., n, n)) in x mapped to y, linearised at the mean.

    Returns ``(inverse_depth(mean), J cov Jᵀ)`` with J the Jacobian at the mean.
    """
    J = inverse_depth_jacobian(mean)
    return inverse_depth(mean), J @ cov @ np.swapaxes(J, -1, -2)


#: The map is an involution: the way back is the same function.
from_inverse_depth = to_inverse_depth


class InverseDepthModel:
    """A model of :mod:`common.kalman` whose state is y = inverse_depth(x) of ``base``'s x.

    ``system_matrix()``, ``process_noise_covariance()`` and ``observation_noise_covariance()``
    are ``base``'s (the dynamics stay those of x; :func:`inverse_depth_predict` applies
    them); h(y) = base.h(inverse_depth(y)), H(y) = base.H(x) · d inverse_depth / dy.
    """

    def __init__(self, base):
        self.base = base

    def system_matrix(self):
        return self.base.system_matrix()

    def process_noise_covariance(self):
        return self.base.process_noise_covariance()

    def observation_noise_covariance(self):
        return self.base.observation_noise_covariance()

    def observation(self, y):
        """h(y) (..., m) for y (..., n) with y_2 = 1/pz > 0."""
        return self.base.observation(inverse_depth(y))

    def observation_state_jacobian(self, y):
        """dh/dy (..., m, n) = H(x) J(y), x = inverse_depth(y)."""
        return self.base.observation_state_jacobian(inverse_depth(y)) @ inverse_depth_jacobian(y)


def inverse_depth_predict(mean, cov, A, Q):
    """EKF prediction in inverse-depth coordinates; layout and returns as :func:`predict`.

    y⁻ = φ(A φ(y)) for the involution φ = :func:`inverse_depth`; F = J(A x) A J(y),
    P⁻ = F P Fᵀ + G Q Gᵀ with G = J(x⁻) (the noise enters x linearly). A (n, n); Q (n, n)
    or (n, n, 1) with a batch.
    """
    batched = mean.ndim == 2
    Q = Q[..., 0] if batched else Q
    y = mean.T if batched else mean
    try:
        x = inverse_depth(y)
        x_next = x @ A.T
        y_next = inverse_depth(x_next)
        J_from, J_to = inverse_depth_jacobian(x_next), inverse_depth_jacobian(y)
    except ValueError as error:
        raise FilterDivergenceError(f"the prediction left the domain pz > 0 ({error})") from None
    F = J_from @ A @ J_to  # (..., n, n)
    P = cov.transpose(2, 0, 1) if batched else cov
    cov_next = F @ P @ np.swapaxes(F, -1, -2) + J_from @ Q @ np.swapaxes(J_from, -1, -2)
    cov_next = 0.5 * (cov_next + np.swapaxes(cov_next, -1, -2))
    if batched:
        return np.ascontiguousarray(y_next.T), np.ascontiguousarray(cov_next.transpose(1, 2, 0))
    return y_next, cov_next


# ----------------------------------------------------------------- the filters


INVERSE_DEPTH_STEPS = FilterSteps(inverse_depth_predict, update)


def run_ekf(model, observations, mean0, cov0) -> FilterResult:
    """The graded EKF (:func:`common.kalman.run_filter` with its default steps)."""
    return run_filter(model, observations, mean0, cov0)


def run_iekf(model, observations, mean0, cov0, iterations: int = 3) -> FilterResult:
    """The iterated EKF with ``iterations`` Gauss-Newton steps per update (1: the EKF)."""
    steps = FilterSteps(predict, functools.partial(iterated_update, iterations=iterations))
    return run_filter(model, observations, mean0, cov0, filter_steps=steps)


def run_ukf(model, observations, mean0, cov0, alpha: float = 1.0, beta: float = 2.0,
            kappa: float = 0.0) -> FilterResult:
    """The unscented KF with scaled sigma points (α, β, κ as filterpy's MerweScaledSigmaPoints)."""
    steps = FilterSteps(predict, functools.partial(unscented_update, alpha=alpha, beta=beta,
                                                   kappa=kappa))
    return run_filter(model, observations, mean0, cov0, filter_steps=steps)


def run_inverse_depth(model, observations, mean0, cov0) -> FilterResult:
    """The EKF in inverse-depth coordinates; means (..., N, n) and covs in x = (p, v).

    The prior N(mean0, cov0) in x is mapped to y linearised at mean0 (pz > 0 required),
    and each posterior back to x the same way (:func:`from_inverse_depth`).
    """
    y0, P0 = to_inverse_depth(mean0, cov0)
    result = run_filter(InverseDepthModel(model), observations, y0, P0,
                        filter_steps=INVERSE_DEPTH_STEPS)
    means, covs = from_inverse_depth(result.means, result.covs)
    return FilterResult(means, covs, result.predicted_obs_means, result.predicted_obs_covs,
                        result.nis, result.accepted)


#: The filters compared beside the EKF (figures 2f and 3), by name.
FILTERS = {"ekf": run_ekf, "iekf": run_iekf, "ukf": run_ukf, "inverse_depth": run_inverse_depth}
