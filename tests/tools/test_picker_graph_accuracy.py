"""The occlusion graph of detections against the truth, on frames built by hand: a box lying on a
larger one, seen exactly, then with the lower one's occluded region missed."""
import numpy as np
import pytest

from perception.types import Instance, mask_bbox
from tools.graph_accuracy import GraphCounts, frame_counts, main, match, truth_instances

H, W = 40, 60


def _instance(visible, occluded, score=1.0, label=1) -> Instance:
    return Instance(label=label, name=str(label), score=score, bbox=mask_bbox(visible | occluded),
                    visible=visible, occluded=occluded)


@pytest.fixture
def pile():
    """Object 0 (rows 5-15, cols 5-25, 200 px) lies on object 1 (rows 5-30, cols 5-45, 1000 px):
    1 is 200 px hidden, a ratio of 0.2, so only 0 is free."""
    top = np.zeros((H, W), bool)
    top[5:15, 5:25] = True
    under = np.zeros((H, W), bool)
    under[5:30, 5:45] = True
    masks = np.zeros((2, H, W), np.uint8)
    masks[0][top] = 1
    masks[1][under & ~top] = 1
    masks[1][under & top] = 2
    return {"labels": np.array([3, 7]), "masks": masks}


def test_exact_detections_reproduce_the_true_graph(pile):
    truth = truth_instances(pile)
    assert [t.label for t in truth] == [3, 7]
    c = frame_counts(truth, truth)
    assert (c.objects, c.detections, c.matched) == (2, 2, 2)
    assert (c.true_edges, c.predicted_edges, c.correct_edges) == (1, 1, 1)
    assert (c.clear, c.clear_correct) == (1, 1)  # only the top one is clear, and truly free
    assert (c.first_picks, c.first_buried, c.oracle_first_buried) == (1, 0, 0)


def test_a_missed_occluded_region_makes_the_lower_object_look_clear(pile):
    truth = truth_instances(pile)
    # The detector finds both objects but sees nothing hidden under the top one, and trusts the
    # lower object more: random picking takes it first, and would drag the top one along.
    detections = [_instance(truth[0].visible, np.zeros((H, W), bool), score=0.6),
                  _instance(truth[1].visible, np.zeros((H, W), bool), score=0.9)]
    c = frame_counts(detections, truth)
    assert (c.true_edges, c.predicted_edges, c.correct_edges) == (1, 0, 0)
    assert (c.clear, c.clear_correct) == (2, 1)
    assert (c.first_buried, c.oracle_first_buried) == (1, 0)
    total = GraphCounts()
    total.add(c)
    total.add(frame_counts(truth, truth))
    r = total.rates()
    assert r["edge_recall"] == pytest.approx(1 / 2)
    assert r["edge_precision"] == pytest.approx(1.0)
    assert r["clear_precision"] == pytest.approx(2 / 3)
    assert r["first_buried_rate"] == pytest.approx(1 / 2)


def test_the_depth_image_shows_what_the_masks_missed(pile):
    # The same detections, with the frame's depth image from a camera 1 m above, looking
    # straight down: the top object's face is 3 cm above the lower one's. Random picking now
    # takes the top one first, as the task loop does.
    truth = truth_instances(pile)
    detections = [_instance(truth[0].visible, np.zeros((H, W), bool), score=0.6),
                  _instance(truth[1].visible, np.zeros((H, W), bool), score=0.9)]
    height = np.zeros((H, W))
    height[truth[1].visible] = 0.02
    height[truth[0].visible] = 0.05
    K = np.array([[400.0, 0.0, W / 2], [0.0, 400.0, H / 2], [0.0, 0.0, 1.0]])
    down = np.diag([1.0, -1.0, -1.0, 1.0])
    down[2, 3] = 1.0
    c = frame_counts(detections, truth, (1.0 - height, K, down))
    assert (c.first_buried, c.oracle_first_buried) == (0, 0)
    # with a flat depth image nothing rises, and the score decides as before
    assert frame_counts(detections, truth, (np.ones((H, W)), K, down)).first_buried == 1


def test_match_keeps_one_detection_per_object_by_score(pile):
    truth = truth_instances(pile)
    shifted = np.zeros((H, W), bool)
    shifted[5:15, 15:35] = True  # half on the top object: IoU 1/3
    detections = [_instance(truth[0].visible, truth[0].occluded),
                  _instance(truth[0].visible, truth[0].occluded), _instance(shifted, shifted & False)]
    assert match(detections, truth, [0.7, 0.8, 0.9]) == {1: 0}
    c = frame_counts(detections, truth)
    assert (c.detections, c.matched) == (3, 1)


def test_no_detection_gives_no_first_choice(pile):
    c = frame_counts([], truth_instances(pile))
    assert (c.objects, c.first_picks, c.first_buried, c.oracle_first_buried) == (2, 0, 0, 0)
    assert c.rates()["first_buried_rate"] is None


def test_a_folder_without_a_dataset_is_a_usage_error(tmp_path, capsys):
    assert main(["--data", str(tmp_path)]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("tools.graph_accuracy: error:") and "\n" not in err
