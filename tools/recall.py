"""Where the detector's recall is lost: python -m tools.recall --data DIR [--piles ...] [--json]

The objects the model misses are mostly the heavily hidden ones (records/RESULTS.md). This asks
which part of the detector misses them, on a dataset's frames, with the robot's settings (masks
mirrored, ROBOT_PROPOSALS proposals, masks completed from the fitted object models):

- posterior: the box head's probability of the true class on the whole box of each true
  object with a visible pixel, binned by how much of the object is hidden. Run on training piles and on held-out piles, it
  tells a classifier that cannot tell the objects apart from one that learnt its training set;
  beside it, the share of those objects that the robot's kept detections find (the right class,
  whole-mask IoU >= 0.5): where the two part, the loss lies after the box head;
- true_boxes: mPQ with every true whole box added to the RPN's proposals: what better
  proposals could recover at most;
- true_classes: mPQ when every detection of the right class on a true object (whole-mask IoU
  >= 0.5) goes first through the robot's filters: what a better ranking of the classes the box
  head already proposes could recover at most.

Each of the last two is paired by pile against the robot's figure ("as_is")."""
from __future__ import annotations

import contextlib
import json
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch

from perception import metrics
from perception.checkpoint import CheckpointError, load_model
from perception.cli import apply_threads
from perception.data import OCCLUDED, VISIBLE, OcclusionDataset, read_class_names
from perception.decoding import COMPLETED
from perception.evaluate import json_safe, predict_frame
from perception.metrics import mask_iou
from perception.model.occlsegm import as_image_tensor
from perception.segmenter import ROBOT_MASK_MIRRORS, ROBOT_PROPOSALS
from perception.shipped import SHIPPED_CHECKPOINT
from scenes.cli import Parser

HIDDEN_BINS = (0.0, 0.1, 0.5, 0.7, 0.9, 1.0)  # edges of the hidden fraction; the last bin closed
MATCH_IOU = 0.5  # the metric's: a detection this near a true object counts as finding it
DECODINGS = ("as_is", "true_boxes", "true_classes")



@contextlib.contextmanager
def extra_proposals(model, boxes: list[np.ndarray]):
    """While in the block, the model's box head also scores `boxes` (per image, K x 4,
    y1 x1 y2 x2 in the image's pixels) beside the RPN's proposals: given the true boxes, it
    measures what better proposals could find. The model's own code knows nothing of it: its
    transform's scales are caught on the way, and the RPN's output is extended."""
    scales: list = []
    transform, rpn = model.transform.forward, model.rpn.forward

    def caught(*args, **kwargs):
        out = transform(*args, **kwargs)
        scales[:] = out[2]
        return out

    def extended(*args, **kwargs):
        proposals, losses = rpn(*args, **kwargs)
        return [torch.cat([p, torch.as_tensor(e, dtype=p.dtype).reshape(-1, 4)
                           * p.new_tensor([sy, sx, sy, sx])])
                for p, e, (sy, sx) in zip(proposals, boxes, scales)], losses

    model.transform.forward, model.rpn.forward = caught, extended
    try:
        yield
    finally:
        del model.transform.forward, model.rpn.forward

def hidden_fraction(masks: np.ndarray) -> np.ndarray:
    """occluded / (visible + occluded) pixels of each of N 0/1/2 masks (0 for an empty one)."""
    vis = (masks == VISIBLE).reshape(len(masks), -1).sum(1)
    occ = (masks == OCCLUDED).reshape(len(masks), -1).sum(1)
    return occ / np.maximum(vis + occ, 1)


def posterior_table(hidden: np.ndarray, p_true: np.ndarray, top_right: np.ndarray,
                    found: np.ndarray, bins: tuple[float, ...] = HIDDEN_BINS) -> list[dict]:
    """Per bin of the hidden fraction (the last bin includes its upper edge): the objects, the
    mean probability of their true class, the shares above 0.5 and above 0.05 (the metric's
    score threshold), the share whose most probable class is the true one, and the share that
    the robot's kept detections find (`found`, of `found_by_kept`)."""
    hidden, p_true, top_right, found = map(np.asarray, (hidden, p_true, top_right, found))
    rows = []
    for k, (lo, hi) in enumerate(zip(bins[:-1], bins[1:])):
        last = k == len(bins) - 2
        sel = (hidden >= lo) & ((hidden <= hi) if last else (hidden < hi))
        n = int(sel.sum())
        rows.append({"hidden_from": lo, "hidden_to": hi, "objects": n,
                     "p_true_mean": float(p_true[sel].mean()) if n else float("nan"),
                     "p_true_over_0.5": float((p_true[sel] > 0.5).mean()) if n else float("nan"),
                     "p_true_over_0.05": float((p_true[sel] > 0.05).mean()) if n else float("nan"),
                     "top_class_right": float(top_right[sel].mean()) if n else float("nan"),
                     "found_by_kept": float(found[sel].mean()) if n else float("nan")})
    return rows


def right_class_on_object(pred: dict, gt_labels: np.ndarray, gt_masks: np.ndarray,
                          iou_thresh: float = MATCH_IOU) -> np.ndarray:
    """Detections x true objects: the detection has the object's class and lies on it
    (whole-mask IoU >= iou_thresh), as the metric would match them."""
    if len(pred["labels"]) == 0 or len(gt_labels) == 0:
        return np.zeros((len(pred["labels"]), len(gt_labels)), dtype=bool)
    iou = mask_iou(pred["masks"] > 0, gt_masks > 0)
    return (iou >= iou_thresh) & (pred["labels"][:, None] == gt_labels[None])


def found_by(kept: dict, gt_labels: np.ndarray, gt_masks: np.ndarray,
             iou_thresh: float = MATCH_IOU) -> np.ndarray:
    """Per true object: whether a detection of `kept` matches it, as the metric would count
    it found if no other took it first."""
    return right_class_on_object(kept, gt_labels, gt_masks, iou_thresh).any(axis=0)


def true_classes_first(pred: dict, gt_labels: np.ndarray, gt_masks: np.ndarray,
                       iou_thresh: float = MATCH_IOU) -> dict:
    """`pred` with the score of every detection that has a true object's class and lies on it
    (whole-mask IoU >= iou_thresh) raised by 1, so that the robot's filters, which keep the
    higher-scoring of two overlapping detections, keep it (an oracle of the class ranking)."""
    out = dict(pred)
    if len(pred["labels"]) == 0 or len(gt_labels) == 0:
        return out
    right = right_class_on_object(pred, gt_labels, gt_masks, iou_thresh).any(axis=1)
    out["scores"] = pred["scores"] + right.astype(pred["scores"].dtype)
    return out


@torch.no_grad()
def true_box_posteriors(model, img: np.ndarray, boxes: np.ndarray) -> np.ndarray:
    """The box head's class probabilities (N x (1 + n_fg)) on boxes (N x 4, the image's px)."""
    batch, _, scales, _ = model.transform([as_image_tensor(img, model.config.in_channels)], None)
    levels = model.backbone.levels(batch)
    sy, sx = scales[0]
    scaled = torch.as_tensor(boxes, dtype=torch.float32).reshape(-1, 4) * torch.tensor(
        [sy, sx, sy, sx])
    return model.roi_heads.class_probs(levels, scaled).numpy()


def measure(model, dataset: OcclusionDataset, progress: bool = False) -> dict:
    """The three measurements of the module's docstring over every frame of `dataset`."""
    model.eval()
    by_pile = defaultdict(list)
    for i, ref in enumerate(dataset.refs):
        by_pile[ref.pile].append(i)
    hidden, p_true, top_right, found = [], [], [], []
    piles = {name: {} for name in DECODINGS}
    for pile, indices in sorted(by_pile.items()):
        frames = {name: [] for name in DECODINGS}
        for i in indices:
            img, target, _ = dataset[i]
            frame = dataset.frame(i)
            labels, masks = target["labels"].numpy(), target["masks"].numpy()
            boxes = target["boxes"].numpy()
            geometry = (frame["depth"], frame["K"], frame["cam_pose"])
            seen = (masks == VISIBLE).any(axis=(1, 2))  # a wholly hidden object: no evidence
            if seen.any():
                probs = true_box_posteriors(model, img, boxes[seen])
                hidden.append(hidden_fraction(masks[seen]))
                p_true.append(probs[np.arange(int(seen.sum())), labels[seen]])
                top_right.append(probs.argmax(axis=1) == labels[seen])
            as_is = predict_frame(model, img)
            with extra_proposals(model, [boxes]):
                boxed = predict_frame(model, img)
            preds = {"as_is": as_is, "true_boxes": boxed,
                     "true_classes": true_classes_first(as_is, labels, masks)}
            gt = {"labels": labels, "masks": masks}
            for name, pred in preds.items():
                kept = COMPLETED(pred, geometry)
                frames[name].append(({k: kept[k] for k in ("labels", "scores", "masks")}, gt))
                if name == "as_is" and seen.any():
                    found.append(found_by(kept, labels[seen], masks[seen]))
        for name in DECODINGS:
            r = metrics.panoptic_quality(frames[name])
            r.pop("pq_per_class")
            piles[name][pile] = r
        if progress:
            print(f"{pile}: mPQ " + ", ".join(f"{n} {100 * piles[n][pile]['mpq']:.1f}"
                                               for n in DECODINGS), file=sys.stderr)
    cat = (lambda xs: np.concatenate(xs) if xs else np.zeros(0))
    result = {"posterior": posterior_table(cat(hidden), cat(p_true), cat(top_right),
                                           cat(found)),
              "n_frames": len(dataset), "piles": piles}
    for name in DECODINGS:
        result[name] = metrics.mean_over_sequences(list(piles[name].values()))
    mpq = {name: {p: r["mpq"] for p, r in piles[name].items()} for name in DECODINGS}
    for name in DECODINGS[1:]:
        d = metrics.paired_difference(mpq["as_is"], mpq[name])
        result[f"{name}_minus_as_is"] = {"mean": d.mean, "standard_error": d.standard_error,
                                         "piles_higher": d.higher, "piles": d.pairs}
    return result


def _report(result: dict) -> str:
    lines = ["| hidden | objects | p(true class) | over 0.5 | over 0.05 | top class right | "
             "found by the kept detections |", "|---|---|---|---|---|---|---|"]
    for r in result["posterior"]:
        lines.append(f"| {r['hidden_from']:.1f} to {r['hidden_to']:.1f} | {r['objects']} | "
                     f"{r['p_true_mean']:.2f} | {r['p_true_over_0.5']:.2f} | "
                     f"{r['p_true_over_0.05']:.2f} | {r['top_class_right']:.2f} | "
                     f"{r['found_by_kept']:.2f} |")
    lines.append("")
    lines.append(f"mPQ as the robot sees it: {100 * result['as_is']['mpq']:.2f}")
    for name in DECODINGS[1:]:
        d = result[f"{name}_minus_as_is"]
        lines.append(f"{name}: {100 * result[name]['mpq']:.2f} (mDQ {100 * result[name]['mdq']:.1f}), "
                     f"{100 * d['mean']:+.2f} ± {100 * d['standard_error']:.2f} paired by pile, "
                     f"higher on {d['piles_higher']} of {d['piles']}")
    lines.append(f"{result['n_frames']} frames; figures in %, mean over piles")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = Parser(prog="python -m tools.recall",
               description="Where the detector's recall is lost.")
    p.add_argument("--checkpoint", type=Path, default=SHIPPED_CHECKPOINT,
                   help="a trained model (default: the one shipped in the package)")
    p.add_argument("--data", required=True, type=Path, help="dataset directory")
    p.add_argument("--piles", nargs="*", help="pile folder names (default: all)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    args = p.parse_args(argv)
    apply_threads(p, args.threads)
    try:
        model, class_names, _ = load_model(args.checkpoint)
        if read_class_names(args.data) != class_names:
            raise ValueError(f"{args.data}/class_names.txt differs from the checkpoint's "
                             f"{len(class_names)} class names")
        dataset = OcclusionDataset(args.data, piles=args.piles, rgbd=model.config.rgbd)
        frame = dataset.frame(0) if len(dataset) else {}
        if not all(k in frame for k in ("depth", "K", "cam_pose")):
            raise ValueError(f"{args.data}: the frames need depth, K and cam_pose (the masks "
                             "are completed as the robot's are)")
    except (CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"tools.recall: error: {e}", file=sys.stderr)
        return 2
    model.set_inference(proposals=ROBOT_PROPOSALS, mask_mirrors=ROBOT_MASK_MIRRORS)
    model.predict_semantic = False
    result = measure(model, dataset, progress=not args.json)
    result["checkpoint"], result["data"] = str(args.checkpoint), str(args.data)
    print(json.dumps(json_safe(result)) if args.json else _report(result))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
