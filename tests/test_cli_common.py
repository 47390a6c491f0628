"""The shared CLI entry wrapper: one-line errors, exit codes, SIGTERM handled like Ctrl-C, a closed
stdout (``... | head``) ended quietly."""
from __future__ import annotations

import os
import signal
import subprocess
import sys
from pathlib import Path

import pytest

from swarm_common.cli import OneLineParser, UsageError, run_cli


class _Boom(Exception):
    pass


def _raiser(exc: BaseException):
    def run(argv):
        raise exc
    return run


def test_usage_error_prints_one_line_and_keeps_its_code(capsys):
    assert run_cli("tool", _raiser(UsageError("tool: error: bad flag\nsecond line")), []) == 2
    assert capsys.readouterr().err == "tool: error: bad flag\n"
    assert run_cli("tool", _raiser(UsageError("tool: error: step failed", code=7)), []) == 7


def test_listed_user_errors_are_prefixed_and_exit_2(capsys):
    assert run_cli("tool", _raiser(_Boom("no such file")), [], user_errors=(_Boom,)) == 2
    assert capsys.readouterr().err == "tool: error: no such file\n"
    with pytest.raises(_Boom):  # not listed: a bug, not a user error, so it propagates
        run_cli("tool", _raiser(_Boom("x")), [])


def test_sigterm_inside_run_exits_130_after_cleanup(capsys):
    cleaned = []

    def run(argv):
        try:
            os.kill(os.getpid(), signal.SIGTERM)  # the handler raises before the next line runs
            raise AssertionError("SIGTERM was not turned into an interrupt")
        finally:
            cleaned.append(True)

    previous = signal.getsignal(signal.SIGTERM)
    assert run_cli("tool", run, [], interrupted="rerun it") == 130
    assert cleaned == [True]
    assert capsys.readouterr().err == "tool: interrupted (rerun it)\n"
    assert signal.getsignal(signal.SIGTERM) is previous  # the handler is restored


def test_returns_the_run_code():
    assert run_cli("tool", lambda argv: 0 if argv == ["ok"] else 1, ["ok"]) == 0


def test_parser_error_names_the_subcommand():
    parser = OneLineParser(prog="tool")
    sub = parser.add_subparsers(dest="command", required=True, parser_class=OneLineParser)
    sub.add_parser("go").add_argument("--n", type=int)
    with pytest.raises(UsageError, match=r"^tool go: error: argument --n: invalid int value: 'x'$"):
        parser.parse_args(["go", "--n", "x"])
    with pytest.raises(UsageError, match=r"^tool: error: "):
        parser.parse_args([])


def test_a_closed_stdout_ends_the_command_with_141_and_no_traceback():
    # 1 MB of output, far more than a pipe buffers (64 KiB), so the writer meets the closed pipe.
    code = ("import sys; from swarm_common.cli import run_cli; "
            "sys.exit(run_cli('prog', lambda argv: print('x' * 1_000_000) or 0, []))")
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                            cwd=Path(__file__).resolve().parents[1], start_new_session=True)
    try:
        assert proc.stdout.read(10) == b"x" * 10
        proc.stdout.close()  # what `head -c 10` does
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 141 and err == b"", err.decode()


def test_a_broken_pipe_that_is_not_stdout_is_not_swallowed():
    with pytest.raises(BrokenPipeError):
        run_cli("prog", _raiser(BrokenPipeError("a pipe to some child process")), [])
