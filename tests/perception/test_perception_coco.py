"""COCO-amodal datasets: our frames exported and read back are the same frames, train the same
model and score the same, and a file that is no such dataset is refused in one line."""
import json

import numpy as np
import pytest

from perception.coco import CocoSet, dataset_root, main as coco_main
from perception.data import OcclusionDataset, list_frames, load_frame, read_class_names
from perception.evaluate import evaluate_model
from perception.checkpoint import load_model
from perception.synthetic import TOY_MODEL_CONFIG, write_toy_dataset
from perception.train import TrainConfig, train
from perception.train import main as train_main


@pytest.fixture(scope="module")
def both(tmp_path_factory):
    """A toy dataset of npz frames, and the same frames as a COCO-amodal set."""
    npz = tmp_path_factory.mktemp("npz")
    write_toy_dataset(npz, n_piles=2, frames_per_pile=2, n_fg=4, seed=1, objects=(3, 3))
    coco = tmp_path_factory.mktemp("coco")
    assert coco_main(["--data", str(npz), "--out", str(coco)]) == 0
    return npz, coco / "annotations.json", coco / "images"


def test_an_exported_frame_reads_back_as_the_same_frame(both):
    npz, ann, images = both
    root = dataset_root(ann, images)
    assert read_class_names(root) == read_class_names(npz)
    a, b = list_frames(npz), list_frames(root)
    assert [r.pile for r in a] == [r.pile for r in b]
    for ra, rb in zip(a, b):
        fa, fb = load_frame(ra.path), rb.load()
        assert np.array_equal(fa["img"], fb["img"])
        keep = (fa["masks"] > 0).any(axis=(1, 2))
        assert np.array_equal(fa["masks"][keep], fb["masks"])
        assert np.array_equal(fa["labels"][keep], fb["labels"])


def test_training_and_scoring_through_coco_match_the_npz_frames(both, tmp_path, one_thread):
    npz, ann, images = both
    runs = {}
    for name, data, imgs in (("npz", npz, None), ("coco", ann, images)):
        cfg = TrainConfig(data=str(data), images=None if imgs is None else str(imgs),
                          out=str(tmp_path / name), iters=6, lr=0.02, warmup_iters=2,
                          augment=True, eval_every=6, checkpoint_every=6, log_every=1, seed=3,
                          model=TOY_MODEL_CONFIG)
        train(cfg, progress=False)
        log = [json.loads(line) for line in
               (tmp_path / name / "log.jsonl").read_text().splitlines() if '"loss"' in line]
        model, _, _ = load_model(tmp_path / name / "last.pt")
        scores = evaluate_model(model, OcclusionDataset(cfg.root))["mean"]
        runs[name] = ([r["loss"] for r in log], scores["mpq"])
    assert runs["npz"][0] and runs["npz"] == runs["coco"]


@pytest.mark.parametrize("content, words", [
    ("not json", "not JSON"),
    (json.dumps({"images": []}), "holds images, annotations and categories"),
    (json.dumps({"images": [{"id": 1, "file_name": "a.png"}], "categories": [{"id": 1, "name": "x"}],
                 "annotations": [{"id": 5, "image_id": 2, "category_id": 1}]}),
     "annotation 5 names image 2"),
    (json.dumps({"images": [{"id": 1, "file_name": "a.png"}], "categories": [{"id": 1, "name": "x"}],
                 "annotations": [{"id": 5, "image_id": 1, "category_id": 1,
                                  "segmentation": [[0, 0, 1, 0, 1, 1]]}]}),
     "annotation 5 has no amodal masks"),
])
def test_a_file_that_is_no_coco_amodal_set_is_one_line_exit_2(tmp_path, capsys, content, words):
    ann = tmp_path / "ann.json"
    ann.write_text(content)
    code = train_main(["--coco", str(ann), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err
    assert code == 2 and err.count("\n") == 1 and words in err and str(ann) in err
    assert not (tmp_path / "run").exists()


def test_a_cocoset_groups_images_by_pile_or_video():
    s = CocoSet.__new__(CocoSet)
    object.__setattr__(s, "annotations", "a.json")
    object.__setattr__(s, "images", "imgs")
    s.__dict__["_index"] = {"images": {1: {"file_name": "x.png", "pile_id": 3},
                                       2: {"file_name": "y.png", "video_id": 7},
                                       3: {"file_name": "z.png"}}}
    assert [r.pile for r in s.refs()] == ["image_3", "pile_000003", "video_7"]
