"""Trials on Ray: the episodes of a run as Ray tasks (`scenes.cluster`), on this machine or a
cluster.

`run_trials(..., backend="ray", address=None)` hands each episode still to run to a Ray task
(one CPU; a local Ray of `workers` CPUs is started when `address` is None, "auto" joins the
cluster this machine belongs to). Each episode keeps its own seed, so the records are those of
the process pool; they come back to the driver as episodes finish, and only the driver writes
them, through the run folder's atomic, resumable streams. A task whose worker died (killed, out
of memory) runs again up to `scenes.cluster.RETRIES` times, then its episode is recorded as an
error and the run goes on. Workers keep the segmenter they loaded
(`picker.simulated.make_segmenter`) for the next episode, and use one compute thread.
"""
from __future__ import annotations

from typing import Callable

from picker.trials import (EpisodeFn, TrialConfig, UsageError, _one_compute_thread, _run_one,
                           episode_seed)
from scenes import cluster
from scenes.cluster import RETRIES


def check_backend(backend: str, address: str | None = None) -> None:
    """UsageError, in one line, for a backend that cannot be used as asked."""
    try:
        cluster.check_backend(backend, address)
    except cluster.BackendError as err:
        raise UsageError(str(err)) from None


def _episode_task(config: TrialConfig, index: int, episode_fn: EpisodeFn) -> tuple[list, dict]:
    """One episode in a Ray worker: its attempt records and its episode record."""
    _one_compute_thread()
    attempts: list[dict] = []
    record = _run_one(config, index, episode_fn, attempts.append)
    return attempts, record


def run_on_ray(config: TrialConfig, episode_fn: EpisodeFn, todo: list[int], workers: int,
               attempt: Callable[[dict], None], episode: Callable[[dict], None],
               address: str | None = None) -> None:
    """The episodes `todo` as Ray tasks; each one's records handed to `attempt` and `episode`
    (the run folder's writers) as it finishes."""
    with cluster.ray_session(workers, address) as ray:
        calls = {index: (config, index, episode_fn) for index in todo}
        for index, result, error in cluster.as_completed(ray, _episode_task, calls):
            attempts, record = result if error is None else ([], {
                "episode": index, "seed": episode_seed(config.seed, index), "status": "error",
                "traceback": f"the episode's Ray task failed {RETRIES + 1} times: "
                             f"{type(error).__name__}: {error}"})
            for rec in attempts:
                attempt(rec)
            episode(record)


# -- the benchmark --------------------------------------------------------------------------------

FLOOR_RATE_SHARE = 0.85  # Ray's episodes per minute, at least this share of the pool's
# what differs between two runs of the same episodes: their timings, and which process ran them
TIMING_KEYS = {"perception_ms", "plan_ms", "motion_plan_ms", "decide_ms", "compute_s",
               "plan_cpu_ms", "compute_cpu_s", "wall_s", "worker_pid", "rss_mb"}


def comparable(out) -> tuple[list, list]:
    """A run folder's attempt and episode records, in episode order, less their timings."""
    from picker.trials import ATTEMPTS_FILE, EPISODES_FILE, read_jsonl

    def strip(records, key):
        return sorted(({k: v for k, v in r.items() if k not in TIMING_KEYS} for r in records),
                      key=key)
    return (strip(read_jsonl(out / ATTEMPTS_FILE), lambda r: (r["episode"], r["attempt"])),
            strip(read_jsonl(out / EPISODES_FILE), lambda r: r["episode"]))


def benchmark(episodes: int, workers: int, seed: int, out) -> dict:
    """The same oracle piles run by the process pool and by a local Ray: each one's episodes
    per minute (wall clock, Ray's start included), and whether their records are the same."""
    import time
    from pathlib import Path
    from picker.simulated import run_episode
    from picker.trials import TrialConfig, run_trials
    config = TrialConfig(task="random", episodes=episodes, seed=seed, perception="oracle")
    result: dict = {"episodes": episodes, "workers": workers, "seed": seed}
    for backend in ("local", "ray"):
        t0 = time.perf_counter()
        run_trials(config, Path(out) / backend, run_episode, workers=workers, backend=backend)
        result[f"{backend}_episodes_per_min"] = round(60 * episodes / (time.perf_counter() - t0), 2)
    result["ray_over_local"] = round(result["ray_episodes_per_min"]
                                     / result["local_episodes_per_min"], 3)
    result["same_records"] = comparable(Path(out) / "local") == comparable(Path(out) / "ray")
    result["floor_met"] = result["same_records"] and result["ray_over_local"] >= FLOOR_RATE_SHARE
    return result


def main(argv=None) -> int:
    """python -m picker.cluster --episodes 40 --workers 2 --out DIR [--seed S] [--json]"""
    import json
    import sys
    from pathlib import Path
    from scenes.cli import Parser
    p = Parser(prog="python -m picker.cluster",
               description="Ray against the process pool on the same oracle piles.")
    p.add_argument("--episodes", type=int, default=40)
    p.add_argument("--workers", type=int, default=2)
    p.add_argument("--seed", type=int, default=4242, help="a tuning seed (default 4242)")
    p.add_argument("--out", type=Path, required=True, help="folder for the two runs")
    p.add_argument("--json", action="store_true")
    args = p.parse_args(argv)
    try:
        if args.episodes < 1 or args.workers < 1:
            raise UsageError("--episodes and --workers must be at least 1")
        check_backend("ray")
        result = benchmark(args.episodes, args.workers, args.seed, args.out)
    except UsageError as err:
        print(f"{p.prog}: error: {err}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(result))
    else:
        print(f"{args.episodes} oracle piles of seed {args.seed}, {args.workers} workers: "
              f"process pool {result['local_episodes_per_min']} episodes/min, local Ray "
              f"{result['ray_episodes_per_min']} ({100 * result['ray_over_local']:.0f}%; floor "
              f"{100 * FLOOR_RATE_SHARE:.0f}%); records "
              + ("the same" if result["same_records"] else "DIFFERENT"))
    return 0 if result["floor_met"] else 1


if __name__ == "__main__":
    raise SystemExit(main())
