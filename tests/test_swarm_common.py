"""swarm_common: the strict key check, the atomic writer and the one-line error text."""
from __future__ import annotations

import dataclasses
import json
import os
import stat

import pytest

from swarm_common.atomic import atomic_write, atomic_write_json
from swarm_common.one_line import first_line, one_line
from swarm_common.strict_keys import checked_fields


@dataclasses.dataclass
class _Cfg:
    width: int = 1
    depth: int = 2


def test_checked_fields_copies_known_keys_and_names_unknown_ones():
    data = {"width": 3}
    copy = checked_fields(_Cfg, data)
    assert copy == data and copy is not data
    with pytest.raises(KeyError, match=r"unknown cfg key\(s\): colour, size \(known: depth, width\)"):
        checked_fields(_Cfg, {"size": 1, "colour": 2, "width": 1}, what="cfg", error=KeyError)
    with pytest.raises(ValueError, match="_Cfg must be a mapping, got list"):
        checked_fields(_Cfg, [1])


def test_atomic_write_keeps_the_old_file_when_writing_fails(tmp_path):
    target = tmp_path / "out.json"
    atomic_write_json(target, {"a": 1})

    def broken(handle):
        handle.write(b"half")
        raise RuntimeError("disk full")

    with pytest.raises(RuntimeError):
        atomic_write(target, broken)
    assert json.loads(target.read_text()) == {"a": 1}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["out.json"]  # no temporary left behind
    with pytest.raises(TypeError):
        atomic_write_json(target, {"a": object()})
    assert json.loads(target.read_text()) == {"a": 1}


def test_atomic_write_gives_the_mode_open_would(tmp_path):
    previous = os.umask(0o027)
    try:
        atomic_write_json(tmp_path / "a.json", {}, sync_folder=True)
    finally:
        os.umask(previous)
    assert stat.S_IMODE((tmp_path / "a.json").stat().st_mode) == 0o640


def test_one_line_folds_whitespace_and_names_an_empty_exception():
    assert one_line("a\n  b\tc") == "a b c"
    assert one_line(ValueError()) == "ValueError"
    assert one_line(RuntimeError("x" * 300), limit=160) == "x" * 160


def test_first_line_keeps_the_first_line_and_names_an_empty_exception():
    assert first_line(RuntimeError("Error(s) in loading:\n\tMissing key(s)")) == "Error(s) in loading:"
    assert first_line(KeyError()) == "KeyError"
    assert first_line("") == ""
    assert first_line(ValueError("y" * 300), limit=100) == "y" * 100
