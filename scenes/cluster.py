"""Ray, for runs that outgrow one machine: a session on a local Ray or a cluster, and tasks whose
results come back to the caller as they finish. An optional extra (`pip install -e
'.[cluster]'`); nothing else in the project needs it. Trials (`picker.cluster`) and dataset
generation (`scenes.generate --backend ray`) run on it; their drivers alone write files."""
from __future__ import annotations

import os
import sys
from contextlib import contextmanager
from typing import Any, Callable, Iterator

BACKENDS = ("local", "ray")
RETRIES = 2  # runs again of a task whose worker died, before it counts as failed
INSTALL = "pip install -e '.[cluster]'"


class BackendError(ValueError):
    """A backend that cannot be used as asked, in one line."""


def check_backend(backend: str, address: str | None = None) -> None:
    """BackendError for an unknown backend, an address without Ray, or Ray asked for and not
    installed."""
    if backend not in BACKENDS:
        raise BackendError(f"unknown backend {backend!r}; valid: {', '.join(BACKENDS)}")
    if address is not None and backend != "ray":
        raise BackendError("--address goes with --backend ray")
    if backend == "ray":
        require_ray()


def require_ray():
    try:
        import ray
    except ImportError:
        raise BackendError(f"--backend ray needs Ray, an optional extra of the package: "
                           f"{INSTALL}") from None
    return ray


def local_settings(workers: int) -> dict:
    """ray.init's settings for a Ray of this machine alone: `workers` CPUs, the driver's import
    path (what the driver imports, a test module's stand-in included, imports in the workers
    too), one compute thread, and the workers' own output (pybullet's banner) kept to them."""
    path = os.pathsep.join(p for p in sys.path if p and os.path.isdir(p))
    return {"num_cpus": workers, "include_dashboard": False, "log_to_driver": False,
            "runtime_env": {"env_vars": {"PYTHONPATH": path, "OMP_NUM_THREADS": "1"}}}


@contextmanager
def ray_session(workers: int, address: str | None = None) -> Iterator[Any]:
    """The ray module, initialised for the block: a local Ray of `workers` CPUs, or the cluster
    at `address` ("auto": the one this machine has joined); one already running is used as it
    is, and left running."""
    ray = require_ray()
    started = not ray.is_initialized()
    if started:
        ray.init(**(local_settings(workers) if address is None else
                    {"address": address, "log_to_driver": False}))
    try:
        yield ray
    finally:
        if started:
            ray.shutdown()


def as_completed(ray, fn: Callable, calls: dict) -> Iterator[tuple[Any, Any, Exception | None]]:
    """Runs fn(*args) as a Ray task (one CPU, RETRIES more runs if its worker dies) for each
    key -> args of `calls`; yields (key, result, None) as each finishes, or (key, None, error)
    for a task that failed. Tasks not yet finished when the caller stops are cancelled."""
    task = ray.remote(num_cpus=1, max_retries=RETRIES)(fn)
    pending = {task.remote(*args): key for key, args in calls.items()}
    try:
        while pending:
            (ref,), _ = ray.wait(list(pending), num_returns=1)
            key = pending.pop(ref)
            try:
                yield key, ray.get(ref), None
            except ray.exceptions.RayError as err:
                yield key, None, err
    finally:
        for ref in pending:
            ray.cancel(ref, force=True)
