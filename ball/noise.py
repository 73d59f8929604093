"""Problem 4's observation noise: R from the detector's residuals, and its JSON file.

``pset4 train`` estimates R (3, 3) m² (``residual_covariance``) and the NIS gate from
the detector's errors on the in-view Q4A test images and stores them with
``save_noise``; the filter reads them back through ``read_noise_file`` (parsed once per
file version). numpy only: reading R never loads torch.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

from common.checks import check_shape
from pset4.errors import BadInputError
from pset4.io import atomic_path, load_json


def residual_covariance(predictions, truth) -> np.ndarray:
    """Diagonal observation-noise covariance R (3, 3) in m² from detector residuals.

    ``predictions`` and ``truth`` (N, 3) in metres. R_kk = mean over the N samples
    of (prediction - truth)_k²: the per-axis mean squared residual, i.e. the
    variance about zero, so that a systematic bias of the detector counts as noise
    rather than making the filter over-confident. Rows with NaN are ignored.
    """
    p = check_shape("predictions", predictions, (None, 3))
    t = check_shape("truth", truth, (p.shape[0], 3))
    residual = p - t
    residual = residual[np.isfinite(residual).all(axis=1)]
    if len(residual) < 2:
        raise ValueError(f"predictions: expected at least 2 finite rows, got {len(residual)}")
    return np.diag(np.mean(residual**2, axis=0))


def normalized_errors(predictions, truth, R) -> np.ndarray:
    """rᵀ R⁻¹ r (N,) of the residuals r = predictions - truth (N, 3) m; R (3, 3) m²."""
    r = np.asarray(predictions, dtype=float) - np.asarray(truth, dtype=float)
    return np.einsum("ni,in->n", r, np.linalg.solve(R, r.T))


def save_noise(R: np.ndarray, path: Path, note: str = "", model: str = "",
               gate: dict | None = None, extra: dict | None = None) -> Path:
    """Store the diagonal of R (3, 3) m², and the NIS gate, as JSON at ``path`` atomically.

    ``model`` names the checkpoint whose residuals (and predictions) these are; ``gate``
    (``{"nis": threshold, ...}``) is the outlier gate calibrated on the same detector;
    ``extra`` (plain numbers and strings) is stored beside them (e.g. the baseline's MSE).
    """
    R = check_shape("R", R, (3, 3))
    payload = {**(extra or {}), "R_diagonal_m2": np.diag(R).tolist(), "note": note,
               "model": model}
    if gate is not None:
        payload["gate"] = gate
    with atomic_path(path, force=True) as tmp:
        tmp.write_text(json.dumps(payload, indent=2) + "\n")
    return Path(path)


_NOISE_CACHE: dict = {}


def read_noise_file(path: Path) -> dict | None:
    """The checked contents of ``save_noise``'s file, parsed once per file version.

    Returns None when there is no file, else ``{"R": (3, 3) m² (a copy), "gate": NIS
    threshold or None, "gate_info": the stored dict or None, "model": checkpoint name,
    "raw": the whole parsed object}``.
    R's diagonal must be 3 finite positive numbers and the gate finite and >= 1, else
    ``BadInputError`` naming ``pset4 train``. The parse is cached on (path, size,
    modification time), so a rewritten file is read again.
    """
    path = Path(path)
    try:
        stat = os.stat(path)
    except FileNotFoundError:
        return None
    key = (str(path.resolve()), stat.st_size, stat.st_mtime_ns)
    if key not in _NOISE_CACHE:
        _NOISE_CACHE.clear()
        _NOISE_CACHE[key] = _parse_noise(path)
    cached = _NOISE_CACHE[key]
    return {**cached, "R": cached["R"].copy()}


def _parse_noise(path: Path) -> dict:
    value = load_json(path, command="pset4 train --force", what="observation noise file")
    diagonal = value.get("R_diagonal_m2")
    try:
        diagonal = np.asarray(diagonal, dtype=float)
    except (TypeError, ValueError):
        diagonal = np.array([np.nan])
    if diagonal.shape != (3,) or not np.all(np.isfinite(diagonal)) or not np.all(diagonal > 0):
        raise BadInputError(f"R_diagonal_m2: expected 3 finite positive variances (m²), got "
                            f"{value.get('R_diagonal_m2')!r}", path=path,
                            command="pset4 train --force")
    gate_info = value.get("gate")
    gate = None
    if gate_info is not None:
        nis = gate_info.get("nis") if isinstance(gate_info, dict) else None
        if (isinstance(nis, bool) or not isinstance(nis, (int, float))
                or not np.isfinite(nis) or nis < 1):
            raise BadInputError(f"gate.nis: expected a finite NIS threshold >= 1, got {nis!r}",
                                path=path, command="pset4 train --force")
        gate = float(nis)
    model = value.get("model", "")
    if not isinstance(model, str):
        raise BadInputError(f"model: expected a checkpoint name, got {model!r}", path=path,
                            command="pset4 train --force")
    return {"R": np.diag(diagonal), "gate": gate, "gate_info": gate_info, "model": model,
            "raw": value}
