"""Dataset robustness from an audit: a malformed manifest is one DatasetError line (never a
traceback), --force deletes nothing that is not the dataset's own, and a temporary folder left by
a SIGKILLed writer is removed by the next write once its process is gone."""

from __future__ import annotations

import dataclasses
import json
import os
import shutil
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path
from typing import Any, Callable

import pytest

from training.data import DatasetError, open_dataset, smoke
from training.data import destination
from training.data.writer import DestinationError, write_dataset

REPO = Path(__file__).resolve().parents[1]


def _tree(root: Path) -> dict[str, bytes | str]:
    """Every entry under `root`: file bytes, 'dir' or 'link -> target' (to see nothing changed)."""
    out: dict[str, bytes | str] = {}
    for p in sorted(root.rglob("*")):
        rel = p.relative_to(root).as_posix()
        out[rel] = f"link -> {os.readlink(p)}" if p.is_symlink() else "dir" if p.is_dir() else p.read_bytes()
    return out


def _small_cfg(seed: int = 0):
    return dataclasses.replace(smoke(), seed=seed, splits=(smoke().split("id_test"),))


# --- malformed manifests -------------------------------------------------------------------------

def _first_file(m: dict) -> str:
    return next(iter(m["files"]))


def _set(path: Callable[[dict], Any], key: Any, value: Any) -> Callable[[dict], None]:
    def mutate(m: dict) -> None:
        path(m)[key] = value
    return mutate


def _delete(path: Callable[[dict], Any], key: Any) -> Callable[[dict], None]:
    def mutate(m: dict) -> None:
        del path(m)[key]
    return mutate


def _root(m):
    return m


def _files(m):
    return m["files"]


def _entry(m):
    return m["files"][_first_file(m)]


def _split(m):
    return m["splits"][0]


def _group(m):
    return m["splits"][0]["groups"]


def _episode(m):
    return m["splits"][0]["episodes"][0]


def _files_as_list(m):
    m["files"] = list(m["files"])


def _outside_path(m):
    m["files"]["../outside.npy"] = dict(_entry(m))


def _duplicate_split(m):
    m["splits"].append(m["splits"][0])


def _gains_without_episode_axis(m):
    for rel, entry in m["files"].items():
        if rel.endswith("/gains.npy"):
            entry["shape"] = []


def _row_past_end(m):
    ep = m["splits"][0]["episodes"][0]
    ep["row"] = 99


CORRUPTIONS = [
    ("files as a list", _files_as_list, "files must be a mapping"),
    ("files entry null", lambda m: _set(_files, _first_file(m), None)(m), "must be a mapping, got None"),
    ("files entry a string", lambda m: _set(_files, _first_file(m), "abc")(m), "must be a mapping, got 'abc'"),
    ("files entry without sha256", _delete(_entry, "sha256"), "missing key 'sha256'"),
    ("files entry without bytes", _delete(_entry, "bytes"), "missing key 'bytes'"),
    ("bytes as a string", lambda m: _set(_entry, "bytes", str(_entry(m)["bytes"]))(m), ".bytes must be a non-neg"),
    ("bytes as a float", lambda m: _set(_entry, "bytes", float(_entry(m)["bytes"]))(m), ".bytes must be a non-neg"),
    ("bytes as true", _set(_entry, "bytes", True), ".bytes must be a non-negative"),
    ("sha256 as a number", _set(_entry, "sha256", 12), ".sha256 must be a string"),
    ("shape of strings", lambda m: _set(_entry, "shape", [str(d) for d in _entry(m)["shape"]])(m),
     ".shape must be a list of non-negative integers"),
    ("shape as a string", _set(_entry, "shape", "3x40"), ".shape must be a list"),
    ("shape without an episode axis", _gains_without_episode_axis, "has no episode axis"),
    ("dtype as a number", _set(_entry, "dtype", 4), ".dtype must be a string"),
    ("file path outside the folder", _outside_path, "not a path inside the dataset"),
    ("config as a list", _set(_root, "config", []), "config must be a mapping"),
    ("splits as a mapping", _set(_root, "splits", {}), "splits must be a list"),
    ("files missing", _delete(_root, "files"), "missing key 'files'"),
    ("split entry null", _set(lambda m: m["splits"], 0, None), "splits[0] must be a mapping, got None"),
    ("split entry a string", _set(lambda m: m["splits"], 0, "train"), "splits[0] must be a mapping"),
    ("split without groups", _delete(_split, "groups"), "splits[0] is missing key 'groups'"),
    ("split name a number", _set(_split, "name", 3), "splits[0].name must be a string"),
    ("split sizes with a string", _set(_split, "sizes", [6, "8"]), "splits[0].sizes must be a list"),
    ("split listed twice", _duplicate_split, "listed twice"),
    ("groups as a mapping", _set(_split, "groups", {}), "splits[0].groups must be a list"),
    ("group entry null", _set(_group, 0, None), "splits[0].groups[0] must be a mapping"),
    ("group dir a number", _set(lambda m: _group(m)[0], "dir", 7), "groups[0].dir must be a string"),
    ("episodes not a list", _set(_split, "episodes", "all"), "splits[0].episodes must be a list"),
    ("episode entry null", _set(lambda m: m["splits"][0]["episodes"], 0, None), "episodes[0] must be a mapping"),
    ("episode without row", _delete(_episode, "row"), "episodes[0] is missing key 'row'"),
    ("episode seed a float", _set(_episode, "seed", 1.5), "episodes[0].seed must be a non-negative integer"),
    ("episode seed a string", _set(_episode, "seed", "7"), "episodes[0].seed must be a non-negative integer"),
    ("episode index negative", _set(_episode, "index", -1), "episodes[0].index must be a non-negative"),
    ("episode row true", _set(_episode, "row", True), "episodes[0].row must be a non-negative"),
    ("episode row past the end", _row_past_end, "past the end of group"),
    ("episode n_robots a list", _set(_episode, "n_robots", [6]), "episodes[0].n_robots must be a non-negative"),
    ("episode task null", _set(_episode, "task", None), "episodes[0].task must be a string"),
]


@pytest.fixture(scope="module")
def small_dir(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("small") / "ds"
    write_dataset(_small_cfg(), out, progress=False)
    return out


def _corrupt_copy(src: Path, dst: Path, mutate: Callable[[dict], Any]) -> Path:
    shutil.copytree(src, dst)
    manifest = json.loads((dst / "manifest.json").read_text())
    mutate(manifest)
    (dst / "manifest.json").write_text(json.dumps(manifest))
    return dst


def _use_fully(path: Path) -> None:
    """Everything a consumer does with a dataset: open, check, verify, load first and last episodes."""
    ds = open_dataset(path)
    ds.check_manifest()
    ds.verify()
    for name in ds.splits:
        split = ds.split(name)
        for i in {0, len(split) - 1}:
            split.load(i)


@pytest.mark.parametrize("mutate, fragment", [c[1:] for c in CORRUPTIONS], ids=[c[0] for c in CORRUPTIONS])
def test_a_malformed_manifest_is_one_dataset_error_line(small_dir, tmp_path, mutate, fragment):
    """Catches a manifest field of the wrong type reaching the reader's indexing (AttributeError,
    TypeError, KeyError, IndexError) or being accepted: opening must refuse it, in one line."""
    bad = _corrupt_copy(small_dir, tmp_path / "bad", mutate)
    with pytest.raises(DatasetError) as info:
        open_dataset(bad)
    message = str(info.value)
    assert fragment in message and "\n" not in message and len(message) < 400, message
    with pytest.raises(DatasetError):  # and nothing further down raises anything else
        _use_fully(bad)


def test_the_intact_dataset_passes_every_check(small_dir):
    """The corruption table's baseline: the unedited copy opens, checks, verifies and loads."""
    _use_fully(small_dir)


@pytest.mark.parametrize("mutate", [_files_as_list, lambda m: _set(_files, _first_file(m), None)(m)],
                         ids=["files as a list", "files entry null"])
def test_swarm_train_reports_a_malformed_manifest_in_one_line_exit_2(small_dir, tmp_path, capsys, mutate):
    """The audited case: swarm-train stage0 on such a manifest exited 1 with an AttributeError."""
    from training.cli_train import main

    bad = _corrupt_copy(small_dir, tmp_path / "bad", mutate)
    code = main(["stage0", "--preset", "smoke", "--data", str(bad), "--out", str(tmp_path / "run")])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "corrupt manifest" in err[0], err
    assert not (tmp_path / "run").exists()


# --- --force deletes only the dataset's own files -------------------------------------------------

def _add_run_folder(ds: Path) -> str:
    (ds / "my_s0").mkdir()
    (ds / "my_s0" / "checkpoint.pt").write_bytes(b"weights")
    return "my_s0/"


def _add_notes(ds: Path) -> str:
    (ds / "NOTES.txt").write_text("notes\n")
    return "NOTES.txt"


def _add_file_in_group(ds: Path) -> str:
    (ds / "id_test" / "flocking-n6" / "extra.npy").write_bytes(b"mine")
    return "id_test/flocking-n6/extra.npy"


def _add_folder_in_split(ds: Path) -> str:
    (ds / "id_test" / "plots").mkdir()
    return "id_test/plots/"


def _replace_group_file_by_link(ds: Path) -> str:
    target = ds.parent / "elsewhere.npy"
    labels = ds / "id_test" / "flocking-n6" / "labels.npy"
    target.write_bytes(labels.read_bytes())
    labels.unlink()
    labels.symlink_to(target)
    return "id_test/flocking-n6/labels.npy"


def _list_run_folder_in_manifest(ds: Path) -> str:
    # A hand-edited manifest that lists a foreign file must not make it deletable.
    name = _add_run_folder(ds)
    manifest = json.loads((ds / "manifest.json").read_text())
    manifest["files"]["my_s0/checkpoint.pt"] = {"sha256": "0" * 64, "bytes": 7, "dtype": "uint8", "shape": [7]}
    (ds / "manifest.json").write_text(json.dumps(manifest))
    return name


FOREIGN = [_add_run_folder, _add_notes, _add_file_in_group, _add_folder_in_split, _replace_group_file_by_link,
           _list_run_folder_in_manifest]


@pytest.mark.parametrize("add", FOREIGN, ids=[f.__name__.lstrip("_") for f in FOREIGN])
def test_force_refuses_a_dataset_folder_holding_anything_else_and_deletes_nothing(tmp_path, add):
    """Catches --force replacing (deleting) a dataset folder that also holds a run folder, notes or
    any other entry the writer did not create."""
    out = tmp_path / "ds"
    write_dataset(_small_cfg(), out, progress=False)
    name = add(out)
    before, siblings = _tree(out), sorted(p.name for p in tmp_path.iterdir())
    with pytest.raises(DestinationError, match="besides the dataset") as info:
        write_dataset(_small_cfg(seed=1), out, force=True, progress=False)
    assert name in str(info.value) and "\n" not in str(info.value)
    assert _tree(out) == before
    assert sorted(p.name for p in tmp_path.iterdir()) == siblings  # no temporary or .old folder left


def test_swarm_data_force_refuses_the_audited_layout_in_one_line_exit_2(tmp_path, capsys):
    """The audited case: a run folder and NOTES.txt inside the dataset were deleted by --force."""
    from training.cli_data import main

    out = tmp_path / "dF"
    base = ["--preset", "smoke", "--splits", "id_test", "--no-progress", "--out", str(out)]
    assert main(base) == 0
    _add_run_folder(out)
    _add_notes(out)
    before = _tree(out)
    capsys.readouterr()
    assert main([*base, "--seed", "1", "--force"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "my_s0/" in err[0] and "NOTES.txt" in err[0], err
    assert _tree(out) == before
    shutil.rmtree(out / "my_s0")
    (out / "NOTES.txt").unlink()
    assert main([*base, "--seed", "1", "--force"]) == 0  # a folder holding only a dataset is replaced
    assert json.loads((out / "manifest.json").read_text())["config"]["seed"] == 1
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dF"]


def test_force_still_replaces_an_empty_folder_and_a_dataset_with_a_damaged_file(tmp_path):
    """--force stays useful: an empty folder, and a dataset missing one file or with one truncated."""
    empty = tmp_path / "empty"
    empty.mkdir()
    write_dataset(_small_cfg(), empty, force=True, progress=False)
    open_dataset(empty).verify()
    (empty / "id_test" / "flocking-n6" / "labels.npy").unlink()
    gains = empty / "id_test" / "coverage-n6" / "gains.npy"
    gains.write_bytes(gains.read_bytes()[:-4])
    write_dataset(_small_cfg(seed=3), empty, force=True, progress=False)
    assert open_dataset(empty).verify() > 0


# --- stale temporaries of SIGKILLed writers -----------------------------------------------------

def _dead_pid() -> int:
    proc = subprocess.Popen([sys.executable, "-c", "pass"])
    proc.wait()  # reaped: the PID no longer exists (a zombie would still answer kill(pid, 0))
    return proc.pid


def test_a_write_removes_only_stale_temporaries_of_its_own_output(tmp_path):
    """Catches stale temporaries piling up, and (worse) removing one a live writer, a writer on
    another host, or another output owns."""
    out = tmp_path / "ds"
    host, dead = destination._host_tag(), _dead_pid()
    stale = tmp_path / f"ds.tmp-{host}-{dead}-abc_12"
    kept = [
        tmp_path / f"ds.tmp-{host}-{os.getpid()}-live01",  # this (live) process
        tmp_path / f"ds.tmp-otherhost-{dead}-abc123",  # another machine's PID space
        tmp_path / f"dsx.tmp-{host}-{dead}-abc123",  # another output's
        tmp_path / "ds.tmp-a1b2c3d4",  # old-style name: the owner is unknown
    ]
    for folder in (stale, *kept):
        (folder / "train").mkdir(parents=True)
        (folder / "train" / "positions.npy").write_bytes(b"x" * 100)
    not_a_folder = tmp_path / f"ds.tmp-{host}-{dead}-file01"
    not_a_folder.write_text("a file, not a temporary folder")
    write_dataset(_small_cfg(), out, progress=False)
    assert not stale.exists()
    assert all((k / "train" / "positions.npy").exists() for k in kept) and not_a_folder.is_file()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted(["ds", not_a_folder.name, *(k.name for k in kept)])


HANGING_WRITER = textwrap.dedent("""
    import sys, time
    from physics_server.pointmass import simulate
    from training.data import smoke
    from training.data.writer import write_dataset

    def hang(pm_cfg, **kw):
        if pm_cfg.steps != 2:  # let the 2-frame preflight through, hang in the real generation
            time.sleep(600)
        return simulate(pm_cfg, **kw)

    write_dataset(smoke(), sys.argv[1], progress=False, simulate=hang)
""")


def _start_hanging_writer(out: Path) -> subprocess.Popen:
    return subprocess.Popen([sys.executable, "-c", HANGING_WRITER, str(out)], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait_for_temporary(proc: subprocess.Popen, parent: Path) -> Path:
    deadline = time.monotonic() + 60
    while True:
        found = [p for p in parent.iterdir() if f"-{proc.pid}-" in p.name and ".tmp-" in p.name]
        if found:
            return found[0]
        if proc.poll() is not None or time.monotonic() > deadline:
            proc.kill()  # before communicate(): a live writer would otherwise be waited for 600 s
            pytest.fail(f"writer {proc.pid} made no temporary folder: {proc.communicate(timeout=30)}")
        time.sleep(0.05)


def test_a_temporary_left_by_sigkill_is_removed_by_the_next_write_but_not_a_live_ones(tmp_path):
    """The audited case: kill -9 mid-write left DIR.tmp-XXXX forever; a later write must remove it,
    yet never the temporary of a writer that is still running."""
    out = tmp_path / "dk"
    killed, alive = _start_hanging_writer(out), _start_hanging_writer(out)
    try:
        killed_tmp = _wait_for_temporary(killed, tmp_path)
        alive_tmp = _wait_for_temporary(alive, tmp_path)
        killed.send_signal(signal.SIGKILL)
        killed.communicate(timeout=30)
        assert killed_tmp.is_dir()  # SIGKILL runs no cleanup
        write_dataset(_small_cfg(), out, progress=False)
        assert not killed_tmp.exists()
        assert alive_tmp.is_dir() and alive.poll() is None
        open_dataset(out).verify()
    finally:
        for proc in (killed, alive):
            if proc.poll() is None:
                proc.kill()
            proc.communicate(timeout=30)
    write_dataset(_small_cfg(seed=1), out, force=True, progress=False)  # its writer is gone now too
    assert sorted(p.name for p in tmp_path.iterdir()) == ["dk"]
