"""How the children of `swarm-run` start and end with the launcher.

The launcher starts the router, the server and the robots with SIGINT / SIGTERM held
(``stop_signals_held``: a Ctrl-C in the middle of a fork is otherwise lost in the fork hooks, or
leaves a child nobody tracks) and in process groups of their own (a terminal Ctrl-C reaches the launcher alone, which then
stops the children in order). Every child unblocks the two signals once its handlers are in place
(``unblock_stop_signals``) and watches the launcher (``watch_launcher``): after a kill -9 of the
launcher nothing would stop the router, and the server and robots would finish the run unattended.
"""

from __future__ import annotations

import contextlib
import os
import signal
import threading
import time

LAUNCHER_PID_ENV = "SWARM_RUN_LAUNCHER_PID"
STOP_SIGNALS = frozenset({signal.SIGINT, signal.SIGTERM})
WATCH_INTERVAL_S = 0.5


@contextlib.contextmanager
def stop_signals_held():
    """Hold SIGINT / SIGTERM for the block; if one came, raise KeyboardInterrupt when it ends.

    Two layers, because a process-directed signal goes to any thread that does not block it: the
    mask keeps the signals pending in children forked inside the block (a fresh child has only the
    forking thread, and it unblocks once its own handlers are in place); the Python handlers only
    take note, so the main thread is never interrupted halfway through a fork. Main thread only.
    """
    received: list[int] = []
    handlers = {sig: signal.signal(sig, lambda signum, _frame: received.append(signum)) for sig in STOP_SIGNALS}
    previous_mask = signal.pthread_sigmask(signal.SIG_BLOCK, STOP_SIGNALS)
    try:
        yield
    finally:
        signal.pthread_sigmask(signal.SIG_SETMASK, previous_mask)  # a pending signal is noted now
        for sig, handler in handlers.items():
            signal.signal(sig, handler)
        if received:
            raise KeyboardInterrupt


def unblock_stop_signals() -> None:
    """In a child: accept SIGINT / SIGTERM again (the mask is inherited across fork and exec)."""
    signal.pthread_sigmask(signal.SIG_UNBLOCK, STOP_SIGNALS)


def ignore_stop_signals() -> None:
    """On the way out: ignore further SIGINT / SIGTERM so they cannot cut the final writes short
    (the launcher still has SIGKILL). A no-op off the main thread, where handlers cannot be set."""
    if threading.current_thread() is threading.main_thread():
        for sig in STOP_SIGNALS:
            signal.signal(sig, signal.SIG_IGN)


def watch_launcher(interval_s: float = WATCH_INTERVAL_S) -> threading.Thread | None:
    """If ``SWARM_RUN_LAUNCHER_PID`` names this process's parent, start a daemon thread that sends
    SIGTERM to this process once the parent is gone (the process is re-parented), so the process's
    own clean shutdown runs. Returns the thread, or None when not started by a launcher."""
    value = os.environ.get(LAUNCHER_PID_ENV, "")
    if not value.isdigit():
        return None
    launcher = int(value)
    if launcher != os.getppid():
        if _exists(launcher):
            return None  # inherited by some other process: not a child of that launcher
        os.kill(os.getpid(), signal.SIGTERM)  # the launcher died before this child got here
        return None

    def watch() -> None:
        while os.getppid() == launcher:
            time.sleep(interval_s)
        os.kill(os.getpid(), signal.SIGTERM)

    thread = threading.Thread(target=watch, name="launcher-watch", daemon=True)
    thread.start()
    return thread


def _exists(pid: int) -> bool:
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except PermissionError:
        return True
    return True
