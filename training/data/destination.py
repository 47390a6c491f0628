"""The output folder of ``swarm-data``: whether it may be written or replaced, publishing the
complete temporary folder onto it, and removing temporaries that killed writers left behind.

``--force`` replaces a folder only if it is empty or holds nothing but a dataset's own files
(manifest.json and the group files it lists); a temporary is DIR.tmp-HOST-PID-XXXX, so a later
write can tell one whose writer is gone from one that is still being written.
"""

from __future__ import annotations

import json
import os
import re
import shutil
import socket
import tempfile
from pathlib import Path
from typing import Callable

from swarm_common.atomic import fsync_folder
from training.data.manifest import EPISODE_FIELDS, FORMAT_NAME, MANIFEST_NAME


class DestinationError(Exception):
    """The output folder cannot be used (exists without force, is a file, is not a dataset)."""


def check_destination(out: Path, force: bool, own_files: Callable[[Path], set[str] | None] | None = None) -> None:
    """DestinationError unless `out` is absent, or force is set and it is empty or holds only a
    dataset's own files (its manifest.json and the group files that manifest lists).

    own_files(manifest path) lists those files, or None if it is not a dataset of the writer's
    format; default: swarm-data's (another format, e.g. the branch datasets, passes its own)."""
    if not out.exists() and not out.is_symlink():
        return
    if not out.is_dir() or out.is_symlink():
        raise DestinationError(f"output path {out} exists and is not a folder; refusing to touch it")
    if not force:
        raise DestinationError(f"output folder {out} already exists (use --force to replace it)")
    try:
        if not any(out.iterdir()):
            return
        listed = (own_files or _listed_files)(out / MANIFEST_NAME)
        if listed is None:
            raise DestinationError(f"refusing to replace {out}: it is not empty and not a swarm-data dataset")
        foreign = _foreign_entries(out, listed)
    except OSError as exc:
        raise DestinationError(f"cannot inspect {out} before replacing it: {exc.strerror}") from None
    if foreign:
        more = f" and {len(foreign) - 3} more" if len(foreign) > 3 else ""
        raise DestinationError(f"refusing to replace {out}: besides the dataset it holds "
                               f"{', '.join(foreign[:3])}{more} (--force would delete them; move them out first)")


def _listed_files(manifest: Path) -> set[str] | None:
    """The group files a swarm-data manifest lists, or None if `manifest` is not one.

    Only paths of the writer's own layout <split>/<group>/<field>.npy count, so a hand-edited
    manifest cannot make --force delete e.g. a run folder by listing it."""
    try:
        data = json.loads(manifest.read_text())
    except (OSError, ValueError):
        return None
    if not isinstance(data, dict) or data.get("format") != FORMAT_NAME:
        return None
    files = data.get("files")
    if not isinstance(files, dict):
        return set()  # a damaged dataset: only manifest.json is known to be its own
    own = {f"{name}.npy" for name in EPISODE_FIELDS}
    return {rel for rel in files
            if len(parts := rel.split("/")) == 3 and parts[2] in own and not {"", ".", ".."} & set(parts)}


def _foreign_entries(out: Path, listed: set[str]) -> list[str]:
    """Entries of `out` (relative POSIX paths, top-level first) that are not the dataset's own.

    A foreign folder is named once, not its contents; symbolic links are always foreign (the
    writer makes none)."""
    dirs = {"/".join(rel.split("/")[:k]) for rel in listed for k in (1, 2)}
    foreign: list[str] = []

    def fail(exc: OSError) -> None:
        raise exc  # an unreadable subfolder may hold anything: refuse rather than guess

    for dirpath, dirnames, filenames in os.walk(out, onerror=fail):
        base = Path(dirpath).relative_to(out).as_posix()
        prefix = "" if base == "." else base + "/"
        keep = []
        for name in sorted(dirnames):
            rel = prefix + name
            if rel in dirs and not os.path.islink(os.path.join(dirpath, name)):
                keep.append(name)
            else:
                foreign.append(rel + "/")
        dirnames[:] = keep  # do not descend into foreign folders
        for name in sorted(filenames):
            rel = prefix + name
            own = rel == MANIFEST_NAME or rel in listed
            if not own or os.path.islink(os.path.join(dirpath, name)):
                foreign.append(rel)
    return foreign


def _host_tag() -> str:
    # A PID only means something on the host that issued it (a shared disk may be written from
    # several machines), so temporaries carry the host too; kept short and filename-safe.
    return re.sub(r"[^A-Za-z0-9_.]", "_", socket.gethostname())[:32] or "host"


def temporary_prefix(out: Path) -> str:
    """Name prefix of this host's temporaries of `out`; the writer's PID follows it."""
    return f"{out.name}.tmp-{_host_tag()}-"


def _pid_alive(pid: int) -> bool:
    """Whether a process `pid` exists on this host (True when unsure, so nothing live is deleted)."""
    if pid <= 0:
        return True  # os.kill would address process groups, not a process
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    except (OSError, OverflowError):  # PermissionError: alive but another user's
        return True
    return True


def remove_stale_temporaries(out: str | os.PathLike) -> list[Path]:
    """Delete the temporary folders of `out` left by writers on this host that no longer run
    (killed with SIGKILL, or a power loss); return the folders removed.

    A temporary is DIR.tmp-HOST-PID-XXXX; one whose PID is alive (even an unrelated process that
    reused it) or that was made on another host is kept. Best effort: errors are ignored.
    """
    out = Path(os.path.abspath(out))
    prefix = temporary_prefix(out)
    try:
        entries = sorted(out.parent.iterdir())
    except OSError:
        return []
    removed = []
    for entry in entries:
        if not entry.name.startswith(prefix):
            continue
        match = re.fullmatch(r"(\d+)-[a-z0-9_]+", entry.name[len(prefix):])  # PID-mkdtemp suffix
        if match is None or entry.is_symlink() or not entry.is_dir() or _pid_alive(int(match.group(1))):
            continue
        shutil.rmtree(entry, ignore_errors=True)
        removed.append(entry)
    return removed


def publish(tmp: Path, out: Path, force: bool,
            own_files: Callable[[Path], set[str] | None] | None = None) -> None:
    """Publish the complete folder `tmp` as `out`, replacing an old `out` only when forced."""
    check_destination(out, force, own_files)  # it may have appeared while we were generating
    if not out.exists():
        os.rename(tmp, out)  # fails (instead of merging) if someone created `out` meanwhile
        fsync_folder(out.parent)
        return
    holder = Path(tempfile.mkdtemp(prefix=f"{out.name}.old-", dir=out.parent))
    old = holder / out.name
    os.rename(out, old)
    try:
        os.rename(tmp, out)
    except BaseException:
        os.rename(old, out)  # put the previous dataset back
        shutil.rmtree(holder, ignore_errors=True)
        raise
    fsync_folder(out.parent)
    shutil.rmtree(holder, ignore_errors=True)
