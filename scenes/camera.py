"""A fixed pinhole RGB-D camera rendered with pybullet's CPU TinyRenderer.

Conventions: `K` is in OpenCV's convention (pixel (u, v) has its centre at integer coordinates), and
`cam_pose` is world-from-camera with the camera's axes as OpenCV's: x right, y down, z forward.
Depth is the z coordinate in the camera frame (m), not the length of the ray.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pybullet as pb


# The OpenGL camera looks along -z with y up; OpenCV's looks along +z with y down.
_GL_FROM_CV = np.diag([1.0, -1.0, -1.0, 1.0])


def intrinsics(width: int, height: int, fov_y_deg: float) -> np.ndarray:
    """K of a pinhole with square pixels whose vertical field of view is `fov_y_deg`."""
    f = (height / 2.0) / np.tan(np.deg2rad(fov_y_deg) / 2.0)
    # pybullet maps the frustum onto pixel edges: the optical axis passes through the corner
    # shared by the four central pixels, at (W/2 - 0.5, H/2 - 0.5) in centre-based coordinates.
    return np.array([[f, 0.0, width / 2.0 - 0.5], [0.0, f, height / 2.0 - 0.5], [0.0, 0.0, 1.0]])


def depth_from_zbuffer(zbuf: np.ndarray, near: float, far: float) -> np.ndarray:
    """Metric z-depth from OpenGL's non-linear depth buffer in [0, 1]."""
    zbuf = np.asarray(zbuf, dtype=np.float64)
    return (far * near / (far - (far - near) * zbuf)).astype(np.float32)


def _look_at(eye, target, up) -> np.ndarray:
    """World-from-camera (OpenCV axes) of a camera at `eye` looking at `target`."""
    eye, target, up = (np.asarray(v, dtype=float) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(-up, z)  # the image's y (down) is -up, and x = y × z
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, y, z, eye
    return pose


@dataclass(frozen=True)
class Camera:
    """A fixed camera. The default hangs 0.95 m above the source bin, looking straight down, the
    image's x along the world's x."""

    width: int = 640  # px
    height: int = 480  # px
    fov_y_deg: float = 26.0
    eye: tuple[float, float, float] = (0.50, 0.0, 0.95)  # m
    target: tuple[float, float, float] = (0.50, 0.0, 0.0)  # m
    up: tuple[float, float, float] = (0.0, 1.0, 0.0)
    near: float = 0.1  # m
    far: float = 2.0  # m
    depth_noise_std: float = 0.0  # m, Gaussian noise added to the depth image

    @property
    def K(self) -> np.ndarray:
        return intrinsics(self.width, self.height, self.fov_y_deg)

    @property
    def pose(self) -> np.ndarray:
        return _look_at(self.eye, self.target, self.up)

    def _matrices(self) -> tuple[list[float], list[float]]:
        view_from_world = _GL_FROM_CV @ np.linalg.inv(self.pose)
        view = view_from_world.T.reshape(-1).tolist()  # pybullet takes column-major matrices
        proj = pb.computeProjectionMatrixFOV(self.fov_y_deg, self.width / self.height,
                                             self.near, self.far)
        return view, list(proj)

    def render(self, client: int, rng: np.random.Generator | None = None
               ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(rgb H×W×3 uint8, depth H×W float32 m, segmentation H×W int32 body ids, -1 empty),
        the depth with the camera's noise (`with_noise`)."""
        rgb, depth, seg = self.render_exact(client)
        return rgb, self.with_noise(depth, rng), seg

    def render_exact(self, client: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """`render` without the depth noise: what the ground truth is drawn from."""
        view, proj = self._matrices()
        _, _, rgba, zbuf, seg = pb.getCameraImage(
            self.width, self.height, view, proj, renderer=pb.ER_TINY_RENDERER,
            physicsClientId=client)
        rgb = np.asarray(rgba, dtype=np.uint8).reshape(self.height, self.width, 4)[..., :3]
        depth = depth_from_zbuffer(np.asarray(zbuf).reshape(self.height, self.width),
                                   self.near, self.far)
        seg = np.asarray(seg, dtype=np.int32).reshape(self.height, self.width)
        # pybullet packs link indices into the high bits when asked; we render body ids only.
        return np.ascontiguousarray(rgb), depth, seg

    def with_noise(self, depth: np.ndarray, rng: np.random.Generator | None) -> np.ndarray:
        """The depth image with the camera's Gaussian noise (`depth_noise_std`) added."""
        if self.depth_noise_std <= 0:
            return depth
        if rng is None:
            raise ValueError("depth noise needs a seeded rng")
        return depth + rng.normal(0.0, self.depth_noise_std, depth.shape).astype(np.float32)
