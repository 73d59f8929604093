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

import functools
from dataclasses import dataclass

import numpy as np
from scipy.linalg import lapack
from scipy.stats import chi2

from common.checks import (
    GradedFunctionError,
    as_real_array,
    check_covariance,
    check_finite,
    check_shape,
)


class FilterDivergenceError(np.linalg.LinAlgError):
    """The filter cannot go on: S not positive definite, a non-finite value, or a state
    estimate outside the model's domain (e.g. behind the camera).

    ``step`` is the time t = 1..N of the failing step (None inside :func:`solve_spd`),
    ``trajectory`` the index in the batch (0 for one trajectory, None when unknown).
    A ``numpy.linalg.LinAlgError``, so also a ``ValueError``.
    """

    def __init__(self, message: str, *, step: int | None = None,
                 trajectory: int | None = None):
        super().__init__(message)
        self.step, self.trajectory = step, trajectory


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
    z = as_real_array("observations", observations)
    if z.ndim not in (2, 3) or z.shape[-1] != dim:
        raise ValueError(f"observations: expected shape (N, {dim}) or (B, N, {dim}), got {z.shape}")
    if z.ndim == 3 and z.shape[0] == 0:
        raise ValueError(f"observations: expected a batch of at least one trajectory "
                         f"(B >= 1 in (B, N, {dim})), got shape {z.shape}")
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
            raise FilterDivergenceError(f"S is not positive definite: {S.tolist()}",
                                        trajectory=0)
        return x
    m = S.shape[0]
    L = [[None] * m for _ in range(m)]
    for j in range(m):
        pivot = S[j, j] - sum(L[j][k] ** 2 for k in range(j))
        if not (pivot > 0).all():  # also catches NaN
            first = int(np.flatnonzero(~(pivot > 0))[0])
            raise FilterDivergenceError(f"S is not positive definite for trajectory {first}: "
                                        f"{S[..., first].tolist()}", trajectory=first)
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
    try:
        z_hat = model.observation(states)
        H = model.observation_state_jacobian(states)
    except ValueError as error:
        first = _failing_state(model, states)
        raise FilterDivergenceError(
            f"the predicted state x̂⁻ = {_column(mean, first, batched)} is outside the "
            f"model's domain ({error})", trajectory=first) from None
    z_hat, H = check_model_outputs(model, states, z_hat, H, R.shape[0])
    if batched:
        z_hat, H = z_hat.T, np.ascontiguousarray(H.transpose(1, 2, 0))
    PHt = _matmul(cov, H.swapaxes(0, 1))
    S = _matmul(H, PHt) + R
    _mirror_upper(S)  # exactly symmetric, as the returned predicted_obs_covs
    residual = z - z_hat
    if missing is not None:
        residual = np.where(missing, 0.0, residual)
    # One solve gives the gain K = P Hᵀ S⁻¹ = (S⁻¹ H P)ᵀ and S⁻¹ r for the NIS. A
    # non-finite S or residual is told apart from an S that is not positive definite:
    # checked before a batched solve, after a failed single one (LAPACK's solve checks it).
    if batched:
        _check_finite_innovation(mean, z_hat, S, residual, batched)
    rhs = np.concatenate([PHt.swapaxes(0, 1), residual[:, None]], axis=1)
    try:
        solved = solve_spd(S, rhs)
    except FilterDivergenceError:
        _check_finite_innovation(mean, z_hat, S, residual, batched)
        raise
    gain, S_inv_residual = solved[:, :-1].swapaxes(0, 1), solved[:, -1]
    with np.errstate(over="ignore"):  # an absurd detection's NIS is inf: over any gate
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
    # Symmetrise: rounding leaves an asymmetry that later steps amplify when R is tiny
    # (R = 1e-12 I broke S's positive-definiteness after ~360 steps).
    _mirror_upper(cov_post)
    # A non-finite posterior is caught by the next step's checks (or, after the last
    # step, by run_filter's), which name this step as the one that produced it.
    mean_post = mean + _matvec(gain, residual)
    # Without gating or missing rows every measurement is used: skip the selection.
    if (missing is not None or threshold < np.inf) and not used.all():
        mean_post = np.where(used, mean_post, mean)
        cov_post = np.where(used, cov_post, cov)
    return mean_post, cov_post, z_hat, S, nis, used


def check_model_outputs(model, states: np.ndarray, z_hat, H, m: int):
    """``(z_hat, H)`` as float arrays after checking the shapes that ``model``'s graded
    functions returned for ``states`` (..., n): ``observation`` (..., m) and
    ``observation_state_jacobian`` (..., m, n), m the size of R.

    A wrong shape (a student's transposed Jacobian, an h that drops a coordinate) is a
    ``common.checks.GradedFunctionError`` (a ``ValueError``) naming the function, what it
    returned and what was expected, in one line, instead of a broadcasting error deep in the
    update.
    """
    lead, n = states.shape[:-1], states.shape[-1]
    for name, value, expected in (("observation", z_hat, lead + (m,)),
                                  ("observation_state_jacobian", H, lead + (m, n))):
        shape = np.shape(value)
        if shape != expected:
            raise GradedFunctionError(
                f"{type(model).__name__}.{name}(x) returned shape {shape} for a state x of "
                f"shape {states.shape}; expected {expected} (m = {m} measurements, as R "
                f"= observation_noise_covariance(), n = {n} states)")
    return np.asarray(z_hat, dtype=float), np.asarray(H, dtype=float)


def check_estimates_in_front(means: np.ndarray) -> None:
    """Raise :class:`FilterDivergenceError` if a posterior mean ([B,] N, 6) lies behind the
    camera (z <= 0): measurements pulled the depth through z = 0, and every later estimate
    is meaningless (the next prediction may even come back in front). Names the first step
    t and trajectory."""
    behind = ~(means[..., 2] > 0)
    if not behind.any():
        return
    index = tuple(int(i) for i in np.argwhere(behind)[0])
    t, b = index[-1] + 1, (index[0] if means.ndim == 3 else 0)
    where = f"trajectory {b} of {means.shape[0]}" if means.ndim == 3 else "the one trajectory"
    raise FilterDivergenceError(
        f"filter diverged at step t = {t} of 1..{means.shape[-2]} ({where}): the estimate's "
        f"depth is z = {means[index][2]:.4g} m, behind the camera; the measurements pulled it "
        "through z = 0 (outliers? nis_gate rejects them)", step=t, trajectory=b)


def _check_finite_innovation(mean, z_hat, S, residual, batched: bool) -> None:
    """Raise :class:`FilterDivergenceError` if h(x̂⁻), the residual or S is not finite."""
    if np.isfinite(S).all() and np.isfinite(residual).all():
        return
    first = _first_non_finite(batched, S, residual)
    raise FilterDivergenceError(
        f"a non-finite predicted measurement or its covariance: h(x̂⁻) = "
        f"{_column(z_hat, first, batched)}, S = {_column(S, first, batched)} at x̂⁻ = "
        f"{_column(mean, first, batched)}", trajectory=first)


@functools.cache
def _triangles(n: int):
    """Index pairs of the strict lower triangle of an n x n matrix and of its mirror image,
    and the boolean mask (n, n) of the strict upper triangle."""
    rows, cols = np.tril_indices(n, -1)
    return (rows, cols), (cols, rows), np.triu(np.ones((n, n), dtype=bool), 1)


def _mirror_upper(X: np.ndarray) -> None:
    """Copy the strict upper triangle of X (n, n) or batch-last (n, n, B) onto the lower, in place.

    Exactly symmetric afterwards. Batch-last, this costs a fifteenth of averaging with the
    transpose (a strided copy); for one matrix a masked copy is the cheapest (~0.7 µs).
    """
    lower, upper, upper_mask = _triangles(X.shape[0])
    if X.ndim == 2:
        np.copyto(X.T, X, where=upper_mask)
    else:
        X[lower] = X[upper]


def _column(x: np.ndarray, trajectory: int | None, batched: bool) -> list:
    """Trajectory ``trajectory`` of a batch-last array (all of an unbatched one), rounded."""
    if batched and trajectory is not None:
        x = x[..., trajectory]
    return np.round(x, 6).tolist()


def _failing_state(model, states: np.ndarray) -> int | None:
    """Index of the first state of (B, n) where the model's h or H raises (0 for one state)."""
    if states.ndim == 1:
        return 0
    for b, state in enumerate(states):
        try:
            model.observation(state)
            model.observation_state_jacobian(state)
        except ValueError:
            return b
    return None


def _first_non_finite(batched: bool, *arrays) -> int:
    """First trajectory (the last axis of batch-last arrays) where any array is non-finite."""
    if not batched:
        return 0
    for x in arrays:
        bad = ~np.isfinite(x).reshape(-1, x.shape[-1]).all(axis=0)
        if bad.any():
            return int(np.flatnonzero(bad)[0])
    return 0


def check_model(model) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A (n, n), Q (n, n) and R (m, m) of ``model``, checked: finite, Q and R covariances.

    Raises ``ValueError`` naming the matrix, the expected and the actual value.
    """
    A = check_finite("system_matrix()", as_real_array("system_matrix()", model.system_matrix()))
    if A.ndim != 2 or A.shape[0] != A.shape[1]:
        raise ValueError(f"system_matrix(): expected a square matrix (n, n), got shape {A.shape}")
    n = A.shape[0]
    Q = check_covariance("process_noise_covariance()", model.process_noise_covariance(), n)
    R = as_real_array("observation_noise_covariance()", model.observation_noise_covariance())
    if R.ndim != 2 or R.shape[0] != R.shape[1] or R.shape[0] == 0:
        raise ValueError(f"observation_noise_covariance(): expected a square matrix (m, m), "
                         f"got shape {R.shape}")
    R = check_covariance("observation_noise_covariance()", R, R.shape[0])
    return A, Q, R


@dataclass(frozen=True)
class FilterSteps:
    """The two steps of the filter loop: ``predict(mean, cov, A, Q) -> (mean, cov)`` and
    ``update(model, mean, cov, z, missing, R, threshold) -> (mean, cov, z_hat, S, nis, used)``,
    with the signatures, layouts (one trajectory, or batch-last) and returns of
    :func:`predict` and :func:`update`. Other filters (iterated, unscented, another state
    parametrisation: :mod:`common.filters`) supply their own and share the loop.
    """

    predict: object
    update: object


#: The extended (for a linear model: the ordinary) Kalman filter's steps, the default.
EKF_STEPS = FilterSteps(predict, update)


def run_filter(model, observations, mean0, cov0, *, nis_gate: float | None = None,
               prior_names: tuple[str, str] = ("mean0", "cov0"),
               filter_steps: FilterSteps | None = None):
    """Filter ``observations`` (N, m) or (B, N, m) from the prior N(mean0, cov0).

    ``mean0`` (n,) or (B, n) and ``cov0`` (n, n) or (B, n, n) describe the state at
    t = 0; the observations are those of t = 1..N. With ``nis_gate``, an NIS threshold
    (for example ``gate_threshold(m, 0.999)``), a measurement whose NIS exceeds it is
    rejected and the step keeps the prediction. Returns a :class:`FilterResult`; with
    a batch its arrays are views of time-major storage (not C-contiguous).

    The inputs are checked first (``ValueError`` naming the argument, the expected and the
    actual value): observations as in :func:`check_observations`; ``mean0`` finite;
    ``cov0``, Q and R finite, symmetric and positive semi-definite (:func:`check_covariance`).
    ``prior_names`` are the names of mean0 and cov0 in those messages (a caller's own
    argument names, such as ``("mu_0", "sigma_0")``).
    ``filter_steps``: a :class:`FilterSteps` (default ``EKF_STEPS``: the extended Kalman filter).
    A filter that cannot go on raises :class:`FilterDivergenceError` naming the step t,
    the trajectory and what went wrong.
    """
    steps_of = EKF_STEPS if filter_steps is None else filter_steps
    if not isinstance(steps_of, FilterSteps):
        raise ValueError(f"filter_steps: expected a FilterSteps (such as EKF_STEPS) or None, "
                         f"got {type(filter_steps).__name__}")
    A, Q, R = check_model(model)
    n, m = A.shape[0], R.shape[0]
    z, missing = check_observations(observations, m)
    batch, steps = z.shape[:-2], z.shape[-2]
    if (not isinstance(prior_names, tuple) or len(prior_names) != 2
            or not all(isinstance(name, str) for name in prior_names)):
        raise ValueError(f"prior_names: expected two names (mean, covariance) such as "
                         f"('mean0', 'cov0'), got {prior_names!r}")
    mean_name, cov_name = prior_names
    mean0 = check_finite(mean_name, check_shape(mean_name, mean0, (n,), allow_batch=True))
    cov0 = check_covariance(cov_name, cov0, n, allow_batch=True)
    try:
        mean = np.broadcast_to(mean0, batch + (n,))
        cov = np.broadcast_to(cov0, batch + (n, n))
    except ValueError:
        raise ValueError(f"{mean_name}, {cov_name}: expected shapes ({n},) and ({n}, {n}), "
                         f"or a batch {batch} like the observations, got {mean0.shape} and "
                         f"{cov0.shape}") from None
    if nis_gate is not None and (isinstance(nis_gate, (bool, np.bool_))
                                 or not isinstance(nis_gate, (int, float, np.integer,
                                                              np.floating))):
        raise ValueError(f"nis_gate: expected a number (an NIS threshold >= 1) or None, got "
                         f"{type(nis_gate).__name__} {nis_gate!r}")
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

    last_prior = None  # x̂⁻ of the previous step, for the message of a divergence
    for t in range(steps):
        last_posterior = mean
        try:  # a predict of another parametrisation may leave the model's domain too
            mean, cov = steps_of.predict(mean, cov, A, Q)
            prior = mean
            mean, cov, z_hat, S, nis[t], accepted[t] = steps_of.update(
                model, mean, cov, z[t], None if missing is None else missing[t], R, threshold)
        except FilterDivergenceError as error:
            raise _diverged(error, t, steps, last_prior, last_posterior, nis, batch,
                            m) from None
        last_prior = prior
        means[t], covs[t] = batch_first(mean), batch_first(cov)
        obs_means[t], obs_covs[t] = batch_first(z_hat), batch_first(S)
    _check_finite_outputs(means, covs, obs_means, obs_covs, batch)
    if missing is not None:
        nis[missing] = np.nan
    outputs = (means, covs, obs_means, obs_covs, nis, accepted)
    if not batch:
        return FilterResult(*outputs)
    # A copy to batch-major order would cost about a third of the filter: return views.
    return FilterResult(*(x.swapaxes(0, 1) for x in outputs))


def _check_finite_outputs(means, covs, obs_means, obs_covs, batch) -> None:
    """Refuse a non-finite result (time-major arrays (N, [B,] ...)) that no step caught.

    A non-finite posterior is refused by the next step's checks, so only the last step's
    is checked here, with every predicted measurement and S (small arrays): that catches
    a model whose h or H is non-finite without raising. Names the first step t and
    trajectory.
    """
    steps = len(means)
    arrays = (("posterior mean", means[-1:], steps), ("posterior covariance", covs[-1:], steps),
              ("predicted measurement", obs_means, 1),
              ("predicted measurement covariance S", obs_covs, 1))
    if all(np.isfinite(x).all() for _, x, _ in arrays):
        return
    lead = 1 + len(batch)
    for name, x, first_step in arrays:
        bad = ~np.isfinite(x).reshape(x.shape[:lead] + (-1,)).all(axis=-1)
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            t, b = first_step + first[0], (first[1] if batch else 0)
            where = f"trajectory {b} of {batch[0]}" if batch else "the one trajectory"
            raise FilterDivergenceError(
                f"filter diverged at step t = {t} of 1..{steps} ({where}): a non-finite "
                f"{name}, {np.round(x[first], 4).tolist()}", step=t, trajectory=b)


def _diverged(error: FilterDivergenceError, t: int, steps: int, last_prior, last_posterior,
              nis, batch, m: int) -> FilterDivergenceError:
    """``error`` at loop index ``t`` as a divergence at step t + 1 of 1..``steps``.

    Names the trajectory and, after the first step, what the previous update did: it
    moved the estimate from ``last_prior`` (x̂⁻ of step t) to ``last_posterior`` (x̂ of
    step t), batch-last arrays (n, B) or (n,). An NIS of that update far above chi²(m)
    points at an outlier measurement, and the message says how to gate it.
    """
    b = error.trajectory
    if batch:
        where = f"trajectory {b} of {batch[0]}" if b is not None else "a trajectory"
    else:
        where = "the one trajectory"
    message = f"filter diverged at step t = {t + 1} of 1..{steps} ({where}): {error}"
    if t > 0 and (b is not None or not batch):
        pick = (lambda x: x[..., b]) if batch else (lambda x: x)
        score = nis[t - 1][b] if batch else nis[t - 1]
        message += (f"; the update at step t = {t} (NIS {float(score):.3g}) had moved the state "
                    f"estimate from {np.round(pick(last_prior), 4).tolist()} to "
                    f"{np.round(pick(last_posterior), 4).tolist()}")
        if score > gate_threshold(m, 1 - 1e-9):
            message += (f"; an NIS that large is an outlier measurement: "
                        f"nis_gate=gate_threshold({m}, 0.999) rejects it")
    return FilterDivergenceError(message, step=t + 1, trajectory=b)
