"""The resumable training run every stage shares: run-folder guard, resume, epoch loop, checkpoints.

A stage is a subclass of :class:`ResumableTrainer` that supplies only what differs between stages;
:meth:`ResumableTrainer.run` owns the rest, in this order:

1. guard ``--out`` (``guard_run_outputs``): refuse a folder holding another run's files;
2. read ``RUN/<files.resume>`` if present, refuse another dataset or config, restore the
   model-selection state (``keeps_best``), and stop at once when the run is already finished
   (its last epoch saved and ``files.deployed`` written);
3. :meth:`~ResumableTrainer.check_inputs`, the split-window check, vector-math warm-up, global RNG
   seeding, then :meth:`~ResumableTrainer.build` (model + optimiser) and, on resume, their states
   and the RNG states from the resume file;
4. write ``RUN/<files.config>`` (:meth:`~ResumableTrainer.config_record`) and ``RUN/<files.log>``;
5. :meth:`~ResumableTrainer.build_windows`, then per epoch inside
   :meth:`~ResumableTrainer.epoch_loop_context`: inside
   :meth:`~ResumableTrainer.training_pass_context`, :meth:`~ResumableTrainer.begin_epoch` and one
   pass of :meth:`~ResumableTrainer.train_step` over the seeded batches (progress bar, the
   ``SWARM_TRAIN_KILL_AT`` test hook); then :meth:`~ResumableTrainer.selection_pass`, one log record
   (``epoch``, :meth:`~ResumableTrainer.epoch_record`, ``windows``, ``threads``, ``seconds``),
   :meth:`~ResumableTrainer.save_best` when the selection loss is a new best (``keeps_best``),
   the resume file, the log; the loop ends early once :meth:`~ResumableTrainer.stopped_early`;
6. :meth:`~ResumableTrainer.export` the deployed file; :class:`RunOutcome` goes back to the stage,
   which words its summary.

A later stage (e.g. a planner) plugs in the same way: set ``files``, ``resume_kind``,
``keeps_best`` and ``progress_label``, implement the abstract hooks (``identity``,
``run_identity``, ``build``, ``config_record``, ``build_windows``, ``train_step``,
``selection_pass``, ``epoch_record``, ``export``) and override the optional ones it needs
(``check_inputs``, ``epoch_loop_context``, ``training_pass_context``, ``begin_epoch``,
``save_best``, ``stopped_early``, ``later_fields``).
Its config needs ``epochs``, ``seed``, ``batch_size``, ``context``, ``horizons``,
``max_train_episodes`` and ``max_selection_episodes``.
"""

from __future__ import annotations

import contextlib
import json
import time
from abc import ABC, abstractmethod
from dataclasses import dataclass
from pathlib import Path
from typing import Any, ClassVar, ContextManager, Iterator

import numpy as np
import torch
from torch import nn

from swarm_common.atomic import atomic_write_text
from training.checkpointing import (
    CheckpointError,
    atomic_save,
    capture_rng_state,
    check_finite_loss,
    check_resume_compatible,
    guard_run_outputs,
    kill_point,
    load_resume_state,
    prepare_run_dir,
    restore_training_state,
    seed_global_rngs,
    train_pass,
    warn_on_thread_change,
    write_log,
)
from training.config import ConfigError
from training.selection import SelectionState
from training.vector_math import warm_up_vector_math
from training.windows import WindowSet, split_episodes, window_end_frames


@dataclass(frozen=True)
class RunFiles:
    """File names of one stage's run folder."""

    resume: str  # resume state after every completed epoch
    log: str  # one JSON record per completed epoch
    config: str  # resolved config + identities
    deployed: str  # what the finished run delivers; with the last epoch saved, the run is done
    outputs: tuple[str, ...]  # every file the guard protects besides ``resume``


@dataclass
class RunOutcome:
    """What :meth:`ResumableTrainer.run` did (the stage turns it into its result and summary)."""

    run_dir: Path
    already_finished: bool  # nothing was trained: the run was complete
    start_epoch: int  # first epoch trained here (> 0: resumed)
    epochs_run: int
    records: list[dict[str, Any]]  # the log, every completed epoch
    selection: SelectionState | None  # the selected epoch (``keeps_best`` stages)
    started: float  # ``time.perf_counter()`` when the windows began to be built
    windows_seconds: float  # building the train and selection windows


class ResumableTrainer(ABC):
    """One stage's training run into ``out_dir``; see the module docstring for the hooks' order."""

    files: ClassVar[RunFiles]
    resume_kind: ClassVar[str]  # ``kind`` of the resume file, e.g. "stage1-epoch"
    keeps_best: ClassVar[bool] = False  # track the lowest selection loss and call ``save_best``
    later_fields: ClassVar[dict[str, Any]] = {}  # config fields added later -> the value older runs had

    def __init__(self, cfg: Any, dataset: Any, out_dir: str | Path, *, progress: bool = True) -> None:
        self.cfg, self.dataset, self.progress = cfg, dataset, progress
        self.run_dir = Path(out_dir)
        self.manifest_sha256: str = dataset.manifest_sha256
        self.model: nn.Module | None = None  # from ``build``
        self.optimizer: torch.optim.Optimizer | None = None
        self.train_windows: WindowSet | None = None  # from ``build_windows``
        self.select_windows: WindowSet | None = None

    def path(self, name: str) -> Path:
        return self.run_dir / name

    # ---- hooks every stage supplies -------------------------------------------------------------
    @abstractmethod
    def identity(self) -> dict[str, Any]:
        """What must match to resume (saved as the resume file's ``config``)."""

    @abstractmethod
    def run_identity(self) -> dict[str, Any]:
        """Keys of ``files.config`` that name this run (the guard compares them)."""

    @abstractmethod
    def build(self) -> tuple[nn.Module, torch.optim.Optimizer]:
        """Model and optimiser, built after the global RNGs are seeded (resume then loads them)."""

    @abstractmethod
    def config_record(self) -> dict[str, Any]:
        """Contents of ``files.config`` (called after ``build``)."""

    @abstractmethod
    def build_windows(self) -> tuple[WindowSet, WindowSet]:
        """The train and model-selection window sets."""

    @abstractmethod
    def train_step(self, epoch: int, index: int, n_robots: int, ids: np.ndarray) -> dict[str, float]:
        """One optimiser step on the batch ``ids`` (``n_robots`` robots each) of ``self.train_windows``,
        batch ``index`` of ``epoch``; its loss components, ``total`` among them."""

    @abstractmethod
    def selection_pass(self) -> dict[str, float]:
        """Loss components on ``self.select_windows`` (``total`` decides; the model is in eval mode)."""

    @abstractmethod
    def epoch_record(self, epoch: int, train_means: dict[str, float],
                     selection: dict[str, float]) -> dict[str, Any]:
        """The log record's stage fields (between ``epoch`` and ``windows``); ``train_means`` are
        the window-weighted epoch means of ``train_step``'s components. Must hold ``selection_loss``
        when ``keeps_best``."""

    @abstractmethod
    def export(self, records: list[dict[str, Any]], selection: SelectionState | None) -> None:
        """Write ``files.deployed`` after the last epoch."""

    # ---- optional hooks ---------------------------------------------------------------------------
    progress_label: str = "train"  # progress bar: "<label> epoch E/N"

    def check_inputs(self) -> None:
        """Refusals that need more than the resume decision (before the split-window check)."""

    def epoch_loop_context(self) -> ContextManager[Any]:
        """Held around the whole epoch loop (e.g. worker threads)."""
        return contextlib.nullcontext()

    def training_pass_context(self) -> ContextManager[Any]:
        """Held around each epoch's training pass only, not the selection pass."""
        return contextlib.nullcontext()

    def begin_epoch(self, epoch: int) -> None:
        """Per-epoch schedule settings, before the training pass."""

    def save_best(self, epoch: int, record: dict[str, Any]) -> None:
        """Save the new selected epoch (``keeps_best`` stages)."""

    def stopped_early(self, records: list[dict[str, Any]]) -> bool:
        """True when the completed epochs ``records`` end the run before ``epochs`` (early stopping);
        a function of the log alone, so a resumed run decides as an uninterrupted one."""
        return False

    # ---- the run ----------------------------------------------------------------------------------
    def run(self) -> RunOutcome:
        """Train, resume, or confirm finished; see the module docstring."""
        cfg, resume_path = self.cfg, self.path(self.files.resume)
        guard_run_outputs(self.run_dir, self.files.outputs, self.files.resume, self.files.config,
                          self.run_identity())
        resume = load_resume_state(resume_path, self.resume_kind) if resume_path.exists() else None
        selection = SelectionState() if self.keeps_best else None
        if resume is not None:
            check_resume_compatible(self._with_later_fields(resume), self.identity(), self.manifest_sha256,
                                    resume_path)
            if self.keeps_best:
                selection = self._saved_selection(resume, resume_path)
            done = resume["epoch"] + 1 >= cfg.epochs or self.stopped_early(list(resume["log"]))
            if done and self.path(self.files.deployed).is_file():
                return RunOutcome(self.run_dir, True, len(resume["log"]), 0, list(resume["log"]), selection, 0.0, 0.0)

        self.check_inputs()
        check_split_windows(self.dataset, cfg)
        warm_up_vector_math()  # before any multi-threaded op: bitwise-repeatable runs
        seed_global_rngs(cfg.seed)
        self.model, self.optimizer = self.build()
        records: list[dict[str, Any]] = []
        start_epoch = 0
        if resume is not None:
            restore_training_state(self.model, self.optimizer, resume, resume_path)
            records, start_epoch = list(resume["log"]), int(resume["epoch"]) + 1
            warn_on_thread_change(resume, resume_path)
        prepare_run_dir(self.run_dir)
        atomic_write_text(self.path(self.files.config), json.dumps(self.config_record(), indent=2) + "\n",
                          sync_folder=True)
        write_log(self.path(self.files.log), records)

        started = time.perf_counter()
        self.train_windows, self.select_windows = self.build_windows()
        windows_seconds = time.perf_counter() - started
        kill_at = kill_point()
        with self.epoch_loop_context():
            for epoch in range(start_epoch, cfg.epochs):
                if self.stopped_early(records):
                    break
                records.append(self._run_epoch(epoch, kill_at))
                if selection is not None and selection.update(epoch, records[-1]["selection_loss"]):
                    self.save_best(epoch, records[-1])
                self._save_resume_state(epoch, records, selection)
                write_log(self.path(self.files.log), records)
        self.export(records, selection)
        return RunOutcome(self.run_dir, False, start_epoch, len(records) - start_epoch, records, selection,
                          started, windows_seconds)

    def _run_epoch(self, epoch: int, kill_at: tuple[int, int] | None) -> dict[str, Any]:
        """Train one epoch, score the selection split; the epoch's log record."""
        cfg, train, started = self.cfg, self.train_windows, time.perf_counter()
        with self.training_pass_context():
            self.begin_epoch(epoch)
            self.model.train()
            sums = train_pass(train.batches(cfg.batch_size, cfg.seed, epoch),
                              lambda index, n_robots, ids: self.train_step(epoch, index, n_robots, ids),
                              epoch=epoch, kill_at=kill_at, progress=self.progress,
                              description=f"{self.progress_label} epoch {epoch + 1}/{cfg.epochs}")
        self.model.eval()
        selection = self.selection_pass()
        check_finite_loss(selection["total"], epoch, "model-selection loss")
        train_means = {name: value / train.n_windows for name, value in sums.items()}
        return {"epoch": epoch, **self.epoch_record(epoch, train_means, selection), "windows": train.n_windows,
                "threads": torch.get_num_threads(),  # float32 reductions, hence bitwise results, depend on it
                "seconds": round(time.perf_counter() - started, 3)}

    def _save_resume_state(self, epoch: int, records: list[dict[str, Any]],
                           selection: SelectionState | None) -> None:
        atomic_save({"kind": self.resume_kind, "config": self.identity(),
                     "dataset_manifest_sha256": self.manifest_sha256, "epoch": epoch,
                     "state": {"model": self.model.state_dict(), "optimizer": self.optimizer.state_dict()},
                     **({"selection": selection.to_dict()} if selection is not None else {}),
                     "log": records, "rng": capture_rng_state(), "threads": torch.get_num_threads()},
                    self.path(self.files.resume))

    def _with_later_fields(self, resume: dict[str, Any]) -> dict[str, Any]:
        """``resume`` whose saved identity lacks a later field reads as that field's old value, so a
        run from before the field existed resumes (or is confirmed finished) as before."""
        saved = resume.get("config")
        if not self.later_fields or not isinstance(saved, dict):
            return resume
        return {**resume, "config": {**self.later_fields, **saved}}

    def _saved_selection(self, resume: dict[str, Any], path: Path) -> SelectionState:
        try:
            return SelectionState.from_dict(resume["selection"])
        except (KeyError, TypeError, ValueError):
            raise CheckpointError(f"{path} is a damaged {self.resume_kind} checkpoint (no selection state); "
                                  f"use a new --out") from None


def check_split_windows(dataset: Any, cfg: Any) -> None:
    """Refuse up front a dataset / config that leaves ``train`` or ``model_selection`` without windows.

    Both splits must exist (DatasetError otherwise) and hold at least one window of
    ``cfg.context`` frames + ``max(cfg.horizons)``; zero windows would only fail after the run
    folder is written. Cheap: episodes are memory-mapped, nothing is computed."""
    horizon = max(cfg.horizons)
    for name, limit in (("train", cfg.max_train_episodes), ("model_selection", cfg.max_selection_episodes)):
        frames = [episode.n_steps for episode in split_episodes(dataset.split(name), limit)]
        if not frames:
            raise ConfigError(f"split {name} of {dataset.root} has no episodes; nothing to train on")
        if sum(len(window_end_frames(t, cfg.context, horizon)) for t in frames) == 0:
            raise ConfigError(
                f"no {name} windows: context {cfg.context} + horizon {horizon} needs episodes of at least "
                f"{cfg.context + horizon} frames, but the {name} episodes of {dataset.root} have {max(frames)}"
            )


__all__ = ["ResumableTrainer", "RunFiles", "RunOutcome", "check_split_windows"]
