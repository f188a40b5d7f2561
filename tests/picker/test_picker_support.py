"""Support relations on hand-built scenes: boxes ray-cast into a pinhole camera looking down, so
that the depth image and the visible and occluded masks are exact and independent of the
simulator. Each case states, by construction, what rests on what."""
from dataclasses import dataclass

import numpy as np
import pytest

from picker.occlusion import OcclusionGraph
from picker.strategies import decide, last_resort, relations, support_picking
from picker.support import SupportGraph, support_matrix, top_plane

H, W, F = 240, 320, 400.0
K = np.array([[F, 0, W / 2], [0, F, H / 2], [0, 0, 1.0]])


def camera_at(x: float, y: float, z: float = 1.0) -> np.ndarray:
    """World-from-camera pose looking straight down (camera x = world x, y = -world y)."""
    pose = np.eye(4)
    pose[:3, :3] = np.array([[1, 0, 0], [0, -1, 0], [0, 0, -1.0]])
    pose[:3, 3] = (x, y, z)
    return pose


@dataclass
class Box:
    centre: tuple
    size: tuple
    pitch_deg: float = 0.0  # rotation about the world y axis

    def rotation(self) -> np.ndarray:
        a = np.radians(self.pitch_deg)
        return np.array([[np.cos(a), 0, np.sin(a)], [0, 1, 0], [-np.sin(a), 0, np.cos(a)]])

    def hit(self, origin: np.ndarray, dirs: np.ndarray) -> np.ndarray:
        """Ray parameter t of the first hit for each ray (inf where the ray misses): the slab
        method in the box's own frame."""
        R = self.rotation()
        o = R.T @ (origin - np.asarray(self.centre))
        d = dirs @ R
        half = np.asarray(self.size) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-half - o) / d, (half - o) / d
        near = np.nanmax(np.minimum(t1, t2), axis=1)
        far = np.nanmin(np.maximum(t1, t2), axis=1)
        return np.where((near <= far) & (far > 0), near, np.inf)


@dataclass
class Inst:
    visible: np.ndarray
    occluded: np.ndarray
    score: float = 0.9
    label: int = 1
    name: str = "box"


def render(boxes, pose):
    """(depth, instances): the floor at z = 0 and each box; a box's occluded mask is what it
    would show alone, less what it shows with the others."""
    rows, cols = np.mgrid[0:H, 0:W]
    cam_dirs = np.stack([(cols - K[0, 2]) / F, (rows - K[1, 2]) / F, np.ones_like(cols, float)],
                        axis=-1).reshape(-1, 3)
    dirs = cam_dirs @ pose[:3, :3].T
    origin = pose[:3, 3]
    t = np.stack([b.hit(origin, dirs) for b in boxes])  # (n, pixels)
    t_floor = np.where(dirs[:, 2] < 0, -origin[2] / dirs[:, 2], np.inf)
    nearest = t.argmin(axis=0)
    t_min = t.min(axis=0)
    seen = t_min < t_floor
    depth = np.where(seen, t_min, t_floor).reshape(H, W)  # camera z = t, the rays have z = 1
    instances = []
    for k in range(len(boxes)):
        whole = (t[k] < t_floor).reshape(H, W)
        visible = (seen & (nearest == k)).reshape(H, W)
        instances.append(Inst(visible, whole & ~visible))
    return depth, instances


def supports(boxes, pose=None):
    pose = camera_at(0.0, 0.0) if pose is None else pose
    depth, instances = render(boxes, pose)
    graph = OcclusionGraph(instances)
    return support_matrix(instances, graph.overlap, depth, K, pose), instances, depth, pose


def test_an_object_on_a_corner_of_a_large_one_rests_on_it():
    binder = Box((0.0, 0.0, 0.0225), (0.28, 0.26, 0.045))
    corner = Box((0.12, 0.11, 0.065), (0.08, 0.06, 0.04))  # a quarter of it over the binder
    S, instances, *_ = supports([binder, corner])
    occluded_ratio = OcclusionGraph(instances).occluded_ratio(0)
    assert occluded_ratio < 0.1  # the paper's rule calls the binder fully visible...
    assert S[1, 0] and not S[0, 1]  # ...yet the box rests on it


def test_a_box_leaning_on_a_tall_box_rests_on_it():
    tall = Box((0.05, 0.0, 0.1), (0.06, 0.12, 0.2))
    # a flat box leaning at 60° from the floor, its upper end over the tall box's top edge
    lean = Box((-0.0, 0.0, 0.115), (0.24, 0.08, 0.02), pitch_deg=-60.0)
    S, instances, *_ = supports([tall, lean], camera_at(0.15, 0.0))
    assert OcclusionGraph(instances).overlap[1, 0] > 0  # it hides a little of the tall box
    assert S[1, 0] and not S[0, 1]


def test_a_tall_box_beside_a_flat_one_hides_it_without_resting_on_it():
    flat = Box((0.0, 0.0, 0.01), (0.16, 0.12, 0.02))
    tall = Box((0.13, 0.0, 0.075), (0.1, 0.1, 0.15))  # touching the flat box's edge at x = 0.08
    pose = camera_at(0.3, 0.0)  # off to the tall box's side: its top edge hides the flat one
    S, instances, depth, _ = supports([flat, tall], pose)
    paper = OcclusionGraph(instances)
    assert paper.overlap[1, 0] > 100 and paper.occluded_ratio(0) > 0.1  # hidden by the tall box
    assert not S[1, 0] and not S[0, 1]
    graph = SupportGraph(instances, depth, K, pose)
    assert graph.occluders(0) == [] and graph.occluded_ratio(0) == pytest.approx(0.0)
    assert graph.occlusion_ratio(0) == pytest.approx(paper.occluded_ratio(0))
    # the paper's rule picks only the tall box; the support rule may take either
    assert paper.fully_visible() == [1]
    assert sorted(graph.fully_visible()) == [0, 1]


def test_two_boxes_side_by_side_neither_on_the_other():
    a = Box((-0.06, 0.0, 0.02), (0.12, 0.1, 0.04))
    b = Box((0.06, 0.0, 0.03), (0.12, 0.1, 0.06))  # taller, touching a at x = 0
    for pose in (camera_at(0.0, 0.0), camera_at(0.25, 0.1), camera_at(-0.25, -0.1)):
        S, *_ = supports([a, b], pose)
        assert not S.any()


def test_a_box_lying_on_a_book_rests_on_it_seen_from_anywhere():
    book = Box((0.0, 0.0, 0.01), (0.25, 0.19, 0.02))
    box = Box((0.03, -0.02, 0.04), (0.1, 0.06, 0.04))
    for pose in (camera_at(0.0, 0.0), camera_at(0.2, 0.15)):
        S, *_ = supports([book, box], pose)
        assert S[1, 0] and not S[0, 1]


def test_top_plane_fits_a_tilted_top_and_leaves_out_side_faces():
    rng = np.random.default_rng(0)
    xy = rng.uniform(-0.05, 0.05, (400, 2))
    top = np.column_stack([xy, 0.1 + 0.1 * xy[:, 0]])  # tilted about 6°
    side = np.column_stack([np.full(100, 0.06), rng.uniform(-0.05, 0.05, 100),
                            rng.uniform(0.0, 0.05, 100)])
    a, b, c = top_plane(np.vstack([top, side]))
    assert a == pytest.approx(0.1, abs=1e-6) and b == pytest.approx(0.0, abs=1e-6)
    assert c == pytest.approx(0.1, abs=1e-6)
    assert top_plane(top[:5]) is None


def test_support_picking_never_lifts_what_carries_something():
    binder = Box((0.0, 0.0, 0.0225), (0.28, 0.26, 0.045))
    corner = Box((0.12, 0.11, 0.065), (0.08, 0.06, 0.04))
    depth, instances = render([binder, corner], camera_at(0.0, 0.0))
    graph = relations("support", instances, depth, K, camera_at(0.0, 0.0))
    decision = support_picking(instances, graph)
    assert list(decision.ranked()) == [1]
    # the paper's rule takes the binder as a fully visible candidate too
    paper = decide("occlusion", instances, OcclusionGraph(instances))
    assert 0 in list(paper.ranked())


def test_unknown_strategy_is_refused():
    with pytest.raises(ValueError, match="unknown strategy 'bogus'; valid: support"):
        relations("bogus", [], np.zeros((2, 2)), K, np.eye(4))


def test_the_last_resort_lifts_the_least_loaded_object():
    # a binder with one box on its corner, and a book with two boxes on it: when no free
    # object can be picked, the binder goes first
    binder = Box((-0.1, 0.0, 0.0225), (0.16, 0.2, 0.045))
    on_binder = Box((-0.04, 0.07, 0.065), (0.06, 0.06, 0.04))
    book = Box((0.12, 0.0, 0.01), (0.16, 0.2, 0.02))
    on_book = [Box((0.12, 0.06, 0.04), (0.06, 0.05, 0.04)),
               Box((0.12, -0.06, 0.04), (0.06, 0.05, 0.04))]
    pose = camera_at(0.0, 0.0)
    depth, instances = render([binder, on_binder, book, *on_book], pose)
    graph = SupportGraph(instances, depth, K, pose)
    assert graph.occluders(0) == [1] and graph.occluders(2) == [3, 4]
    last = last_resort("support", instances, graph)
    assert last.candidates == (0, 2) and last.reason == "lift_loaded"
    assert graph.load_px(0) > 0
    # the paper's rule has a last resort only when asked for
    assert last_resort("occlusion", instances, OcclusionGraph(instances)) is None
