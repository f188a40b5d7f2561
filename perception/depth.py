"""The depth image as the robot uses it. A structured-light camera leaves holes (pixels with no
reading: 0, or NaN) at edges and on dark or shiny surfaces; one missing pixel under the cup's
lip would make a seal look impossible, and a mask eroded around each hole loses its surface.
Small holes are filled from the valid pixels around them, before segmentation and planning;
wider ones stay holes. Its noise (a millimetre or two at the bin's distance) makes every surface
look rough to the cup's flatness and lip checks, which then find nowhere to seal: a frame whose
noise, estimated from the frame itself, exceeds NOISE_FLOOR_M is smoothed with an edge-keeping
filter first. `prepare` does both, as the robot does to every frame.
"""
from __future__ import annotations

import cv2
import numpy as np

FILL_PASSES = 3  # each pass fills the pixels next to a valid one: holes up to 6 px across
NOISE_FLOOR_M = 0.0005  # estimated noise under which a depth image is used as it is
SMOOTH_PX = 7  # the filter's window, and its spatial scale (px) below
SMOOTH_SPACE_PX = 3.0
# two passes, each averaging depths within this many noise deviations of a pixel's own: a step
# between two objects (centimetres) is kept, a millimetre's roughness averaged away
SMOOTH_PASSES_SIGMAS = (3.0, 2.0)


def prepare(depth: np.ndarray) -> np.ndarray:
    """The depth image the robot plans on: holes filled, then noise smoothed."""
    return smooth_noise(fill_holes(depth))


def noise_std(depth: np.ndarray) -> float:
    """The depth noise's standard deviation (m), estimated from the image: the spread of each
    valid pixel's difference from the mean of its 3×3 window (a robust one, which the surfaces'
    edges do not move), scaled to what white noise of that deviation gives (√(8/9) of it)."""
    d = np.asarray(depth, dtype=np.float32)
    valid = np.isfinite(d) & (d > 0)
    if valid.sum() < 9:
        return 0.0
    residual = (d - cv2.blur(np.where(valid, d, 0.0).astype(np.float32), (3, 3)))[valid]
    mad = float(np.median(np.abs(residual - np.median(residual))))
    return 1.4826 * mad / float(np.sqrt(8.0 / 9.0))


def smooth_noise(depth: np.ndarray, floor_m: float = NOISE_FLOOR_M) -> np.ndarray:
    """`depth` smoothed where its estimated noise (`noise_std`) exceeds `floor_m`, by bilateral
    passes that keep its edges; the image itself when it is not that noisy."""
    sigma = noise_std(depth)
    if sigma <= floor_m:
        return depth
    out = np.asarray(depth, dtype=np.float32)
    for k in SMOOTH_PASSES_SIGMAS:
        out = cv2.bilateralFilter(out, SMOOTH_PX, k * sigma, SMOOTH_SPACE_PX)
    return out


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
