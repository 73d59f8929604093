"""The fly's (and the ball's) process model: a damped double integrator, dt = 0.1 s.

State x = (px, py, pz, vx, vy, vz) in the (left) camera frame, metres and m/s:
p_{t+1} = p_t + dt v_t,  v_{t+1} = 0.8 v_t + w_t,  w_t ~ N(0, 0.05 I3).
"""

from __future__ import annotations

import numpy as np

DT = 0.1
VELOCITY_DAMPING = 0.8
VELOCITY_NOISE = 0.05
#: The fly starts on the fingertip at rest: p0 = (0.5, 0, 5) m, v0 = 0.
INITIAL_MEAN = np.array([0.5, 0.0, 5.0, 0.0, 0.0, 0.0])
#: The course starter's P0 = blockdiag(0.01 I3, 0 I3), hard-coded in its ``EKF`` and used
#: by its grader: the default prior of problems 2 and 3 (position uncertain, velocity zero).
STARTER_INITIAL_COV = np.diag([0.01, 0.01, 0.01, 0.0, 0.0, 0.0])
#: The handout's text: P0 = blockdiag(0.1 I3, 0 I3), one argument away (``EKF(z, sigma_0=...)``).
HANDOUT_INITIAL_COV = np.diag([0.1, 0.1, 0.1, 0.0, 0.0, 0.0])
#: The prior of problems 2 and 3 and of their Monte Carlo studies.
DEFAULT_INITIAL_COV = STARTER_INITIAL_COV
#: Kept for problem 4 (its own choice of prior): the handout's value, as before.
INITIAL_COV = HANDOUT_INITIAL_COV


def system_matrix(dt: float = DT, damping: float = VELOCITY_DAMPING) -> np.ndarray:
    """A (6, 6) = [[I3, dt I3], [0, damping I3]]."""
    eye = np.eye(3)
    return np.block([[eye, dt * eye], [np.zeros((3, 3)), damping * eye]])


def process_noise_covariance(variance: float = VELOCITY_NOISE) -> np.ndarray:
    """Q (6, 6) = blockdiag(0 I3, variance I3): the noise w = dt a enters the velocity only."""
    return np.diag([0.0, 0.0, 0.0, variance, variance, variance])


def gaussian_sqrt(cov: np.ndarray) -> np.ndarray:
    """A matrix L with L Lᵀ = cov for a symmetric positive semi-definite (maybe singular) cov."""
    values, vectors = np.linalg.eigh(cov)
    return vectors * np.sqrt(np.clip(values, 0.0, None))


def check_steps(T) -> int:
    """``T`` as an int number of time steps >= 1; ``ValueError`` naming it otherwise."""
    if isinstance(T, bool) or not isinstance(T, (int, np.integer)) or T < 1:
        raise ValueError(f"T: expected an integer number of steps >= 1 (t = 0..T-1), got {T!r}")
    return int(T)


def starter_simulate(model, T: int, rng=None, initial_state=INITIAL_MEAN):
    """The course starter's simulation: ``(states (T, n), observations (T, m))``, t = 0..T-1.

    Draws only with ``multivariate_normal`` in the starter's order: x_0 = ``initial_state``
    (not sampled); z_0 = h(x_0) + v_0; then for t = 1..T-1: w_t ~ N(0, Q) (the full n x n
    Q), x_t = A x_{t-1} + w_t, v_t ~ N(0, R), z_t = h(x_t) + v_t. ``rng`` None draws from
    numpy's global generator (``np.random.multivariate_normal``, so ``np.random.seed(402)``
    before the call fixes the result); otherwise a ``numpy.random.Generator`` or
    ``RandomState`` whose ``multivariate_normal`` is used in the same order.
    """
    T = check_steps(T)
    draw = (np.random if rng is None else rng).multivariate_normal
    A = model.system_matrix()
    Q = model.process_noise_covariance()
    R = model.observation_noise_covariance()
    n, m = A.shape[0], R.shape[0]
    states, observations = np.empty((T, n)), np.empty((T, m))
    states[0] = initial_state
    observations[0] = model.observation(states[0]) + draw(np.zeros(m), R)
    for t in range(1, T):
        w = draw(np.zeros(n), Q)
        states[t] = A @ states[t - 1] + w
        v = draw(np.zeros(m), R)
        observations[t] = model.observation(states[t]) + v
    return states, observations


def simulate(model, rng: np.random.Generator, steps: int, initial_state, batch: tuple = ()):
    """Simulate ``steps`` states and noisy measurements of ``model``, t = 0..steps-1.

    ``initial_state`` (n,) or (*batch, n) is x_0. Returns ``(states (*batch, steps, n),
    observations (*batch, steps, m))``; z_t = h(x_t) + v_t with v_t ~ N(0, R),
    x_{t+1} = A x_t + w_t with w_t ~ N(0, Q).
    """
    steps = check_steps(steps)
    A = model.system_matrix()
    Q_sqrt = gaussian_sqrt(model.process_noise_covariance())
    R_sqrt = gaussian_sqrt(model.observation_noise_covariance())
    n, m = A.shape[0], R_sqrt.shape[0]
    batch = tuple(batch)
    states = np.empty(batch + (steps, n))
    states[..., 0, :] = np.broadcast_to(initial_state, batch + (n,))
    process_noise = rng.standard_normal(batch + (steps - 1, n)) @ Q_sqrt.T
    for t in range(1, steps):
        states[..., t, :] = states[..., t - 1, :] @ A.T + process_noise[..., t - 1, :]
    measurement_noise = rng.standard_normal(batch + (steps, m)) @ R_sqrt.T
    return states, model.observation(states) + measurement_noise


def sample_initial_states(rng: np.random.Generator, runs: int, mean=INITIAL_MEAN,
                          cov=DEFAULT_INITIAL_COV):
    """Draw ``runs`` initial states x_0 ~ N(mean, cov), shape (runs, n), for Monte Carlo studies.

    The default ``cov`` is the prior the problem-2/3 filters assume (the starter's P0).
    """
    return mean + rng.standard_normal((runs, len(mean))) @ gaussian_sqrt(cov).T
