"""Exact ground truth: visible masks from the full render, whole (amodal) masks from rendering each
object alone, in a second pybullet client that holds only visual copies of the objects.

An object is occluded where its whole mask is hidden by a surface that lies more than
CONTACT_TIE_M in front of its own. Where two surfaces touch (a face resting on a face, an object
pressed into the bin's floor or wall) the renderer's depth test is a tie that float rounding
breaks, pixel by pixel: without the tolerance, the objects' touching edges are strewn with
occluded dots that no image can show (records/RESULTS.md, "Contact ties in the truth"). Those tie
pixels are neither visible nor occluded for the object that lost them."""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb

from scenes.assets import AssetDir
from scenes.bodies import create_object_body
from scenes.camera import Camera
from scenes.catalog import ObjectSpec

_PARKED = ((0.0, 0.0, -50.0), (0.0, 0.0, 0.0, 1.0))  # out of every camera's view
# m: a surface seen less than this in front of an object's own touches it rather than hides it
# (a contact, not an occlusion: docs/scenes.md); well under the thinnest part of the catalog,
# the ice cube tray's 4 mm walls.
CONTACT_TIE_M = 0.001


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

    def whole_view(self, instance_id: int, position, orientation) -> "WholeView":
        """The object's render with nothing else in the world."""
        body = self._bodies[instance_id]
        pb.resetBasePositionAndOrientation(body, position, orientation, physicsClientId=self.client)
        _, depth, seg = self.camera.render_exact(self.client)
        pb.resetBasePositionAndOrientation(body, *_PARKED, physicsClientId=self.client)
        return WholeView(seg == body, depth)

    def close(self) -> None:
        if pb.isConnected(self.client):
            pb.disconnect(self.client)


@dataclass(frozen=True)
class WholeView:
    """An object rendered alone: its whole (amodal) mask and the depth image (m) of its surface,
    the camera's far plane off it."""

    mask: np.ndarray  # H×W bool
    depth: np.ndarray  # H×W float


def split_masks(segmentation: np.ndarray, depth: np.ndarray, body_id: int, whole: WholeView,
                tie_m: float = CONTACT_TIE_M) -> tuple[np.ndarray, np.ndarray]:
    """(visible, occluded) of one object from the full render's exact `segmentation` and
    `depth`: visible where the full render shows it, occluded where its whole mask is hidden by
    a surface more than `tie_m` (m) in front of its own."""
    visible = segmentation == body_id
    return visible, whole.mask & ~visible & (depth < whole.depth - tie_m)
