"""The benchmark command runs end to end on small counts, writes one JSON object, and refuses bad
counts as a usage error."""
import json

import pytest

from motion import benchmark


def test_benchmark_json_on_small_counts(capsys):
    code = benchmark.main(["--json", "--ik-poses", "30", "--free-yaw-poses", "10",
                           "--ruckig-segments", "30", "--lines", "4", "--picks", "1", "--seed", "3"])
    figures = json.loads(capsys.readouterr().out)
    assert figures["seed"] == 3 and figures["ik_poses"] == 30
    for key in benchmark.FLOORS:
        assert key in figures and key in figures["floors_met"]
    assert code == (0 if all(figures["floors_met"].values()) else 1)
    assert 0.0 <= figures["ik_success_rate"] <= 1.0
    assert figures["picks_tried"] == 1
    assert figures["lines"] == 4 and 0 <= figures["line_pieced"] <= 4
    assert figures["line_success_rate"] * 4 + sum(figures["line_failures"].values()) == 4


def test_benchmark_refuses_bad_counts(capsys):
    with pytest.raises(SystemExit) as exc:
        benchmark.main(["--picks", "0"])
    assert exc.value.code == 2
    assert "--picks must be at least 1" in capsys.readouterr().err
