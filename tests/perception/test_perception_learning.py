"""Learning: the model overfits four toy frames to mPQ >= 80 on those frames, with the semantic
branch on and off. CI-sized: a small model on 192 x 256 frames, about a minute per run on one
core. One torch thread: faster than two on a shared 2-core machine, and deterministic."""
import json

import numpy as np
import pytest

from perception.checkpoint import load_model
from perception.data import OcclusionDataset
from perception.decoding import RAW
from perception.evaluate import evaluate_model
from perception.synthetic import TOY_MODEL_CONFIG, write_toy_dataset
from perception.train import TrainConfig, train


@pytest.fixture(scope="module")
def four_frames(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy4")
    write_toy_dataset(root, n_piles=1, frames_per_pile=4, n_fg=8, seed=0, objects=(3, 3))
    return root


def _occluded_iou(model, root) -> float:
    """The IoU of the occluded pixels the semantic head predicts with the truth's, pooled over
    the frames and classes."""
    from perception.data import semantic_targets
    from perception.evaluate import predict_frame
    data = OcclusionDataset(root)
    inter = union = 0
    for i in range(len(data)):
        img, target, _ = data[i]
        pred = predict_frame(model, img)["sem_occluded"].astype(bool)
        truth = semantic_targets(target["labels"], target["masks"], len(pred))[1].numpy() == 1
        inter += int((pred & truth).sum())
        union += int((pred | truth).sum())
    return inter / max(union, 1)


@pytest.mark.slow
@pytest.mark.parametrize("sem_lambda", [0.25, 0.0], ids=["joint", "instance-only"])
def test_overfits_four_frames(four_frames, tmp_path, one_thread, sem_lambda):
    run = tmp_path / "run"
    cfg = TrainConfig(data=str(four_frames), out=str(run), val_data=str(four_frames), iters=1000,
                      lr=0.05, warmup_iters=50, lr_steps=(0.8,), augment=False, eval_every=100,
                      checkpoint_every=500, seed=0,
                      model={**TOY_MODEL_CONFIG, "sem_lambda": sem_lambda})
    result = train(cfg, progress=False)
    # the kept checkpoint, reloaded from disk and scored afresh, reaches the bar
    model, names, blob = load_model(run / "best.pt")
    assert (model.semantic_head is None) == (sem_lambda == 0)
    assert blob["iter"] == result["best_iter"]
    # validation scores the raw detections; the robot's filters keep the learned ones
    scores = evaluate_model(model, OcclusionDataset(four_frames), decoding=RAW)["mean"]
    assert scores["mpq"] == pytest.approx(result["best_mpq"])
    scored = evaluate_model(model, OcclusionDataset(four_frames))["mean"]
    assert scored["mpq"] >= 0.80, scored
    print(f"\nmPQ {scores['mpq']:.3f} at iteration {result['best_iter']}")
    assert scores["mpq"] >= 0.80, scores
    if sem_lambda:
        assert scores["miou_vis"] >= 0.5, scores
        # the occluded channels predict occlusion where there is some: 0.77 here, where the
        # loss averaged over every pixel and channel, the rare occluded ones weighing nothing,
        # gave 0.29 (and, on the cell's 40 classes, an empty prediction)
        assert _occluded_iou(model, four_frames) >= 0.6
    else:
        assert np.isnan(scores["miou_vis"])
    # the log holds every loss and the validation figures
    log = [json.loads(line) for line in (run / "log.jsonl").read_text().splitlines()]
    losses = [r for r in log if "loss" in r]
    vals = [r for r in log if "val" in r]
    assert len(vals) == 10 and vals[-1]["iter"] == 1000
    assert losses[-1]["loss"] < 0.25 * losses[0]["loss"]
    assert ("loss_sem_vis" in losses[0]) == (sem_lambda > 0)
