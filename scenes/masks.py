"""Pure functions on boolean masks, shared by the dataset writer and the segmenters."""
from __future__ import annotations

import numpy as np
from pycocotools import mask as rle


def encode_rle(mask: np.ndarray) -> dict:
    """COCO's run-length encoding of a boolean mask, as JSON takes it (counts a string)."""
    code = rle.encode(np.asfortranarray(np.asarray(mask, np.uint8)))
    return {"size": [int(s) for s in code["size"]], "counts": code["counts"].decode("ascii")}


def mask_bbox(mask: np.ndarray) -> tuple[float, float, float, float]:
    """(y1, x1, y2, x2) of a boolean mask, in the dataset's convention: inclusive-exclusive pixel
    bounds, so a single pixel at (r, c) has the box (r, c, r + 1, c + 1). Raises on an empty mask."""
    rows, cols = np.nonzero(np.any(mask, axis=1))[0], np.nonzero(np.any(mask, axis=0))[0]
    if rows.size == 0:
        raise ValueError("mask_bbox of an empty mask")
    return float(rows[0]), float(cols[0]), float(rows[-1] + 1), float(cols[-1] + 1)
