"""Dataset reading, semantic targets and augmentation."""
import numpy as np
import pytest
import torch

from perception.augment import AugmentConfig, affine_matrix, augment, warp_frame
from perception.data import (OcclusionDataset, clean_instances, load_frame, semantic_targets,
                             split_piles)
from perception.synthetic import TOY_FLOOR_M, TOY_LAYER_M, toy_frame, write_toy_dataset


def test_semantic_targets_of_two_instances_by_hand():
    # a 3 x 4 frame: instance 0 (class 2) lies on top of instance 1 (class 5), which continues
    # under it; a third instance of class 2 is fully visible elsewhere
    masks = np.array([
        [[1, 1, 0, 0], [1, 1, 0, 0], [0, 0, 0, 0]],
        [[0, 2, 1, 1], [0, 2, 1, 1], [0, 0, 0, 0]],
        [[0, 0, 0, 0], [0, 0, 0, 0], [2, 1, 0, 0]],
    ], dtype=np.uint8)
    vis, occ = semantic_targets(torch.tensor([2, 5, 2]), torch.from_numpy(masks), n_fg=6)
    assert vis.tolist() == [[2, 2, 5, 5], [2, 2, 5, 5], [0, 2, 0, 0]]
    assert occ.shape == (6, 3, 4)
    # class 5 is occluded under instance 0; class 2's occluded pixels are OR-ed over its two
    # instances (the original kept only the last one)
    assert occ[4].tolist() == [[0, 1, 0, 0], [0, 1, 0, 0], [0, 0, 0, 0]]
    assert occ[1].tolist() == [[0, 0, 0, 0], [0, 0, 0, 0], [1, 0, 0, 0]]
    assert int(occ.sum()) == 3
    with pytest.raises(ValueError, match="outside 1..6"):
        semantic_targets(torch.tensor([7]), torch.from_numpy(masks[:1]), n_fg=6)


def test_toy_frame_masks_are_consistent():
    f = toy_frame(np.random.default_rng(3), [1, 2, 3])
    m = f["masks"]
    # visible regions never overlap, and each instance is occluded somewhere (under the rim)
    assert ((m == 1).sum(axis=0) <= 1).all()
    assert all((mi == 2).any() for mi in m)
    # boxes are those of the whole masks, inclusive-exclusive
    for box, mi in zip(f["bboxes"], m):
        rows, cols = np.nonzero(mi.any(1))[0], np.nonzero(mi.any(0))[0]
        assert box.tolist() == [rows[0], cols[0], rows[-1] + 1, cols[-1] + 1]


def test_dataset_reads_piles_and_splits_by_pile(tmp_path):
    write_toy_dataset(tmp_path, n_piles=4, frames_per_pile=2, n_fg=5, seed=1)
    train, val = split_piles(["pile_000000", "pile_000001", "pile_000002", "pile_000003"],
                             0.25, seed=0)
    assert len(val) == 1 and not set(train) & set(val) and len(train) == 3
    ds = OcclusionDataset(tmp_path, piles=val)
    assert len(ds) == 2 and {r.pile for r in ds.refs} == set(val)
    img, target, ref = ds[0]
    assert img.shape == (192, 256, 3) and img.dtype == np.uint8
    assert target["masks"].shape[1:] == (192, 256)
    assert len(target["boxes"]) == len(target["labels"]) == len(target["masks"])


def test_a_pile_still_being_written_is_not_read(tmp_path):
    # scenes.generate writes each pile as .<pile>.partial and renames it when it is whole; a
    # training or evaluation started meanwhile must not read half a pile.
    write_toy_dataset(tmp_path, n_piles=2, frames_per_pile=2, n_fg=5, seed=1)
    (tmp_path / "pile_000001").rename(tmp_path / ".pile_000001.partial")
    assert {r.pile for r in OcclusionDataset(tmp_path).refs} == {"pile_000000"}


def test_training_drops_instances_without_visible_pixels():
    f = toy_frame(np.random.default_rng(0), [1, 2])
    f["masks"][0][f["masks"][0] == 1] = 2  # instance 0 now fully hidden
    assert len(clean_instances(f, drop_invisible=True)["labels"]) == 1
    assert len(clean_instances(f, drop_invisible=False)["labels"]) == 2


def test_broken_frame_names_the_file(tmp_path):
    bad = tmp_path / "frame_0000.npz"
    bad.write_bytes(b"PK\x03\x04 not really a zip")
    with pytest.raises(ValueError, match="frame_0000.npz"):
        load_frame(bad)
    np.savez(tmp_path / "frame_0001.npz", img=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ValueError, match="missing labels"):
        load_frame(tmp_path / "frame_0001.npz")


def _coded_frame():
    """Instances painted in pure colours, so the image says which instance each pixel shows."""
    f = toy_frame(np.random.default_rng(5), [1, 2, 3])
    colours = np.array([[255, 0, 0], [0, 255, 0], [0, 0, 255]], dtype=np.uint8)
    img = np.zeros_like(f["img"])
    for c, m in zip(colours, f["masks"]):
        img[m == 1] = c
    f["img"] = img
    return f, colours


@pytest.mark.parametrize("seed", range(4))
def test_augmentation_keeps_image_and_masks_aligned(seed):
    f, colours = _coded_frame()
    cfg = AugmentConfig(colour=False, p_affine=1.0)
    out = augment(f, np.random.default_rng(seed), cfg)
    assert len(out["labels"]) >= 1
    for label, m in zip(out["labels"], out["masks"]):
        vis = m == 1
        if vis.sum() < 50:
            continue
        colour = colours[int(label) - 1]
        # pixels deep inside a visible region show its colour (edges blend bilinearly)
        inner = vis.copy()
        inner[1:-1, 1:-1] = vis[:-2, 1:-1] & vis[2:, 1:-1] & vis[1:-1, :-2] & vis[1:-1, 2:] & \
            vis[1:-1, 1:-1]
        inner[[0, -1], :] = False
        inner[:, [0, -1]] = False
        match = np.all(out["img"][inner] == colour, axis=1)
        assert match.mean() > 0.98
    # masks keep their 0 / 1 / 2 values and the boxes follow the warped whole masks
    assert set(np.unique(out["masks"])) <= {0, 1, 2}
    for box, m in zip(out["bboxes"], out["masks"]):
        rows = np.nonzero((m > 0).any(1))[0]
        assert box[0] == rows[0] and box[2] == rows[-1] + 1


def test_affine_rotation_by_hand():
    # a half turn about the centre of a 4 x 6 image maps pixel (row 0, col 0) to (3, 5)
    f = {"img": np.zeros((4, 6, 3), np.uint8), "labels": np.array([1]),
         "masks": np.zeros((1, 4, 6), np.uint8)}
    f["masks"][0, 0, 0] = 1
    out = warp_frame(f, affine_matrix((4, 6), 1.0, 180.0, 0.0, (0, 0)))
    assert np.argwhere(out["masks"][0]).tolist() == [[3, 5]]


def test_colour_steps_leave_masks_alone():
    f, _ = _coded_frame()
    cfg = AugmentConfig(geometric=False, p_rg_gain=1.0, p_hsv_gain=1.0, p_blur=1.0)
    out = augment(f, np.random.default_rng(0), cfg)
    assert np.array_equal(out["masks"], f["masks"])
    assert not np.array_equal(out["img"], f["img"])


def test_a_warp_moves_the_depth_image_by_nearest_neighbour_with_no_depth_at_the_border():
    f = {"img": np.zeros((4, 6, 3), np.uint8), "labels": np.array([1]),
         "masks": np.ones((1, 4, 6), np.uint8),
         "depth": np.arange(24, dtype=np.float32).reshape(4, 6) / 10 + 0.5}
    out = warp_frame(f, affine_matrix((4, 6), 1.0, 0.0, 0.0, (2, 0)))  # 2 px to the right
    assert np.array_equal(out["depth"][:, 2:], f["depth"][:, :4])
    assert not out["depth"][:, :2].any()
    # the frame of a toy dataset carries a depth image: its layers step up toward the camera
    frame = toy_frame(np.random.default_rng(0), [1, 2], rim=0)
    assert frame["depth"].shape == frame["img"].shape[:2]
    for mask, layer in zip(frame["masks"], (1, 2)):
        vis = mask == 1
        assert np.allclose(frame["depth"][vis], TOY_FLOOR_M - layer * TOY_LAYER_M)
