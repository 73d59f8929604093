"""Input validation at the public boundary: one helper, clear messages."""

from __future__ import annotations

import numpy as np


def check_shape(name: str, array, expected: tuple, *, allow_batch: bool = False) -> np.ndarray:
    """Return ``array`` as a float ndarray after checking its trailing shape.

    ``expected`` lists the trailing dimensions: an int is a required size, ``None`` or a
    name such as ``"H"`` matches any size (the name is shown in the message). With
    ``allow_batch`` any number of leading (batch) dimensions may precede them.
    Raises ``ValueError`` naming the expected and the actual shape.
    """
    arr = np.asarray(array, dtype=float)
    n = len(expected)
    if arr.shape[arr.ndim - n:] == expected and (allow_batch or arr.ndim == n):
        return arr  # the common case, checked cheaply
    ok = arr.ndim >= n if allow_batch else arr.ndim == n
    if ok and n:
        ok = all(not isinstance(e, int) or e == s
                 for e, s in zip(expected, arr.shape[arr.ndim - n:]))
    if not ok:
        names = ", ".join("N" if e is None else str(e) for e in expected)
        if allow_batch:
            want = f"(..., {names})"
        else:
            want = f"({names},)" if n == 1 else f"({names})"
        raise ValueError(f"{name}: expected shape {want}, got {tuple(arr.shape)}")
    return arr


def check_in_front(name: str, points: np.ndarray) -> None:
    """Raise ``ValueError`` unless every point (..., 3+) has depth z > 0 (camera frame)."""
    nearest = points[..., 2].min()
    if not nearest > 0:  # also catches NaN
        raise ValueError(
            f"{name}: expected every point in front of the camera (z > 0), got z = {nearest:.4g}"
        )
