"""The plan-time benchmark's command line: what it measures, and its refusals."""
import json

import pytest

from picker.benchmark import main


def test_the_benchmark_plans_each_pile_the_same_way_every_time(capsys):
    rc = main(["--piles", "2", "--repeats", "2", "--json"])
    r = json.loads(capsys.readouterr().out)
    assert rc in (0, 1) and rc == (0 if r["floor_met"] else 1)
    assert (r["piles"], r["repeats"], r["perception"]) == (2, 2, "oracle")
    assert 1 <= r["planned"] <= 2 and r["deterministic"] is True
    # a plan is the decision plus the arm's planner; the records round each of the three to
    # 1 µs on its own, so the sum may differ from the total by up to 1.5 µs
    assert r["mean_plan_ms"] == pytest.approx(r["mean_decide_ms"] + r["mean_motion_plan_ms"],
                                              abs=1.5e-3 + 1e-9)
    assert 0.0 < r["mean_plan_ms"] <= r["max_plan_ms"]
    assert r["mean_repeat_spread_ms"] >= 0.0 and r["floor_plan_ms"] == 20.0


@pytest.mark.parametrize("argv, message", [
    (["--piles", "0"], "--piles and --repeats must be >= 1"),
    (["--task", "target", "--object", "unicorn"], "unicorn"),
])
def test_bad_arguments_exit_2_with_an_error_line(argv, message, capsys):
    with pytest.raises(SystemExit) as exc:
        rc = main(argv)
        raise SystemExit(rc)
    assert exc.value.code == 2
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert "picker.benchmark: error:" in last and message in last
