"""Shared pytest fixtures."""
from __future__ import annotations

import pytest
import torch


@pytest.fixture
def single_thread():
    """One torch thread for the test: many tiny ops (B = N = 1 steps, per-frame unrolls) only pay
    synchronisation overhead for intra-op threads; the previous count is restored afterwards."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)
