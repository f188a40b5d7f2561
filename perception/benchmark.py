"""python -m perception.benchmark [--checkpoint CKPT] [--data DIR] [--json]

Speed of the default model on this machine: mean milliseconds of LearnedSegmenter.segment per
640 x 480 frame (the planner's latency; floor 250 ms) and seconds per training iteration at the
default input size (one image, SGD step included).

Without --checkpoint the model is untrained, with its score threshold at 0 and at most
--detections detections, so that every stage (box head, mask head, pasting, filters) runs as on
a busy frame; frames come from --data (a dataset directory) or are toy frames. The masks of
dataset frames are completed from the fitted object models as well (perception.completion), as
the robot's are (--no-complete: without); toy frames carry no depth image or camera for it."""
from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from perception.checkpoint import CheckpointError, save_checkpoint
from perception.data import OcclusionDataset, clean_instances, model_image, to_target
from perception.model import ModelConfig, OcclusionSegmentationModel
from perception.segmenter import LearnedSegmenter
from perception.shipped import ROBOT_COMPLETES
from perception.synthetic import toy_frame
from perception.types import ImageFrame
from perception.train import _model_overrides
from scenes.cli import Parser

LATENCY_FLOOR_MS = 250.0
FRAME_SIZE = (480, 640)  # px, the camera's


def _frames(data: Path | None, n: int, seed: int) -> list[dict]:
    if data is not None:
        ds = OcclusionDataset(data)
        idx = np.linspace(0, len(ds) - 1, min(n, len(ds))).round().astype(int)
        return [clean_instances(ds.frame(int(i)), drop_invisible=True) for i in idx]
    rng = np.random.default_rng(seed)
    return [clean_instances(toy_frame(rng, [int(v) for v in rng.choice(40, 8, replace=False) + 1],
                                      size=FRAME_SIZE, side=(100, 220), rim=40), True)
            for _ in range(n)]


def _image_frame(f: dict) -> ImageFrame:
    return ImageFrame(f["img"], f.get("depth"), f.get("K"), f.get("cam_pose"))


def bench_segment(segmenter: LearnedSegmenter, frames: list[dict], repeats: int) -> dict:
    for f in frames[:2]:
        segmenter.segment(_image_frame(f))  # warm-up
    times, counts = [], []
    for _ in range(repeats):
        for f in frames:
            t = time.perf_counter()
            counts.append(len(segmenter.segment(_image_frame(f))))
            times.append(1e3 * (time.perf_counter() - t))
    return {"segment_ms_mean": statistics.fmean(times),
            "segment_ms_median": statistics.median(times),
            "segment_ms_max": max(times), "instances_mean": statistics.fmean(counts),
            "n_calls": len(times)}


def bench_train(config: ModelConfig, frames: list[dict], iters: int) -> dict:
    torch.manual_seed(0)
    model = OcclusionSegmentationModel(config).train()
    opt = torch.optim.SGD(model.parameters(), lr=0.001, momentum=0.9, weight_decay=1e-4)
    times = []
    for i in range(iters + 2):
        f = frames[i % len(frames)]
        t = time.perf_counter()
        image = model_image(f["img"], f.get("depth"), config.rgbd)
        loss = model.total_loss(model([image], [to_target(f)]))
        opt.zero_grad()
        loss.backward()
        opt.step()
        if i >= 2:  # the first iterations allocate
            times.append(time.perf_counter() - t)
    return {"train_s_per_iter_mean": statistics.fmean(times),
            "train_s_per_iter_median": statistics.median(times), "train_iters": len(times)}


def _parser() -> Parser:
    p = Parser(prog="python -m perception.benchmark",
               description=__doc__.split("\n")[2])
    p.add_argument("--checkpoint", type=Path, help="a trained model (default: untrained default)")
    p.add_argument("--data", type=Path, help="dataset directory to take frames from")
    p.add_argument("--frames", type=int, default=8)
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--detections", type=int, default=20,
                   help="untrained model: detections per frame (default 20)")
    p.add_argument("--train-iters", type=int, default=10, help="0 skips the training figure")
    p.add_argument("--threads", type=int, default=2, help="torch CPU threads (default 2)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="untrained model: a model config field other than the default")
    p.add_argument("--json", action="store_true")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--no-mirrors", "--no-flip-masks", action="store_true",
                   help="without the robot's second pass for the masks, on the mirrored image")
    p.add_argument("--complete", action=argparse.BooleanOptionalAction, default=None,
                   help="complete the masks from the fitted object models, as the robot does: "
                        "the default with --data (toy frames carry no camera to complete from)")
    p.add_argument("--proposals", type=int, default=None,
                   help="RPN proposals per frame (default: the robot's)")
    return p


def _check(p: Parser, args) -> None:
    if args.threads < 1 or args.frames < 1 or args.repeats < 1 or args.train_iters < 0:
        p.error("--threads, --frames and --repeats must be >= 1, --train-iters >= 0")
    if args.complete and args.data is None:
        p.error("--complete needs --data: toy frames carry no depth image or camera")
    if args.complete is None:
        args.complete = ROBOT_COMPLETES and args.data is not None
    if args.proposals is not None and args.proposals < 1:
        p.error("--proposals must be >= 1")


def _segmenter(args, tmp: str) -> LearnedSegmenter:
    """The segmenter benchmarked: the checkpoint's, or an untrained model saved into `tmp`
    that keeps every detection, `args.detections` per frame."""
    ckpt = args.checkpoint
    if ckpt is None:
        torch.manual_seed(args.seed)
        model = OcclusionSegmentationModel(ModelConfig(**_model_overrides(args.overrides)))
        ckpt = Path(tmp) / "untrained.pt"
        save_checkpoint(ckpt, model, ["__background__"] + [f"class_{i}" for i in range(1, 41)])
    options = {"mask_mirrors": ()} if args.no_mirrors else {}
    if args.proposals is not None:
        options["proposals"] = args.proposals
    seg = LearnedSegmenter(ckpt, complete=args.complete, **options)
    if args.checkpoint is None:
        seg.model.set_inference(score_thresh=0.0, max_detections=args.detections)
        seg.min_visible_ratio = -1.0  # keep every detection through the filters
    return seg


def _run(args) -> dict:
    frames = _frames(args.data, args.frames, args.seed)
    with tempfile.TemporaryDirectory() as tmp:
        seg = _segmenter(args, tmp)
        result = {"model_config": seg.model.config.to_dict(), "threads": args.threads,
                  "frame_size": list(frames[0]["img"].shape[:2]),
                  "checkpoint": str(args.checkpoint) if args.checkpoint else None,
                  "mask_mirrors": list(seg.model.mask_mirrors), "complete": seg.complete,
                  "proposals": seg.model.rpn.post_nms_test,
                  "cpu": platform.processor() or platform.machine(), "seed": args.seed}
        result.update(bench_segment(seg, frames, args.repeats))
        if args.train_iters:
            result.update(bench_train(seg.model.config, frames, args.train_iters))
    result["load_average_1min"] = os.getloadavg()[0]  # other work on the machine slows it
    result["latency_floor_ms"] = LATENCY_FLOOR_MS
    result["latency_ok"] = result["segment_ms_mean"] < LATENCY_FLOOR_MS
    return result


def _print(result: dict, args) -> None:
    c = result["model_config"]
    masks = (f"averaged with mirrors {','.join(result['mask_mirrors'])} (the robot's)"
             if result["mask_mirrors"] else "not mirrored")
    print(f"model: ResNet-{c['depth']} C4, width {c['width']}, input {c['min_size']}x"
          f"{c['max_size']}, {args.threads} threads, load average "
          f"{result['load_average_1min']:.1f}; masks {masks}"
          f"{', completed from the fitted models' if result['complete'] else ''}")
    print(f"segment: {result['segment_ms_mean']:.1f} ms mean, "
          f"{result['segment_ms_median']:.1f} median, {result['segment_ms_max']:.1f} max per "
          f"{result['frame_size'][1]}x{result['frame_size'][0]} frame "
          f"({result['instances_mean']:.1f} instances; floor {LATENCY_FLOOR_MS:.0f} ms: "
          f"{'ok' if result['latency_ok'] else 'TOO SLOW'})")
    if args.train_iters:
        print(f"train: {result['train_s_per_iter_mean']:.3f} s per iteration mean, "
              f"{result['train_s_per_iter_median']:.3f} median")


def main(argv=None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    _check(p, args)
    torch.set_num_threads(args.threads)
    try:
        result = _run(args)
    except (CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"perception.benchmark: error: {e}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        _print(result, args)
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
