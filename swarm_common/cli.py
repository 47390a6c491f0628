"""What the console commands share: one-line user errors, an argparse that raises them, and the
entry-point wrapper (SIGTERM handled like Ctrl-C, exit codes 2 / 130)."""
from __future__ import annotations

import argparse
import os
import sys
from typing import Callable, NoReturn, Sequence

from swarm_common.one_line import first_line
from swarm_common.termination import terminate_as_interrupt


class UsageError(Exception):
    """A user error (or a failed step): printed as one line, exit code ``code`` (default 2)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports an error as one ``PROG: error: ...`` line (no usage block), exit 2.

    ``prog`` of a subcommand parser is "PROG SUBCOMMAND"; the line names the subcommand too."""

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: error: {message}")


def run_cli(prog: str, run: Callable[[Sequence[str] | None], int], argv: Sequence[str] | None, *,
            user_errors: tuple[type[Exception], ...] = (),
            interrupted: str = "rerun the same command to resume") -> int:
    """Call ``run(argv)`` as a console entry point and return the process exit code.

    ``UsageError`` and ``user_errors`` print their first line (prefixed ``PROG: error:`` unless it
    already starts with ``prog``) and return 2 (a ``UsageError`` may carry another code); Ctrl-C,
    SIGTERM and SIGHUP print ``PROG: interrupted (...)`` and return 130 after the ``finally``
    blocks of ``run`` have cleaned up; a closed stdout (``PROG | head``) returns 141 silently."""
    try:
        with terminate_as_interrupt():  # kill PID cleans up like Ctrl-C
            return run(argv)
    except (UsageError, *user_errors) as exc:
        message = first_line(str(exc)) or f"{prog}: error"
        if not message.startswith(prog):
            message = f"{prog}: error: {message}"
        print(message, file=sys.stderr)
        return exc.code if isinstance(exc, UsageError) else 2
    except KeyboardInterrupt:
        print(f"{prog}: interrupted ({interrupted})", file=sys.stderr)
        return 130
    except BrokenPipeError:
        if not _stdout_closed():
            raise  # a pipe of ours, not the reader of our output: a real failure
        return 141  # the reader (``| head``) closed stdout: stop quietly, like a SIGPIPE'd program


def _stdout_closed() -> bool:
    """True when stdout is a pipe whose reader has gone (poll reports an error on its write end);
    stdout then points at /dev/null, so the interpreter's final flush does not raise again."""
    import select

    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        gone = any(events & select.POLLERR for _, events in poller.poll(0))
    except (AttributeError, OSError, ValueError):  # no poll (Windows) or no real stdout
        return False
    if gone:
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
    return gone


__all__ = ["OneLineParser", "UsageError", "run_cli"]
