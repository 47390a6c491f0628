"""SIGTERM / SIGHUP handled like Ctrl-C, so a CLI's cleanup (``finally`` blocks) runs on ``kill``."""
from __future__ import annotations

import signal
import threading
from contextlib import contextmanager
from typing import Iterator


class Terminated(KeyboardInterrupt):
    """Raised by SIGTERM or SIGHUP inside :func:`terminate_as_interrupt`; a KeyboardInterrupt, so
    every ``except KeyboardInterrupt`` cleanup path also covers ``kill PID`` and a closed terminal."""


def _raise_terminated(signum: int, _frame) -> None:
    raise Terminated(f"{signal.Signals(signum).name} received")


@contextmanager
def terminate_as_interrupt() -> Iterator[None]:
    """Within the block SIGTERM/SIGHUP raise :class:`Terminated`; the previous handlers come back
    after it. Outside the main thread (where Python cannot install handlers) it does nothing."""
    if threading.current_thread() is not threading.main_thread():
        yield
        return
    previous = {sig: signal.signal(sig, _raise_terminated) for sig in (signal.SIGTERM, signal.SIGHUP)}
    try:
        yield
    finally:
        for sig, handler in previous.items():
            signal.signal(sig, handler)


__all__ = ["Terminated", "terminate_as_interrupt"]
