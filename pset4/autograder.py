"""``pset4 zip``: the code the course's autograder expects, at the top level of one archive."""

from __future__ import annotations

import zipfile
from pathlib import Path

from pset4.io import atomic_path
from pset4.paths import CODE_ROOT, OUTPUT_DIR

#: The modules the problems are graded through and the packages whose Python files go in
#: the archive: what the problems import (``common/``, the shared mathematics), none of
#: the tooling (``pset4/``) or of problem 4's renderer and detector (``ball/``), which the
#: problems import only inside their stage functions. ``plot_helper`` is what the
#: starter's scripts import the plot helpers from; of ``p1/`` the course grades
#: ``problems.py`` alone.
MODULES = ("p1/problems.py", "p2.py", "p3.py", "p4.py", "plot_helper.py")
PACKAGES = ("common",)


def autograder_files(root: Path = CODE_ROOT) -> list[str]:
    """Archive names (relative paths) of the autograder's files: code only, no data or caches."""
    names = [name for name in MODULES if (root / name).is_file()]
    for package in PACKAGES:
        names += sorted(p.relative_to(root).as_posix() for p in (root / package).glob("*.py"))
    return names


def build_zip(path: Path = OUTPUT_DIR / "autograder.zip", root: Path = CODE_ROOT) -> Path:
    """Write the autograder archive atomically (replacing an earlier one) and return its path."""
    names = autograder_files(root)
    missing = [m for m in MODULES if m not in names]
    if missing:
        raise FileNotFoundError(f"autograder zip: expected {', '.join(MODULES)}, missing {missing}")
    with atomic_path(path, force=True) as tmp:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as archive:
            for name in names:
                archive.write(root / name, name)
    return Path(path)

