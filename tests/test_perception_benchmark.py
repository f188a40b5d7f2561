"""The perception benchmark runs end to end on a small untrained model, says whether it measured
the robot's mirrored masks, and refuses bad counts as a usage error."""
import json

import pytest

from perception import benchmark


@pytest.mark.parametrize("flag, mirrors", [([], ["h"]), (["--no-mirrors"], [])])
def test_benchmark_json_says_which_segmenter_it_timed(capsys, flag, mirrors):
    code = benchmark.main(["--json", "--frames", "1", "--repeats", "1", "--train-iters", "0",
                           "--detections", "3", "--threads", "1", *flag])
    figures = json.loads(capsys.readouterr().out)
    assert code == 0 and figures["mask_mirrors"] == mirrors
    assert figures["n_calls"] == 1 and figures["segment_ms_mean"] > 0
    assert figures["latency_ok"] == (figures["segment_ms_mean"] < figures["latency_floor_ms"])


def test_benchmark_refuses_bad_counts(capsys):
    with pytest.raises(SystemExit) as exc:
        benchmark.main(["--frames", "0"])
    assert exc.value.code == 2
    assert "must be >= 1" in capsys.readouterr().err
