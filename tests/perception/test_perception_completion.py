"""Amodal completion from the fitted object models, on frames of a freshly simulated pile: given
the true visible masks, the occluded regions drawn from the fitted models must overlap the truth,
where the masks alone say nothing of them (IoU 0)."""
import cv2
import numpy as np
import pytest

from perception import shapes
import perception.completion as completion
from perception.completion import (BOX_MARGIN_PX, Fit, _judge, complete_mask, complete_masks,
                                   fit_object, object_model, render_depth, slid_starts,
                                   start_rotations, without_specks)
from perception.data import OCCLUDED, VISIBLE, load_frame
from perception.decoding import COMPLETED, SCORED
from scenes import generate

FRESH_SEED = 7_000_002  # far from the training (0) and test (1) seeds


@pytest.fixture(scope="module")
def frames(tmp_path_factory):
    out = tmp_path_factory.mktemp("completion")
    assert generate.main(["--out", str(out), "--piles", "1", "--seed", str(FRESH_SEED),
                          "--workers", "1"]) == 0
    return [load_frame(p) for p in sorted(out.glob("pile_*/frame_*.npz"))[:3]]


@pytest.fixture(scope="module")
def frame(frames):
    return frames[0]


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    union = np.count_nonzero(a | b)
    return 0.5 if union == 0 else np.count_nonzero(a & b) / union  # the metric's empty pair


def test_the_start_rotations_are_distinct_proper_rotations():
    rs = np.array(start_rotations())
    assert len(rs) == 72
    np.testing.assert_allclose(rs @ rs.transpose(0, 2, 1), np.broadcast_to(np.eye(3), rs.shape),
                               atol=1e-12)
    np.testing.assert_allclose(np.linalg.det(rs), 1.0)
    assert len({tuple(np.round(r, 6).ravel()) for r in rs}) == 72
    # a plain box: with the half turns about its axes, the 18 starts give back the 72
    box = np.array(start_rotations(box_symmetric=True))
    assert len(box) == 18
    again = {tuple(np.round(np.diag(d) @ r, 6).ravel()) for r in box
             for d in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1))}
    assert again == {tuple(np.round(r, 6).ravel()) for r in rs}


def test_an_object_model_is_its_catalog_parts():
    # the green book is one box: its half extents and bounding corners those of the catalog
    from scenes.catalog import resolve
    spec = resolve("green_book")
    model = object_model(spec.id)
    (part,) = spec.parts
    assert model.parts.shape == (1, shapes.ROW) and model.parts[0, shapes.KIND] == shapes.BOX
    np.testing.assert_allclose(model.parts[0, shapes.HALF], np.asarray(part.size) / 2)
    np.testing.assert_allclose(np.ptp(model.corners, axis=0), part.size, atol=1e-12)
    assert model.box_symmetric
    assert not object_model(resolve("black_fashion_gloves").id).box_symmetric  # two boxes


def _looking_down() -> tuple[np.ndarray, np.ndarray]:
    """A camera 1 m above the world's origin, looking straight down: K, cam_pose."""
    K = np.array([[500.0, 0, 320], [0, 500.0, 240], [0, 0, 1]])
    cam_pose = np.eye(4)
    cam_pose[:3, :3] = np.diag([1.0, -1.0, -1.0])
    cam_pose[:3, 3] = (0, 0, 1.0)
    return K, cam_pose


def test_slid_starts_move_the_object_along_its_own_axes():
    # a fit turned a quarter about the world's z, its centre at (0.1, 0.2, 0.3): moved by half
    # of its extent (0.2, 0.1, 0.04 m) along each of its axes, both ways
    turn = np.array([[0.0, -1, 0], [1, 0, 0], [0, 0, 1]])  # world from object
    centre = np.array([0.1, 0.2, 0.3])
    r, t = turn.T[None], (-turn.T @ centre)[None]
    rs, ts = slid_starts(r, t, np.array([0.2, 0.1, 0.04]), steps=(0.5,))
    assert rs.shape == (6, 3, 3) and np.all(rs == r[0])
    centres = -np.einsum("sji,sj->si", rs, ts)  # world from object: -r^T t
    # the object's x axis is the world's y, its y the world's -x
    want = centre + np.array([[0, -0.1, 0], [0, 0.1, 0], [0.05, 0, 0], [-0.05, 0, 0],
                              [0, 0, -0.02], [0, 0, 0.02]])
    np.testing.assert_allclose(centres, want, atol=1e-12)


def _box_seen(model, pose: np.ndarray, K: np.ndarray, cam_pose: np.ndarray, shape) -> tuple:
    """The pixel box the model's corners project into, grown by BOX_MARGIN_PX: in numpy."""
    world = model.corners @ pose[:3, :3].T + pose[:3, 3]
    cam = (world - cam_pose[:3, 3]) @ cam_pose[:3, :3]
    u = K[0, 0] * cam[:, 0] / cam[:, 2] + K[0, 2]
    v = K[1, 1] * cam[:, 1] / cam[:, 2] + K[1, 2]
    m = BOX_MARGIN_PX
    return (max(int(v.min()) - m, 0), min(int(v.max()) + m + 1, shape[0]),
            max(int(u.min()) - m, 0), min(int(u.max()) + m + 1, shape[1]))


def test_judged_counts_are_those_of_the_rendered_model(frame):
    # the batched judge against counting on render_depth's image, for poses near an object
    depth, K, cam_pose = frame["depth"], frame["K"], frame["cam_pose"]
    label, mask = int(frame["labels"][0]), frame["masks"][0]
    visible = mask == VISIBLE
    model = object_model(label)
    rng = np.random.default_rng(0)
    rows, cols = np.nonzero(visible)
    from scenes.observation import backproject_pixels
    centre = backproject_pixels(depth, K, cam_pose, rows[:1], cols[:1])[0]
    rotations = np.array(start_rotations())[rng.choice(72, 5, replace=False)]
    translations = -rotations @ (centre + rng.normal(0, 0.01, (5, 3)))[..., None]
    translations = translations[..., 0]
    for stride in (1, 2, 8):
        fits = _judge(model, rotations, translations, np.zeros(5), np.zeros(5), visible,
                      len(rows), depth, K, cam_pose, stride)
        assert len(fits) == 5
        for fit in fits:
            box = _box_seen(model, fit.pose, K, cam_pose, depth.shape)
            assert fit.box == box
            r0, r1, c0, c1 = box
            z = render_depth(model, fit.pose, K, cam_pose, box, stride)
            on = np.isfinite(z)
            seen = depth[r0:r1:stride, c0:c1:stride]
            area = stride * stride
            assert fit.silhouette_px == np.count_nonzero(on) * area
            assert fit.contradicted_px == np.count_nonzero(
                on & (seen > z + completion.SEEN_BEHIND_M)) * area
            seen_on = np.count_nonzero(on & visible[r0:r1:stride, c0:c1:stride]) * area
            assert fit.missed_px == max(len(rows) - seen_on, 0)
            assert fit.sunk_px == np.count_nonzero(
                on & visible[r0:r1:stride, c0:c1:stride]
                & (seen < z - completion.SEEN_BEHIND_M)) * area
        assert [f.against_px for f in fits] == sorted(f.against_px for f in fits)


def test_specks_are_dropped_and_parts_kept():
    mask = np.zeros((20, 20), bool)
    mask[1:3, 1:3] = True  # 4 px
    mask[10:16, 10:16] = True  # 36 px
    mask[16, 16] = True  # touches the square at a corner: 8-connected, one part of 37
    out = without_specks(mask, 30)
    assert np.count_nonzero(out) == 37 and not out[1:3, 1:3].any()
    assert np.array_equal(without_specks(mask, 1), mask)
    assert not without_specks(mask, 38).any()


def test_a_box_mostly_under_a_plate_is_slid_under_it(monkeypatch):
    # the binder (28 x 26 x 4.5 cm) on the floor, seen from 1 m above, its left 70% under a
    # plate: only a strip of its top face is seen, which the starts fit anywhere along the face.
    # The image says where it is not: the slid fit must cover the true silhouette.
    K, cam_pose = _looking_down()
    truth = np.eye(4)
    truth[:3, 3] = (0.03, -0.02, 0.0)
    z = render_depth(object_model(1), truth, K, cam_pose, (0, 480, 0, 640))
    silhouette = np.isfinite(z)
    depth = np.where(silhouette, z, 1.0225)  # the floor the binder lies on
    cols = np.nonzero(silhouette.any(axis=0))[0]
    plate = np.zeros_like(silhouette)
    plate[:, :cols[0] + int(0.7 * len(cols))] = True
    depth = np.where(plate, 0.9, depth)
    visible = silhouette & ~plate
    mask = np.where(visible, VISIBLE, 0).astype(np.uint8)

    def whole_iou() -> float:
        whole = complete_mask(mask, 1, depth, K, cam_pose) > 0
        return np.count_nonzero(whole & silhouette) / np.count_nonzero(whole | silhouette)

    # measured 0.90 with the slides (the fit within 1.2 cm of the truth), 0.30 without
    assert whole_iou() >= 0.85
    monkeypatch.setattr(completion, "SLIDE_PASSES", 0)
    assert whole_iou() < 0.5


def test_a_trusted_fit_says_where_the_network_bled_onto_the_neighbours(monkeypatch):
    # the binder on the floor, its left 30% under a plate 7.75 cm nearer the camera; the
    # network's visible mask bleeds 2 px beyond the true one, onto the floor and onto the plate.
    # Given the true pose as the fit, contradicted nowhere, the mask is kept on its silhouette:
    # the bleed onto the floor is dropped, that onto the plate (in front of the binder's top) is
    # occluded.
    K, cam_pose = _looking_down()
    box = (0, 480, 0, 640)
    z = render_depth(object_model(1), np.eye(4), K, cam_pose, box)
    silhouette = np.isfinite(z)
    depth = np.where(silhouette, z, 1.0225)  # the floor under the binder (4.5 cm thick)
    cols = np.nonzero(silhouette.any(axis=0))[0]
    plate = np.zeros_like(silhouette)
    plate[:, :cols[0] + int(0.3 * len(cols))] = True
    depth = np.where(plate, 0.9, depth)
    visible = silhouette & ~plate
    bleed = cv2.dilate(visible.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool) & ~visible
    mask = np.where(visible | bleed, VISIBLE, 0).astype(np.uint8)
    on_floor, on_plate = bleed & ~silhouette, bleed & silhouette
    assert on_floor.any() and on_plate.any()

    def completed(contradicted_px: int) -> np.ndarray:
        fit = Fit(np.eye(4), 1.0, 0.0, contradicted_px, 0, 0, box, int(silhouette.sum()))
        monkeypatch.setattr(completion, "fit_object", lambda *args: fit)
        return complete_mask(mask, 1, depth, K, cam_pose)

    trusted = completed(0)
    assert np.array_equal(trusted == VISIBLE, visible)
    assert np.array_equal(trusted == OCCLUDED, silhouette & plate)
    # a fit seen through over more of its silhouette than TRUSTED_CONTRADICTED_SHARE keeps what
    # the network drew visible, and adds the model's surface seen
    share = completion.TRUSTED_CONTRADICTED_SHARE
    untrusted = completed(int(2 * share * silhouette.sum()))
    assert np.array_equal(untrusted == VISIBLE, visible | bleed)
    assert np.array_equal(untrusted == OCCLUDED, silhouette & plate & ~bleed)


def test_completion_draws_the_hidden_parts_of_the_objects(frames):
    hidden_ious, kept_visible = [], []
    for frame in frames:
        depth, K, cam_pose = frame["depth"], frame["K"], frame["cam_pose"]
        for label, mask in zip(frame["labels"], frame["masks"]):
            visible, occluded = mask == VISIBLE, mask == OCCLUDED
            share = np.count_nonzero(occluded) / np.count_nonzero(mask)
            if np.count_nonzero(visible) < 500 or not 0.1 <= share <= 0.8:
                continue
            assert fit_object(int(label), visible, depth, K, cam_pose) is not None
            completed = complete_mask(np.where(visible, VISIBLE, 0).astype(np.uint8), int(label),
                                      depth, K, cam_pose)
            # a trusted fit clips the visible mask to its silhouette: of the true visible
            # pixels, some at the edge of a fit slightly off
            kept_visible.append(np.count_nonzero(completed[visible] == VISIBLE)
                                / np.count_nonzero(visible))
            hidden_ious.append(_iou(completed == OCCLUDED, occluded))
    assert len(hidden_ious) >= 8
    # The pile's physics differs with the CPU's vector instructions (records/RESULTS.md, Data), so
    # the test takes every such instance of the three frames rather than the first few. On an
    # AVX2-only machine the first six scored 0.52, 0.32, 0.99, 0.99, 1.00 and 0.56 (mean 0.73;
    # without the slides 0.56, the earlier ICP of open3d on the meshes 0.44); on an AVX-512 one
    # all 17 scored a mean of 0.64, their first six 0.55. Without the completion, the occluded
    # region is empty: 0.
    assert np.mean(hidden_ious) >= 0.5, hidden_ious
    # on an AVX2-only machine 19 instances: all but two kept over 99.5%, those 98.3% and 76.7%
    # (a fit turned on a small face: its hidden IoU 0.32)
    assert np.median(kept_visible) >= 0.99 and np.mean(kept_visible) >= 0.95, kept_visible


def test_the_completed_decoding_needs_the_frames_geometry(frame):
    pred = {"labels": frame["labels"][:1], "scores": np.ones(1, np.float32),
            "boxes": np.array([[0.0, 0.0, 480.0, 640.0]], np.float32),
            "masks": frame["masks"][:1].copy()}
    assert SCORED(pred)["masks"].shape == pred["masks"].shape  # no geometry asked for
    with pytest.raises(ValueError, match="depth, K and cam_pose"):
        COMPLETED(pred)
    out = COMPLETED(pred, (frame["depth"], frame["K"], frame["cam_pose"]))
    seen = frame["masks"][0] == VISIBLE
    assert np.count_nonzero(out["masks"][0][seen] == VISIBLE) >= 0.95 * np.count_nonzero(seen)


def test_the_robots_segmenter_completes_its_masks(frame, tmp_path):
    # the model's output stands in for by the frame's true visible masks: the segmenter keeps
    # them through its filters and hands the planner the completed masks
    import torch

    from perception.checkpoint import save_checkpoint
    from perception.model import ModelConfig, OcclusionSegmentationModel
    from perception.segmenter import LearnedSegmenter
    from perception.types import ImageFrame

    save_checkpoint(tmp_path / "m.pt", OcclusionSegmentationModel(ModelConfig(
        n_fg_class=40, width=8, min_size=192, max_size=256)),
        ["__background__"] + [f"c{i}" for i in range(1, 41)])
    seg = LearnedSegmenter(tmp_path / "m.pt", complete=True)
    visible = np.where(frame["masks"] == VISIBLE, VISIBLE, 0).astype(np.uint8)
    n = len(visible)
    fake = {"labels": torch.as_tensor(frame["labels"].astype(np.int64)),
            "scores": torch.linspace(0.99, 0.9, n), "masks": torch.from_numpy(visible),
            "boxes": torch.as_tensor(frame["bboxes"].astype(np.float32))}
    seg.model = lambda images: [fake]
    geometry = (frame["depth"], frame["K"], frame["cam_pose"])
    instances = seg.segment(ImageFrame(frame["img"], *geometry))
    assert instances and sum(np.count_nonzero(i.occluded) for i in instances) > 0
    labels = [i.label for i in instances]
    kept = [list(frame["labels"]).index(label) for label in labels]
    want = complete_masks(visible[kept], labels, *geometry)
    for inst, mask in zip(instances, want):
        np.testing.assert_array_equal(inst.occluded, mask == OCCLUDED)
        np.testing.assert_array_equal(inst.visible, mask == VISIBLE)
    with pytest.raises(ValueError, match="depth, K and cam_pose"):
        seg.segment(ImageFrame(frame["img"], frame["depth"]))
