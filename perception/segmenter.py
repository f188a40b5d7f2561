"""LearnedSegmenter: the trained model behind the planner's Segmenter protocol, with the original
robot's filters on its detections."""
from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from perception.checkpoint import load_model
from perception.types import Instance, mask_bbox

ROBOT_SCORE_THRESH = 0.5
ROBOT_NMS_THRESH = 0.3  # per class, on boxes
MASK_NMS_THRESH = 0.3  # on visible masks, across classes
MIN_VISIBLE_RATIO = 0.1  # visible / (visible + occluded) must exceed this


def mask_nms(visible: list[np.ndarray], scores: list[float], thresh: float) -> list[int]:
    """Indices kept, by decreasing score: an instance is dropped when its visible mask has IoU >
    `thresh` with that of a kept, higher-scoring one."""
    order = sorted(range(len(scores)), key=lambda i: -scores[i])
    kept: list[int] = []
    for i in order:
        vi = visible[i]
        ok = True
        for j in kept:
            inter = np.logical_and(vi, visible[j]).sum()
            union = np.logical_or(vi, visible[j]).sum()
            if union and inter / union > thresh:
                ok = False
                break
        if ok:
            kept.append(i)
    return kept


class LearnedSegmenter:
    """segment(observation) -> instances, from the RGB image only (never the simulator's truth).

    A missing, truncated or foreign checkpoint raises perception.checkpoint.CheckpointError with
    a one-line message naming the file."""

    def __init__(self, checkpoint: Path | str, score_thresh: float = ROBOT_SCORE_THRESH,
                 nms_thresh: float = ROBOT_NMS_THRESH, mask_nms_thresh: float = MASK_NMS_THRESH,
                 min_visible_ratio: float = MIN_VISIBLE_RATIO):
        self.model, self.class_names, _ = load_model(Path(checkpoint))
        self.model.set_inference(score_thresh=score_thresh, nms_thresh=nms_thresh)
        self.model.predict_semantic = False  # the planner needs the instances only
        self.mask_nms_thresh = mask_nms_thresh
        self.min_visible_ratio = min_visible_ratio

    def segment(self, observation) -> list[Instance]:
        with torch.no_grad():
            out = self.model([observation.rgb])[0]
        masks = out["masks"].numpy()
        visible, occluded, scores, labels = [], [], [], []
        for label, score, mask in zip(out["labels"].tolist(), out["scores"].tolist(), masks):
            vis, occ = mask == 1, mask == 2
            n_vis, n_occ = int(vis.sum()), int(occ.sum())
            if n_vis == 0 or n_vis / (n_vis + n_occ) <= self.min_visible_ratio:
                continue
            visible.append(vis)
            occluded.append(occ)
            scores.append(float(score))
            labels.append(int(label))
        keep = mask_nms(visible, scores, self.mask_nms_thresh)
        return [Instance(label=labels[i], name=self.class_names[labels[i]], score=scores[i],
                         bbox=mask_bbox(visible[i] | occluded[i]), visible=visible[i],
                         occluded=occluded[i]) for i in keep]
