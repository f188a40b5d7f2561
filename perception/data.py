"""The dataset of npz frames (one per frame, grouped in pile folders), or of a COCO-amodal
annotations file (`perception.coco.CocoSet`), and the semantic targets derived from its
instance masks."""
from __future__ import annotations

import zipfile
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np
import torch

from perception.types import mask_bbox

VISIBLE, OCCLUDED = 1, 2  # values of the dataset's instance masks; 0 is background
FRAME_KEYS = ("img", "labels", "bboxes", "masks")
OPTIONAL_KEYS = ("depth", "K", "cam_pose")  # read when present: RGB-D models need the depth,
# the planner's depth evidence (picker.contacts) all three


def read_class_names(root) -> list[str]:
    """Line i of class_names.txt names id i; line 0 is __background__. A COCO set's names are
    its categories'."""
    if hasattr(root, "class_names"):
        return root.class_names
    path = Path(root) / "class_names.txt"
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no class_names.txt (is {root} a dataset directory?)")
    names = [line.strip() for line in path.read_text().splitlines() if line.strip()]
    if not names or names[0] != "__background__":
        raise ValueError(f"{path}: line 0 must be __background__")
    return names


def semantic_targets(labels: torch.Tensor, masks: torch.Tensor, n_fg: int
                     ) -> tuple[torch.Tensor, torch.Tensor]:
    """Semantic targets of instance masks (N x H x W, 0/1/2): the visible label map (H x W
    int64, the class of the visible instance, 0 background) and the occluded channels
    (n_fg x H x W uint8, channel c-1 set where an instance of class c is occluded, OR-ed over the
    instances of a class, where the original overwrote one with the next)."""
    labels, masks = torch.as_tensor(labels), torch.as_tensor(masks)
    H, W = masks.shape[-2:]
    vis = torch.zeros((H, W), dtype=torch.int64)
    occ = torch.zeros((n_fg, H, W), dtype=torch.uint8)
    for label, mask in zip(labels.tolist(), masks):
        if not 1 <= label <= n_fg:
            raise ValueError(f"label {label} outside 1..{n_fg}")
        vis[mask == VISIBLE] = label
        occ[label - 1] |= (mask == OCCLUDED).to(torch.uint8)
    return vis, occ


def model_image(rgb: np.ndarray, depth: np.ndarray | None, rgbd: bool) -> np.ndarray:
    """What a model reads of a frame: the H x W x 3 uint8 RGB image, or for an RGB-D model
    (`rgbd`) an H x W x 4 float32 array of R, G, B (0..255) and the depth (m)."""
    if not rgbd:
        return rgb
    if depth is None:
        raise ValueError("this model reads RGB-D images: the frame has no depth image")
    if depth.shape != rgb.shape[:2]:
        raise ValueError(f"depth {depth.shape} does not match the image {rgb.shape[:2]}")
    return np.dstack([rgb.astype(np.float32), depth.astype(np.float32)])


def boxes_of(masks: np.ndarray) -> np.ndarray:
    """Whole-mask boxes (y1, x1, y2, x2) of instance masks, N x 4 float32."""
    return np.array([mask_bbox(m > 0) for m in masks], dtype=np.float32).reshape(-1, 4)


def clean_instances(frame: dict, drop_invisible: bool) -> dict:
    """Drop instances without pixels (or, for training, without visible pixels) and recompute
    the boxes from the whole masks."""
    masks = frame["masks"]
    keep = (masks == VISIBLE).any(axis=(1, 2)) if drop_invisible else (masks > 0).any(axis=(1, 2))
    out = dict(frame)
    out["masks"] = masks[keep]
    out["labels"] = frame["labels"][keep]
    out["bboxes"] = boxes_of(out["masks"])
    return out


def load_frame(path: Path) -> dict:
    """One npz frame; a missing key or a broken file raises a ValueError naming the file."""
    try:
        with np.load(path) as z:
            missing = [k for k in FRAME_KEYS if k not in z.files]
            if missing:
                raise ValueError(f"{path}: missing {', '.join(missing)} (needs {FRAME_KEYS})")
            frame = {k: z[k] for k in FRAME_KEYS + OPTIONAL_KEYS if k in z.files}
    except (OSError, zipfile.BadZipFile, EOFError) as e:
        raise ValueError(f"{path}: not a readable npz frame ({e})") from e
    masks = frame["masks"]
    if masks.ndim != 3 or masks.shape[1:] != frame["img"].shape[:2]:
        raise ValueError(f"{path}: masks {masks.shape} do not match img {frame['img'].shape}")
    frame["labels"] = frame["labels"].astype(np.int64)
    frame["masks"] = masks.astype(np.uint8)
    return frame


@dataclass(frozen=True)
class FrameRef:
    pile: str  # the pile folder's name, e.g. pile_000003
    path: Path
    # the COCO set the frame is an image of (`perception.coco.CocoSet`), and its image id
    coco: Any = field(default=None, compare=False, repr=False)
    image_id: int | None = None

    def load(self) -> dict:
        return load_frame(self.path) if self.coco is None else self.coco.load(self.image_id)


def list_frames(root) -> list[FrameRef]:
    """All frames of a dataset directory, sorted by pile then frame. Hidden folders are skipped:
    `scenes.generate` writes a pile as `.<pile>.partial` and renames it when it is whole. A COCO
    set's frames are its images."""
    if hasattr(root, "refs"):
        refs = root.refs()
        if not refs:
            raise FileNotFoundError(f"{root.annotations}: no images")
        return refs
    root = Path(root)
    if not root.is_dir():
        raise FileNotFoundError(f"{root}: no such dataset directory")
    refs = [FrameRef(p.parent.name, p) for p in sorted(root.glob("*/*.npz"))
            if not p.parent.name.startswith(".")]
    if not refs:
        raise FileNotFoundError(f"{root}: no frames (expected {root}/<pile>/<frame>.npz)")
    return refs


def split_piles(piles: list[str], val_fraction: float, seed: int) -> tuple[list[str], list[str]]:
    """(train, val) pile names; at least one pile each when there are two or more. The split is
    by pile, as the original split by video, so no pile contributes to both."""
    piles = sorted(set(piles))
    if not 0 <= val_fraction < 1:
        raise ValueError(f"val_fraction must be in [0, 1), got {val_fraction}")
    n_val = int(round(len(piles) * val_fraction))
    if val_fraction > 0 and len(piles) >= 2:
        n_val = min(max(n_val, 1), len(piles) - 1)
    order = np.random.default_rng(seed).permutation(len(piles))
    val = sorted(piles[i] for i in order[:n_val])
    return [p for p in piles if p not in val], val


def to_target(frame: dict) -> dict:
    """Torch target of a frame, in the model's layout (the model derives the semantic targets
    from the masks with `semantic_targets`, at the resolution its loss needs)."""
    return {"boxes": torch.from_numpy(frame["bboxes"].astype(np.float32)).reshape(-1, 4),
            "labels": torch.from_numpy(frame["labels"].astype(np.int64)),
            "masks": torch.from_numpy(np.ascontiguousarray(frame["masks"]))}


class OcclusionDataset(torch.utils.data.Dataset):
    """Frames of the given piles; item = (the model's image, target dict, FrameRef): the H x W x
    3 uint8 RGB image, or with `rgbd` the H x W x 4 RGB-D array of `model_image`.

    `augment` is called as augment(frame, rng) with a generator seeded from (seed, epoch, index),
    so a run is reproducible; training drops instances with no visible pixel."""

    def __init__(self, root, piles: list[str] | None = None, augment=None,
                 train: bool = False, seed: int = 0, rgbd: bool = False):
        self.refs = [r for r in list_frames(root) if piles is None or r.pile in piles]
        if not self.refs:
            raise ValueError(f"{root}: no frames in piles {piles}")
        self.augment = augment
        self.train, self.seed, self.epoch, self.rgbd = train, seed, 0, rgbd

    def __len__(self) -> int:
        return len(self.refs)

    def frame(self, index: int) -> dict:
        return self.refs[index].load()

    def __getitem__(self, index: int):
        frame = self.frame(index)
        if self.augment is not None:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            frame = self.augment(frame, rng)
        frame = clean_instances(frame, drop_invisible=self.train)
        try:
            image = model_image(frame["img"], frame.get("depth"), self.rgbd)
        except ValueError as e:
            raise ValueError(f"{self.refs[index].path}: {e}") from e
        return image, to_target(frame), self.refs[index]
