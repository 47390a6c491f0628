"""A checkpoint of the wrong kind, or a damaged one, is refused in one plain line that says what
the file is and what to pass instead: a training resume file where a deploy checkpoint belongs, a
truncated or foreign file where stage 0 belongs; no terminal escape codes, no page of torch advice
(in-process)."""

from __future__ import annotations

import zipfile

import pytest
import torch

from agents import Agent, CheckpointError
from agents.checkpoint import load_deploy, peek_kind, torch_error_text
from training.checkpointing import atomic_save, capture_rng_state, load_checkpoint


def _resume_file(path, kind="stage1-epoch"):
    """A resume file as the trainer writes it: the RNG state is what weights_only loading refuses."""
    atomic_save({"kind": kind, "config": {}, "epoch": 0, "state": {"model": Agent(seed=0).state_dict()},
                 "log": [], "rng": capture_rng_state(), "threads": 1}, path)
    return path


def _plain_line(message: str) -> None:
    assert "\n" not in message and "\x1b" not in message and "trust the source" not in message, message


@pytest.mark.parametrize("kind, said, instead", [
    ("stage1-epoch", "is a stage-1 resume checkpoint", "pass {run}/deploy.pt"),
    ("stage0-epoch", "is a stage-0 resume checkpoint", "pass the deploy.pt of a stage-1 run"),
])
def test_a_resume_checkpoint_given_as_the_agent_says_what_it_is_and_what_to_pass(tmp_path, kind, said, instead):
    path = _resume_file(tmp_path / "last.pt", kind)
    with pytest.raises(CheckpointError) as info:
        Agent.load(path)
    message = str(info.value)
    _plain_line(message)
    assert message.startswith(f"{path} {said}") and "not a deploy checkpoint" in message
    assert instead.format(run=tmp_path) in message


def test_a_best_epoch_checkpoint_given_as_the_agent_names_deploy_pt(tmp_path):
    path = tmp_path / "best.pt"
    atomic_save({"kind": "stage1", "epoch": 0, "state": {"model": Agent(seed=0).state_dict()}}, path)
    with pytest.raises(CheckpointError, match=r"is a stage-1 best-epoch checkpoint \(kind 'stage1'\), not a deploy "
                                              r"checkpoint: pass .*deploy\.pt$"):
        load_deploy(path)


def test_peeking_at_a_kind_runs_nothing_the_file_names(tmp_path):
    path = _resume_file(tmp_path / "last.pt")
    assert peek_kind(path) == "stage1-epoch"
    (tmp_path / "junk.pt").write_bytes(b"not a zip")
    assert peek_kind(tmp_path / "junk.pt") is None

    class Boom:
        def __reduce__(self):
            return (pytest.fail, ("the peek ran a callable of the file",))

    torch.save({"kind": "stage1-epoch", "payload": Boom()}, tmp_path / "hostile.pt")
    assert peek_kind(tmp_path / "hostile.pt") == "stage1-epoch"


@pytest.mark.parametrize("damage", ["truncated", "foreign zip"])
def test_a_damaged_stage0_checkpoint_is_one_line_naming_what_to_pass(tmp_path, damage):
    good = tmp_path / "stage0.pt"
    atomic_save({"kind": "stage0", "state": {"x": torch.zeros(4096)}}, good)
    bad = tmp_path / "bad.pt"
    if damage == "truncated":
        bad.write_bytes(good.read_bytes()[: good.stat().st_size * 2 // 3])
    else:
        with zipfile.ZipFile(bad, "w") as archive:
            archive.writestr("hello.txt", "hi")
    with pytest.raises(CheckpointError) as info:
        load_checkpoint(bad, "stage0")
    message = str(info.value)
    _plain_line(message)
    assert message.startswith(f"cannot read checkpoint {bad}: ")
    assert message.endswith("pass the stage0.pt that `swarm-train stage0` wrote (RUN/stage0.pt)")
    assert message != f"cannot read checkpoint {bad}: RuntimeError"


def test_a_resume_checkpoint_given_as_stage0_says_what_it_is(tmp_path):
    path = _resume_file(tmp_path / "last.pt")
    with pytest.raises(CheckpointError, match=r"is a stage-1 resume checkpoint \(kind 'stage1-epoch'\), not a stage0 "
                                              r"checkpoint: pass the stage0\.pt"):
        load_checkpoint(path, "stage0")


def test_torch_error_text_keeps_the_first_sentence_without_escape_codes():
    exc = RuntimeError("Weights only load failed. This file can still be loaded, \x1b[1mdo those steps\x1b[0m.")
    assert torch_error_text(exc) == "RuntimeError: Weights only load failed"
    tagged = RuntimeError("[enforce fail at inline_container.cc:180] . file in archive is not in a subdirectory: a")
    assert torch_error_text(tagged) == "RuntimeError: file in archive is not in a subdirectory: a"
    assert torch_error_text(RuntimeError("")) == "RuntimeError"
    assert len(torch_error_text(ValueError("word " * 100))) < 200
