"""The pipelined look: a frame taken while the arm carries a pick away is looked at only when it
shows the bin as it is when the arm is back; the arm waits for the compute that outlasts its
motion; and what the camera sees of a box, by hand-computed projections."""
import numpy as np
import pytest

from perception.oracle import OracleSegmenter
from picker.arm import bin_image_box, image_box, in_view
from picker.episode import PickResult, TaskSpec, run_task, same_bin
from picker.trials import waited_s
from scenes.camera import Camera
from scenes.cell import CellLayout
from tests.picker.test_picker_episode import TeleportArm, world  # noqa: F401 (a fixture)


class PipelinedArm(TeleportArm):
    """Tells the loop it has left the view either after it took the object away (as the real
    arm does) or, wrongly, before: with the object still in the bin."""

    def __init__(self, world, early: bool):
        super().__init__(world)
        self.early = early

    def execute(self, plan, when_clear=None):
        if self.early:
            when_clear()
        result = super().execute(plan)
        if not self.early:
            when_clear()
        return PickResult(result.sealed, result.held_after_lift, result.motion_s,
                          after_clear_s=1.5)


@pytest.mark.parametrize("early", [False, True])
def test_a_frame_taken_before_the_arm_left_is_refused(world, early):  # noqa: F811
    records = []
    ep = run_task(world, OracleSegmenter(), PipelinedArm(world, early),
                  TaskSpec(max_attempts=10, pipelined=True), records.append)
    assert ep["status"] == "completed" and ep["attempts"] == 3
    first, *later = records
    assert first["look_overlap_s"] == 0.0 and not first["look_stale"]  # nothing before it
    assert all(r["look_overlap_s"] == 1.5 for r in later)
    # taken with the picked object still in the bin, the frame is stale: the loop looks again
    assert [r["look_stale"] for r in later] == [early, early]


def test_the_arm_waits_for_what_outlasts_the_motion():
    plain = {"compute_cpu_s": 1.0}
    assert waited_s(plain) == 1.0
    fresh = {"compute_cpu_s": 1.0, "look_overlap_s": 0.6, "look_stale": False}
    assert waited_s(fresh) == pytest.approx(0.4)
    assert waited_s({**fresh, "look_overlap_s": 1.5}) == 0.0
    # stale: the look on the early frame ran beside the motion, 0.4 s past it, then one more
    assert waited_s({**fresh, "look_stale": True}) == pytest.approx(1.4)
    assert waited_s({**fresh, "compute_s": 0.7}, "compute_s") == pytest.approx(0.1)


def test_same_bin_counts_the_pixels_that_moved():
    a = np.full((100, 100), 0.8, np.float32)
    b = a.copy()
    b[:2, :10] -= 0.02  # 20 pixels of 10,000 moved by 2 cm: 0.2%
    assert same_bin(a, b)
    b[2, :1] -= 0.02
    assert not same_bin(a, b)
    c = a + 0.009  # everything within the tolerance
    c[:50] = 0.0  # holes are not compared
    assert same_bin(a, c)


def test_what_the_camera_sees_of_a_box():
    cam = Camera()  # 0.95 m over (0.5, 0), looking straight down
    K, pose = cam.K, cam.pose
    f, (cx, cy) = K[0, 0], K[:2, 2]
    # a 2 cm square 0.45 m under the camera, centred on its axis: ±0.01 / 0.45 · f about the centre
    u0, v0, u1, v1 = image_box(np.array([[0.49, -0.01, 0.5], [0.51, 0.01, 0.5]]), K, pose)
    assert (u1 - u0) == pytest.approx(2 * 0.01 / 0.45 * f) and (u0 + u1) / 2 == pytest.approx(cx)
    assert (v1 - v0) == pytest.approx(2 * 0.01 / 0.45 * f) and (v0 + v1) / 2 == pytest.approx(cy)
    assert image_box(np.array([[0.5, 0.0, 1.2], [0.5, 0.1, 1.3]]), K, pose) is None  # behind
    region = bin_image_box(CellLayout().source_bin, K, pose)
    assert in_view([((0.45, -0.05, 0.3), (0.55, 0.05, 0.4))], region, K, pose)  # over the bin
    assert not in_view([((0.40, 0.60, 0.3), (0.50, 0.70, 0.4))], region, K, pose)  # beside it
    assert not in_view([((0.40, -0.1, 1.0), (0.6, 0.1, 1.2))], region, K, pose)  # over the lens
    assert in_view([((0.40, 0.60, 0.9), (0.50, 0.70, 1.0))], region, K, pose)  # across its plane
