"""An offscreen video of the cell: the arm, the source bin and the destinations seen from the
side, one frame every `speed / fps` seconds of simulated time, with a caption and an optional
inset drawn over it; encoded by imageio's ffmpeg plugin (its wheel ships the binary). Runs
headless: pybullet's software renderer, no display.

    with VideoRecorder(world, Path("episode.mp4")) as video:
        video.caption = "attempt 0: crayons"
        world.step(240)  # a frame each 1/15 s of simulated time
"""
from __future__ import annotations

import os
from pathlib import Path

import cv2
import numpy as np
import pybullet as pb

VIEW_EYE = (1.2, -1.05, 1.15)  # m, world frame: in front of the cell and to the box's side
VIEW_TARGET = (0.22, 0.0, 0.22)
VIEW_FOV_DEG = 45.0
INSET_SHARE = 0.34  # the inset's width, as a share of the frame's


class VideoRecorder:
    """Records `world` into `path` (an .mp4) from a fixed viewpoint while it steps; the file
    appears, whole, on `close()` (written beside it first)."""

    def __init__(self, world, path: Path, fps: int = 15, speed: float = 1.0,
                 size: tuple[int, int] = (800, 450)):
        import imageio.v2 as imageio

        if fps < 1 or speed <= 0:
            raise ValueError(f"a video needs fps >= 1 and speed > 0, got {fps} and {speed}")
        self.world, self.path, self.size = world, Path(path), size
        self._part = self.path.with_name(self.path.stem + ".part" + self.path.suffix)
        self._writer = imageio.get_writer(self._part, fps=fps, codec="libx264", quality=6,
                                          macro_block_size=2, ffmpeg_log_level="error")
        w, h = size
        self._view = pb.computeViewMatrix(VIEW_EYE, VIEW_TARGET, (0.0, 0.0, 1.0))
        self._projection = pb.computeProjectionMatrixFOV(VIEW_FOV_DEG, w / h, 0.05, 5.0)
        self.caption = ""
        self.inset: np.ndarray | None = None  # an RGB image drawn in the top right corner
        self.frames = 0
        self._period = speed / fps
        self._next = world.sim_time_s
        world.step_hooks.append(self._on_step)

    def _on_step(self, t: float) -> None:
        if t + 1e-9 >= self._next:
            self._writer.append_data(self.frame())
            self.frames += 1
            self._next += self._period

    def frame(self) -> np.ndarray:
        """The view now, captioned, with the inset."""
        w, h = self.size
        rgba = pb.getCameraImage(w, h, self._view, self._projection,
                                 renderer=pb.ER_TINY_RENDERER,
                                 physicsClientId=self.world.client)[2]
        img = np.ascontiguousarray(np.reshape(rgba, (h, w, 4))[:, :, :3], dtype=np.uint8)
        if self.inset is not None:
            iw = int(w * INSET_SHARE)
            ih = int(iw * self.inset.shape[0] / self.inset.shape[1])
            small = cv2.resize(self.inset, (iw, ih), interpolation=cv2.INTER_AREA)
            img[4:4 + ih, w - iw - 4:w - 4] = small
        if self.caption:
            cv2.rectangle(img, (0, h - 28), (w, h), (0, 0, 0), thickness=-1)
            cv2.putText(img, self.caption, (8, h - 9), cv2.FONT_HERSHEY_SIMPLEX, 0.55,
                        (255, 255, 255), 1, cv2.LINE_AA)
        return img

    def close(self) -> None:
        """Finishes the file (or, after a failure, leaves none)."""
        if self._on_step in self.world.step_hooks:
            self.world.step_hooks.remove(self._on_step)
        self._writer.close()
        if self.frames:
            os.replace(self._part, self.path)
        else:
            self._part.unlink(missing_ok=True)

    def __enter__(self) -> "VideoRecorder":
        return self

    def __exit__(self, kind, *_) -> None:
        self.close()
        if kind is not None:
            self.path.unlink(missing_ok=True)
