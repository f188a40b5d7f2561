"""The Panda as a serial chain of constant transforms and rotations about the joints' z axes:
forward kinematics of many configurations at once, in numpy.

Pinocchio composes one configuration at a time; a path of sixty samples, or the fit of a line
checked at two hundred points, then pays Python's overhead per configuration. Here each joint's
transform is applied to all configurations in one matrix product:

    ⁰T_j = ⁰T_{j−1} · M_j · Rz(q_j)

with M_j the joint's placement in its parent's frame (Pinocchio's `jointPlacements`).
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pinocchio as pin


@dataclass(frozen=True)
class SerialChain:
    placements: tuple[tuple[np.ndarray, np.ndarray], ...]  # (R, p) of joint j in joint j − 1's

    @classmethod
    def from_model(cls, model: pin.Model) -> "SerialChain":
        """The chain of a model whose joints 1..n are revolute about z, each the child of the
        one before (the Panda's arm); ValueError otherwise."""
        joints = range(1, model.njoints)
        if any(model.parents[j] != j - 1 or model.joints[j].shortname() != "JointModelRZ"
               for j in joints):
            raise ValueError("a serial chain of revolute joints about their z axes is needed")
        return cls(tuple((model.jointPlacements[j].rotation.copy(),
                          model.jointPlacements[j].translation.copy()) for j in joints))

    @property
    def nq(self) -> int:
        return len(self.placements)

    def joint_frames(self, qs: np.ndarray) -> list[tuple[np.ndarray, np.ndarray]]:
        """For each joint, the rotations (N×3×3) and origins (N×3) of its frame in the model's
        universe at the N configurations `qs` (N×nq)."""
        qs = np.asarray(qs, dtype=float)
        if qs.ndim != 2 or qs.shape[1] != self.nq:
            raise ValueError(f"joint vectors must be N×{self.nq}, got shape {qs.shape}")
        n = len(qs)
        # the N rotations stacked row-wise (3N × 3): one matrix product per joint for all
        R = np.tile(np.eye(3), (n, 1))
        p = np.zeros((n, 3))
        c_all, s_all = np.repeat(np.cos(qs), 3, axis=0), np.repeat(np.sin(qs), 3, axis=0)
        frames = []
        for j, (R_j, p_j) in enumerate(self.placements):
            p = p + (R @ p_j).reshape(n, 3)
            A = R @ R_j
            c, s = c_all[:, j], s_all[:, j]
            R = np.empty_like(A)  # A · Rz(q_j)
            R[:, 0] = c * A[:, 0] + s * A[:, 1]
            R[:, 1] = c * A[:, 1] - s * A[:, 0]
            R[:, 2] = A[:, 2]
            frames.append((R.reshape(n, 3, 3), p))
        return frames

    def frame(self, qs: np.ndarray, joint: int, placement: pin.SE3
              ) -> tuple[np.ndarray, np.ndarray]:
        """Rotations (N×3×3) and positions (N×3) of a frame fixed to `joint` (1..nq) at
        `placement` in the joint's frame."""
        R, p = self.joint_frames(qs)[joint - 1]
        return p + R @ placement.translation, R @ placement.rotation
