"""python -m tools.bounds --data DIR [--json]

How hard a test set is for mPQ: the ground truth scored against itself (the ceiling), and against
copies of itself spoiled in one way each, as a model would spoil it:
- thin occluded regions (under 10% of their object's whole mask) left out, since a mask head
  rarely finds a strip a few pixels wide along a contact;
- the occluded region's boundary moved by one or two pixels (eroded or dilated inside the whole
  mask, where dilation takes visible pixels);
- no occluded regions at all.
Detections are perfect in every row but the last (an object that loses its occluded part may no
longer match its whole mask at IoU 0.5)."""
from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Callable

import cv2
import numpy as np

from perception import metrics
from perception.data import OCCLUDED, VISIBLE, OcclusionDataset
from perception.evaluate import json_safe
from scenes.cli import Parser

THIN_OCCLUDED_FRACTION = 0.1  # an occluded region under this share of its whole mask is thin

Spoil = Callable[[np.ndarray], np.ndarray]  # one instance's 0/1/2 mask -> another


def without_thin_occluded(mask: np.ndarray, fraction: float = THIN_OCCLUDED_FRACTION
                          ) -> np.ndarray:
    """The mask with its occluded region removed (set to background) when that region is
    non-empty and smaller than `fraction` of the whole mask."""
    occluded = mask == OCCLUDED
    n = int(occluded.sum())
    if n == 0 or n >= fraction * int((mask > 0).sum()):
        return mask
    out = mask.copy()
    out[occluded] = 0
    return out


def without_occluded(mask: np.ndarray) -> np.ndarray:
    out = mask.copy()
    out[out == OCCLUDED] = 0
    return out


def occluded_boundary_moved(mask: np.ndarray, px: int) -> np.ndarray:
    """The occluded region grown (px > 0) or shrunk (px < 0) by |px| pixels (a square
    neighbourhood; outside the image counts as not occluded), kept inside the whole mask; what
    it leaves or takes is visible."""
    occluded = (mask == OCCLUDED).astype(np.uint8)
    k = np.ones((2 * abs(px) + 1,) * 2, np.uint8)
    if px > 0:
        moved = cv2.dilate(occluded, k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    else:
        moved = cv2.erode(occluded, k, borderType=cv2.BORDER_CONSTANT, borderValue=0)
    whole = mask > 0
    out = np.where(whole, VISIBLE, 0).astype(mask.dtype)
    out[whole & (moved > 0)] = OCCLUDED
    return out


SPOILS: dict[str, Spoil | None] = {
    "ceiling (the truth itself)": None,
    f"thin occluded regions (< {THIN_OCCLUDED_FRACTION:.0%}) left out": without_thin_occluded,
    "occluded boundary 1 px out": lambda m: occluded_boundary_moved(m, 1),
    "occluded boundary 1 px in": lambda m: occluded_boundary_moved(m, -1),
    "occluded boundary 2 px out": lambda m: occluded_boundary_moved(m, 2),
    "no occluded regions at all": without_occluded,
}


def spoiled_frames(truths: list[tuple[np.ndarray, np.ndarray]], spoil: Spoil | None):
    """(prediction, truth) pairs of one pile: each truth (labels, masks) predicted as its spoiled
    copy, every instance with score 1."""
    for labels, masks in truths:
        pred = masks if spoil is None else (
            np.stack([spoil(m) for m in masks]) if len(masks) else masks)
        yield ({"labels": labels, "scores": np.ones(len(labels)), "masks": pred},
               {"labels": labels, "masks": masks})


def truth_by_pile(data: Path) -> dict[str, list[tuple[np.ndarray, np.ndarray]]]:
    """{pile: [(labels, masks) of each frame]} of a dataset's ground truth."""
    dataset = OcclusionDataset(data)
    by_pile: dict[str, list] = {}
    for i, ref in enumerate(dataset.refs):
        _, target, _ = dataset[i]
        by_pile.setdefault(ref.pile, []).append((target["labels"].numpy(),
                                                 target["masks"].numpy()))
    return by_pile


def spoiled_metrics(by_pile: dict[str, list], spoil: Spoil | None) -> dict:
    """The metrics of the truth predicted as its spoiled copy (itself with None), averaged over
    piles."""
    per_pile = []
    for truths in by_pile.values():
        r = metrics.panoptic_quality(spoiled_frames(truths, spoil))
        r.pop("pq_per_class")
        per_pile.append(r)
    return metrics.mean_over_sequences(per_pile)


def bounds(data: Path) -> dict:
    """{row name: metrics averaged over piles} for every row of SPOILS, and the share of the
    instances whose occluded region is thin."""
    by_pile = truth_by_pile(data)
    n_instances = n_thin = 0
    for _, masks in (frame for frames in by_pile.values() for frame in frames):
        occ = (masks == OCCLUDED).sum(axis=(1, 2))
        whole = (masks > 0).sum(axis=(1, 2))
        n_instances += len(masks)
        n_thin += int(((occ > 0) & (occ < THIN_OCCLUDED_FRACTION * whole)).sum())
    rows = {name: spoiled_metrics(by_pile, spoil) for name, spoil in SPOILS.items()}
    return {"data": str(data), "n_frames": sum(len(f) for f in by_pile.values()),
            "n_piles": len(by_pile), "n_instances": n_instances,
            "thin_occluded_share": n_thin / max(n_instances, 1), "rows": rows}


def main(argv=None) -> int:
    p = Parser(prog="python -m tools.bounds",
               description="mPQ of the ground truth, whole and spoiled.")
    p.add_argument("--data", required=True, type=Path, help="dataset directory")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    args = p.parse_args(argv)
    try:
        result = bounds(args.data)
    except (FileNotFoundError, ValueError) as e:
        print(f"tools.bounds: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(json_safe(result)))
        return 0
    keys = ("mpq", "msq_vis", "msq_occ", "mdq")
    print(f"{'ground truth predicted as':<44}" + "".join(f"{k:>9}" for k in keys))
    for name, r in result["rows"].items():
        print(f"{name:<44}" + "".join(f"{100 * r[k]:>9.1f}" for k in keys))
    print(f"{result['n_frames']} frames, {result['n_piles']} piles; "
          f"{result['thin_occluded_share']:.1%} of the {result['n_instances']} instances have a "
          f"thin occluded region")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
