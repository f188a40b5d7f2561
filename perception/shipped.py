"""Where the trained model that ships with the package lies, what it was trained on, and
whether the robot completes its masks.

Nothing here loads torch, so that the planner can name the robot's defaults without it."""
from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
SHIPPED_CHECKPOINT = WEIGHTS_DIR / "occlusion_segmentation.pt"
SHIPPED_METRICS = WEIGHTS_DIR / "test_metrics.json"  # its figures on the held-out test set
# The robot completes its masks from the objects' models fitted to the depth image
# (perception.completion): truer occluded masks for a few tens of ms a frame (the figures:
# docs/model_card.md; the picking trials that decided it: records/RESULTS.md, "Over 150 piles").
ROBOT_COMPLETES = True
