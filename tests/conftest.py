"""Shared pytest fixtures, and the markers that keep the everyday run to the code tests.

``python -m pytest -q`` deselects the ``process`` and ``artefact`` tests (pyproject addopts);
``python -m pytest -q -m "process or artefact"`` runs them, and .ci/run runs both. Naming test files
or node ids on the command line runs them whatever their markers, unless ``-m`` is given too.
Markers are assigned here by file name (or file name::test function), not in the files, so a new
test file is a one-line change here; tests/test_markers.py fails for a file that starts processes
or reads results/ without being listed.
"""
from __future__ import annotations

import signal
from pathlib import Path

import pytest
import torch

# Start OS processes: swarm-run (router, server, robots) and its launcher, CLIs in subprocesses,
# child training steps, benchmarks. Most of the suite's time, and what a busy machine slows most.
PROCESS_FILES = {
    "test_benchmark_smoke.py",  # bench_* scripts in subprocesses
    "test_bus_access.py",  # a run's router with credentials and access control, in a subprocess
    "test_checkpoint_errors_cli.py",  # swarm-run and swarm-train refusing a checkpoint, in subprocesses
    "test_cli_common.py",  # a CLI in a subprocess writing into a closed pipe
    "test_cli_data.py",  # swarm-data in subprocesses (Ctrl-C, progress output)
    "test_data_robustness.py",  # writers hung or killed in subprocesses
    "test_deploy_audit.py",  # the audit script in a subprocess
    "test_experiment_children.py",  # child training steps as processes
    "test_experiment_smoke.py",  # swarm-experiment end to end in a subprocess
    "test_faults_experiment.py",  # swarm-experiment faults: real swarm-runs, resumed
    "test_live_view_run.py",  # swarm-run --view --view-save
    "test_package_arrows.py",  # every module of each package imported in a fresh interpreter
    "test_parallel_steps.py",  # child steps run, interrupted and killed
    "test_planner_parity.py",  # swarm-run with planning robots, compared with the batched planner
    "test_replay_live_run.py",  # swarm-run, then its record replayed (ffmpeg for the .mp4)
    "test_run_summary.py",  # swarm-run
    "test_run_summary_live.py",  # tiny swarm-runs: the printed summary, --record, the default folder
    "test_runtime_forged.py",  # a hostile client against a live swarm-run, next to a clean run
    "test_runtime_abnormal_end.py",  # swarm-run with its router or server killed mid-run
    "test_runtime_hostile.py",  # swarm-run and its launcher under hostile conditions
    "test_runtime_parity.py",  # swarm-run, compared with the in-process unroll
    "test_runtime_reliability.py",  # swarm-run with killed robots, server or router
    "test_train_cli_robustness.py",  # swarm-train in subprocesses
    "test_train_resume.py",  # swarm-train killed and resumed in subprocesses
}
# Match tests/test_markers.py's process patterns yet stay in the everyday run: file -> why.
PROCESS_EXEMPT = {
    "test_docs_hygiene.py": "one `git ls-files`, well under a second",
    "test_runtime_support.py": "helpers of the swarm-run tests, no tests of its own",
    "test_wire_spec.py": "calls swarm-run's main only with arguments it refuses before it starts anything",
    "test_run_flags.py": "calls swarm-run's main only with --help and arguments it refuses before it starts anything",
    "test_run_controller_choice.py": "calls run_cli helpers in-process on files it writes; starts nothing",
}
# Check committed files under results/ (runs, evaluations, the replication data manifest): file,
# or file::test function where the rest of the file tests code.
ARTEFACT_TESTS = {
    "test_committed_value.py",
    "test_committed_faults.py",
    "test_committed_evaluations.py",
    "test_committed_runs.py",
    "test_eval_compare.py",  # compares the committed evaluations (and checks a committed comparison)
    "test_replication_provenance.py",  # regenerates the paper dataset (~10 s) against the committed manifest
    "test_committed_v2_cohort.py",  # regenerates world v2's paper dataset (~5 s); the committed v2 cohort
    "test_agent_load_hardening.py::test_a_committed_deploy_checkpoint_still_loads_bitwise",
    "test_eval_reports.py::test_runs_trained_off_the_paper_preset_are_named_in_the_protocol_line",
    "test_eval_run_provenance.py::test_the_committed_replication_runs_still_read",
    "test_stage0_schedule.py::test_the_committed_stage0_is_the_paper_v1_schedule",
    "test_worlds.py::test_the_committed_v1_cohort_continues_under_the_paper_v1_experiment_preset",
}
# Mention results/ without reading committed results: file -> why.
ARTEFACT_EXEMPT = {
    "test_docs_hygiene.py": "skips results/*.json when it reads the tracked text files",
}


def pytest_configure(config):
    # Test files or node ids named on the command line run in full: the addopts' -m must not
    # silently deselect the very tests asked for. An explicit -m still applies.
    args = config.invocation_params.args
    named = [a for a in config.args if Path(a.split("::")[0]).is_file()]
    if named and len(named) == len(config.args) and not any(a == "-m" or a.startswith("-m") for a in args):
        config.option.markexpr = ""


@pytest.hookimpl(tryfirst=True)  # before the -m deselection, which must see these markers
def pytest_collection_modifyitems(config, items):
    for item in items:
        name = item.path.name
        if name in PROCESS_FILES:
            item.add_marker(pytest.mark.process)
        function = getattr(item, "originalname", item.name)
        if name in ARTEFACT_TESTS or f"{name}::{function}" in ARTEFACT_TESTS:
            item.add_marker(pytest.mark.artefact)


@pytest.fixture(scope="session", autouse=True)
def sigint_as_from_a_terminal():
    """Tests send SIGINT as a terminal's Ctrl-C would. A test run started in the background by a
    non-interactive shell (``cmd &``) inherits SIGINT ignored, and so would every process it
    starts: give this process, and through exec its children, Python's usual handler instead."""
    if signal.getsignal(signal.SIGINT) is signal.SIG_IGN:
        signal.signal(signal.SIGINT, signal.default_int_handler)
    yield


@pytest.fixture
def single_thread():
    """One torch thread for the test: many tiny ops (B = N = 1 steps, per-frame unrolls) only pay
    synchronisation overhead for intra-op threads; the previous count is restored afterwards."""
    previous = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(previous)


SMOKE_TINY = dict(max_train_episodes=4, max_selection_episodes=2, batch_size=32)
"""A few episodes per split and small batches: seconds-long smoke training runs."""


@pytest.fixture(scope="session")
def smoke_data_dir(tmp_path_factory):
    """The smoke dataset, written once per test session; tests only read it."""
    from training.data import smoke
    from training.data.writer import write_dataset

    out = tmp_path_factory.mktemp("smoke_data") / "ds"
    write_dataset(smoke(), out, progress=False)
    return out


@pytest.fixture(scope="session")
def smoke_stage0(smoke_data_dir, tmp_path_factory):
    """(config, dataset, result) of one 1-epoch smoke stage-0 run on ``smoke_data_dir``, once per session."""
    from training.config import preset
    from training.data import open_dataset
    from training.stage0 import train_stage0

    cfg = preset("smoke", "stage0").replace(epochs=1, **SMOKE_TINY)
    dataset = open_dataset(smoke_data_dir)
    return cfg, dataset, train_stage0(cfg, dataset, tmp_path_factory.mktemp("smoke_s0") / "s0", progress=False)
