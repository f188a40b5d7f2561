"""tools.recall: its pure parts by hand, and the extra proposals reaching the box head."""
import numpy as np
import pytest
import torch

from perception.model import ModelConfig, OcclusionSegmentationModel
from perception.synthetic import toy_frame
from tools.recall import (extra_proposals, found_by, hidden_fraction, posterior_table,
                          true_classes_first)

SMALL = dict(n_fg_class=5, width=8, min_size=192, max_size=256, anchor_scales=(4.0, 8.0),
             rpn_batch=32, roi_batch=16, rpn_pre_nms_train=200, rpn_post_nms_train=50)


def test_hidden_fraction_counts_occluded_over_visible_and_occluded():
    masks = np.zeros((3, 2, 4), dtype=np.uint8)
    masks[0, 0, :3] = 1  # 3 visible
    masks[0, 1, 0] = 2  # 1 occluded
    masks[1, :, :] = 2  # wholly hidden
    assert hidden_fraction(masks).tolist() == [0.25, 1.0, 0.0]  # the empty one: 0


def test_posterior_table_bins_by_hidden_fraction_the_last_bin_closed():
    hidden = np.array([0.0, 0.05, 0.3, 0.95, 1.0])
    p_true = np.array([0.9, 0.7, 0.04, 0.2, 0.6])
    top = np.array([True, True, False, False, True])
    found = np.array([True, False, False, True, True])
    rows = posterior_table(hidden, p_true, top, found, bins=(0.0, 0.1, 0.5, 0.9, 1.0))
    assert [r["objects"] for r in rows] == [2, 1, 0, 2]
    first, second, empty, last = rows
    assert first["p_true_mean"] == pytest.approx(0.8)
    assert first["p_true_over_0.5"] == 1.0 and first["top_class_right"] == 1.0
    assert second["p_true_over_0.05"] == 0.0 and second["top_class_right"] == 0.0
    assert np.isnan(empty["p_true_mean"])
    assert last["p_true_mean"] == pytest.approx(0.4)  # 1.0 falls in the last bin
    assert last["p_true_over_0.5"] == 0.5 and last["p_true_over_0.05"] == 1.0
    assert first["found_by_kept"] == 0.5 and second["found_by_kept"] == 0.0
    assert last["found_by_kept"] == 1.0


def test_found_by_needs_the_class_and_half_the_whole_mask():
    gt = np.zeros((2, 8, 8), dtype=np.uint8)
    gt[0, 0:4, 0:4] = 1  # 16 px
    gt[0, 0:4, 4:6] = 2  # 8 px hidden: the whole mask is 24 px
    gt[1, 6:8, 6:8] = 1
    masks = np.zeros((2, 8, 8), dtype=np.uint8)
    masks[0, 0:4, 0:4] = 1  # the visible part only: IoU 16 / 24, over 0.5
    masks[1, 6:8, 6:8] = 1  # on object 1, but named as object 0's class
    kept = {"labels": np.array([5, 5]), "masks": masks}
    assert found_by(kept, np.array([5, 7]), gt).tolist() == [True, False]
    small = masks.copy()
    small[0, 0:4, 2:4] = 0  # 8 px: IoU 8 / 24, under 0.5
    assert found_by({"labels": np.array([5, 5]), "masks": small}, np.array([5, 7]),
                    gt).tolist() == [False, False]
    assert found_by({"labels": np.zeros(0, int), "masks": masks[:0]}, np.array([5, 7]),
                    gt).tolist() == [False, False]


def test_true_classes_first_raises_only_right_class_detections_on_an_object():
    gt = np.zeros((1, 8, 8), dtype=np.uint8)
    gt[0, 2:6, 2:6] = 1
    masks = np.zeros((3, 8, 8), dtype=np.uint8)
    masks[0, 2:6, 2:6] = 1  # on the object, the wrong class, scored higher
    masks[1, 2:6, 2:6] = 1  # on the object, the right class
    masks[2, 0:2, 6:8] = 1  # the right class, but elsewhere
    pred = {"labels": np.array([2, 3, 3]), "scores": np.array([0.8, 0.3, 0.6], np.float32),
            "masks": masks}
    out = true_classes_first(pred, np.array([3]), gt)
    assert out["scores"].tolist() == pytest.approx([0.8, 1.3, 0.6])
    assert pred["scores"].tolist() == pytest.approx([0.8, 0.3, 0.6])  # not changed in place
    same = true_classes_first(pred, np.array([], dtype=int), gt[:0])
    assert same["scores"] is pred["scores"]


def test_extra_proposals_reach_the_box_head_in_the_transform_s_scale():
    torch.manual_seed(0)
    model = OcclusionSegmentationModel(ModelConfig(**{**SMALL, "min_size": 96,
                                                       "max_size": 128})).eval()
    model.set_inference(proposals=4)
    seen = []
    heads = model.roi_heads.forward

    def spy(levels, proposals, sizes, targets=None):
        seen.append([p.clone() for p in proposals])
        return heads(levels, proposals, sizes, targets)

    model.roi_heads.forward = spy
    img = toy_frame(np.random.default_rng(0), [1, 2])["img"]  # 192 x 256: the model's half
    extra = np.array([[40.0, 80.0, 120.0, 160.0], [0.0, 0.0, 192.0, 256.0]], np.float32)
    with torch.no_grad():
        model([img])
        with extra_proposals(model, [extra]):
            model([img])
        model([img])  # and after the block, the model is as it was
    plain, more, after = seen
    assert len(more[0]) == len(plain[0]) + 2
    assert torch.equal(more[0][:len(plain[0])], plain[0])
    assert np.allclose(more[0][len(plain[0]):].numpy(),
                       [[20.0, 40.0, 60.0, 80.0], [0.0, 0.0, 96.0, 128.0]])
    assert torch.equal(after[0], plain[0])
