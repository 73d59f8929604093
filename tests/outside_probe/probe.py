"""Outside probe of pset4: new user / adversary cases.

Run: python -m tests.outside_probe.probe [family...]

Every case is a small function returning (outcome, note). Scratch roots only: /tmp/probe_root_N.
"""

import json
import os
import shutil
import signal
import subprocess
import sys
import time
import zipfile
from collections import Counter

import numpy as np

REPO = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
BASE = os.environ.get("PROBE_BASE", "/tmp/probe_base")  # made once by `pset4 data`
TRAINED = os.environ.get("PROBE_TRAINED", "/tmp/probe_trained")  # BASE + `pset4 train --fast`
sys.path.insert(0, REPO)
sys.path.insert(0, os.path.join(REPO, "p1"))

CLEAR, OK, SACC, SWRONG, LOST, TB, ERRVALID = (
    "clear error",
    "correct",
    "silently accepted",
    "silently wrong",
    "data lost",
    "traceback",
    "error on valid input",
)
ORDER = [CLEAR, OK, SACC, SWRONG, LOST, TB, ERRVALID]
CASES = []
_n = [0]


def case(family):
    def deco(fn):
        CASES.append((family, fn))
        return fn

    return deco


def new_root(src=None, what=None):
    _n[0] += 1
    root = f"/tmp/probe_root_{os.getpid()}_{_n[0]}"
    subprocess.run(["rm", "-rf", root])
    os.makedirs(root)
    if src:
        if what is None:
            shutil.copytree(os.path.join(src, "data"), os.path.join(root, "data"), symlinks=True)
        else:
            os.makedirs(os.path.join(root, "data"))
            for w in what:
                s, d = os.path.join(src, "data", w), os.path.join(root, "data", w)
                (shutil.copytree if os.path.isdir(s) else shutil.copy2)(s, d)
    return root


def cli(root, *args, timeout=120, env=None, cwd="/tmp"):
    e = dict(os.environ)
    e["PSET4_ROOT"] = root
    e.setdefault("PSET4_THREADS", "1")
    e.update(env or {})
    try:
        p = subprocess.run(
            ["pset4", *args], capture_output=True, text=True, timeout=timeout, env=e, cwd=cwd
        )
        return p.returncode, p.stdout, p.stderr
    except subprocess.TimeoutExpired as t:
        return (
            None,
            (t.stdout or b"").decode() if isinstance(t.stdout, bytes) else (t.stdout or ""),
            (t.stderr or b"").decode() if isinstance(t.stderr, bytes) else (t.stderr or ""),
        )


def last(text):
    lines = [line for line in (text or "").strip().splitlines() if line.strip()]
    return lines[-1][:150] if lines else ""


def judge_bad_cli(res, accepted_is=SACC):
    """Invalid input to the CLI: a one-line error with status 2 is a clear error."""
    rc, out, err = res
    err = err or ""
    out = out or ""
    if rc is None:
        return accepted_is, "still running past the time limit (input taken)"
    if "Traceback" in err or "Traceback" in out:
        return TB, f"rc={rc} " + last(err + out)
    if rc == 2:
        lines = [line for line in (err or out).strip().splitlines() if line.strip()] or [
            "(rc=2, no message)"
        ]
        return (
            (CLEAR, lines[-1][:150])
            if len(lines) <= 2
            else (CLEAR, f"{len(lines)} lines: " + lines[-1][:120])
        )
    if rc == 0:
        return accepted_is, "rc=0 " + (out.strip().splitlines() or [""])[-1][:120]
    return TB, f"rc={rc} " + (err.strip().splitlines() or [""])[-1][:150]


def judge_good_cli(res, check=None):
    rc, out, err = res
    if rc == 0:
        if check:
            ok, note = check()
            return (OK if ok else SWRONG), note
        return OK, ""
    if rc is None:
        return ERRVALID, "timed out"
    return (
        TB if "Traceback" in (err or "") + (out or "") else ERRVALID
    ), f"rc={rc} {last((err or '') + (out or ''))}"


def api_bad(fn, words=()):
    """Invalid input to the API: ValueError/TypeError whose message names what was expected."""
    try:
        r = fn()
    except (ValueError, TypeError) as exc:
        msg = str(exc)
        if all(w.lower() in msg.lower() for w in words) and len(msg) > 10:
            return CLEAR, f"{type(exc).__name__}: {msg[:120]}"
        return TB, f"{type(exc).__name__} without the expected words {words}: {msg[:120]}"
    except Exception as exc:
        return TB, f"{type(exc).__name__}: {str(exc)[:120]}"
    return SACC, f"returned {type(r).__name__}"


def api_good(fn, check=None):
    try:
        r = fn()
    except Exception as exc:
        return ERRVALID, f"{type(exc).__name__}: {str(exc)[:120]}"
    if check is not None:
        try:
            ok = check(r)
        except Exception as exc:
            return SWRONG, f"check raised {type(exc).__name__}: {exc}"
        return (OK if ok else SWRONG), ""
    return OK, ""


def save_npy(path, arr, **kw):
    if os.path.lexists(path):
        os.unlink(path)
    np.save(path, arr, **kw)


class Pwn:
    """A pickle that leaves a marker file when loaded."""

    def __init__(self, marker):
        self.marker = marker

    def __reduce__(self):
        return (os.system, (f"touch {self.marker}",))


# ---------------------------------------------------------------- family 2: API misuse
def _mods():
    import problems
    import torch

    import p2
    import p3
    import p4
    import plot_helper

    return torch, p2, p3, p4, problems, plot_helper


def _img(B=1, C=3, H=4, W=8, dtype=None):
    import torch

    g = torch.Generator().manual_seed(0)
    return torch.rand(B, C, H, W, generator=g, dtype=dtype or torch.float32)


def _api(bad_or_good, fn, x=None):
    return lambda: bad_or_good(fn) if x is None else bad_or_good(fn, x)


def _sampler_ref(img, disp):
    """Independent reference: explicit loops, linear along x, zeros outside."""
    img = np.asarray(img, float)
    disp = np.asarray(disp, float)
    B = max(img.shape[0], disp.shape[0])
    C, H, W = img.shape[1:]
    out = np.zeros((B, C, H, W))
    for b in range(B):
        for c in range(C):
            for y in range(H):
                for x in range(W):
                    d = disp[min(b, disp.shape[0] - 1), min(c, disp.shape[1] - 1), y, x]
                    if not np.isfinite(d):
                        continue
                    s = x + d * W
                    x0 = int(np.floor(s))
                    a = s - x0
                    row = img[min(b, img.shape[0] - 1), c, y]
                    v0 = row[x0] if 0 <= x0 < W else 0.0
                    v1 = row[x0 + 1] if 0 <= x0 + 1 < W else 0.0
                    out[b, c, y, x] = (1 - a) * v0 + a * v1
    return out


def sampler_cases():
    import torch
    from problems import bilinear_sampler as bs
    from problems import generate_image_left as gl
    from problems import generate_image_right as gr

    img = _img()
    z = torch.zeros(1, 1, 4, 8)
    close = lambda ref: lambda r: np.allclose(r.detach().double().numpy(), ref, atol=1e-5)  # noqa: E731
    c = {}
    c["bs lists"] = lambda: api_bad(lambda: bs(img.tolist(), z.tolist()), ("img",))
    c["bs numpy arrays"] = lambda: api_bad(lambda: bs(img.numpy(), z.numpy()), ("img",))
    c["bs int img"] = lambda: api_bad(lambda: bs((img * 255).to(torch.uint8), z), ("img",))
    c["bs float64 img float32 disp"] = lambda: api_bad(lambda: bs(img.double(), z), ("disp",))
    c["bs disp python float"] = lambda: api_bad(lambda: bs(img, 0.1), ("disp",))
    c["bs disp 3-D (B,H,W)"] = lambda: api_bad(lambda: bs(img, torch.zeros(1, 4, 8)), ("disp",))
    c["bs disp 2 channels for C=3"] = lambda: api_bad(
        lambda: bs(img, torch.zeros(1, 2, 4, 8)), ("disp",)
    )
    c["bs disp transposed H/W"] = lambda: api_bad(
        lambda: bs(img, torch.zeros(1, 1, 8, 4)), ("disp",)
    )
    c["bs img 3-D CHW"] = lambda: api_bad(lambda: bs(img[0], z[0]), ("img",))
    c["bs batch 2 vs 3"] = lambda: api_bad(lambda: bs(_img(B=2), torch.zeros(3, 1, 4, 8)), ())
    c["bs swapped args (disp, img)"] = lambda: api_bad(lambda: bs(z, img), ())
    c["bs bool disp"] = lambda: api_bad(
        lambda: bs(img, torch.zeros(1, 1, 4, 8, dtype=torch.bool)), ("disp",)
    )
    c["bs complex img"] = lambda: api_bad(
        lambda: bs(img.to(torch.complex64), z.to(torch.complex64)), ("img",)
    )
    c["bs float16 both"] = lambda: api_good(
        lambda: bs(img.half(), torch.full((1, 1, 4, 8), 0.125).half()),
        lambda r: (
            r.dtype == torch.float16
            and np.allclose(
                r.float().numpy(),
                _sampler_ref(img.half().float(), np.full((1, 1, 4, 8), 0.125)),
                atol=2e-3,
            )
        ),
    )
    c["bs bfloat16 both"] = lambda: api_good(
        lambda: bs(img.bfloat16(), z.bfloat16()),
        lambda r: r.dtype == torch.bfloat16 and torch.equal(r, img.bfloat16()),
    )
    c["bs float64 both"] = lambda: api_good(
        lambda: bs(img.double(), z.double() + 0.3), close(_sampler_ref(img, z + 0.3))
    )
    c["bs zero disp exact"] = lambda: api_good(lambda: bs(img, z), lambda r: torch.equal(r, img))
    c["bs one pixel shift"] = lambda: api_good(
        lambda: bs(img, z + 1 / 8),
        lambda r: torch.equal(r[..., :-1], img[..., 1:]) and (r[..., -1] == 0).all(),
    )
    c["bs fractional shift vs ref"] = lambda: api_good(
        lambda: bs(img, z + 0.3), close(_sampler_ref(img, z + 0.3))
    )
    d_rand = torch.rand(2, 3, 4, 8, generator=torch.Generator().manual_seed(1)) - 0.5
    c["bs per-channel disp random"] = lambda: api_good(
        lambda: bs(_img(B=2), d_rand), close(_sampler_ref(_img(B=2), d_rand))
    )
    c["bs img batch1 broadcast to disp batch 2"] = lambda: api_good(
        lambda: bs(img, d_rand[:, :1]), close(_sampler_ref(img, d_rand[:, :1]))
    )
    c["bs negative disp"] = lambda: api_good(
        lambda: bs(img, z - 0.25), close(_sampler_ref(img, z - 0.25))
    )
    c["bs huge disp 1e30"] = lambda: api_good(lambda: bs(img, z + 1e30), lambda r: (r == 0).all())
    c["bs nan disp"] = lambda: api_good(lambda: bs(img, z + float("nan")), lambda r: (r == 0).all())
    c["bs -inf disp"] = lambda: api_good(
        lambda: bs(img, z - float("inf")), lambda r: (r == 0).all()
    )
    c["bs W=1"] = lambda: api_good(
        lambda: bs(_img(W=1), torch.zeros(1, 1, 4, 1)), lambda r: torch.equal(r, _img(W=1))
    )
    c["bs H=1 W=2 shift"] = lambda: api_good(
        lambda: bs(_img(H=1, W=2), torch.full((1, 1, 1, 2), 0.25)),
        close(_sampler_ref(_img(H=1, W=2), np.full((1, 1, 1, 2), 0.25))),
    )
    c["bs non-contiguous img"] = lambda: api_good(
        lambda: bs(_img(W=4, H=8).transpose(2, 3), z + 0.2),
        close(_sampler_ref(_img(W=4, H=8).transpose(2, 3), z + 0.2)),
    )
    c["bs channels_last"] = lambda: api_good(
        lambda: bs(img.to(memory_format=torch.channels_last), z + 0.2),
        close(_sampler_ref(img, z + 0.2)),
    )
    c["bs expanded disp (stride 0)"] = lambda: api_good(
        lambda: bs(img, torch.tensor(0.3).expand(1, 1, 4, 8)), close(_sampler_ref(img, z + 0.3))
    )

    def grad_check():
        i = img.double().requires_grad_()
        d = (z.double() + 0.33).requires_grad_()
        return torch.autograd.gradcheck(bs, (i, d), eps=1e-6, atol=1e-4)

    c["bs gradcheck img & disp"] = lambda: api_good(grad_check, lambda r: r)

    def inplace_output():
        i = img.clone()
        out = bs(i, z)
        out += 1.0
        return torch.equal(i, img)

    c["bs in-place on zero-disp output leaves img"] = lambda: api_good(inplace_output, lambda r: r)

    def inplace_grad():
        i = img.clone().requires_grad_()
        out = bs(i, z + 0.1)
        out.mul_(2)
        out.sum().backward()
        return i.grad is not None

    c["bs in-place op on output then backward"] = lambda: api_good(inplace_grad, lambda r: r)
    c["bs requires_grad disp only"] = lambda: api_good(
        lambda: bs(img, (z + 0.1).requires_grad_()).sum().backward() or True
    )
    c["bs empty batch"] = lambda: api_good(
        lambda: bs(_img(B=0), torch.zeros(0, 1, 4, 8)), lambda r: r.shape == (0, 3, 4, 8)
    )
    c["gl rebuilds left"] = lambda: api_good(
        lambda: gl(img, z + 1 / 8), lambda r: torch.equal(r[..., 1:], img[..., :-1])
    )
    c["gr rebuilds right"] = lambda: api_good(
        lambda: gr(img, z + 1 / 8), lambda r: torch.equal(r[..., :-1], img[..., 1:])
    )
    c["gl negative disp (doc: disp >= 0)"] = lambda: api_bad(lambda: gl(img, z - 0.1), ("disp",))
    c["gr negative disp (doc: disp >= 0)"] = lambda: api_bad(lambda: gr(img, z - 0.1), ("disp",))
    c["gl list disp"] = lambda: api_bad(lambda: gl(img, z.tolist()), ("disp",))
    c["gr int disp tensor"] = lambda: api_bad(
        lambda: gr(img, torch.zeros(1, 1, 4, 8, dtype=torch.int64)), ("disp",)
    )
    c["bs starter call ones_like*0.5"] = lambda: api_good(
        lambda: bs(img, torch.ones_like(img) * 0.5),
        close(_sampler_ref(img, np.ones((1, 3, 4, 8)) * 0.5)),
    )
    c["bs masked numpy"] = lambda: api_bad(lambda: bs(np.ma.masked_array(img.numpy()), z), ("img",))
    return c


def flip_cases():
    import torch
    from PIL import Image
    from problems import StereoRandomFlip as F

    L, R = _img()[0], _img(B=1)[0].flip(-1).contiguous() * 0.5
    c = {}
    c["flip p=1 mirrors and swaps"] = lambda: api_good(
        lambda: F(1)({"left_image": L, "right_image": R}),
        lambda d: (
            torch.equal(d["left_image"], R.flip(-1)) and torch.equal(d["right_image"], L.flip(-1))
        ),
    )

    def nomutate():
        datum = {"left_image": L, "right_image": R, "extra": 5}
        F(1)(datum)
        return datum["left_image"] is L and datum["right_image"] is R

    c["flip does not mutate datum"] = lambda: api_good(nomutate, lambda r: r)
    c["flip p=0 returns unchanged"] = lambda: api_good(
        lambda: F(0)({"left_image": L, "right_image": R}), lambda d: torch.equal(d["left_image"], L)
    )

    def seeded():
        out = []
        for _ in range(2):
            np.random.seed(7)  # noqa: NPY002 (the starter's global seed is what is probed)
            f = F()
            out.append(
                [
                    torch.equal(f({"left_image": L, "right_image": R})["left_image"], L)
                    for _ in range(20)
                ]
            )
        return out[0] == out[1] and 0 < sum(out[0]) < 20

    c["flip np.random.seed fixes pattern"] = lambda: api_good(seeded, lambda r: r)
    c["flip _flip static"] = lambda: api_good(
        lambda: F._flip(L, R),
        lambda t: torch.equal(t[0], R.flip(-1)) and torch.equal(t[1], L.flip(-1)),
    )
    c["flip transform attr"] = lambda: api_good(
        lambda: F().transform, lambda t: type(t).__name__ == "RandomHorizontalFlip" and t.p == 1
    )
    pl = Image.fromarray((np.random.RandomState(0).rand(4, 6, 3) * 255).astype(np.uint8))
    pr = Image.fromarray((np.random.RandomState(1).rand(4, 6, 3) * 255).astype(np.uint8))
    c["flip PIL pair"] = lambda: api_good(
        lambda: F(1)({"left_image": pl, "right_image": pr}),
        lambda d: np.array_equal(np.asarray(d["left_image"]), np.asarray(pr)[:, ::-1]),
    )
    c["flip batch BCHW"] = lambda: api_good(
        lambda: F(1)({"left_image": _img(B=2), "right_image": _img(B=2) * 0}),
        lambda d: torch.equal(d["right_image"], _img(B=2).flip(-1)),
    )
    c["flip probability 1.5"] = lambda: api_bad(lambda: F(1.5), ("probability",))
    c["flip probability '0.5'"] = lambda: api_bad(lambda: F("0.5"), ("probability",))
    c["flip probability nan"] = lambda: api_bad(lambda: F(float("nan")), ("probability",))
    c["flip probability True"] = lambda: api_bad(lambda: F(True), ("probability",))
    c["flip generator=42"] = lambda: api_bad(lambda: F(0.5, 42), ("generator",))
    c["flip missing right_image"] = lambda: api_bad(
        lambda: F(1)({"left_image": L}), ("right_image",)
    )
    c["flip datum a list"] = lambda: api_bad(lambda: F(1)([L, R]), ())
    c["flip datum a tuple p=0"] = lambda: api_bad(lambda: F(0)((L, R)), ())
    c["flip sizes differ"] = lambda: api_bad(
        lambda: F(1)({"left_image": L, "right_image": R[:, :, :4]}), ()
    )
    c["flip dtypes differ"] = lambda: api_bad(
        lambda: F(1)({"left_image": L, "right_image": R.double()}), ()
    )
    c["flip tensor + PIL mixed"] = lambda: api_bad(
        lambda: F(1)({"left_image": L, "right_image": pr}), ()
    )
    c["flip numpy images"] = lambda: api_bad(
        lambda: F(1)({"left_image": L.numpy(), "right_image": R.numpy()}), ()
    )
    c["flip numpy images p=0"] = lambda: api_bad(
        lambda: F(0)({"left_image": L.numpy(), "right_image": R.numpy()}), ()
    )
    c["flip only left_disparity"] = lambda: api_bad(
        lambda: F(1)({"left_image": L, "right_image": R, "left_disparity": L[:1]}), ("disparity",)
    )
    c["flip PIL modes differ"] = lambda: api_bad(
        lambda: F(1)({"left_image": pl, "right_image": pr.convert("L")}), ()
    )
    c["flip 2-D tensors HW"] = lambda: api_bad(
        lambda: F(1)({"left_image": L[0], "right_image": R[0]}), ()
    )

    def disp_follow():
        dl, dr = torch.rand(1, 4, 8), torch.rand(1, 4, 8)
        d = F(1)({"left_image": L, "right_image": R, "left_disparity": dl, "right_disparity": dr})
        return torch.equal(d["left_disparity"], dr.flip(-1)) and torch.equal(
            d["right_disparity"], dl.flip(-1)
        )

    c["flip disparities follow"] = lambda: api_good(disp_follow, lambda r: r)
    return c


def _ekf_ref(z, h, Hj, R, P0, mu0, A, Q):
    """Independent textbook EKF: predict, then update (no Joseph, plain inverse is fine here)."""
    mu, P = mu0.copy(), P0.copy()
    means, covs, pm, pc = [], [], [], []
    for zt in z:
        mu = A @ mu
        P = A @ P @ A.T + Q
        H = Hj(mu)
        S = H @ P @ H.T + R
        zh = h(mu)
        pm.append(zh)
        pc.append(S)
        if np.all(np.isfinite(zt)):
            K = P @ H.T @ np.linalg.inv(S)
            mu = mu + K @ (zt - zh)
            P = (np.eye(6) - K @ H) @ P
        means.append(mu)
        covs.append(P)
    return np.array(means), np.array(covs), np.array(pm), np.array(pc)


def _mono_h(x):
    return np.array([500 * x[0] / x[2] + 320, 500 * x[1] / x[2] + 240])


def _mono_H(x):
    px, py, pz = x[:3]
    return np.array(
        [[500 / pz, 0, -500 * px / pz**2, 0, 0, 0], [0, 500 / pz, -500 * py / pz**2, 0, 0, 0]]
    )


def _stereo_h(x):
    u, v = _mono_h(x)
    return np.array([u, v, 500 * 0.2 / x[2]])


def _stereo_H(x):
    H = np.zeros((3, 6))
    H[:2] = _mono_H(x)
    H[2, 2] = -100 / x[2] ** 2
    return H


A_ = np.block([[np.eye(3), 0.1 * np.eye(3)], [np.zeros((3, 3)), 0.8 * np.eye(3)]])
Q_ = np.diag([0, 0, 0, 0.05, 0.05, 0.05])
P0_ = np.diag([0.01, 0.01, 0.01, 0, 0, 0])
MU0 = np.array([0.5, 0, 5, 0, 0, 0])


def filter_cases():
    _, p2, p3, p4, _, _ = _mods()
    Q2, Q3, Q4 = p2.Q2_solution, p3.Q3_solution, p4.Q4_solution
    np.random.seed(402)  # noqa: NPY002 (the starter's global seed is what is probed)
    s2, z2 = Q2().simulation()
    z2 = z2[1:]
    np.random.seed(315)  # noqa: NPY002 (the starter's global seed is what is probed)
    s3, z3 = Q3().simulation()
    z3 = z3[1:]
    ref2 = _ekf_ref(z2, _mono_h, _mono_H, 5 * np.eye(2), P0_, MU0, A_, Q_)
    R3 = np.array([[5, 0, 5], [0, 5, 0], [5, 0, 10.0]])
    ref3 = _ekf_ref(z3, _stereo_h, _stereo_H, R3, P0_, MU0, A_, Q_)
    same = lambda ref: (  # noqa: E731
        lambda out: all(
            np.allclose(np.asarray(a, float), b, rtol=1e-7, atol=1e-8) for a, b in zip(out, ref)
        )
    )
    c = {}
    c["Q2 EKF vs textbook EKF"] = lambda: api_good(lambda: Q2().EKF(z2), same(ref2))
    c["Q3 EKF vs textbook EKF"] = lambda: api_good(lambda: Q3().EKF(z3), same(ref3))
    c["Q2 EKF list of lists"] = lambda: api_good(lambda: Q2().EKF(z2.tolist()), same(ref2))
    c["Q2 EKF float32"] = lambda: api_good(
        lambda: Q2().EKF(z2.astype(np.float32)), lambda out: np.allclose(out[0], ref2[0], atol=1e-3)
    )
    c["Q2 EKF int measurements"] = lambda: api_good(
        lambda: Q2().EKF(np.round(z2).astype(int)),
        same(_ekf_ref(np.round(z2), _mono_h, _mono_H, 5 * np.eye(2), P0_, MU0, A_, Q_)),
    )
    c["Q2 EKF transposed (2, 99)"] = lambda: api_bad(lambda: Q2().EKF(z2.T), ("(2",))
    c["Q2 EKF stereo (99, 3)"] = lambda: api_bad(lambda: Q2().EKF(z3), ("3",))
    c["Q3 EKF mono (99, 2)"] = lambda: api_bad(lambda: Q3().EKF(z2), ("2",))
    c["Q2 EKF 1-D (2,)"] = lambda: api_bad(lambda: Q2().EKF(z2[0]), ())
    c["Q2 EKF flat (198,)"] = lambda: api_bad(lambda: Q2().EKF(z2.ravel()), ())
    c["Q2 EKF inf row"] = lambda: api_bad(
        lambda: Q2().EKF(np.vstack([z2[:5], [[np.inf, 1]], z2[6:]])), ()
    )
    c["Q2 EKF half-NaN row"] = lambda: api_bad(
        lambda: Q2().EKF(np.vstack([z2[:5], [[np.nan, 240]], z2[6:]])), ()
    )
    zn = z2.copy()
    zn[10:20] = np.nan
    c["Q2 EKF NaN rows = missing"] = lambda: api_good(
        lambda: Q2().EKF(zn), same(_ekf_ref(zn, _mono_h, _mono_H, 5 * np.eye(2), P0_, MU0, A_, Q_))
    )
    c["Q2 EKF all NaN"] = lambda: api_good(
        lambda: Q2().EKF(np.full((5, 2), np.nan)), lambda o: np.allclose(o[0][:, 2], 5)
    )
    c["Q2 EKF N=0"] = lambda: api_good(
        lambda: Q2().EKF(np.zeros((0, 2))),
        lambda o: o[0].shape == (0, 6) and o[3].shape == (0, 2, 2),
    )
    c["Q2 EKF string array"] = lambda: api_bad(lambda: Q2().EKF(z2.astype(str)), ())
    c["Q2 EKF object array"] = lambda: api_bad(lambda: Q2().EKF(z2.astype(object)), ())
    c["Q2 EKF complex"] = lambda: api_bad(lambda: Q2().EKF(z2.astype(complex)), ())
    zm = np.ma.masked_array(z2, mask=np.zeros_like(z2, bool))
    zm.mask[10:20] = True

    def masked():
        out = Q2().EKF(zm)
        return out

    ref_masked = _ekf_ref(zn, _mono_h, _mono_H, 5 * np.eye(2), P0_, MU0, A_, Q_)
    c["Q2 EKF masked array (rows 10-19 masked)"] = lambda: (lambda r: r if r[0] != OK else r)(
        api_good(masked, same(ref_masked))
    )
    c["Q2 EKF sigma_0 handout"] = lambda: api_good(
        lambda: Q2().EKF(z2, sigma_0=p2.HANDOUT_INITIAL_COV),
        same(
            _ekf_ref(z2, _mono_h, _mono_H, 5 * np.eye(2), np.diag([0.1] * 3 + [0] * 3), MU0, A_, Q_)
        ),
    )
    c["Q2 EKF sigma_0 (3,3)"] = lambda: api_bad(
        lambda: Q2().EKF(z2, sigma_0=np.eye(3)), ("sigma_0",)
    )
    c["Q2 EKF sigma_0 negative"] = lambda: api_bad(
        lambda: Q2().EKF(z2, sigma_0=-np.eye(6)), ("sigma_0",)
    )
    c["Q2 EKF sigma_0 asymmetric"] = lambda: api_bad(
        lambda: Q2().EKF(z2, sigma_0=np.eye(6) + np.triu(np.ones((6, 6)), 1)), ("sigma_0",)
    )
    c["Q2 EKF sigma_0 NaN"] = lambda: api_bad(
        lambda: Q2().EKF(z2, sigma_0=np.full((6, 6), np.nan)), ("sigma_0",)
    )
    c["Q2 EKF sigma_0 scalar 0.1"] = lambda: api_bad(
        lambda: Q2().EKF(z2, sigma_0=0.1), ("sigma_0",)
    )
    c["Q2 EKF args swapped (sigma, obs)"] = lambda: api_bad(
        lambda: Q2().EKF(p2.HANDOUT_INITIAL_COV, z2), ()
    )

    def batch():
        out = Q2().EKF(np.stack([z2, zn]))
        return all(
            np.allclose(out[k][0], ref2[k]) and np.allclose(out[k][1], ref_masked[k])
            for k in range(4)
        )

    c["Q2 EKF batch (2, 99, 2)"] = lambda: api_good(batch, lambda r: r)

    def inplace_outputs():
        q = Q2()
        a = q.EKF(z2)
        a[0][:] = 0
        a[1][:] = 0
        b = q.EKF(z2)
        return np.allclose(b[0], ref2[0])

    c["Q2 EKF outputs modified in place then rerun"] = lambda: api_good(
        inplace_outputs, lambda r: r
    )

    def obs_not_modified():
        z = z2.copy()
        Q2().EKF(z)
        return np.array_equal(z, z2)

    c["Q2 EKF leaves input unchanged"] = lambda: api_good(obs_not_modified, lambda r: r)
    c["Q2 observation list"] = lambda: api_good(
        lambda: Q2.observation([1, 2, 5, 0, 0, 0]), lambda r: np.allclose(r, [420, 440])
    )
    c["Q2 observation z=0"] = lambda: api_bad(
        lambda: Q2.observation(np.array([1, 2, 0, 0, 0, 0.0])), ()
    )
    c["Q2 observation z<0 (behind)"] = lambda: api_bad(
        lambda: Q2.observation(np.array([1, 2, -5, 0, 0, 0.0])), ()
    )
    c["Q2 observation (3,)"] = lambda: api_bad(
        lambda: Q2.observation(np.array([1, 2, 5.0])), ("6",)
    )
    c["Q2 observation (6,1)"] = lambda: api_bad(lambda: Q2.observation(np.ones((6, 1))), ("6",))
    c["Q2 jacobian vs finite diff"] = lambda: api_good(
        lambda: Q2.observation_state_jacobian(np.array([0.3, -0.2, 4, 1, 2, 3])),
        lambda J: np.allclose(J, _mono_H(np.array([0.3, -0.2, 4, 1, 2, 3]))),
    )
    c["Q3 jacobian vs analytic"] = lambda: api_good(
        lambda: Q3.observation_state_jacobian(np.array([0.3, -0.2, 4, 1, 2, 3])),
        lambda J: np.allclose(J, _stereo_H(np.array([0.3, -0.2, 4, 1, 2, 3]))),
    )
    c["Q3 observation disparity fb/z"] = lambda: api_good(
        lambda: Q3.observation(np.array([0, 0, 2.0, 0, 0, 0])),
        lambda r: np.allclose(r, [320, 240, 50]),
    )
    c["Q3 R matrix"] = lambda: api_good(
        lambda: Q3.observation_noise_covariance(), lambda r: np.allclose(r, R3)
    )
    c["Q2 seed 402 reproduces Q2E"] = lambda: api_good(
        lambda: np.load(os.path.join(BASE, "data/Q2E_measurement.npy")),
        lambda r: np.array_equal(r, z2),
    )
    c["Q2 simulation T=0"] = lambda: api_bad(lambda: Q2().simulation(0), ("T",))
    c["Q2 simulation T=-3"] = lambda: api_bad(lambda: Q2().simulation(-3), ("T",))
    c["Q2 simulation T=2.5"] = lambda: api_bad(lambda: Q2().simulation(2.5), ("T",))
    c["Q2 simulation T='100'"] = lambda: api_bad(lambda: Q2().simulation("100"), ("T",))
    c["Q2 simulation T=True"] = lambda: api_bad(lambda: Q2().simulation(True), ("T",))
    c["Q2 simulation T=np.int64(5)"] = lambda: api_good(
        lambda: Q2().simulation(np.int64(5)), lambda r: r[0].shape == (5, 6)
    )
    c["Q2 simulation T=1"] = lambda: api_good(
        lambda: Q2().simulation(1), lambda r: r[0].shape == (1, 6) and np.allclose(r[0][0], MU0)
    )
    c["Q2(rng='abc')"] = lambda: api_bad(lambda: Q2("abc"), ("rng",))
    c["Q2(rng=-1)"] = lambda: api_bad(lambda: Q2(-1).simulation(3), ())
    c["Q2(rng=Generator) reproducible"] = lambda: api_good(
        lambda: (
            Q2(np.random.default_rng(3)).simulation(5),
            Q2(np.random.default_rng(3)).simulation(5),
        ),
        lambda r: np.array_equal(r[0][1], r[1][1]),
    )

    q4 = Q4()
    Rq = q4.observation_noise_covariance()

    def kf_ref(z, mu0, P0):
        H = np.hstack([np.eye(3), np.zeros((3, 3))])
        mu, P = mu0.astype(float), P0.astype(float)
        ms, Ps, pm, pc = [mu], [P], [], []
        for zt in z:
            mu = A_ @ mu
            P = A_ @ P @ A_.T + Q_
            S = H @ P @ H.T + Rq
            pm.append(H @ mu)
            pc.append(S)
            if np.all(np.isfinite(zt)):
                K = P @ H.T @ np.linalg.inv(S)
                mu = mu + K @ (zt - H @ mu)
                P = (np.eye(6) - K @ H) @ P
            ms.append(mu)
            Ps.append(P)
        return np.array(ms), np.array(Ps), np.array(pm), np.array(pc)

    gt = np.load(os.path.join(BASE, "data/Q4B_data/Q4B_positions_gt.npy"))
    z4 = gt[1:101] + np.random.RandomState(0).normal(0, 0.05, (100, 3))
    mu0 = np.r_[gt[0], 0, 0, 0]
    S0 = np.diag([0.01] * 3 + [0.1] * 3)
    r4 = kf_ref(z4, mu0, S0)
    c["Q4 KF vs textbook KF"] = lambda: api_good(lambda: q4.KF(z4, mu0, S0, False), same(r4))
    c["Q4 KF mu_0 list"] = lambda: api_good(lambda: q4.KF(z4, mu0.tolist(), S0, False), same(r4))
    c["Q4 KF remove_outliers=0"] = lambda: api_good(lambda: q4.KF(z4, mu0, S0, 0), same(r4))
    c["Q4 KF remove_outliers=np.False_"] = lambda: api_good(
        lambda: q4.KF(z4, mu0, S0, np.False_), same(r4)
    )
    z4o = z4.copy()
    z4o[50] += 30
    c["Q4 KF remove_outliers='False' (string)"] = lambda: api_bad(
        lambda: q4.KF(z4o, mu0, S0, "False"), ("remove_outliers",)
    )
    c["Q4 KF remove_outliers=None"] = lambda: api_bad(
        lambda: q4.KF(z4o, mu0, S0, None), ("remove_outliers",)
    )

    def outlier():
        out = q4.KF(z4o, mu0, S0, True)
        return out

    c["Q4 KF rejects 30 m outlier"] = lambda: api_good(
        outlier, lambda o: np.linalg.norm(o[0][51, :3] - r4[0][51, :3]) < 0.2
    )
    c["Q4 KF mu_0 (3,)"] = lambda: api_bad(lambda: q4.KF(z4, mu0[:3], S0, False), ("mu_0",))
    c["Q4 KF sigma_0 (3,3)"] = lambda: api_bad(
        lambda: q4.KF(z4, mu0, np.eye(3), False), ("sigma_0",)
    )
    c["Q4 KF sigma_0 negative-definite"] = lambda: api_bad(
        lambda: q4.KF(z4, mu0, -S0, False), ("sigma_0",)
    )
    c["Q4 KF mu_0 NaN"] = lambda: api_bad(lambda: q4.KF(z4, mu0 * np.nan, S0, False), ("mu_0",))
    c["Q4 KF obs (N,2)"] = lambda: api_bad(lambda: q4.KF(z4[:, :2], mu0, S0, False), ("3",))
    c["Q4 KF obs transposed (3,100)"] = lambda: api_bad(lambda: q4.KF(z4.T, mu0, S0, False), ())
    c["Q4 KF batch (2,N,3)"] = lambda: api_bad(
        lambda: q4.KF(np.stack([z4, z4]), mu0, S0, False), ()
    )
    c["Q4 KF args swapped (mu_0, obs)"] = lambda: api_bad(lambda: q4.KF(mu0, z4, S0, False), ())
    c["Q4 KF missing remove_outliers"] = lambda: api_bad(
        lambda: q4.KF(z4, mu0, S0), ("remove_outliers",)
    )

    def torch_obs():
        import torch

        return q4.KF(torch.from_numpy(z4), mu0, S0, False)

    c["Q4 KF torch tensor observations"] = lambda: (
        lambda r: (
            (OK, "")
            if r[0] == OK
            else ((CLEAR, r[1]) if r[0] == ERRVALID and ("observ" in r[1]) else r)
        )
    )(api_good(torch_obs, same(r4)))

    def torch_float32_grad():
        import torch

        return q4.KF(torch.from_numpy(z4).float().requires_grad_(), mu0, S0, False)

    c["Q4 KF float32 requires_grad tensor"] = lambda: (
        lambda r: (
            (OK, "")
            if r[0] == OK
            else ((CLEAR, r[1]) if r[0] == ERRVALID and ("observ" in r[1]) else r)
        )
    )(api_good(torch_float32_grad, lambda o: np.allclose(o[0], r4[0], atol=1e-4)))
    z4n = z4.copy()
    z4n[20:30] = np.nan
    c["Q4 KF NaN rows"] = lambda: api_good(
        lambda: q4.KF(z4n, mu0, S0, True), same(kf_ref(z4n, mu0, S0))
    )
    c["Q4 KF float16 obs"] = lambda: api_good(
        lambda: q4.KF(z4.astype(np.float16), mu0, S0, False),
        lambda o: np.allclose(o[0], r4[0], atol=1e-2),
    )
    c["Q4 KF huge obs 1e200"] = lambda: api_bad(lambda: q4.KF(z4 * 0 + 1e200, mu0, S0, False), ())
    c["Q4 system matrix"] = lambda: api_good(
        lambda: q4.system_matrix(), lambda A: np.allclose(A, A_)
    )
    c["Q4 jacobian H=[I|0]"] = lambda: api_good(
        lambda: q4.observation_state_jacobian(mu0),
        lambda H: np.allclose(H, np.hstack([np.eye(3), np.zeros((3, 3))])),
    )
    return c


def draw_cases():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from plot_helper import draw_2d, draw_3d

    fig = plt.figure()
    ax = fig.add_subplot(121)
    ax3 = fig.add_subplot(122, projection="3d")
    c = {}

    def width():
        e = draw_2d(ax, np.eye(2), np.zeros(2))
        w = getattr(e, "width", None)
        return w

    c["draw_2d 95% width for I"] = lambda: api_good(
        width, lambda w: w is None or abs(w - 2 * np.sqrt(5.991)) < 1e-2
    )
    c["draw_2d lists"] = lambda: api_good(lambda: draw_2d(ax, [[1, 0], [0, 2]], [0, 0]))
    c["draw_2d 3-D axes"] = lambda: api_bad(lambda: draw_2d(ax3, np.eye(2), np.zeros(2)), ("ax",))
    c["draw_3d 2-D axes"] = lambda: api_bad(lambda: draw_3d(ax, np.eye(3), np.zeros(3)), ("ax",))
    c["draw_2d args swapped (mean, cov)"] = lambda: api_bad(
        lambda: draw_2d(ax, np.zeros(2), np.eye(2)), ()
    )
    c["draw_2d non-PSD cov"] = lambda: api_bad(
        lambda: draw_2d(ax, np.array([[1, 0], [0, -1.0]]), np.zeros(2)), ("covariance",)
    )
    c["draw_2d NaN cov"] = lambda: api_bad(
        lambda: draw_2d(ax, np.full((2, 2), np.nan), np.zeros(2)), ("covariance",)
    )
    c["draw_2d asym cov"] = lambda: api_bad(
        lambda: draw_2d(ax, np.array([[1, 0.5], [-0.5, 1.0]]), np.zeros(2)), ("covariance",)
    )
    c["draw_2d mean (3,)"] = lambda: api_bad(lambda: draw_2d(ax, np.eye(2), np.zeros(3)), ("mean",))
    c["draw_2d zero cov"] = lambda: api_good(lambda: draw_2d(ax, np.zeros((2, 2)), np.zeros(2)))
    c["draw_2d float32"] = lambda: api_good(
        lambda: draw_2d(ax, np.eye(2, dtype=np.float32), np.zeros(2, np.float32))
    )
    c["draw_2d no ax (None)"] = lambda: api_bad(
        lambda: draw_2d(None, np.eye(2), np.zeros(2)), ("ax",)
    )
    c["draw_3d ok"] = lambda: api_good(lambda: draw_3d(ax3, np.diag([1, 2, 3.0]), np.zeros(3)))
    c["draw_3d cov (2,2)"] = lambda: api_bad(
        lambda: draw_3d(ax3, np.eye(2), np.zeros(3)), ("covariance",)
    )
    c["draw_3d big 1e6 cov"] = lambda: api_good(lambda: draw_3d(ax3, np.eye(3) * 1e6, np.zeros(3)))
    return c


# ---------------------------------------------------------------- family 1: files in data/
P23 = ["Q2E_state.npy", "Q2E_measurement.npy", "Q3D_state.npy", "Q3D_measurement.npy"]


def p2_file_case(
    name, mutate, valid=False, check=None, cmd=("figures", "--only", "p2,p3", "--fast")
):
    def run():
        root = new_root(BASE, P23)
        d = os.path.join(root, "data")
        mutate(d)
        res = cli(root, *cmd, timeout=150)
        if valid:
            return judge_good_cli(res, (lambda: check(d)) if check else None)
        out = judge_bad_cli(res)
        if out[0] == SACC and check is not None:
            ok, note = check(d)
            if not ok:
                return SWRONG, note
        return out

    run.__name__ = name
    return run


def orig(d, f):
    return np.load(os.path.join(BASE, "data", f))


def file_cases():
    c = {}
    T = lambda f, a: lambda d: save_npy(os.path.join(d, f), a)  # noqa: E731
    s, m = orig(None, "Q2E_state.npy"), orig(None, "Q2E_measurement.npy")
    c["Q2E_measurement transposed (2,99)"] = p2_file_case("t", T("Q2E_measurement.npy", m.T))
    c["Q2E_state transposed (6,99)"] = p2_file_case("t", T("Q2E_state.npy", s.T))
    c["Q2E_measurement (99,3)"] = p2_file_case("t", T("Q2E_measurement.npy", np.c_[m, m[:, :1]]))
    c["Q2E_measurement int64"] = p2_file_case(
        "t", T("Q2E_measurement.npy", m.astype(np.int64)), valid=True
    )
    c["Q2E_measurement float32"] = p2_file_case(
        "t", T("Q2E_measurement.npy", m.astype(np.float32)), valid=True
    )
    c["Q2E_measurement complex"] = p2_file_case("t", T("Q2E_measurement.npy", m.astype(complex)))
    c["Q2E_measurement strings"] = p2_file_case("t", T("Q2E_measurement.npy", m.astype(str)))
    c["Q2E_measurement inf"] = p2_file_case(
        "t", T("Q2E_measurement.npy", np.where(np.arange(99)[:, None] == 5, np.inf, m))
    )
    c["Q2E_state all NaN"] = p2_file_case("t", T("Q2E_state.npy", s * np.nan))
    c["Q2E_measurement NaN rows (missing)"] = p2_file_case(
        "t",
        T("Q2E_measurement.npy", np.where(np.arange(99)[:, None] % 10 == 3, np.nan, m)),
        valid=True,
    )
    c["Q2E_state (50,6) vs meas (99,2)"] = p2_file_case("t", T("Q2E_state.npy", s[:50]))
    c["Q2E_measurement (0,2)"] = p2_file_case("t", T("Q2E_measurement.npy", m[:0]))
    c["Q2E_measurement 3-D (1,99,2)"] = p2_file_case("t", T("Q2E_measurement.npy", m[None]))
    c["Q2E_measurement scalar"] = p2_file_case("t", T("Q2E_measurement.npy", np.float64(3)))
    c["Q2E_measurement Fortran order"] = p2_file_case(
        "t", T("Q2E_measurement.npy", np.asfortranarray(m)), valid=True
    )
    c["Q2E_measurement big-endian"] = p2_file_case(
        "t", T("Q2E_measurement.npy", m.astype(">f8")), valid=True
    )
    c["Q2E_measurement structured dtype"] = p2_file_case(
        "t", T("Q2E_measurement.npy", np.zeros(99, [("u", float), ("v", float)]))
    )
    marker = "/tmp/probe_pwned_npy"

    def obj(d):
        if os.path.exists(marker):
            os.unlink(marker)
        a = np.empty((99, 2), object)
        a[:] = 1.0
        a[0, 0] = Pwn(marker)
        save_npy(os.path.join(d, "Q2E_measurement.npy"), a, allow_pickle=True)

    def pwn_check(d):
        return (not os.path.exists(marker)), (
            "pickle in .npy EXECUTED" if os.path.exists(marker) else ""
        )

    def obj_case():
        r = p2_file_case("t", obj, check=pwn_check)()
        if os.path.exists(marker):
            return SWRONG, "pickle in Q2E_measurement.npy executed code (marker file made)"
        return r

    c["Q2E_measurement object/pickle .npy"] = obj_case

    def npz_as_npy(d):
        p = os.path.join(d, "Q2E_measurement.npy")
        os.unlink(p)
        with open(p, "wb") as f:
            np.savez(f, m=m)

    c["Q2E_measurement is an .npz"] = p2_file_case("t", npz_as_npy)

    def trunc(d):
        p = os.path.join(d, "Q2E_measurement.npy")
        b = open(p, "rb").read()
        os.unlink(p)
        open(p, "wb").write(b[: len(b) // 2])

    c["Q2E_measurement truncated"] = p2_file_case("t", trunc)

    def trunc_hdr(d):
        p = os.path.join(d, "Q2E_state.npy")
        b = open(p, "rb").read()
        os.unlink(p)
        open(p, "wb").write(b[:40])

    c["Q2E_state truncated header"] = p2_file_case("t", trunc_hdr)

    def empty(d):
        p = os.path.join(d, "Q3D_measurement.npy")
        os.unlink(p)
        open(p, "wb").close()

    c["Q3D_measurement empty file"] = p2_file_case("t", empty)

    def garbage(d):
        p = os.path.join(d, "Q3D_state.npy")
        os.unlink(p)
        open(p, "w").write("hello,world\n1,2\n")

    c["Q3D_state is text/CSV"] = p2_file_case("t", garbage)

    def folder(d):
        p = os.path.join(d, "Q2E_state.npy")
        os.unlink(p)
        os.makedirs(p)

    c["Q2E_state.npy is a folder"] = p2_file_case("t", folder)

    def dangling(d):
        p = os.path.join(d, "Q2E_state.npy")
        os.unlink(p)
        os.symlink("/tmp/probe_no_such_file.npy", p)

    c["Q2E_state dangling symlink"] = p2_file_case("t", dangling)

    def good_link(d):
        p = os.path.join(d, "Q2E_state.npy")
        os.unlink(p)
        os.symlink(os.path.join(BASE, "data/Q2E_state.npy"), p)

    c["Q2E_state symlink to a good file"] = p2_file_case(
        "t",
        good_link,
        valid=True,
        check=lambda d: (os.path.islink(os.path.join(d, "Q2E_state.npy")), "symlink replaced"),
    )

    def old(d):
        for f in P23:
            os.utime(os.path.join(d, f), (946684800, 946684800))

    c["files dated 2000"] = p2_file_case(
        "t",
        old,
        valid=True,
        check=lambda d: (
            np.array_equal(np.load(os.path.join(d, "Q2E_measurement.npy")), m),
            "file changed",
        ),
    )

    def extra(d):
        open(os.path.join(d, "notes.txt"), "w").write("mine")
        np.save(os.path.join(d, "Q2E_state_old.npy"), s[:3])
        os.makedirs(os.path.join(d, "junk_dir"))

    c["extra files in data/"] = p2_file_case(
        "t",
        extra,
        valid=True,
        check=lambda d: (
            open(os.path.join(d, "notes.txt")).read() == "mine"
            and os.path.exists(os.path.join(d, "Q2E_state_old.npy")),
            "extra file lost",
        ),
    )

    def missing(d):
        os.unlink(os.path.join(d, "Q2E_measurement.npy"))

    def missing_run():
        root = new_root(BASE, P23)
        missing(os.path.join(root, "data"))
        rc, out, err = cli(root, "figures", "--only", "p2", "--fast", timeout=150)
        if rc == 2 and "Traceback" not in err and len(err.strip().splitlines()) <= 2:
            return CLEAR, err.strip()[:150]
        if rc == 0:
            f = os.path.join(root, "data/Q2E_measurement.npy")
            return (
                (OK, "regenerated")
                if os.path.exists(f) and np.array_equal(np.load(f), m)
                else (SWRONG, "ran without the file")
            )
        return judge_bad_cli((rc, out, err))

    c["Q2E_measurement missing"] = missing_run
    c["Q2E_measurement from another seed (valid)"] = p2_file_case(
        "t", T("Q2E_measurement.npy", m + 1.0), valid=True
    )

    def edit_kept(d):
        save_npy(os.path.join(d, "Q2E_measurement.npy"), m + 1.0)

    c["pset4 data keeps an edited Q2E file"] = p2_file_case(
        "t",
        edit_kept,
        valid=True,
        cmd=("data", "--only", "p2"),
        check=lambda d: (
            np.array_equal(np.load(os.path.join(d, "Q2E_measurement.npy")), m + 1.0),
            "user's file overwritten",
        ),
    )

    def data_on_bad(d):
        save_npy(os.path.join(d, "Q2E_measurement.npy"), m.T)

    c["pset4 data on transposed Q2E file"] = p2_file_case(
        "t",
        data_on_bad,
        cmd=("data", "--only", "p2"),
        check=lambda d: (
            np.load(os.path.join(d, "Q2E_measurement.npy")).shape == (2, 99),
            "user's file overwritten",
        ),
    )

    def data_force_backup():
        root = new_root(BASE, P23)
        p = os.path.join(root, "data/Q2E_measurement.npy")
        save_npy(p, m + 1.0)
        res = cli(root, "data", "--only", "p2", "--force", timeout=150)
        if res[0] != 0:
            return judge_good_cli(res)
        return OK, "--force regenerates (the user asked)"

    c["pset4 data --force on edited file"] = data_force_backup
    return c


def p4_cases():
    """Problem-4 files, judged by `pset4 train --fast`: a run that reaches training took
    the input."""
    from PIL import Image

    c = {}

    def p4case(mutate, valid=False, cmd=("train", "--fast", "--only", "p4"), timeout=45, src=None):
        def run():
            root = new_root(src or BASE)
            d = os.path.join(root, "data")
            mutate(d)
            res = cli(root, *cmd, timeout=timeout)
            rc, out, err = res
            reached = "training the ball detector" in out or "training the ball detector" in err
            if valid:
                if rc is None and reached:
                    return OK, "reached training"
                return judge_good_cli(res)
            if rc is None and reached:
                return SACC, "reached training"
            r = judge_bad_cli(res)
            subprocess.run(["rm", "-rf", root])
            return r

        return run

    tr = lambda d, i=5: os.path.join(d, f"Q4A_data/training_set/img_{i:03d}_train.png")  # noqa: E731

    def img_mode(mode, size=(640, 480), bits=None):
        def m(d):
            p = tr(d)
            im = Image.open(p).convert("RGB")
            if size != im.size:
                im = im.resize(size)
            if mode == "I;16":
                a = np.asarray(im.convert("L")).astype(np.uint16) * 257
                os.unlink(p)
                Image.fromarray(a).save(p)
                return
            im = im.convert(mode)
            os.unlink(p)
            im.save(p, format="PNG")

        return m

    c["Q4A png mode L (grey)"] = p4case(img_mode("L"))
    c["Q4A png mode RGBA (matplotlib's)"] = p4case(img_mode("RGBA"), valid=True)
    c["Q4A png mode P (palette)"] = p4case(img_mode("P"), valid=True)
    c["Q4A png mode 1 (bilevel)"] = p4case(img_mode("1"))
    c["Q4A png 16-bit grey"] = p4case(img_mode("I;16"))
    c["Q4A png 320x240"] = p4case(img_mode("RGB", (320, 240)))
    c["Q4A png 480x640 (transposed)"] = p4case(img_mode("RGB", (480, 640)))

    def jpeg(d):
        p = tr(d)
        im = Image.open(p).convert("RGB")
        os.unlink(p)
        im.save(p, format="JPEG")

    c["Q4A JPEG renamed .png"] = p4case(jpeg)

    def trunc(d):
        p = tr(d)
        b = open(p, "rb").read()
        os.unlink(p)
        open(p, "wb").write(b[: len(b) // 3])

    c["Q4A truncated png"] = p4case(trunc)

    def empty(d):
        p = tr(d)
        os.unlink(p)
        open(p, "wb").close()

    c["Q4A empty png"] = p4case(empty)

    def missing(d):
        os.unlink(tr(d, 500))

    c["Q4A img_500 missing"] = p4case(missing)

    def folder(d):
        p = tr(d, 7)
        os.unlink(p)
        os.makedirs(p)

    c["Q4A img_007 is a folder"] = p4case(folder)

    def extra(d):
        shutil.copy(tr(d, 1), tr(d, 1000))

    c["Q4A extra img_1000_train.png"] = p4case(extra)

    def extra_other(d):
        open(os.path.join(d, "Q4A_data/training_set/.DS_Store"), "wb").write(b"\0\1")
        open(os.path.join(d, "Q4A_data/training_set/README.txt"), "w").write("x")

    c["Q4A .DS_Store and README in folder"] = p4case(extra_other, valid=True)
    pos = lambda d: os.path.join(d, "Q4A_data/training_set/Q4A_positions_train.npy")  # noqa: E731
    c["Q4A positions (1000,2)"] = p4case(lambda d: save_npy(pos(d), np.load(pos(d))[:, :2]))
    c["Q4A positions transposed (3,1000)"] = p4case(lambda d: save_npy(pos(d), np.load(pos(d)).T))
    c["Q4A positions (999,3)"] = p4case(lambda d: save_npy(pos(d), np.load(pos(d))[:999]))
    c["Q4A positions NaN row"] = p4case(
        lambda d: save_npy(pos(d), np.where(np.arange(1000)[:, None] == 3, np.nan, np.load(pos(d))))
    )
    c["Q4A positions z<0 row"] = p4case(
        lambda d: save_npy(pos(d), np.load(pos(d)) * np.array([1, 1, -1]))
    )
    c["Q4A positions float32"] = p4case(
        lambda d: save_npy(pos(d), np.load(pos(d)).astype(np.float32)), valid=True
    )
    c["Q4A positions missing"] = p4case(lambda d: os.unlink(pos(d)))

    def old_layout(d):
        shutil.move(pos(d), os.path.join(d, "Q4A_data/Q4A_positions_train.npy"))

    c["Q4A positions one level up (old layout)"] = p4case(old_layout, valid=True)
    bpos = lambda d: os.path.join(d, "Q4B_data/Q4B_positions_gt.npy")  # noqa: E731
    c["Q4B positions (1000,2)"] = p4case(lambda d: save_npy(bpos(d), np.load(bpos(d))[:, :2]))

    def b_rgba_all(d):
        p = os.path.join(d, "Q4B_data/img_010.png")
        im = Image.open(p).convert("RGBA")
        os.unlink(p)
        im.save(p)

    c["Q4B one RGBA frame"] = p4case(b_rgba_all, valid=True)

    def b_trunc(d):
        p = os.path.join(d, "Q4B_data/img_999.png")
        b = open(p, "rb").read()
        os.unlink(p)
        open(p, "wb").write(b[:100])

    c["Q4B truncated last frame"] = p4case(b_trunc)

    def d_missing(d):
        os.unlink(os.path.join(d, "Q4D_data/img_300.png"))

    c["Q4D frame 300 missing"] = p4case(d_missing)

    def train_set_symlink(d):
        t = os.path.join(d, "Q4A_data/testing_set")
        real = t + "_real"
        shutil.move(t, real)
        os.symlink(real, t)

    c["Q4A testing_set a symlinked folder"] = p4case(train_set_symlink, valid=True)

    # predictions files, judged by `pset4 figures --only p4`
    pred = lambda d: os.path.join(d, "Q4B_predictions.npy")  # noqa: E731

    def figs(mutate, valid=False, check=None):
        return p4case(
            mutate, valid, cmd=("figures", "--only", "p4", "--fast"), timeout=150, src=TRAINED
        )

    c["Q4B_predictions (1000,2)"] = figs(lambda d: save_npy(pred(d), np.load(pred(d))[:, :2]))
    c["Q4B_predictions (999,3)"] = figs(lambda d: save_npy(pred(d), np.load(pred(d))[:999]))
    c["Q4B_predictions transposed"] = figs(lambda d: save_npy(pred(d), np.load(pred(d)).T))
    c["Q4B_predictions all inf"] = figs(lambda d: save_npy(pred(d), np.load(pred(d)) * np.inf))
    mk = "/tmp/probe_pwned_pred"

    def pred_pickle(d):
        if os.path.exists(mk):
            os.unlink(mk)
        a = np.empty((1000, 3), object)
        a[:] = 0.0
        a[0, 0] = Pwn(mk)
        save_npy(pred(d), a, allow_pickle=True)

    def pred_pickle_case():
        r = figs(pred_pickle)()
        return (SWRONG, "pickle in Q4B_predictions.npy executed code") if os.path.exists(mk) else r

    c["Q4B_predictions object pickle"] = pred_pickle_case

    def course_preds(d):
        # the course's own detections: float64, no visibility file, not written by train
        gt = np.load(os.path.join(d, "Q4B_data/Q4B_positions_gt.npy"))
        save_npy(pred(d), gt + np.random.RandomState(1).normal(0, 0.1, gt.shape))
        gd = np.load(os.path.join(d, "Q4D_data/Q4D_positions_gt.npy"))
        save_npy(
            os.path.join(d, "Q4D_predictions.npy"),
            gd + np.random.RandomState(2).normal(0, 0.1, gd.shape),
        )
        for f in ("Q4B_visible.npy", "Q4D_visible.npy"):
            if os.path.exists(os.path.join(d, f)):
                os.unlink(os.path.join(d, f))

    c["course's own predictions (float64, no visible)"] = figs(course_preds, valid=True)

    def course_preds_kept():
        root = new_root(TRAINED)
        d = os.path.join(root, "data")
        course_preds(d)
        before = np.load(pred(d))
        res = cli(root, "train", "--fast", "--only", "p4", timeout=400)
        if res[0] != 0:
            return judge_good_cli(res)
        after = np.load(pred(d))
        return (
            (OK, "kept")
            if np.array_equal(before, after)
            else (LOST, "pset4 train overwrote the course's Q4B_predictions.npy")
        )

    c["pset4 train keeps course predictions"] = course_preds_kept
    return c


# ---------------------------------------------------------------- family 3: faults
def all_loadable(root):
    """Every .npy/.json/.pt/.zip/.pdf under root loads (no partial file left)."""
    bad = []
    for dp, _, fs in os.walk(root):
        for f in fs:
            p = os.path.join(dp, f)
            try:
                if f.endswith(".npy"):
                    np.load(p)
                elif f.endswith(".json"):
                    json.load(open(p))
                elif f.endswith(".zip"):
                    zipfile.ZipFile(p).testzip()
                elif f.endswith(".pdf"):
                    assert open(p, "rb").read().rstrip().endswith(b"%%EOF")
                elif f.endswith(".pt"):
                    import torch

                    torch.load(p, weights_only=True, map_location="cpu")
            except Exception as exc:
                bad.append(f"{p}: {type(exc).__name__}")
    return bad


def popen(root, *args, env=None):
    e = dict(os.environ)
    e["PSET4_ROOT"] = root
    e["PSET4_THREADS"] = "1"
    e.update(env or {})
    return subprocess.Popen(
        ["pset4", *args],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
        env=e,
        cwd="/tmp",
    )


def kill_case(args, delay, sig, rerun=None, src="p23", rerun_timeout=300):
    def run():
        root = new_root(BASE, P23) if src == "p23" else new_root(src)
        if src == "figs":
            pass
        p = popen(root, *args)
        time.sleep(delay)
        finished = p.poll() is not None
        p.send_signal(sig)
        try:
            out, err = p.communicate(timeout=60)
        except subprocess.TimeoutExpired:
            p.kill()
            out, err = p.communicate()
        tb = "Traceback" in err
        partial = all_loadable(root)
        res = cli(root, *(rerun or args), timeout=rerun_timeout)
        after = all_loadable(root)
        if res[0] != 0:
            return (
                TB if "Traceback" in res[2] else ERRVALID
            ), f"rerun failed rc={res[0]}: {(res[2].strip().splitlines() or [''])[-1][:120]}"
        if after:
            return SWRONG, f"corrupt after rerun: {after[:2]}"
        if partial:
            return SWRONG, f"partial file after kill: {partial[:2]}"
        if tb and sig == signal.SIGINT:
            return TB, f"Ctrl-C printed a traceback: {err.strip().splitlines()[-1][:100]}"
        return OK, ("(had finished)" if finished else "") + f" kill rc={p.returncode}"

    return run


def fault_cases():
    c = {}
    for dl in (0.5, 1.5, 3.0):
        c[f"kill -9 data --force at {dl}s"] = kill_case(
            ("data", "--only", "p2,p3", "--force"), dl, signal.SIGKILL, ("data", "--only", "p2,p3")
        )
    c["Ctrl-C data --force at 1.5s"] = kill_case(
        ("data", "--only", "p2,p3", "--force"), 1.5, signal.SIGINT, ("data", "--only", "p2,p3")
    )
    for dl in (4, 12):
        c[f"kill -9 figures p2 at {dl}s"] = kill_case(
            ("figures", "--only", "p2", "--fast"), dl, signal.SIGKILL
        )
    c["Ctrl-C figures p2 at 8s"] = kill_case(
        ("figures", "--only", "p2", "--fast"), 8, signal.SIGINT
    )
    c["kill -9 train at 25s"] = kill_case(
        ("train", "--fast", "--only", "p4"),
        25,
        signal.SIGKILL,
        ("figures", "--only", "p3", "--fast"),
        src=TRAINED,
    )
    c["Ctrl-C train at 25s"] = kill_case(
        ("train", "--fast", "--only", "p4"),
        25,
        signal.SIGINT,
        ("figures", "--only", "p3", "--fast"),
        src=TRAINED,
    )
    c["kill -9 zip at 0.7s"] = kill_case(("zip",), 0.7, signal.SIGKILL)
    c["Ctrl-C zip at 0.7s"] = kill_case(("zip",), 0.7, signal.SIGINT)

    def report_kill(sig):
        def run():
            root = new_root(BASE, P23)
            cli(root, "figures", "--only", "p2,p3", "--fast", timeout=300)
            p = popen(root, "report")
            time.sleep(1.0)
            p.send_signal(sig)
            out, err = p.communicate(timeout=60)
            part = all_loadable(root)
            res = cli(root, "report", timeout=300)
            if part:
                return SWRONG, f"partial after kill: {part[:2]}"
            if res[0] not in (0, 2):
                return TB, f"rerun rc={res[0]} {(res[2].strip().splitlines() or [''])[-1][:120]}"
            if "Traceback" in err and sig == signal.SIGINT:
                return TB, "Ctrl-C printed a traceback"
            return OK, f"rerun rc={res[0]} {(res[2].strip().splitlines() or [''])[-1][:80]}"

        return run

    c["kill -9 report at 1s"] = report_kill(signal.SIGKILL)
    c["Ctrl-C report at 1s"] = report_kill(signal.SIGINT)

    def tmpfs(size):
        mnt = f"/tmp/probe_tmpfs_{os.getpid()}_{_n[0] + 1}"
        _n[0] += 1
        os.makedirs(mnt, exist_ok=True)
        subprocess.run(["umount", mnt], capture_output=True)
        subprocess.run(["mount", "-t", "tmpfs", "-o", f"size={size}", "tmpfs", mnt], check=True)
        return mnt

    def full_disk_data():
        mnt = tmpfs("2m")
        try:
            res = cli(mnt, "data", "--only", "p4", timeout=200)
            r = judge_bad_cli(res, accepted_is=SWRONG)
            left = [f for dp, _, fs in os.walk(mnt) for f in fs if "tmp" in f or f.startswith(".")]
            if r[0] == CLEAR and left:
                return SWRONG, f"temporary files left: {left[:3]}"
            return r
        finally:
            subprocess.run(["umount", mnt])

    c["full disk (2 MiB tmpfs) pset4 data p4"] = full_disk_data

    def full_disk_figures():
        mnt = tmpfs("3m")
        try:
            shutil.copytree(
                os.path.join(BASE, "data"),
                os.path.join(mnt, "data"),
                ignore=lambda d, fs: [f for f in fs if f.startswith("Q4")],
            )
            with open(os.path.join(mnt, "filler"), "wb") as f:
                try:
                    f.write(b"\0" * (3 << 20))
                except OSError:
                    pass
            res = cli(mnt, "figures", "--only", "p2", "--fast", timeout=200)
            return judge_bad_cli(res, accepted_is=SWRONG)
        finally:
            subprocess.run(["umount", mnt])

    c["full disk pset4 figures"] = full_disk_figures

    def readonly_root():
        mnt = tmpfs("8m")
        try:
            shutil.copytree(
                os.path.join(BASE, "data"),
                os.path.join(mnt, "data"),
                ignore=lambda d, fs: [f for f in fs if f.startswith("Q4")],
            )
            subprocess.run(["mount", "-o", "remount,ro", mnt], check=True)
            return judge_bad_cli(cli(mnt, "figures", "--only", "p2", "--fast", timeout=200))
        finally:
            subprocess.run(["umount", mnt])

    c["read-only root, pset4 figures"] = readonly_root

    def readonly_data_dir():
        root = new_root()
        d = os.path.join(root, "data")
        os.makedirs(d)
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs", d], check=True)
        try:
            return judge_bad_cli(cli(root, "data", "--only", "p2", timeout=100))
        finally:
            subprocess.run(["umount", d])

    c["read-only data/, pset4 data"] = readonly_data_dir

    def outputs_file():
        root = new_root(BASE, P23)
        open(os.path.join(root, "outputs"), "w").write("mine")
        r = judge_bad_cli(cli(root, "figures", "--only", "p2", "--fast", timeout=200))
        if open(os.path.join(root, "outputs")).read() != "mine":
            return LOST, "outputs file replaced"
        return r

    c["outputs is a file"] = outputs_file

    def outputs_ro():
        root = new_root(BASE, P23)
        o = os.path.join(root, "outputs")
        os.makedirs(o)
        subprocess.run(["mount", "-t", "tmpfs", "-o", "size=1m,ro", "tmpfs", o], check=True)
        try:
            return judge_bad_cli(cli(root, "figures", "--only", "p2", "--fast", timeout=200))
        finally:
            subprocess.run(["umount", o])

    c["outputs/ read-only mount"] = outputs_ro

    def root_is_file():
        p = "/tmp/probe_root_isfile"
        open(p, "w").write("x")
        return judge_bad_cli(cli(p, "data", "--only", "p2", timeout=60))

    c["PSET4_ROOT is a file"] = root_is_file

    def two_at_once(args):
        def run():
            root = new_root(BASE, P23)
            a, b = popen(root, *args), popen(root, *args)
            ra, rb = a.communicate(timeout=300), b.communicate(timeout=300)
            bad = all_loadable(root)
            codes = (a.returncode, b.returncode)
            if bad:
                return SWRONG, f"corrupt: {bad[:2]} rc={codes}"
            if any("Traceback" in r[1] for r in (ra, rb)):
                return TB, f"rc={codes}"
            if all(cd in (0, 2) for cd in codes):
                m = np.load(os.path.join(root, "data/Q2E_measurement.npy"))
                if not np.array_equal(m, np.load(os.path.join(BASE, "data/Q2E_measurement.npy"))):
                    return SWRONG, "data differ"
                return OK, f"rc={codes}"
            return TB, f"rc={codes} {rb[1][-150:]}"

        return run

    c["two pset4 data --force at once"] = two_at_once(("data", "--only", "p2,p3", "--force"))
    c["two pset4 figures at once"] = two_at_once(("figures", "--only", "p2", "--fast"))
    c["two pset4 zip at once"] = two_at_once(("zip",))
    return c


# ---------------------------------------------------------------- family 4: security
def security_cases():
    c = {}

    def env_case(env, args=("data", "--only", "p2"), valid=False):
        def run():
            root = new_root(BASE, P23)
            res = cli(root, *args, env=env, timeout=120)
            return judge_good_cli(res) if valid else judge_bad_cli(res)

        return run

    for k, v in [
        ("PSET4_THREADS", "0"),
        ("PSET4_THREADS", "-2"),
        ("PSET4_THREADS", "abc"),
        ("PSET4_THREADS", "1.5"),
        ("PSET4_THREADS", "99999999999999999999"),
        ("PSET4_FAST", "maybe"),
        ("PSET4_FAST", "2"),
        ("PSET4_THREADS", "$(touch /tmp/probe_pwned_env)"),
    ]:
        c[f"env {k}={v!r}"] = env_case({k: v})
    c["env PSET4_FAST='' (as unset)"] = env_case({"PSET4_FAST": ""}, valid=True)
    c["env PSET4_FAST=YES"] = env_case({"PSET4_FAST": "YES"}, valid=True)
    c["env PSET4_THREADS=' 2 '"] = env_case({"PSET4_THREADS": " 2 "}, valid=True)

    def root_env(value, expect_dir, forbid=()):
        def run():
            for f in forbid + (expect_dir,):
                subprocess.run(["rm", "-rf", f])
            res = cli(value, "data", "--only", "p2", timeout=120, cwd="/tmp/probe_cwd")
            for f in forbid:
                if os.path.exists(f):
                    return SWRONG, f"wrote {f}"
            if expect_dir is None:
                return judge_bad_cli(res)
            if res[0] == 0 and os.path.exists(os.path.join(expect_dir, "data/Q2E_state.npy")):
                return OK, expect_dir
            return judge_good_cli(res)

        return run

    os.makedirs("/tmp/probe_cwd", exist_ok=True)
    c["PSET4_ROOT='~/probe_tilde_root' (expanded)"] = root_env(
        "~/probe_tilde_root", os.path.expanduser("~/probe_tilde_root")
    )
    c["PSET4_ROOT with .. resolves"] = root_env(
        "/tmp/probe_root_x/../probe_dotdot", "/tmp/probe_dotdot"
    )
    c["PSET4_ROOT='$HOME/probe_var' literal"] = root_env(
        "$HOME/probe_var",
        "/tmp/probe_cwd/$HOME/probe_var",
        forbid=(os.path.expanduser("~/probe_var"),),
    )
    c["PSET4_ROOT relative 'rel_root'"] = root_env("rel_root", "/tmp/probe_cwd/rel_root")

    def empty_root():
        res = cli("", "data", "--only", "p2", timeout=120, cwd="/tmp/probe_cwd")
        return (OK, "empty = unset") if res[0] == 0 else judge_bad_cli(res)

    c["PSET4_ROOT=''"] = empty_root

    def symlink_out():
        root = new_root(BASE, P23)
        outside = "/tmp/probe_outside"
        subprocess.run(["rm", "-rf", outside])
        os.makedirs(outside)
        tgt = os.path.join(outside, "mine.npy")
        np.save(tgt, np.arange(5.0))
        link = os.path.join(root, "data/Q2E_measurement.npy")
        os.unlink(link)
        os.symlink(tgt, link)
        res = cli(root, "data", "--only", "p2", "--force", timeout=120)
        if not np.array_equal(np.load(tgt), np.arange(5.0)):
            return LOST, "wrote through a symlink out of the root (outside file overwritten)"
        return (
            (OK, "outside file intact")
            if res[0] in (0, 2) and "Traceback" not in res[2]
            else judge_bad_cli(res)
        )

    c["data file symlinked out of root + --force"] = symlink_out

    def symlink_out_figures():
        root = new_root(BASE, P23)
        outside = "/tmp/probe_outside2"
        subprocess.run(["rm", "-rf", outside])
        os.makedirs(outside)
        open(os.path.join(outside, "metrics.json"), "w").write('{"mine": 1}')
        os.makedirs(os.path.join(root, "outputs"))
        os.symlink(
            os.path.join(outside, "metrics.json"), os.path.join(root, "outputs/metrics.json")
        )
        res = cli(root, "figures", "--only", "p2", "--fast", timeout=200)
        if open(os.path.join(outside, "metrics.json")).read() != '{"mine": 1}':
            return LOST, "metrics.json written through symlink out of root"
        return judge_bad_cli(res)  # a foreign metrics.json: refusing it clearly is right

    c["outputs/metrics.json symlinked out of root"] = symlink_out_figures

    def planted_ckpt(cmd):
        def run():
            import torch

            mk = "/tmp/probe_pwned_ckpt"
            if os.path.exists(mk):
                os.unlink(mk)
            root = new_root(TRAINED)
            ck = os.path.join(root, "data/Q4_detector_fast.pt")
            os.unlink(ck)
            torch.save({"state": Pwn(mk)}, ck)
            res = cli(root, *cmd, timeout=300)
            if os.path.exists(mk):
                return SWRONG, "planted pickle in Q4_detector_fast.pt executed code"
            rc, out, err = res
            if rc in (0, 2) and "Traceback" not in err + out:
                return (CLEAR if rc == 2 else OK), f"rc={rc} no code ran: " + last(err + out)
            return judge_bad_cli(res)

        return run

    c["pickle planted in checkpoint, figures p4"] = planted_ckpt(
        ("figures", "--only", "p4", "--fast")
    )
    c["pickle planted in checkpoint, train p4"] = planted_ckpt(("train", "--fast", "--only", "p4"))

    def planted_noise_json():
        root = new_root(TRAINED)
        p = os.path.join(root, "data/Q4_observation_noise.json")
        open(p, "w").write(
            '{"R": "__import__(\\"os\\").system(\\"touch /tmp/probe_pwned_json\\")"}'
        )
        res = cli(root, "figures", "--only", "p4", "--fast", timeout=200)
        if os.path.exists("/tmp/probe_pwned_json"):
            return SWRONG, "json evaluated"
        return judge_bad_cli(res)

    c["Q4_observation_noise.json with code string"] = planted_noise_json

    def metrics_bad_json():
        root = new_root(BASE, P23)
        os.makedirs(os.path.join(root, "outputs"))
        open(os.path.join(root, "outputs/metrics.json"), "w").write("{not json")
        return judge_bad_cli(cli(root, "report", timeout=200))

    c["report with corrupt metrics.json"] = metrics_bad_json

    def report_nothing():
        root = new_root(BASE, P23)
        return judge_bad_cli(cli(root, "report", timeout=200))

    c["report before figures"] = report_nothing

    def zip_case():
        repo = "/tmp/probe_repo"
        subprocess.run(["rm", "-rf", repo])
        shutil.copytree(
            REPO,
            repo,
            symlinks=True,
            ignore=shutil.ignore_patterns("data", "outputs", ".git", "outside_probe"),
        )
        open(os.path.join(repo, "common/untracked_extra.py"), "w").write("X = 1\n")
        open(os.path.join(repo, "common/.hidden_secret"), "w").write("secret\n")
        os.symlink("/etc/passwd", os.path.join(repo, "common/link_passwd.py"))
        os.makedirs(os.path.join(repo, "common/__pycache__"), exist_ok=True)
        open(os.path.join(repo, "common/__pycache__/junk.cpython-311.pyc"), "wb").write(b"\0")
        open(os.path.join(repo, "common/notes.swp"), "w").write("vim\n")
        root = new_root()
        e = dict(os.environ)
        e["PSET4_ROOT"] = root
        e["PYTHONPATH"] = repo
        p = subprocess.run(
            [sys.executable, "-m", "pset4", "zip"],
            cwd=repo,
            env=e,
            capture_output=True,
            text=True,
            timeout=120,
        )
        if p.returncode != 0:
            return judge_good_cli((p.returncode, p.stdout, p.stderr))
        names = zipfile.ZipFile(os.path.join(root, "outputs/autograder.zip")).namelist()
        bad = [
            n
            for n in names
            if any(k in n for k in ("untracked", "hidden", "passwd", "pycache", ".pyc", ".swp"))
        ]
        if any("passwd" in n or "hidden" in n for n in bad):
            return SWRONG, f"archive holds {bad}"
        if bad:
            return SACC, f"archive holds untracked/junk files {bad}"
        return OK, f"{len(names)} entries"

    c["zip: untracked, hidden, symlinked, pyc files"] = zip_case

    def zip_contents():
        root = new_root()
        res = cli(root, "zip", timeout=120)
        if res[0] != 0:
            return judge_good_cli(res)
        names = zipfile.ZipFile(os.path.join(root, "outputs/autograder.zip")).namelist()
        need = {"p1/problems.py", "p2.py", "p3.py", "p4.py", "plot_helper.py"}
        extra = [n for n in names if not (n in need or n.startswith("common/"))]
        if not need <= set(names):
            return SWRONG, f"missing {need - set(names)}"
        if extra:
            return SACC, f"extra entries {extra[:5]}"
        return OK, f"{len(names)} entries"

    c["zip archive contents"] = zip_contents

    def zip_keeps_user_zip():
        root = new_root()
        os.makedirs(os.path.join(root, "outputs"))
        open(os.path.join(root, "outputs/autograder.zip"), "w").write("my own file")
        res = cli(root, "zip", timeout=120)
        return (OK, "derived file rewritten (documented)") if res[0] == 0 else judge_good_cli(res)

    c["zip over an existing outputs/autograder.zip"] = zip_keeps_user_zip

    def unknown_cmd():
        return judge_bad_cli(cli(new_root(), "figurs", timeout=30))

    c["CLI typo subcommand"] = unknown_cmd
    c["CLI --only p9"] = lambda: judge_bad_cli(cli(new_root(), "data", "--only", "p9", timeout=30))
    c["CLI --only ''"] = lambda: judge_bad_cli(cli(new_root(), "data", "--only", "", timeout=30))
    c["CLI --only 'p2,,p3'"] = lambda: judge_bad_cli(
        cli(new_root(), "data", "--only", "p2,,p3", timeout=30)
    )
    c["CLI zip --only p2"] = lambda: judge_bad_cli(
        cli(new_root(), "zip", "--only", "p2", timeout=30)
    )
    return c


FAMILIES = {
    "api": [sampler_cases, flip_cases, filter_cases, draw_cases],
    "files": [file_cases, p4_cases],
    "faults": [fault_cases],
    "security": [security_cases],
}


def main(argv):
    fams = argv or list(FAMILIES)
    os.environ.setdefault("PSET4_ROOT", TRAINED)
    rows = []
    for fam in fams:
        for maker in FAMILIES[fam]:
            try:
                cases = maker()
            except Exception as exc:
                rows.append((fam, maker.__name__, TB, f"setup failed: {exc!r}"))
                continue
            for name, fn in cases.items():
                t = time.time()
                try:
                    outcome, note = fn()
                except Exception as exc:
                    outcome, note = "probe error", f"{type(exc).__name__}: {exc}"[:200]
                rows.append((fam, name, outcome, note))
                print(
                    f"[{fam}] {name:55s} {outcome:18s} {time.time() - t:6.1f}s  {note}", flush=True
                )
    cnt = Counter(r[2] for r in rows)
    print("\n" + " | ".join(["tried"] + ORDER + ["probe error"]))
    print(" | ".join([str(len(rows))] + [str(cnt.get(k, 0)) for k in ORDER + ["probe error"]]))
    print("\nNot clear error / correct:")
    for r in rows:
        if r[2] not in (CLEAR, OK):
            print(f"  [{r[0]}] {r[1]}: {r[2]} -- {r[3]}")
    json.dump(rows, open(f"/tmp/probe_results_{'_'.join(fams)}.json", "w"), indent=1)


if __name__ == "__main__":
    main(sys.argv[1:])
