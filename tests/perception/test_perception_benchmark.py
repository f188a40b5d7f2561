"""The perception benchmark runs end to end on a small untrained model, says whether it measured
the robot's mirrored masks and proposals, and refuses bad counts as a usage error."""
import json

import pytest

from perception import benchmark
from perception.segmenter import ROBOT_PROPOSALS


@pytest.mark.parametrize("flag, mirrors, proposals", [
    ([], ["h"], ROBOT_PROPOSALS), (["--no-mirrors", "--proposals", "32"], [], 32)])
def test_benchmark_json_says_which_segmenter_it_timed(capsys, flag, mirrors, proposals):
    code = benchmark.main(["--json", "--frames", "1", "--repeats", "1", "--train-iters", "0",
                           "--detections", "3", "--threads", "1", *flag])
    figures = json.loads(capsys.readouterr().out)
    assert code == 0 and figures["mask_mirrors"] == mirrors
    assert figures["proposals"] == proposals
    assert figures["n_calls"] == 1 and figures["segment_ms_mean"] > 0
    assert figures["latency_ok"] == (figures["segment_ms_mean"] < figures["latency_floor_ms"])


@pytest.mark.parametrize("args", [["--frames", "0"], ["--proposals", "0"]])
def test_benchmark_refuses_bad_counts(capsys, args):
    with pytest.raises(SystemExit) as exc:
        benchmark.main(args)
    assert exc.value.code == 2
    assert "must be >= 1" in capsys.readouterr().err
