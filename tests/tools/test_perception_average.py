"""Averaging checkpoints: the mean of each weight, and checkpoints that cannot be averaged."""
import pytest
import torch

from tools.average import average_state_dicts, main as average_main
from perception.checkpoint import CheckpointError, load_model, read_checkpoint, save_checkpoint
from perception.model import ModelConfig, OcclusionSegmentationModel

SMALL = dict(n_fg_class=3, width=8, min_size=96, max_size=128, anchor_scales=(4.0, 8.0))
NAMES = ["__background__", "a", "b", "c"]


def _checkpoint(path, seed, **config):
    torch.manual_seed(seed)
    save_checkpoint(path, OcclusionSegmentationModel(ModelConfig(**{**SMALL, **config})), NAMES)
    return path


def test_the_average_of_two_checkpoints_is_the_mean_of_each_weight(tmp_path):
    a, b = _checkpoint(tmp_path / "a.pt", 0), _checkpoint(tmp_path / "b.pt", 1)
    out = tmp_path / "soup.pt"
    assert average_main([str(a), str(b), "--out", str(out)]) == 0
    wa, wb = read_checkpoint(a)["model"], read_checkpoint(b)["model"]
    model, names, blob = load_model(out)
    assert names == NAMES and [s["path"] for s in blob["averaged_from"]] == [str(a), str(b)]
    differ = 0
    for key, value in model.state_dict().items():
        expected = (wa[key].double() + wb[key].double()) / 2
        assert torch.allclose(value.double(), expected, atol=1e-6), key
        differ += not torch.equal(wa[key], wb[key])
    assert differ > 10  # the two seeds gave two different models, so the mean is a third

    # a checkpoint averaged with itself is itself
    same = tmp_path / "same.pt"
    assert average_main([str(a), str(a), "--out", str(same)]) == 0
    for key, value in read_checkpoint(same)["model"].items():
        assert torch.equal(value, wa[key]), key


def test_tensors_that_are_not_floats_must_agree():
    ints = [{"w": torch.tensor([1.0, 3.0]), "n": torch.tensor([2, 5])},
            {"w": torch.tensor([3.0, 5.0]), "n": torch.tensor([2, 5])}]
    mean = average_state_dicts(ints, ["x", "y"])
    assert torch.equal(mean["w"], torch.tensor([2.0, 4.0])) and torch.equal(mean["n"], ints[0]["n"])
    ints[1]["n"] = torch.tensor([2, 6])
    with pytest.raises(CheckpointError, match=r"^y: n \(not a float tensor\) differs from x's"):
        average_state_dicts(ints, ["x", "y"])
    with pytest.raises(CheckpointError, match=r"^y: w has shape \(3,\), x \(2,\)"):
        average_state_dicts([ints[0], {**ints[0], "w": torch.zeros(3)}], ["x", "y"])


@pytest.mark.parametrize("case, message", [
    ("one", "give two or more checkpoints to average, not 1"),
    ("into_input", "is one of the checkpoints averaged"),
    ("other_config", "its model config differs from"),
    ("missing", "no such checkpoint file"),
])
def test_bad_arguments_exit_2_with_one_line(tmp_path, capsys, case, message):
    a = _checkpoint(tmp_path / "a.pt", 0)
    out = tmp_path / "soup.pt"
    args = {"one": [str(a), "--out", str(out)],
            "into_input": [str(a), str(_checkpoint(tmp_path / "b.pt", 1)), "--out", str(a)],
            "other_config": [str(a), str(_checkpoint(tmp_path / "w.pt", 1, width=16)),
                             "--out", str(out)],
            "missing": [str(a), str(tmp_path / "none.pt"), "--out", str(out)]}[case]
    try:
        code = average_main(args)
    except SystemExit as e:  # argparse's refusals exit from inside main
        code = e.code
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and "tools.average: error: " in err[-1] and message in err[-1]
    assert sum("error" in line for line in err) == 1  # one line says what is wrong
    assert not out.exists()
