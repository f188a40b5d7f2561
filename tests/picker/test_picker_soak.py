"""The soak's checks on hand-made records: each fault of the records is counted once, and a
worker's memory growth is the ratio of its end to its start, read from the episodes it ran."""
import mmap

import numpy as np

from picker.soak import memory_by_worker, record_checks
from picker.trials import resident_mb


def _attempts(episode, n):
    return [{"episode": episode, "attempt": k, "outcome": "success"} for k in range(n)]


def _episodes(indices, pid=1, rss=100.0):
    return [{"episode": i, "status": "finished", "worker_pid": pid, "rss_mb": rss}
            for i in indices]


def test_clean_records_count_nothing():
    attempts = _attempts(0, 3) + _attempts(1, 2)
    counts = record_checks(attempts, _episodes([0, 1]), planned=2)
    assert not any(counts.values()), counts


def test_each_fault_of_the_records_is_counted():
    attempts = (_attempts(0, 3) + [{"episode": 0, "attempt": 1, "outcome": "success"}]  # repeat
                + [{"episode": 1, "attempt": 0, "outcome": "error"},
                   {"episode": 1, "attempt": 2, "outcome": "success"}]  # attempt 1 skipped
                + _attempts(7, 1))  # an episode never recorded
    episodes = _episodes([0, 1, 1, 5])  # 1 twice, 5 beyond a plan of 4, 2 and 3 missing
    episodes[0]["status"] = "error"
    counts = record_checks(attempts, episodes, planned=4)
    assert counts == {"error_episodes": 1, "error_attempts": 1, "missing_episodes": 2,
                      "duplicated_episodes": 1, "unplanned_episodes": 1,
                      "duplicated_attempts": 1, "episodes_with_skipped_attempts": 1,
                      "attempts_without_episode": 1}


def test_memory_growth_compares_a_workers_last_window_with_its_first():
    # worker 1 grows linearly from 100 to 139 MiB over episodes 50..89 (interleaved with
    # worker 2, flat at 200); episodes before 50 are not judged, whatever they hold
    episodes = [{"episode": i, "worker_pid": 1 if i % 2 else 2,
                 "rss_mb": (100.0 + (i - 50)) if i % 2 else 200.0} for i in range(50, 130)]
    episodes += [{"episode": i, "worker_pid": 1, "rss_mb": 10.0} for i in range(50)]
    rows = {r["worker_pid"]: r for r in memory_by_worker(episodes, from_episode=50, window=10,
                                                         warmup=0)}
    odd = [100.0 + (i - 50) for i in range(51, 130, 2)]  # worker 1's 40 episodes
    assert rows[1]["episodes"] == 40
    assert np.isclose(rows[1]["growth"], np.median(odd[-10:]) / np.median(odd[:10]) - 1)
    assert np.isclose(rows[1]["peak_growth"], max(odd) / np.median(odd[:10]) - 1)
    assert rows[2]["growth"] == 0.0


def test_a_worker_with_too_few_episodes_is_not_judged():
    rows = memory_by_worker(_episodes(range(50, 60)), from_episode=50, window=10, warmup=0)
    assert rows[0]["episodes"] == 10 and rows[0]["growth"] is None


def test_a_worker_started_by_resume_is_judged_past_its_own_warm_up():
    # a run stopped after episode 299 and resumed: its new worker (pid 3) fills its caches over
    # its first 25 episodes, from 300 MiB to 400, then stays flat, as the first one did
    first = [{"episode": i, "worker_pid": 1, "rss_mb": 300.0 + 4 * min(i, 25)} for i in range(300)]
    resumed = [{"episode": 300 + k, "worker_pid": 3, "rss_mb": 300.0 + 4 * min(k, 25)}
               for k in range(200)]
    rows = {r["worker_pid"]: r for r in memory_by_worker(first + resumed)}
    assert rows[1]["growth"] == 0.0 and rows[3]["growth"] == 0.0
    assert rows[3]["episodes"] == 175  # past its own 25
    # judged from its first episode, the warm-up would read as growth
    unwarmed = {r["worker_pid"]: r for r in memory_by_worker(first + resumed, warmup=0)}
    assert unwarmed[3]["growth"] > 0.2


def test_resident_memory_rises_with_touched_memory():
    # fresh pages of an anonymous mapping, written to, so resident: the allocator cannot hand
    # back memory this process already holds, as it may for an array
    size = 64 * 2**20
    before = resident_mb()
    with mmap.mmap(-1, size) as block:
        block.write(b"\x01" * size)
        after = resident_mb()
    assert after - before > 50


def test_the_heap_freed_by_an_episode_is_handed_back():
    # 20,000 blocks of 8 kB, under glibc's mmap threshold: freed, they stay in the process's
    # heap (resident) until it is trimmed, as a world's worth of an episode's memory does
    import gc

    import pytest

    from picker.trials import release_free_heap
    if not release_free_heap():
        pytest.skip("no glibc malloc_trim here")
    blocks = [np.ones(1024) for _ in range(20_000)]
    held = resident_mb()
    del blocks
    gc.collect()
    freed = resident_mb()
    assert release_free_heap()
    trimmed = resident_mb()
    assert held - trimmed > 100  # MiB: the 156 MiB of blocks
    assert freed - trimmed > 0.5 * (held - trimmed)  # most of it was kept until the trim
