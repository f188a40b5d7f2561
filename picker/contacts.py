"""Where a neighbour's surface rises above an object's edge: depth evidence that the neighbour may
lie on the object, where the masks show no occluded region under it.

A learned segmenter misses thin occluded strips along contacts (see records/RESULTS.md), so an
object can look free while another rests on its edge; lifting it then drags the other along (a
double pick). The depth image shows such a contact as a step up across the border between the
two visible regions. A taller neighbour standing beside the object shows the same step, so this
is evidence to order candidates by, not proof of an occlusion.
"""
from __future__ import annotations

from typing import Sequence

import cv2
import numpy as np

from picker.occlusion import Masked
from picker.suction_point import _median
from scenes.observation import backproject_pixels

INNER_BAND_PX = 2  # the object's own surface: its visible pixels this close to its border
OUTER_BAND_PX = 3  # the neighbour's surface: its visible pixels this close outside the border
RISE_M = 0.005  # a neighbour this much higher than the object at their border rises above it
MIN_BORDER_PX = 10  # border pixels of a neighbour below which a contact is not judged
MIN_INNER_PX = 5  # pixels of the object's own band facing the neighbour, likewise


def _grow(mask: np.ndarray, px: int) -> np.ndarray:
    kernel = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    return cv2.dilate(mask.astype(np.uint8), kernel).astype(bool)


def _shrink(mask: np.ndarray, px: int) -> np.ndarray:
    kernel = np.ones((2 * px + 1, 2 * px + 1), np.uint8)
    return cv2.erode(mask.astype(np.uint8), kernel, borderValue=0).astype(bool)


def _median_height(band: np.ndarray, r0: int, c0: int, depth, K, cam_pose) -> float:
    """Median world z of the pixels of a band given in a window whose corner is (r0, c0)."""
    rows, cols = np.nonzero(band)
    return _median(backproject_pixels(depth, K, cam_pose, rows + r0, cols + c0)[:, 2])


def neighbour_rise(i: int, instances: Sequence[Masked], depth: np.ndarray, K: np.ndarray,
                   cam_pose: np.ndarray) -> float:
    """The most any neighbour's surface rises above instance i's along their shared border, in
    metres (0 when none is higher): the median height of the neighbour's visible pixels just
    outside i's visible region, less that of i's pixels just inside it facing the neighbour.
    Pixels without a depth reading (0 or not finite) are left out."""
    vis = np.asarray(instances[i].visible, bool)
    rows_any, cols_any = np.flatnonzero(vis.any(axis=1)), np.flatnonzero(vis.any(axis=0))
    if rows_any.size == 0:
        return 0.0
    H, W = vis.shape
    pad = OUTER_BAND_PX + INNER_BAND_PX + 1
    rows = slice(max(rows_any[0] - pad, 0), min(rows_any[-1] + pad + 1, H))
    cols = slice(max(cols_any[0] - pad, 0), min(cols_any[-1] + pad + 1, W))
    own = vis[rows, cols]
    d = depth[rows, cols]
    measured = np.isfinite(d) & (d > 0)  # a hole in the depth image is no surface
    inner = own & ~_shrink(own, INNER_BAND_PX) & measured
    outer = _grow(own, OUTER_BAND_PX) & ~own & measured
    rise = 0.0
    for j, other in enumerate(instances):
        box = getattr(other, "bbox", None)  # of its whole mask, when it has one: a cheap test
        if j == i or (box is not None and (box[0] >= rows.stop or box[2] <= rows.start
                                           or box[1] >= cols.stop or box[3] <= cols.start)):
            continue
        theirs = np.asarray(other.visible, bool)[rows, cols]
        border = outer & theirs
        if np.count_nonzero(border) < MIN_BORDER_PX:
            continue
        facing = inner & _grow(theirs, OUTER_BAND_PX)
        if np.count_nonzero(facing) < MIN_INNER_PX:
            continue
        at = (rows.start, cols.start, depth, K, cam_pose)
        rise = max(rise, _median_height(border, *at) - _median_height(facing, *at))
    return rise


def rises_above(i: int, instances: Sequence[Masked], depth: np.ndarray, K: np.ndarray,
                cam_pose: np.ndarray, rise_m: float = RISE_M) -> bool:
    """Whether some neighbour rises more than `rise_m` above instance i's edge."""
    return neighbour_rise(i, instances, depth, K, cam_pose) > rise_m
