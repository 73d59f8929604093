"""Problem 4's observation noise: R from the detector's residuals, and its JSON file.

``pset4 train`` estimates R (3, 3) m² (``common.observation_noise.residual_covariance``)
and the NIS gate from the detector's errors on the in-view Q4A test images and stores them
with ``save_noise``; the filter reads them back through ``read_noise_file``, whose checks live in
``common.noise_file`` (the autograder's archive holds that module, not this one). numpy
only: reading R never loads torch.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from common import noise_file
from common.checks import check_shape
from pset4.atomic import atomic_path
from pset4.errors import BadInputError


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
    text = json.dumps(payload, indent=2) + "\n"
    noise_file.parse_noise(text, path)  # never write what the reader would refuse
    with atomic_path(path, force=True) as tmp:
        tmp.write_text(text, encoding="utf-8")
    return Path(path)


def read_noise_file(path: Path) -> dict | None:
    """The checked contents of ``save_noise``'s file (``common.noise_file.read_noise_file``:
    every field checked, parsed once per content); None only when there is no file.

    Returns ``{"R": (3, 3) m² (a copy), "gate": NIS threshold or None, "gate_info": the
    stored dict or None, "model": checkpoint name, "raw": the whole parsed object}``.
    A file that exists but cannot be used is a ``BadInputError`` naming the file, the bad
    field and ``pset4 train --force``.
    """
    try:
        return noise_file.read_noise_file(path)
    except noise_file.NoiseFileError as error:
        raise BadInputError(error.message, path=error.path, command=noise_file.REWRITE) from None
