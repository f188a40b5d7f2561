"""What a segmenter tells the planner: instances with visible and occluded masks."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from scenes.observation import Observation
from scenes.masks import mask_bbox  # noqa: F401  (re-exported: part of the interface)

# The original robot's filters on detections, applied by the learned segmenter
# (perception.decoding.robot_filter) and by the planner to any segmenter's output (picker.filters).
MIN_VISIBLE_RATIO = 0.1  # keep instances with visible / (visible + occluded) above this
MASK_NMS_THRESH = 0.3  # of two whose visible masks overlap by a larger IoU, the lower score goes


@dataclass(frozen=True)
class Instance:
    """One detected object: its class, confidence, whole-mask box and its two masks."""

    label: int  # catalog id, 1..40
    name: str
    score: float
    bbox: tuple[float, float, float, float]  # y1, x1, y2, x2 of visible ∪ occluded (px)
    visible: np.ndarray  # H×W bool
    occluded: np.ndarray  # H×W bool

    @property
    def whole(self) -> np.ndarray:
        return self.visible | self.occluded

    @property
    def occluded_ratio(self) -> float:
        """|occluded| / (|visible| + |occluded|); 0 for an empty instance."""
        n_vis, n_occ = int(self.visible.sum()), int(self.occluded.sum())
        return n_occ / (n_vis + n_occ) if n_vis + n_occ else 0.0


class Segmenter(Protocol):
    def segment(self, observation: Observation) -> list[Instance]:
        ...


@dataclass(frozen=True)
class ImageFrame:
    """The part of an Observation a learned segmenter reads, for frames that come from a dataset
    rather than from the simulator: the H×W×3 uint8 image, the H×W float32 depth image (m; RGB-D
    models and the masks' completion read it) and the camera (the completion's): K (3×3) and
    cam_pose (4×4, world from camera)."""

    rgb: np.ndarray
    depth: np.ndarray | None = None
    K: np.ndarray | None = None
    cam_pose: np.ndarray | None = None
