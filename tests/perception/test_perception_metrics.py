"""mPQ and the semantic mIoUs on hand-made cases, against values computed by hand."""
import math

import numpy as np
import pytest

from perception.metrics import (mask_iou, mean_over_sequences, occluded_miou, panoptic_quality,
                                visible_miou)

# 1 x 10 frames: a row of pixels is enough to build every case by hand
A = np.array([[1, 1, 1, 1, 1, 1, 2, 2, 2, 2, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0]], dtype=np.uint8)
B = np.array([[0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 2, 2, 0, 0, 0, 0, 0]], dtype=np.uint8)
C = np.array([[0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 1, 1, 1, 1, 0]], dtype=np.uint8)


def frame(labels, masks, scores=None):
    d = {"labels": np.array(labels), "masks": np.stack(masks) if masks else
         np.zeros((0, 1, 20), np.uint8)}
    if scores is not None:
        d["scores"] = np.array(scores, dtype=float)
    return d


def test_perfect_prediction_scores_one():
    gt = frame([1, 2], [A, B])
    r = panoptic_quality([(frame([1, 2], [A, B], [0.9, 0.8]), gt)])
    assert r["mpq"] == pytest.approx(1.0)
    assert r["msq"] == r["mdq"] == r["map"] == pytest.approx(1.0)


def test_unoccluded_object_predicted_unoccluded_counts_half_on_the_occluded_term():
    # C has no occluded pixel; predicting it exactly: visible IoU 1, occluded IoU 0.5
    r = panoptic_quality([(frame([3], [C], [0.9]), frame([3], [C]))])
    assert r["msq_vis"] == pytest.approx(1.0)
    assert r["msq_occ"] == pytest.approx(0.5)
    assert r["mpq"] == pytest.approx(0.75)


def test_missed_instance_is_a_false_negative():
    # class 1 has A and (a second instance) B; only A is found: DQ = 1 / (1 + 0.5 * 1)
    r = panoptic_quality([(frame([1], [A], [0.9]), frame([1, 1], [A, B]))])
    assert r["mdq"] == pytest.approx(2 / 3)
    assert r["mpq"] == pytest.approx(2 / 3)
    assert r["map"] == pytest.approx(0.5)  # recall stops at 1/2 with precision 1


def test_false_positive_lowers_dq_only():
    # a second class-1 prediction where nothing of class 1 is: DQ = 1 / (1 + 0.5 * 1)
    r = panoptic_quality([(frame([1, 1], [A, C], [0.9, 0.3]), frame([1], [A]))])
    assert r["msq"] == pytest.approx(1.0)
    assert r["mpq"] == pytest.approx(2 / 3)
    assert r["map"] == pytest.approx(1.0)  # the false positive ranks after the true one


def test_wrong_class_is_a_miss_and_its_class_without_truth_is_skipped():
    # B is class 2 but predicted as class 5: class 2 scores 0, class 5 (no truth) is NaN and
    # skipped; class 1 is perfect: mPQ = (1 + 0) / 2
    r = panoptic_quality([(frame([1, 5], [A, B], [0.9, 0.8]), frame([1, 2], [A, B]))])
    assert r["mpq"] == pytest.approx(0.5)
    assert set(r["pq_per_class"]) == {1, 2}
    assert r["pq_per_class"][2] == 0.0


def test_partial_masks_by_hand():
    # truth: visible 0..5, occluded 6..9; prediction: visible 1..6, occluded 7..9
    pred = np.array([[0, 1, 1, 1, 1, 1, 1, 2, 2, 2] + [0] * 10], dtype=np.uint8)
    r = panoptic_quality([(frame([1], [pred], [0.9]), frame([1], [A]))])
    # whole IoU 9/10 >= 0.5: a match; visible IoU 5/7; occluded IoU 3/4
    assert r["msq_vis"] == pytest.approx(5 / 7)
    assert r["msq_occ"] == pytest.approx(3 / 4)
    assert r["mpq"] == pytest.approx((5 / 7 + 3 / 4) / 2)


def test_whole_mask_iou_below_half_does_not_match():
    pred = np.array([[1, 1, 1, 1] + [0] * 16], dtype=np.uint8)  # whole IoU 4/10
    r = panoptic_quality([(frame([1], [pred], [0.9]), frame([1], [A]))])
    assert r["mpq"] == 0.0 and r["mdq"] == 0.0


def test_a_second_prediction_on_a_taken_truth_is_a_false_positive():
    # both predictions see A as their best match; the lower-scoring one is a false positive even
    # though it overlaps A well (VOC rule of the original)
    near = A.copy()
    near[0, 0] = 0
    r = panoptic_quality([(frame([1, 1], [near, A], [0.5, 0.9]), frame([1], [A]))])
    assert r["mdq"] == pytest.approx(2 / 3)
    assert r["msq"] == pytest.approx(1.0)  # the higher score took A, with exact masks


def test_counts_pool_over_the_frames_of_a_sequence():
    # frame 1: class 1 found; frame 2: class 1 missed -> TP 1, FN 1 over the sequence: DQ 2/3,
    # not the mean of per-frame PQs (1 and 0)
    frames = [(frame([1], [A], [0.9]), frame([1], [A])),
              (frame([], []) | {"scores": np.zeros(0)}, frame([1], [A]))]
    assert panoptic_quality(frames)["mpq"] == pytest.approx(2 / 3)


def test_mean_over_piles_skips_nan():
    r = mean_over_sequences([{"mpq": 1.0}, {"mpq": 0.5}, {"mpq": float("nan")}])
    assert r["mpq"] == pytest.approx(0.75)


def test_mask_iou_empty_pair_is_half():
    empty = np.zeros((1, 5), bool)
    assert mask_iou(empty, empty)[0, 0] == 0.5
    assert mask_iou(np.array([[1, 1, 0, 0, 0]], bool), np.array([[0, 1, 1, 0, 0]], bool))[0, 0] \
        == pytest.approx(1 / 3)


def test_visible_miou_by_hand():
    gt = np.array([[0, 0, 1, 1, -1]])
    pred = np.array([[0, 1, 1, 1, 2]])  # the last pixel is ignored
    # background: 1 / 2; class 1: 2 / 3; class 2 appears only on an ignored pixel: absent
    assert visible_miou([(pred, gt)]) == pytest.approx((1 / 2 + 2 / 3) / 2)


def test_occluded_miou_by_hand():
    gt = np.array([[[0, 0, 1, 1]], [[0, 0, 0, 0]]])
    pred = np.array([[[0, 1, 1, 1]], [[0, 0, 0, 0]]])
    # class 1: negative region 1/2, positive 2/3; class 2: negative 1, no positive (NaN)
    want = ((1 / 2 + 2 / 3) / 2 + 1.0) / 2
    assert occluded_miou([(pred, gt)]) == pytest.approx(want)
    assert math.isnan(occluded_miou([(pred, np.full_like(gt, -1))]))
