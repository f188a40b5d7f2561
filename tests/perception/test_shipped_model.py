"""The model shipped in the package, on piles it has never seen: fresh piles are simulated here,
from a seed far from those of the training and test sets, and scored with the paper's mPQ. A
broken checkpoint, or a broken link anywhere from the simulator's frames to the model's masks,
fails this test. The piles are scored as `perception.evaluate` scores by default, on the
detections the robot keeps (perception/decoding.py): 48.8 on the 60-pile test set, 47.8 on these
three piles (45.0 and 42.9 with every detection scored; stage 6: 48.2 and 44.7). The floor sits
well under that, since three piles vary more (and vary across CPUs: the physics is chaotic), and
well above what an untrained or broken model scores (0) or the first model shipped (24.2 on the
test set, raw). The same detections with their masks completed from the fitted object models,
as the robot's segmenter does, must score higher still."""
import json

import numpy as np
import pytest
import torch

from perception.checkpoint import load_model, read_checkpoint
from perception.data import OcclusionDataset
from perception.decoding import COMPLETED, SCORED
from perception.evaluate import evaluate_decodings
from perception.segmenter import ROBOT_MASK_MIRRORS, ROBOT_PROPOSALS, LearnedSegmenter
from perception.shipped import ROBOT_COMPLETES, SHIPPED_CHECKPOINT, SHIPPED_METRICS
from tools.ship import MAX_SHIPPED_MB, sha256_of
from scenes import generate

FRESH_SEED = 7_000_001  # training piles come from seed 0, test piles from seed 1
FRESH_PILES = 3
FRESH_MPQ_FLOOR = 0.38
# the robot's masks completed from the fitted object models: 47.8 -> 60.0 on these piles (51.6
# before the fits were slid along the objects' axes)
COMPLETION_GAIN_FLOOR = 0.06


@pytest.fixture(scope="module")
def fresh_piles(tmp_path_factory):
    out = tmp_path_factory.mktemp("fresh")
    assert generate.main(["--out", str(out), "--piles", str(FRESH_PILES), "--seed",
                          str(FRESH_SEED), "--workers", "1"]) == 0
    return out


def test_the_shipped_checkpoint_is_small_and_records_how_it_was_made():
    assert SHIPPED_CHECKPOINT.stat().st_size <= MAX_SHIPPED_MB * 2**20
    blob = read_checkpoint(SHIPPED_CHECKPOINT)
    assert "optimizer" not in blob
    assert blob["train_config"]["data"] and 0 < blob["iter"] <= blob["train_config"]["iters"]
    metrics = json.loads(SHIPPED_METRICS.read_text())
    assert metrics["n_piles"] >= 40  # the size of a stable test set
    assert metrics["sha256"] == sha256_of(SHIPPED_CHECKPOINT)  # the figures are of this file
    assert 0.0 < metrics["test"]["mpq"] < metrics["ceiling"]["mpq"] < 1.0
    # and the figures of what the planner sees: the robot's mirrors and proposals, the scored
    # decoding
    assert metrics["robot_mask_mirrors"] == list(ROBOT_MASK_MIRRORS)
    assert metrics["robot_proposals"] == ROBOT_PROPOSALS
    assert 0.0 < metrics["test_robot"]["mpq"] < metrics["ceiling"]["mpq"]
    # the robot completes its masks: its figure is the completed one, and that is the higher
    assert metrics["robot_completes"] is ROBOT_COMPLETES
    if ROBOT_COMPLETES:
        assert (metrics["test_robot"]["mpq"] < metrics["test_robot_completed"]["mpq"]
                < metrics["ceiling"]["mpq"])


@pytest.mark.slow
def test_the_shipped_model_segments_fresh_piles(fresh_piles):
    n = torch.get_num_threads()
    torch.set_num_threads(2)
    try:
        model, _, _ = load_model(SHIPPED_CHECKPOINT)
        results = evaluate_decodings(model, OcclusionDataset(fresh_piles, rgbd=model.config.rgbd),
                                     {"scored": SCORED, "completed": COMPLETED})
    finally:
        torch.set_num_threads(n)
    result, completed = results["scored"], results["completed"]
    assert result["n_frames"] >= 3 * FRESH_PILES
    assert result["mean"]["mpq"] >= FRESH_MPQ_FLOOR, result["mean"]
    # the robot's masks, completed from the fitted object models, score higher
    assert completed["mean"]["mpq"] >= result["mean"]["mpq"] + COMPLETION_GAIN_FLOOR, (
        result["mean"]["mpq"], completed["mean"]["mpq"])


@pytest.mark.slow
def test_the_learned_segmenter_defaults_to_the_shipped_model(fresh_piles):
    # At the robot's score threshold (0.5) this model finds about four objects per frame, nearly
    # always ones that are there (measured on these piles: stage 6, 37 of 37 frames and 159 of
    # 159 right; stage 7, on an AVX2-only machine's 36 frames of them, 36 of 36 and 159 of 159).
    segmenter = LearnedSegmenter()
    assert segmenter.checkpoint == SHIPPED_CHECKPOINT
    dataset = OcclusionDataset(fresh_piles)
    frames_with_any, found, right = 0, 0, 0
    for i in range(len(dataset)):
        img, target, _ = dataset[i]
        frame = dataset.frame(i)
        instances = segmenter.segment(Observation(img, frame["depth"], frame["K"],
                                                  frame["cam_pose"]))
        truth = set(target["labels"].tolist())
        frames_with_any += bool(instances)
        found += len(instances)
        right += sum(inst.label in truth for inst in instances)
        for inst in instances:
            assert inst.visible.shape == img.shape[:2] and not (inst.visible & inst.occluded).any()
            assert np.count_nonzero(inst.visible) > 0
    assert frames_with_any >= 0.9 * len(dataset)
    assert right >= 0.95 * found


class Observation:  # the learned segmenter reads the image, and the completion the camera
    def __init__(self, rgb, depth, K, cam_pose):
        self.rgb, self.depth, self.K, self.cam_pose = rgb, depth, K, cam_pose


def test_the_package_ships_the_model_and_its_test_figures_only():
    """Training logs and other lab records live in records/, outside the wheel."""
    weights = SHIPPED_CHECKPOINT.parent
    assert sorted(p.name for p in weights.iterdir() if not p.name.startswith(".")) == [
        "README.md", SHIPPED_CHECKPOINT.name, SHIPPED_METRICS.name]
