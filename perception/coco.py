"""Datasets in the COCO-amodal layout: one annotations file, images in a folder.

Any source of amodal annotations can train and score the model: an annotation holds a visible
mask and an occluded one (`visible_mask` and `invisible_mask` or `occluded_mask`, as
`scenes.generate` and COCOA write them; or KINS's `i_segm`), or a visible mask and the whole
(amodal) one (`segmentation` or `a_segm`), each as RLE or polygons. The categories are the
dataset's own class list, in the order of their ids. Images group into piles by their `pile_id`
(as our generator writes it) or `video_id`, each image its own pile otherwise: validation holds
out whole piles.

    python -m perception.coco --data DATA --out DIR   # our npz dataset as DIR/annotations.json
                                                      # and DIR/images/<pile>/<frame>.png

`perception.train --coco DIR/annotations.json --images DIR/images` and `perception.evaluate`
read it; on the same frames and seed they train and score as from the npz frames.
"""
from __future__ import annotations

import functools
import json
import sys
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
from pycocotools import mask as rle

from perception.data import OCCLUDED, VISIBLE, FrameRef, boxes_of, list_frames, load_frame
from perception.data import read_class_names
from scenes.cli import Parser
from scenes.files import FolderLocked, folder_lock, write_bytes_atomic, write_text_atomic
from scenes.masks import encode_rle, mask_bbox

VISIBLE_KEYS = ("visible_mask", "i_segm", "inmodal_seg")
OCCLUDED_KEYS = ("invisible_mask", "occluded_mask")
AMODAL_KEYS = ("segmentation", "a_segm", "amodal_seg")


def _decode(segm, h: int, w: int, where: str) -> np.ndarray:
    """A boolean mask from COCO's RLE (counts a string or a list) or polygons."""
    try:
        if isinstance(segm, list):  # polygons
            code = rle.merge(rle.frPyObjects(segm, h, w))
        elif isinstance(segm.get("counts"), list):  # uncompressed RLE
            code = rle.frPyObjects(segm, h, w)
        else:
            counts = segm["counts"]
            code = {"size": segm["size"],
                    "counts": counts.encode("ascii") if isinstance(counts, str) else counts}
        mask = rle.decode(code).astype(bool)
    except (KeyError, TypeError, ValueError, AttributeError) as err:
        raise ValueError(f"{where}: not a COCO mask (RLE or polygons): {err}") from None
    if mask.shape != (h, w):
        raise ValueError(f"{where}: mask of {mask.shape[0]}×{mask.shape[1]}, image {h}×{w}")
    return mask


def _first(ann: dict, keys: tuple[str, ...]):
    return next((ann[k] for k in keys if k in ann), None)


@dataclass(frozen=True)
class CocoSet:
    """A COCO-amodal annotations file and the folder its images' file names are relative to."""

    annotations: Path
    images: Path

    @functools.cached_property
    def _index(self) -> dict:
        try:
            data = json.loads(Path(self.annotations).read_text())
        except FileNotFoundError:
            raise FileNotFoundError(f"{self.annotations}: no such annotations file") from None
        except (json.JSONDecodeError, UnicodeDecodeError) as err:
            raise ValueError(f"{self.annotations}: not JSON ({err})") from None
        if not isinstance(data, dict) or not {"images", "annotations", "categories"} <= set(data):
            raise ValueError(f"{self.annotations}: a COCO file holds images, annotations and "
                             f"categories")
        cats = sorted(data["categories"], key=lambda c: c["id"])
        label = {c["id"]: k + 1 for k, c in enumerate(cats)}
        images = {im["id"]: im for im in data["images"]}
        by_image: dict[int, list] = {i: [] for i in images}
        for ann in data["annotations"]:
            if ann["image_id"] not in images:
                raise ValueError(f"{self.annotations}: annotation {ann.get('id')} names image "
                                 f"{ann['image_id']}, which the file does not hold")
            if ann["category_id"] not in label:
                raise ValueError(f"{self.annotations}: annotation {ann.get('id')} has category "
                                 f"{ann['category_id']}, which the file does not list")
            if _first(ann, VISIBLE_KEYS) is None or (_first(ann, OCCLUDED_KEYS) is None
                                                     and _first(ann, AMODAL_KEYS) is None):
                raise ValueError(f"{self.annotations}: annotation {ann.get('id')} has no amodal "
                                 f"masks (a visible mask, and an occluded or a whole one)")
            by_image[ann["image_id"]].append(ann)
        return {"names": ["__background__"] + [c["name"] for c in cats], "label": label,
                "images": images, "by_image": by_image}

    @property
    def class_names(self) -> list[str]:
        return list(self._index["names"])

    def refs(self) -> list[FrameRef]:
        """The frames, by pile then file name."""
        refs = []
        for image_id, im in self._index["images"].items():
            pile = (f"pile_{im['pile_id']:06d}" if "pile_id" in im else
                    f"video_{im['video_id']}" if "video_id" in im else f"image_{image_id}")
            refs.append(FrameRef(pile, Path(self.images) / im["file_name"], self, image_id))
        return sorted(refs, key=lambda r: (r.pile, str(r.path)))

    def load(self, image_id: int) -> dict:
        """One frame in the layout of `perception.data.load_frame`: the image, and per
        instance its label and its mask (VISIBLE where seen, OCCLUDED where hidden)."""
        im = self._index["images"][image_id]
        path = Path(self.images) / im["file_name"]
        img = cv2.imread(str(path), cv2.IMREAD_COLOR)
        if img is None:
            raise ValueError(f"{path}: no image there (image {image_id} of {self.annotations})")
        img = np.ascontiguousarray(img[..., ::-1])
        h, w = img.shape[:2]
        if (im.get("height", h), im.get("width", w)) != (h, w):
            raise ValueError(f"{path}: {h}×{w}, the annotations say {im['height']}×{im['width']}")
        anns = self._index["by_image"][image_id]
        masks = np.zeros((len(anns), h, w), np.uint8)
        for k, ann in enumerate(anns):
            where = f"{self.annotations}: annotation {ann.get('id')}"
            visible = _decode(_first(ann, VISIBLE_KEYS), h, w, where)
            hidden = _first(ann, OCCLUDED_KEYS)
            occluded = (_decode(hidden, h, w, where) if hidden is not None
                        else _decode(_first(ann, AMODAL_KEYS), h, w, where))
            masks[k][occluded] = OCCLUDED
            masks[k][visible] = VISIBLE
        labels = np.array([self._index["label"][a["category_id"]] for a in anns], np.int64)
        return {"img": img, "labels": labels, "bboxes": boxes_of(masks), "masks": masks}


def dataset_root(data: str | Path, images: str | Path | None = None) -> "Path | CocoSet":
    """What the dataset readers take: a folder of npz piles, or for a .json file a COCO-amodal
    set whose images lie under `images` (default: the file's folder)."""
    data = Path(data)
    if data.suffix.lower() == ".json":
        return CocoSet(data, Path(images) if images is not None else data.parent)
    if images is not None:
        raise ValueError(f"--images goes with a COCO annotations file, not with {data}")
    return data


# -- export -------------------------------------------------------------------------------------

def export(data: Path, out: Path) -> dict:
    """Our npz dataset `data` as a COCO-amodal set in `out`: annotations.json, and each frame's
    image as images/<pile>/<frame>.png (lossless: the same pixels)."""
    names = read_class_names(data)
    images, annotations = [], []
    for image_id, ref in enumerate(list_frames(data), start=1):
        frame = load_frame(ref.path)
        file_name = f"{ref.pile}/{ref.path.stem}.png"
        ok, png = cv2.imencode(".png", np.ascontiguousarray(frame["img"][..., ::-1]))
        (out / "images" / ref.pile).mkdir(parents=True, exist_ok=True)
        write_bytes_atomic(out / "images" / file_name, png.tobytes())
        h, w = frame["img"].shape[:2]
        pile_id = int(ref.pile.split("_")[-1]) if ref.pile.split("_")[-1].isdigit() else image_id
        images.append({"id": image_id, "file_name": file_name, "height": h, "width": w,
                       "pile_id": pile_id})
        for mask, label in zip(frame["masks"], frame["labels"]):
            visible, occluded = mask == VISIBLE, mask == OCCLUDED
            whole = visible | occluded
            if not whole.any():
                continue
            y1, x1, y2, x2 = (int(v) for v in mask_bbox(whole))
            annotations.append({
                "id": len(annotations) + 1, "image_id": image_id, "category_id": int(label),
                "iscrowd": 0, "area": int(whole.sum()), "bbox": [x1, y1, x2 - x1, y2 - y1],
                "segmentation": encode_rle(whole), "visible_mask": encode_rle(visible),
                "invisible_mask": encode_rle(occluded)})
    categories = [{"id": k, "name": n} for k, n in enumerate(names) if k > 0]
    write_text_atomic(out / "annotations.json", json.dumps(
        {"images": images, "annotations": annotations, "categories": categories}))
    return {"images": len(images), "annotations": len(annotations)}


def main(argv=None) -> int:
    p = Parser(prog="python -m perception.coco", description=__doc__.split("\n")[0])
    p.add_argument("--data", required=True, type=Path, help="our dataset directory (npz piles)")
    p.add_argument("--out", required=True, type=Path, help="folder for the COCO-amodal set")
    args = p.parse_args(argv)
    try:
        read_class_names(args.data)
        list_frames(args.data)
        if args.out.exists() and not args.out.is_dir():
            raise ValueError(f"--out {args.out} is not a folder")
        args.out.mkdir(parents=True, exist_ok=True)
        with folder_lock(args.out):
            counts = export(args.data, args.out)
    except (FileNotFoundError, ValueError, FolderLocked) as err:
        print(f"python -m perception.coco: error: {err}", file=sys.stderr)
        return 2
    print(f"{counts['images']} images, {counts['annotations']} annotations: "
          f"{args.out / 'annotations.json'}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
