"""The experiment runner and the shipping command, on toy datasets: the ceiling against a
brute-force count, a finished run skipped on a second call, and a shipped checkpoint that loads
without its optimizer state."""
import json

import numpy as np
import pytest
import torch

from tools import experiments
from perception.checkpoint import load_model, read_checkpoint
from perception.data import OcclusionDataset
from perception.decoding import RAW, SCORED
from perception.evaluate import evaluate_model, write_json
from perception.segmenter import ROBOT_MASK_MIRRORS, ROBOT_PROPOSALS
from tools.ship import ship
from perception.shipped import ROBOT_COMPLETES
from perception.synthetic import TOY_MODEL_CONFIG, write_toy_dataset
from perception.train import TrainConfig, train



@pytest.fixture(scope="module")
def toy(tmp_path_factory):
    root = tmp_path_factory.mktemp("toy")
    # no rim: the top object of a frame, and any that nothing overlaps, has no occluded region
    write_toy_dataset(root / "train", n_piles=1, frames_per_pile=2, n_fg=5, seed=0, rim=0)
    write_toy_dataset(root / "test", n_piles=2, frames_per_pile=2, n_fg=5, seed=1, rim=0)
    return root


def test_the_ceiling_counts_an_empty_occluded_mask_as_half(toy):
    # Ground truth against itself: every instance is found (DQ 1), its visible IoU is 1, and its
    # occluded IoU is 1 where it has an occluded region and 0.5 where it has none.
    dataset = OcclusionDataset(toy / "test")
    per_pile: dict[str, dict[int, list[float]]] = {}
    for i, ref in enumerate(dataset.refs):
        _, target, _ = dataset[i]
        for label, mask in zip(target["labels"].tolist(), target["masks"].numpy()):
            occ_iou = 1.0 if (mask == 2).any() else 0.5
            per_pile.setdefault(ref.pile, {}).setdefault(label, []).append((1.0 + occ_iou) / 2)
    expected = np.mean([np.mean([np.mean(v) for v in classes.values()])
                        for classes in per_pile.values()])
    assert any(min(v) < 1.0 for c in per_pile.values() for v in c.values())  # the rule is used
    got = experiments.ceiling(toy / "test")
    assert got["mdq"] == pytest.approx(1.0)
    assert got["mpq"] == pytest.approx(expected)
    assert got["mpq"] < 1.0


def test_a_finished_experiment_is_skipped_and_reported(toy, tmp_path, one_thread, capsys):
    argv = ["--train", str(toy / "train"), "--test", str(toy / "test"), "--out",
            str(tmp_path / "exp"), "--iters", "2", "--only", "instance_s0", "--quiet"]
    assert experiments.main(argv) == 0
    result = tmp_path / "exp" / "instance_s0" / "result.json"
    record = json.loads(result.read_text())
    assert record["experiment"]["sem_lambda"] == 0.0 and record["iters"] == 2
    assert record["n_frames"] == 4 and set(record["pile_mpq"]) == {"pile_000000", "pile_000001"}
    assert "--only instance_s0" in record["command"]
    stamp = result.stat().st_mtime_ns
    assert experiments.main(argv) == 0  # finished: nothing is trained again
    assert result.stat().st_mtime_ns == stamp
    capsys.readouterr()
    assert experiments.main(argv[:6] + ["--report"]) == 0
    table = capsys.readouterr().out
    assert "| instance-only | 0 |" in table and "ceiling" in table
    assert "2 iterations in float32 each" in table
    # a row trained under another budget is reported as such, not silently mixed in
    bf16 = [a if a != "instance_s0" else "joint_s0" for a in argv] + ["--bf16"]
    assert experiments.main(bf16) == 0
    assert json.loads((tmp_path / "exp" / "joint_s0" / "result.json").read_text())["bf16"]
    capsys.readouterr()
    assert experiments.main(argv[:6] + ["--report"]) == 0
    table = capsys.readouterr().out
    assert "do not share one budget" in table
    assert "joint_s0 2 iterations under bfloat16 autocast" in table


def test_unknown_experiments_and_missing_datasets_are_usage_errors(toy, tmp_path, capsys):
    with pytest.raises(SystemExit) as e:
        experiments.main(["--train", str(toy / "train"), "--test", str(toy / "test"), "--out",
                          str(tmp_path), "--only", "joint_s9"])
    assert e.value.code == 2 and "valid: joint_s0" in capsys.readouterr().err
    assert experiments.main(["--train", str(tmp_path / "none"), "--test", str(toy / "test"),
                             "--out", str(tmp_path)]) == 2
    assert "is not a dataset" in capsys.readouterr().err


def test_shipping_drops_the_optimizer_and_records_the_test_figures(toy, tmp_path, one_thread):
    run = tmp_path / "run"
    train(TrainConfig(data=str(toy / "train"), out=str(run), val_fraction=0.0, iters=2,
                      seed=0, model=TOY_MODEL_CONFIG), progress=False)
    assert "optimizer" in read_checkpoint(run / "best.pt")
    dest, metrics = tmp_path / "w" / "model.pt", tmp_path / "w" / "metrics.json"
    record = ship(run, toy / "test", dest=dest, metrics_path=metrics, progress=False)
    blob = read_checkpoint(dest)
    assert "optimizer" not in blob and blob["iter"] == 2
    model, names, _ = load_model(dest)
    original, _, _ = load_model(run / "best.pt")
    assert blob["model"]["backbone.conv1.weight"].dtype == torch.float16
    for (k, a), (_, b) in zip(model.state_dict().items(), original.state_dict().items()):
        assert a.dtype == torch.float32 and torch.equal(a, b.half().float()), k
    saved = json.loads(metrics.read_text())
    assert saved == json.loads(json.dumps(saved)) and saved["sha256"] == record["sha256"]
    assert saved["n_frames"] == 4 and 0.0 < saved["ceiling"]["mpq"] < 1.0
    # the default decoding's figures, and the raw detections' from the same pass
    assert saved["test_decoding"] == SCORED.to_dict()
    test_set = OcclusionDataset(toy / "test")
    for key, decoding in (("test", SCORED), ("test_raw", RAW)):
        again = evaluate_model(model, test_set, decoding=decoding)["mean"]
        assert saved[key]["mpq"] == pytest.approx(again["mpq"], nan_ok=True), key
    assert saved["robot_mask_mirrors"] == list(ROBOT_MASK_MIRRORS)
    assert saved["robot_proposals"] == ROBOT_PROPOSALS
    model.set_inference(mask_mirrors=ROBOT_MASK_MIRRORS, proposals=ROBOT_PROPOSALS)
    again = evaluate_model(model, test_set)["mean"]
    for k in ("mpq", "msq"):
        assert saved["test_robot"][k] == pytest.approx(again[k], nan_ok=True), k
    # toy frames carry no camera: nothing to complete the masks from, though the robot does
    assert saved["test_robot_completed"] is None and saved["robot_completes"] is ROBOT_COMPLETES


def test_a_run_can_start_from_another_runs_weights(toy, tmp_path, one_thread):
    first = tmp_path / "first"
    train(TrainConfig(data=str(toy / "train"), out=str(first), val_fraction=0.0, iters=2,
                      seed=0, model=TOY_MODEL_CONFIG), progress=False)
    # lr 0: nothing moves, so the second run's model is exactly the first one's
    train(TrainConfig(data=str(toy / "train"), out=str(tmp_path / "second"), val_fraction=0.0,
                      iters=1, lr=0.0, weight_decay=0.0, seed=3, init=str(first / "best.pt"),
                      model=TOY_MODEL_CONFIG), progress=False)
    a, _, _ = load_model(first / "best.pt")
    b, _, _ = load_model(tmp_path / "second" / "best.pt")
    for (k, x), (_, y) in zip(a.state_dict().items(), b.state_dict().items()):
        assert torch.equal(x, y), k
    other = {**TOY_MODEL_CONFIG, "width": 16}
    with pytest.raises(ValueError, match="model config differs"):
        train(TrainConfig(data=str(toy / "train"), out=str(tmp_path / "third"), iters=1,
                          val_fraction=0.0, init=str(first / "best.pt"), model=other),
              progress=False)


def test_paired_differences_by_hand():
    def rec(group, seed, piles):
        return {"experiment": {"group": group, "seed": seed}, "pile_mpq": piles}
    base = rec("instance-only", 0, {"a": 0.10, "b": 0.20, "c": 0.30})
    joint = rec("joint", 0, {"a": 0.12, "b": 0.18, "c": 0.34})  # +2, -2, +4 points
    other_seed = rec("joint", 1, {"a": 0.5, "b": 0.5, "c": 0.5})  # no baseline of seed 1
    lines = experiments.paired_differences([base, joint, other_seed])
    rows = [line for line in lines if line.startswith("| joint")]
    # mean +4/3; sample sd of (2, -2, 4) is sqrt(28/3), over sqrt(3): 1.76
    assert rows == ["| joint | 0 | +1.33 ± 1.76 | 67% of 3 |"]


def test_a_model_shipped_from_the_shipped_model_keeps_its_history(toy, tmp_path, one_thread):
    dest, metrics = tmp_path / "w" / "model.pt", tmp_path / "w" / "metrics.json"
    train(TrainConfig(data=str(toy / "train"), out=str(tmp_path / "first"), val_fraction=0.0,
                      iters=1, seed=0, model=TOY_MODEL_CONFIG), progress=False)
    first = ship(tmp_path / "first", toy / "test", dest=dest, metrics_path=metrics,
                 progress=False)
    assert first["init"] is None
    train(TrainConfig(data=str(toy / "train"), out=str(tmp_path / "second"), val_fraction=0.0,
                      iters=1, seed=1, init=str(dest), model=TOY_MODEL_CONFIG), progress=False)
    run_config = json.loads((tmp_path / "second" / "config.json").read_text())
    assert run_config["init_sha256"] == first["sha256"]
    second = ship(tmp_path / "second", toy / "test", dest=dest, metrics_path=metrics,
                  progress=False)
    assert second["sha256"] != first["sha256"]
    assert second["init"]["sha256"] == first["sha256"]
    assert second["init"]["shipped_record"] == json.loads(json.dumps(first))
    assert json.loads(metrics.read_text())["init"]["shipped_record"]["source"] == first["source"]
    # a run started from the run checkpoint that the shipped model was made from (not from the
    # shipped half-precision copy) keeps the history too
    train(TrainConfig(data=str(toy / "train"), out=str(tmp_path / "third"), val_fraction=0.0,
                      iters=1, seed=2, init=str(tmp_path / "second" / "best.pt"),
                      model=TOY_MODEL_CONFIG), progress=False)
    third = ship(tmp_path / "third", toy / "test", dest=dest, metrics_path=metrics,
                 progress=False)
    assert second["source_sha256"] != second["sha256"]
    assert third["init"]["sha256"] == second["source_sha256"]
    assert third["init"]["shipped_record"]["init"]["shipped_record"]["sha256"] == first["sha256"]


def test_write_json_is_strict_and_leaves_the_old_file_when_it_fails(tmp_path):
    path = tmp_path / "record.json"
    write_json(path, {"mpq": float("nan"), "piles": [0.25, float("nan")]})
    assert path.read_text().strip().startswith("{")
    assert json.loads(path.read_text()) == {"mpq": None, "piles": [0.25, None]}
    with pytest.raises(TypeError):  # not serialisable: nothing is replaced
        write_json(path, {"mpq": object()})
    assert json.loads(path.read_text()) == {"mpq": None, "piles": [0.25, None]}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["record.json"]
