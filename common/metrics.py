"""The error metrics of problems 2 to 4: RMSE per axis, the RMS error norm, posterior std.

Errors are estimate minus truth, (..., k) with the k axes (x, y, z[, vx, vy, vz]) last;
every function reduces over leading axes only and returns plain floats where it returns
one number. A row (the k entries of one estimate) that holds a NaN or inf is a missing
estimate: :func:`rmse` and :func:`rms_norm` leave such rows out (p4's detector misses
balls; the filters of p2 and p3 never produce one).
"""

from __future__ import annotations

import numpy as np

#: Names of the six state axes (position m, velocity m/s), in the order of the state.
STATE_NAMES = ("x", "y", "z", "vx", "vy", "vz")


def _finite_rows(errors) -> np.ndarray:
    """errors (N, k) as floats without the rows holding a non-finite entry."""
    e = np.asarray(errors, dtype=float)
    return e[np.isfinite(e).all(axis=-1)]


def rmse(errors, axis=None) -> np.ndarray:
    """Root-mean-square error per axis, sqrt(mean e²), of errors (..., k).

    ``axis`` (an int or a tuple of leading axes) is what is averaged over; the default,
    None, averages over every leading axis -> (k,). With the default, rows with a
    non-finite entry are left out; with an explicit ``axis`` every entry counts.
    """
    e = np.asarray(errors, dtype=float)
    if axis is None:
        e = _finite_rows(e.reshape(-1, e.shape[-1]))
        axis = 0
    return np.sqrt(np.mean(e**2, axis=axis))


def rms_norm(errors) -> float:
    """sqrt(mean |e|²) over the rows of errors (..., k): the RMSE of the k-D error vector
    (the "3D RMSE" of a position), rows with a non-finite entry left out."""
    e = np.asarray(errors, dtype=float)
    e = _finite_rows(e.reshape(-1, e.shape[-1]))
    return float(np.sqrt(np.mean(np.sum(e**2, axis=-1))))


def posterior_std(covs) -> np.ndarray:
    """Standard deviations sqrt(diag P) (..., n) of covariances (..., n, n)."""
    return np.sqrt(np.diagonal(np.asarray(covs, dtype=float), axis1=-2, axis2=-1))


def by_axis(values, names=STATE_NAMES) -> dict:
    """{name: float} of values (k,) (k <= len(names)): {"x": .., "y": .., ...}."""
    return {name: float(v) for name, v in zip(names, np.asarray(values, dtype=float))}
