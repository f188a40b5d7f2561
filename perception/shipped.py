"""Where the trained model that ships with the package lies, what it was trained on, and
whether the robot completes its masks.

Nothing here loads torch, so that the planner can name the robot's defaults without it."""
from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
SHIPPED_CHECKPOINT = WEIGHTS_DIR / "occlusion_segmentation.pt"
SHIPPED_METRICS = WEIGHTS_DIR / "test_metrics.json"  # its figures on the held-out test set
# The robot's masks completed from the objects' models fitted to the depth image
# (perception.completion): test mPQ 49.6 -> 61.2 (65.2 since trusted fits clip the network's
# visible masks; 68.3 against the truth without contact ties), `segment` some 50 ms slower. Over 150 random
# piles the planner's attempt success was the same within chance (97.3% against 97.5%) and its
# double picks halved, but it left more objects in the bin (12.9% against 9.3%), the truer
# masks showing hidden what the network's showed free (records/RESULTS.md, picking "Over 150
# piles").
ROBOT_COMPLETES = True
