"""The original system's filters on detections, before any decision: drop instances that are
almost entirely hidden (noise of a learned segmenter, and nothing a cup can reach), duplicates
whose visible masks overlap, and instances seen outside the source bin."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from perception.types import MASK_NMS_THRESH, MIN_VISIBLE_RATIO, Instance
from picker.suction_point import BinGeometry, crop_intrinsics
from scenes.observation import backproject_pixels

MIN_INSIDE_BIN = 0.1  # drop instances with more than 90% of their visible pixels outside the bin
INSIDE_SAMPLE_PX = 400  # about this many visible pixels sampled to judge whether an instance lies in the bin


def _visible_iou(a: Instance, b: Instance, n_a: int, n_b: int) -> float:
    """IoU of two instances' visible masks (of n_a and n_b pixels), read over the overlap of
    their boxes only."""
    y1, x1 = max(a.bbox[0], b.bbox[0]), max(a.bbox[1], b.bbox[1])
    y2, x2 = min(a.bbox[2], b.bbox[2]), min(a.bbox[3], b.bbox[3])
    if y1 >= y2 or x1 >= x2:
        return 0.0
    rs, cs = slice(int(y1), int(np.ceil(y2))), slice(int(x1), int(np.ceil(x2)))
    both = np.count_nonzero(a.visible[rs, cs] & b.visible[rs, cs])
    union = n_a + n_b - both
    return both / union if union else 0.0


def _box(inst: Instance) -> tuple[slice, slice]:
    """The slices of the instance's box (which holds both its masks)."""
    y1, x1, y2, x2 = (int(round(v)) for v in inst.bbox)
    return slice(y1, y2), slice(x1, x2)


def inside_fraction(visible: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                    bin_geometry: BinGeometry, box: tuple[slice, slice] | None = None) -> float:
    """Fraction of the visible pixels whose surface point lies over the bin's inner area. `box`
    (row and column slices known to hold the mask) saves a pass over the whole image."""
    h, w = visible.shape
    rs, cs = box or (slice(0, h), slice(0, w))
    rs, cs = slice(max(rs.start or 0, 0), min(rs.stop, h)), slice(max(cs.start or 0, 0), min(cs.stop, w))
    # A regular grid of the box's pixels, about 4 × INSIDE_SAMPLE_PX of them.
    step = max(1, int(np.sqrt((rs.stop - rs.start) * (cs.stop - cs.start) / (4 * INSIDE_SAMPLE_PX))))
    v, u = np.nonzero(visible[rs, cs][::step, ::step])
    v, u = v * step, u * step
    if v.size == 0:
        v, u = np.nonzero(visible[rs, cs])
        if v.size == 0:
            return 0.0
    pts = backproject_pixels(depth[rs, cs], crop_intrinsics(K, rs.start, cs.start), cam_pose,
                             v, u)
    return float(np.mean(bin_geometry.clearance_xy(pts[:, :2]) >= 0.0))


def filter_instances(instances: Sequence[Instance], depth: np.ndarray, K: np.ndarray,
                     cam_pose: np.ndarray, bin_geometry: BinGeometry,
                     keep_label: int | None = None) -> list[int]:
    """Indices of the instances kept, in their order. An instance of `keep_label` (the target)
    is kept however hidden it is, so that its obstacles can still be found."""
    kept, n_visible = [], {}
    for i, inst in enumerate(instances):
        box = _box(inst)
        n_vis = n_visible[i] = np.count_nonzero(inst.visible[box])
        n_all = n_vis + np.count_nonzero(inst.occluded[box])
        if n_vis == 0:
            continue
        if n_vis / n_all <= MIN_VISIBLE_RATIO and inst.label != keep_label:
            continue
        if inside_fraction(inst.visible, depth, K, cam_pose, bin_geometry, box) < MIN_INSIDE_BIN:
            continue
        kept.append(i)
    # Mask NMS in score order.
    order = sorted(kept, key=lambda i: (-instances[i].score, i))
    survivors: list[int] = []
    for i in order:
        if all(_visible_iou(instances[i], instances[j], n_visible[i], n_visible[j]) <= MASK_NMS_THRESH
               for j in survivors):
            survivors.append(i)
    return sorted(survivors)
