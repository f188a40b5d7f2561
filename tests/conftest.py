"""Fixtures shared by the test files."""
import pytest
import torch


@pytest.fixture()
def one_thread():
    """One torch thread: faster than two on a shared 2-core machine, and deterministic."""
    n = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(n)


@pytest.fixture(scope="session")
def local_ray():
    """A Ray of this machine (2 CPUs), started once for the tests that run on it."""
    ray = pytest.importorskip("ray")
    from scenes.cluster import local_settings
    ray.init(**local_settings(2))
    yield ray
    ray.shutdown()
