"""Shared helpers of PSET 4: camera, process model, the filter loop, plotting, safe I/O."""

from common.plotting import draw_2d, draw_3d

__all__ = ["draw_2d", "draw_3d"]
