"""Where the trained model that ships with the package lies, and what it was trained on.

Only paths here, so that the planner can name the default model without loading torch."""
from __future__ import annotations

from pathlib import Path

WEIGHTS_DIR = Path(__file__).resolve().parent / "weights"
SHIPPED_CHECKPOINT = WEIGHTS_DIR / "occlusion_segmentation.pt"
SHIPPED_METRICS = WEIGHTS_DIR / "test_metrics.json"  # its figures on the held-out test set
