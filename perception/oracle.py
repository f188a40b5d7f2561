"""The oracle segmenter: the simulator's ground truth, as a perfect camera model would see it."""
from __future__ import annotations

from perception.types import Instance, mask_bbox
from scenes.observation import Observation


class OracleSegmenter:
    """Every object of the frame with at least one visible pixel, score 1. Fully hidden objects
    are left out: no camera can see them."""

    def segment(self, observation: Observation) -> list[Instance]:
        return [
            Instance(label=t.label, name=t.name, score=1.0, bbox=mask_bbox(t.whole),
                     visible=t.visible.copy(), occluded=t.occluded.copy())
            for t in observation.truth if t.visible.any()
        ]
