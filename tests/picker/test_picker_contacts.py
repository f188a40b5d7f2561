"""The depth evidence of a neighbour rising above an object's edge, on height maps built by hand
and seen by a camera looking straight down (so a pixel's depth is the camera's height less the
surface's)."""
import numpy as np
import pytest

from perception.types import Instance, mask_bbox
from picker.contacts import neighbour_rise, rises_above

CAMERA_HEIGHT_M = 1.0
K = np.array([[500.0, 0.0, 20.0], [0.0, 500.0, 15.0], [0.0, 0.0, 1.0]])
# camera x along world x, camera y along world -y, viewing axis along world -z
DOWN = np.array([[1.0, 0.0, 0.0, 0.0], [0.0, -1.0, 0.0, 0.0], [0.0, 0.0, -1.0, CAMERA_HEIGHT_M],
                 [0.0, 0.0, 0.0, 1.0]])


def scene(rects_heights, shape=(30, 40), floor_m=0.0):
    """Instances of rectangles (r0, c0, r1, c1) with flat tops at the given heights (m), all
    visible, and the depth image of that height map."""
    height = np.full(shape, floor_m)
    instances = []
    for k, ((r0, c0, r1, c1), h) in enumerate(rects_heights):
        vis = np.zeros(shape, bool)
        vis[r0:r1, c0:c1] = True
        height[vis] = h
        instances.append(Instance(label=k + 1, name=f"obj{k}", score=1.0, bbox=mask_bbox(vis),
                                  visible=vis, occluded=np.zeros(shape, bool)))
    return instances, CAMERA_HEIGHT_M - height


def test_a_higher_neighbour_rises_above_a_lower_one_not_the_reverse():
    # A (0) at 2 cm beside B (1) at 5 cm; C (2) at 9 cm far away from both.
    inst, depth = scene([((5, 2, 25, 15), 0.02), ((5, 15, 25, 28), 0.05),
                         ((0, 34, 8, 40), 0.09)])
    assert neighbour_rise(0, inst, depth, K, DOWN) == pytest.approx(0.03)
    assert neighbour_rise(1, inst, depth, K, DOWN) == 0.0  # B is the higher one: 0, not -3 cm
    assert neighbour_rise(2, inst, depth, K, DOWN) == 0.0  # touches nothing
    assert rises_above(0, inst, depth, K, DOWN) and not rises_above(1, inst, depth, K, DOWN)
    assert not rises_above(0, inst, depth, K, DOWN, rise_m=0.04)


def test_a_neighbour_at_the_same_height_or_barely_touching_does_not_count():
    # Level neighbours: no rise. A neighbour meeting A at a single corner pixel: too little
    # border to judge.
    inst, depth = scene([((5, 2, 25, 15), 0.03), ((5, 15, 25, 28), 0.03)])
    assert neighbour_rise(0, inst, depth, K, DOWN) == pytest.approx(0.0)
    inst, depth = scene([((0, 0, 10, 10), 0.01), ((10, 10, 20, 20), 0.08)])
    assert neighbour_rise(0, inst, depth, K, DOWN) == 0.0
    # the highest of several neighbours counts
    inst, depth = scene([((10, 10, 20, 20), 0.01), ((10, 20, 20, 30), 0.03),
                         ((0, 10, 10, 20), 0.06)])
    assert neighbour_rise(0, inst, depth, K, DOWN) == pytest.approx(0.05)
    # pixels without a depth reading are no surface: a hole in the neighbour's band, which
    # would read as the camera's own height, leaves the rise as it was
    inst, depth = scene([((5, 2, 25, 15), 0.02), ((5, 15, 25, 28), 0.05)])
    depth[5:12, 15:19] = 0.0
    depth[12:14, 15:19] = np.nan
    assert neighbour_rise(0, inst, depth, K, DOWN) == pytest.approx(0.03)
    depth[5:25, 15:19] = 0.0  # the whole band: nothing left to judge
    assert neighbour_rise(0, inst, depth, K, DOWN) == 0.0
    # an instance with no visible pixel has no border
    empty = Instance(label=9, name="none", score=1.0, bbox=(0, 0, 0, 0),
                     visible=np.zeros((30, 40), bool), occluded=np.zeros((30, 40), bool))
    assert neighbour_rise(0, [empty] + inst, depth, K, DOWN) == 0.0
