"""From the model's detections to the instances that are picked and scored.

The model gives up to 100 detections per frame, each with a 0/1/2 mask (background / visible /
occluded). The original robot kept only some of them (`robot_filter`): those with more than a
tenth of their mask visible, and of two whose visible masks overlap by IoU > 0.3, the one that
scores higher. The planner reads the instances so kept.

Scoring (`Decoding`, used by `perception.evaluate`) applies the same filters and one rule more:
an occluded region smaller than 5% of its object is dropped. The metric counts such a region
0 unless it is drawn nearly pixel for pixel (most are thin strips along a contact), and an
empty region against an empty truth 0.5. The planner keeps these regions: a small predicted
occluded region is the evidence that something touches the object, and random picking orders
by it (records/RESULTS.md: fully visible objects drawn 2 to 10% hidden failed more often)."""
from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np

from perception.data import OCCLUDED, VISIBLE
from perception.types import MASK_NMS_THRESH, MIN_VISIBLE_RATIO
from scenes.masks import mask_bbox
# Scoring only: on the shipped model's 30 validation piles, +1.3 ± 0.2 mPQ (better on 24)
# at 5%; 3% and 7% scored the same within 0.1.
MIN_OCCLUDED_FRACTION = 0.05
# With the completion: a detection scored under this whose fit leaves what the network saw
# unexplained is dropped (on the 30 validation piles, 153 false positives and 28 true ones of
# 2,119: mPQ +0.57; 0.5 +0.55, 0.95 +0.48, every score +0.13).
UNEXPLAINED_MAX_SCORE = 0.8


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


def robot_filter(masks: np.ndarray, scores, boxes, min_visible_ratio: float | None = MIN_VISIBLE_RATIO,
                 mask_nms_thresh: float | None = MASK_NMS_THRESH) -> list[int]:
    """Indices of the detections the original robot kept, by decreasing score. masks: N x H x W
    0/1/2; boxes (N x 4, y1 x1 y2 x2 px) bound where each mask can be non-zero. A detection needs
    a visible pixel and visible / (visible + occluded) > `min_visible_ratio`; then `mask_nms` on
    the visible masks. None skips a step (the visible pixel is then not required either)."""
    size = masks.shape[1:]
    regions = [box_region(b, size) for b in boxes]
    cand = list(range(len(masks)))
    if min_visible_ratio is not None:
        cand = []
        for i, region in enumerate(regions):
            crop = masks[i][region]
            n_vis, n_occ = np.count_nonzero(crop == VISIBLE), np.count_nonzero(crop == OCCLUDED)
            if n_vis and n_vis / (n_vis + n_occ) > min_visible_ratio:
                cand.append(i)
    if mask_nms_thresh is None:
        return sorted(cand, key=lambda i: -float(scores[i]))
    keep = mask_nms(masks[cand] == VISIBLE, [scores[i] for i in cand], mask_nms_thresh,
                    [regions[i] for i in cand])
    return [cand[k] for k in keep]


def refilter_completed(masks: np.ndarray, scores,
                       min_visible_ratio: float | None = MIN_VISIBLE_RATIO,
                       mask_nms_thresh: float | None = MASK_NMS_THRESH) -> list[int]:
    """`robot_filter` once more, on the kept masks after their completion (N x H x W 0/1/2, by
    decreasing score): indices of those kept. A trusted fit clips the network's visible mask to
    the object, so two detections of one object that the network's bleeding masks kept apart
    now overlap (on the 30 validation piles, mPQ +0.7; the visible-ratio rule alone +0.1)."""
    frame = (0.0, 0.0, float(masks.shape[1]), float(masks.shape[2]))  # of an emptied mask
    boxes = [mask_bbox(m > 0) if m.any() else frame for m in masks]
    return robot_filter(masks, scores, boxes, min_visible_ratio, mask_nms_thresh)


def robot_instances(masks: np.ndarray, scores, boxes, labels, geometry: tuple | None = None,
                    min_visible_ratio: float | None = MIN_VISIBLE_RATIO,
                    mask_nms_thresh: float | None = MASK_NMS_THRESH
                    ) -> tuple[np.ndarray, np.ndarray]:
    """The detections the robot keeps (`robot_filter`), with `geometry` (depth, K, cam_pose)
    their masks completed from the fitted object models, filtered again as completed
    (`refilter_completed`), and those left out that score under UNEXPLAINED_MAX_SCORE and whose
    fitted model does not explain what the network saw (`perception.completion.unexplained`):
    (the kept indices by decreasing score, their N x H x W masks)."""
    keep = np.asarray(robot_filter(masks, scores, boxes, min_visible_ratio, mask_nms_thresh),
                      dtype=int)
    kept = masks[keep]  # indexing by `keep` copies the masks
    if geometry is None:
        return keep, kept
    from perception.completion import completed_masks, unexplained  # numba, only when asked for
    network = kept
    kept, fits = completed_masks(network, [labels[i] for i in keep], *geometry)
    again = np.asarray(refilter_completed(kept, [scores[i] for i in keep], min_visible_ratio,
                                          mask_nms_thresh), dtype=int)
    again = np.asarray([k for k in again if scores[keep[k]] >= UNEXPLAINED_MAX_SCORE
                        or not unexplained(fits[k], network[k])], dtype=int)
    return keep[again], kept[again]


def drop_small_occluded(masks: np.ndarray, min_fraction: float, in_place: bool = False
                        ) -> np.ndarray:
    """The N x H x W 0/1/2 masks with every occluded region smaller than `min_fraction` of its
    mask (visible + occluded) made background: a copy, or `masks` itself when `in_place`."""
    out = masks if in_place else masks.copy()
    if min_fraction <= 0 or len(out) == 0:
        return out
    n_occ = (out == OCCLUDED).sum(axis=(1, 2))
    n_all = (out > 0).sum(axis=(1, 2))
    for i in np.nonzero((n_occ > 0) & (n_occ < min_fraction * n_all))[0]:
        out[i][out[i] == OCCLUDED] = 0
    return out


@dataclass(frozen=True)
class Decoding:
    """What is done to a frame's detections before they are scored. None skips a filter."""

    min_visible_ratio: float | None = MIN_VISIBLE_RATIO
    mask_nms_thresh: float | None = MASK_NMS_THRESH
    min_occluded_fraction: float = MIN_OCCLUDED_FRACTION
    # the kept masks completed from the objects' fitted models (perception.completion), before
    # the small occluded regions are dropped
    complete: bool = False

    def __call__(self, pred: dict, geometry: tuple | None = None) -> dict:
        """`pred` (labels, scores, boxes, masks as numpy arrays, and any semantic maps) with
        the detections left out that the filters drop, by decreasing score, the masks completed
        (with `complete`, from the frame's `geometry`: depth, K, cam_pose, and the filters
        applied again to the completed masks), and the small occluded regions dropped."""
        if (self.min_visible_ratio is None and self.mask_nms_thresh is None
                and self.min_occluded_fraction <= 0 and not self.complete):
            return dict(pred)
        if self.complete and geometry is None:
            raise ValueError("completing the masks needs the frame's depth, K and cam_pose")
        keep, masks = robot_instances(pred["masks"], pred["scores"], pred["boxes"],
                                      pred["labels"], geometry if self.complete else None,
                                      self.min_visible_ratio, self.mask_nms_thresh)
        out = dict(pred)
        for k in ("labels", "scores", "boxes"):
            out[k] = pred[k][keep]
        out["masks"] = drop_small_occluded(masks, self.min_occluded_fraction, in_place=True)
        return out

    def to_dict(self) -> dict:
        return asdict(self)


# The detections as the model gives them: the paper's evaluation, and Tables A and B's.
RAW = Decoding(min_visible_ratio=None, mask_nms_thresh=None, min_occluded_fraction=0.0)
# The instances the robot would keep, the small occluded regions dropped: perception.evaluate's
# default.
SCORED = Decoding()
# The robot's instances with their masks completed from the fitted object models; no occluded
# region dropped, as the completed ones are drawn from the geometry (records/RESULTS.md).
COMPLETED = Decoding(min_occluded_fraction=0.0, complete=True)
