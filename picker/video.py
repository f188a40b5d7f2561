"""An episode's video: the cell seen from the side (`scenes.video.VideoRecorder`), captioned
with the current attempt (object, the decision's reason, then its outcome), and an inset of the
camera's frame the decision was made on, the chosen object outlined and its suction point
marked. An observer of the task loop (`picker.episode.Observer`)."""
from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np

from scenes.video import VideoRecorder

INSET_OUTLINE_RGB = (0, 229, 255)
INSET_POINT_RGB = (255, 23, 68)


class EpisodeVideo:
    def __init__(self, world, path: Path, fps: int = 15, speed: float = 1.0):
        self.recorder = VideoRecorder(world, path, fps=fps, speed=speed)
        self._attempt = ""

    def planned(self, attempt: int, look, chosen, suction, reason: str) -> None:
        name = chosen.name if chosen is not None else "nothing"
        self._attempt = f"attempt {attempt}: {name} ({reason})"
        self.recorder.caption = self._attempt
        self.recorder.inset = decision_inset(look.obs.rgb, chosen, suction)

    def attempted(self, record: dict) -> None:
        self.recorder.caption = f"{self._attempt} -> {record['outcome']}"

    def close(self) -> None:
        self.recorder.close()


def decision_inset(rgb: np.ndarray, chosen, suction) -> np.ndarray:
    """The camera's frame with the chosen instance outlined and its suction point marked."""
    img = np.ascontiguousarray(rgb[:, :, :3], dtype=np.uint8).copy()
    if chosen is not None:
        contours, _ = cv2.findContours(chosen.visible.astype(np.uint8), cv2.RETR_EXTERNAL,
                                       cv2.CHAIN_APPROX_SIMPLE)
        cv2.drawContours(img, contours, -1, INSET_OUTLINE_RGB, thickness=3)
    if suction is not None:
        r, c = (int(v) for v in suction.pixel)
        cv2.drawMarker(img, (c, r), INSET_POINT_RGB, cv2.MARKER_TILTED_CROSS, markerSize=28,
                       thickness=4)
    return img
