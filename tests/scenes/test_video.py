"""The offscreen video: a frame every speed/fps of simulated time, a file that decodes to them,
and none left behind by a failed recording."""
from pathlib import Path

import numpy as np
import pytest

from scenes.video import VideoRecorder
from scenes.world import World


def _decoded_frames(path: Path) -> list[np.ndarray]:
    import imageio.v2 as imageio
    with imageio.get_reader(path, format="FFMPEG") as reader:
        return [frame for frame in reader]  # not list(): its length is unknown, inf


def test_a_second_of_simulation_at_10_fps_is_11_frames(tmp_path):
    path = tmp_path / "one_second.mp4"
    with World() as world:
        with VideoRecorder(world, path, fps=10, size=(160, 90)) as video:
            video.caption = "attempt 0: crayons"
            world.step(240)  # frames at 0.0, 0.1, ..., 1.0 s
        assert video.frames == 11 and world.step_hooks == []
    frames = _decoded_frames(path)
    assert len(frames) == 11 and frames[0].shape == (90, 160, 3)
    assert not (tmp_path / "one_second.part.mp4").exists()


def test_twice_the_speed_takes_half_the_frames(tmp_path):
    with World() as world:
        with VideoRecorder(world, tmp_path / "fast.mp4", fps=10, speed=2.0,
                           size=(160, 90)) as video:
            world.step(240)
    assert video.frames == 6


def test_a_recording_that_fails_leaves_no_file(tmp_path):
    path = tmp_path / "broken.mp4"
    with World() as world:
        with pytest.raises(RuntimeError):
            with VideoRecorder(world, path, fps=10, size=(160, 90)):
                world.step(48)
                raise RuntimeError("the episode broke")
    assert list(tmp_path.iterdir()) == []
