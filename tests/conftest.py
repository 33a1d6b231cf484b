import os
import signal

import numpy as np
import pytest
import torch

os.environ.setdefault("MPLBACKEND", "Agg")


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


def pytest_configure(config) -> None:
    """Ctrl-C as from a terminal, even when a harness started pytest with SIGINT ignored (a
    background job of a script): the interrupt tests signal this process and its children, and a
    training leaves an inherited "ignore" alone (children inherit SIG_IGN, not a Python handler)."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
