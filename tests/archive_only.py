"""The lines that make a subprocess see the autograder archive alone (shared by the tests
that run the archive's code with ``python -I``).

The project's editable install maps its packages to the repository through a finder on
``sys.meta_path``, which ``-I`` keeps: without it only the archive (put on ``sys.path`` by
the script) and site-packages remain, so ``ball`` and ``pset4`` must not be found.
"""

ARCHIVE_ONLY = """
import importlib.util, sys
sys.meta_path[:] = [f for f in sys.meta_path
                    if not getattr(f, "__module__", "").startswith("__editable__")]
assert importlib.util.find_spec("ball") is None and importlib.util.find_spec("pset4") is None
"""
