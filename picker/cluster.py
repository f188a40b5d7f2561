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
