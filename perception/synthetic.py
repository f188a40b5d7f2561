"""Toy frames in the dataset's format: textured rectangles stacked on one another, with exact
visible and occluded masks by construction. For tests and smoke runs without the simulator."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from perception.data import OCCLUDED, VISIBLE, boxes_of


# A model small enough to learn the toy frames in seconds on one core (192 x 256 input).
TOY_MODEL_CONFIG = {"width": 8, "min_size": 192, "max_size": 256, "anchor_scales": (4.0, 8.0),
                    "rpn_batch": 64, "roi_batch": 64, "rpn_pre_nms_train": 500}

TOY_FLOOR_M = 0.8  # camera to the floor of a toy frame
TOY_LAYER_M = 0.02  # each rectangle's height above the one below


def class_texture(label: int, shape: tuple[int, int]) -> np.ndarray:
    """A class-specific colour with stripes of a class-specific period and direction."""
    rng = np.random.default_rng(1000 + label)
    colour = rng.integers(40, 216, size=3)
    period = 4 + label % 5
    yy, xx = np.indices(shape)
    stripes = ((yy if label % 2 else xx) // period) % 2
    img = colour[None, None, :] + (stripes[..., None] * 40 - 20)
    return np.clip(img, 0, 255).astype(np.uint8)


def toy_frame(rng: np.random.Generator, labels: list[int], size: tuple[int, int] = (192, 256),
              side: tuple[int, int] = (64, 112), rim: int = 32) -> dict:
    """Rectangles of the given classes painted bottom to top (first label lowest), inside a grey
    rim `rim` px wide (clutter, not an instance, like the wall of a bin) painted over everything.
    With a rim, every rectangle reaches under it on one random side, so that every instance, the
    top one included, is partly occluded. Masks: 1 visible, 2 occluded. The depth image (m)
    has the floor at TOY_FLOOR_M, each rectangle TOY_LAYER_M above the one before, and the rim
    above them all."""
    H, W = size
    img = np.full((H, W, 3), 96, dtype=np.uint8)
    img[..., 2] = 128
    depth = np.full((H, W), TOY_FLOOR_M, dtype=np.float32)
    whole = []
    for label in labels:
        h, w = (int(v) for v in rng.integers(side[0], side[1] + 1, size=2))
        y, x = int(rng.integers(rim, H - rim - h + 1)), int(rng.integers(rim, W - rim - w + 1))
        if rim:  # slide it under one side of the rim, by 1/4 to all of the rim's width and at
            # most half its own extent
            under = lambda extent: int(rng.integers(rim // 4, min(rim, extent // 2) + 1))
            where = int(rng.integers(4))
            if where == 0:
                y = rim - under(h)
            elif where == 1:
                y = H - rim - h + under(h)
            elif where == 2:
                x = rim - under(w)
            else:
                x = W - rim - w + under(w)
        m = np.zeros((H, W), dtype=bool)
        m[y:y + h, x:x + w] = True
        img[m] = class_texture(label, (H, W))[m]
        depth[m] = TOY_FLOOR_M - TOY_LAYER_M * (len(whole) + 1)
        whole.append(m)
    cover = np.ones((H, W), dtype=bool)
    cover[rim:H - rim, rim:W - rim] = False
    img[cover] = (160, 160, 160)
    depth[cover] = TOY_FLOOR_M - TOY_LAYER_M * (len(labels) + 1)
    masks = np.zeros((len(labels), H, W), dtype=np.uint8)
    for i in range(len(labels) - 1, -1, -1):  # top first: what lies above hides what is below
        masks[i][whole[i]] = OCCLUDED
        masks[i][whole[i] & ~cover] = VISIBLE
        cover |= whole[i]
    return {"img": img, "labels": np.array(labels, dtype=np.int32), "bboxes": boxes_of(masks),
            "masks": masks, "depth": depth}


def write_toy_dataset(out: Path, n_piles: int, frames_per_pile: int, n_fg: int, seed: int,
                      objects: tuple[int, int] = (3, 4), **kw) -> None:
    """A dataset directory of toy frames (class_names.txt and pile_XXXXXX/frame_XXXX.npz)."""
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    names = ["__background__"] + [f"toy_{i:02d}" for i in range(1, n_fg + 1)]
    (out / "class_names.txt").write_text("\n".join(names) + "\n")
    rng = np.random.default_rng(seed)
    for p in range(n_piles):
        d = out / f"pile_{p:06d}"
        d.mkdir(exist_ok=True)
        for f in range(frames_per_pile):
            n = int(rng.integers(objects[0], objects[1] + 1))
            labels = [int(v) for v in rng.choice(np.arange(1, n_fg + 1), size=n, replace=False)]
            frame = toy_frame(rng, labels, **kw)
            np.savez_compressed(d / f"frame_{f:04d}.npz", pile_id=p, seed=seed, **frame)
