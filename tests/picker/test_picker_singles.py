"""The single-object benchmark's arguments, its figures from a run's summary, and its table."""
import pytest

from picker.singles import FLOOR_PICKED, main, object_row, table
from picker.trials import TrialConfig, UsageError


@pytest.mark.parametrize("argv, message", [
    (["--drops", "0"], "--drops must be at least 1, got 0"),
    (["--objects", "blue_thing"], "unknown object 'blue_thing'"),
])
def test_bad_arguments_exit_2_with_one_line(argv, message, capsys, tmp_path):
    assert main(argv + ["--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert message in err and len(err.splitlines()) == 1
    assert not (tmp_path / "o").exists()


def test_a_row_counts_the_drops_whose_object_was_cleared():
    summary = {"episodes": 20, "objects_cleared": 19, "objects_cleared_rate": 0.95,
               "attempts": 21, "success_rate": 19 / 21,
               "unfinished_by_status": {"nothing_pickable": 1}}
    row = object_row("crayons", summary)
    assert (row["picked"], row["drops"]) == (19, 20)
    assert row["floor_met"] is (0.95 >= FLOOR_PICKED) is False
    result = {"objects": [row], "picked": 19, "drops": 20, "picked_rate": 0.95}
    assert "| crayons | 19 of 20 | 21 | 90.5% | nothing_pickable 1 |" in table(result)


def test_a_pool_draws_piles_from_the_named_objects_only():
    config = TrialConfig(task="random", n_objects=1, perception="oracle", pool=["Crayons"])
    assert config.pool == ("crayons",)
    with pytest.raises(UsageError, match="--objects must lie in 1..1"):
        TrialConfig(task="random", n_objects=2, perception="oracle", pool=("crayons",))
    with pytest.raises(UsageError, match="distinct"):
        TrialConfig(task="random", n_objects=1, perception="oracle", pool=("crayons", "crayons"))
