"""Reading problem 4's observation-noise file, data/Q4_observation_noise.json.

``pset4 train`` writes it (``ball.noise.save_noise``); ``p4.Q4_solution`` reads its R and
NIS gate here, also in the autograder's archive, which holds ``common/`` but neither
``ball/`` nor ``pset4/``: numpy and json only.

The file is one JSON object. Every field it may hold is checked when it is read:

- ``R_diagonal_m2`` (required): 3 variances in ``R_RANGE`` (1e-12 to 1e4 m²);
- ``gate`` (optional): an object whose ``nis`` is an NIS threshold in [1, 1e9] and whose
  other entries are finite numbers (``ball.evaluation.calibrate_gate``'s record);
- ``model``, ``note`` (optional): strings (the checkpoint's file name, a remark);
- ``predictions_sha256`` (optional): an object mapping a trajectory name to the sha256
  (64 lower-case hex digits) of the predictions file ``pset4 train`` wrote;
- ``baseline_test_mse`` (optional): a finite number >= 0, m²;
- any other field: a plain JSON value (string, number, true/false or null).
"""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np

#: The command that writes the file afresh.
REWRITE = "pset4 train --force"
_SHA256 = re.compile(r"[0-9a-f]{64}")
#: The largest noise file read (``pset4 train`` writes about 1 kB).
MAX_BYTES = 1_000_000
#: Plausible variances of a detector's residuals (m²): from a micrometre to 100 m.
R_RANGE = (1e-12, 1e4)
#: The largest plausible NIS gate (a gate above it rejects nothing).
MAX_GATE = 1e9


class NoiseFileError(ValueError):
    """The noise file exists but cannot be used: ``message`` about ``path``, one line."""

    def __init__(self, message: str, path):
        self.message, self.path = message, Path(path)
        super().__init__(f"{self.path}: {message} (run `{REWRITE}`)")


def _is_number(value) -> bool:
    """A finite JSON number (a bool is not one)."""
    return (isinstance(value, (int, float)) and not isinstance(value, bool)
            and math.isfinite(value))


def _shown(value) -> str:
    text = repr(value)
    return text if len(text) <= 60 else text[:57] + "..."


def _field_problem(key: str, value) -> str | None:
    """What is wrong with ``value`` as field ``key`` of the file ("key: expected ..., got
    ..."), or None."""
    def wrong(what: str, name: str = key, got=value) -> str:
        return f"{name}: expected {what}, got {_shown(got)}"

    if key == "R_diagonal_m2":
        low, high = R_RANGE
        ok = (isinstance(value, list) and len(value) == 3
              and all(_is_number(v) and low <= v <= high for v in value))
        return None if ok else wrong(f"3 variances in [{low:g}, {high:g}] m²")
    if key == "gate":
        if not isinstance(value, dict):
            return wrong("an object holding the NIS threshold 'nis'")
        nis = value.get("nis")
        if not (_is_number(nis) and 1 <= nis <= MAX_GATE):
            return wrong(f"an NIS threshold in [1, {MAX_GATE:g}]", "gate.nis", nis)
        bad = next((k for k, v in value.items() if not _is_number(v)), None)
        return None if bad is None else wrong("a finite number", f"gate.{bad}", value[bad])
    if key in ("model", "note"):
        return None if isinstance(value, str) else wrong("a string")
    if key == "predictions_sha256":
        ok = isinstance(value, dict) and all(
            isinstance(v, str) and _SHA256.fullmatch(v) for v in value.values())
        return None if ok else wrong("an object of sha256 digests (64 hex digits each)")
    if key == "baseline_test_mse":
        return None if _is_number(value) and value >= 0 else wrong("a finite MSE >= 0 (m²)")
    plain = value is None or isinstance(value, (str, bool)) or _is_number(value)
    return None if plain else wrong("a string, a finite number, true/false or null")


def parse_noise(text: str, path) -> dict:
    """The checked contents of the file's ``text`` (``path`` is named in errors).

    Returns ``{"R": (3, 3) diagonal m², "gate": NIS threshold or None, "gate_info": the
    stored gate object or None, "model": checkpoint name ("" when absent), "raw": the
    whole object}``. Raises ``NoiseFileError`` naming the first bad field.
    """
    try:
        value = json.loads(text)
    except (ValueError, RecursionError) as error:  # also too deep a nesting, too long a number
        reason = " ".join(str(error).split())[:120]
        raise NoiseFileError(f"not a readable JSON file ({reason})", path) from None
    if not isinstance(value, dict):
        raise NoiseFileError(f"expected a JSON object, got {type(value).__name__}", path)
    if "R_diagonal_m2" not in value:
        raise NoiseFileError("R_diagonal_m2: missing (3 variances, m²)", path)
    for key, field in value.items():
        problem = _field_problem(key, field)
        if problem is not None:
            raise NoiseFileError(problem, path)
    gate = value.get("gate")
    return {"R": np.diag(np.asarray(value["R_diagonal_m2"], dtype=float)),
            "gate": None if gate is None else float(gate["nis"]), "gate_info": gate,
            "model": value.get("model", ""), "raw": value}


_PARSED: dict = {}


def read_noise_file(path) -> dict | None:
    """``parse_noise`` of the file at ``path``; None when (and only when) there is no file.

    The parse is kept per content (the bytes themselves are the key), so a rewritten
    file is always read again. A file that cannot be read or decoded, or holds a bad
    field, is a ``NoiseFileError``. ``R`` is a fresh copy each call.
    """
    path = Path(path)
    if not path.exists():
        return None
    if not path.is_file():  # a pipe would block the read forever, /dev/zero never end it
        raise NoiseFileError("expected a regular JSON file, got a folder, pipe or device", path)
    if path.stat().st_size > MAX_BYTES:
        raise NoiseFileError(f"expected a small JSON file (at most {MAX_BYTES} bytes), got "
                             f"{path.stat().st_size} bytes", path)
    try:
        data = path.read_bytes()
    except FileNotFoundError:
        return None
    except OSError as error:
        raise NoiseFileError(f"cannot be read ({error.strerror or error})", path) from None
    key = (str(path.resolve()), data)
    if key not in _PARSED:
        try:
            text = data.decode("utf-8")
        except UnicodeDecodeError as error:
            raise NoiseFileError(f"not a readable JSON file ({error})", path) from None
        _PARSED.clear()
        _PARSED[key] = parse_noise(text, path)
    parsed = _PARSED[key]
    return {**parsed, "R": parsed["R"].copy()}
