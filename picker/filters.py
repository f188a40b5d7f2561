"""The original system's filters on detections, before any decision: drop instances that are
almost entirely hidden (noise of a learned segmenter, and nothing a cup can reach), duplicates
whose visible masks overlap, and instances seen outside the source bin."""
from __future__ import annotations

from typing import Sequence

import numpy as np

from perception.types import Instance
from picker.suction_point import BinGeometry
from scenes.camera import backproject

MIN_VISIBLE_RATIO = 0.1  # keep instances with visible / (visible + occluded) above this
MASK_NMS_IOU = 0.3  # of two instances whose visible masks overlap more, the lower score goes
MIN_INSIDE_BIN = 0.1  # drop instances with more than 90% of their visible pixels outside the bin
INSIDE_SAMPLE_PX = 400  # visible pixels sampled to judge whether an instance lies in the bin


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return np.count_nonzero(a & b) / union if union else 0.0


def inside_fraction(visible: np.ndarray, depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                    bin_geometry: BinGeometry) -> float:
    """Fraction of the visible pixels whose surface point lies over the bin's inner area."""
    rows, cols = np.nonzero(visible)
    if rows.size == 0:
        return 0.0
    step = max(1, rows.size // INSIDE_SAMPLE_PX)
    sample = np.zeros_like(visible)
    sample[rows[::step], cols[::step]] = True
    pts = backproject(depth, K, cam_pose, sample)
    return float(np.mean(bin_geometry.clearance_xy(pts[:, :2]) >= 0.0))


def filter_instances(instances: Sequence[Instance], depth: np.ndarray, K: np.ndarray,
                     cam_pose: np.ndarray, bin_geometry: BinGeometry,
                     keep_label: int | None = None) -> list[int]:
    """Indices of the instances kept, in their order. An instance of `keep_label` (the target)
    is kept however hidden it is, so that its obstacles can still be found."""
    kept = []
    for i, inst in enumerate(instances):
        n_vis = np.count_nonzero(inst.visible)
        n_all = n_vis + np.count_nonzero(inst.occluded)
        if n_vis == 0:
            continue
        if n_vis / n_all <= MIN_VISIBLE_RATIO and inst.label != keep_label:
            continue
        if inside_fraction(inst.visible, depth, K, cam_pose, bin_geometry) < MIN_INSIDE_BIN:
            continue
        kept.append(i)
    # Mask NMS in score order.
    order = sorted(kept, key=lambda i: (-instances[i].score, i))
    survivors: list[int] = []
    for i in order:
        if all(_iou(instances[i].visible, instances[j].visible) <= MASK_NMS_IOU for j in survivors):
            survivors.append(i)
    return sorted(survivors)
