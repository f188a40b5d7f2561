"""LearnedSegmenter: the trained model behind the planner's Segmenter protocol, with the original
robot's filters on its detections."""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np
import torch

from perception.checkpoint import load_model
from perception.data import model_image
from perception.shipped import SHIPPED_CHECKPOINT
from perception.types import Instance, mask_bbox

ROBOT_SCORE_THRESH = 0.5
ROBOT_NMS_THRESH = 0.3  # per class, on boxes
MASK_NMS_THRESH = 0.3  # on visible masks, across classes
MIN_VISIBLE_RATIO = 0.1  # visible / (visible + occluded) must exceed this
# Masks averaged with those of the mirrored image: on the shipped model's 30 validation piles,
# mPQ +0.97 ± 0.23 (better on 27), for a second pass of the backbone and the mask head.
ROBOT_FLIP_MASKS = True


def box_region(box, size: tuple[int, int]) -> tuple[slice, slice]:
    """The rows and columns of the pixels a box touches (where its pasted mask can be non-zero)."""
    y1, x1, y2, x2 = (float(v) for v in box)
    H, W = size
    return (slice(max(int(math.floor(y1)), 0), min(int(math.ceil(y2)), H)),
            slice(max(int(math.floor(x1)), 0), min(int(math.ceil(x2)), W)))


def _overlap(a: tuple[slice, slice], b: tuple[slice, slice]) -> tuple[slice, slice] | None:
    rows = slice(max(a[0].start, b[0].start), min(a[0].stop, b[0].stop))
    cols = slice(max(a[1].start, b[1].start), min(a[1].stop, b[1].stop))
    return (rows, cols) if rows.stop > rows.start and cols.stop > cols.start else None


def mask_nms(visible: np.ndarray, scores, thresh: float,
             regions: list[tuple[slice, slice]] | None = None) -> list[int]:
    """Indices kept, by decreasing score: an instance is dropped when its visible mask has IoU >
    `thresh` with that of a kept, higher-scoring one. visible: N x H x W bool; `regions` (the
    part of the frame each mask can occupy) only make it faster."""
    n = len(visible)
    if regions is None:
        regions = [(slice(0, visible.shape[1]), slice(0, visible.shape[2]))] * n
    area = [np.count_nonzero(visible[i][regions[i]]) for i in range(n)]
    kept: list[int] = []
    for i in sorted(range(n), key=lambda i: -float(scores[i])):
        ok = True
        for j in kept:
            both = _overlap(regions[i], regions[j])
            if both is None:
                continue
            inter = np.count_nonzero(visible[i][both] & visible[j][both])
            union = area[i] + area[j] - inter
            if union and inter / union > thresh:
                ok = False
                break
        if ok:
            kept.append(i)
    return kept


class LearnedSegmenter:
    """segment(observation) -> instances, from the camera's RGB image (and its depth image, for an
    RGB-D model), never the simulator's truth.

    `threads` sets torch's CPU threads for the process (None leaves them): with several worker
    processes on a small machine, one thread each avoids oversubscription, which slows every
    call many times over.

    With `flip_masks`, each mask is averaged with the one the model predicts on the mirrored
    image (a second pass of the backbone and the mask head).

    Without a checkpoint, the model shipped in the package is used. A missing, truncated or
    foreign checkpoint raises perception.checkpoint.CheckpointError with
    a one-line message naming the file."""

    def __init__(self, checkpoint: Path | str | None = None, score_thresh: float = ROBOT_SCORE_THRESH,
                 nms_thresh: float = ROBOT_NMS_THRESH, mask_nms_thresh: float = MASK_NMS_THRESH,
                 min_visible_ratio: float = MIN_VISIBLE_RATIO, threads: int | None = None,
                 flip_masks: bool = ROBOT_FLIP_MASKS):
        if threads is not None:  # process-wide: one per worker process when several run at once
            torch.set_num_threads(threads)
        self.checkpoint = Path(checkpoint) if checkpoint else SHIPPED_CHECKPOINT
        self.model, self.class_names, _ = load_model(self.checkpoint)
        self.model.set_inference(score_thresh=score_thresh, nms_thresh=nms_thresh,
                                 flip_masks=flip_masks)
        self.model.predict_semantic = False  # the planner needs the instances only
        self.rgbd = self.model.config.rgbd  # the depth image is a fourth input channel
        self.mask_nms_thresh = mask_nms_thresh
        self.min_visible_ratio = min_visible_ratio

    def segment(self, observation) -> list[Instance]:
        with torch.no_grad():
            image = model_image(observation.rgb, getattr(observation, "depth", None),
                                self.rgbd)
            out = self.model([image])[0]
        masks = out["masks"].numpy()
        size = masks.shape[1:]
        scores, labels = out["scores"].tolist(), out["labels"].tolist()
        cand, regions = [], []
        for i, box in enumerate(out["boxes"].tolist()):
            region = box_region(box, size)
            crop = masks[i][region]
            n_vis, n_occ = np.count_nonzero(crop == 1), np.count_nonzero(crop == 2)
            if n_vis and n_vis / (n_vis + n_occ) > self.min_visible_ratio:
                cand.append(i)
                regions.append(region)
        visible = masks[cand] == 1
        keep = mask_nms(visible, [scores[i] for i in cand], self.mask_nms_thresh, regions)
        instances = []
        for k in keep:
            i = cand[k]
            vis, occ = visible[k], masks[i] == 2
            instances.append(Instance(label=labels[i], name=self.class_names[labels[i]],
                                      score=scores[i], bbox=mask_bbox(vis | occ), visible=vis,
                                      occluded=occ))
        return instances
