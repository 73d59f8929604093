"""The shared mathematics of PSET 4: camera, process model, Kalman and particle filters,
consistency, checks, plotting and the figures of problems 2 and 3. Nothing here imports
the tooling, ball/, stages/ or a problem: the autograder's archive holds it."""

__all__ = ["draw_2d", "draw_3d"]


def __getattr__(name):
    # draw_2d / draw_3d load matplotlib only when asked for, so that importing a
    # helper such as common.checks (p2.py does) stays light.
    if name in __all__:
        from common import plotting

        return getattr(plotting, name)
    raise AttributeError(f"module 'common' has no attribute {name!r}")
