"""Problem 1's disparity unit, one rule for the machinery (the graded sampler states it too).

The starter's sampler works in 0-1 image coordinates: x = 0 and x = 1 are the centres of the
first and last pixel, so a disparity ``disp`` shifts by ``disp * (W - 1)`` pixels and a pixel
disparity d is ``d / (W - 1)`` (``p1.problems.bilinear_sampler``).
"""


def pixels_per_unit(width: int) -> int:
    """Pixels shifted by a disparity of 1 in an image ``width`` pixels wide: W - 1.

    >>> pixels_per_unit(741)  # the Motorcycle pair: disp 0.1 is 74 pixels
    740
    """
    return int(width) - 1
