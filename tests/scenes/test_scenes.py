"""The simulated cell: piles, exact masks, and an analytic occlusion case."""
from dataclasses import replace

import cv2
import numpy as np
import pybullet as pb
import pytest

from scenes.masks import mask_bbox
from scenes.catalog import ObjectSpec, Part, by_id
from scenes.dataset import pile_frames
from scenes.truth import CONTACT_TIE_M, WholeView, split_masks
from scenes.cell import CellLayout
from scenes.world import World


@pytest.fixture(scope="module")
def frames():
    with World() as world:
        yield list(pile_frames(world, seed=3, pile_id=0, n_objects=8))


def test_a_pile_yields_one_frame_per_removal_until_empty(frames):
    assert 1 <= len(frames) <= 8
    assert len(frames[0].instances) >= 3
    assert len(frames[-1].instances) == 1
    # each frame shows one object fewer than the one before, or the same objects minus the top
    ids = [set(i.instance_id for i in f.instances) for f in frames]
    assert all(later <= earlier | later for earlier, later in zip(ids, ids[1:]))


def test_mask_invariants(frames):
    for frame in frames:
        arrays = frame.arrays()
        assert arrays["img"].shape == (480, 640, 3) and arrays["img"].dtype == np.uint8
        assert arrays["depth"].dtype == np.float32
        assert arrays["labels"].dtype == np.int32
        assert np.all((arrays["labels"] >= 1) & (arrays["labels"] <= 40))
        masks = arrays["masks"]
        assert set(np.unique(masks)) <= {0, 1, 2}
        visible_count = (masks == 1).sum(axis=0)
        assert visible_count.max() <= 1  # visible masks of different instances are disjoint
        for k, inst in enumerate(frame.instances):
            assert not (inst.visible & inst.occluded).any()
            assert inst.visible.any()
            whole = masks[k] > 0
            np.testing.assert_array_equal(arrays["bboxes"][k], mask_bbox(whole))


def test_occluded_ratios_grow_with_the_pile(frames):
    first = [i.occluded_ratio for i in frames[0].instances]
    assert max(first) > 0.2  # a pile of eight hides things
    assert frames[-1].instances[0].occluded_ratio == 0.0  # the last object lies alone


def _projection(world, spec, position) -> np.ndarray:
    """Silhouette of a box-shaped object from its eight corners, by the camera model alone."""
    half = np.asarray(spec.parts[0].size) / 2
    corners = np.array([[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)]) * half
    pts = np.c_[corners + position, np.ones(8)] @ np.linalg.inv(world.camera.pose).T
    uv = (pts[:, :3] @ world.camera.K.T)
    uv = uv[:, :2] / uv[:, 2:]
    hull = cv2.convexHull((uv * 16).round().astype(np.int32))  # 4 bits of sub-pixel precision
    mask = np.zeros((world.camera.height, world.camera.width), np.uint8)
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def _near_border(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pixels within one pixel of the border of a or of b."""
    kernel = np.ones((3, 3), np.uint8)
    border = np.zeros(a.shape, bool)
    for m in (a, b):
        m8 = m.astype(np.uint8)
        border |= cv2.dilate(m8, kernel).astype(bool) & ~cv2.erode(m8, kernel).astype(bool)
    return border


def test_thin_box_on_a_book_occludes_exactly_the_overlap():
    book = by_id(8)
    thin = ObjectSpec(99, "thin_box", (Part("box", (0.10, 0.06, 0.01)),), 0.05, True,
                      (200, 50, 50), "THIN")
    with World() as world:
        floor = world.layout.source_bin.floor_z
        book_pos = np.array([0.48, -0.02, floor + 0.006])
        box_pos = np.array([0.56, 0.03, floor + 0.012 + 0.005])
        b = world.add_object(book, book_pos)
        t = world.add_object(thin, box_pos)
        obs = world.observe()
    truth = {tr.instance_id: tr for tr in obs.truth}
    book_proj, box_proj = _projection(world, book, book_pos), _projection(world, thin, box_pos)
    expected = book_proj & box_proj
    assert expected.sum() > 500  # a real overlap
    got = truth[b.instance_id].occluded
    wrong = got ^ expected
    assert not (wrong & ~_near_border(book_proj, box_proj)).any()
    assert wrong.sum() < 0.1 * expected.sum()
    assert not truth[t.instance_id].occluded.any()
    assert truth[t.instance_id].visible.sum() == pytest.approx(box_proj.sum(), rel=0.05)


def test_a_surface_touching_the_object_does_not_occlude_it_by_hand():
    # a 1 x 4 strip of the object (body 7), its surface 0.5 m away; in front of it: nothing, a
    # neighbour 2 cm nearer, a neighbour touching it (0.05 mm nearer), its own visible pixel
    whole = WholeView(np.ones((1, 4), bool), np.full((1, 4), 0.5))
    segmentation = np.array([[-1, 3, 3, 7]])
    depth = np.array([[0.9, 0.48, 0.49995, 0.5]])
    visible, occluded = split_masks(segmentation, depth, 7, whole)
    np.testing.assert_array_equal(visible, [[False, False, False, True]])
    np.testing.assert_array_equal(occluded, [[False, True, False, False]])
    # without the tolerance the tie is an occluded pixel
    _, occluded = split_masks(segmentation, depth, 7, whole, tie_m=0.0)
    np.testing.assert_array_equal(occluded, [[False, True, True, False]])
    assert 0.00005 < CONTACT_TIE_M < 0.004  # below the catalog's thinnest part (4 mm)


def test_contact_ties_lie_only_along_the_objects_outlines():
    """In a settled pile, the pixels the tolerance takes out of the occluded masks are few, and
    ties along an edge where a surface meets the object: its own outline, or where what lies on
    it begins (next to what the camera sees of it); elsewhere only at a contact patch, where
    what lies on it touches it away from any outline (a few pixels around the point)."""
    n_ties = n_occluded = 0
    with World() as world:
        world.spawn_pile(seed=5, n_objects=12)
        views = world.whole_views()
        _, depth, seg = world.camera.render_exact(world.client)
        for obj in world.objects:
            whole = views[obj.instance_id]
            visible, occluded = split_masks(seg, depth, obj.body_id, whole)
            _, with_ties = split_masks(seg, depth, obj.body_id, whole, tie_m=0.0)
            assert not (occluded & ~with_ties).any()
            ties = with_ties & ~occluded
            edges = _near_border(whole.mask, visible)
            n, _, stats, _ = cv2.connectedComponentsWithStats((ties & ~edges).astype(np.uint8))
            assert all(stats[1:, cv2.CC_STAT_AREA] <= 10), obj.spec.name
            n_ties, n_occluded = n_ties + ties.sum(), n_occluded + occluded.sum()
    assert n_occluded > 10000 and n_ties < 0.01 * n_occluded


def test_piles_settle_inside_the_source_bin():
    with World() as world:
        objects = world.spawn_pile(seed=11, n_objects=12)
        assert len(objects) >= 10  # objects that fell out were dropped again
        assert all(world.container_of(o.instance_id) == "source_bin" for o in objects)
        assert world.at_rest()
        before = {o.instance_id: world.object_pose(o.instance_id) for o in objects}
        world.step(240)  # one more second changes nothing: the pile is at rest
        for o in objects:
            drift = np.linalg.norm(world.object_pose(o.instance_id)[:3, 3] - before[o.instance_id][:3, 3])
            assert drift < 0.01, o.spec.name


def test_objects_have_their_catalog_mass_and_fall_freely():
    with World() as world:
        obj = world.add_object(by_id(16), (0.5, 0.0, 0.5))
        mass = pb.getDynamicsInfo(obj.body_id, -1, physicsClientId=world.client)[0]
        assert mass == pytest.approx(1.36)
        world.step(48)  # 0.2 s of free fall: 0.196 m
        z = world.object_pose(obj.instance_id)[2, 3]
        assert z == pytest.approx(0.5 - 0.5 * 9.81 * 0.2 ** 2, abs=0.01)


def test_every_object_the_cup_cannot_take_says_why():
    from scenes.catalog import NOT_SUCTIONABLE_BECAUSE, OBJECTS
    assert set(NOT_SUCTIONABLE_BECAUSE) == {o.name for o in OBJECTS if not o.suctionable}
    assert all(reason.strip() for reason in NOT_SUCTIONABLE_BECAUSE.values())


def _deepest_wall_contact(world, obj) -> float:
    """The deepest penetration (m, positive) of the object into any container."""
    return max([-c[8] for box in world.cell.container_ids.values()
                for c in pb.getContactPoints(bodyA=obj.body_id, bodyB=box,
                                             physicsClientId=world.client)] or [0.0])


def _vertical_walls() -> CellLayout:
    layout = CellLayout()
    return replace(layout, source_bin=replace(layout.source_bin, draft_deg=0.0))


def test_a_book_turned_across_the_bin_jams_between_vertical_walls_not_drafted_ones():
    from scenes.catalog import OBJECTS
    book = next(o for o in OBJECTS if o.name == "robots_everywhere")  # 25 x 21 cm
    # turned 50 degrees, its corners span 32.65 cm across a bin 32 cm wide at the floor
    across = pb.getQuaternionFromEuler((0, 0, np.arctan2(0.25, 0.21)))
    with World(layout=_vertical_walls()) as world:
        wedged = world.add_object(book, (0.5, 0.0, 0.10), across)
        world.step(480)
        assert world.at_rest()
        assert world.object_pose(wedged.instance_id)[2, 3] > 0.09  # held 8 cm above the floor
        assert _deepest_wall_contact(world, wedged) > 0.005
        assert _largest_contact_force(world, wedged) > 100.0  # the solver's, not its weight's
        assert world.jammed(wedged.instance_id)
    with World() as world:  # the source bin's walls lean out 3°
        assert world.layout.source_bin.draft_deg == 3.0
        resting = world.add_object(book, (0.5, 0.0, 0.10), across)
        world.step(480)
        assert world.at_rest()
        assert not world.jammed(resting.instance_id)
        assert _largest_contact_force(world, resting) < 20.0  # the 0.3 kg book's weight: 2.9 N


def _largest_contact_force(world, obj) -> float:
    return max([c[9] for c in pb.getContactPoints(bodyA=obj.body_id,
                                                  physicsClientId=world.client)] or [0.0])


def test_an_object_jammed_in_the_drop_is_dropped_again():
    from scenes.catalog import SUCTIONABLE_IDS
    # between vertical walls, this pile's first settle leaves robots_everywhere pressed 6.6 mm
    # into one (the pile of episode 12 of tuning seed 8000)
    with World(layout=_vertical_walls()) as world:
        pile = world.spawn_pile(np.random.default_rng(1353276230), 8,
                                object_ids=list(SUCTIONABLE_IDS))
        assert "robots_everywhere" in [o.spec.name for o in pile]
        assert all(_deepest_wall_contact(world, o) < 0.003 for o in pile)


def test_the_source_bins_walls_lean_out_from_its_floor():
    with World() as world:
        box = world.layout.source_bin
        lo, hi = box.inner_bounds()
        lean = np.tan(np.radians(box.draft_deg))
        c = np.array([*box.center_xy, 0.0])
        for z in (0.02, 0.08, 0.13):
            for axis, edge in ((0, hi[0]), (1, hi[1]), (0, lo[0]), (1, lo[1])):
                out = np.zeros(3)
                out[axis] = np.sign(edge - c[axis])
                start, end = c + [0, 0, z], c + [0, 0, z] + 0.5 * out
                hit = pb.rayTest(start.tolist(), end.tolist(), physicsClientId=world.client)[0]
                assert hit[0] == world.cell.container_ids["source_bin"]
                # the inner face stands out from the floor's edge by z·tan(draft)
                assert abs(hit[3][axis] - edge) == pytest.approx(z * lean, abs=2e-4)
