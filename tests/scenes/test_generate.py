"""python -m scenes.generate: files, determinism, resume, bad input."""
import json
import os
import subprocess
import sys

import numpy as np
import pytest
from pycocotools import mask as rle

from scenes import generate


def _run(out, *extra):
    return generate.main(["--out", str(out), "--piles", "1", "--seed", "5", "--objects", "4",
                          *extra])


@pytest.fixture(scope="module")
def dataset(tmp_path_factory):
    out = tmp_path_factory.mktemp("ds")
    assert _run(out) == 0
    return out


def test_layout_and_npz_fields(dataset):
    assert (dataset / "class_names.txt").read_text().split()[8] == "composition_book"
    frames = sorted((dataset / "pile_000000").glob("frame_*.npz"))
    assert frames
    with np.load(frames[0]) as f:
        assert set(f.files) >= {"img", "labels", "bboxes", "masks", "depth", "K", "cam_pose",
                                "pile_id", "seed"}
        assert f["bboxes"].dtype == np.float32 and f["bboxes"].shape == (len(f["labels"]), 4)
        assert f["masks"].dtype == np.uint8 and f["masks"].shape[1:] == (480, 640)
        assert int(f["seed"]) == 5 and int(f["pile_id"]) == 0


def test_coco_annotations_match_the_npz_masks(dataset):
    coco = json.loads((dataset / "annotations.json").read_text())
    assert len(coco["categories"]) == 40
    image = coco["images"][0]
    anns = [a for a in coco["annotations"] if a["image_id"] == image["id"]]
    with np.load(dataset / image["file_name"]) as f:
        masks, labels = f["masks"], f["labels"]
    assert len(anns) == len(labels)
    for ann, mask, label in zip(anns, masks, labels):
        assert ann["category_id"] == label
        np.testing.assert_array_equal(rle.decode(ann["segmentation"]), mask > 0)
        np.testing.assert_array_equal(rle.decode(ann["visible_mask"]), mask == 1)
        np.testing.assert_array_equal(rle.decode(ann["invisible_mask"]), mask == 2)
        x, y, w, h = ann["bbox"]
        ys, xs = np.nonzero(mask > 0)
        assert (x, y, x + w, y + h) == (xs.min(), ys.min(), xs.max() + 1, ys.max() + 1)


def test_same_seed_gives_identical_masks(dataset, tmp_path):
    assert _run(tmp_path) == 0
    for a in sorted((dataset / "pile_000000").glob("*.npz")):
        with np.load(a) as fa, np.load(tmp_path / "pile_000000" / a.name) as fb:
            assert fa["masks"].tobytes() == fb["masks"].tobytes()
            np.testing.assert_array_equal(fa["img"], fb["img"])


def test_rerun_resumes_and_discards_a_half_written_pile(dataset, tmp_path, capsys):
    out = tmp_path / "ds"
    assert _run(out) == 0
    first = (out / "pile_000000" / "frame_0000.npz").stat().st_mtime_ns
    # An interrupted second pile: its partial folder must not survive nor count as done.
    partial = out / ".pile_000001.partial"
    partial.mkdir()
    (partial / "frame_0000.npz").write_bytes(b"truncated")
    capsys.readouterr()
    assert generate.main(["--out", str(out), "--piles", "2", "--seed", "5", "--objects", "4"]) == 0
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["piles"] == [0, 1]
    assert (out / "pile_000000" / "frame_0000.npz").stat().st_mtime_ns == first  # skipped
    assert not partial.exists() and (out / "pile_000001").is_dir()
    assert len(json.loads((out / "annotations.json").read_text())["images"]) == \
        len(list(out.glob("pile_*/frame_*.npz")))
    assert not list(out.rglob(".*tmp*"))


@pytest.mark.parametrize("args, words", [
    (["--piles", "0"], "--piles"),
    (["--piles", "1", "--only", "rubber_duck"], "valid names"),
    (["--piles", "1", "--objects", "41"], "--objects"),
])
def test_bad_input_is_one_line_exit_2_and_writes_nothing(tmp_path, args, words):
    out = tmp_path / "never"
    proc = subprocess.run([sys.executable, "-m", "scenes.generate", "--out", str(out), *args],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    lines = [ln for ln in proc.stderr.splitlines() if ln.strip()]
    assert len(lines) == 1 and words in lines[0]
    assert not out.exists()


def test_unwritable_out_is_a_usage_error(tmp_path):
    blocker = tmp_path / "a_file"
    blocker.write_text("")
    proc = subprocess.run([sys.executable, "-m", "scenes.generate", "--out",
                           str(blocker / "sub"), "--piles", "1"],
                          capture_output=True, text=True, timeout=60)
    assert proc.returncode == 2
    assert "not a writable folder" in proc.stderr and len(proc.stderr.strip().splitlines()) == 1
    if os.geteuid() != 0:  # root writes anywhere; a read-only folder is only a check for others
        ro = tmp_path / "ro"
        ro.mkdir(mode=0o500)
        assert generate.main(["--out", str(ro / "x"), "--piles", "1"]) == 2


def test_growing_a_dataset_merges_every_pile(dataset, tmp_path, capsys):
    """A run with --first-pile adds piles; annotations.json must cover the old ones too."""
    out = tmp_path / "ds"
    assert _run(out) == 0
    assert generate.main(["--out", str(out), "--piles", "1", "--first-pile", "3", "--seed", "5",
                          "--objects", "4"]) == 0
    coco = json.loads((out / "annotations.json").read_text())
    frames = sorted(str(f.relative_to(out)) for f in out.glob("pile_*/frame_*.npz"))
    assert {f.split("/")[0] for f in frames} == {"pile_000000", "pile_000003"}
    assert sorted(im["file_name"] for im in coco["images"]) == frames
    assert len({im["id"] for im in coco["images"]}) == len(frames)
    summary = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert summary["piles"] == [3] and summary["images"] == len(frames)


def test_a_dataset_refuses_piles_drawn_otherwise_and_a_second_writer(dataset, tmp_path, capsys):
    out = tmp_path / "ds"
    assert _run(out) == 0
    assert json.loads((out / "dataset.json").read_text()) == {"seed": 5, "objects": 4,
                                                              "object_ids": None}
    capsys.readouterr()
    assert generate.main(["--out", str(out), "--piles", "2", "--seed", "6", "--objects", "4"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "other settings (seed 5, not 6)" in err
    assert not (out / "pile_000001").exists()
    hold = ("import sys, time\nfrom scenes.files import folder_lock\n"
            "with folder_lock(sys.argv[1]):\n    print('held', flush=True)\n    time.sleep(60)\n")
    proc = subprocess.Popen([sys.executable, "-c", hold, str(out)], stdout=subprocess.PIPE,
                            text=True)
    try:
        assert proc.stdout.readline().strip() == "held"
        assert generate.main(["--out", str(out), "--piles", "2", "--seed", "5",
                              "--objects", "4"]) == 2
        assert f"in use by process {proc.pid}" in capsys.readouterr().err
    finally:
        proc.kill()
        proc.wait(timeout=10)


def test_piles_built_on_ray_are_the_local_ones_byte_for_byte(tmp_path, local_ray):
    args = ["--piles", "4", "--seed", "5", "--objects", "3", "--workers", "2"]
    assert generate.main(["--out", str(tmp_path / "local"), *args]) == 0
    assert generate.main(["--out", str(tmp_path / "ray"), *args, "--backend", "ray"]) == 0
    files = sorted(p.relative_to(tmp_path / "local") for p in (tmp_path / "local").rglob("*")
                   if p.is_file() and p.name != ".lock")
    assert len([f for f in files if f.suffix == ".npz"]) >= 4
    for f in files:
        assert (tmp_path / "ray" / f).read_bytes() == (tmp_path / "local" / f).read_bytes(), f


def test_ray_asked_for_without_ray_is_one_line(tmp_path, capsys, monkeypatch):
    import sys
    monkeypatch.setitem(sys.modules, "ray", None)  # as when the extra is not installed
    with pytest.raises(SystemExit) as code:
        generate.main(["--out", str(tmp_path / "d"), "--piles", "1", "--backend", "ray"])
    err = capsys.readouterr().err
    assert code.value.code == 2 and err.count("\n") == 1
    assert "pip install -e '.[cluster]'" in err and not (tmp_path / "d").exists()
