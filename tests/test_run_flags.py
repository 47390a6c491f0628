"""`swarm-run`'s command line without starting a run: every flag's help and default, ``--set`` keys
with the explicit flags as aliases, the graph-aware ``--robots`` bound, ``--record`` (what it
deletes, the replay's refusal), the progress display and the summary's reference figures."""

from __future__ import annotations

import argparse
import io
import json
from dataclasses import replace

import numpy as np
import pytest

from swarm_runtime.config import FaultConfig, RunConfig
from swarm_runtime.run_cli import main as swarm_run_main
from swarm_runtime.run_flags import build_parser, config_from_args


def _config(*argv: str) -> RunConfig:
    return replace(config_from_args(build_parser().parse_args(list(argv))), run_id="")


def test_every_flag_has_help_that_shows_its_default():
    parser = build_parser()
    formatter = parser._get_formatter()
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help and action.help.strip(), action.dest
        shown = formatter._expand_help(action)
        assert "default" in shown, (action.option_strings, shown)


def test_help_estimates_the_size_of_a_full_record(capsys):
    assert swarm_run_main(["--help"]) == 0
    out = " ".join(capsys.readouterr().out.split())
    assert "kB per robot and model step" in out and "MB at the defaults" in out and "{estimate}" not in out
    assert "(alias of --set fault.loss_prob=...; default: the --faults preset's (combined: 0.2))" in out


def test_aliases_and_set_give_the_same_config():
    aliases = _config("--robots", "7", "--steps", "30", "--episodes", "2", "--seed", "3", "--faults", "loss",
                      "--graph", "ring", "--clock", "realtime", "--deadline", "1.5", "--absent", "2", "4",
                      "--loss-prob", "0.3", "--async-updates", "--skip-prob", "0.1", "--record", "summary",
                      "--no-bus-auth", "--agent", "x.pt")
    sets = _config("--set", "robots=7", "--set", "steps=30", "--set", "episodes=2", "--set", "seed=3",
                   "--set", "faults=loss", "--set", "graph=ring", "--set", "clock=realtime",
                   "--set", "step_deadline_s=1.5", "--set", "absent=2,4", "--set", "fault.loss_prob=0.3",
                   "--set", "fault.async_updates=true", "--set", "fault.skip_prob=0.1", "--set", "record=summary",
                   "--set", "bus_auth=false", "--set", "agent=x.pt")
    assert aliases == sets
    assert sets.fault == FaultConfig(loss_prob=0.3, async_updates=True, skip_prob=0.1)
    assert sets.absent == (2, 4) and sets.record == "summary" and sets.bus_auth is False


def test_later_assignments_win_and_the_preset_applies_wherever_it_stands():
    assert _config("--steps", "30", "--set", "steps=40").steps == 40
    assert _config("--set", "steps=40", "--steps", "30").steps == 30
    # --faults after a fault flag still only picks the preset the flag overrides
    assert _config("--delay-steps", "3", "--faults", "clean").fault == FaultConfig(delay_steps=3)


@pytest.mark.parametrize("flags, message", [
    (["--robots", "1"], "--robots 1 must lie in [5, 512] with --graph small_world (the small_world graph needs "
                        "at least 5 robots)"),
    (["--robots", "2", "--graph", "ring"], "the ring graph needs at least 3 robots"),
    (["--robots", "513", "--graph", "mutual_knn"], "--robots 513 must lie in [2, 512] with --graph mutual_knn"),
    (["--set", "colour=red"], "--set: unknown run config key 'colour' (known: robots,"),
    (["--set", "fault.colour=1"], "unknown run config key 'fault.colour'"),
    (["--set", "steps=many"], "--set steps: expected an integer, got 'many'"),
    (["--set", "gui=maybe"], "--set gui: expected true or false"),
    (["--set", "fault.loss_prob=2"], "loss_prob=2.0 must lie in [0, 1]"),
    (["--set", "record=all"], "unknown --record 'all'"),
    (["--record", "all"], "argument --record: invalid choice: 'all'"),
    (["--burst", "--set", "fault.loss_prob=0.3"], "--set fault.loss_prob has no effect with --burst"),
    (["--set", "steps"], "expected KEY=VALUE"),
])
def test_bad_flags_and_keys_are_one_line_errors_before_anything_starts(capsys, tmp_path, flags, message):
    out = tmp_path / "run"
    assert swarm_run_main(["--out", str(out), *flags]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("swarm-run: error:") and message in err[0], err
    assert not out.exists()


def test_each_graph_is_built_at_its_minimum_and_refused_below_it():
    from physics_server.graphs import GRAPHS

    for kind in GRAPHS.values():
        _config("--robots", str(kind.min_robots), "--graph", kind.name)
        if kind.build is not None:
            kind.build(kind.min_robots, np.random.default_rng(0))
            with pytest.raises(ValueError):
                kind.build(kind.min_robots - 1, np.random.default_rng(0))


def _fake_run(run_dir, record: str):
    (run_dir / "episodes").mkdir(parents=True)
    (run_dir / "robots").mkdir()
    cfg = RunConfig(robots=5, faults="clean", steps=2, run_id="trim", record=record)
    names = ["config.json", "summary.json", "router.log", "server.log", "agent.pt", "pids.json", "launch.json",
             "server.json", "predictions.msgpack", "episodes/episode_000.npz", "robots/0.json"]
    for name in names:
        (run_dir / name).write_text("{}")
    (run_dir / "config.json").write_text(json.dumps(cfg.to_dict()))
    return cfg


@pytest.mark.parametrize("record, kept", [
    ("full", {"config.json", "summary.json", "router.log", "server.log", "agent.pt", "pids.json", "launch.json",
              "server.json", "predictions.msgpack", "episodes", "robots"}),
    ("summary", {"config.json", "summary.json", "router.log", "server.log", "agent.pt", "pids.json",
                 "launch.json", "server.json", "episodes", "robots"}),
    ("none", {"config.json", "summary.json", "router.log", "server.log"}),
])
def test_record_modes_keep_what_they_say(tmp_path, record, kept):
    from swarm_runtime.record import trim_record

    run_dir = tmp_path / "run"
    _fake_run(run_dir, record)
    (run_dir / "notes.txt").write_text("a file the run did not write")  # never deleted
    trim_record(run_dir, record)
    assert {p.name for p in run_dir.iterdir()} == kept | {"notes.txt"}


@pytest.mark.parametrize("record", ["summary", "none"])
def test_replay_refuses_a_record_without_predictions_in_one_line(tmp_path, capsys, record):
    from swarm_runtime.replay import main as replay_main

    run_dir = tmp_path / "run"
    _fake_run(run_dir, record)
    (run_dir / "predictions.msgpack").unlink()
    for out in ("plot.png", "run.mcap", "run.gif"):
        assert replay_main([str(run_dir), "--out", str(tmp_path / out)]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and f"was recorded with --record {record}" in err[0], err
        assert "rerun swarm-run with --record full" in err[0]
        assert not (tmp_path / out).exists()


def test_configured_loss_rate_of_bernoulli_and_bursty_loss():
    from swarm_runtime.stats import configured_loss_rate

    assert configured_loss_rate(FaultConfig(loss_prob=0.2)) == pytest.approx(0.2)
    bursty = FaultConfig(burst=True, ge_p_good_bad=0.1, ge_p_bad_good=0.3, ge_loss_good=0.0, ge_loss_bad=0.8)
    assert configured_loss_rate(bursty) == pytest.approx(0.25 * 0.8)  # a quarter of the time in the bad state


def test_prediction_spread_is_the_dispersion_of_predictions_from_anywhere_in_the_episode():
    from swarm_runtime.stats import prediction_dispersion, prediction_spread

    rng = np.random.default_rng(0)
    z = rng.normal(size=(40, 6, 2, 3, 4)).astype(np.float32)  # [T, N, horizons, tokens, token_width]
    mask = np.ones((40, 6), bool)
    # independent draws: robots agree no better than predictions from any step (ratio ~ (N-1)/N)
    assert prediction_dispersion(z, mask) / prediction_spread(z, mask) == pytest.approx(5 / 6, rel=0.1)
    agreeing = np.repeat(z[:, :1], 6, axis=1)  # every robot predicts the same at each step
    assert prediction_dispersion(agreeing, mask) < 1e-12 and prediction_spread(agreeing, mask) > 0.5


class _Stream(io.StringIO):
    def __init__(self, tty: bool, broken: bool = False):
        super().__init__()
        self.tty, self.broken = tty, broken

    def isatty(self) -> bool:
        return self.tty

    def write(self, text: str) -> int:
        if self.broken:
            raise BrokenPipeError(32, "Broken pipe")
        return super().write(text)


def test_progress_on_a_terminal_is_a_tqdm_bar_and_otherwise_occasional_plain_lines(monkeypatch):
    from swarm_runtime import run_progress
    from swarm_runtime.run_progress import RunProgress

    terminal = _Stream(tty=True)
    bar = RunProgress(200, enabled=True, stream=terminal)
    bar.show(50, "episode 1/1  step 50/200  utility +0.500  alive 5/5  speed 2.00x")
    bar.close()
    assert "swarm-run  25%|" in terminal.getvalue() and "step 50/200  utility +0.500" in terminal.getvalue()
    log = _Stream(tty=False)
    plain = RunProgress(200, enabled=True, stream=log)
    plain.show(10, "early")  # less than PLAIN_LINE_EVERY_S after the start: nothing
    monkeypatch.setattr(run_progress, "PLAIN_LINE_EVERY_S", 0.0)
    plain.show(20, "episode 1/1  step 20/200")
    assert log.getvalue() == "[swarm-run] episode 1/1  step 20/200\n"
    silenced = []
    monkeypatch.setattr(run_progress, "silence_stream", silenced.append)
    gone = RunProgress(200, enabled=True, stream=_Stream(tty=True, broken=True))
    gone.show(1, "x")  # the reader has gone: progress turns off, the run goes on
    assert not gone.enabled and len(silenced) == 1
    RunProgress(200, enabled=False, stream=terminal).show(1, "quiet")
