"""Opening a client session gives up in bounded time when no router is there (no Zenoh session is
opened here: the port is closed, so the check before zenoh.open fails first)."""

from __future__ import annotations

import time

import pytest

from swarm_runtime.bus import free_port, open_client


def test_a_closed_port_fails_within_the_timeout_instead_of_retrying_for_minutes():
    # A router that died at start-up left the server, the robots and the launcher's recorder in
    # 50 retries of a 5 s connect timeout each; every robot must be gone within 5 s instead.
    port = free_port()
    t0 = time.monotonic()
    with pytest.raises(ConnectionError, match=f"tcp/127.0.0.1:{port}"):
        open_client(port, timeout_s=0.5)
    assert time.monotonic() - t0 < 2.0


def test_give_up_ends_the_wait_at_once():
    t0 = time.monotonic()
    with pytest.raises(ConnectionError):
        open_client(free_port(), timeout_s=30.0, give_up=lambda: True)
    assert time.monotonic() - t0 < 0.5
