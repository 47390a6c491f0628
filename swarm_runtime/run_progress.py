"""`swarm-run`'s progress on stderr: a tqdm bar over the run's model steps on a terminal, a plain
``[swarm-run] ...`` line every ``PLAIN_LINE_EVERY_S`` otherwise (a log file or a pipe gets no
carriage returns); nothing with ``-q``. If nobody reads stderr any more (``2>&1 | head``), the
progress turns itself off and the run goes on."""

from __future__ import annotations

import contextlib
import os
import sys
import time

PLAIN_LINE_EVERY_S = 10.0


def silence_stream(stream) -> None:
    """Point a standard stream whose reader has gone at /dev/null, so later writes (error lines,
    the interpreter's exit flush) cannot raise."""
    with contextlib.suppress(OSError, ValueError):
        os.dup2(os.open(os.devnull, os.O_WRONLY), stream.fileno())


class RunProgress:
    """``show(done, line)``: ``done`` model steps of ``total`` are stepped, ``line`` says where
    (``run_monitor.progress_line``); ``close()`` ends the bar's line."""

    def __init__(self, total: int, enabled: bool, stream=None):
        self.total, self.enabled = total, enabled
        self.stream = stream if stream is not None else sys.stderr
        self.bar = None
        self.last_plain = time.monotonic()
        try:
            self.terminal = enabled and self.stream.isatty()
        except (OSError, ValueError):
            self.terminal = False

    def show(self, done: int, line: str) -> None:
        if not self.enabled:
            return
        try:
            if self.terminal:
                self._draw(done, line)
            elif time.monotonic() - self.last_plain >= PLAIN_LINE_EVERY_S:
                print(f"[swarm-run] {line}", file=self.stream, flush=True)
                self.last_plain = time.monotonic()
        except OSError:  # the reader has gone: the run goes on without progress
            self._turn_off()

    def _draw(self, done: int, line: str) -> None:
        if self.bar is None:
            from tqdm import tqdm

            self.bar = tqdm(total=self.total, file=self.stream, dynamic_ncols=True, unit="step",
                            bar_format="swarm-run {percentage:3.0f}%|{bar:20}| {desc} [{elapsed}<{remaining}]")
        self.bar.n = min(max(done, 0), self.total)
        self.bar.set_description_str(line, refresh=False)
        self.bar.refresh()

    def close(self) -> None:
        if self.bar is not None:
            try:
                self.bar.close()
            except OSError:
                self._turn_off()
            self.bar = None

    def _turn_off(self) -> None:
        self.enabled = False
        self.bar = None
        silence_stream(self.stream)
