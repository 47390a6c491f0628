"""Shared pytest fixtures."""
from __future__ import annotations

import signal

import pytest
import torch


@pytest.fixture(scope="session", autouse=True)
def sigint_as_from_a_terminal():
    """Tests send SIGINT as a terminal's Ctrl-C would. A test run started in the background by a
    non-interactive shell (``cmd &``) inherits SIGINT ignored, and so would every process it
    starts: give this process, and through exec its children, Python's usual handler instead."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield


@pytest.fixture
def single_thread():
    """One torch thread for the test: many tiny ops (B = N = 1 steps, per-frame unrolls) only pay
    synchronisation overhead for intra-op threads; the previous count is restored afterwards."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


SMOKE_TINY = dict(max_train_episodes=4, max_selection_episodes=2, batch_size=32)
"""A few episodes per split and small batches: seconds-long smoke training runs."""


@pytest.fixture(scope="session")
def smoke_data_dir(tmp_path_factory):
    """The smoke dataset, written once per test session; tests only read it."""
    from training.data import smoke
    from training.data.writer import write_dataset

    out = tmp_path_factory.mktemp("smoke_data") / "ds"
    write_dataset(smoke(), out, progress=False)
    return out


@pytest.fixture(scope="session")
def smoke_stage0(smoke_data_dir, tmp_path_factory):
    """(config, dataset, result) of one 1-epoch smoke stage-0 run on ``smoke_data_dir``, once per session."""
    from training.config import preset
    from training.data import open_dataset
    from training.stage0 import train_stage0

    cfg = preset("smoke", "stage0").replace(epochs=1, **SMOKE_TINY)
    dataset = open_dataset(smoke_data_dir)
    return cfg, dataset, train_stage0(cfg, dataset, tmp_path_factory.mktemp("smoke_s0") / "s0", progress=False)
