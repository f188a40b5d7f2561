"""mPQ and friends, exactly as the original evaluator computes them (instance_occlsegm's
eval_instseg_voc and eval_occlusion_segmentation, on top of chainercv's VOC AP and semantic
segmentation metrics). Pure functions of predictions and ground truth.

Per sequence (a pile here, a video in the original), per class, over all its frames:
- predictions of the class are taken by decreasing score; each is assigned the ground truth of
  its class with the highest whole-mask (visible + occluded) IoU; it is a true positive if that
  IoU >= 0.5 and that ground truth is not already taken (VOC's rule: a second prediction on a
  taken ground truth is a false positive, even if another ground truth would match), otherwise a
  false positive. Unmatched ground truths are false negatives.
- a true positive scores the IoU of its visible masks and of its occluded masks; an IoU whose
  two masks are both empty counts 0.5.
- SQ = (sum vis IoU / TP + sum occ IoU / TP) / 2 (0 when TP = 0), DQ = TP / (TP + FP/2 + FN/2),
  PQ = SQ * DQ. A class without ground truth in the sequence is NaN (its false positives are not
  counted anywhere), and means are nanmeans over classes.
The figures of a dataset are the means over its sequences (NaN sequences skipped).
"""
from __future__ import annotations

import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from typing import Iterable

import numpy as np

from perception.data import OCCLUDED, VISIBLE


def mask_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """IoU matrix of boolean masks a (N x H x W) and b (M x H x W); 0.5 where both are empty."""
    a = a.reshape(len(a), -1).astype(np.float32)
    b = b.reshape(len(b), -1).astype(np.float32)
    inter = a @ b.T
    union = a.sum(1)[:, None] + b.sum(1)[None, :] - inter
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(union > 0, inter / np.maximum(union, 1), 0.5)


@dataclass
class _ClassRecord:
    n_gt: int = 0
    scores: list = field(default_factory=list)
    tp: list = field(default_factory=list)  # 1 true positive, 0 false positive, per prediction
    iou_vis: list = field(default_factory=list)  # of the true positives
    iou_occ: list = field(default_factory=list)


def _match_frame(records, pred_labels, pred_scores, pred_masks, gt_labels, gt_masks,
                 iou_thresh: float) -> None:
    for label in np.unique(np.concatenate([pred_labels, gt_labels]).astype(int)):
        rec = records[int(label)]
        p = np.nonzero(pred_labels == label)[0]
        p = p[np.argsort(-pred_scores[p], kind="stable")]
        g = np.nonzero(gt_labels == label)[0]
        rec.n_gt += len(g)
        rec.scores.extend(pred_scores[p].tolist())
        if len(p) == 0:
            continue
        if len(g) == 0:
            rec.tp.extend([0] * len(p))
            continue
        pm, gm = pred_masks[p], gt_masks[g]
        whole = mask_iou(pm > 0, gm > 0)
        vis = mask_iou(pm == VISIBLE, gm == VISIBLE)
        occ = mask_iou(pm == OCCLUDED, gm == OCCLUDED)
        taken = np.zeros(len(g), dtype=bool)
        for i in range(len(p)):
            j = int(np.argmax(whole[i]))
            if whole[i, j] >= iou_thresh and not taken[j]:
                rec.tp.append(1)
                rec.iou_vis.append(vis[i, j])
                rec.iou_occ.append(occ[i, j])
            else:
                rec.tp.append(0)
            if whole[i, j] >= iou_thresh:
                taken[j] = True


def voc_ap(tp_sorted: np.ndarray, n_gt: int) -> float:
    """Area under the precision-recall curve with precision made monotone (VOC 2010+), of one
    class whose predictions, by decreasing score, are true (1) or false (0) positives."""
    tp = np.cumsum(tp_sorted == 1)
    fp = np.cumsum(tp_sorted == 0)
    with np.errstate(invalid="ignore", divide="ignore"):
        prec = tp / (tp + fp)
    rec = tp / n_gt
    mpre = np.concatenate(([0.0], np.nan_to_num(prec), [0.0]))
    mrec = np.concatenate(([0.0], rec, [1.0]))
    mpre = np.maximum.accumulate(mpre[::-1])[::-1]
    i = np.nonzero(mrec[1:] != mrec[:-1])[0]
    return float(np.sum((mrec[i + 1] - mrec[i]) * mpre[i + 1]))


def nanmean(x) -> float:
    """The mean of the figures that are not NaN; NaN when there are none."""
    x = np.asarray(x, dtype=float)
    if x.size == 0 or np.all(np.isnan(x)):
        return float("nan")
    return float(np.nanmean(x))


def panoptic_quality(frames: Iterable[tuple[dict, dict]], iou_thresh: float = 0.5) -> dict:
    """mPQ, mSQ (and its visible / occluded halves), mDQ and mAP@iou_thresh of one sequence.

    frames: (prediction, truth) pairs; a prediction has labels (N), scores (N), masks
    (N x H x W, 0/1/2); a truth has labels (M) and masks (M x H x W). Also returns per-class PQ.
    """
    records: dict[int, _ClassRecord] = defaultdict(_ClassRecord)
    for pred, gt in frames:
        _match_frame(records, np.asarray(pred["labels"]).astype(int),
                     np.asarray(pred["scores"], dtype=float), np.asarray(pred["masks"]),
                     np.asarray(gt["labels"]).astype(int), np.asarray(gt["masks"]), iou_thresh)
    pq, sq, sq_vis, sq_occ, dq, ap = {}, {}, {}, {}, {}, {}
    for label, rec in sorted(records.items()):
        if rec.n_gt == 0:
            continue
        order = np.argsort(-np.asarray(rec.scores), kind="stable")
        tp_sorted = np.asarray(rec.tp, dtype=int)[order]
        ap[label] = voc_ap(tp_sorted, rec.n_gt)
        n_tp = int(np.sum(tp_sorted == 1))
        n_fp = int(np.sum(tp_sorted == 0))
        n_fn = rec.n_gt - n_tp
        sq_vis[label] = float(np.sum(rec.iou_vis)) / n_tp if n_tp else 0.0
        sq_occ[label] = float(np.sum(rec.iou_occ)) / n_tp if n_tp else 0.0
        sq[label] = (sq_vis[label] + sq_occ[label]) / 2
        dq[label] = n_tp / (n_tp + 0.5 * n_fp + 0.5 * n_fn)
        pq[label] = sq[label] * dq[label]
    return {"mpq": nanmean(list(pq.values())), "msq": nanmean(list(sq.values())),
            "mdq": nanmean(list(dq.values())), "map": nanmean(list(ap.values())),
            "msq_vis": nanmean(list(sq_vis.values())), "msq_occ": nanmean(list(sq_occ.values())),
            "pq_per_class": pq}


def visible_miou(frames: Iterable[tuple[np.ndarray, np.ndarray]]) -> float:
    """Mean IoU of visible label maps (0 background, negative labels skipped) over the classes present in
    the prediction or the truth of the sequence, from one confusion matrix over all its frames
    (chainercv's eval_semantic_segmentation)."""
    conf = np.zeros((0, 0), dtype=np.int64)
    for pred, gt in frames:
        pred, gt = np.asarray(pred).ravel(), np.asarray(gt).ravel()
        keep = gt >= 0
        pred, gt = pred[keep].astype(np.int64), gt[keep].astype(np.int64)
        n = max(int(pred.max(initial=0)), int(gt.max(initial=0))) + 1
        if n > len(conf):
            conf = np.pad(conf, ((0, n - len(conf)), (0, n - len(conf))))
        conf += np.bincount(len(conf) * gt + pred, minlength=len(conf) ** 2).reshape(conf.shape)
    diag = np.diag(conf).astype(float)
    with np.errstate(invalid="ignore", divide="ignore"):
        iou = diag / (conf.sum(0) + conf.sum(1) - diag)
    return nanmean(iou)


def occluded_miou(frames: Iterable[tuple[np.ndarray, np.ndarray]]) -> float:
    """Mean IoU of the occluded channels (n_fg x H x W, 1 occluded, 0 not, negative skipped): per
    class and frame, the IoU of the negative and of the positive region (NaN where the truth has
    none of it); per class the nanmean over frames, then over the two regions; then the nanmean
    over classes (eval_occlusion_segmentation of the original)."""
    per_class: list[list[list[float]]] = []
    for pred, gt in frames:
        pred, gt = np.asarray(pred), np.asarray(gt)
        if not per_class:
            per_class = [[] for _ in range(len(gt))]
        for c in range(len(gt)):
            keep = gt[c] >= 0
            if not keep.any():
                per_class[c].append([np.nan, np.nan])
                continue
            row = []
            for m in (0, 1):
                p, t = pred[c][keep] == m, gt[c][keep] == m
                row.append(np.nan if not t.any() else float((p & t).sum()) / float((p | t).sum()))
            per_class[c].append(row)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        iou = [np.nanmean(np.nanmean(np.asarray(r, dtype=float), axis=0)) for r in per_class]
    return nanmean(iou)


def mean_over_sequences(results: list[dict]) -> dict:
    """Nanmean of each scalar metric over sequences (piles)."""
    keys = [k for k in results[0] if not isinstance(results[0][k], dict)] if results else []
    return {k: nanmean([r[k] for r in results]) for k in keys}


@dataclass(frozen=True)
class PairedDifference:
    """`other` minus `base`, sequence by sequence: pairing removes the spread between the
    piles themselves, which is much larger than the difference between two models."""

    mean: float
    standard_error: float  # of the mean, over the pairs (NaN for fewer than two)
    higher: int  # pairs where `other` is above `base`
    lower: int
    pairs: int


def paired_difference(base: dict[str, float | None], other: dict[str, float | None]
                      ) -> PairedDifference:
    """The difference over the sequences that both score (a None or NaN on either side, as for
    a pile without ground truth, drops the pair)."""
    def scored(v) -> bool:
        return v is not None and not np.isnan(v)

    d = np.array([other[k] - base[k] for k in base
                  if k in other and scored(base[k]) and scored(other[k])], dtype=float)
    n = len(d)
    return PairedDifference(mean=float(d.mean()) if n else float("nan"),
                            standard_error=float(d.std(ddof=1) / np.sqrt(n)) if n > 1
                            else float("nan"),
                            higher=int((d > 0).sum()), lower=int((d < 0).sum()), pairs=n)
