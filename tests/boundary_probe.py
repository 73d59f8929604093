"""The boundary probe: bad inputs, numerically hard runs and CLI faults, classified.

``python -m tests.boundary_probe`` (from the repository root) runs every case and prints a
table of counts per category and per function, then every case that is not "good" with
its input and outcome. ``--quick`` shortens the long filter runs (10,000 -> 2,000 steps).

Only public, stable names are imported (``p1.problems``, ``p2.Q2_solution``,
``p3.Q3_solution``, ``p4.Q4_solution``, ``common.kalman.run_filter``, ``plot_helper``), and
the CLI runs as a subprocess, ``python -m <module>`` of the ``pset4`` console script read
from pyproject.toml at run time.

Categories of a bad or boundary input (``classify``):

- ``good``: a correct result (against an independent reference: numpy, filterpy, a pure
  torch gather-and-lerp sampler, the chi-square radius) or a ValueError/TypeError whose
  message names the argument, says what was expected and what was got;
- ``vague error``: any other exception, or a message missing one of those three;
- ``silent acceptance``: returned although the input is invalid;
- ``silent wrong result``: returned a value that disagrees with the reference;
- ``error on valid input``: raised on an input that is valid.

A numerically hard run is ``success`` (finite, symmetric, PSD covariances), ``clear
divergence`` (a FilterDivergenceError naming the step and the trajectory), ``crash``
(anything else raised) or ``silent bad`` (returned non-finite, asymmetric or indefinite
covariances). A CLI scenario is ``good`` when it exits non-zero, prints one line, no
traceback, and leaves the root's files byte-for-byte and mtime-for-mtime unchanged.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import math
import os
import re
import shutil
import subprocess
import sys
import tempfile
import warnings
from collections import Counter
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Callable

import numpy as np
import tomllib
import torch

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:  # ``python tests/boundary_probe.py`` as well as ``-m``
    sys.path.insert(0, str(REPO))

GOOD, VAGUE, SILENT, WRONG, VALID_ERROR = ("good", "vague error", "silent acceptance",
                                           "silent wrong result", "error on valid input")
CATEGORIES = (GOOD, VAGUE, SILENT, WRONG, VALID_ERROR)
SUCCESS, DIVERGENCE, CRASH, SILENT_BAD = "success", "clear divergence", "crash", "silent bad"
HARD_CATEGORIES = (SUCCESS, DIVERGENCE, CRASH, SILENT_BAD)


@dataclass
class Case:
    """One probe input. ``expect``: "error" (invalid: a clear error is good), "value" (valid:
    ``check(result)`` returns None when it agrees with the reference, else what differs),
    "either" (a correct result or a clear error are both good). ``names``: the argument
    names of which the message must contain one."""

    function: str
    label: str
    call: Callable[[], Any]
    expect: str = "error"
    names: tuple = ()
    check: Callable[[Any], str | None] | None = None
    outcome: str = ""
    detail: str = ""


def _clear(error: BaseException, names) -> bool:
    """Whether ``error`` is a ValueError/TypeError naming one of ``names``, the expected
    and the actual value (the project's "name: expected ..., got ..." style)."""
    text = str(error)
    return (isinstance(error, (ValueError, TypeError)) and any(n in text for n in names)
            and "expected" in text and "got" in text)


def _short(text: str, limit: int = 160) -> str:
    text = " ".join(str(text).split())
    return text if len(text) <= limit else text[: limit - 3] + "..."


def classify(case: Case) -> Case:
    """Run ``case`` and set its ``outcome`` and ``detail``."""
    with warnings.catch_warnings(record=True) as caught, np.errstate(all="ignore"):
        warnings.simplefilter("always")
        try:
            result = case.call()
        except Exception as error:  # noqa: BLE001 - classifying every exception is the point
            message = f"{type(error).__name__}: {_short(error)}"
            if case.expect == "value":
                case.outcome, case.detail = VALID_ERROR, message
            elif _clear(error, case.names):
                case.outcome, case.detail = GOOD, message
            else:
                case.outcome, case.detail = VAGUE, message
            return case
    warned = "; warned: " + _short(caught[0].message, 80) if caught else ""
    if case.expect == "error":
        case.outcome, case.detail = SILENT, "returned" + warned
        return case
    try:
        with np.errstate(all="ignore"):  # the references overflow where the input does
            problem = case.check(result)
    except Exception as error:  # noqa: BLE001 - a result the check cannot even read
        problem = f"unreadable result ({type(error).__name__}: {_short(error, 80)})"
    case.outcome = GOOD if problem is None else WRONG
    case.detail = ("matches the reference" if problem is None else problem) + warned
    return case


# ------------------------------------------------------------------ references


def _close(actual, expected, rtol=1e-9, atol=1e-9, what="result") -> str | None:
    """None when ``actual`` equals ``expected`` within tolerance (NaN where NaN)."""
    a = np.asarray(actual.detach().cpu().double() if isinstance(actual, torch.Tensor) else actual,
                   dtype=float)
    e = np.asarray(expected, dtype=float)
    if a.shape != e.shape:
        return f"{what}: shape {a.shape}, reference {e.shape}"
    if not np.allclose(a, e, rtol=rtol, atol=atol, equal_nan=True):
        bad = ~np.isclose(a, e, rtol=rtol, atol=atol, equal_nan=True)
        index = tuple(int(i) for i in np.argwhere(bad)[0])
        return f"{what}: {a[index]!r} at {index}, reference {e[index]!r}"
    return None


def reference_shift(img: np.ndarray, disp: np.ndarray) -> np.ndarray:
    """numpy: out[..., y, x] = img[..., y, x + disp (W - 1)], linear along x, zeros outside, a
    non-finite disparity giving 0; broadcast batches and a 1-channel disparity."""
    img = np.asarray(img, dtype=float)
    disp = np.asarray(disp, dtype=float)
    batch = max(img.shape[0], disp.shape[0])
    channels, height, width = img.shape[1:]
    shape = (batch, channels, height, width)
    img, disp = np.broadcast_to(img, shape), np.broadcast_to(disp, shape)
    source = np.arange(width) + disp * (width - 1)
    finite = np.isfinite(source)
    source = np.where(finite, source, -10.0 * width - 10)
    left = np.floor(source)
    weight = source - left

    def at(column):
        inside = (column >= 0) & (column <= width - 1)
        index = np.clip(column, 0, max(width - 1, 0)).astype(int)
        return np.where(inside, np.take_along_axis(img, index, axis=-1) if width else 0.0, 0.0)

    out = (1 - weight) * at(left) + weight * at(left + 1)
    # An exact integer source reads one pixel only (weight 0 on the other): as the sampler.
    exact = weight == 0
    return np.where(finite, np.where(exact, at(left), out), 0.0)


def torch_reference_shift(img: torch.Tensor, disp: torch.Tensor) -> torch.Tensor:
    """The same as :func:`reference_shift` in differentiable torch (gather and lerp)."""
    batch = max(img.shape[0], disp.shape[0])
    shape = (batch,) + tuple(img.shape[1:])
    width = img.shape[-1]
    img, disp = img.expand(shape), disp.expand(shape)
    source = torch.arange(width, dtype=img.dtype) + disp * (width - 1)
    left = torch.floor(source).detach()
    weight = source - left

    def at(column):
        inside = (column >= 0) & (column <= width - 1)
        index = column.clamp(0, width - 1).long()
        return torch.where(inside, torch.gather(img, -1, index), torch.zeros((), dtype=img.dtype))

    return (1 - weight) * at(left) + weight * at(left + 1)


def _rand(*shape, seed=0, dtype=torch.float64, scale=1.0):
    generator = torch.Generator().manual_seed(seed)
    return (torch.rand(shape, generator=generator, dtype=torch.float64) * scale).to(dtype)


# ------------------------------------------------------------------ problem 1


def sampler_cases() -> list[Case]:
    """bilinear_sampler, generate_image_left/right: shapes, types, dtypes, NaN/inf, scales."""
    from p1.problems import bilinear_sampler, generate_image_left, generate_image_right

    functions = {"bilinear_sampler": (bilinear_sampler, 1.0),
                 "generate_image_left": (generate_image_left, -1.0),
                 "generate_image_right": (generate_image_right, 1.0)}
    cases = []
    for name, (f, sign) in functions.items():
        img = _rand(2, 3, 4, 8, seed=1)
        disp = _rand(2, 1, 4, 8, seed=2, scale=0.3)

        def bad(label, a, b, names=("img", "disp"), f=f, name=name):
            cases.append(Case(name, label, lambda: f(a, b), "error", names))

        def good(label, a, b, rtol=1e-9, atol=1e-9, f=f, name=name, sign=sign, how="value"):
            def check(out, a=a, b=b):
                ref = reference_shift(np.asarray(a.double() if isinstance(a, torch.Tensor)
                                                 else a, dtype=float),
                                      sign * np.asarray(b.double() if isinstance(b, torch.Tensor)
                                                        else b, dtype=float))
                if isinstance(out, torch.Tensor) and isinstance(a, torch.Tensor) and \
                        out.dtype != a.dtype:
                    return f"dtype {out.dtype}, expected {a.dtype}"
                return _close(out, ref, rtol, atol)
            cases.append(Case(name, label, lambda: f(a, b), how, ("img", "disp"), check))

        # shapes
        bad("img 3-D (3, 4, 8)", img[0], disp)
        bad("img 5-D", img[None], disp)
        bad("img 2-D", img[0, 0], disp)
        bad("img 0-d", torch.tensor(1.0, dtype=torch.float64), disp)
        bad("disp 3-D", img, disp[:, 0])
        bad("disp 5-D", img, disp[None])
        bad("disp height 3", img, disp[:, :, :3])
        bad("disp width 7", img, disp[..., :7])
        bad("disp 2 channels for 3", img, disp.expand(2, 2, 4, 8))
        bad("disp batch 3 for img batch 2", img, _rand(3, 1, 4, 8))
        good("batch 0", _rand(0, 3, 4, 8), _rand(0, 1, 4, 8))
        good("height 0", _rand(2, 3, 0, 8), _rand(2, 1, 0, 8))
        good("width 0", _rand(2, 3, 4, 0), _rand(2, 1, 4, 0))
        good("disp batch 1 broadcast", img, disp[:1])
        good("img batch 1 broadcast", img[:1], disp)
        good("disp one per channel (2, 3, 4, 8)", img, _rand(2, 3, 4, 8, seed=5, scale=0.3))
        good("single pixel (1, 1, 1, 1)", _rand(1, 1, 1, 1), _rand(1, 1, 1, 1, scale=0.5))
        good("odd width 7, height 5", _rand(2, 3, 5, 7), _rand(2, 1, 5, 7, scale=0.4))
        # types
        bad("img a nested list", img.tolist(), disp)
        bad("img a numpy array", img.numpy(), disp)
        bad("img None", None, disp)
        bad("img a string", "img", disp)
        bad("disp a numpy array", img, disp.numpy())
        bad("disp a float 0.1", img, 0.1)
        bad("disp None", img, None)
        bad("disp a list", img, disp.tolist())
        bad("img int64", (img * 10).long(), disp.long())
        bad("img int64, disp float64", (img * 10).long(), disp)
        bad("img bool", img > 0.5, disp > 0.5)
        bad("img complex128", img.to(torch.complex128), disp.to(torch.complex128))
        bad("img float32, disp float64", img.float(), disp)
        bad("img float64, disp float16", img, disp.half())
        good("float32", img.float(), disp.float(), 1e-5, 1e-5)
        good("float16", img.half(), disp.half(), 2e-2, 2e-2)
        good("bfloat16", img.bfloat16(), disp.bfloat16(), 5e-2, 5e-2)
        # values
        nan = disp.clone()
        nan[0, 0, 1, 2] = float("nan")
        good("NaN disparity (output 0 there)", img, nan)
        inf = disp.clone()
        inf[1, 0, 2, 3] = float("inf")
        good("+inf disparity", img, inf)
        # A view synthesis shifts one way (disp >= 0); the sampler takes either sign.
        negative = good if name == "bilinear_sampler" else functools.partial(bad, names=("disp",))
        negative("-inf disparity", img, -inf)
        good("disparity 1e-300", img, torch.full_like(disp, 1e-300))
        good("disparity 1e300", img, torch.full_like(disp, 1e300))
        negative("disparity -1e300", img, torch.full_like(disp, -1e300))
        good("float32 disparity 3e38", img.float(), torch.full_like(disp, 3e38).float())
        good("zero disparity", img, torch.zeros_like(disp), 0, 0)
        good("whole-pixel disparity 2/(W-1)", img, torch.full_like(disp, 2 / 7), 0, 0)
        negative("negative disparity -0.3", img, -disp)
        good("img scale 1e300", img * 1e300, disp, 1e-9, 0)
        good("img scale 1e-300", img * 1e-300, disp, 1e-9, 0)
        nan_img = img.clone()
        nan_img[0, 0, 0, 0] = float("nan")
        good("NaN pixel in img (propagates, as documented)", nan_img, disp)
        good("non-contiguous img and disp", img.transpose(2, 3).contiguous().transpose(2, 3),
             disp.transpose(2, 3).contiguous().transpose(2, 3))

        # requires_grad: output and both gradients against the differentiable torch reference
        def grads(f=f, sign=sign):
            a = _rand(2, 3, 4, 8, seed=7).requires_grad_()
            b = (_rand(2, 1, 4, 8, seed=8, scale=0.3) + 0.013).requires_grad_()
            weight = _rand(2, 3, 4, 8, seed=9)
            (f(a, b) * weight).sum().backward()
            a2, b2 = a.detach().clone().requires_grad_(), b.detach().clone().requires_grad_()
            (torch_reference_shift(a2, sign * b2) * weight).sum().backward()
            return a.grad, b.grad, a2.grad, b2.grad

        def check_grads(g):
            return _close(g[0], g[2].numpy(), what="d/d img") or _close(g[1], g[3].numpy(),
                                                                         what="d/d disp")
        cases.append(Case(name, "requires_grad img and disp: gradients", grads, "value",
                          (), check_grads))
    return cases


def flip_cases() -> list[Case]:
    """StereoRandomFlip: __init__, _flip, and __call__ on both branches."""
    from PIL import Image

    from p1.problems import StereoRandomFlip

    cases = []
    for label, probability in (("-0.1", -0.1), ("1.5", 1.5), ("nan", float("nan")),
                               ("inf", float("inf")), ("'half'", "half"), ("None", None),
                               ("a list [0.5]", [0.5])):
        cases.append(Case("StereoRandomFlip.__init__", f"probability {label}",
                          lambda p=probability: StereoRandomFlip(p), "error", ("probability",)))
    cases.append(Case("StereoRandomFlip.__init__", "generator 'seed'",
                      lambda: StereoRandomFlip(0.5, "seed"), "error", ("generator",)))
    cases.append(Case("StereoRandomFlip.__init__", "generator a numpy Generator",
                      lambda: StereoRandomFlip(0.5, np.random.default_rng(0)), "error",
                      ("generator",)))
    left, right = _rand(3, 4, 6, seed=1), _rand(3, 4, 6, seed=2)
    flip = StereoRandomFlip()._flip

    def check_pair(result, old_left, old_right):
        new_left, new_right = result
        if isinstance(old_left, torch.Tensor):
            return (_close(new_left, old_right.numpy()[..., ::-1].copy(), what="left") or
                    _close(new_right, old_left.numpy()[..., ::-1].copy(), what="right"))
        return (_close(np.asarray(new_left), np.asarray(old_right)[:, ::-1], what="left") or
                _close(np.asarray(new_right), np.asarray(old_left)[:, ::-1], what="right"))

    names = ("left_image", "right_image")
    for label, a, b in (("left 2-D", left[0], right[0]), ("shapes differ", left, right[:, :3]),
                        ("tensor and PIL", left, Image.new("RGB", (6, 4))),
                        ("left None", None, right), ("numpy arrays", left.numpy(), right.numpy()),
                        ("nested lists", left.tolist(), right.tolist()),
                        ("5-D tensors", left[None, None], right[None, None]),
                        ("PIL sizes differ", Image.new("RGB", (6, 4)), Image.new("RGB", (5, 4)))):
        cases.append(Case("StereoRandomFlip._flip", label, lambda a=a, b=b: flip(a, b), "error",
                          names))
    pil_l = Image.fromarray(np.arange(72, dtype=np.uint8).reshape(4, 6, 3))
    pil_r = Image.fromarray((np.arange(72, dtype=np.uint8) * 3).reshape(4, 6, 3))
    for label, a, b in (("CHW tensors", left, right),
                        ("BCHW tensors", left[None].repeat(2, 1, 1, 1),
                         right[None].repeat(2, 1, 1, 1)),
                        ("PIL images", pil_l, pil_r)):
        cases.append(Case("StereoRandomFlip._flip", label, lambda a=a, b=b: flip(a, b), "value",
                          names, lambda r, a=a, b=b: check_pair(r, a, b)))

    def datum(**overrides):
        d = {"left_image": left, "right_image": right,
             "left_disparity": _rand(1, 4, 6, seed=3), "right_disparity": _rand(1, 4, 6, seed=4)}
        d.update(overrides)
        return {k: v for k, v in d.items() if v is not ...}

    bad_data = (("not a dict (a tuple)", (left, right)),
                ("no right_image", datum(right_image=...)),
                ("lone left_disparity", datum(right_disparity=...)),
                ("lone right_disparity", datum(left_disparity=...)),
                ("disparity of width 5", datum(left_disparity=_rand(1, 4, 5),
                                               right_disparity=_rand(1, 4, 5))),
                ("images of different sizes", datum(right_image=_rand(3, 4, 5))),
                ("numpy images", datum(left_image=left.numpy(), right_image=right.numpy())),
                ("left_image None", datum(left_image=None)),
                ("disparities numpy", datum(left_disparity=np.zeros((1, 4, 6)),
                                            right_disparity=np.zeros((1, 4, 6)))))
    for probability, branch in ((1.0, "flip branch"), (0.0, "keep branch")):
        transform = StereoRandomFlip(probability)
        for label, d in bad_data:
            cases.append(Case("StereoRandomFlip.__call__", f"{label} ({branch})",
                              lambda d=d, t=transform: t(d), "error",
                              ("datum", "left_image", "right_image", "left_disparity",
                               "right_disparity")))
        for label, d in (("images and disparities", datum()),
                         ("images only", datum(left_disparity=..., right_disparity=...))):
            def check(out, d=d, flipped=probability == 1.0):
                for left_key, right_key in (("left_image", "right_image"),
                                            ("left_disparity", "right_disparity")):
                    if left_key not in d:
                        continue
                    want = ((d[right_key].numpy()[..., ::-1], d[left_key].numpy()[..., ::-1])
                            if flipped else (d[left_key].numpy(), d[right_key].numpy()))
                    problem = (_close(out[left_key], want[0].copy(), what=left_key) or
                               _close(out[right_key], want[1].copy(), what=right_key))
                    if problem:
                        return problem
                return None
            cases.append(Case("StereoRandomFlip.__call__", f"{label} ({branch})",
                              lambda d=d, t=transform: t(d), "value", (), check))
    return cases


# ------------------------------------------------------------------ problems 2 and 3

FOCAL, CU, CV, BASELINE = 500.0, 320.0, 240.0, 0.2
STATE = np.array([0.5, -0.3, 5.0, 0.1, 0.2, -0.1])


def reference_h(x, stereo: bool) -> np.ndarray:
    """Pinhole (and disparity) of states (..., 6), numpy."""
    x = np.asarray(x, dtype=float)
    u = FOCAL * x[..., 0] / x[..., 2] + CU
    v = FOCAL * x[..., 1] / x[..., 2] + CV
    parts = [u, v] + ([FOCAL * BASELINE / x[..., 2]] if stereo else [])
    return np.stack(parts, axis=-1)


def reference_jacobian(x, stereo: bool) -> np.ndarray:
    """The handout's Jacobian of :func:`reference_h` written out, shape (..., m, 6)."""
    x = np.asarray(x, dtype=float)
    px, py, pz = x[..., 0], x[..., 1], x[..., 2]
    zero = np.zeros_like(pz)
    rows = [[FOCAL / pz, zero, -FOCAL * px / pz**2], [zero, FOCAL / pz, -FOCAL * py / pz**2]]
    if stereo:
        rows.append([zero, zero, -FOCAL * BASELINE / pz**2])
    H = np.zeros(x.shape[:-1] + (len(rows), 6))
    for r, row in enumerate(rows):
        for c, value in enumerate(row):
            H[..., r, c] = value
    return H


def model_function_cases(cls, cls_name: str, stereo: bool) -> list[Case]:
    """observation and observation_state_jacobian of Q2_solution / Q3_solution."""
    cases = []
    for method, reference, rtol in (("observation", reference_h, 1e-12),
                                    ("observation_state_jacobian", reference_jacobian, 1e-6)):
        f = getattr(cls, method)
        name = f"{cls_name}.{method}"

        def bad(label, x, f=f, name=name):
            cases.append(Case(name, label, lambda: f(x), "error", ("x",)))

        def good(label, x, f=f, name=name, reference=reference, rtol=rtol, how="value"):
            cases.append(Case(name, label, lambda: f(x), how, ("x",),
                              lambda out, x=x: _close(out, reference(x, stereo), rtol, 1e-9)))

        for label, x in (("shape (5,)", STATE[:5]), ("shape (7,)", np.append(STATE, 1.0)),
                         ("0-d", np.float64(5.0)), ("shape (6, 1)", STATE[:, None]),
                         ("shape (2, 3)", STATE.reshape(2, 3)), ("a string", "state"),
                         ("None", None), ("object array of lists", np.array([[1, 2], [3]],
                                                                             dtype=object)),
                         ("complex state", STATE + 1j), ("bool state", np.ones(6, dtype=bool)),
                         ("a dict", {"x": 1})):
            bad(label, x)
        for i, axis in enumerate(("x", "y", "z")):
            for value in (np.nan, np.inf, -np.inf):
                x = STATE.copy()
                x[i] = value
                bad(f"{axis} = {value}", x)
        for label, z in (("z = 0", 0.0), ("z = -1 (behind the camera)", -1.0),
                         ("z = -0.0", -0.0), ("z = -1e-300", -1e-300)):
            x = STATE.copy()
            x[2] = z
            bad(label, x)
        x = STATE.copy()
        x[2] = 1e-300  # h is finite (2.5e302 px), its Jacobian overflows
        good("z = 1e-300", x, how="either")
        big = STATE.copy()
        big[0] = 1e300
        big[2] = 1e-10
        bad("x = 1e300, z = 1e-10 (u overflows)", big)
        batch = np.stack([STATE, STATE * [1, 1, -1, 1, 1, 1]])
        bad("a batch with one state behind the camera", batch)
        # velocity NaN: h does not use it, but it is not a state
        x = STATE.copy()
        x[3] = np.nan
        good("NaN velocity (h does not use it)", x, how="either")
        good("one state (6,)", STATE)
        good("a list of 6 floats", STATE.tolist())
        good("an int array", np.array([1, 0, 5, 0, 0, 0]))
        good("float32 state", STATE.astype(np.float32))
        good("batch (4, 6)", STATE + np.arange(4)[:, None] * 0.1)
        good("batch (2, 3, 6)", np.broadcast_to(STATE, (2, 3, 6)) * [1, 1, 1, 1, 1, 1])
        good("batch (0, 6)", np.zeros((0, 6)))
        far = STATE.copy()
        far[2] = 1e300
        good("z = 1e300", far)
        tiny = STATE * [1e-300, 1e-300, 1, 1, 1, 1]
        good("x, y = 1e-300", tiny)
        near = STATE.copy()
        near[2] = 1e-6
        good("z = 1e-6", near)
    return cases


def _assert_value(expected, what):
    return lambda out: _close(out, expected, 0, 0, what)


def model_matrix_cases(cls, cls_name: str, stereo: bool) -> list[Case]:
    """The constant matrices, against the handout's values."""
    dt = 0.1
    A = np.block([[np.eye(3), dt * np.eye(3)], [np.zeros((3, 3)), 0.8 * np.eye(3)]])
    Q = np.diag([0, 0, 0, 0.05, 0.05, 0.05])
    R = np.array([[5, 0, 5], [0, 5, 0], [5, 0, 10.0]]) if stereo else 5 * np.eye(2)
    return [Case(f"{cls_name}.{name}", "no arguments", getattr(cls, name), "value", (),
                 lambda out, e=e: _close(out, e, 1e-15, 1e-15))
            for name, e in (("system_matrix", A), ("process_noise_covariance", Q),
                            ("observation_noise_covariance", R))]


def simulation_cases(cls, cls_name: str, stereo: bool) -> list[Case]:
    m = 3 if stereo else 2
    name = f"{cls_name}.simulation"
    cases = [Case(name, f"T = {label}", lambda T=T: cls(0).simulation(T), "error", ("T",))
             for label, T in (("0", 0), ("-1", -1), ("1.5", 1.5), ("'10'", "10"), ("None", None),
                              ("nan", float("nan")), ("True", True), ("10.0", 10.0))]

    def check(out, T):
        states, obs = out
        if states.shape != (T, 6) or obs.shape != (T, m):
            return f"shapes {states.shape}, {obs.shape}"
        A = cls.system_matrix()
        # the rows follow the process: velocity and position recursions of A
        if not np.allclose(states[0], [0.5, 0, 5, 0, 0, 0]):
            return f"x_0 = {states[0]}, expected (0.5, 0, 5, 0, 0, 0)"
        if T > 1 and not np.allclose((states[1:] - states[:-1] @ A.T)[:, :3], 0, atol=1e-12):
            return "positions do not follow A (noise must enter the velocity only)"
        return None
    for T in (1, 2, np.int64(5)):
        cases.append(Case(name, f"T = {T!r}", lambda T=T: cls(0).simulation(T), "value", ("T",),
                          lambda out, T=T: check(out, int(T))))
    return cases


def reference_ekf(model, observations, mean0, cov0, gate=None):
    """filterpy's ExtendedKalmanFilter (or KalmanFilter for a linear model) step by step.

    Returns (means, covs, predicted means, S) of t = 1..N; a NaN row is predict-only, and
    with ``gate`` a measurement whose NIS exceeds it is not used."""
    from filterpy.kalman import ExtendedKalmanFilter

    A, Q = model.system_matrix(), model.process_noise_covariance()
    R = model.observation_noise_covariance()
    m = R.shape[0]
    ekf = ExtendedKalmanFilter(6, m)
    ekf.x, ekf.P = np.asarray(mean0, float).reshape(6, 1).copy(), np.array(cov0, float)
    ekf.F, ekf.Q, ekf.R = A, Q, R
    means, covs, z_hats, Ss = [], [], [], []
    for z in np.asarray(observations, dtype=float):
        ekf.predict()
        x = ekf.x[:, 0]
        H = np.asarray(model.observation_state_jacobian(x))
        z_hat = np.asarray(model.observation(x))
        S = H @ ekf.P @ H.T + R
        z_hats.append(z_hat)
        Ss.append(S)
        use = not np.isnan(z).all()
        if use and gate is not None:
            r = z - z_hat
            use = r @ np.linalg.solve(S, r) <= gate
        if use:
            ekf.update(z.reshape(m, 1), lambda s: model.observation_state_jacobian(s[:, 0]),
                       lambda s: model.observation(s[:, 0]).reshape(m, 1))
        means.append(ekf.x[:, 0].copy())
        covs.append(ekf.P.copy())
    return (np.array(means).reshape(-1, 6), np.array(covs).reshape(-1, 6, 6),
            np.array(z_hats).reshape(-1, m), np.array(Ss).reshape(-1, m, m))


def _compare_filter(out, ref, what=("means", "covs", "predicted_obs_means", "predicted_obs_covs"),
                    rtol=1e-7, atol=1e-9):
    for a, e, name in zip(out, ref, what):
        problem = _close(a, e, rtol, atol, name)
        if problem:
            return problem
    return None


def ekf_cases(cls, cls_name: str, stereo: bool) -> list[Case]:
    m = 3 if stereo else 2
    name = f"{cls_name}.EKF"
    states, obs = cls(np.random.RandomState(3)).simulation(21)
    z = obs[1:]
    p0 = np.array([0.5, 0, 5.0, 0, 0, 0])
    starter = np.diag([0.01] * 3 + [0] * 3)
    handout = np.diag([0.1] * 3 + [0] * 3)

    def bad(label, observations, sigma_0=None, names=("observations",)):
        cases.append(Case(name, label, lambda: cls().EKF(observations, sigma_0=sigma_0)
                          if sigma_0 is not None else cls().EKF(observations), "error", names))

    def good(label, observations, sigma_0=None, how="value", batch=False):
        def call():
            return (cls().EKF(observations) if sigma_0 is None
                    else cls().EKF(observations, sigma_0=sigma_0))

        def check(out):
            cov0 = starter if sigma_0 is None else np.asarray(sigma_0, float)
            zs = np.asarray(observations, float)
            if batch:
                for b in range(len(zs)):
                    problem = _compare_filter([o[b] for o in out],
                                              reference_ekf(cls, zs[b], p0, cov0))
                    if problem:
                        return f"trajectory {b}: {problem}"
                return None
            return _compare_filter(out, reference_ekf(cls, zs, p0, cov0))
        cases.append(Case(name, label, call, how, ("observations", "sigma_0"), check))

    cases: list[Case] = []
    bad(f"observations (N, {m + 1})", np.hstack([z, z[:, :1]]))
    bad("observations (N,)", z[:, 0])
    bad("observations 4-D", z[None, None])
    bad("observations a string", "z")
    bad("observations None", None)
    bad("observations complex", z + 1j)
    bad("observations an object array", np.array([z[0], z[1][:1]], dtype=object))
    bad("observations batch (0, N, m)", np.zeros((0, 5, m)))
    part = z.copy()
    part[4, 0] = np.nan
    bad("a partly-NaN row", part)
    for value in (np.inf, -np.inf):
        x = z.copy()
        x[6, 1] = value
        bad(f"an observation {value}", x)
    bad("observations bool", z > 300)
    sig = ("sigma_0",)
    asym = starter.copy()
    asym[0, 1] = 0.005
    bad("sigma_0 asymmetric", z, asym, sig)
    indefinite = starter.copy()
    indefinite[0, 1] = indefinite[1, 0] = 0.05
    bad("sigma_0 indefinite (symmetric)", z, indefinite, sig)
    bad("sigma_0 negative diagonal", z, -starter, sig)
    for value in (np.nan, np.inf):
        s = starter.copy()
        s[2, 2] = value
        bad(f"sigma_0 with {value}", z, s, sig)
    bad("sigma_0 (3, 3)", z, np.eye(3) * 0.01, sig)
    bad("sigma_0 (6,)", z, np.full(6, 0.01), sig)
    bad("sigma_0 a string", z, "0.01", sig)
    bad("sigma_0 complex", z, starter + 0j + 1j * np.eye(6), sig)
    good("the data (N, m)", z)
    good("handout sigma_0", z, handout)
    good("sigma_0 a nested list", z, handout.tolist())
    good("observations a list", z.tolist())
    missing = z.copy()
    missing[3] = np.nan
    good("a NaN row (missing)", missing)
    good("one step (1, m)", z[:1])
    good("no steps (0, m)", z[:0], how="either")
    good("batch (3, N, m)", np.stack([z, z + 1, z - 2]), batch=True)
    good("float32 observations", z.astype(np.float32))
    return cases


# ------------------------------------------------------------------ problem 4


R_FIXED = np.diag([0.05**2, 0.05**2, 0.10**2])
GATE_FIXED = 30.7


def fixed_q4():
    """Q4_solution with a fixed R and gate (independent of the trained detector's file)."""
    from p4 import Q4_solution

    class FixedQ4(Q4_solution):
        @staticmethod
        def observation_noise_covariance():
            return R_FIXED.copy()

        @staticmethod
        def outlier_gate():
            return GATE_FIXED

    return FixedQ4


def linear_data(steps, seed=0, q_scale=1.0, r=R_FIXED, x0=None):
    """A trajectory of the process and noisy 3D positions: (states (steps, 6), z (steps, 3))."""
    rng = np.random.default_rng(seed)
    A = np.block([[np.eye(3), 0.1 * np.eye(3)], [np.zeros((3, 3)), 0.8 * np.eye(3)]])
    x = np.array([0.5, 0, 5.0, 0, 0, 0]) if x0 is None else x0
    states = np.empty((steps, 6))
    for t in range(steps):
        w = np.concatenate([np.zeros(3), rng.normal(0, math.sqrt(0.05 * q_scale), 3)])
        x = A @ x + w
        states[t] = x
    z = states[:, :3] + rng.multivariate_normal(np.zeros(3), r, steps)
    return states, z


def kf_cases() -> list[Case]:
    cls = fixed_q4()
    name = "Q4_solution.KF"
    _, z = linear_data(30, seed=4)
    mu = np.array([0.5, 0, 5.0, 0, 0, 0])
    sigma = np.diag([0.01] * 3 + [0.1] * 3)
    cases: list[Case] = []

    def bad(label, obs=z, mu_0=mu, sigma_0=sigma, remove=False, names=("observations",)):
        cases.append(Case(name, label, lambda: cls().KF(obs, mu_0, sigma_0, remove), "error",
                          names))

    def good(label, obs=z, mu_0=mu, sigma_0=sigma, remove=False, how="value",
             names=("observations", "mu_0", "sigma_0")):
        def check(out):
            ref = reference_ekf(cls, obs, mu_0, sigma_0, GATE_FIXED if remove else None)
            means = np.concatenate([np.asarray(mu_0, float)[None], ref[0]])
            covs = np.concatenate([np.asarray(sigma_0, float)[None], ref[1]])
            return _compare_filter(out, (means, covs, ref[2], ref[3]))
        cases.append(Case(name, label, lambda: cls().KF(obs, mu_0, sigma_0, remove), how,
                          names, check))

    bad("observations (N, 2)", z[:, :2])
    bad("observations (N,)", z[:, 0])
    bad("observations batch (2, N, 3)", np.stack([z, z]))
    bad("observations a string", "z")
    bad("observations None", None)
    bad("observations complex", z + 1j)
    part = z.copy()
    part[2, 1] = np.nan
    bad("a partly-NaN row", part)
    inf = z.copy()
    inf[5, 2] = np.inf
    bad("an observation inf", inf)
    mu_names = ("mu_0",)
    bad("mu_0 (3,)", mu_0=mu[:3], names=mu_names)
    bad("mu_0 (1, 6)", mu_0=mu[None], names=mu_names)
    bad("mu_0 NaN", mu_0=mu * np.nan, names=mu_names)
    bad("mu_0 inf", mu_0=mu + np.inf, names=mu_names)
    bad("mu_0 a string", mu_0="mu", names=mu_names)
    bad("mu_0 None", mu_0=None, names=mu_names)
    s_names = ("sigma_0",)
    asym = sigma.copy()
    asym[0, 3] = 0.01
    bad("sigma_0 asymmetric", sigma_0=asym, names=s_names)
    indef = sigma.copy()
    indef[0, 3] = indef[3, 0] = 0.5
    bad("sigma_0 indefinite", sigma_0=indef, names=s_names)
    bad("sigma_0 negative", sigma_0=-sigma, names=s_names)
    bad("sigma_0 NaN", sigma_0=sigma * np.nan, names=s_names)
    bad("sigma_0 (3, 3)", sigma_0=np.eye(3), names=s_names)
    bad("sigma_0 batch (2, 6, 6)", sigma_0=np.stack([sigma, sigma]), names=s_names)
    bad("remove_outliers 'no' (a string)", remove="no", names=("remove_outliers",))
    good("remove_outliers None (falsy: no gating)", remove=None, how="either",
         names=("remove_outliers",))
    good("the data, no gating")
    good("the data, gating", remove=True)
    missing = z.copy()
    missing[4] = np.nan
    good("a NaN row (missing)", missing)
    outlier = z.copy()
    outlier[10] += 50.0
    good("an outlier of 50 m, gated", outlier, remove=True)
    good("observations a list", z.tolist())
    good("mu_0, sigma_0 lists", mu_0=mu.tolist(), sigma_0=sigma.tolist())
    good("zero sigma_0", sigma_0=np.zeros((6, 6)))
    good("one step", z[:1])
    good("no steps (0, 3)", z[:0], how="either")
    good("remove_outliers numpy bool", remove=np.bool_(True))
    for method in ("observation", "observation_state_jacobian"):
        f = getattr(cls, method)
        ref = ((lambda x: np.asarray(x, float)[..., :3]) if method == "observation"
               else (lambda x: np.broadcast_to(np.eye(3, 6), np.shape(x)[:-1] + (3, 6))))
        nones = (("None", None),) if method == "observation" else ()
        for label, x in (("shape (5,)", mu[:5]), ("a string", "x"), *nones,
                         ("complex", mu + 1j)):
            cases.append(Case(f"Q4_solution.{method}", label, lambda f=f, x=x: f(x), "error",
                              ("x",)))
        if method == "observation_state_jacobian":  # H is constant: the starter calls H()
            cases.append(Case(f"Q4_solution.{method}", "no x (the starter's call)", f, "value",
                              (), lambda out: _close(out, np.eye(3, 6), 0, 0)))
        for label, x in (("(6,)", mu), ("batch (4, 6)", np.tile(mu, (4, 1))),
                         ("batch (0, 6)", np.zeros((0, 6))), ("a list", mu.tolist())):
            cases.append(Case(f"Q4_solution.{method}", label, lambda f=f, x=x: f(x), "value",
                              ("x",), lambda out, x=x, ref=ref: _close(out, ref(x), 0, 0)))
        nan_x = mu.copy()
        nan_x[0] = np.nan
        cases.append(Case(f"Q4_solution.{method}", "NaN position", lambda f=f, x=nan_x: f(x),
                          "either", ("x",), lambda out, x=nan_x, ref=ref: _close(out, ref(x))))
    return cases


# ------------------------------------------------------------------ run_filter


class LinearModel:
    """A configurable linear model (H = [I3 | 0]) for run_filter's boundary."""

    def __init__(self, A=None, Q=None, R=None):
        self.A = np.block([[np.eye(3), 0.1 * np.eye(3)], [np.zeros((3, 3)), 0.8 * np.eye(3)]]) \
            if A is None else A
        self.Q = np.diag([0, 0, 0, 0.05, 0.05, 0.05]) if Q is None else Q
        self.R = R_FIXED.copy() if R is None else R

    def system_matrix(self):
        return self.A

    def process_noise_covariance(self):
        return self.Q

    def observation_noise_covariance(self):
        return self.R

    @staticmethod
    def observation(x):
        return np.asarray(x)[..., :3]

    @staticmethod
    def observation_state_jacobian(x):
        return np.broadcast_to(np.eye(3, 6), np.shape(x)[:-1] + (3, 6))


def run_filter_cases() -> list[Case]:
    from common.kalman import run_filter

    name = "run_filter"
    _, z = linear_data(20, seed=6)
    mu = np.array([0.5, 0, 5.0, 0, 0, 0])
    sigma = np.diag([0.01] * 3 + [0.1] * 3)
    cases: list[Case] = []

    def bad(label, model=None, obs=z, mean0=mu, cov0=sigma, names=("observations",), **kw):
        model = model or LinearModel()
        cases.append(Case(name, label, lambda: run_filter(model, obs, mean0, cov0, **kw),
                          "error", names))

    def good(label, model=None, obs=z, mean0=mu, cov0=sigma, how="value", gate=None, **kw):
        model = model or LinearModel()

        def check(result):
            zs = np.asarray(obs, float)
            out = (result.means, result.covs, result.predicted_obs_means,
                   result.predicted_obs_covs)
            if zs.ndim == 3:
                m0 = np.broadcast_to(np.asarray(mean0, float), (len(zs), 6))
                c0 = np.broadcast_to(np.asarray(cov0, float), (len(zs), 6, 6))
                for b in range(len(zs)):
                    problem = _compare_filter([o[b] for o in out],
                                              reference_ekf(model, zs[b], m0[b], c0[b], gate))
                    if problem:
                        return f"trajectory {b}: {problem}"
                return None
            return _compare_filter(out, reference_ekf(model, zs, mean0, cov0, gate))
        cases.append(Case(name, label, lambda: run_filter(model, obs, mean0, cov0, **kw), how,
                          ("observations", "mean0", "cov0", "nis_gate"), check))

    A = LinearModel().A
    Q = LinearModel().Q
    bad("A not square (6, 5)", LinearModel(A=A[:, :5]), names=("system_matrix",))
    bad("A with NaN", LinearModel(A=A * np.nan), names=("system_matrix",))
    bad("A a string", LinearModel(A="A"), names=("system_matrix",))
    bad("A (5, 5) against Q (6, 6)", LinearModel(A=np.eye(5)),
        names=("process_noise_covariance", "system_matrix"))
    q_names = ("process_noise_covariance",)
    asym = Q.copy()
    asym[3, 4] = 0.01
    bad("Q asymmetric", LinearModel(Q=asym), names=q_names)
    indef = Q.copy()
    indef[3, 4] = indef[4, 3] = 0.2
    bad("Q indefinite", LinearModel(Q=indef), names=q_names)
    bad("Q negative", LinearModel(Q=-Q), names=q_names)
    bad("Q inf", LinearModel(Q=Q + np.inf), names=q_names)
    bad("Q (3, 3)", LinearModel(Q=np.eye(3)), names=q_names)
    r_names = ("observation_noise_covariance",)
    rasym = R_FIXED.copy()
    rasym[0, 1] = 1e-3
    bad("R asymmetric", LinearModel(R=rasym), names=r_names)
    bad("R negative", LinearModel(R=-R_FIXED), names=r_names)
    bad("R NaN", LinearModel(R=R_FIXED * np.nan), names=r_names)
    bad("R (0, 0)", LinearModel(R=np.zeros((0, 0))), names=r_names)
    bad("R (3,) (a diagonal)", LinearModel(R=np.diag(R_FIXED)), names=r_names)
    bad("R (2, 2) against h of 3", LinearModel(R=np.eye(2)),
        names=r_names + ("observations",))
    bad("R complex", LinearModel(R=R_FIXED + 1j * np.eye(3)), names=r_names)
    bad("observations (N, 2)", obs=z[:, :2])
    bad("observations 4-D", obs=z[None, None])
    bad("observations 1-D", obs=z[:, 0])
    bad("observations a dict", obs={"z": z})
    bad("observations with inf", obs=np.where(np.arange(20)[:, None] == 3, np.inf, z))
    bad("mean0 (5,)", mean0=mu[:5], names=("mean0",))
    bad("mean0 NaN", mean0=mu * np.nan, names=("mean0",))
    bad("mean0 -inf", mean0=mu - np.inf, names=("mean0",))
    bad("mean0 a string", mean0="m", names=("mean0",))
    bad("cov0 asymmetric", cov0=sigma + np.triu(np.ones((6, 6)), 1) * 1e-3, names=("cov0",))
    bad("cov0 indefinite", cov0=sigma - 0.05 * np.eye(6), names=("cov0",))
    bad("cov0 NaN", cov0=sigma * np.nan, names=("cov0",))
    bad("cov0 1e300 asymmetric", cov0=1e300 * (sigma + np.triu(np.ones((6, 6)), 1)),
        names=("cov0",))
    bad("cov0 batch (3, 6, 6) for one trajectory", cov0=np.stack([sigma] * 3),
        names=("cov0", "mean0"))
    bad("mean0 batch (3, 6) for a batch of 2", obs=np.stack([z, z]), mean0=np.tile(mu, (3, 1)),
        names=("mean0", "cov0"))
    bad("cov0 batch with one indefinite", obs=np.stack([z, z]),
        cov0=np.stack([sigma, sigma - 0.05 * np.eye(6)]), names=("cov0",))
    for label, gate in (("0", 0.0), ("-1", -1.0), ("nan", float("nan")), ("'9'", "9"),
                        ("0.5", 0.5)):
        bad(f"nis_gate {label}", nis_gate=gate, names=("nis_gate",))
    bad("prior_names of one name", prior_names=("m",), names=("prior_names",))
    good("the data")
    good("nis_gate 9", gate=9.0, nis_gate=9.0)
    good("nis_gate inf", nis_gate=float("inf"))
    good("batch (3, N, 3), one prior", obs=np.stack([z, z + 0.1, z - 0.1]))
    good("batch (2, N, 3), a prior per trajectory", obs=np.stack([z, z + 0.1]),
         mean0=np.stack([mu, mu + 0.1]), cov0=np.stack([sigma, 2 * sigma]))
    good("batch of one (1, N, 3)", obs=z[None])
    good("cov0 symmetric within 1e-12", cov0=sigma + np.triu(np.ones((6, 6)), 1) * 1e-14)
    good("cov0 singular PSD (zeros)", cov0=np.zeros((6, 6)))
    good("R 1e-300 I", LinearModel(R=1e-300 * np.eye(3)), how="either")
    good("obs scale 1e6 m", obs=z * 1e6, how="either")
    missing = z.copy()
    missing[[2, 7]] = np.nan
    good("two NaN rows", obs=missing)
    all_missing = np.full_like(z, np.nan)
    good("every row NaN", obs=all_missing)
    good("no steps (0, 3)", obs=z[:0], how="either")
    good("int observations", obs=np.round(z).astype(int))
    return cases


# ------------------------------------------------------------------ plot helpers


def plot_cases() -> list[Case]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from scipy.stats import chi2

    from plot_helper import draw_2d, draw_3d

    fig = plt.figure()
    ax2 = fig.add_subplot(121)
    ax3 = fig.add_subplot(122, projection="3d")
    cases: list[Case] = []

    def mahalanobis_check(points, cov, mean, dim):
        points = np.asarray(points, float).reshape(-1, dim)
        d = points - np.asarray(mean, float)[:dim]
        r2 = np.einsum("ni,ij,nj->n", d, np.linalg.inv(np.asarray(cov, float)[:dim, :dim]), d)
        return _close(r2, np.full(len(r2), chi2.ppf(0.95, dim)), 1e-6, 1e-9,
                      "Mahalanobis radius² of the drawn curve")

    def check2(patch, cov, mean):
        # points of the drawn ellipse from its public parameters (its path is a Bezier
        # circle, whose control points lie off the curve)
        phi = np.linspace(0, 2 * np.pi, 50)
        theta = np.radians(patch.angle)
        a, b = patch.width / 2, patch.height / 2
        local = np.stack([a * np.cos(phi), b * np.sin(phi)], axis=-1)
        rotation = np.array([[np.cos(theta), -np.sin(theta)], [np.sin(theta), np.cos(theta)]])
        return mahalanobis_check(local @ rotation.T + np.asarray(patch.center), cov, mean, 2)

    def check3(wire, cov, mean):
        points = np.concatenate([np.asarray(s) for s in wire._segments3d])
        return mahalanobis_check(points, cov, mean, 3)

    C2 = np.array([[4.0, 1.2], [1.2, 1.0]])
    C3 = np.array([[0.5, 0.1, 0.05], [0.1, 0.3, 0.0], [0.05, 0.0, 0.9]])
    for f, ax, C, check, name, dim in ((draw_2d, ax2, C2, check2, "draw_2d", 2),
                                       (draw_3d, ax3, C3, check3, "draw_3d", 3)):
        mean = np.arange(1.0, dim + 1)

        def bad(label, cov, m, names, f=f, ax=ax, name=name):
            cases.append(Case(name, label, lambda: f(ax, cov, m), "error", names))

        def good(label, cov, m, f=f, ax=ax, name=name, check=check):
            cases.append(Case(name, label, lambda: f(ax, cov, m), "value", (),
                              lambda out, cov=cov, m=m: check(out, cov, m)))

        cn, mn = ("covariance",), ("mean",)
        bad(f"covariance ({dim - 1}, {dim - 1})", C[:-1, :-1], mean, cn)
        bad(f"covariance ({dim},)", np.diag(C), mean, cn)
        bad("covariance not square", C[:, :-1], mean, cn)
        bad("covariance NaN", C * np.nan, mean, cn)
        bad("covariance inf", C + np.inf, mean, cn)
        bad("covariance indefinite", C - 3 * np.eye(dim), mean, cn)
        asym = C.copy()
        asym[0, 1] += 0.5
        bad("covariance asymmetric", asym, mean, cn)
        bad("covariance a string", "C", mean, cn)
        bad("covariance complex", C + 1j, mean, cn)
        bad(f"mean ({dim - 1},)", C, mean[:-1], mn)
        bad("mean NaN", C, mean * np.nan, mn)
        bad("mean inf", C, mean + np.inf, mn)
        bad("mean a string", C, "m", mn)
        bad("mean (1, dim)", C, mean[None], mn)
        good("valid", C, mean)
        good("a 6 x 6 state covariance (leading block)", np.kron(np.eye(2 if dim == 3 else 3),
                                                                   C)[:6, :6]
             if dim == 3 else np.block([[C, np.zeros((2, 4))], [np.zeros((4, 2)), np.eye(4)]]),
             np.arange(1.0, 7))
        good("lists", C.tolist(), mean.tolist())
        good("scale 1e-12", C * 1e-12, mean)
        good("scale 1e12", C * 1e12, mean)
    return cases


# ------------------------------------------------------------------ numerically hard runs


@dataclass
class HardRun:
    label: str
    call: Callable[[], Any]
    outcome: str = ""
    detail: str = ""


def _covariance_problem(covs) -> str | None:
    covs = np.asarray(covs)
    if not np.isfinite(covs).all():
        return "non-finite covariance"
    scale = np.abs(covs).max(axis=(-2, -1)) + 1e-300
    asym = (np.abs(covs - np.swapaxes(covs, -1, -2)).max(axis=(-2, -1)) / scale).max()
    if asym > 1e-9:
        return f"relative asymmetry {asym:.3g}"
    values = np.linalg.eigvalsh(0.5 * (covs + np.swapaxes(covs, -1, -2)))
    low = (values[..., 0] / (np.abs(values).max(axis=-1) + 1e-300)).min()
    if low < -1e-9:
        return f"indefinite covariance (eigenvalue ratio {low:.3g})"
    return None


def classify_run(run: HardRun) -> HardRun:
    from common.kalman import FilterDivergenceError

    with warnings.catch_warnings(), np.errstate(all="ignore"):
        warnings.simplefilter("ignore")
        try:
            means, covs = run.call()
        except FilterDivergenceError as error:
            named = error.step is not None and "step t =" in str(error) and \
                error.trajectory is not None
            run.outcome = DIVERGENCE if named else CRASH
            run.detail = _short(f"{type(error).__name__}: {error}", 220)
            return run
        except Exception as error:  # noqa: BLE001
            run.outcome, run.detail = CRASH, _short(f"{type(error).__name__}: {error}", 220)
            return run
    problem = None if np.isfinite(means).all() else "non-finite mean"
    problem = problem or _covariance_problem(covs)
    if problem is None:
        run.outcome = SUCCESS
        run.detail = f"means {np.shape(means)}: finite, covariances symmetric and PSD"
    else:
        run.outcome, run.detail = SILENT_BAD, problem
    return run


def scaled(cls, q_scale=1.0, r_scale=1.0):
    """A subclass of the public ``cls`` whose Q and R are scaled."""
    base_q, base_r = cls.process_noise_covariance(), cls.observation_noise_covariance()

    class Scaled(cls):
        @staticmethod
        def process_noise_covariance():
            return base_q * q_scale

        @staticmethod
        def observation_noise_covariance():
            return base_r * r_scale

    return Scaled


def hard_runs(steps: int = 10_000) -> list[HardRun]:
    from common.kalman import run_filter
    from p2 import Q2_solution
    from p3 import Q3_solution

    runs: list[HardRun] = []
    mu = np.array([0.5, 0, 5.0, 0, 0, 0])
    sigma = np.diag([0.01] * 3 + [0.1] * 3)

    def linear(q, r):
        def call():
            model = LinearModel(Q=LinearModel().Q * q, R=R_FIXED / R_FIXED[0, 0] * r)
            _, z = linear_data(steps, seed=11, q_scale=q, r=model.R)
            result = run_filter(model, z, mu, sigma)
            return result.means, result.covs
        return call

    for q in (1e-12, 1.0, 1e6):
        for r in (1e-12, 1e-6, 1.0, 1e6):
            runs.append(HardRun(f"linear KF, {steps} steps, Q x {q:g}, R = {r:g} I", linear(q, r)))

    def ekf(cls, r_scale, q_scale=1e-4, n=steps, outlier=None, x0=None, batch=1, bad_b=0):
        def call():
            model = scaled(cls, q_scale, r_scale)
            start = mu.copy() if x0 is None else x0
            rng = np.random.default_rng(12)
            sims = []
            for _ in range(batch):
                states, z = model(rng).simulation(n + 1)
                sims.append(z[1:])
            zs = np.stack(sims)
            if outlier is not None:
                zs[bad_b, n // 2, 0] += outlier
            result = run_filter(model(), zs if batch > 1 else zs[0], start, sigma * 0 + np.diag(
                [0.01] * 3 + [0] * 3))
            return result.means, result.covs
        return call

    for cls, label in ((Q2_solution, "mono"), (Q3_solution, "stereo")):
        for r in (1e-12, 1e-6, 1.0, 1e6):
            runs.append(HardRun(f"{label} EKF, {steps} steps, R x {r:g}, Q x 1e-4",
                                ekf(cls, r)))
        runs.append(HardRun(f"{label} EKF, 100 steps, a 1e5 px outlier in u at t = 50",
                            ekf(cls, 1.0, 1.0, 100, 1e5)))
        runs.append(HardRun(f"{label} EKF, 100 steps, a -1e5 px outlier in u at t = 50",
                            ekf(cls, 1.0, 1.0, 100, -1e5)))
        runs.append(HardRun(f"{label} EKF, batch of 4, a 1e5 px outlier in trajectory 2",
                            ekf(cls, 1.0, 1.0, 100, 1e5, batch=4, bad_b=2)))
        for z0 in (1e-3, 1e-8, 1e-300, -1.0):
            x0 = mu.copy()
            x0[2] = z0
            runs.append(HardRun(f"{label} EKF from a prior at z = {z0:g}",
                                ekf(cls, 1.0, 1.0, 50, x0=x0)))

    def kf_outlier(remove):
        def call():
            cls = fixed_q4()
            _, z = linear_data(steps, seed=13)
            z[steps // 3] += 1e5
            means, covs, _, _ = cls().KF(z, mu, sigma, remove)
            return means, covs
        return call

    runs.append(HardRun(f"Q4 KF, {steps} steps, a 1e5 m outlier, gated", kf_outlier(True)))
    runs.append(HardRun(f"Q4 KF, {steps} steps, a 1e5 m outlier, not gated", kf_outlier(False)))
    return runs


# ------------------------------------------------------------------ the CLI


@dataclass
class Scenario:
    label: str
    command: list[str]
    prepare: Callable[[Path], dict] = lambda root: {}
    env: dict = field(default_factory=dict)
    read_only: str | None = None  # a folder of the root mounted read-only (as root: unshare)
    #: For a valid use (``~`` in PSET4_ROOT is expanded): files (relative to HOME) that
    #: must appear; then rc 0 is expected and nothing else may change.
    creates: tuple = ()
    outcome: str = ""
    detail: str = ""


#: Progress lines a command may print before its one line of error.
PROGRESS = re.compile(r"^\[pset4\] (data|figures and metrics|train): |exists; kept")


def cli_module() -> str:
    """The module of the ``pset4`` console script, read from pyproject.toml."""
    scripts = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["scripts"]
    return scripts["pset4"].split(":")[0]


def snapshot(root: Path) -> dict:
    """{relative path: (size, mtime_ns, sha256)} of every file and folder under ``root``."""
    state = {}
    for path in sorted(root.rglob("*")):
        info = path.lstat()
        digest = hashlib.sha256(path.read_bytes()).hexdigest() if path.is_file() else "dir"
        state[str(path.relative_to(root))] = (info.st_size if path.is_file() else 0,
                                              info.st_mtime_ns, digest)
    return state


def _write(path: Path, data: bytes) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(data)


def _npy(path: Path, array) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path, "wb") as handle:
        np.save(handle, array)


def scenarios() -> list[Scenario]:
    fig = ["figures", "--only", "p2,p3"]

    def truncate(name, keep=60):
        return lambda root: _write(root / "data" / name, (root / "data" / name).read_bytes()[:keep])

    def replace(name, array):
        return lambda root: _npy(root / "data" / name, array)

    def remove(name):
        return lambda root: (root / "data" / name).unlink()

    def as_folder(name):
        def prepare(root):
            (root / "data" / name).unlink()
            (root / "data" / name).mkdir()
        return prepare

    def nan_in(name):
        def prepare(root):
            array = np.load(root / "data" / name)
            array[5, 1] = np.nan
            _npy(root / "data" / name, array)
        return prepare

    def metrics(text):
        return lambda root: _write(root / "outputs" / "metrics.json", text)

    return [
        Scenario("figures: Q2E_state.npy missing", fig, remove("Q2E_state.npy")),
        Scenario("figures: Q2E_state.npy truncated", fig, truncate("Q2E_state.npy")),
        Scenario("figures: Q2E_measurement.npy random bytes", fig,
                 lambda r: _write(r / "data" / "Q2E_measurement.npy", os.urandom(500))),
        Scenario("figures: Q2E_state.npy (99, 5)", fig,
                 replace("Q2E_state.npy", np.zeros((99, 5)))),
        Scenario("figures: Q2E_measurement.npy 10 rows", fig,
                 replace("Q2E_measurement.npy", np.full((10, 2), 300.0))),
        Scenario("figures: Q2E_state.npy an array of strings", fig,
                 replace("Q2E_state.npy", np.full((99, 6), "x"))),
        Scenario("figures: NaN in Q3D_measurement.npy", fig, nan_in("Q3D_measurement.npy")),
        Scenario("figures: Q3D_state.npy a folder", fig, as_folder("Q3D_state.npy")),
        Scenario("figures: Q3D_measurement.npy 0 bytes", fig, truncate("Q3D_measurement.npy", 0)),
        Scenario("figures: corrupt outputs/metrics.json", fig, metrics(b"{\"p2\": [1, 2")),
        Scenario("figures: metrics.json a JSON list", fig, metrics(b"[1, 2, 3]")),
        Scenario("figures --only p4: corrupt Q4_observation_noise.json (no images here: "
                 "refused for those first)", ["figures", "--only", "p4"],
                 lambda r: _write(r / "data" / "Q4_observation_noise.json", b"{\"R\": [0.1,")),
        Scenario("data --force: read-only data/", ["data", "--only", "p2,p3", "--force"],
                 read_only="data"),
        Scenario("figures: read-only outputs/", fig, metrics(b"{}"), read_only="outputs"),
        Scenario("PSET4_THREADS=abc", fig, env={"PSET4_THREADS": "abc"}),
        Scenario("PSET4_THREADS=0", fig, env={"PSET4_THREADS": "0"}),
        Scenario("PSET4_ROOT=''", fig, env={"PSET4_ROOT": ""}),
        Scenario("PSET4_ROOT=~/x (valid: ~ is expanded, the folder made)",
                 ["data", "--only", "p2"], env={"PSET4_ROOT": "~/x"},
                 creates=("x", "x/data", "x/data/Q2E_state.npy", "x/data/Q2E_measurement.npy")),
        Scenario("PSET4_ROOT a file", fig, env={"PSET4_ROOT": "{root}/data/Q2E_state.npy"}),
        Scenario("PSET4_FAST=2", fig, env={"PSET4_FAST": "2"}),
        Scenario("python p2.py: Q2E_state.npy truncated", ["p2.py"], truncate("Q2E_state.npy")),
        Scenario("python p3.py: NaN in Q3D_measurement.npy", ["p3.py"],
                 nan_in("Q3D_measurement.npy")),
    ]


def make_template(base: Path) -> Path:
    """A root holding the small Q2E / Q3D files, made by ``pset4 data --only p2,p3``."""
    template = base / "template"
    template.mkdir()
    env = dict(os.environ, PSET4_ROOT=str(template))
    subprocess.run([sys.executable, "-m", cli_module(), "data", "--only", "p2,p3"], cwd=REPO,
                   env=env, check=True, capture_output=True, timeout=120)
    return template


def run_scenario(scenario: Scenario, template: Path, base: Path, index: int) -> Scenario:
    root = base / f"root{index}"
    shutil.copytree(template, root)
    (root / "outputs").mkdir(exist_ok=True)
    home = base / f"home{index}"
    home.mkdir()
    scenario.prepare(root)
    env = dict(os.environ, HOME=str(home), PYTHONPATH=str(REPO),
               MPLCONFIGDIR=str(base / f"mpl{index}"))  # matplotlib's cache, not the project's
    env["PSET4_ROOT"] = str(root)
    env.update({k: v.format(root=root) for k, v in scenario.env.items()})
    if scenario.command[0].endswith(".py"):
        # A starter's main reads data/ beside itself: run copies of the graded files placed
        # in the root, as in the unpacked archive (common/ comes from PYTHONPATH).
        for name in ("p2.py", "p3.py", "p4.py"):
            shutil.copy(REPO / name, root / name)
        argv = [sys.executable, str(root / scenario.command[0]), *scenario.command[1:]]
    else:
        argv = [sys.executable, "-m", cli_module(), *scenario.command]
    if scenario.read_only:
        if os.geteuid() != 0:
            folder = root / scenario.read_only
            for path in [folder, *folder.rglob("*")]:
                path.chmod(path.stat().st_mode & ~0o222)
        elif shutil.which("unshare"):
            folder = root / scenario.read_only
            script = (f'mount --bind "{folder}" "{folder}" && '
                      f'mount -o remount,ro,bind "{folder}" && exec "$@"')
            argv = ["unshare", "-m", "sh", "-c", script, "sh", *argv]
        else:
            scenario.outcome, scenario.detail = "skipped", "no unshare to mount read-only"
            return scenario
    before = snapshot(root), snapshot(home)
    process = subprocess.run(argv, cwd=REPO, env=env, capture_output=True, text=True,
                             timeout=300)
    after = snapshot(root), snapshot(home)
    output = (process.stdout + process.stderr).strip()
    lines = [line for line in output.splitlines() if line.strip()]
    # progress lines printed before the error ("[pset4] data: p2", "... exists; kept")
    said = [line for line in lines if not PROGRESS.search(line)]
    problems, notes = [], []
    valid = bool(scenario.creates)
    if (process.returncode == 0) != valid:
        problems.append(f"exit status {process.returncode}")
    if "Traceback" in output:
        problems.append("a traceback")
    if not valid and len(said) != 1:
        problems.append(f"{len(said)} lines of output besides progress")
    if len(lines) > len(said) and not valid:
        notes.append(f"{len(lines) - len(said)} progress line(s) before it")
    for which, b, a in (("root", before[0], after[0]), ("HOME", before[1], after[1])):
        added = sorted(set(a) - set(b) - (set(scenario.creates) if which == "HOME" else set()))
        gone = sorted(set(b) - set(a))
        touched = sorted(k for k in set(a) & set(b) if a[k] != b[k])
        files = [k for k in touched if a[k][2] != "dir"]
        folders = [k for k in touched if a[k][2] == "dir"]
        changed = added + gone + files
        if changed:
            problems.append(f"{which} changed: {', '.join(changed[:4])}"
                            f"{' ...' if len(changed) > 4 else ''}")
        if folders:  # a folder's mtime alone: an entry made and removed (a writability test)
            notes.append(f"mtime of folder(s) {', '.join(folders)} touched, contents the same")
    missing = [k for k in scenario.creates if k not in after[1]]
    if missing:
        problems.append(f"did not create {', '.join(missing)}")
    last = (said or lines or [""])[-1]
    scenario.outcome = "good" if not problems else "bad"
    scenario.detail = f"rc {process.returncode}: {_short(last, 200)}" + \
        (f" [{'; '.join(problems)}]" if problems else "") + \
        (f" (note: {'; '.join(notes)})" if notes else "")
    if scenario.read_only and os.geteuid() != 0:
        for path in [root / scenario.read_only, *(root / scenario.read_only).rglob("*")]:
            path.chmod(path.stat().st_mode | 0o200)
    return scenario


def run_scenarios(workers: int = 4, select: Callable[[Scenario], bool] | None = None
                  ) -> list[Scenario]:
    """Run every scenario (or those ``select`` keeps), each in its own copy of a root made
    by ``pset4 data --only p2,p3``, ``workers`` subprocesses at a time."""
    chosen = [s for s in scenarios() if select is None or select(s)]
    with tempfile.TemporaryDirectory(prefix="boundary_probe_") as tmp:
        base = Path(tmp)
        template = make_template(base)
        with ThreadPoolExecutor(workers) as pool:
            return list(pool.map(lambda item: run_scenario(item[1], template, base, item[0]),
                                 enumerate(chosen)))


# ------------------------------------------------------------------ all together


def all_cases() -> list[Case]:
    from p2 import Q2_solution
    from p3 import Q3_solution

    cases = sampler_cases() + flip_cases()
    for cls, name, stereo in ((Q2_solution, "Q2_solution", False),
                              (Q3_solution, "Q3_solution", True)):
        cases += model_function_cases(cls, name, stereo)
        cases += model_matrix_cases(cls, name, stereo)
        cases += simulation_cases(cls, name, stereo)
        cases += ekf_cases(cls, name, stereo)
    cases += kf_cases() + run_filter_cases() + plot_cases()
    return cases


def run_cases() -> list[Case]:
    return [classify(case) for case in all_cases()]


def report(cases, runs, cli) -> str:
    lines = []
    counts = Counter(c.outcome for c in cases)
    lines.append(f"BAD AND BOUNDARY INPUTS: {len(cases)} tried "
                 f"({sum(c.expect == 'error' for c in cases)} invalid, "
                 f"{sum(c.expect == 'value' for c in cases)} valid, "
                 f"{sum(c.expect == 'either' for c in cases)} either)")
    lines.append("  " + ", ".join(f"{k}: {counts.get(k, 0)}" for k in CATEGORIES))
    for expect, what in (("error", "invalid"), ("value", "valid"), ("either", "either")):
        group = Counter(c.outcome for c in cases if c.expect == expect)
        lines.append(f"  {what}: " + ", ".join(f"{k}: {v}" for k, v in group.items()))
    either = Counter("a clear error" if c.detail.split(":")[0].endswith("Error") else "a result"
                     for c in cases if c.expect == "either" and c.outcome == GOOD)
    lines.append("  the 'either' inputs that are good gave " +
                 ", ".join(f"{k}: {v}" for k, v in either.items()))
    per = {}
    for c in cases:
        per.setdefault(c.function, Counter())[c.outcome] += 1
    width = max(len(f) for f in per)
    lines.append(f"  {'function':{width}s}  " + "  ".join(f"{k[:12]:>12s}" for k in CATEGORIES))
    for function, counter in per.items():
        lines.append(f"  {function:{width}s}  " +
                     "  ".join(f"{counter.get(k, 0):12d}" for k in CATEGORIES))
    hard = Counter(r.outcome for r in runs)
    lines.append(f"NUMERICALLY HARD RUNS: {len(runs)}: " +
                 ", ".join(f"{k}: {hard.get(k, 0)}" for k in HARD_CATEGORIES))
    cli_counts = Counter(s.outcome for s in cli)
    lines.append(f"CLI SCENARIOS: {len(cli)}: " +
                 ", ".join(f"{k}: {v}" for k, v in sorted(cli_counts.items())))
    lines.append("")
    lines.append("NOT GOOD (inputs):")
    for c in cases:
        if c.outcome != GOOD:
            lines.append(f"  [{c.outcome}] {c.function}: {c.label} -> {c.detail}")
    lines.append("EITHER (valid or refused, both good):")
    for c in cases:
        if c.expect == "either":
            lines.append(f"  [{c.outcome}] {c.function}: {c.label} -> {c.detail}")
    lines.append("HARD RUNS:")
    for r in runs:
        lines.append(f"  [{r.outcome}] {r.label} -> {r.detail}")
    lines.append("CLI:")
    for s in cli:
        lines.append(f"  [{s.outcome}] {s.label} -> {s.detail}")
    return "\n".join(lines)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="2,000-step long runs")
    args = parser.parse_args(argv)
    torch.set_num_threads(1)
    cases = run_cases()
    runs = [classify_run(r) for r in hard_runs(2_000 if args.quick else 10_000)]
    cli = run_scenarios()
    print(report(cases, runs, cli))
    return 0


if __name__ == "__main__":
    sys.exit(main())
