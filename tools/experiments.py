"""python -m tools.experiments --train data/train --test data/test --out runs/experiments
[--iters 3000] [--bf16] [--only NAME ...] [--threads 1] [--report]

The paper's perception comparisons (its Tables I-III) on our simulated data: instance-only versus
joint learning, a sweep of the semantic weight lambda, augmentation on and off, and a second
backbone depth. Every run shares one training budget (--iters, one image per iteration, all
training piles, no model selection) and is scored on the held-out test set with the last model.
A budget is its iterations and its arithmetic (--bf16 or float32); the report says when rows
differ in it.

Each finished run leaves OUT/NAME/result.json; an interrupted run resumes from OUT/NAME/last.pt,
and a finished one is skipped, so the whole table can be filled over several sessions.
--report prints the table (mean and spread over seeds) in markdown, with the mPQ ceiling of the
test set (its ground truth scored against itself)."""
from __future__ import annotations

import json
import sys
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from perception.checkpoint import load_model
from perception.cli import apply_threads
from perception.data import OcclusionDataset, read_class_names
from perception.decoding import RAW
from perception.evaluate import evaluate_model, write_json
from perception.metrics import paired_difference
from perception.train import TrainConfig, train
from scenes.cli import Parser
from tools import bounds


@dataclass(frozen=True)
class Experiment:
    name: str
    group: str  # rows of one group differ only in the seed, and are reported as mean +- spread
    sem_lambda: float = 0.25  # 0: instance-only, no semantic branch
    augment: bool = True
    depth: int = 18
    seed: int = 0


# run order: the instance-only versus joint comparison first, as it is the paper's main claim
EXPERIMENTS = (
    Experiment("joint_s0", "joint, lambda 0.25"),
    Experiment("instance_s0", "instance-only", sem_lambda=0.0),
    Experiment("joint_s1", "joint, lambda 0.25", seed=1),
    Experiment("instance_s1", "instance-only", sem_lambda=0.0, seed=1),
    Experiment("lambda1_s0", "joint, lambda 1", sem_lambda=1.0),
    Experiment("lambda0.5_s0", "joint, lambda 0.5", sem_lambda=0.5),
    Experiment("lambda0.1_s0", "joint, lambda 0.1", sem_lambda=0.1),
    Experiment("noaug_s0", "joint, lambda 0.25, no augmentation", augment=False),
    Experiment("resnet34_s0", "joint, lambda 0.25, ResNet-34", depth=34),
)
BY_NAME = {e.name: e for e in EXPERIMENTS}


def train_config(e: Experiment, train_data: Path, out: Path, iters: int,
                 bf16: bool = False) -> TrainConfig:
    """The shared budget: every run trains on all of `train_data` for `iters` iterations with the
    default schedule, and keeps its last model (validation would cost CPU and pick per run)."""
    return TrainConfig(data=str(train_data), out=str(out / e.name), val_fraction=0.0,
                       iters=iters, augment=e.augment, eval_every=iters + 1, seed=e.seed,
                       bf16=bf16,
                       model={"depth": e.depth, "sem_lambda": e.sem_lambda})


def command_of(e: Experiment, args) -> str:
    return (f"python -m tools.experiments --train {args.train} --test {args.test} "
            f"--out {args.out} --iters {args.iters}{' --bf16' if args.bf16 else ''} "
            f"--only {e.name}")


def run_one(e: Experiment, args) -> dict:
    run_dir = args.out / e.name
    done = run_dir / "result.json"
    if done.exists():
        return json.loads(done.read_text())
    cfg = train_config(e, args.train, args.out, args.iters, args.bf16)
    t0 = time.time()
    train(cfg, resume=(run_dir / "last.pt").exists(), progress=not args.quiet)
    train_s = time.time() - t0  # of this session only, when resumed
    model, _, _ = load_model(run_dir / "best.pt")
    t0 = time.time()
    # the raw detections, as the paper scored them: every row of the tables alike
    result = evaluate_model(model, OcclusionDataset(args.test, rgbd=model.config.rgbd),
                            progress=not args.quiet, decoding=RAW)
    record = {"experiment": asdict(e), "iters": args.iters, "bf16": args.bf16,
              "train_data": str(args.train),
              "test_data": str(args.test), "command": command_of(e, args),
              "train_seconds_last_session": round(train_s, 1),
              "eval_seconds": round(time.time() - t0, 1),
              "test": result["mean"], "n_frames": result["n_frames"],
              "pile_mpq": {p: r["mpq"] for p, r in result["piles"].items()}}
    write_json(done, record)
    return record


def ceiling(test: Path) -> dict:
    """The metrics of the test set's ground truth scored against itself: what a perfect model
    would get. The empty-empty rule of the occluded IoU keeps mSQ, and so mPQ, below 1."""
    return bounds.spoiled_metrics(bounds.truth_by_pile(test), None)


def report(out: Path, test: Path) -> str:
    records = []
    for e in EXPERIMENTS:
        path = out / e.name / "result.json"
        if path.exists():
            records.append(json.loads(path.read_text()))
    ceil_path = out / "ceiling.json"
    if not ceil_path.exists():
        out.mkdir(parents=True, exist_ok=True)
        write_json(ceil_path, {"test_data": str(test), "mean": ceiling(test)})
    ceil = json.loads(ceil_path.read_text())["mean"]
    keys = ("mpq", "msq", "mdq", "map", "miou_vis", "miou_occ")
    lines = ["| configuration | seeds | " + " | ".join(keys) + " |",
             "|---|---|" + "---|" * len(keys)]
    groups: dict[str, list[dict]] = {}
    for r in records:
        groups.setdefault(r["experiment"]["group"], []).append(r)
    for group, rs in groups.items():
        cells = []
        for k in keys:
            vals = [100 * r["test"][k] for r in rs if r["test"].get(k) is not None]
            if not vals:
                cells.append("-")
            elif len(vals) == 1:
                cells.append(f"{vals[0]:.1f}")
            else:  # mean +- half the range: with two seeds, the distance to either
                cells.append(f"{np.mean(vals):.1f} ± {(max(vals) - min(vals)) / 2:.1f}")
        seeds = ",".join(str(r["experiment"]["seed"]) for r in rs)
        lines.append(f"| {group} | {seeds} | " + " | ".join(cells) + " |")
    lines.append("| ground truth against itself (ceiling) | - | " + " | ".join(
        "-" if ceil.get(k) is None else f"{100 * ceil[k]:.1f}" for k in keys) + " |")
    budgets = sorted({_budget(r) for r in records})
    if len(budgets) == 1:
        lines.append(f"\n{budgets[0]} each; test set {test} "
                     f"({records[0]['n_frames']} frames); figures in %, mean over piles.")
    elif budgets:
        lines.append("\nThe rows do not share one budget: " + "; ".join(
            f"{r['experiment']['name']} {_budget(r)}" for r in records) + ".")
    lines += paired_differences(records)
    return "\n".join(lines)


def _budget(record: dict) -> str:
    return (f"{record['iters']} iterations"
            f"{' under bfloat16 autocast' if record.get('bf16') else ' in float32'}")


BASELINE_GROUP = "instance-only"


def paired_differences(records: list[dict]) -> list[str]:
    """Each configuration's mPQ minus the instance-only baseline's, pile by pile, for the seeds
    both have: mean, its standard error over piles, and the share of piles where it is higher.
    Pairing by pile removes the piles' own spread, which is much larger than the difference."""
    base = {r["experiment"]["seed"]: r["pile_mpq"] for r in records
            if r["experiment"]["group"] == BASELINE_GROUP}
    lines = []
    for r in records:
        seed, group = r["experiment"]["seed"], r["experiment"]["group"]
        if group == BASELINE_GROUP or seed not in base:
            continue
        d = paired_difference(base[seed], r["pile_mpq"])
        if d.pairs < 2:
            continue
        lines.append(f"| {group} | {seed} | {100 * d.mean:+.2f} ± {100 * d.standard_error:.2f} | "
                     f"{100 * d.higher / d.pairs:.0f}% of {d.pairs} |")
    if lines:
        lines = ["", f"mPQ minus {BASELINE_GROUP}, paired by pile (same seed): mean ± standard "
                 "error, and the piles where it is higher", "",
                 "| configuration | seed | difference | piles higher |", "|---|---|---|---|"] + lines
    return lines


def main(argv=None) -> int:
    p = Parser(prog="python -m tools.experiments",
               description="The paper's perception comparisons, resumable.")
    p.add_argument("--train", required=True, type=Path, help="training dataset")
    p.add_argument("--test", required=True, type=Path, help="held-out test dataset")
    p.add_argument("--out", required=True, type=Path, help="folder of the runs")
    p.add_argument("--iters", type=int, default=3000, help="the shared budget (3000)")
    p.add_argument("--only", nargs="+", metavar="NAME", help=f"run only these: "
                   f"{', '.join(BY_NAME)}")
    p.add_argument("--bf16", action="store_true",
                   help="bfloat16 autocast in training (faster on CPUs with AMX)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    p.add_argument("--report", action="store_true", help="print the table of finished runs")
    p.add_argument("--quiet", action="store_true", help="no progress bars")
    args = p.parse_args(argv)
    if args.iters < 1:
        p.error("--iters must be >= 1")
    unknown = [n for n in args.only or [] if n not in BY_NAME]
    if unknown:
        p.error(f"unknown experiment {', '.join(unknown)}; valid: {', '.join(BY_NAME)}")
    apply_threads(p, args.threads)
    for d in (args.train, args.test):
        if not (d / "class_names.txt").exists():
            print(f"tools.experiments: error: {d} is not a dataset (no class_names.txt); "
                  f"make one with python -m scenes.generate", file=sys.stderr)
            return 2
    if read_class_names(args.train) != read_class_names(args.test):
        print("tools.experiments: error: the training and test sets have different "
              "class names", file=sys.stderr)
        return 2
    if args.report:
        print(report(args.out, args.test))
        return 0
    for e in [BY_NAME[n] for n in args.only] if args.only else EXPERIMENTS:
        record = run_one(e, args)
        print(json.dumps({"experiment": e.name, "mpq": record["test"]["mpq"]}), flush=True)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
