"""python -m scenes.view FRAME.npz --out FILE.png

The frame's RGB beside its instances: visible masks in red, occluded masks in green (the paper's
colours), each labelled with its class name. Also views prediction files written by
`perception.evaluate --save-predictions`, which share the layout."""
from __future__ import annotations

import sys
import zipfile
from pathlib import Path

import cv2
import numpy as np

from scenes.catalog import CLASS_NAMES
from scenes.cli import Parser
from scenes.files import replaced_atomically

VISIBLE_BGR = (0, 0, 255)
OCCLUDED_BGR = (0, 200, 0)


def render_frame(img: np.ndarray, labels: np.ndarray, masks: np.ndarray,
                 class_names=CLASS_NAMES) -> np.ndarray:
    """RGB image (H×2W×3): the frame, and the frame dimmed with every instance's masks over it."""
    base = img[:, :, ::-1].copy()
    over = (base * 0.35).astype(np.uint8)
    # Visible regions tile the image, so the occluded ones (which lie under other objects' visible
    # regions) are drawn second, lighter, with their outlines: both stay readable.
    for value, colour, alpha in ((1, VISIBLE_BGR, 0.5), (2, OCCLUDED_BGR, 0.3)):
        for mask in masks:
            region = mask == value
            over[region] = ((1 - alpha) * over[region] + alpha * np.array(colour)).astype(np.uint8)
            contours, _ = cv2.findContours(region.astype(np.uint8), cv2.RETR_EXTERNAL,
                                           cv2.CHAIN_APPROX_SIMPLE)
            cv2.drawContours(over, contours, -1, colour, 1 + (value == 2))
    for label, mask in zip(labels, masks):
        vis = mask == 1
        if vis.any():
            ys, xs = np.nonzero(vis)
            cy, cx = int(np.median(ys)), int(np.median(xs))
            name = class_names[int(label)] if 0 < int(label) < len(class_names) else str(label)
            cv2.putText(over, name, (max(cx - 40, 0), cy), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (0, 0, 0), 3, cv2.LINE_AA)
            cv2.putText(over, name, (max(cx - 40, 0), cy), cv2.FONT_HERSHEY_SIMPLEX, 0.4,
                        (255, 255, 255), 1, cv2.LINE_AA)
    return np.concatenate([base, over], axis=1)[:, :, ::-1]


def main(argv=None) -> int:
    parser = Parser(prog="python -m scenes.view", description=__doc__.split("\n")[0])
    parser.add_argument("frame", type=Path, help="a frame .npz")
    parser.add_argument("--out", required=True, type=Path, help="PNG to write")
    args = parser.parse_args(argv)
    if args.out.suffix.lower() != ".png":
        parser.error(f"--out must name a .png file, not {args.out}")
    try:
        with np.load(args.frame) as data:
            missing = [k for k in ("img", "labels", "masks") if k not in data.files]
            if missing:
                print(f"scenes.view: error: {args.frame} is not a frame: it has no "
                      f"{', '.join(repr(k) for k in missing)} array (a frame holds img, labels "
                      "and masks)", file=sys.stderr)
                return 2
            img, labels, masks = data["img"], data["labels"], data["masks"]
    except (OSError, ValueError, EOFError, zipfile.BadZipFile):
        # empty, truncated, or not an npz at all (numpy then takes it for a pickle)
        print(f"scenes.view: error: {args.frame} is not a readable frame: give a frame .npz "
              "of a dataset (scenes.generate writes them)", file=sys.stderr)
        return 2
    names = CLASS_NAMES
    names_file = args.frame.parent.parent / "class_names.txt"
    if names_file.exists():
        names = tuple(names_file.read_text().split())
    out = render_frame(img, labels, masks, names)
    try:
        with replaced_atomically(args.out) as tmp:
            if not cv2.imwrite(str(tmp), out[:, :, ::-1]):
                raise OSError("OpenCV wrote nothing")
    except OSError as e:
        print(f"scenes.view: error: cannot write {args.out}: {e}", file=sys.stderr)
        return 2
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
