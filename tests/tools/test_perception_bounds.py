"""The spoiled ground truths of tools.bounds, by hand, and the command on a toy dataset."""
import json

import numpy as np
import pytest

from tools import bounds
from perception.metrics import panoptic_quality
from perception.synthetic import write_toy_dataset


def _object(occluded_rows: int) -> np.ndarray:
    """A 10 x 10 object in a 14 x 14 frame, its top `occluded_rows` rows occluded."""
    m = np.zeros((14, 14), np.uint8)
    m[2:12, 2:12] = 1
    m[2:2 + occluded_rows, 2:12] = 2
    return m


def test_thin_occluded_regions_are_left_out_and_others_kept():
    thin, thick = _object(0), _object(3)
    thin[2, 2:7] = 2  # 5 of 100 pixels
    assert (bounds.without_thin_occluded(thin) == 2).sum() == 0
    assert (bounds.without_thin_occluded(thin) == 1).sum() == 95  # the visible part stays
    assert np.array_equal(bounds.without_thin_occluded(thick), thick)  # 30%: not thin
    assert np.array_equal(bounds.without_thin_occluded(_object(0)), _object(0))


def test_the_occluded_boundary_moves_inside_the_whole_mask():
    m = _object(4)  # rows 2..5 occluded, 6..11 visible
    out = bounds.occluded_boundary_moved(m, 1)
    assert np.array_equal(out > 0, m > 0)  # never leaves the object
    assert (out == 2).sum() == 50 and (out[6, 2:12] == 2).all()  # one more row
    inner = bounds.occluded_boundary_moved(m, -1)
    # the strip's rim is lost on every side: rows 3..4 of columns 3..10
    assert (inner == 2).sum() == 16 and (inner[3:5, 3:11] == 2).all()
    assert (inner == 1).sum() == 84


def test_a_spoiled_truth_scores_what_the_metric_gives_by_hand():
    labels, masks = np.array([1]), np.stack([_object(2)])  # 20% occluded: not thin
    frames = list(bounds.spoiled_frames([(labels, masks)], bounds.without_occluded))
    r = panoptic_quality(frames)
    # whole IoU 80/100 matches; visible IoU 1, occluded IoU 0 (truth non-empty): SQ 0.5
    assert r["mpq"] == pytest.approx(0.5) and r["mdq"] == pytest.approx(1.0)
    r = panoptic_quality(bounds.spoiled_frames([(labels, masks)], None))
    assert r["mpq"] == pytest.approx(1.0)


def test_bounds_command_on_a_toy_dataset(tmp_path, capsys):
    write_toy_dataset(tmp_path / "d", n_piles=2, frames_per_pile=2, n_fg=5, seed=0)
    assert bounds.main(["--data", str(tmp_path / "d"), "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    rows = out["rows"]
    assert set(rows) == set(bounds.SPOILS) and out["n_frames"] == 4
    ceiling = rows["ceiling (the truth itself)"]["mpq"]
    assert 0.5 <= ceiling <= 1.0
    assert all(r["mpq"] <= ceiling + 1e-9 for r in rows.values())
    assert bounds.main(["--data", str(tmp_path / "missing")]) == 2
    assert "tools.bounds: error" in capsys.readouterr().err
