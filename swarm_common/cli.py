"""What the console commands share: one-line user errors, an argparse that raises them and shows
every flag's default in ``--help``, ``--set KEY=VALUE`` overrides with flag aliases, ``-v`` / ``-q``
and the logging they set, and the entry-point wrapper (SIGTERM handled like Ctrl-C, exit codes 2 / 130)."""
from __future__ import annotations

import argparse
import logging
import os
import sys
from contextlib import contextmanager
from typing import Any, Callable, Iterator, NamedTuple, NoReturn, Sequence

from swarm_common.one_line import first_line
from swarm_common.termination import terminate_as_interrupt


class UsageError(Exception):
    """A user error (or a failed step): printed as one line, exit code ``code`` (default 2)."""

    def __init__(self, message: str, code: int = 2):
        super().__init__(message)
        self.code = code


class DefaultsHelpFormatter(argparse.HelpFormatter):
    """``--help`` with each flag's default: ``(default: X)`` appended unless the help already says
    its default; an on/off flag reads ``(default: off)``, an empty repeatable one ``(default: none)``,
    a required one ``(required)``. A default of None is left to the help text (it means "the
    preset's" or similar, which only the help can say)."""

    def _get_help_string(self, action: argparse.Action) -> str:
        text = action.help or ""
        if "default" in text.lower() or action.default is argparse.SUPPRESS or not action.option_strings:
            return text
        if action.required:
            return f"{text} (required)"
        default = action.default
        if default is None:
            return text
        if isinstance(default, bool):
            shown = "on" if default else "off"
        elif isinstance(default, (list, tuple)):
            shown = ",".join(map(str, default)) or "none"
        else:
            shown = str(default).replace("%", "%%")
        return f"{text} (default: {shown})"


class OneLineParser(argparse.ArgumentParser):
    """argparse that reports an error as one ``PROG: error: ...`` line (no usage block), exit 2, and
    whose ``--help`` shows every flag's default (``DefaultsHelpFormatter``).

    ``prog`` of a subcommand parser is "PROG SUBCOMMAND"; the line names the subcommand too."""

    def __init__(self, *args: Any, **kwargs: Any) -> None:
        kwargs.setdefault("formatter_class", DefaultsHelpFormatter)
        super().__init__(*args, **kwargs)

    def error(self, message: str) -> NoReturn:
        raise UsageError(f"{self.prog}: error: {message}")


# --- --set KEY=VALUE overrides and the explicit flags that are aliases of them ------------------

class Assignment(NamedTuple):
    """One config override in command-line order: ``key`` (dotted for nested fields), ``value``
    (the raw text from ``--set``, or the value an alias flag's ``type`` already parsed) and
    ``flag``, the option that gave it (``--set`` or the alias), for error messages."""

    key: str
    value: Any
    flag: str

    @property
    def raw(self) -> bool:
        """True when ``value`` is ``--set`` text still to be parsed by the field's type."""
        return self.flag == SET_FLAG

    def parsed(self, parse: Callable[[str], Any], error: type[Exception] = ValueError) -> Any:
        """The value: an alias's is parsed already, ``--set`` text is parsed here by ``parse`` (an
        argparse type); a bad one raises ``error("--set KEY: ...")``."""
        if not self.raw:
            return self.value
        try:
            return parse(self.value)
        except argparse.ArgumentTypeError as exc:
            raise error(f"{SET_FLAG} {self.key}: {exc}") from None


SET_FLAG = "--set"


def int_value(text: str) -> int:
    """argparse type: an integer, or the one-line error every command gives."""
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected an integer, got {text!r}") from None


def float_value(text: str) -> float:
    """argparse type: a number."""
    try:
        return float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None


def bool_value(text: str) -> bool:
    """argparse type: true / false (also 1 / 0, yes / no, on / off)."""
    lowered = text.strip().lower()
    if lowered in ("1", "true", "yes", "on"):
        return True
    if lowered in ("0", "false", "no", "off"):
        return False
    raise argparse.ArgumentTypeError(f"expected true or false, got {text!r}")


def split_assignment(text: str, flag: str = SET_FLAG) -> tuple[str, str]:
    """``"key = value"`` -> ``("key", "value")``; a one-line ``argparse.ArgumentTypeError`` without
    ``=`` or a key (argparse reports it as ``PROG: error: argument --set: ...``)."""
    key, sep, raw = text.partition("=")
    if not sep or not key.strip():
        raise argparse.ArgumentTypeError(f"expected KEY=VALUE, got {text!r}")
    return key.strip(), raw.strip()


class _SetAction(argparse.Action):
    """``--set KEY=VALUE``: appends ``Assignment(KEY, "VALUE", "--set")`` to ``dest``."""

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        try:
            key, raw = split_assignment(values, option_string or SET_FLAG)
        except argparse.ArgumentTypeError as exc:
            raise argparse.ArgumentError(self, str(exc)) from None
        _append(namespace, self.dest, Assignment(key, raw, SET_FLAG))


class _AliasAction(argparse.Action):
    """An explicit flag that means ``--set KEY=VALUE``: appends ``Assignment(key, parsed value,
    flag)`` to the same list, so aliases and ``--set`` apply in command-line order."""

    def __init__(self, *args: Any, key: str | Callable[[Any], tuple[str, Any]], **kwargs: Any) -> None:
        super().__init__(*args, **kwargs)
        self.key = key

    def __call__(self, parser, namespace, values, option_string=None) -> None:
        key, value = self.key(values) if callable(self.key) else (self.key, values)
        _append(namespace, self.dest, Assignment(key, value, option_string or self.option_strings[0]))


def _append(namespace: argparse.Namespace, dest: str, item: Assignment) -> None:
    items = list(getattr(namespace, dest, None) or [])  # a copy: the default list must stay empty
    items.append(item)
    setattr(namespace, dest, items)


def add_set_option(parser: argparse.ArgumentParser, *, dest: str = "overrides", what: str = "a config field",
                   example: str = "KEY=VALUE") -> argparse.Action:
    """Add the repeatable ``--set KEY=VALUE`` (override ``what``) that collects ``Assignment`` s in
    ``args.<dest>`` (default ``[]``), in command-line order with the aliases of ``add_alias``."""
    return parser.add_argument(SET_FLAG, dest=dest, action=_SetAction, default=[], metavar="KEY=VALUE",
                               help=f"override {what} (repeatable, applied in order; e.g. --set {example})")


def add_alias(parser: argparse.ArgumentParser, *flags: str, key: str | Callable[[Any], tuple[str, Any]],
              help: str, dest: str = "overrides", shown: str | None = None,
              default_text: str = "the preset's", **kwargs: Any) -> argparse.Action:
    """Add an explicit flag that is shorthand for ``--set KEY=VALUE``; its ``type`` parses the value
    (``type=int`` keeps argparse's ``invalid int value`` error). ``key`` is a field name, or a
    function of the parsed value giving ``(key, value)`` (``--pointmass K=V`` -> ``pointmass.K``;
    ``shown`` then names the form in the help, e.g. ``"pointmass.KEY=VALUE"``). The help says which
    ``--set`` it stands for and that the default is ``default_text``."""
    form = shown or (f"{key}=..." if isinstance(key, str) else "KEY=VALUE")
    return parser.add_argument(*flags, dest=dest, action=_AliasAction, key=key,
                               help=f"{help} (alias of --set {form}; default: {default_text})", **kwargs)


# --- -v / -q and the logging they set ------------------------------------------------------------

def add_verbosity_flags(parser: argparse.ArgumentParser) -> None:
    """Add ``-v/--verbose`` (debug lines too: resolved configs and paths) and ``-q/--quiet`` (errors
    only, no progress bars), mutually exclusive; read back with ``verbosity(args)``."""
    group = parser.add_mutually_exclusive_group()
    group.add_argument("-v", "--verbose", action="store_true",
                       help="also print debug lines (resolved config, paths) on stderr")
    group.add_argument("-q", "--quiet", action="store_true",
                       help="print only errors on stderr (no progress, notes or warnings)")


def verbosity(args: argparse.Namespace) -> int:
    """The logging level ``-v`` / ``-q`` ask for: DEBUG, ERROR, or INFO without either."""
    if getattr(args, "verbose", False):
        return logging.DEBUG
    return logging.ERROR if getattr(args, "quiet", False) else logging.INFO


def verbosity_flags(args: argparse.Namespace) -> list[str]:
    """``["-v"]``, ``["-q"]`` or ``[]``: the flags to hand on to a step run as another command."""
    return ["-v"] if getattr(args, "verbose", False) else ["-q"] if getattr(args, "quiet", False) else []


class _StderrHandler(logging.Handler):
    """Writes each record to the current ``sys.stderr`` (looked up per record, so a redirected or
    captured stderr gets the lines)."""

    def emit(self, record: logging.LogRecord) -> None:
        try:
            print(self.format(record), file=sys.stderr, flush=True)
        except Exception:  # noqa: BLE001 (logging's own policy: a failed log line never raises)
            self.handleError(record)


class _CommandFormatter(logging.Formatter):
    """``[PROG] message`` for progress and debug lines, ``PROG: warning: message`` / ``PROG: error:
    message`` for the rest: what the commands printed before they used logging."""

    def __init__(self, prog: str):
        super().__init__()
        self.prog = prog

    def format(self, record: logging.LogRecord) -> str:
        message = record.getMessage()
        if record.levelno >= logging.ERROR:
            return f"{self.prog}: error: {message}"
        if record.levelno >= logging.WARNING:
            return f"{self.prog}: warning: {message}"
        return f"[{self.prog}] {message}"


@contextmanager
def command_logging(prog: str, level: int, packages: Sequence[str]) -> Iterator[None]:
    """Within the block, the loggers of ``packages`` (e.g. ``("training",)``; their modules log
    through ``logging.getLogger(__name__)``) print records of ``level`` and above on stderr,
    formatted for ``prog``; afterwards the previous handlers and levels come back, so a command
    that runs another one in process (``swarm-experiment``) gets its own lines back."""
    saved = []
    handler = _StderrHandler()
    handler.setFormatter(_CommandFormatter(prog))
    for name in packages:
        logger = logging.getLogger(name)
        saved.append((logger, logger.handlers[:], logger.level, logger.propagate))
        logger.handlers[:] = [handler]
        logger.setLevel(level)
        logger.propagate = False  # an application's root handlers would print every line twice
    try:
        yield
    finally:
        for logger, handlers, old_level, propagate in saved:
            logger.handlers[:] = handlers
            logger.setLevel(old_level)
            logger.propagate = propagate


def configure_logging(prog: str, args: argparse.Namespace, packages: Sequence[str]):
    """``command_logging(prog, verbosity(args), packages)``: the logging a command's ``-v`` / ``-q``
    ask for, as a context manager (``with configure_logging(PROG, args, ("training",)): ...``)."""
    return command_logging(prog, verbosity(args), packages)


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


__all__ = ["Assignment", "DefaultsHelpFormatter", "OneLineParser", "SET_FLAG", "UsageError", "add_alias",
           "bool_value", "float_value", "int_value",
           "add_set_option", "add_verbosity_flags", "command_logging", "configure_logging", "run_cli",
           "split_assignment", "verbosity", "verbosity_flags"]
