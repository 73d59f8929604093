"""Filter consistency: NEES and NIS with chi-square bounds (Bar-Shalom et al., 2001, ch. 5)."""

from __future__ import annotations

import numpy as np
from scipy.stats import chi2


def normalized_squared(errors: np.ndarray, covs: np.ndarray) -> np.ndarray:
    """eᵀ P⁻¹ e for errors (..., k) and covariances (..., k, k), by a solve; shape (...)."""
    return np.einsum("...i,...i->...", errors, np.linalg.solve(covs, errors[..., None])[..., 0])


def average_band(dim: int, runs: int, probability: float = 0.95) -> tuple[float, float]:
    """Two-sided band for the average over ``runs`` independent chi²(dim) values.

    runs · mean ~ chi²(runs · dim), so the band is chi2.ppf((1 ∓ p)/2, runs · dim) / runs.
    """
    tail = (1.0 - probability) / 2.0
    return (
        float(chi2.ppf(tail, runs * dim) / runs),
        float(chi2.ppf(1.0 - tail, runs * dim) / runs),
    )


def consistency_summary(values: np.ndarray, dim: int, probability: float = 0.95) -> dict:
    """Summarise NEES or NIS ``values`` (runs, steps): per-step averages against the band.

    Returns ``{"per_step": (steps,), "mean", "band": (lo, hi), "fraction_in_band", "dim", "runs"}``.
    """
    runs = values.shape[0]
    per_step = np.nanmean(values, axis=0)
    lo, hi = average_band(dim, runs, probability)
    inside = (per_step >= lo) & (per_step <= hi)
    return {
        "per_step": per_step,
        "mean": float(np.nanmean(values)),
        "band": (lo, hi),
        "fraction_in_band": float(inside.mean()),
        "dim": dim,
        "runs": runs,
    }
