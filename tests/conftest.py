import os

import numpy as np
import pytest
import torch

os.environ.setdefault("MPLBACKEND", "Agg")

TASK_MODULES = ("rendezvous", "pursuit", "resource_collection")


def random_orthogonal(rng: np.random.Generator, reflect: bool) -> np.ndarray:
    """A random rotation, times a reflection if ``reflect``."""
    phi = rng.uniform(-np.pi, np.pi)
    q = np.array([[np.cos(phi), -np.sin(phi)], [np.sin(phi), np.cos(phi)]])
    return q @ np.diag([1.0, -1.0]) if reflect else q


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(12345)


@pytest.fixture(autouse=True, scope="session")
def one_torch_thread():
    """The tests' networks are small: one thread is faster, and much faster on a busy machine."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
