"""``pset4 zip``: the code the course's autograder expects, at the top level of one archive.

Beside the code goes what the graded code reads to give the report's numbers:
``data/Q4_observation_noise.json``, problem 4's R and gate (``common.observation_noise``),
when the data folder has one. Unpacked beside the data files, the archive reproduces
the report.
"""

from __future__ import annotations

import ast
import zipfile
from pathlib import Path

from common.noise_file import NoiseFileError, parse_noise
from common.observation_noise import NOISE_FILE
from pset4 import paths
from pset4.atomic import atomic_path
from pset4.errors import BadInputError, MissingInputError
from pset4.paths import CODE_ROOT

#: The modules the problems are graded through. ``plot_helper`` is what the starter's
#: scripts import the plot helpers from; of ``p1/`` the course grades ``problems.py`` alone.
MODULES = ("p1/problems.py", "p2.py", "p3.py", "p4.py", "plot_helper.py")
#: The packages of the shared mathematics whose modules go in when the archive's code imports
#: them: ``common/``. None of the tooling (``pset4/``) or of problem 4's renderer and
#: detector (``ball/``) or of the stages (``stages/``): the graded files import none of them.
PACKAGES = ("common",)


def _imported_modules(source: str, package: str | None) -> set[str]:
    """Dotted names that the Python ``source`` imports anywhere (also inside functions);
    ``from a import b`` gives ``a`` and ``a.b`` (b may be a module). ``package``: the
    source's own package, for relative imports."""
    names = set()
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            names.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                parent = (package or "").split(".")[: max(0, len((package or "").split("."))
                                                          - node.level + 1)]
                base = ".".join(filter(None, [*parent, base]))
            names.add(base)
            names.update(f"{base}.{alias.name}" for alias in node.names)
    return names


def _module_files(root: Path, name: str) -> list[str]:
    """The archive names that importing module ``name`` of :data:`PACKAGES` reads
    (``common.kalman`` -> ``common/__init__.py``, ``common/kalman.py``), those that exist;
    [] when ``name`` is not one of those packages' modules (another package, or a function
    imported from the package)."""
    parts = name.split(".")
    if parts[0] not in PACKAGES or len(parts) > 2:
        return []
    files = [f"{parts[0]}/__init__.py"] + ([f"{parts[0]}/{parts[1]}.py"] if parts[1:] else [])
    return [f for f in files if (root / f).exists() or (root / f).is_symlink()]


def _check_plain_file(root: Path, name: str) -> None:
    """Raise ``BadInputError`` unless ``root/name`` is a regular file, not a link, inside
    ``root`` (a link's target, e.g. /etc/hostname, must not go into the archive)."""
    path = root / name
    for part in [path, *path.parents]:
        if part == root:
            break
        if part.is_symlink():
            raise BadInputError(f"is a symbolic link (to {part.readlink()}); the autograder "
                                "archive takes only the project's own files: replace it by "
                                "the file itself", path=part)
    if not path.is_file():
        raise BadInputError("is not a regular file; the autograder archive takes only the "
                            "project's own files", path=path)


def autograder_files(root: Path = CODE_ROOT) -> list[str]:
    """Archive names (relative paths) of the autograder's files: :data:`MODULES` and every
    module of :data:`PACKAGES` that they import, directly or through each other.

    Only modules that the code names go in: a file merely lying in ``common/`` (an untracked
    ``creds_local.py``, a hidden ``.secret.py``) stays out. A module that is missing raises
    ``MissingInputError``; one that is a symbolic link, ``BadInputError``.
    """
    root = Path(root)
    missing = [n for n in MODULES if not ((root / n).exists() or (root / n).is_symlink())]
    if missing:
        raise MissingInputError(f"the autograder archive needs {', '.join(MODULES)}; missing "
                                f"{', '.join(missing)}", path=root)
    names, queue = [], list(MODULES)
    while queue:
        name = queue.pop(0)
        if name in names:
            continue
        _check_plain_file(root, name)
        names.append(name)
        package = ".".join(Path(name).parent.parts) or None
        for module in sorted(_imported_modules((root / name).read_text(encoding="utf-8"),
                                               package)):
            queue += _module_files(root, module)
    return list(MODULES) + sorted(n for n in names if n not in MODULES)


def noise_file_bytes(data_dir: Path) -> bytes | None:
    """The checked bytes of ``data_dir``'s noise file, None when there is none; a link or a
    file the graded code would refuse is a ``BadInputError`` naming ``pset4 train --force``."""
    path = Path(data_dir) / NOISE_FILE
    if not (path.exists() or path.is_symlink()):
        return None
    if path.is_symlink() or not path.is_file():
        raise BadInputError("is not a regular file; the autograder archive takes only the "
                            "project's own files", path=path, command="pset4 train --force")
    data = path.read_bytes()
    try:
        parse_noise(data.decode("utf-8"), path)
    except (UnicodeDecodeError, NoiseFileError) as error:
        raise BadInputError(f"cannot go into the archive ({error})", path=path,
                            command="pset4 train --force") from None
    return data


def build_zip(path: Path | None = None, root: Path = CODE_ROOT,
              data_dir: Path | None = None) -> Path:
    """Write the autograder archive atomically (replacing an earlier one) and return its path.

    ``path`` defaults to outputs/autograder.zip. Its files are :func:`autograder_files`,
    read once each, and ``data/Q4_observation_noise.json`` of ``data_dir`` (default: the
    data folder) when there is one; all checked before anything is written.
    """
    path = paths.output_dir() / "autograder.zip" if path is None else path
    names = autograder_files(root)
    contents = {name: (Path(root) / name).read_bytes() for name in names}
    noise = noise_file_bytes(paths.data_dir() if data_dir is None else data_dir)
    if noise is not None:
        contents[f"data/{NOISE_FILE}"] = noise
    with atomic_path(path, force=True) as tmp:
        with zipfile.ZipFile(tmp, "w", zipfile.ZIP_DEFLATED) as archive:
            for name, data in contents.items():
                archive.writestr(name, data)
    return Path(path)
