"""python -m scenes.view: a frame drawn to a PNG, and bad input refused in one line."""
import numpy as np
import pytest

from scenes import view


@pytest.mark.parametrize("content, words", [
    (b"", "not a readable frame"),  # empty
    (b"PK\x03\x04 truncated", "not a readable frame"),  # a zip cut short
    (b"hello\n", "not a readable frame"),  # text, which numpy would take for a pickle
])
def test_a_file_that_is_no_frame_is_one_line_exit_2(tmp_path, capsys, content, words):
    frame = tmp_path / "frame_0000.npz"
    frame.write_bytes(content)
    assert view.main([str(frame), "--out", str(tmp_path / "o.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and words in err and str(frame) in err
    assert not (tmp_path / "o.png").exists()


def test_an_npz_without_a_frame_s_arrays_names_what_it_lacks(tmp_path, capsys):
    frame = tmp_path / "frame_0000.npz"
    np.savez(frame, img=np.zeros((4, 4, 3), np.uint8))
    assert view.main([str(frame), "--out", str(tmp_path / "o.png")]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "no 'labels', 'masks' array" in err


def test_a_frame_is_drawn(tmp_path):
    frame = tmp_path / "frame_0000.npz"
    masks = np.zeros((1, 8, 8), np.uint8)
    masks[0, 2:5, 2:5] = 1
    np.savez(frame, img=np.full((8, 8, 3), 200, np.uint8), labels=np.array([3]), masks=masks)
    assert view.main([str(frame), "--out", str(tmp_path / "o.png")]) == 0
    assert (tmp_path / "o.png").stat().st_size > 0
