"""The original's detection filters on hand-made instances over a synthetic flat depth image."""
import numpy as np

from perception.types import Instance, mask_bbox
from picker.filters import filter_instances, inside_fraction
from picker.suction_point import BinGeometry
from scenes.camera import Camera

CAM = Camera()
K, POSE = CAM.K, CAM.pose
DEPTH = np.full((CAM.height, CAM.width), 0.95 - 0.03, np.float32)  # a floor 3 cm up
BIN = BinGeometry((0.29, -0.16), (0.71, 0.16), 0.01, 0.14)


def rect(r0, c0, r1, c1):
    m = np.zeros((CAM.height, CAM.width), bool)
    m[r0:r1, c0:c1] = True
    return m


def inst(vis, occ=None, score=1.0, label=1):
    occ = np.zeros_like(vis) if occ is None else occ
    return Instance(label, "x", score, mask_bbox(vis | occ), vis, occ)


def test_inside_fraction_follows_the_bin_walls():
    # The image's centre column is x = 0.5; a pixel is 0.92 / 1039.6 m wide on the floor.
    assert inside_fraction(rect(200, 300, 280, 340), DEPTH, K, POSE, BIN) == 1.0
    # Columns 0-19 lie at x < 0.5 - 300 px · 0.885 mm = 0.234 < 0.29: outside.
    assert inside_fraction(rect(200, 0, 280, 20), DEPTH, K, POSE, BIN) == 0.0
    half = inside_fraction(rect(200, 10, 280, 140), DEPTH, K, POSE, BIN)
    x_wall_col = 319.5 + (0.29 - 0.5) / (0.92 / K[0, 0])  # the wall's column
    assert abs(half - (140 - x_wall_col) / 130) < 0.05


def test_filters_of_the_original():
    a = inst(rect(200, 300, 260, 360))  # fine
    hidden = inst(rect(100, 300, 102, 310), occ=rect(102, 300, 160, 310), label=2)  # 1/30 visible
    outside = inst(rect(200, 0, 280, 20), label=3)
    dup = inst(rect(205, 300, 260, 360), score=0.8, label=4)  # IoU with a > 0.3, lower score
    keep = filter_instances([a, hidden, outside, dup], DEPTH, K, POSE, BIN)
    assert keep == [0]
    # The target is kept however hidden.
    assert filter_instances([a, hidden], DEPTH, K, POSE, BIN, keep_label=2) == [0, 1]
    # The higher score wins the mask NMS whatever the order.
    assert filter_instances([dup, inst(rect(200, 300, 260, 360), score=0.9)],
                            DEPTH, K, POSE, BIN) == [1]
