"""What a segmenter tells the planner: instances with visible and occluded masks."""
from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from scenes.camera import Observation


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


def mask_bbox(mask: np.ndarray) -> tuple[float, float, float, float]:
    """(y1, x1, y2, x2) of a boolean mask, in the dataset's convention: inclusive-exclusive pixel
    bounds, so a single pixel at (r, c) has the box (r, c, r + 1, c + 1). Raises on an empty mask."""
    rows, cols = np.nonzero(np.any(mask, axis=1))[0], np.nonzero(np.any(mask, axis=0))[0]
    if rows.size == 0:
        raise ValueError("mask_bbox of an empty mask")
    return float(rows[0]), float(cols[0]), float(rows[-1] + 1), float(cols[-1] + 1)


class Segmenter(Protocol):
    def segment(self, observation: Observation) -> list[Instance]:
        ...
