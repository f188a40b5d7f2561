"""python -m tools.ship --run RUN --test DIR [--checkpoint best.pt]

Makes a training run's model the one the package ships: writes perception/weights/
occlusion_segmentation.pt (the weights in half precision, model config, class names and training
record, without the optimizer state) and test_metrics.json (its figures on the held-out test set, beside the
ground truth's ceiling there), both atomically. `test` holds the figures of `perception.evaluate`'s
default decoding, `test_raw` those of the raw detections, both of one pass of the model as the
paper evaluated; `test_robot` those of the default decoding with the robot's mirrored masks and
proposals (`perception.segmenter.ROBOT_MASK_MIRRORS`, `ROBOT_PROPOSALS`), what the planner
sees, and `test_robot_completed` those masks completed from the fitted object models as well
(`COMPLETED`), what it sees with `--complete`. Frames without the camera (toy sets) leave that
one null."""
from __future__ import annotations

import copy
import json
import sys
import time
from pathlib import Path

from perception.checkpoint import (CheckpointError, load_model, read_checkpoint, save_checkpoint,
                                   sha256_of)
from perception.cli import apply_threads
from perception.data import OcclusionDataset, read_class_names
from perception.decoding import COMPLETED, RAW, SCORED
from perception.evaluate import evaluate_decodings, write_json
from perception.segmenter import ROBOT_MASK_MIRRORS, ROBOT_PROPOSALS
from perception.shipped import ROBOT_COMPLETES, SHIPPED_CHECKPOINT, SHIPPED_METRICS
from scenes.cli import Parser
from tools.experiments import ceiling

MAX_SHIPPED_MB = 50.0  # what a package may carry


def _init_record(train_config: dict, run_config: dict, metrics_path: Path) -> dict | None:
    """Where the run's weights started (`perception.train --init`): the file and its sha256 (as
    the run recorded it when it began, else as the file is now), and, when that was the model
    shipped until now or the run checkpoint it was made from, that model's record, so that the
    shipped model's whole training history stays beside it. Read before `metrics_path` is
    overwritten."""
    init = train_config.get("init")
    if not init:
        return None
    path = Path(init)
    sha = run_config.get("init_sha256") or (sha256_of(path) if path.exists() else None)
    record = {"path": str(init), "sha256": sha}
    if sha is not None and metrics_path.exists():
        previous = json.loads(metrics_path.read_text())
        if sha in (previous.get("sha256"), previous.get("source_sha256")):
            record["shipped_record"] = previous
    return record


def ship(run: Path, test: Path, checkpoint: str = "best.pt", dest: Path = SHIPPED_CHECKPOINT,
         metrics_path: Path = SHIPPED_METRICS, progress: bool = True) -> dict:
    src = run / checkpoint
    blob = read_checkpoint(src)
    model, class_names, _ = load_model(src)
    if read_class_names(test) != class_names:
        raise ValueError(f"{test}/class_names.txt differs from the checkpoint's class names")
    config_path = run / "config.json"
    run_config = json.loads(config_path.read_text()) if config_path.exists() else {}
    lineage = _init_record(blob.get("train_config") or {}, run_config, metrics_path)
    # Half precision: half the size in the package and in the repository's history; the
    # weights are cast back to float32 as they load, and the figures below are the half copy's.
    save_checkpoint(dest, copy.deepcopy(model).half(), class_names, iter=blob.get("iter"),
                    seed=blob.get("seed"), train_config=blob.get("train_config"),
                    source=str(src), stored_dtype="float16")
    size_mb = dest.stat().st_size / 2**20
    if size_mb > MAX_SHIPPED_MB:
        dest.unlink()
        raise ValueError(f"{src}: {size_mb:.1f} MB is over the {MAX_SHIPPED_MB:.0f} MB a package "
                         f"may carry")
    shipped, _, _ = load_model(dest)
    t0 = time.time()
    test_set = OcclusionDataset(test, rgbd=shipped.config.rgbd)
    results = evaluate_decodings(shipped, test_set, {"scored": SCORED, "raw": RAW},
                                 progress=progress)
    result = results["scored"]
    shipped.set_inference(mask_mirrors=ROBOT_MASK_MIRRORS, proposals=ROBOT_PROPOSALS)
    robot_decodings = {"scored": SCORED}
    if all(k in test_set.frame(0) for k in ("depth", "K", "cam_pose")):
        robot_decodings["completed"] = COMPLETED
    robots = evaluate_decodings(shipped, test_set, robot_decodings, progress=progress)
    robot = robots["scored"]
    completed = robots["completed"]["mean"] if "completed" in robots else None
    record = {"checkpoint": dest.name, "sha256": sha256_of(dest), "size_mb": round(size_mb, 2),
              "source": str(src), "source_sha256": sha256_of(src), "iter": blob.get("iter"),
              "train_config": blob.get("train_config"),
              "val_piles": run_config.get("val_piles"),
              "init": lineage,
              "test_data": str(test), "n_frames": result["n_frames"],
              "n_piles": len(result["piles"]), "test": result["mean"],
              "test_decoding": SCORED.to_dict(), "test_raw": results["raw"]["mean"],
              "test_robot": robot["mean"], "robot_mask_mirrors": list(ROBOT_MASK_MIRRORS),
              "robot_proposals": ROBOT_PROPOSALS,
              "test_robot_completed": completed, "robot_completes": ROBOT_COMPLETES,
              "ceiling": ceiling(test),
              "pile_mpq": {p: r["mpq"] for p, r in result["piles"].items()},
              "eval_seconds": round(time.time() - t0, 1)}
    write_json(metrics_path, record)
    return record


def main(argv=None) -> int:
    p = Parser(prog="python -m tools.ship",
               description="Make a run's model the package's shipped model.")
    p.add_argument("--run", required=True, type=Path, help="training run directory")
    p.add_argument("--test", required=True, type=Path, help="held-out test dataset")
    p.add_argument("--checkpoint", default="best.pt", help="file of the run (best.pt)")
    p.add_argument("--threads", type=int, default=None, help="torch CPU threads")
    args = p.parse_args(argv)
    apply_threads(p, args.threads)
    try:
        record = ship(args.run, args.test, args.checkpoint)
    except (CheckpointError, FileNotFoundError, ValueError) as e:
        print(f"tools.ship: error: {e}", file=sys.stderr)
        return 2
    t, c = record["test"], record["ceiling"]
    print(f"shipped {record['source']} (iter {record['iter']}, {record['size_mb']} MB): "
          f"test mPQ {100 * t['mpq']:.1f} (ceiling {100 * c['mpq']:.1f}, "
          f"{t['mpq'] / c['mpq']:.2f} of it) on {record['n_frames']} frames; with the robot's "
          f"mirrored masks {100 * record['test_robot']['mpq']:.1f}"
          + (f", completed from the fitted models {100 * record['test_robot_completed']['mpq']:.1f}"
             if record["test_robot_completed"] else ""))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
