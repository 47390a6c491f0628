"""Atomic file writes: a same-folder temporary file, fsync, rename over the target.

A crash or a stop signal at any point leaves the old file or the new one, never a torn file, and no
temporary behind."""
from __future__ import annotations

import json
import os
import tempfile
from pathlib import Path
from typing import IO, Any, Callable


def atomic_write(path: str | os.PathLike, write: Callable[[IO[Any]], None], *, binary: bool = True,
                 sync_folder: bool = False) -> None:
    """Write ``path`` through ``write(handle)``; ``sync_folder`` also fsyncs the folder so the rename
    itself survives a power cut (checkpoints and run logs)."""
    target = Path(path)
    target.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp_name = tempfile.mkstemp(prefix=f".{target.name}.", suffix=".tmp", dir=target.parent)
    try:
        os.fchmod(fd, 0o666 & ~_umask())  # mkstemp makes 0600; the file gets the mode open() would give it
        with os.fdopen(fd, "wb" if binary else "w", **({} if binary else {"encoding": "utf-8"})) as handle:
            write(handle)
            handle.flush()
            os.fsync(handle.fileno())
        os.replace(tmp_name, target)
    except BaseException:
        if os.path.exists(tmp_name):
            os.unlink(tmp_name)
        raise
    if sync_folder:
        fsync_folder(target.parent)


def atomic_write_text(path: str | os.PathLike, text: str, *, sync_folder: bool = False) -> None:
    """Write a UTF-8 text file atomically."""
    atomic_write(path, lambda handle: handle.write(text), binary=False, sync_folder=sync_folder)


def atomic_write_json(path: str | os.PathLike, data: Any, *, indent: int | None = None,
                      sync_folder: bool = False) -> None:
    """Write ``data`` as JSON atomically (serialised first: a value JSON cannot hold leaves the old file)."""
    atomic_write_text(path, json.dumps(data, indent=indent), sync_folder=sync_folder)


def _umask() -> int:
    """The process umask, read without changing it where /proc allows (os.umask alone must set one)."""
    try:
        with open("/proc/self/status", encoding="ascii") as status:
            for line in status:
                if line.startswith("Umask:"):
                    return int(line.split()[1], 8)
    except (OSError, ValueError):
        pass
    mask = os.umask(0o022)
    os.umask(mask)
    return mask


def fsync_folder(folder: str | os.PathLike) -> None:
    """Make a rename in ``folder`` durable: the folder entry itself must reach the disk."""
    try:
        fd = os.open(folder, os.O_RDONLY)
    except OSError:
        return
    try:
        os.fsync(fd)
    except OSError:  # some file systems cannot fsync a folder; the rename is still atomic
        pass
    finally:
        os.close(fd)


__all__ = ["atomic_write", "atomic_write_json", "atomic_write_text", "fsync_folder"]
