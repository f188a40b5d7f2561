"""The plan-time benchmark's command line: what it measures, and its refusals."""
import json

import pytest

from picker.benchmark import main, summarise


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
    assert r["last_resort_piles"] == 0  # the first frames of piles 0 and 1 plan the usual way


def _pile(plan_ms, last_resort=False, spread=2.0):
    return {"plan_ms": plan_ms, "plan_cpu_ms": plan_ms, "decide_ms": plan_ms / 2,
            "motion_plan_ms": plan_ms / 2, "plan_ms_min": plan_ms, "plan_ms_max": plan_ms + spread,
            "last_resort": last_resort}


def test_a_last_resort_plan_is_counted_apart_from_the_usual_ones():
    # two usual plans of 18 and 22 ms, one last resort of 140 ms after the pushes
    s = summarise([_pile(18.0), _pile(140.0, last_resort=True, spread=9.0), _pile(22.0)])
    assert s["mean_plan_ms"] == pytest.approx(20.0) and s["max_plan_ms"] == 22.0
    assert s["mean_decide_ms"] == pytest.approx(10.0) and s["mean_repeat_spread_ms"] == 2.0
    assert s["floor_met"] is True  # 20 ms: at the floor, which the last resort's 140 would miss
    assert s["last_resort_piles"] == 1 and s["last_resort_mean_plan_ms"] == 140.0
    only = summarise([_pile(140.0, last_resort=True)])
    assert only == {"last_resort_piles": 1, "last_resort_mean_plan_ms": 140.0}
    assert summarise([_pile(25.0)])["floor_met"] is False
    assert summarise([]) == {"last_resort_piles": 0}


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
