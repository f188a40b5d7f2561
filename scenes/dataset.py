"""Annotated frames of a pile, in the paper's way: observe, take the top object away, observe
again, until the bin is empty. The others stay exactly where they were (no simulation step), as in
the original video annotation, so each object's whole mask is rendered once per pile."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from scenes.observation import ObjectTruth, Observation
from scenes.masks import mask_bbox
from scenes.world import World


@dataclass
class Frame:
    """One annotated frame: the observation and the instances with visible pixels."""

    pile_id: int
    seed: int
    index: int
    observation: Observation
    instances: list[ObjectTruth]

    def arrays(self) -> dict[str, np.ndarray]:
        """The frame in the original npz layout, plus depth, camera and provenance."""
        obs = self.observation
        h, w = obs.depth.shape
        masks = np.zeros((len(self.instances), h, w), np.uint8)
        for k, inst in enumerate(self.instances):
            masks[k][inst.occluded] = 2
            masks[k][inst.visible] = 1
        return {
            "img": obs.rgb,
            "labels": np.array([i.label for i in self.instances], np.int32),
            "bboxes": np.array([mask_bbox(i.whole) for i in self.instances],
                               np.float32).reshape(-1, 4),
            "masks": masks,
            "instance_ids": np.array([i.instance_id for i in self.instances], np.int32),
            "depth": obs.depth,
            "K": obs.K.astype(np.float64),
            "cam_pose": obs.cam_pose.astype(np.float64),
            "pile_id": np.int64(self.pile_id),
            "seed": np.int64(self.seed),
        }


def pile_rng(seed: int, pile_id: int) -> np.random.Generator:
    """The generator of one pile: independent of which worker builds it, or in which order."""
    return np.random.default_rng([seed, pile_id])


def top_object(truth: list[ObjectTruth], heights: dict[int, float]) -> int:
    """The instance a person would take away next: the least occluded visible one, the highest of
    those on a tie."""
    seen = [t for t in truth if t.visible.any()]
    return min(seen, key=lambda t: (round(t.occluded_ratio, 6), -heights[t.instance_id])).instance_id


def pile_frames(world: World, seed: int, pile_id: int, n_objects: int | None = None,
                object_ids: list[int] | None = None):
    """Yields the frames of one pile, the first with every object in the bin."""
    world.spawn_pile(pile_rng(seed, pile_id), n_objects, object_ids)
    whole = world.whole_views()
    index = 0
    while world.objects:
        obs = world.observe(whole_views=whole)
        seen = [t for t in obs.truth if t.visible.any()]
        if not seen:  # whatever is left lies out of the camera's view
            break
        yield Frame(pile_id, seed, index, obs, seen)
        heights = {o.instance_id: world.object_pose(o.instance_id)[2, 3] for o in world.objects}
        gone = top_object(seen, heights)
        world.remove(gone)
        del whole[gone]
        index += 1
