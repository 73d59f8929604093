"""Problem 1: stereo flip augmentation, the disparity sampler and view synthesis (Monodepth).

Conventions: images are (B, C, H, W) tensors, pixel centres at integer columns
x = 0 .. W-1. The starter's coordinates: "the coordinate system of our image is 0-1", x = 0
the centre of the first pixel and x = 1 that of the last, so a disparity ``disp`` shifts by
``disp * (W - 1)`` pixels (a pixel disparity d is d / (W - 1)); disparities are >= 0 with
d = x_left - x_right. A left pixel x therefore sees the same scene point as the right pixel
x - disp (W - 1):

    img'_l = generate_image_left(img_r, disp_l)   # rebuilds the left view
    img'_r = generate_image_right(img_l, disp_r)  # rebuilds the right view

``python p1/problems.py`` (or ``python problems.py`` inside p1/) saves the starter's images
of 1a, 1c and 1d into p1/outputs/.
"""

from __future__ import annotations

from functools import lru_cache

import numpy as np
import torch
from PIL import Image
from torchvision import transforms

# Only torch, torchvision, numpy and pillow: the course's notebook imports this file as
# ``from problems import ...`` from inside p1/, without the package and without ``common``.

__all__ = ["StereoRandomFlip", "bilinear_sampler", "generate_image_left", "generate_image_right"]


def _check_tensor_shape(name: str, tensor, expected: tuple) -> None:
    """ValueError unless ``tensor`` is a torch.Tensor of shape ``expected``: an int is a
    required size, ``None`` or a name such as ``"H"`` any size. Message: ``"img: expected
    shape (B, C, H, W), got (3, 4, 5)"``."""
    if not isinstance(tensor, torch.Tensor):
        raise ValueError(f"{name}: expected a torch.Tensor, got {type(tensor).__name__}")
    shape = tuple(tensor.shape)
    if len(shape) == len(expected) and all(
        not isinstance(want, int) or want == size for want, size in zip(expected, shape)
    ):
        return
    names = ", ".join("N" if want is None else str(want) for want in expected)
    wanted = f"({names},)" if len(expected) == 1 else f"({names})"
    raise ValueError(f"{name}: expected shape {wanted}, got {shape}")


def _image_kind(name: str, image) -> tuple:
    """``("tensor", shape, dtype and device)`` for a (C, H, W) / (B, C, H, W) tensor,
    ``("PIL", (W, H), mode)`` for a PIL image; ValueError naming ``name`` for anything else."""
    if isinstance(image, torch.Tensor):
        if image.dim() not in (3, 4):
            raise ValueError(f"{name}: expected a tensor of shape (C, H, W) or (B, C, H, W), "
                             f"got shape {tuple(image.shape)}")
        return "tensor", tuple(image.shape), f"{image.dtype} on {image.device}"
    if isinstance(image, Image.Image):
        return "PIL", image.size, f"mode {image.mode}"
    raise ValueError(f"{name}: expected a torch.Tensor (C, H, W) / (B, C, H, W) or a PIL image, "
                     f"got {type(image).__name__}")


def _check_pair(left_name: str, left, right_name: str, right) -> tuple:
    """Check that ``left`` and ``right`` are images of one kind, size and dtype (tensors:
    also one device) or mode (PIL); return the kind of ``left`` (see :func:`_image_kind`)."""
    left_kind, right_kind = _image_kind(left_name, left), _image_kind(right_name, right)
    if left_kind != right_kind:
        raise ValueError(f"{left_name}, {right_name}: expected the same kind, size and "
                         f"dtype or mode, got {' '.join(map(str, left_kind))} and "
                         f"{' '.join(map(str, right_kind))}")
    return left_kind


def _check_disparity_pair(datum: dict, image_kind: tuple) -> None:
    """ValueError unless the datum's two disparities are one-channel maps matching the images:
    tensors (1, H, W) or (B, 1, H, W) with the images' batch (PIL images: (1, H, W)), or
    single-band PIL images, of the images' height and width."""
    kind, size, _ = _check_pair("left_disparity", datum["left_disparity"],
                                "right_disparity", datum["right_disparity"])
    images_hw = image_kind[1][-2:] if image_kind[0] == "tensor" else image_kind[1][::-1]
    disparity_hw = size[-2:] if kind == "tensor" else size[::-1]
    if disparity_hw != images_hw:
        raise ValueError(f"left_disparity: expected height and width {images_hw} "
                         f"(those of left_image), got {disparity_hw}")
    if kind == "PIL":
        bands = datum["left_disparity"].getbands()
        if len(bands) != 1:
            raise ValueError(f"left_disparity: expected a single-band PIL image, got mode "
                             f"{datum['left_disparity'].mode} with {len(bands)} bands")
        return
    batch = image_kind[1][:-3] if image_kind[0] == "tensor" else ()
    wanted = batch + (1,) + images_hw
    if size != wanted:
        raise ValueError(f"left_disparity: expected shape {wanted} (one channel, the batch, "
                         f"height and width of left_image), got {size}")


class StereoRandomFlip:
    """Random horizontal flip of a rectified stereo pair that keeps it a valid stereo pair.

    Mirroring both views turns the left camera into the right one, so the flip mirrors
    both images AND swaps them (new left = mirrored old right); d = x_left - x_right then
    stays >= 0. Disparities, when present, follow the same rule, so a datum holds both or
    neither. Images: tensors (C, H, W) or (B, C, H, W), or PIL images, the two of one kind,
    size and dtype (mode); disparities one-channel, of the images' batch, height and width.

    As in the starter, ``self.transform`` is ``transforms.RandomHorizontalFlip(p=1)`` and
    the coin is ``np.random.rand() < probability`` on numpy's global generator, so
    ``np.random.seed`` fixes the flips; a ``torch.Generator`` may be given instead.
    """

    #: Keys flipped and swapped together; other keys of a datum are copied unchanged.
    PAIRS = (("left_image", "right_image"), ("left_disparity", "right_disparity"))

    def __init__(self, probability: float = 0.5, generator: torch.Generator | None = None):
        """``probability`` of a flip per call, a number in [0, 1]; ``generator`` a
        ``torch.Generator`` to draw from instead of numpy's global generator."""
        number = isinstance(probability, (int, float, np.integer, np.floating))
        if isinstance(probability, (bool, np.bool_)) or not number or not 0 <= probability <= 1:
            raise ValueError(f"probability: expected a number in [0, 1], got "
                             f"{type(probability).__name__} {probability!r}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise ValueError(
                f"generator: expected a torch.Generator or None, got {type(generator).__name__}"
            )
        self.probability = float(probability)
        self.generator = generator
        self.transform = transforms.RandomHorizontalFlip(p=1)

    def _flip(self, left_image, right_image):
        """Return ``(self.transform(right_image), self.transform(left_image))``: tensors
        mirrored along the width (the last dim) or PIL images, swapped.

        ``self.transform`` is the starter's ``RandomHorizontalFlip(p=1)`` (always flips); a
        transform put in its place is the one applied.
        """
        _check_pair("left_image", left_image, "right_image", right_image)
        return self.transform(right_image), self.transform(left_image)

    @classmethod
    def _check_datum(cls, datum) -> None:
        """ValueError unless ``datum`` is a valid stereo datum (see the class docstring)."""
        if not isinstance(datum, dict):
            raise ValueError(f"datum: expected a dict, got {type(datum).__name__}")
        if "left_image" not in datum or "right_image" not in datum:
            raise ValueError(
                f"datum: expected keys 'left_image' and 'right_image', got {list(datum)}"
            )
        kind = _check_pair("left_image", datum["left_image"], "right_image", datum["right_image"])
        present = [key in datum for key in ("left_disparity", "right_disparity")]
        if present == [True, True]:
            _check_disparity_pair(datum, kind)
        elif present != [False, False]:
            lone, missing = (("left_disparity", "right_disparity") if present[0]
                             else ("right_disparity", "left_disparity"))
            raise ValueError(
                f"datum: expected both 'left_disparity' and 'right_disparity' or neither, got "
                f"'{lone}' without '{missing}' (a flip makes the new left disparity the "
                "mirrored old right one, so a lone disparity cannot be flipped)"
            )

    def _coin(self) -> float:
        """A uniform draw in [0, 1): numpy's global generator, or ``self.generator``."""
        if self.generator is None:
            return np.random.rand()  # noqa: NPY002 (the starter's own call)
        return torch.rand((), generator=self.generator).item()

    def __call__(self, datum: dict) -> dict:
        """With probability ``probability`` a new dict holding the flipped pair (and the
        flipped and swapped disparities), else ``datum`` itself; ``datum`` is never modified."""
        self._check_datum(datum)
        if not self._coin() < self.probability:
            return datum
        flipped = dict(datum)
        for left_key, right_key in self.PAIRS:
            if left_key in datum:
                flipped[left_key], flipped[right_key] = self._flip(
                    datum[left_key], datum[right_key]
                )
        return flipped


def _check_sampler_inputs(img: torch.Tensor, disp: torch.Tensor) -> None:
    """ValueError unless img is (B, C, H, W) and disp (B or 1, 1 or C, H, W) (or img batch 1
    and any disp batch), both of one floating dtype and one device."""
    _check_tensor_shape("img", img, ("B", "C", "H", "W"))
    _check_tensor_shape("disp", disp, ("B", "1 or C", "H", "W"))
    batch, channels, height, width = img.shape
    if tuple(disp.shape[2:]) != (height, width) or disp.shape[1] not in (1, channels):
        either = f" or (B, {channels}, {height}, {width})" if channels != 1 else ""
        raise ValueError(f"disp: expected shape (B, 1, {height}, {width}){either}, "
                         f"got {tuple(disp.shape)}")
    if disp.shape[0] not in (1, batch) and batch != 1:
        raise ValueError(f"disp: expected shape ({batch} or 1, {disp.shape[1]}, {height}, "
                         f"{width}), got {tuple(disp.shape)}")
    if not img.is_floating_point() or disp.dtype != img.dtype:
        raise ValueError(f"disp, img: expected the same floating dtype, got {disp.dtype} "
                         f"and {img.dtype}")
    if disp.device != img.device:
        raise ValueError(f"disp, img: expected the same device, got {disp.device} and {img.device}")


#: A normalised grid coordinate of this size lies over one image width outside the image.
_OUTSIDE = 3.0


def _power_of_two_at_least(size: int) -> int:
    """The smallest power of two >= ``size`` (1 for 0 or 1)."""
    return 1 << max(size - 1, 0).bit_length()


@lru_cache(maxsize=64)
def _centres(count: int, padded: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """(count,) normalised coordinates (2 i + 1) / padded - 1 of pixel centres i = 0 .. count-1
    of an axis of ``padded`` pixels (grid_sample, align_corners=False); exact for a power of
    two ``padded``, and grid_sample maps each back to exactly i."""
    index = torch.arange(count, dtype=torch.float64)
    return ((2 * index + 1) / padded - 1).to(dtype=dtype, device=device)


class _ShiftRows(torch.autograd.Function):
    """out[n, c, y, x] = img[n, c, y, x + disp[n, y, x] (W - 1)], linear along x, zeros outside.

    One ``grid_sample`` kernel forward and one backward, on a geometry padded to powers of
    two with ``align_corners=False``: there the normalised centre (2 i + 1) / P - 1 maps back
    to exactly i, so the source row is exactly y (vertical weight 0) and whole-pixel shifts
    are exact. With one channel the rows are folded into the batch (height 1). NaN, infinite
    and huge disparities sample over a width outside the image: output 0, gradients 0.

    Inputs (checked, float32 or float64): img (N, C, H, W), disp (N, H, W). Returns
    grid_sampler's output, (N, C, H, W) or, folded, (N H, 1, 1, W).
    """

    @staticmethod
    def forward(ctx, img, disp):
        count, channels, height, width = img.shape
        padded_width = _power_of_two_at_least(width)
        fold = channels == 1  # rows into the batch: a (N H, 1, 1, W) input
        padded_height = height if fold else _power_of_two_at_least(height)
        source = img
        if (padded_height, padded_width) != (height, width):
            source = torch.nn.functional.pad(img, (0, padded_width - width,
                                                   0, padded_height - height))
        # x = centre + scale disp by one addcmul; scaling by the power of two 2 P first makes
        # any disparity that would overflow grid_sample's un-normalisation overflow here, to
        # +-inf, which nan_to_num moves outside the image with NaN. The grid is two planes
        # (x, then y) of one (2, N, H, W) buffer, seen as (N, H, W, 2).
        # d(grid x) / d(disp) = 2 (W - 1) / P: a pixel shift of disp (W - 1), the starter's.
        scale = 2.0 * (width - 1) / padded_width
        centres = _centres(width, padded_width, img.dtype, img.device)
        planes = torch.empty((2, count, height, width), dtype=img.dtype, device=img.device)
        if width == 1:  # no extent in 0-1 coordinates: a finite disparity reads the column
            torch.mul(disp, 0.0, out=planes[0])  # (NaN for a non-finite one: outside)
        else:
            torch.addcmul(centres, disp, centres.new_tensor((width - 1) / padded_width ** 2),
                          value=2.0 * padded_width, out=planes[0])
        planes[0].nan_to_num_(nan=-_OUTSIDE, posinf=_OUTSIDE, neginf=-_OUTSIDE)
        grid = planes.permute(1, 2, 3, 0)  # (N, H, W, 2), strides (H W, W, 1, N H W)
        if fold:  # an input of height 1: row 0 exactly
            planes[1].zero_()
            source = source.reshape(count * height, 1, 1, padded_width)
            grid = grid.reshape(count * height, 1, width, 2)  # a view
        else:
            y = _centres(height, padded_height, img.dtype, img.device).view(height, 1)
            planes[1].copy_(y.expand(count, height, width))
        ctx.save_for_backward(source, grid)
        ctx.geometry = (count, channels, height, width, padded_height, padded_width, scale)
        # Not viewed back to (N, C, H, W) here: a view made inside a Function may not be
        # modified in place (out.clamp_()), so the caller views it (_shift_rows).
        return torch.grid_sampler_2d(source, grid, 0, 0, False)

    @staticmethod
    @torch.autograd.function.once_differentiable
    def backward(ctx, grad):
        source, grid = ctx.saved_tensors
        count, channels, height, width, padded_height, padded_width, scale = ctx.geometry
        need_img, need_disp = ctx.needs_input_grad[:2]
        grad = grad.contiguous().view(count * height, 1, 1, width) if channels == 1 else grad
        grad_source, grad_grid = torch.ops.aten.grid_sampler_2d_backward(
            grad, source, grid, 0, 0, False, [need_img, True]
        )
        grad_img = grad_disp = None
        if need_img:
            grad_img = grad_source.view(count, channels, padded_height, padded_width)
            if (padded_height, padded_width) != (height, width):
                grad_img = grad_img[..., :height, :width]
        if need_disp:
            grad_disp = grad_grid.view(count, height, width, 2)[..., 0] * scale
        return grad_img, grad_disp


def _shift_rows(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """:class:`_ShiftRows` of img (N, C, H, W) and disp (N, H, W), as (N, C, H, W)."""
    return _ShiftRows.apply(img, disp).view(img.shape)


def bilinear_sampler(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Shift ``img`` along x by a per-pixel disparity: out[..., y, x] = img[..., y, x + disp (W-1)].

    img (B, C, H, W) float (half precision computed in float32); disp (B, 1, H, W) or
    (B, C, H, W) (one disparity per channel), either batch may be 1; same dtype and device
    as img. disp is in the starter's 0-1 image coordinates (x = 0 and x = 1 the first and
    last pixel centres), so it shifts by disp (W - 1) pixels: the starter's recipe
    (``grid_sample`` on ``linspace(0, 1, W) + disp`` with ``align_corners=True``, zeros
    outside), without its rounding. With s = x + disp (W - 1) and x0 = floor(s), linearly
    along the row and zero outside the image:

        out[y, x] = (1 - (s - x0)) img[y, x0] + (s - x0) img[y, x0 + 1]

    Zero disparity returns ``img`` exactly; a NaN or infinite disparity gives 0. Gradients
    flow to both inputs. Returns (B, C, H, W), B the larger batch.
    """
    _check_sampler_inputs(img, disp)
    batch = img.shape[0] if disp.shape[0] == 1 else disp.shape[0]
    channels, height, width = img.shape[1:]
    shape = (batch, channels, height, width)
    if 0 in shape:  # nothing to sample; keeps the autograd graph (a zero-size gradient)
        return img.expand(shape) * disp.expand(shape)
    compute = img.dtype if img.dtype in (torch.float32, torch.float64) else torch.float32
    source, shift = img.to(compute), disp.to(compute)
    if disp.shape[1] == 1:
        # (reshape, not shift[:, 0]: a view whose backward is a view, no zero-filled copy)
        shift = shift.reshape(disp.shape[0], height, width).expand(batch, height, width)
        out = _shift_rows(source.expand(shape), shift)
    else:  # one disparity per channel: every channel its own single-channel image
        out = _shift_rows(source.expand(shape).reshape(batch * channels, 1, height, width),
                          shift.expand(shape).reshape(batch * channels, height, width))
        out = out.view(shape)
    return out.to(img.dtype)


def generate_image_left(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Rebuild the left view from the right image ``img`` with the left disparity ``disp``.

    out[x] = img[x - disp (W - 1)] (a left pixel x sees the right pixel x - d). Shapes as
    :func:`bilinear_sampler`; disp >= 0 in the 0-1 coordinates (pixels / (W - 1)).
    """
    _check_disparity(img, disp)
    return bilinear_sampler(img, -disp)


def generate_image_right(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """Rebuild the right view from the left image ``img`` with the right disparity ``disp``.

    out[x] = img[x + disp (W - 1)] (a right pixel x sees the left pixel x + d). Shapes as
    :func:`bilinear_sampler`; disp >= 0 in the 0-1 coordinates (pixels / (W - 1)).
    """
    _check_disparity(img, disp)
    return bilinear_sampler(img, disp)


def _check_disparity(img: torch.Tensor, disp: torch.Tensor) -> None:
    """The sampler's checks, and ValueError for a negative disparity (a view synthesis
    shifts one way: disp >= 0; NaN stays allowed and samples outside the image)."""
    _check_sampler_inputs(img, disp)
    negative = disp.detach() < 0
    if bool(negative.any()):
        raise ValueError(f"disp: expected disparities >= 0 (pixels / (W - 1)), got "
                         f"{int(negative.sum())} negative, the smallest "
                         f"{float(disp.detach().min()):.3g}")


def _as_image(tensor: torch.Tensor) -> np.ndarray:
    """A (3, H, W) tensor in [0, 1] as the (H, W, 3) array ``plt.imsave`` takes."""
    return tensor.detach().clamp(0, 1).permute(1, 2, 0).numpy()


def _output_folder(here) -> "Path":
    """Where the main writes: $PSET4_ROOT/outputs/p1 when PSET4_ROOT is set (the commands'
    rule; ``~`` expanded), else outputs/ beside this file, as the starter."""
    import os
    from pathlib import Path

    root = os.environ.get("PSET4_ROOT")
    if root is None:
        return Path(here) / "outputs"
    if not root.strip():
        raise ValueError("PSET4_ROOT is set but empty: unset it or name a folder")
    return Path(os.path.abspath(os.path.expanduser(root.strip()))) / "outputs" / "p1"


def _save_pngs(folder, images: dict) -> list:
    """Write each ``{name: (save function, array)}`` as folder/<name>.png: each whole to a
    temporary file first, then renamed over the old one (a full disk or a kill leaves the
    earlier PNG), never through a link; everything is checked before the first write."""
    import os
    import tempfile

    paths = [folder / f"{name}.png" for name in images]
    if folder.is_symlink() or (folder.exists() and not folder.is_dir()):
        raise ValueError(f"{folder}: expected a folder for the PNGs, got a link or a file")
    for path in paths:
        if path.is_symlink() or (path.exists() and not path.is_file()):
            raise ValueError(f"{path}: expected a PNG file or nothing there, got a link, "
                             "a folder or a device")
    folder.mkdir(parents=True, exist_ok=True)
    for path, (save, array) in zip(paths, images.values()):
        handle, tmp = tempfile.mkstemp(prefix=f".{path.name}.", suffix=".tmp", dir=folder)
        os.close(handle)
        try:
            save(tmp, array)
            os.replace(tmp, path)
        except BaseException:
            os.unlink(tmp)
            raise
    return paths


if __name__ == "__main__":  # the starter's main: its 15 PNGs of 1a, 1c, 1d from data.npz
    import sys
    import zipfile
    from pathlib import Path

    import matplotlib.pyplot as plt

    def image_png(path, tensor):
        plt.imsave(path, _as_image(tensor), format="png")

    def disparity_png(path, disparity):
        plt.imsave(path, disparity.numpy(), cmap="plasma", format="png")

    here = Path(__file__).resolve().parent
    if not (here / "data.npz").is_file():
        print(f"problems.py: error: {here / 'data.npz'} is missing: `pset4 data --only p1` "
              "makes it (the course ships it beside problems.py)", file=sys.stderr)
        sys.exit(2)
    try:
        with np.load(here / "data.npz", allow_pickle=False) as data:
            left, right = (torch.from_numpy(data[key]) for key in ("left_image", "right_image"))
            disparities = torch.from_numpy(data["disparities"])
        flipped_left, flipped_right = StereoRandomFlip()._flip(left[0], right[0])
        disp_l, disp_r = disparities[:1, :1], disparities[:1, 1:2]
        with torch.no_grad():
            images = {
                "a_input_left": left[0], "a_input_right": right[0],
                "a_flipped_left": flipped_left, "a_flipped_right": flipped_right,
                "b_input_img": left[0],
                "b_shift_left_half": bilinear_sampler(left, torch.ones_like(left) * 0.5)[0],
                "b_shift_right_half": bilinear_sampler(left, torch.ones_like(left) * -0.5)[0],
                "c_input_left": left[0], "c_input_right": right[0],
                "c_shift_image_left": generate_image_left(right, disp_l)[0],
                "c_shift_image_right": generate_image_right(left, disp_r)[0]}
            disparity_maps = {
                "c_input_disp_left": disp_l[0, 0], "c_input_disp_right": disp_r[0, 0],
                "c_shift_disp_left": generate_image_left(disp_r, disp_l)[0, 0],
                "c_shift_disp_right": generate_image_right(disp_l, disp_r)[0, 0]}
    except (OSError, KeyError, ValueError, EOFError, zipfile.BadZipFile) as error:
        message = " ".join(str(error).split()) or type(error).__name__
        print(f"problems.py: error: {here / 'data.npz'}: {message} (`pset4 data --force "
              "--only p1` remakes it)", file=sys.stderr)
        sys.exit(2)
    pngs = {name: (image_png, image) for name, image in images.items()}
    pngs.update({name: (disparity_png, d) for name, d in disparity_maps.items()})
    try:
        for path in _save_pngs(_output_folder(here), pngs):
            print(f"wrote {path}")
    except (OSError, ValueError) as error:
        print(f"problems.py: error: {' '.join(str(error).split())}", file=sys.stderr)
        sys.exit(2)
