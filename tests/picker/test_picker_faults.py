"""python -m picker.faults: the runs it makes, side by side, and bad input."""
import json

import pytest

from picker import faults as bench
from picker.trials import UsageError


def test_the_runs_are_no_fault_then_each_set_spelt_one_way():
    assert bench.fault_sets(None) == ["none", *bench.DEFAULT_FAULTS]
    assert bench.fault_sets("extrinsics_mm=5.0; depth_noise=0.002,mass_scale=1.30") == [
        "none", "extrinsics_mm=5", "depth_noise=0.002,mass_scale=1.3"]
    for text, words in [("gravity=2", "unknown fault 'gravity'"),
                        ("mass_scale=1.3;mass_scale=1.30", "each set of faults once"),
                        ("none", "each set of faults once")]:
        with pytest.raises(UsageError, match=words):
            bench.fault_sets(text)


def test_bad_arguments_exit_2_in_one_line(tmp_path, capsys):
    for argv in (["--episodes", "0"], ["--faults", "vacuum_scale=20"]):
        assert bench.main([*argv, "--out", str(tmp_path / "o")]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and err.startswith("python -m picker.faults: error: ")
    assert not (tmp_path / "o").exists()


def test_the_same_pile_with_and_without_a_fault_side_by_side(tmp_path, capsys):
    code = bench.main(["--episodes", "1", "--seed", "5", "--faults", "depth_holes=0.03",
                       "--out", str(tmp_path), "--json"])
    result = json.loads(capsys.readouterr().out)
    assert [r["faults"] for r in result["runs"]] == ["none", "depth_holes=0.03"]
    assert code == (0 if result["floor_met"] else 1)
    for r in result["runs"]:
        assert r["episodes"] == 1 and r["errors"] == 0 and r["attempts"] >= 1
        assert r["suction_on_object_rate"] is not None
    report = (tmp_path / "report.md").read_text()
    assert "none" in report and "depth_holes=0.03" in report
    runs = [json.loads((tmp_path / d / "run.json").read_text())["config"]["faults"]
            for d in ("none", "depth_holes=0.03")]
    assert runs == ["none", "depth_holes=0.03"]
