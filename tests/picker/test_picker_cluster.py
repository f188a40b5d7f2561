"""Trials on Ray (picker.cluster): the same records as the process pool, an episode whose worker
was killed run again, and Ray asked for without being installed refused in one line."""
import functools
import os
import signal
import sys

import pytest

from picker.cluster import check_backend
from scenes.cluster import INSTALL
from picker.trials import TrialConfig, UsageError, read_jsonl, run_trials
from test_picker_trials import fake_episode

CONFIG = TrialConfig(task="random", episodes=4, seed=7, strategy="occlusion")


def _records(out):
    attempts = sorted(read_jsonl(out / "attempts.jsonl"), key=lambda r: (r["episode"], r["attempt"]))
    episodes = sorted(read_jsonl(out / "episodes.jsonl"), key=lambda r: r["episode"])
    for e in episodes:
        for key in ("wall_s", "worker_pid", "rss_mb"):  # a timing, the process, its memory
            e.pop(key)
        if "traceback" in e:  # the same error, raised through a stand-in's own frames
            e["traceback"] = e["traceback"].strip().splitlines()[-1]
    return attempts, episodes


def killed_once(config, index, seed, emit, marker_dir):
    """`fake_episode`, whose worker is killed the first time it runs episode 1."""
    marker = os.path.join(marker_dir, f"killed_{index}")
    if index == 1 and not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return fake_episode(config, index, seed, emit)


def test_ray_gives_the_process_pool_s_records(tmp_path, local_ray):
    run_trials(CONFIG, tmp_path / "pool", fake_episode, workers=2)
    summary = run_trials(CONFIG, tmp_path / "ray", fake_episode, workers=2, backend="ray")
    assert summary["episodes"] == 4
    assert _records(tmp_path / "ray") == _records(tmp_path / "pool")
    assert any(e["status"] == "error" for e in _records(tmp_path / "ray")[1])  # episode 3 raises


def test_an_episode_whose_worker_was_killed_runs_again(tmp_path, local_ray):
    run_trials(CONFIG, tmp_path / "pool", fake_episode, workers=2)
    fn = functools.partial(killed_once, marker_dir=str(tmp_path))
    run_trials(CONFIG, tmp_path / "ray", fn, workers=2, backend="ray")
    assert os.path.exists(tmp_path / "killed_1")  # the worker was killed, and its task rerun
    assert _records(tmp_path / "ray") == _records(tmp_path / "pool")


def test_a_backend_that_is_not_there_is_one_line(monkeypatch):
    with pytest.raises(UsageError, match="unknown backend 'slurm'; valid: local, ray"):
        check_backend("slurm")
    with pytest.raises(UsageError, match="--address goes with --backend ray"):
        check_backend("local", "auto")
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` fails as when not installed
    with pytest.raises(UsageError) as err:
        check_backend("ray")
    assert INSTALL in str(err.value) and "\n" not in str(err.value)
