"""The trial runner's machinery on stand-in episodes (no simulator): streaming, errors, seeds,
resume after an interruption, parallel workers, and the summary's arithmetic."""
import json
import os

import numpy as np
import pytest

from perception.shipped import ROBOT_COMPLETES
from picker.trials import (TrialConfig, UsageError, config_of, episode_seed, read_jsonl,
                           run_trials, seed_set, summarize)



def fake_episode(config, index, seed, emit):
    """1-3 attempts with seeded outcomes; episode 3 raises after its first attempt."""
    rng = np.random.default_rng(seed)
    for k in range(1 + index % 3):
        emit({"attempt": k, "outcome": "success" if rng.random() < 0.7 else "collision",
              "plan_ms": float(rng.uniform(1, 9)), "motion_s": 4.0, "compute_s": 0.5})
        if index == 3:
            raise RuntimeError("simulated fault")
    return {"status": "completed", "completed": True}


def interrupted_episode(config, index, seed, emit):
    if index == 4:
        emit({"attempt": 0, "outcome": "success", "plan_ms": 1.0, "motion_s": 1.0, "compute_s": 0.0})
        raise KeyboardInterrupt  # as if the user pressed Ctrl-C mid-episode
    return fake_episode(config, index, seed, emit)


def crashing_episode(config, index, seed, emit):
    if index == 1:
        os._exit(3)  # the process dies as on a crash inside the simulator
    return fake_episode(config, index, seed, emit)


def key(a):
    return a["episode"], a["attempt"]


def strip(episodes):
    """Episode records without what may differ between runs: the time taken, the process that
    ran it and its memory, and the stack of a traceback (its last line, the error, stays)."""
    out = []
    for e in episodes:
        e = {k: v for k, v in e.items() if k not in ("wall_s", "worker_pid", "rss_mb")}
        if "traceback" in e:
            e["traceback"] = e["traceback"].strip().splitlines()[-1]
        out.append(e)
    return sorted(out, key=lambda e: e["episode"])


CFG = TrialConfig(task="random", episodes=6, seed=11, strategy="occlusion")


def test_records_stream_and_an_error_does_not_stop_the_batch(tmp_path):
    seen = []
    summary = run_trials(CFG, tmp_path, fake_episode, on_attempt=seen.append)
    attempts = read_jsonl(tmp_path / "attempts.jsonl")
    episodes = read_jsonl(tmp_path / "episodes.jsonl")
    assert seen == attempts  # every attempt was reported as it was written
    assert [e["episode"] for e in episodes] == list(range(6))
    err = next(e for e in episodes if e["episode"] == 3)
    assert err["status"] == "error" and "RuntimeError: simulated fault" in err["traceback"]
    err_attempts = [a for a in attempts if a["episode"] == 3]
    assert [a["outcome"] for a in err_attempts][-1] == "error"
    assert all(e["seed"] == episode_seed(11, e["episode"]) for e in episodes)
    # The summary's arithmetic, by hand from the records.
    n_succ = sum(a["outcome"] == "success" for a in attempts)
    assert summary["attempts"] == len(attempts) == 1 + 2 + 3 + 2 + 2 + 3
    assert summary["successes"] == n_succ
    assert summary["success_rate"] == pytest.approx(n_succ / len(attempts))
    assert summary["failures"]["error"] == 1
    assert summary["failures"]["collision"] == len(attempts) - n_succ - 1
    cycle = sum(a["motion_s"] + a["compute_s"] for a in attempts)
    assert summary["picks_per_hour"] == pytest.approx(3600 * n_succ / cycle)
    plans = [a["plan_ms"] for a in attempts if a["plan_ms"] is not None]
    assert summary["mean_plan_ms"] == pytest.approx(np.mean(plans))
    assert summary["episodes_completed"] == 5 and summary["errors"] == 1
    assert summary["completion_rate"] == pytest.approx(5 / 6)
    on_disk = json.loads((tmp_path / "summary.json").read_text())
    assert on_disk["attempts"] == summary["attempts"] and on_disk["seed"] == 11


def test_same_seed_same_records_other_seed_other_records(tmp_path):
    a = run_trials(CFG, tmp_path / "a", fake_episode)
    b = run_trials(CFG, tmp_path / "b", fake_episode)
    run_trials(TrialConfig(task="random", episodes=6, seed=12), tmp_path / "c", fake_episode)
    ra, rb, rc = (read_jsonl(tmp_path / d / "attempts.jsonl") for d in "abc")
    assert ra == rb and a["successes"] == b["successes"]
    assert [x["plan_ms"] for x in ra] != [x["plan_ms"] for x in rc]


def test_resume_finishes_an_interrupted_run_without_repeating_episodes(tmp_path):
    ref = tmp_path / "ref"
    run_trials(CFG, ref, fake_episode)
    out = tmp_path / "run"
    with pytest.raises(KeyboardInterrupt):
        run_trials(CFG, out, interrupted_episode)
    partial = read_jsonl(out / "attempts.jsonl")
    assert any(a["episode"] == 4 for a in partial)  # streamed before the interruption
    with open(out / "attempts.jsonl", "a") as f:
        f.write('{"episode": 4, "attempt": 1, "outc')  # a line cut short
    with pytest.raises(UsageError, match="--resume"):
        run_trials(CFG, out, fake_episode)
    with pytest.raises(UsageError, match="strategy"):
        run_trials(TrialConfig(task="random", episodes=6, seed=11, strategy="naive"), out,
                   fake_episode, resume=True)
    ran = []
    summary = run_trials(CFG, out, fake_episode, resume=True, on_episode=lambda e: ran.append(e["episode"]))
    assert ran == [4, 5]
    assert sorted(read_jsonl(out / "attempts.jsonl"), key=key) == \
        sorted(read_jsonl(ref / "attempts.jsonl"), key=key)
    assert strip(read_jsonl(out / "episodes.jsonl")) == strip(read_jsonl(ref / "episodes.jsonl"))
    assert summary["episodes"] == 6
    # Resuming a finished run runs nothing; asking for more episodes runs only the new ones.
    ran.clear()
    run_trials(CFG, out, fake_episode, resume=True, on_episode=lambda e: ran.append(e["episode"]))
    assert ran == []
    more = TrialConfig(task="random", episodes=8, seed=11, strategy="occlusion")
    assert run_trials(more, out, fake_episode, resume=True,
                      on_episode=lambda e: ran.append(e["episode"]))["episodes"] == 8
    assert ran == [6, 7]


def test_parallel_workers_give_the_same_records_and_survive_a_dead_worker(tmp_path):
    run_trials(CFG, tmp_path / "seq", fake_episode)
    run_trials(CFG, tmp_path / "par", fake_episode, workers=2)
    assert sorted(read_jsonl(tmp_path / "par" / "attempts.jsonl"), key=key) == \
        sorted(read_jsonl(tmp_path / "seq" / "attempts.jsonl"), key=key)
    summary = run_trials(CFG, tmp_path / "crash", crashing_episode, workers=2)
    episodes = {e["episode"]: e for e in read_jsonl(tmp_path / "crash" / "episodes.jsonl")}
    assert sorted(episodes) == list(range(6))
    assert episodes[1]["status"] == "error" and "exit code 3" in episodes[1]["traceback"]
    assert summary["errors"] == 2  # the dead worker's episode and the one that raised


def test_bad_configurations_are_refused():
    with pytest.raises(UsageError, match="valid: random, target"):
        TrialConfig(task="sort")
    with pytest.raises(UsageError, match="--object"):
        TrialConfig(task="target")
    with pytest.raises(UsageError, match="--episodes"):
        TrialConfig(episodes=0)
    with pytest.raises(UsageError, match="valid: oracle, learned"):
        TrialConfig(perception="magic")


def test_the_learned_masks_are_completed_as_the_robot_does_unless_told_otherwise():
    # the run records what it did, not "the default", so that a later default cannot change
    # what an old run folder says it ran
    assert TrialConfig(perception="learned").complete is ROBOT_COMPLETES
    assert TrialConfig(perception="learned", complete=False).complete is False
    assert TrialConfig(perception="oracle").complete is False  # the oracle's masks are the truth
    with pytest.raises(UsageError, match="--complete goes with --perception learned only"):
        TrialConfig(perception="oracle", complete=True)


def test_target_summary_compares_picks_with_obstacles_on_the_same_episodes():
    cfg = TrialConfig(task="target", episodes=3, target="green_book", perception="oracle")
    attempts = [{"episode": 0, "attempt": 0, "outcome": "success", "plan_ms": 2.0,
                 "motion_s": 5.0, "compute_s": 1.0}] * 4
    episodes = [
        {"episode": 0, "target_boxed": True, "picks_to_target": 3, "min_obstacles": 2},
        {"episode": 1, "target_boxed": True, "picks_to_target": 1, "min_obstacles": 0},
        {"episode": 2, "target_boxed": False, "picks_to_target": None, "min_obstacles": 5},
    ]
    s = summarize(cfg, attempts, episodes)
    assert s["target_success_rate"] == pytest.approx(2 / 3)
    assert s["mean_picks_to_target"] == pytest.approx(2.0)
    assert s["mean_min_obstacles"] == pytest.approx(1.0)
    assert s["mean_min_obstacles_all"] == pytest.approx(7 / 3)
    f = s["floors"]["mean_picks_to_target"]
    assert f["bound"] == pytest.approx(2.2) and f["met"] is True
    assert s["picks_per_hour"] == pytest.approx(3600 * 4 / 24)
    assert s["floors"]["target_success_rate"]["met"] is False


def test_floors_follow_the_perception():
    """A 98.5% run meets the learned floor (98%) and misses the oracle's (99%); its 0.75% double
    picks miss the oracle's bound (0.5%) and meet the learned one (1%). A 96% target run (24 of
    25 boxed) misses both target floors (99%, 97%); 25 of 25 meets them. Picks to target are
    bounded for the oracle only."""
    attempts = ([{"episode": 0, "attempt": i, "outcome": "success", "plan_ms": 2.0,
                  "motion_s": 5.0, "compute_s": 1.0} for i in range(394)]
                + [{"episode": 0, "attempt": 394 + i, "outcome": "double_pick", "plan_ms": 2.0,
                    "motion_s": 5.0, "compute_s": 1.0} for i in range(3)]
                + [{"episode": 0, "attempt": 397 + i, "outcome": "grasp_failed", "plan_ms": 2.0,
                    "motion_s": 5.0, "compute_s": 1.0} for i in range(3)])
    episodes = [{"episode": 0, "status": "completed"}]
    for perception, met in (("oracle", False), ("learned", True)):
        s = summarize(TrialConfig(task="random", episodes=1, perception=perception),
                      attempts, episodes)
        assert s["success_rate"] == pytest.approx(0.985)
        assert s["floors"]["success_rate"]["met"] is met
        assert s["floors"]["double_pick_rate"]["met"] is met
        assert s["floors"]["attempts"]["met"] is True
    for boxed_n, met in ((24, False), (25, True)):
        boxed = [{"episode": i, "target_boxed": i < boxed_n, "picks_to_target": 2,
                  "min_obstacles": 1} for i in range(25)]
        for perception in ("oracle", "learned"):
            s = summarize(TrialConfig(task="target", episodes=25, target="green_book",
                                      perception=perception), attempts, boxed)
            assert s["floors"]["target_success_rate"]["met"] is met
            assert ("mean_picks_to_target" in s["floors"]) is (perception == "oracle")


def test_summary_counts_cleared_objects_and_bins_and_says_why_bins_stopped():
    cfg = TrialConfig(task="random", episodes=3, perception="oracle", seed=100_000)
    attempts = [{"episode": 0, "attempt": 0, "outcome": "success", "motion_s": 4.0,
                 "compute_s": 1.0, "compute_cpu_s": 0.5},
                {"episode": 1, "attempt": 0, "outcome": "collision", "motion_s": 4.0,
                 "compute_s": 1.0, "compute_cpu_s": 0.5}]
    episodes = [{"episode": 0, "status": "completed", "n_objects": 8, "left_in_source": 0,
                 "cleared": 8, "left_objects": []},
                {"episode": 1, "status": "nothing_pickable", "n_objects": 8, "left_in_source": 2,
                 "cleared": 6, "left_objects": ["expo_eraser", "crayons"]},
                {"episode": 2, "status": "incomplete", "n_objects": 8, "left_in_source": 0,
                 "cleared": 7, "left_objects": [],  # one object fell outside every container
                 "ended_in": ["destination_bin"] * 3 + [None] + ["destination_bin"] * 4}]
    s = summarize(cfg, attempts, episodes)
    assert s["seed_set"] == "reporting" and s["cups"] == ["large", "small"]
    assert (s["objects_cleared"], s["objects"]) == (21, 24)
    assert s["objects_cleared_rate"] == pytest.approx(21 / 24)
    assert (s["objects_lost"], s["lost_rate"]) == (1, pytest.approx(1 / 24))
    assert (s["bins_cleared"], s["bins_cleared_rate"]) == (2, pytest.approx(2 / 3))
    assert s["collisions"] == 1
    assert s["unfinished"] == [{"episode": 1, "status": "nothing_pickable",
                                "left": ["expo_eraser", "crayons"]}]
    assert s["unfinished_by_status"] == {"nothing_pickable": 1}
    assert s["picks_per_hour_cpu"] == pytest.approx(3600 * 1 / 9.0)
    assert s["floors"]["bins_cleared_rate"]["met"] is False


def test_the_seed_ranges_of_the_protocol():
    assert [seed_set(s) for s in (0, 4242, 99_999, 100_000, 199_999, 200_000)] == [
        "tuning", "tuning", "tuning", "reporting", "reporting", "other"]


def test_unknown_cups_are_refused_and_old_runs_read_as_the_outer_lip_only():
    for bad in (("large", "medium"), ("small",), ("large", "large"), ()):
        with pytest.raises(UsageError, match="--cups takes distinct names of large, small"):
            TrialConfig(cups=bad)
    assert TrialConfig(cups=["large"]).cups == ("large",)
    assert config_of({"task": "random", "episodes": 2, "perception": "oracle"}).cups == ("large",)


def test_summary_counts_what_stayed_in_the_bin_and_the_pushes():
    """Objects left over the piles, pushes (their motion in the cycle time) and the attempts
    planned on the wider cone, against counts made by hand."""
    cfg = TrialConfig(task="random", episodes=2, perception="oracle")
    attempts = [{"episode": 0, "attempt": 0, "outcome": "success", "motion_s": 5.0,
                 "compute_s": 1.0, "steep_cone": True},
                {"episode": 0, "attempt": 1, "outcome": "grasp_failed", "motion_s": 5.0,
                 "compute_s": 1.0, "steep_cone": True},
                {"episode": 1, "attempt": 0, "outcome": "success", "motion_s": 5.0,
                 "compute_s": 1.0, "steep_cone": False}]
    episodes = [{"episode": 0, "n_objects": 8, "left_in_source": 3,
                 "pushes": [{"moved": [2], "motion_s": 3.0, "left_source": [2]},
                            {"moved": [], "motion_s": 2.0, "left_source": []}]},
                {"episode": 1, "n_objects": 6, "left_in_source": 0, "pushes": []}]
    s = summarize(cfg, attempts, episodes)
    assert (s["objects"], s["objects_left"]) == (14, 3)
    assert s["left_rate"] == pytest.approx(3 / 14)
    assert (s["pushes"], s["pushes_moved"], s["pushed_out_of_bin"]) == (2, 1, 1)
    assert (s["steep_cone_attempts"], s["steep_cone_successes"]) == (2, 1)
    assert s["cycle_s"] == pytest.approx(18.0 + 5.0)  # three attempts and two pushes
    assert s["picks_per_hour"] == pytest.approx(3600 * 2 / 23)


def test_the_stage_times_add_up_to_the_motion_time():
    cfg = TrialConfig(task="random", episodes=1, perception="oracle")
    attempts = [{"episode": 0, "attempt": 0, "outcome": "grasp_failed", "motion_s": 3.0,
                 "compute_s": 0.5, "compute_cpu_s": 0.75,
                 "stage_s": {"approach": 1.0, "descend": 1.0, "home": 1.0}},
                {"episode": 0, "attempt": 1, "outcome": "success", "motion_s": 4.0,
                 "compute_s": 0.5, "compute_cpu_s": 0.25,
                 "stage_s": {"approach": 1.0, "descend": 1.5, "lift": 1.5}}]
    s = summarize(cfg, attempts, [{"episode": 0, "n_objects": 2, "pushes": [{"motion_s": 2.0}]}])
    assert s["mean_stage_s"] == {"approach": 1.0, "descend": 1.25, "lift": 0.75, "home": 0.5}
    assert sum(s["mean_stage_s"].values()) == pytest.approx(3.5)  # the mean motion time
    assert list(s["mean_stage_s"]) == ["approach", "descend", "lift", "home"]  # the arm's order
    assert s["mean_push_s"] == pytest.approx(1.0) and s["mean_compute_cpu_s"] == 0.5


def test_the_moving_time_is_set_beside_its_lower_bounds():
    cfg = TrialConfig(task="random", episodes=1, perception="oracle")
    attempts = [{"episode": 0, "attempt": 0, "outcome": "success", "motion_s": 4.35,
                 "stage_s": {"approach": 1.0, "seal": 0.1, "lift": 3.0, "release": 0.25},
                 "bound_s": {"through": 1.5, "rest_to_rest": 2.0}},
                {"episode": 0, "attempt": 1, "outcome": "unreachable", "motion_s": 0.0,
                 "stage_s": {}, "bound_s": {}},  # nothing moved: left out
                {"episode": 0, "attempt": 2, "outcome": "grasp_failed", "motion_s": 2.1,
                 "stage_s": {"approach": 1.0, "seal": 0.1, "home": 1.0},
                 "bound_s": {"through": 0.5, "rest_to_rest": 1.0}}]
    s = summarize(cfg, attempts, [{"episode": 0, "n_objects": 2}])
    assert s["mean_moving_s"] == pytest.approx((4.0 + 2.0) / 2)  # the dwells left out
    assert s["mean_bound_through_s"] == pytest.approx(1.0)
    assert s["moving_over_bound_through"] == pytest.approx(6.0 / 2.0)
    assert s["moving_over_bound_rest_to_rest"] == pytest.approx(6.0 / 3.0)


def test_a_target_episode_is_unfinished_when_the_target_is_not_boxed():
    cfg = TrialConfig(task="target", episodes=2, target="green_book", perception="oracle")
    episodes = [{"episode": 0, "status": "completed", "target_boxed": True, "n_objects": 8,
                 "left_in_source": 5, "left_objects": ["crayons"] * 5},
                {"episode": 1, "status": "max_attempts", "target_boxed": False, "n_objects": 8,
                 "left_in_source": 6, "left_objects": ["composition_book"] + ["crayons"] * 5}]
    s = summarize(cfg, [], episodes)
    assert [u["episode"] for u in s["unfinished"]] == [1]
    assert s["unfinished_by_status"] == {"max_attempts": 1}


def slow_episode(config, index, seed, emit):
    """A stand-in episode of a second, naming the worker that ran it."""
    import time
    emit({"attempt": 0, "outcome": "success", "plan_ms": 1.0, "motion_s": 1.0, "compute_s": 0.0,
          "pid": os.getpid()})
    time.sleep(1.0)
    return {"status": "completed", "completed": True}


def long_episode(config, index, seed, emit):
    """A stand-in episode of 30 seconds, as long as a real one can be on a loaded machine."""
    import time
    emit({"attempt": 0, "outcome": "success", "plan_ms": 1.0, "motion_s": 1.0, "compute_s": 0.0,
          "pid": os.getpid()})
    time.sleep(30.0)
    return {"status": "completed", "completed": True}


def _background_run(out, episodes: int, seed: int, workers: int, stderr=None,
                    episode: str = "slow_episode"):
    """A trial run of `slow_episode`s (or another stand-in of this file) into `out`, in a
    process of its own."""
    import subprocess
    import sys
    code = ("import sys; sys.path.insert(0, sys.argv[1]); from pathlib import Path; "
            "from picker.trials import TrialConfig, run_trials; "
            f"from test_picker_trials import {episode}; "
            f"run_trials(TrialConfig(task='random', episodes={episodes}, seed={seed}, "
            "strategy='occlusion'), "
            f"Path(sys.argv[2]), {episode}, workers={workers})")
    return subprocess.Popen([sys.executable, "-c", code, os.path.dirname(__file__), str(out)],
                            stderr=stderr)


def _alive(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    with open(f"/proc/{pid}/stat") as f:  # a zombie has ended: it waits only to be reaped
        return f.read().split(")")[-1].split()[0] != "Z"


def _workers_of(out, n: int = 2) -> set[int]:
    """The process ids of a background run's workers, once each has written an attempt."""
    import time
    deadline = time.time() + 120
    pids: set[int] = set()
    while len(pids) < n and time.time() < deadline:
        time.sleep(0.2)
        pids = {a["pid"] for a in read_jsonl(out / "attempts.jsonl")}
    assert len(pids) == n, "the workers did not start"
    return pids


def _all_gone(pids: set[int], within_s: float) -> bool:
    import time
    deadline = time.time() + within_s
    while any(_alive(p) for p in pids) and time.time() < deadline:
        time.sleep(0.1)
    return not any(_alive(p) for p in pids)


def test_workers_end_when_the_run_is_killed(tmp_path):
    import signal
    out = tmp_path / "run"
    proc = _background_run(out, episodes=40, seed=1, workers=2)
    try:
        pids = _workers_of(out)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    assert _all_gone(pids, within_s=15), "workers outlived the killed run"


def test_sigterm_stops_the_workers_at_once_and_the_run_resumes(tmp_path):
    import signal
    import subprocess
    out = tmp_path / "run"
    proc = _background_run(out, episodes=8, seed=2, workers=2, stderr=subprocess.PIPE)
    pids = _workers_of(out)
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=10)[1].decode()
    # the run ended by its own clean-up (Terminated, a KeyboardInterrupt), not by the signal,
    # and stopped its workers and their queues: nothing left for the resource tracker
    assert proc.returncode != -signal.SIGTERM and "Terminated" in err
    assert "leaked" not in err
    assert _all_gone(pids, within_s=5), "workers outlived the stopped run"
    config = TrialConfig(task="random", episodes=8, seed=2, strategy="occlusion")
    summary = run_trials(config, out, slow_episode, workers=2, resume=True)
    assert summary["episodes"] == 8
    episodes = read_jsonl(out / "episodes.jsonl")
    assert sorted(e["episode"] for e in episodes) == list(range(8))  # none lost, none twice


def test_sigterm_ends_a_run_in_seconds_while_its_workers_are_in_long_episodes(tmp_path):
    import signal
    import subprocess
    import time
    out = tmp_path / "run"
    proc = _background_run(out, episodes=4, seed=3, workers=2, stderr=subprocess.PIPE,
                           episode="long_episode")
    pids = _workers_of(out)
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)
    err = proc.communicate(timeout=20)[1].decode()
    assert time.monotonic() - t0 < 5.0, "the run waited for its workers' 30 s episodes"
    assert "Terminated" in err and "leaked" not in err
    assert _all_gone(pids, within_s=2)
    assert read_jsonl(out / "episodes.jsonl") == []  # nothing half-done recorded


def test_a_run_folder_in_use_is_refused_and_a_killed_run_s_folder_is_resumed(tmp_path):
    import signal
    import time
    out = tmp_path / "run"
    proc = _background_run(out, episodes=6, seed=11, workers=1)
    try:
        deadline = time.time() + 120
        while not read_jsonl(out / "attempts.jsonl") and time.time() < deadline:
            time.sleep(0.2)
        with pytest.raises(UsageError, match=rf"{out} is in use by process {proc.pid} "):
            run_trials(CFG, out, fake_episode, resume=True)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait()
    summary = run_trials(CFG, out, fake_episode, resume=True)  # the dead run's lock is taken over
    assert summary["episodes"] == 6
