"""A real rectified stereo pair with ground-truth disparity for problem 1: ``p1/data.npz``.

The course's KITTI samples are not available, so the figures use the Middlebury 2014
"Motorcycle" pair shipped with scikit-image (``skimage.data.stereo_motorcycle``, no
download). scikit-image already ships it down-sampled by 4 (block means) from the
benchmark's 2964 x 2000 to 741 x 500 pixels, its disparity scaled to match; we keep that
size (data.npz is about 4 MB compressed). Disparities are stored in the sampler's unit,
pixels / (W - 1) (``p1.units``).

File format of ``p1/data.npz``: ``left_image``, ``right_image`` (1, 3, H, W)
float32 in [0, 1]; ``disparities`` (1, 2, H, W) float32, channel 0 the left disparity,
channel 1 the right one, in pixels / (W - 1) (d = x_left - x_right >= 0), dense: the holes
(no ground truth, occluded, or outside the other view) filled by :func:`fill_holes`;
``disparities_known`` (1, 2, H, W) bool, True where the disparity was measured. Dense,
because the starter's main saves the maps with ``plt.imsave``, and one NaN makes such an
image wholly transparent; metrics "on pixels with known disparity" use the mask.
``write_data`` writes the file (kept unless ``force``), ``read_pair`` reads it back
checked (``check_pair``).
"""

from __future__ import annotations

import io
import zipfile
from pathlib import Path

import numpy as np

from common.checks import check_shape
from p1.units import pixels_per_unit
from pset4.atomic import atomic_path, keep_existing
from pset4.errors import BadInputError, MissingInputError

#: Where ``pset4 data`` writes the pair.
DATA_PATH = Path(__file__).resolve().parent / "data.npz"
#: The fixed timestamp of every member of the .npz archive (byte-identical reruns).
_ZIP_DATE = (1980, 1, 1, 0, 0, 0)


def load_motorcycle() -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The Middlebury Motorcycle pair from scikit-image.

    Returns ``(left (H, W, 3), right (H, W, 3))`` float32 in [0, 1] and the left
    disparity (H, W) float32 in pixels (NaN where Middlebury has no ground truth), with
    H, W = 500, 741: left pixel (y, x) sees right pixel (y, x - d).
    """
    from skimage import data

    left, right, disparity = data.stereo_motorcycle()
    disparity = disparity.astype(np.float32)
    disparity[~np.isfinite(disparity)] = np.nan  # scikit-image marks them inf
    return left.astype(np.float32) / 255.0, right.astype(np.float32) / 255.0, disparity


def forward_warp_disparity(disp_left: np.ndarray) -> np.ndarray:
    """The right view's disparity (H, W) from the left one (H, W), both in pixels, NaN unknown.

    Each left pixel (y, x) with known d lands at the right column x - d; its disparity is
    splatted onto the two right pixel centres bracketing x - d (floor and ceil, so that a
    slanted surface leaves no rounding holes). Where several left pixels land on one
    right pixel, the largest disparity wins: occlusions resolve toward the nearer surface.

    Unknown (NaN) in the result: right pixels that no left pixel with ground truth reaches
    within one pixel, i.e. the regions seen by the right camera only (the strip at the
    right border of the right image, of width about the disparity there, and the
    background beside each foreground object that the object hides from the left camera)
    and the right pixels whose left partners have no Middlebury ground truth. The values
    carry up to one pixel times the local disparity gradient of error from the splat.
    """
    disp_left = check_shape("disp_left", disp_left, (None, None))
    height, width = disp_left.shape
    rows, columns = np.nonzero(np.isfinite(disp_left))
    values = disp_left[rows, columns]
    target = columns - values
    best = np.full(height * width, -np.inf)
    for column in (np.floor(target), np.ceil(target)):
        inside = (column >= 0) & (column <= width - 1)
        flat = rows[inside] * width + column[inside].astype(np.int64)
        np.maximum.at(best, flat, values[inside])
    best[~np.isfinite(best)] = np.nan
    return best.reshape(height, width).astype(np.float32)


def _nearest_known(known: np.ndarray) -> np.ndarray:
    """(..., W) column index of the nearest known pixel at or left of each pixel, -1 if none."""
    columns = np.where(known, np.arange(known.shape[-1]), -1)
    return np.maximum.accumulate(columns, axis=-1)


def fill_holes(disparity: np.ndarray) -> np.ndarray:
    """Fill the NaN of a disparity map (..., H, W) along its rows, favouring the background.

    A hole takes the smaller of the nearest known disparities to its left and to its right
    in its row (the farther surface: holes are mostly occlusions, which the background
    fills), or the one that exists; a row with nothing known takes the smallest known
    disparity of its map. A map with nothing known is refused (``ValueError``).
    Returns a new float array of the same shape and dtype, without NaN.
    """
    disparity = np.asarray(disparity)
    known = np.isfinite(disparity)
    if not known.any(axis=(-2, -1)).all():
        raise ValueError(f"disparity: expected at least one known (finite) value per map, "
                         f"got a map of shape {disparity.shape[-2:]} with none")
    width = disparity.shape[-1]
    left = _nearest_known(known)
    right = width - 1 - _nearest_known(known[..., ::-1])[..., ::-1]
    candidates = np.full((2,) + disparity.shape, np.inf)
    for k, index in enumerate((left, right)):
        found = (index >= 0) & (index < width)
        values = np.take_along_axis(disparity, np.clip(index, 0, width - 1), axis=-1)
        candidates[k][found] = values[found]
    fill = candidates.min(axis=0)
    floor = np.nanmin(disparity, axis=(-2, -1), keepdims=True)
    fill = np.where(np.isfinite(fill), fill, floor)
    return np.where(known, disparity, fill).astype(disparity.dtype)


def build_pair() -> dict[str, np.ndarray]:
    """The arrays of ``p1/data.npz`` (format in the module docstring), built in memory."""
    left, right, disp_left = load_motorcycle()
    width = left.shape[1]
    disp_right = forward_warp_disparity(disp_left)
    disparities = np.stack([disp_left, disp_right])[None] / np.float32(pixels_per_unit(width))
    return {
        "left_image": np.ascontiguousarray(left.transpose(2, 0, 1)[None]),
        "right_image": np.ascontiguousarray(right.transpose(2, 0, 1)[None]),
        "disparities": fill_holes(disparities.astype(np.float32)),
        "disparities_known": np.isfinite(disparities),
    }


def save_npz(path: Path, arrays: dict[str, np.ndarray], force: bool = False) -> Path:
    """Write ``arrays`` as a compressed .npz, atomically and byte-identically on reruns.

    ``np.savez_compressed`` stamps each member with the current time; this writes the same
    format with a fixed timestamp. Refuses to overwrite an existing file unless ``force``.
    """
    with atomic_path(path, force) as tmp:
        with zipfile.ZipFile(tmp, "w") as archive:
            for name, array in arrays.items():
                buffer = io.BytesIO()
                np.lib.format.write_array(buffer, np.asarray(array), allow_pickle=False)
                info = zipfile.ZipInfo(f"{name}.npy", date_time=_ZIP_DATE)
                info.compress_type = zipfile.ZIP_DEFLATED
                info.external_attr = 0o644 << 16
                archive.writestr(info, buffer.getvalue())
    return Path(path)


def write_data(force: bool = False, path: Path = DATA_PATH) -> Path:
    """Build the pair and write it to ``path`` (kept if it exists, unless ``force``)."""
    if keep_existing(path, force):
        return Path(path)
    print(f"  building the Middlebury Motorcycle pair (scikit-image) -> {path}", flush=True)
    return save_npz(path, build_pair(), force=True)




#: The arrays of ``p1/data.npz`` and the channels of each: (B, C, H, W).
PAIR_CHANNELS = {"left_image": 3, "right_image": 3, "disparities": 2}


def check_pair(arrays: dict, path: Path = DATA_PATH,
               command: str = "pset4 data --force --only p1"):
    """Raise ``BadInputError`` (naming ``path`` and ``command``) unless ``arrays`` is a pair.

    A pair: ``left_image``, ``right_image`` (B, 3, H, W) finite real values in [0, 1];
    ``disparities`` (B, 2, H, W) fractions of W, finite and >= 0; ``disparities_known``
    (B, 2, H, W) bool. The older format, without ``disparities_known`` and NaN where
    unknown (never inf), is a pair too (:func:`read_pair` converts it).
    """
    older = "disparities_known" not in arrays
    missing = sorted(set(PAIR_CHANNELS) - set(arrays))
    if missing:
        raise BadInputError(f"expected the arrays {', '.join(PAIR_CHANNELS)}, "
                            f"{', '.join(missing)} missing", path=path, command=command)
    shape = None
    for name, channels in PAIR_CHANNELS.items():
        array = np.asarray(arrays[name])
        if array.dtype.kind != "f" or array.ndim != 4 or array.shape[1] != channels:
            raise BadInputError(f"{name}: expected real (B, {channels}, H, W), got "
                                f"{array.dtype} {array.shape}", path=path, command=command)
        if shape is not None and (array.shape[0], *array.shape[2:]) != shape:
            raise BadInputError(f"{name}: expected B, H, W = {shape} like left_image, got "
                                f"{array.shape}", path=path, command=command)
        shape = (array.shape[0], *array.shape[2:])
        if name == "disparities" and older:
            bad, expected = np.isinf(array) | (array < 0), "values >= 0 or NaN"
        elif name == "disparities":
            bad, expected = ~(array >= 0) | np.isinf(array), "finite values >= 0"
        else:
            bad, expected = ~((array >= 0) & (array <= 1)), "finite values in [0, 1]"
        if bad.any():
            first = tuple(int(i) for i in np.argwhere(bad)[0])
            raise BadInputError(f"{name}: expected {expected}, got {array[first]} at index "
                                f"{first}", path=path, command=command)
    if not older:
        known = np.asarray(arrays["disparities_known"])
        if known.dtype != bool or known.shape != np.shape(arrays["disparities"]):
            raise BadInputError(f"disparities_known: expected bool of the shape of disparities "
                                f"{np.shape(arrays['disparities'])}, got {known.dtype} "
                                f"{known.shape}", path=path, command=command)


def read_pair(path: Path = DATA_PATH) -> dict[str, np.ndarray]:
    """The checked arrays of ``p1/data.npz``: ``MissingInputError`` if it is absent,
    ``BadInputError`` (run ``pset4 data --force --only p1``) if it is corrupt or not a pair.

    A file of the older format (NaN where unknown) is returned in the current one: its
    holes filled by ``fill_holes`` and ``disparities_known`` where it was finite.
    """
    path = Path(path)
    if not path.exists():
        raise MissingInputError("the stereo pair is missing", path=path, command="pset4 data")
    try:
        with np.load(path, allow_pickle=False) as archive:
            arrays = {name: archive[name] for name in archive.files}
    except (OSError, ValueError, EOFError, KeyError, zipfile.BadZipFile, AttributeError) \
            as error:
        raise BadInputError(f"not a readable .npz file ({error})", path=path,
                            command="pset4 data --force --only p1") from None
    check_pair(arrays, path)
    if "disparities_known" not in arrays:  # the older format: NaN where unknown
        known = np.isfinite(arrays["disparities"])
        if not known.any(axis=(-2, -1)).all():
            raise BadInputError("disparities: expected some known (finite) values in each "
                                "map, got a map of NaN only", path=path,
                                command="pset4 data --force --only p1")
        arrays = arrays | {"disparities": fill_holes(arrays["disparities"]),
                           "disparities_known": known}
    return arrays
