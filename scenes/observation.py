"""What a camera frame carries: the images, the camera model, and the simulator's ground truth kept
beside them. Pure numpy: the planner and the segmenters use these without loading a simulator.

Conventions: `K` is in OpenCV's convention (pixel (u, v) has its centre at integer coordinates), and
`cam_pose` is world-from-camera with the camera's axes as OpenCV's: x right, y down, z forward.
Depth is the z coordinate in the camera frame (m), not the length of the ray.
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np


@dataclass(frozen=True)
class ObjectTruth:
    """What the simulator knows of one object of the pile in one frame."""

    instance_id: int  # index of the object in its pile, stable over the pile's frames
    label: int  # catalog id, 1..40
    name: str
    visible: np.ndarray  # H×W bool
    occluded: np.ndarray  # H×W bool: of the whole (amodal) mask, what lies hidden (scenes.truth)

    @property
    def whole(self) -> np.ndarray:
        return self.visible | self.occluded

    @property
    def occluded_ratio(self) -> float:
        n = int(self.visible.sum() + self.occluded.sum())
        return float(self.occluded.sum()) / n if n else 0.0


@dataclass
class Observation:
    """One frame of the camera, with the simulator's ground truth kept beside it. Only the oracle
    segmenter and the outcome classification may read `truth`."""

    rgb: np.ndarray  # H×W×3 uint8
    depth: np.ndarray  # H×W float32, m
    K: np.ndarray  # 3×3
    cam_pose: np.ndarray  # 4×4 world from camera
    truth: list[ObjectTruth] = field(default_factory=list)


def rotation_about(axis: np.ndarray, angle_rad: float) -> np.ndarray:
    """The 3×3 rotation by `angle_rad` about the unit vector `axis` (Rodrigues' formula): how a
    camera's pose is turned off its calibration, and turned back."""
    k = np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    return np.eye(3) + np.sin(angle_rad) * k + (1 - np.cos(angle_rad)) * (k @ k)


def backproject(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray,
                mask: np.ndarray | None = None) -> np.ndarray:
    """World points (N×3) of the pixels of `mask` (all pixels when None)."""
    v, u = np.nonzero(mask) if mask is not None else np.indices(depth.shape).reshape(2, -1)
    return backproject_pixels(depth, K, cam_pose, v, u)


def backproject_pixels(depth: np.ndarray, K: np.ndarray, cam_pose: np.ndarray, v: np.ndarray,
                       u: np.ndarray) -> np.ndarray:
    """World points (N×3) of the pixels at rows v and columns u."""
    z = depth[v, u].astype(np.float64)
    cam = np.stack([(u - K[0, 2]) * z / K[0, 0], (v - K[1, 2]) * z / K[1, 1], z], axis=1)
    return cam @ cam_pose[:3, :3].T + cam_pose[:3, 3]
