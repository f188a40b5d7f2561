"""Two evaluations paired by pile (perception.metrics.paired_difference, tools.compare)."""
import json
import math

import pytest

from tools import compare
from perception.metrics import paired_difference


def test_paired_difference_by_hand():
    base = {"a": 0.5, "b": 0.6, "c": None, "e": 0.3}
    other = {"a": 0.6, "b": 0.5, "c": 0.9, "d": 0.1, "e": float("nan")}
    d = paired_difference(base, other)
    # pairs a (+0.1) and b (-0.1); c, d and e lack a figure on one side
    assert d.pairs == 2 and d.higher == 1 and d.lower == 1
    assert d.mean == pytest.approx(0.0, abs=1e-12)
    assert d.standard_error == pytest.approx(0.1)  # sd 0.1414 (n - 1), over sqrt(2)


def test_paired_difference_of_one_pair_has_no_standard_error():
    d = paired_difference({"a": 0.2}, {"a": 0.5})
    assert d.mean == pytest.approx(0.3) and math.isnan(d.standard_error) and d.higher == 1


def _record(path, piles, n_frames=10):
    path.write_text(json.dumps({"piles": piles, "n_frames": n_frames, "mean": {},
                                "decoding": {"complete": True}}))
    return path


def test_compare_pairs_each_metric_by_pile(tmp_path, capsys):
    base = _record(tmp_path / "base.json", {
        "p0": {"mpq": 0.40, "msq": 0.70}, "p1": {"mpq": 0.60, "msq": 0.80},
        "p2": {"mpq": 0.50, "msq": None}})
    other = _record(tmp_path / "other.json", {
        "p0": {"mpq": 0.44, "msq": 0.71}, "p1": {"mpq": 0.62, "msq": 0.79},
        "p2": {"mpq": 0.47, "msq": 0.90}})
    assert compare.main([str(base), str(other), "--metrics", "mpq,msq", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    mpq = out["metrics"]["mpq"]
    assert mpq["base"] == pytest.approx(0.5) and mpq["other"] == pytest.approx(1.53 / 3)
    diffs = [0.04, 0.02, -0.03]
    mean = sum(diffs) / 3
    sd = math.sqrt(sum((x - mean) ** 2 for x in diffs) / 2)
    assert mpq["difference"]["mean"] == pytest.approx(mean)
    assert mpq["difference"]["standard_error"] == pytest.approx(sd / math.sqrt(3))
    assert (mpq["difference"]["higher"], mpq["difference"]["lower"]) == (2, 1)
    msq = out["metrics"]["msq"]  # p2 has no base figure: two pairs
    assert msq["difference"]["pairs"] == 2
    assert msq["difference"]["mean"] == pytest.approx(0.0, abs=1e-12)
    assert out["piles"] == 3 and out["n_frames"] == 10


def test_compare_prints_a_table_by_default(tmp_path, capsys):
    base = _record(tmp_path / "a.json", {"p0": {"mpq": 0.4}, "p1": {"mpq": 0.6}})
    other = _record(tmp_path / "b.json", {"p0": {"mpq": 0.5}, "p1": {"mpq": 0.6}})
    assert compare.main([str(base), str(other), "--metrics", "mpq"]) == 0
    out = capsys.readouterr().out
    assert "| mpq | 50.00 | 55.00 | +5.00 ± 5.00 | 1 | 0 |" in out


@pytest.mark.parametrize("change, message", [
    ({"piles": {"p0": {"mpq": 0.5}, "p9": {"mpq": 0.5}}}, "different piles"),
    ({"n_frames": 11}, "different frames"),
])
def test_records_of_different_frames_are_refused(tmp_path, capsys, change, message):
    base = _record(tmp_path / "a.json", {"p0": {"mpq": 0.4}, "p1": {"mpq": 0.6}})
    rec = {"piles": {"p0": {"mpq": 0.4}, "p1": {"mpq": 0.6}}, "n_frames": 10, **change}
    other = tmp_path / "b.json"
    other.write_text(json.dumps(rec))
    assert compare.main([str(base), str(other)]) == 2
    err = capsys.readouterr().err
    assert message in err and err.count("\n") == 1


def test_a_file_that_is_no_evaluation_is_a_usage_error(tmp_path, capsys):
    base = _record(tmp_path / "a.json", {"p0": {"mpq": 0.4}})
    bad = tmp_path / "summary.json"
    bad.write_text(json.dumps({"attempts": 12}))
    assert compare.main([str(base), str(bad)]) == 2
    assert "no per-pile figures" in capsys.readouterr().err
    assert compare.main([str(base), str(tmp_path / "absent.json")]) == 2
    assert "cannot read" in capsys.readouterr().err


def test_an_unknown_metric_is_a_usage_error(tmp_path, capsys):
    base = _record(tmp_path / "a.json", {"p0": {"mpq": 0.4}})
    with pytest.raises(SystemExit) as e:
        compare.main([str(base), str(base), "--metrics", "mpq,acc"])
    assert e.value.code == 2
    assert "unknown metric acc" in capsys.readouterr().err
