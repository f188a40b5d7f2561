"""python -m perception.evaluate --data DIR [--checkpoint CKPT] [--mirrors h,v,hv] [--raw | --complete] [--json] [--save-predictions DIR]

mPQ (with mSQ, mDQ, mAP@0.5 and the semantic visible / occluded mIoU) of a checkpoint on a dataset,
per pile and averaged over piles, as the original averaged over videos. The detections scored are
those the robot would keep, with occluded regions under 5% of their object dropped
(`perception.decoding.SCORED`); `--raw` scores the model's detections as they are, as the paper
did; `--complete` completes the kept masks from the objects' fitted models
(`perception.completion`, `perception.decoding.COMPLETED`)."""
from __future__ import annotations

import argparse
import json
import math
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from perception import metrics
from perception.checkpoint import CheckpointError, load_model
from perception.cli import add_dataset_args, apply_threads, check_dataset_args
from perception.coco import dataset_root
from perception.data import OcclusionDataset, boxes_of, read_class_names, semantic_targets
from perception.decoding import COMPLETED, RAW, SCORED, Decoding
from perception.model.occlsegm import MIRRORS
from perception.segmenter import ROBOT_MASK_MIRRORS, ROBOT_PROPOSALS
from perception.shipped import SHIPPED_CHECKPOINT
from scenes.cli import Parser
from scenes.files import replaced_atomically, write_text_atomic

METRIC_KEYS = ("mpq", "msq", "mdq", "map", "msq_vis", "msq_occ", "miou_vis", "miou_occ")


def json_safe(x):
    """NaN -> None, recursively, so that what is written is strict JSON."""
    if isinstance(x, float):
        return None if math.isnan(x) else x
    if isinstance(x, dict):
        return {k: json_safe(v) for k, v in x.items()}
    if isinstance(x, (list, tuple)):
        return [json_safe(v) for v in x]
    return x


def write_json(path: Path, obj) -> None:
    """`obj` as strict, indented JSON, written atomically: a reader sees the old file or the new
    one, never half of one."""
    write_text_atomic(path, json.dumps(json_safe(obj), indent=1) + "\n")


def predict_frame(model, img: np.ndarray) -> dict:
    """The model's prediction of one frame (its image as the model reads it: RGB, or RGB-D), as
    numpy arrays."""
    with torch.no_grad():
        out = model([img])[0]
    pred = {"labels": out["labels"].numpy().astype(np.int32),
            "scores": out["scores"].numpy().astype(np.float32),
            "boxes": out["boxes"].numpy().astype(np.float32),
            "masks": out["masks"].numpy()}
    if "sem_visible" in out:
        pred["sem_visible"] = out["sem_visible"].numpy()
        pred["sem_occluded"] = out["sem_occluded"].numpy().astype(np.uint8)
    return pred


def save_prediction(path: Path, img: np.ndarray, pred: dict) -> None:
    """One npz in the dataset's layout (img, labels, bboxes of the whole masks, masks 0/1/2) plus
    scores, written atomically."""
    bboxes = pred["boxes"].copy()
    nonempty = (pred["masks"] > 0).any(axis=(1, 2))
    if nonempty.any():
        bboxes[nonempty] = boxes_of(pred["masks"][nonempty])
    path.parent.mkdir(parents=True, exist_ok=True)
    rgb = img[..., :3].astype(np.uint8)  # an RGB-D model's image: its colours
    with replaced_atomically(path) as tmp:
        np.savez_compressed(tmp, img=rgb, labels=pred["labels"], bboxes=bboxes,
                            masks=pred["masks"], scores=pred["scores"])


def evaluate_model(model, dataset: OcclusionDataset, progress: bool = False,
                   save_dir: Path | None = None, decoding: Decoding = SCORED) -> dict:
    """Metrics of `model` (eval mode is set here) on every frame of `dataset`, which must read
    the images the model does (`rgbd`), its detections decoded by `decoding`: {"piles": {pile:
    metrics}, "mean": metrics averaged over piles, "n_frames": n, "decoding": its settings}."""
    return evaluate_decodings(model, dataset, {"scored": decoding}, progress, save_dir)["scored"]


def evaluate_decodings(model, dataset: OcclusionDataset, decodings: dict[str, Decoding],
                       progress: bool = False, save_dir: Path | None = None) -> dict[str, dict]:
    """`evaluate_model` for several decodings of the same predictions (one pass of the model
    over the frames): {name: result}. `save_dir` receives the first decoding's predictions."""
    if dataset.rgbd != model.config.rgbd:
        want = "RGB-D" if model.config.rgbd else "RGB"
        raise ValueError(f"the model reads {want} images: build the dataset with "
                         f"rgbd={model.config.rgbd}")
    if not decodings:
        raise ValueError("no decoding to evaluate")
    was_training = model.training
    model.eval()
    by_pile = defaultdict(list)
    for i, ref in enumerate(dataset.refs):
        by_pile[ref.pile].append(i)
    n_fg = model.config.n_fg_class
    semantic = model.semantic_head is not None and model.predict_semantic
    results = {name: {} for name in decodings}
    first = next(iter(decodings))
    bar = tqdm(total=len(dataset), desc="evaluate", disable=not progress, leave=False)
    for pile, indices in sorted(by_pile.items()):
        pq_frames = {name: [] for name in decodings}
        vis_frames, occ_frames = [], []
        for i in indices:
            img, target, ref = dataset[i]
            raw = predict_frame(model, img)
            gt = {"labels": target["labels"].numpy(), "masks": target["masks"].numpy()}
            geometry = None
            if any(d.complete for d in decodings.values()):
                frame = dataset.frame(i)
                if not all(k in frame for k in ("depth", "K", "cam_pose")):
                    raise ValueError(f"{ref.path}: completing the masks needs the frame's "
                                     "depth, K and cam_pose")
                geometry = (frame["depth"], frame["K"], frame["cam_pose"])
            for name, decode in decodings.items():
                pred = decode(raw, geometry)
                pq_frames[name].append(({k: pred[k] for k in ("labels", "scores", "masks")}, gt))
                if save_dir is not None and name == first:
                    save_prediction(Path(save_dir) / ref.pile / ref.path.name, img, pred)
            if semantic:  # the semantic maps are not decoded: the same for every decoding
                vis, occ = semantic_targets(target["labels"], target["masks"], n_fg)
                vis_frames.append((raw["sem_visible"], vis.numpy()))
                occ_frames.append((raw["sem_occluded"], occ.numpy()))
            bar.update(1)
        miou_vis = metrics.visible_miou(vis_frames) if semantic else float("nan")
        miou_occ = metrics.occluded_miou(occ_frames) if semantic else float("nan")
        for name in decodings:
            r = metrics.panoptic_quality(pq_frames[name])
            r.pop("pq_per_class")
            r["miou_vis"], r["miou_occ"] = miou_vis, miou_occ
            results[name][pile] = r
    bar.close()
    model.train(was_training)
    return {name: {"piles": results[name],
                   "mean": metrics.mean_over_sequences(list(results[name].values())),
                   "n_frames": len(dataset), "decoding": decodings[name].to_dict()}
            for name in decodings}


def _table(result: dict) -> str:
    head = f"{'pile':<14}" + "".join(f"{k:>10}" for k in METRIC_KEYS)
    rows = [head]
    for name, r in list(result["piles"].items()) + [("mean", result["mean"])]:
        rows.append(f"{name:<14}" + "".join(
            f"{'-':>10}" if math.isnan(r[k]) else f"{100 * r[k]:>10.1f}" for k in METRIC_KEYS))
    return "\n".join(rows)


def _mirrors(text: str) -> tuple[str, ...]:
    names = tuple(dict.fromkeys(m.strip() for m in text.split(",") if m.strip()))
    unknown = [m for m in names if m not in MIRRORS]
    if unknown or not names:
        raise argparse.ArgumentTypeError(f"unknown mirror {','.join(unknown) or repr(text)}; "
                                         f"valid: {', '.join(MIRRORS)}, comma-separated")
    return names


def _parser() -> Parser:
    p = Parser(prog="python -m perception.evaluate",
               description=__doc__.split("\n")[2])
    p.add_argument("--checkpoint", type=Path, default=SHIPPED_CHECKPOINT,
                   help="a trained model (default: the one shipped in the package)")
    add_dataset_args(p)
    p.add_argument("--piles", nargs="*", help="pile folder names (default: all)")
    p.add_argument("--json", action="store_true", help="print the figures as one JSON object")
    p.add_argument("--save-predictions", type=Path, metavar="DIR",
                   help="write one npz per frame, in the dataset's layout plus scores")
    p.add_argument("--score-thresh", type=float, default=None,
                   help="detection score threshold (default: the checkpoint's, 0.05)")
    p.add_argument("--proposals", type=int, default=None,
                   help="RPN proposals per frame (default: the checkpoint's, 64); the robot's: "
                        f"{ROBOT_PROPOSALS}")
    p.add_argument("--mirrors", type=_mirrors, default=(), metavar="M[,M...]",
                   help="average each mask with those predicted on these mirrors of the image: "
                        f"{', '.join(MIRRORS)} (left-right, top-bottom, both); the robot's: "
                        f"{','.join(ROBOT_MASK_MIRRORS)} (default: none, one pass as the paper)")
    p.add_argument("--flip-masks", action="store_true",
                   help="the same as --mirrors h")
    p.add_argument("--raw", action="store_true",
                   help="score the model's detections as they are, as the paper did (default: "
                        "those the robot keeps, occluded regions under "
                        f"{100 * SCORED.min_occluded_fraction:g}%% of the object dropped)")
    p.add_argument("--complete", action="store_true",
                   help="complete the kept masks from the objects' models fitted to the depth "
                        "image (perception.completion), as the robot's segmenter does")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    return p


def _load(args):
    """The model, its class names and the dataset; ValueError (or the loaders' own errors)
    when they cannot be read or do not go together."""
    model, class_names, _ = load_model(args.checkpoint)
    root = dataset_root(args.coco or args.data, args.images)
    data_names = read_class_names(root)
    dataset = OcclusionDataset(root, piles=args.piles, rgbd=model.config.rgbd)
    if data_names != class_names:
        raise ValueError(f"the class names of {args.coco or args.data} differ from the "
                         f"checkpoint's {len(class_names)}")
    return model, class_names, dataset


def _print(result: dict, args) -> None:
    if args.json:
        print(json.dumps(json_safe(result)))
        return
    print(_table(result))
    how = ("the raw detections" if args.raw else
           "the detections the robot keeps, masks completed from the fitted object models"
           if args.complete else
           "the detections the robot keeps, occluded regions under "
           f"{100 * SCORED.min_occluded_fraction:g}% dropped")
    print(f"{result['n_frames']} frames, {len(result['piles'])} piles, {how}; figures in "
          f"%, mean over piles")


def main(argv=None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    check_dataset_args(p, args)
    if args.complete and args.raw:
        p.error("--complete applies to the detections the robot keeps, not to --raw")
    if args.proposals is not None and args.proposals < 1:
        p.error("--proposals must be >= 1")
    apply_threads(p, args.threads)
    try:
        model, class_names, dataset = _load(args)
    except (CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"perception.evaluate: error: {e}", file=sys.stderr)
        return 2
    mirrors = tuple(dict.fromkeys(args.mirrors + (("h",) if args.flip_masks else ())))
    model.set_inference(score_thresh=args.score_thresh, proposals=args.proposals,
                        mask_mirrors=mirrors)
    if args.save_predictions is not None:
        args.save_predictions.mkdir(parents=True, exist_ok=True)
        write_text_atomic(args.save_predictions / "class_names.txt", "\n".join(class_names) + "\n")
    try:
        result = evaluate_model(model, dataset, progress=not args.json,
                                save_dir=args.save_predictions,
                                decoding=RAW if args.raw else
                                COMPLETED if args.complete else SCORED)
    except ValueError as e:
        print(f"perception.evaluate: error: {e}", file=sys.stderr)
        return 2
    result["checkpoint"] = str(args.checkpoint)
    result["data"] = str(args.coco or args.data)
    result["mask_mirrors"] = list(mirrors)
    result["inference"] = {"proposals": model.rpn.post_nms_test,  # what ran, defaults included
                           "score_thresh": model.roi_heads.score_thresh,
                           "nms_thresh": model.roi_heads.nms_thresh,
                           "max_detections": model.roi_heads.max_detections}
    _print(result, args)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
