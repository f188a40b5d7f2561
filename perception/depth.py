"""The depth image as the robot uses it. A structured-light camera leaves holes (pixels with no
reading: 0, or NaN) at edges and on dark or shiny surfaces; one missing pixel under the cup's
lip would make a seal look impossible, and a mask eroded around each hole loses its surface.
Small holes are filled from the valid pixels around them, before segmentation and planning;
wider ones stay holes.
"""
from __future__ import annotations

import cv2
import numpy as np

FILL_PASSES = 3  # each pass fills the pixels next to a valid one: holes up to 6 px across


def fill_holes(depth: np.ndarray, passes: int = FILL_PASSES) -> np.ndarray:
    """`depth` with each invalid pixel (not finite, or not above 0) next to valid ones set to
    their mean, pass by pass; the image itself when it has no invalid pixel."""
    valid = np.isfinite(depth) & (depth > 0)
    if valid.all():
        return depth
    out = np.where(valid, depth, 0.0).astype(np.float32)
    known = valid.astype(np.float32)
    for _ in range(passes):
        total = cv2.blur(out * known, (3, 3), borderType=cv2.BORDER_CONSTANT)
        count = cv2.blur(known, (3, 3), borderType=cv2.BORDER_CONSTANT)
        grow = (known == 0) & (count > 0)
        if not grow.any():
            break
        out[grow] = total[grow] / count[grow]
        known[grow] = 1.0
    out[known == 0] = 0.0
    return out
