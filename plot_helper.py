"""The course starter's plot helpers, as its scripts import them.

``from plot_helper import draw_2d, draw_3d``: ``draw_2d(ax, covariance (2, 2), mean (2,))``
draws the 95 % error ellipse, ``draw_3d(ax, covariance (3, 3), mean (3,))`` the 95 %
ellipsoid on a 3D axes; both return what they drew and never show. The code lives in
:mod:`common.plotting`.
"""

from common.plotting import draw_2d, draw_3d

__all__ = ["draw_2d", "draw_3d"]
