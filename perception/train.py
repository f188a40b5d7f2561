"""python -m perception.train --data DIR --out RUN [--lambda 0.25] [--instance-only] [--no-aug]
[--backbone 18] [--iters N] [--seed S] [--resume]

Trains the occlusion segmentation model with SGD (momentum 0.9, weight decay 1e-4), a linear
warm-up and a step schedule, one image per iteration. Losses go to RUN/log.jsonl, checkpoints to
RUN/last.pt (periodic, for --resume) and RUN/best.pt (best validation mPQ on held-out piles)."""
from __future__ import annotations

import json
import math
import sys
import time
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
import torch
from tqdm import tqdm

from perception.augment import augment
from perception.checkpoint import (CheckpointError, load_init_weights, load_torchvision_resnet,
                                   read_checkpoint, save_checkpoint, sha256_of)
from perception.cli import add_dataset_args, apply_threads, check_dataset_args
from perception.coco import dataset_root
from perception.data import OcclusionDataset, list_frames, read_class_names, split_piles
from perception.decoding import RAW
from perception.evaluate import evaluate_model, json_safe, write_json
from perception.model import ModelConfig, OcclusionSegmentationModel
from scenes.cli import Parser
from scenes.files import FolderLocked, folder_lock, write_text_atomic


@dataclass(frozen=True)
class TrainConfig:
    data: str  # a dataset folder of npz piles, or a COCO-amodal annotations file (.json)
    out: str
    val_data: str | None = None  # a separate validation dataset; else piles held out of `data`
    val_fraction: float = 0.25
    iters: int = 20000
    lr: float = 0.02
    momentum: float = 0.9
    weight_decay: float = 1e-4
    warmup_iters: int = 200
    lr_steps: tuple[float, ...] = (0.667, 0.889)  # fractions of iters (the paper: 80, ~107 / 120)
    lr_gamma: float = 0.1
    augment: bool = True
    eval_every: int = 1000
    checkpoint_every: int = 500
    log_every: int = 20
    val_max_frames: int | None = None  # validate on at most this many frames (evenly spread)
    pretrained: str | None = None  # torchvision-layout ResNet state_dict
    init: str | None = None  # a checkpoint of ours to start from: more training for a finished
    # run, in a new run with its own schedule (the configs may differ in INIT_MAY_CHANGE only)
    seed: int = 0
    # bfloat16 autocast of the forward pass (weights, gradients and losses stay float32): 1.5x
    # faster on 2 threads of a CPU with AMX; no gain on CPUs without bfloat16 instructions
    bf16: bool = False
    model: dict = field(default_factory=dict)  # ModelConfig fields
    images: str | None = None  # the images of a COCO `data` (default: the file's folder)

    @property
    def root(self):
        """What the dataset readers take for `data` (`perception.coco.dataset_root`)."""
        return dataset_root(self.data, self.images)

    @property
    def val_root(self):
        return None if self.val_data is None else dataset_root(self.val_data)

    def lr_at(self, it: int) -> float:
        warm = min(1.0, (it + 1) / self.warmup_iters) if self.warmup_iters > 0 else 1.0
        n_steps = sum(it >= int(round(f * self.iters)) for f in self.lr_steps)
        return self.lr * warm * self.lr_gamma ** n_steps


def _frame_order(n: int, seed: int, it: int) -> int:
    """Index of the frame of iteration `it`: a fresh permutation per epoch, from the seed."""
    epoch, k = divmod(it, n)
    return int(np.random.default_rng([seed, epoch]).permutation(n)[k])


def _append_log(path: Path, record: dict) -> None:
    with open(path, "a") as f:
        f.write(json.dumps(json_safe(record)) + "\n")


def _datasets(cfg: TrainConfig, rgbd: bool):
    piles = sorted({r.pile for r in list_frames(cfg.root)})
    aug = augment if cfg.augment else None
    if cfg.val_data is not None:
        train_piles, val_root, val_piles = piles, cfg.val_root, None
    else:
        train_piles, val_piles = split_piles(piles, cfg.val_fraction, cfg.seed)
        val_root = cfg.root
    train_set = OcclusionDataset(cfg.root, piles=train_piles, augment=aug, train=True,
                                 seed=cfg.seed, rgbd=rgbd)
    val_set = None
    if cfg.val_data is not None or val_piles:
        val_set = OcclusionDataset(val_root, piles=val_piles, rgbd=rgbd)
        if cfg.val_max_frames is not None and len(val_set) > cfg.val_max_frames:
            keep = np.linspace(0, len(val_set) - 1, cfg.val_max_frames).round().astype(int)
            val_set.refs = [val_set.refs[i] for i in sorted(set(keep.tolist()))]
    return train_set, val_set, train_piles, val_piles


def train(cfg: TrainConfig, resume: bool = False, progress: bool = True) -> dict:
    """Run (or resume) training; returns {"best_mpq", "best_iter", "iters"}. Every random choice
    derives from cfg.seed and the iteration number, so a resumed run continues the same sequence."""
    return Trainer(cfg, resume).run(progress)


class Trainer:
    """One training run: the model and its optimiser, the data, the run folder's record, and
    the iterations from where the run stands (`run`)."""

    def __init__(self, cfg: TrainConfig, resume: bool = False):
        self.cfg, self.resume, self.out = cfg, resume, Path(cfg.out)
        self.class_names = read_class_names(cfg.root)
        self.model_cfg = ModelConfig(**{"n_fg_class": len(self.class_names) - 1, **cfg.model})
        self._check_classes()
        torch.manual_seed(cfg.seed)
        self.model = OcclusionSegmentationModel(self.model_cfg)
        new_weights = self._initial_weights()
        params = [p for p in self.model.parameters() if p.requires_grad]
        self.opt = torch.optim.SGD(params, lr=cfg.lr, momentum=cfg.momentum,
                                   weight_decay=cfg.weight_decay)
        self.train_set, self.val_set, train_piles, val_piles = _datasets(cfg, self.model_cfg.rgbd)
        self.start, self.best_mpq, self.best_iter = 0, -1.0, -1
        self.last, self.log = self.out / "last.pt", self.out / "log.jsonl"
        self._restore()
        self._write_record(train_piles, val_piles, new_weights)

    def _check_classes(self) -> None:
        cfg, names = self.cfg, self.class_names
        if self.model_cfg.n_fg_class != len(names) - 1:
            raise ValueError(f"model has {self.model_cfg.n_fg_class} classes, {cfg.data} has "
                             f"{len(names) - 1}")
        if cfg.val_data is not None and read_class_names(cfg.val_root) != names:
            raise ValueError(f"{cfg.val_data}'s class names differ from {cfg.data}'s")

    def _initial_weights(self):
        """Pretrained backbone weights, and a checkpoint of ours to start from (`init`, not on
        a resumed run, whose weights come from its last.pt); the weights `init` did not hold."""
        cfg = self.cfg
        if cfg.pretrained:
            load_torchvision_resnet(self.model, Path(cfg.pretrained))
            self.model.backbone.freeze_stem()
        if not cfg.init or self.resume:
            return None
        blob = read_checkpoint(Path(cfg.init))
        if blob["class_names"] != self.class_names:
            raise CheckpointError(f"{cfg.init}: its class names differ from {cfg.data}'s")
        return load_init_weights(self.model, blob, Path(cfg.init))

    def _restore(self) -> None:
        """A resumed run's model, optimiser and place from its last.pt; a fresh run refuses a
        folder that holds one."""
        if self.resume:
            blob = read_checkpoint(self.last)
            if blob["model_config"] != self.model_cfg.to_dict():
                raise CheckpointError(f"{self.last}: its model config differs from this run's "
                                      f"flags")
            self.model.load_state_dict(blob["model"])
            self.opt.load_state_dict(blob["optimizer"])
            self.start, self.best_mpq, self.best_iter = (blob["iter"], blob["best_mpq"],
                                                         blob["best_iter"])
        elif self.last.exists():
            raise FileExistsError(f"{self.out} already holds a run (last.pt): pass --resume to "
                                  f"continue it, or choose another --out")

    def _write_record(self, train_piles, val_piles, new_weights) -> None:
        """The run folder's config.json (a resumed run appends its settings) and its log, cut
        back to the checkpoint a resumed run starts from (what came after is redone)."""
        cfg, out = self.cfg, self.out
        out.mkdir(parents=True, exist_ok=True)
        if self.resume and self.log.exists():
            kept = [line for line in self.log.read_text().splitlines()
                    if line.strip() and json.loads(line).get("iter", 0) <= self.start]
            write_text_atomic(self.log, "".join(line + "\n" for line in kept))
        run_info = {"train_config": json_safe(asdict(cfg)), "train_piles": train_piles,
                    "val_piles": val_piles}
        if cfg.init and not self.resume:  # the file may be replaced later (tools.ship): pin it
            run_info["init_sha256"] = sha256_of(Path(cfg.init))
            run_info["init_new_weights"] = new_weights
        config_path = out / "config.json"
        if not self.resume:
            record = {**run_info, "model_config": self.model_cfg.to_dict()}
        else:  # a resumed run may change its length or speed settings: keep each in the record
            record = json.loads(config_path.read_text()) if config_path.exists() else run_info
            record.setdefault("resumed", []).append(
                {"iter": self.start, "train_config": run_info["train_config"]})
        write_json(config_path, record)

    def run(self, progress: bool = True) -> dict:
        """The iterations left: a step each, the losses logged, validation and checkpoints at
        their intervals."""
        cfg = self.cfg
        self.model.train()
        self._sums, self._n_sum, self._t_log = {}, 0, time.time()
        bar = tqdm(range(self.start, cfg.iters), initial=self.start, total=cfg.iters,
                   desc="train", disable=not progress, mininterval=2.0)
        for it in bar:
            lr = self.step(it)
            done = it + 1
            if self._n_sum and (done % cfg.log_every == 0 or done == cfg.iters):
                bar.set_postfix(loss=f"{self._log_losses(done, lr):.3f}")
            if self.val_set is not None and (done % cfg.eval_every == 0 or done == cfg.iters):
                self._validate(done)
            if done % cfg.checkpoint_every == 0 or done == cfg.iters:
                self.checkpoint(self.last, done)
        bar.close()
        if self.val_set is None:  # nothing to select on: the last model is the one to keep
            self.checkpoint(self.out / "best.pt", cfg.iters)
        return {"best_mpq": self.best_mpq, "best_iter": self.best_iter, "iters": cfg.iters}

    def step(self, it: int) -> float:
        """Iteration `it`: its frame, its learning rate, one SGD step on the frame's losses
        (none on a frame the augmentation left empty, which teaches nothing); the rate."""
        cfg = self.cfg
        # the epoch tells the augmentation which draw to make for this frame
        self.train_set.epoch = it // len(self.train_set)
        img, target, _ = self.train_set[_frame_order(len(self.train_set), cfg.seed, it)]
        torch.manual_seed(cfg.seed * 1_000_003 + it)  # ROI / anchor sampling of this iteration
        lr = cfg.lr_at(it)
        for g in self.opt.param_groups:
            g["lr"] = lr
        if not len(target["labels"]):
            return lr
        with torch.autocast("cpu", dtype=torch.bfloat16, enabled=cfg.bf16):
            losses = self.model([img], [target])
        losses = {k: v.float() for k, v in losses.items()}
        loss = self.model.total_loss(losses)
        if not torch.isfinite(loss):
            raise FloatingPointError(
                f"iteration {it}: loss is {loss.item()} "
                f"({ {k: round(v.item(), 4) for k, v in losses.items()} }); lower --lr")
        self.opt.zero_grad(set_to_none=True)
        loss.backward()
        self.opt.step()
        for k, v in losses.items():
            self._sums[k] = self._sums.get(k, 0.0) + float(v.detach())
        self._sums["loss"] = self._sums.get("loss", 0.0) + float(loss.detach())
        self._n_sum += 1
        return lr

    def _log_losses(self, done: int, lr: float) -> float:
        """The mean losses since the last line, logged; the total's mean."""
        n = self._n_sum
        rec = {"iter": done, "lr": lr, **{k: v / n for k, v in self._sums.items()},
               "sec_per_iter": (time.time() - self._t_log) / n}
        _append_log(self.log, rec)
        self._sums, self._n_sum, self._t_log = {}, 0, time.time()
        return rec["loss"]

    def _validate(self, done: int) -> None:
        """The validation figures logged; best.pt kept when the mPQ is the best yet. Raw
        detections, as every stage of the shipped model was selected."""
        result = evaluate_model(self.model, self.val_set, decoding=RAW)
        mpq = result["mean"]["mpq"]
        _append_log(self.log, {"iter": done, "val": result["mean"]})
        if not math.isnan(mpq) and mpq > self.best_mpq:
            self.best_mpq, self.best_iter = mpq, done
            self.checkpoint(self.out / "best.pt", done)

    def checkpoint(self, path: Path, it: int) -> None:
        save_checkpoint(path, self.model, self.class_names, optimizer=self.opt.state_dict(),
                        iter=it, best_mpq=self.best_mpq, best_iter=self.best_iter,
                        seed=self.cfg.seed, train_config=json_safe(asdict(self.cfg)))


def _model_overrides(items: list[str]) -> dict:
    """--set key=value for any ModelConfig field; values are parsed as JSON when they can be."""
    known = ModelConfig.__dataclass_fields__
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or key not in known:
            raise ValueError(f"--set {item!r}: expected key=value with key one of "
                             f"{', '.join(known)}")
        try:
            v = json.loads(value)
        except json.JSONDecodeError:
            v = value
        out[key] = tuple(v) if isinstance(v, list) else v
    return out


def native_bf16() -> bool:
    """Whether this CPU computes bfloat16 natively. Without it autocast emulates the type: on
    an AVX2-only machine a training iteration took 26 s against 1.2 s in float32."""
    return bool(torch.cpu._is_avx512_bf16_supported() or torch.cpu._is_amx_tile_supported())


def _parser() -> Parser:
    p = Parser(prog="python -m perception.train",
               description="Train the occlusion segmentation model.")
    add_dataset_args(p)
    p.add_argument("--out", required=True, type=Path, help="run directory")
    p.add_argument("--val-data", type=Path, help="validation dataset (default: held-out piles)")
    p.add_argument("--val-fraction", type=float, default=0.25, help="piles held out (0.25)")
    p.add_argument("--lambda", dest="lam", type=float, default=0.25,
                   help="weight of the semantic losses (0.25)")
    p.add_argument("--instance-only", action="store_true",
                   help="lambda = 0: no semantic branch at all")
    p.add_argument("--no-aug", action="store_true", help="no augmentation")
    p.add_argument("--backbone", type=int, default=18, choices=(18, 34, 50), help="ResNet depth")
    p.add_argument("--width", type=int, default=ModelConfig.width,
                   help=f"ResNet width (torchvision: 64; default {ModelConfig.width})")
    p.add_argument("--norm", default="gn", choices=("gn", "bn", "frozen_bn"))
    p.add_argument("--pretrained", type=Path, help="torchvision-layout ResNet state_dict "
                   "(needs --norm frozen_bn and --width 64)")
    p.add_argument("--init", type=Path, help="start from the weights of this checkpoint (same "
                   "model flags, except that --set may change the input size, the mask head, rgbd and "
                   "how ROIs are sampled), "
                   "e.g. to train the shipped model further")
    p.add_argument("--iters", type=int, default=TrainConfig.iters)
    p.add_argument("--lr", type=float, default=TrainConfig.lr)
    p.add_argument("--warmup", type=int, default=TrainConfig.warmup_iters)
    p.add_argument("--eval-every", type=int, default=TrainConfig.eval_every)
    p.add_argument("--checkpoint-every", type=int, default=TrainConfig.checkpoint_every)
    p.add_argument("--val-max-frames", type=int, help="validate on at most N frames")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=VALUE",
                   help="any model config field, e.g. --set min_size=240 --set roi_batch=64")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, help="torch CPU threads")
    p.add_argument("--resume", action="store_true", help="continue RUN/last.pt")
    p.add_argument("--bf16", action="store_true",
                   help="bfloat16 autocast: faster on CPUs with AMX or AVX512-BF16")
    return p


def _check(p: Parser, args) -> None:
    check_dataset_args(p, args)
    for name in ("iters", "eval_every", "checkpoint_every"):
        if getattr(args, name) < 1:
            p.error(f"--{name.replace('_', '-')} must be >= 1")
    if args.lam < 0:
        p.error("--lambda must be >= 0")
    apply_threads(p, args.threads)
    if args.bf16 and not native_bf16():
        print("perception.train: warning: this CPU has no native bfloat16 (AMX or AVX512-BF16); "
              "--bf16 runs many times slower than float32 here (leave it out)", file=sys.stderr)


def _config(args) -> TrainConfig:
    """The run's settings from the command line, the model's checked early (ValueError)."""
    overrides = _model_overrides(args.overrides)
    model = {"depth": args.backbone, "width": args.width, "norm": args.norm,
             "sem_lambda": 0.0 if args.instance_only else args.lam, **overrides}
    try:
        ModelConfig(**{"n_fg_class": 1, **model})  # validates the fields early
    except TypeError as e:
        raise ValueError(f"bad model setting: {e}") from e
    return TrainConfig(data=str(args.coco or args.data), out=str(args.out),
                       images=str(args.images) if args.images else None,
                       val_data=str(args.val_data) if args.val_data else None,
                       val_fraction=args.val_fraction, iters=args.iters, lr=args.lr,
                       warmup_iters=args.warmup, augment=not args.no_aug,
                       eval_every=args.eval_every, checkpoint_every=args.checkpoint_every,
                       val_max_frames=args.val_max_frames,
                       pretrained=str(args.pretrained) if args.pretrained else None,
                       init=str(args.init) if args.init else None,
                       seed=args.seed, bf16=args.bf16, model=model)


def main(argv=None) -> int:
    p = _parser()
    args = p.parse_args(argv)
    _check(p, args)
    try:
        cfg = _config(args)
        for root in filter(None, (cfg.root, cfg.val_root)):
            read_class_names(root)  # a dataset there, before the run folder is made
            list_frames(root)
        args.out.mkdir(parents=True, exist_ok=True)
        with folder_lock(args.out):  # one training run at a time in a run folder
            result = train(cfg, resume=args.resume)
    except (CheckpointError, FileNotFoundError, FileExistsError, NotADirectoryError,
            PermissionError, ValueError, FolderLocked) as e:
        print(f"perception.train: error: {e}", file=sys.stderr)
        return 2
    except FloatingPointError as e:  # diverged: RUN/last.pt still holds the last good state
        print(f"perception.train: error: {e}", file=sys.stderr)
        return 1
    print(json.dumps(json_safe(result)))
    return 0

if __name__ == "__main__":
    raise SystemExit(main())
