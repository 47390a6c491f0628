"""One-line error text: what every CLI and loader prints for a failure."""
from __future__ import annotations


def one_line(message: object, limit: int | None = None) -> str:
    """``message`` (an exception or any text) with its whitespace runs and newlines folded to single
    spaces, cut to ``limit`` characters; an exception with no text gives its type's name."""
    text = " ".join(str(message).split())
    if not text and isinstance(message, BaseException):
        text = type(message).__name__
    return text if limit is None else text[:limit]


def first_line(message: object, limit: int | None = None) -> str:
    """The first line of ``message`` (an exception or any text), cut to ``limit`` characters; an
    exception with no text gives its type's name. For errors whose later lines are detail (a
    traceback-like list) rather than part of the sentence."""
    text = str(message)
    if not text and isinstance(message, BaseException):
        text = type(message).__name__
    text = text.splitlines()[0] if text else ""
    return text if limit is None else text[:limit]


__all__ = ["first_line", "one_line"]
