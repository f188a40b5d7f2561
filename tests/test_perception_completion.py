"""Amodal completion from the fitted object models, on frames of a freshly simulated pile: given
the true visible masks, the occluded regions drawn from the fitted models must overlap the truth,
where the masks alone say nothing of them (IoU 0)."""
import numpy as np
import pytest

from perception import shapes
from perception.completion import (complete_mask, complete_masks, fit_object, object_model,
                                   start_rotations)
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


def test_completion_draws_the_hidden_parts_of_the_objects(frames):
    hidden_ious = []
    for frame in frames:
        depth, K, cam_pose = frame["depth"], frame["K"], frame["cam_pose"]
        for label, mask in zip(frame["labels"], frame["masks"]):
            visible, occluded = mask == VISIBLE, mask == OCCLUDED
            share = np.count_nonzero(occluded) / np.count_nonzero(mask)
            if np.count_nonzero(visible) < 500 or not 0.1 <= share <= 0.8 or len(hidden_ious) == 6:
                continue
            assert fit_object(int(label), visible, depth, K, cam_pose) is not None
            completed = complete_mask(np.where(visible, VISIBLE, 0).astype(np.uint8), int(label),
                                      depth, K, cam_pose)
            assert np.all(completed[visible] == VISIBLE)  # what the camera saw stays visible
            hidden_ious.append(_iou(completed == OCCLUDED, occluded))
    assert len(hidden_ious) >= 4
    # Measured on these six: 0.52, 0.03, 0.71, 0.57, 0.94 and 0.56, mean 0.56 (0.44 with the
    # earlier ICP of open3d on the meshes). Without the completion, the occluded region is
    # empty: 0.
    assert np.mean(hidden_ious) >= 0.4, hidden_ious


def test_the_completed_decoding_needs_the_frames_geometry(frame):
    pred = {"labels": frame["labels"][:1], "scores": np.ones(1, np.float32),
            "boxes": np.array([[0.0, 0.0, 480.0, 640.0]], np.float32),
            "masks": frame["masks"][:1].copy()}
    assert SCORED(pred)["masks"].shape == pred["masks"].shape  # no geometry asked for
    with pytest.raises(ValueError, match="depth, K and cam_pose"):
        COMPLETED(pred)
    out = COMPLETED(pred, (frame["depth"], frame["K"], frame["cam_pose"]))
    assert np.all(out["masks"][0][frame["masks"][0] == VISIBLE] == VISIBLE)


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
