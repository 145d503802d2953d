"""Shared fixtures."""

import pytest
import torch


@pytest.fixture
def one_torch_thread():
    """One torch thread: the tests are small, and oversubscribed cores slow them badly."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)
