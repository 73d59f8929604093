"""Input validation at the public boundary: one helper, clear messages."""

from __future__ import annotations

import numpy as np

#: Relative tolerances of :func:`check_covariance`: |C - Cᵀ| <= SYMMETRY_TOL * max|C| and
#: the smallest eigenvalue >= -PSD_TOL * the largest |eigenvalue|.
SYMMETRY_TOL = 1e-9
PSD_TOL = 1e-9


class GradedFunctionError(ValueError):
    """A graded function (``observation``, ``observation_state_jacobian`` of a
    ``Q*_solution``) returned what the filter cannot use: the student's code, named with what
    it returned and what was expected, in one line (the ``pset4`` command prints it so)."""


def as_real_array(name: str, array) -> np.ndarray:
    """``array`` as a float ndarray; ``ValueError`` naming ``name`` unless it holds real numbers.

    Integers and floats of any width are real numbers; booleans, complex numbers (numpy
    would drop their imaginary part with a mere warning), strings and other objects are not.
    A masked entry of a ``numpy.ma.MaskedArray`` becomes NaN, the project's "no value": a
    wholly masked row of observations is a missing measurement (the filters predict only),
    and every other boundary treats it as it treats any NaN (most refuse it). Without this,
    ``np.asarray`` would drop the mask and the masked values would be used.
    """
    if type(array) is np.ndarray and array.dtype == np.float64:
        return array  # the common case, checked cheaply
    try:
        arr = np.asarray(array)
    except (TypeError, ValueError, RuntimeError) as error:  # RuntimeError: a grad tensor
        raise ValueError(f"{name}: expected an array of real numbers, got "
                         f"{type(array).__name__} ({error})") from None
    if arr.dtype.kind in "fiu":
        if isinstance(array, np.ma.MaskedArray):
            return np.ma.filled(array.astype(np.float64), np.nan)
        return arr.astype(np.float64, copy=False)
    kind = {"b": "booleans", "c": "complex numbers"}.get(arr.dtype.kind, f"dtype {arr.dtype}")
    raise ValueError(f"{name}: expected an array of real numbers, got "
                     f"{type(array).__name__} of {kind}")


def check_shape(name: str, array, expected: tuple, *, allow_batch: bool = False) -> np.ndarray:
    """Return ``array`` as a float ndarray after checking its trailing shape.

    ``expected`` lists the trailing dimensions: an int is a required size, ``None`` or a
    name such as ``"H"`` matches any size (the name is shown in the message). With
    ``allow_batch`` any number of leading (batch) dimensions may precede them.
    Raises ``ValueError`` naming the expected and the actual shape (and for values that
    are not real numbers, their kind: see :func:`as_real_array`).
    """
    arr = as_real_array(name, array)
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


def check_finite(name: str, array: np.ndarray) -> np.ndarray:
    """Raise ``ValueError`` naming the first non-finite entry of ``array``; return it."""
    finite = np.isfinite(array)
    if not finite.all():
        index = tuple(int(i) for i in np.argwhere(~finite)[0])
        raise ValueError(f"{name}: expected finite values, got {array[index]} at index {index}")
    return array


def check_covariance(name: str, cov, n: int, *, allow_batch: bool = False) -> np.ndarray:
    """Check a covariance (n, n) (or (..., n, n) with ``allow_batch``); return it as floats.

    It must be finite, symmetric within ``SYMMETRY_TOL`` relative to its largest entry and
    positive semi-definite: its smallest eigenvalue >= -``PSD_TOL`` times its largest
    |eigenvalue|. Raises ``ValueError`` naming ``name``, what was expected and what was got.
    """
    cov = check_finite(name, check_shape(name, cov, (n, n), allow_batch=allow_batch))
    if cov.size == 0:
        return cov
    scale = np.abs(cov).max(axis=(-2, -1))
    asymmetry = np.abs(cov - np.swapaxes(cov, -1, -2)).max(axis=(-2, -1))
    bad = asymmetry > SYMMETRY_TOL * scale
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(np.atleast_1d(bad))[0]) if bad.ndim else ()
        where = f" at batch index {index}" if index else ""
        raise ValueError(f"{name}: expected a symmetric matrix (|C - Cᵀ| <= {SYMMETRY_TOL:g} "
                         f"max|C|), got |C - Cᵀ| = {np.max(asymmetry):.3g} with max|C| = "
                         f"{np.max(scale):.3g}{where}")
    values = np.linalg.eigvalsh(cov)
    lowest = values[..., 0]
    bad = lowest < -PSD_TOL * np.abs(values).max(axis=-1)
    if bad.any():
        index = tuple(int(i) for i in np.argwhere(np.atleast_1d(bad))[0]) if bad.ndim else ()
        where = f" at batch index {index}" if index else ""
        raise ValueError(f"{name}: expected a positive semi-definite matrix (eigenvalues >= 0), "
                         f"got smallest eigenvalue {np.min(lowest):.3g}{where}")
    return cov


def check_in_front(name: str, points: np.ndarray) -> None:
    """Raise ``ValueError`` unless every point (..., 3+) is finite with depth z > 0.

    Camera frame (z forward, metres); NaN or inf in x, y or z is refused too.
    """
    position = points[..., :3]
    if position.size and not np.isfinite(position).all():
        index = tuple(int(i) for i in np.argwhere(~np.isfinite(position))[0])
        raise ValueError(f"{name}: expected finite positions (x, y, z), got "
                         f"{position[index]} at index {index}")
    if position.size == 0:
        return
    nearest = points[..., 2].min()
    if not nearest > 0:  # also catches NaN
        raise ValueError(
            f"{name}: expected every point in front of the camera (z > 0), got z = {nearest:.4g}"
        )


def check_finite_result(name: str, values: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Refuse a non-finite h(x) or Jacobian (a point too close to the plane z = 0).

    ``values`` (..., k[, l]) computed from ``points`` (..., 3+); returns ``values``.
    """
    if not np.isfinite(values).all():
        bad = ~np.isfinite(values).reshape(points.shape[:-1] + (-1,)).all(axis=-1)
        index = tuple(int(i) for i in np.argwhere(np.atleast_1d(bad))[0]) if bad.ndim else ()
        depth = points[index][2]
        raise ValueError(f"{name}: expected a point far enough in front of the camera for a "
                         f"finite result, got depth z = {depth:.4g}, which overflows")
    return values


def position_function(x, function) -> np.ndarray:
    """``function(p)`` of the positions p = x[..., :3] of states x (6,) or (..., 6), checked.

    The states must be finite and in front of the camera (z > 0), and the result finite
    (``check_finite_result``): ``ValueError`` naming ``x`` otherwise. The measurement
    function h(x) of problems 2 and 3.
    """
    x = check_shape("x", x, (6,), allow_batch=True)
    check_in_front("x", x)
    with np.errstate(over="ignore", invalid="ignore", divide="ignore"):  # refused below
        values = function(x[..., :3])
    return check_finite_result("x", values, x)


def position_jacobian(x, jacobian) -> np.ndarray:
    """dh/dx (..., m, 6) of h(x) = f(x[..., :3]) from ``jacobian`` = df/dp (..., m, 3),
    checked as :func:`position_function`; the velocity columns are 0."""
    J = position_function(x, jacobian)
    H = np.zeros(J.shape[:-1] + (6,))
    H[..., :3] = J
    return H


#: A pixel measurement this many noise standard deviations outside the image, or a disparity
#: this many below 0, cannot come from the cameras of problems 2 and 3: it is refused.
IMPLAUSIBLE_SIGMAS = 5.0
#: The filters' API refuses pixels this far outside the image (100 image widths: a ray at
#: 89.6 degrees off the axis); closer ones the process model itself can make.
API_MARGIN = 64_000.0


def implausible_measurements(measurements, pixel_variance: float = 5.0,
                             size: tuple[int, int] = (640, 480),
                             margin: float | None = None) -> str | None:
    """Why the pixel measurements (N, 2) = (u, v) or (N, 3) = (u_L, v_L, d_L) cannot come
    from the cameras (one line), or None when they can.

    A camera measures inside its image (u in [0, W - 1], v in [0, H - 1], ``size`` = (W, H)),
    so a measurement more than ``margin`` pixels outside it is refused (default
    ``IMPLAUSIBLE_SIGMAS`` noise standard deviations: a recorded data file; the filters'
    API takes a wider one, ``API_MARGIN``, since the process model itself lets a simulated
    fly leave the image); so is a disparity more than ``IMPLAUSIBLE_SIGMAS`` standard
    deviations (its variance is twice a pixel's) below 0, which no point in front of the
    cameras gives.
    Rows that are not finite are left to the filter's own check (a whole row of NaN is a
    missing measurement).
    """
    z = np.asarray(measurements, dtype=float)
    present = np.isfinite(z).all(axis=1)
    sigmas = margin is None
    margin = IMPLAUSIBLE_SIGMAS * np.sqrt(pixel_variance) if sigmas else float(margin)
    (width, height) = size
    bad = present & ((z[:, 0] < -margin) | (z[:, 0] > width - 1 + margin)
                     | (z[:, 1] < -margin) | (z[:, 1] > height - 1 + margin))
    what = (f"lie more than {IMPLAUSIBLE_SIGMAS:g} sigma ({margin:.1f} px)" if sigmas
            else f"lie more than {margin:.0f} px") + f" outside the {width} x {height} image"
    if z.shape[1] == 3:
        disparity_margin = IMPLAUSIBLE_SIGMAS * np.sqrt(2 * pixel_variance)
        bad |= present & (z[:, 2] < -disparity_margin)
        what += (f" or have a disparity below -{disparity_margin:.1f} px (a point behind the "
                 "cameras)")
    if not bad.any():
        return None
    first = int(np.flatnonzero(bad)[0])
    return (f"expected measurements a camera can make; {int(bad.sum())} of {len(z)} rows {what}, "
            f"the first row {first}: {np.round(z[first], 1).tolist()}")
