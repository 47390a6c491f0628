"""The one check behind every strict ``from_dict``: a mapping whose keys are all fields of a dataclass."""
from __future__ import annotations

import dataclasses
from collections.abc import Mapping
from typing import Any


def checked_fields(cls: type, data: Any, *, what: str | None = None,
                   error: type[Exception] = ValueError) -> dict[str, Any]:
    """A plain-dict copy of ``data`` once every key is a field of dataclass ``cls``.

    ``what`` names the config in the message (default: the class name); ``error`` is the exception
    type raised, so each package keeps its own (``ConfigError``, ``ValueError``)."""
    name = what or cls.__name__
    if not isinstance(data, Mapping):
        raise error(f"{name} must be a mapping, got {type(data).__name__}")
    known = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(map(str, set(data) - known))
    if unknown:
        raise error(f"unknown {name} key(s): {', '.join(unknown)} (known: {', '.join(sorted(known))})")
    return dict(data)


__all__ = ["checked_fields"]
