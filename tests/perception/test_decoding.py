"""From detections to instances: the robot's filters and the scoring's small-occluded rule, by
hand and against a brute-force reference."""
import numpy as np
import pytest

from perception import metrics
from perception.data import OCCLUDED, VISIBLE
from perception.decoding import (MIN_OCCLUDED_FRACTION, RAW, SCORED, Decoding,
                                 drop_small_occluded, refilter_completed, robot_filter)


def _four_detections():
    """The frame of the segmenter's test: 0 fully visible, 1 the same object again at a lower
    score, 2 one visible pixel of 145, 3 elsewhere and half hidden."""
    H, W = 20, 30
    masks = np.zeros((4, H, W), np.uint8)
    masks[0, 2:10, 2:10] = VISIBLE
    masks[0, 10:12, 2:10] = OCCLUDED
    masks[1, 3:10, 3:10] = VISIBLE  # visible IoU with 0: 49 / 64
    masks[2, 12:20, 12:30] = OCCLUDED
    masks[2, 12, 12] = VISIBLE
    masks[3, 0:4, 20:30] = VISIBLE
    masks[3, 4:8, 20:30] = OCCLUDED
    boxes = np.array([[2.0, 2, 12, 10], [3, 3, 10, 10], [12, 12, 20, 30], [0, 20, 8, 30]])
    scores = np.array([0.95, 0.9, 0.8, 0.6], np.float32)
    return masks, scores, boxes


def test_robot_filter_by_hand():
    masks, scores, boxes = _four_detections()
    assert robot_filter(masks, scores, boxes) == [0, 3]
    assert robot_filter(masks, scores, boxes, min_visible_ratio=None) == [0, 2, 3]
    assert robot_filter(masks, scores, boxes, mask_nms_thresh=None) == [0, 1, 3]
    assert robot_filter(masks, scores, boxes, None, None) == [0, 1, 2, 3]
    # the order is by score, not by index
    assert robot_filter(masks, scores[::-1].copy(), boxes, None, None) == [3, 2, 1, 0]
    # a detection without a visible pixel goes, whatever the ratio asked
    none_visible = masks.copy()
    none_visible[3][none_visible[3] == VISIBLE] = 0
    assert robot_filter(none_visible, scores, boxes, min_visible_ratio=0.0) == [0, 2]


def _brute_force_filter(masks, scores, min_visible_ratio, mask_nms_thresh):
    """The robot's rule on whole frames: no boxes, no regions."""
    order = sorted(range(len(masks)), key=lambda i: -scores[i])
    cand = []
    for i in order:
        n_vis = int((masks[i] == VISIBLE).sum())
        n_all = int((masks[i] > 0).sum())
        if n_vis and n_vis / n_all > min_visible_ratio:
            cand.append(i)
    kept = []
    for i in cand:
        vis = masks[i] == VISIBLE
        if all(metrics.mask_iou(vis[None], (masks[j] == VISIBLE)[None])[0, 0] <= mask_nms_thresh
               for j in kept):
            kept.append(i)
    return kept


def test_robot_filter_matches_a_brute_force_reference():
    rng = np.random.default_rng(0)
    H, W = 24, 32
    for _ in range(200):
        n = int(rng.integers(0, 7))
        masks = np.zeros((n, H, W), np.uint8)
        boxes = np.zeros((n, 4))
        for i in range(n):
            y1, x1 = rng.integers(0, H - 4), rng.integers(0, W - 4)
            y2, x2 = y1 + rng.integers(3, 12), x1 + rng.integers(3, 12)
            masks[i, y1:y2, x1:x2] = rng.choice([0, VISIBLE, OCCLUDED],
                                                size=masks[i, y1:y2, x1:x2].shape,
                                                p=[0.1, 0.6, 0.3])
            # a box bounding the mask, from fractional corners as the model gives them
            boxes[i] = [y1 - rng.random(), x1 - rng.random(), y2 - 1 + rng.random(),
                        x2 - 1 + rng.random()]
        scores = rng.permutation(n) / max(n, 1) + 0.01
        ratio, thresh = float(rng.choice([0.1, 0.5])), float(rng.choice([0.1, 0.3]))
        assert robot_filter(masks, scores, boxes, ratio, thresh) == \
            _brute_force_filter(masks, scores, ratio, thresh)


def test_completed_masks_are_filtered_again_by_hand():
    # completed masks, by hand: two detections of one 8 x 8 object, which a trusted fit clipped
    # to the same visible square (visible IoU 1), and another object, half hidden
    masks = np.zeros((3, 20, 40), np.uint8)
    masks[0, 2:10, 2:10] = VISIBLE
    masks[1, 2:10, 2:10] = VISIBLE
    masks[1, 10:12, 2:10] = OCCLUDED  # the same object, drawn 20% hidden
    masks[2, 2:10, 30:38] = VISIBLE  # another object
    masks[2, 10:19, 30:38] = OCCLUDED  # 72 of 136 px hidden: visible ratio 0.47
    scores = np.array([0.7, 0.9, 0.8], np.float32)
    assert refilter_completed(masks, scores) == [1, 2]  # by score; 0 overlaps 1 by IoU 1
    assert refilter_completed(masks, scores, mask_nms_thresh=None) == [1, 2, 0]
    # a completion that hides an object under 10% visible drops it; an emptied mask goes too
    hidden = masks.copy()
    hidden[2, 2:10, 30:38] = OCCLUDED
    hidden[2, 2, 30] = VISIBLE  # 1 of 136 px visible
    hidden[0] = 0
    assert refilter_completed(hidden, scores) == [1]
    assert refilter_completed(hidden, scores, min_visible_ratio=None) == [1, 2, 0]
    assert refilter_completed(masks[:0], scores[:0]) == []


def test_low_scored_detections_their_fits_do_not_explain_are_dropped_by_hand(monkeypatch):
    # three objects apart, 100 visible px each as the network drew them; the fits of 0 and 1 are
    # spoken against by 80 px (0.8 of what was seen), that of 2 by 10 px, and 3 had none
    from perception import completion
    from perception.completion import Fit, unexplained
    from perception.decoding import UNEXPLAINED_MAX_SCORE, robot_instances

    masks = np.zeros((4, 20, 80), np.uint8)
    for k in range(4):
        masks[k, 2:12, 2 + 20 * k:12 + 20 * k] = VISIBLE
    boxes = np.array([[2, 2 + 20 * k, 12, 12 + 20 * k] for k in range(4)], np.float32)

    def fit(against_px: int) -> Fit:
        return Fit(np.eye(4), 1.0, 0.0, against_px, 0, 0, (0, 20, 0, 80), 100)

    fits = [fit(80), fit(80), fit(10), None]
    assert [unexplained(f, m) for f, m in zip(fits, masks)] == [True, True, False, False]
    assert not unexplained(fit(40), masks[0]) and unexplained(fit(41), masks[0])  # 0.4 of 100
    monkeypatch.setattr(completion, "completed_masks", lambda m, labels, *geometry: (m.copy(), fits))
    scores = np.array([0.9, UNEXPLAINED_MAX_SCORE - 0.01, 0.3, 0.2], np.float32)
    keep, kept = robot_instances(masks, scores, boxes, [1, 2, 3, 4], geometry=(None, None, None))
    # 0 scores high enough to stay unexplained; 1 does not; 2's fit explains it; 3 had no fit
    assert keep.tolist() == [0, 2, 3]
    np.testing.assert_array_equal(kept, masks[[0, 2, 3]])


def test_small_occluded_regions_are_dropped_by_hand():
    masks = np.zeros((3, 10, 20), np.uint8)
    masks[0, :, :10] = VISIBLE  # 100 visible
    masks[0, 0, 10:14] = OCCLUDED  # 4 of 104: under 5%, dropped
    masks[1, :, :10] = VISIBLE
    masks[1, 0, 10:16] = OCCLUDED  # 6 of 106: kept
    masks[2, :5, :] = OCCLUDED  # nothing visible, all occluded: kept
    before = masks.copy()
    out = drop_small_occluded(masks, 0.05)
    assert np.array_equal(masks, before)  # the input is left as it was
    assert (out[0] == OCCLUDED).sum() == 0 and (out[0] == VISIBLE).sum() == 100
    assert (out[0, 0, 10:14] == 0).all()  # background, not visible: the object is smaller
    assert np.array_equal(out[1:], masks[1:])
    assert np.array_equal(drop_small_occluded(masks, 0.0), masks)
    mine = masks.copy()
    assert drop_small_occluded(mine, 0.05, in_place=True) is mine
    assert np.array_equal(mine, out)


def test_raw_decoding_leaves_the_detections_as_they_are():
    masks, scores, boxes = _four_detections()
    pred = {"labels": np.array([1, 1, 2, 3]), "scores": scores, "boxes": boxes, "masks": masks,
            "sem_visible": np.zeros((20, 30), int)}
    out = RAW(pred)
    assert all(out[k] is pred[k] for k in pred)


def test_scored_decoding_keeps_the_robots_instances_and_drops_small_occluded_regions():
    assert SCORED.min_occluded_fraction == MIN_OCCLUDED_FRACTION == 0.05
    masks, scores, boxes = _four_detections()
    masks[0, 10:12, 2:10] = 0
    masks[0, 10, 2:4] = OCCLUDED  # 2 of 66: dropped
    pred = {"labels": np.array([1, 1, 2, 3]), "scores": scores, "boxes": boxes, "masks": masks,
            "sem_visible": np.ones((20, 30), int)}
    out = SCORED(pred)
    assert out["labels"].tolist() == [1, 3] and out["scores"].tolist() == pytest.approx([0.95, 0.6])
    assert np.array_equal(out["boxes"], boxes[[0, 3]])
    assert (out["masks"][0] == OCCLUDED).sum() == 0 and (out["masks"][0] == VISIBLE).sum() == 64
    assert np.array_equal(out["masks"][1], masks[3])  # 40 of 80 occluded: kept
    assert out["sem_visible"] is pred["sem_visible"]  # the semantic maps are not decoded
    # filters only
    kept = Decoding(min_occluded_fraction=0.0)(pred)
    assert (kept["masks"][0] == OCCLUDED).sum() == 2
    assert SCORED.to_dict() == {"min_visible_ratio": 0.1, "mask_nms_thresh": 0.3,
                                "min_occluded_fraction": 0.05, "complete": False}
