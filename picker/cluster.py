"""Trials on Ray: the episodes of a run as Ray tasks, on this machine or on a cluster.

`run_trials(..., backend="ray", address=None)` hands each episode still to run to a Ray task
(one CPU each; a local Ray with `workers` CPUs is started when `address` is None, "auto" joins
the cluster this machine belongs to). Each episode keeps its own seed, so the records are those
of the process pool; they come back to the driver as episodes finish, and only the driver
writes them, through the run folder's atomic, resumable streams. A task whose worker died
(killed, out of memory) runs again up to RETRIES times, then its episode is recorded as an error
and the run goes on. Workers keep the segmenter they loaded (`picker.simulated.make_segmenter`)
for the next episode, and use one compute thread. Ray is an optional extra: `pip install -e
'.[cluster]'`; without it, the default process pool needs nothing more.
"""
from __future__ import annotations

import os
import sys
from typing import Callable

from picker.trials import (EpisodeFn, TrialConfig, UsageError, _one_compute_thread, _run_one,
                           episode_seed)

BACKENDS = ("local", "ray")
RETRIES = 2  # runs again of an episode whose worker died, before it is recorded as an error
INSTALL = "pip install -e '.[cluster]'"


def check_backend(backend: str, address: str | None = None) -> None:
    """UsageError, in one line, for an unknown backend, an address without Ray, or Ray asked
    for and not installed."""
    if backend not in BACKENDS:
        raise UsageError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise UsageError("--address goes with --backend ray")
    if backend == "ray":
        require_ray()


def require_ray():
    try:
        import ray
    except ImportError:
        raise UsageError(f"--backend ray needs Ray, an optional extra of the package: "
                         f"{INSTALL}") from None
    return ray


def _episode_task(config: TrialConfig, index: int, episode_fn: EpisodeFn) -> tuple[list, dict]:
    """One episode in a Ray worker: its attempt records and its episode record."""
    _one_compute_thread()
    attempts: list[dict] = []
    record = _run_one(config, index, episode_fn, attempts.append)
    return attempts, record


def _local_ray(workers: int) -> dict:
    """ray.init's settings for a Ray of this machine alone: `workers` CPUs, the driver's import
    path (a stand-in episode of a test module must import in the workers too), one compute
    thread, and the workers' own output (pybullet's banner) kept out of the driver's."""
    path = os.pathsep.join(p for p in sys.path if p and os.path.isdir(p))
    return {"num_cpus": workers, "include_dashboard": False, "log_to_driver": False,
            "runtime_env": {"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}}}


def run_on_ray(config: TrialConfig, episode_fn: EpisodeFn, todo: list[int], workers: int,
               attempt: Callable[[dict], None], episode: Callable[[dict], None],
               address: str | None = None) -> None:
    """The episodes `todo` as Ray tasks; each one's records handed to `attempt` and `episode`
    (the run folder's writers) as it finishes."""
    ray = require_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(**(_local_ray(workers) if address is None else
                    {"address": address, "log_to_driver": False}))
    task = ray.remote(num_cpus=1, max_retries=RETRIES)(_episode_task)
    pending = {task.remote(config, index, episode_fn): index for index in todo}
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            index = pending.pop(ref)
            try:
                attempts, record = ray.get(ref)
            except ray.exceptions.RayError as err:
                attempts = []
                record = {"episode": index, "seed": episode_seed(config.seed, index),
                          "status": "error", "traceback": f"the episode's Ray task failed "
                          f"{RETRIES + 1} times: {type(err).__name__}: {err}"}
            for rec in attempts:
                attempt(rec)
            episode(record)
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
        if started:
            ray.shutdown()
