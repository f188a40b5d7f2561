"""Exact ground truth: visible masks from the full render, whole (amodal) masks from rendering each
object alone, in a second pybullet client that holds only visual copies of the objects."""
from __future__ import annotations

import numpy as np
import pybullet as pb

from scenes.assets import AssetDir
from scenes.bodies import create_object_body
from scenes.camera import Camera
from scenes.catalog import ObjectSpec

_PARKED = ((0.0, 0.0, -50.0), (0.0, 0.0, 0.0, 1.0))  # out of every camera's view


class AmodalRenderer:
    """Renders objects one at a time, posed as in the physics world, with nothing else around."""

    def __init__(self, camera: Camera, assets: AssetDir):
        self.camera = camera
        self.assets = assets
        self.client = pb.connect(pb.DIRECT)
        self._bodies: dict[int, int] = {}  # instance id -> body of this client

    def add(self, instance_id: int, spec: ObjectSpec) -> None:
        self._bodies[instance_id] = create_object_body(
            self.client, spec, self.assets, *_PARKED, dynamic=False)

    def remove(self, instance_id: int) -> None:
        pb.removeBody(self._bodies.pop(instance_id), physicsClientId=self.client)

    def clear(self) -> None:
        for instance_id in list(self._bodies):
            self.remove(instance_id)

    def whole_mask(self, instance_id: int, position, orientation) -> np.ndarray:
        body = self._bodies[instance_id]
        pb.resetBasePositionAndOrientation(body, position, orientation, physicsClientId=self.client)
        seg = self.camera.segmentation(self.client)
        pb.resetBasePositionAndOrientation(body, *_PARKED, physicsClientId=self.client)
        return seg == body

    def close(self) -> None:
        if pb.isConnected(self.client):
            pb.disconnect(self.client)


def split_masks(segmentation: np.ndarray, body_id: int, whole: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray]:
    """(visible, occluded) of one object: visible where the full render shows it, occluded where
    its whole mask is hidden by something else."""
    visible = segmentation == body_id
    return visible, whole & ~visible
