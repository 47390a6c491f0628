"""What the four training-side commands share: every flag has help and shows its default, one
``--set KEY=VALUE`` style whose explicit flags are aliases (same dataset bytes either way),
``-v`` / ``-q`` through the logging module."""

from __future__ import annotations

import argparse
import logging

import pytest

from swarm_common.cli import OneLineParser, UsageError, add_alias, add_set_option, command_logging
from training import cli_data, cli_eval, cli_experiment, cli_train

COMMANDS = {"swarm-data": cli_data, "swarm-train": cli_train, "swarm-eval": cli_eval,
            "swarm-experiment": cli_experiment}


def _parsers(parser: argparse.ArgumentParser, path: tuple[str, ...] = ()):
    """``(argv prefix, parser)`` of ``parser`` and of every subcommand under it."""
    yield path, parser
    for action in parser._actions:
        if isinstance(action, argparse._SubParsersAction):
            for name, sub in action.choices.items():
                yield from _parsers(sub, (*path, name))


ALL_PARSERS = [(name, path, parser) for name, module in COMMANDS.items()
               for path, parser in _parsers(module.build_parser())]


@pytest.mark.parametrize("name, path, parser", ALL_PARSERS, ids=[" ".join((n, *p)) for n, p, _ in ALL_PARSERS])
def test_every_flag_has_help_that_shows_its_default(name, path, parser):
    formatter = parser._get_formatter()
    for action in parser._actions:
        if isinstance(action, argparse._HelpAction):
            continue
        assert action.help and action.help.strip(), f"{name} {' '.join(path)}: {action.dest} has no help"
        if action.option_strings:
            shown = formatter._expand_help(action) if action.help else ""
            assert "default" in shown or "(required)" in shown, f"{name} {' '.join(path)} {action.option_strings}: {shown}"


@pytest.mark.parametrize("name, path, parser", ALL_PARSERS, ids=[" ".join((n, *p)) for n, p, _ in ALL_PARSERS])
def test_help_exits_0(name, path, parser, capsys):
    try:
        code = COMMANDS[name].main([*path, "--help"])
    except SystemExit as exc:  # run_cli lets argparse's exit after --help through
        code = exc.code or 0
    assert code == 0
    out = capsys.readouterr().out
    assert out.startswith("usage: ")
    if any(a.option_strings and not isinstance(a, argparse._HelpAction) for a in parser._actions):
        assert "default" in out


SMALL = ["--preset", "smoke", "--no-progress", "--dry-run"]


def _manifest(tmp_path, name, *args) -> bytes:
    out = tmp_path / name
    assert cli_data.main(["--preset", "smoke", "--no-progress", "--out", str(out), *args]) == 0
    return (out / "manifest.json").read_bytes()


def test_aliases_and_set_write_the_same_dataset(tmp_path, capsys):
    aliases = ["--splits", "ring", "--ring-episodes", "3", "--ring-sizes", "6", "--ring-graph", "small_world",
               "--seed", "4", "--steps", "24", "--noise", "0.03", "--tasks", "flocking,coverage,formation",
               "--pointmass", "kick_episode_prob=0"]
    sets = ["--set", "splits=ring", "--set", "split.ring.episodes=3", "--set", "split.ring.sizes=6",
            "--set", "split.ring.graph=small_world", "--set", "seed=4", "--set", "steps=24",
            "--set", "process_noise=0.03", "--set", "tasks=flocking,coverage,formation",
            "--set", "pointmass.kick_episode_prob=0"]
    assert _manifest(tmp_path, "aliases", *aliases) == _manifest(tmp_path, "sets", *sets)


def test_set_and_aliases_apply_in_command_line_order(capsys):
    args = cli_data.build_parser().parse_args(["--steps", "30", "--set", "steps=40", "--ring-episodes", "3",
                                               "--set", "split.ring.episodes=12"])
    cfg = cli_data.config_from_args(args)
    assert cfg.steps == 40 and cfg.split("ring").episodes == 12
    args = cli_data.build_parser().parse_args(["--set", "steps=40", "--steps", "30"])
    assert cli_data.config_from_args(args).steps == 30


@pytest.mark.parametrize("args, fragment", [
    (["--set", "warp=9"], "unknown data config key 'warp' (known: seed, world, tasks, steps, process_noise, splits, "
                          "split.NAME.episodes"),
    (["--set", "split.test.graph=ring"], "--set split.test.graph: unknown split 'test' (known: train,"),
    (["--set", "split.ring.colour=red"], "unknown data config key 'split.ring.colour'"),
    (["--set", "steps=many"], "--set steps: expected an integer, got 'many'"),
    (["--set", "split.ring.sizes=6,x"], "--set split.ring.sizes: expected comma-separated integers"),
    (["--set", "splits=train,test"], "--set splits: unknown split(s) test"),
    (["--set", "steps"], "argument --set: expected KEY=VALUE, got 'steps'"),
    (["--set", "pointmass.warp=9"], "unknown PointMassConfig key(s): warp ("),
])
def test_bad_set_keys_and_values_are_one_line_exit_2(capsys, args, fragment):
    assert cli_data.main([*SMALL, *args]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert captured.out == "" and len(lines) == 1 and lines[0].startswith("swarm-data: error:"), lines
    assert fragment in lines[0], lines


def test_quiet_shows_only_errors_and_verbose_shows_the_resolved_config(tmp_path, capsys):
    out = tmp_path / "ds"
    base = ["--preset", "smoke", "--out", str(out), "--splits", "ring", "--ring-episodes", "3", "--ring-sizes", "6"]
    assert cli_data.main([*base, "-q"]) == 0  # -q also hides the progress bar
    captured = capsys.readouterr()
    assert captured.err == "" and captured.out.startswith("wrote 3 episodes")
    assert cli_data.main([*base, "-q", "--force", "--set", "steps=5"]) == 2
    assert capsys.readouterr().err.startswith("swarm-data: error: steps must be an integer >= 20")
    assert cli_data.main([*SMALL, "-v"]) == 0
    err = capsys.readouterr().err
    assert '[swarm-data] resolved data config (--preset smoke + overrides): {"seed": 0' in err
    assert cli_data.main([*SMALL, "-v", "-q"]) == 2
    assert "not allowed with argument" in capsys.readouterr().err


def test_train_verbose_prints_debug_lines_and_quiet_only_the_error(tmp_path, capsys):
    argv = ["stage0", "--preset", "smoke", "--data", str(tmp_path / "missing"), "--out", str(tmp_path / "run"),
            "--set", "epochs=2"]
    assert cli_train.main([*argv, "-v"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert lines[0].startswith('[swarm-train] resolved stage0 config (--preset smoke + flags + --set): {"seed": 0, '
                               '"epochs": 2')
    assert lines[1].startswith("[swarm-train] dataset ") and lines[-1].startswith("swarm-train: error: ")
    assert cli_train.main([*argv, "-q"]) == 2
    lines = capsys.readouterr().err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("swarm-train: error: ")


def test_experiment_set_addresses_a_stage(tmp_path, capsys):
    parse = cli_experiment.build_parser().parse_args
    args = parse(["label-efficiency", "--seeds", "1", "--out", "x", "--set", "stage1.epochs=3",
                  "--stage0-set", "epochs=1", "--stage1-set", "lr=1e-3"])
    assert cli_experiment.stage_overrides(args) == {"stage0": ["epochs=1"], "stage1": ["epochs=3", "lr=1e-3"]}
    code = cli_experiment.main(["label-efficiency", "--seeds", "1", "--out", str(tmp_path / "x"),
                                "--set", "epochs=3"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "expected stage0.KEY=VALUE or stage1.KEY=VALUE" in err[0], err
    assert not (tmp_path / "x").exists()


def test_shared_parser_pieces():
    parser = OneLineParser(prog="tool")
    add_set_option(parser)
    add_alias(parser, "--n", key="count", type=int, help="how many")
    parser.add_argument("--flag", action="store_true", help="a switch")
    args = parser.parse_args(["--set", "a.b = 1", "--n", "3"])
    assert [(a.key, a.value, a.flag, a.raw) for a in args.overrides] == [("a.b", "1", "--set", True),
                                                                       ("count", 3, "--n", False)]
    assert parser.parse_args([]).overrides == []
    text = " ".join(parser.format_help().split())
    assert "how many (alias of --set count=...; default: the preset's)" in text
    assert "a switch (default: off)" in text and "(default: none)" in text
    with pytest.raises(UsageError, match=r"^tool: error: argument --n: invalid int value: 'x'$"):
        parser.parse_args(["--n", "x"])


def test_command_logging_formats_and_restores(capsys):
    logger = logging.getLogger("training.some_module")
    before = logging.getLogger("training").handlers[:]
    with command_logging("outer", logging.INFO, ("training",)):
        logger.info("step 1")
        with command_logging("inner", logging.DEBUG, ("training",)):
            logger.debug("detail")
            logger.warning("odd")
        logger.debug("hidden")
        logger.info("step 2")
    assert logging.getLogger("training").handlers == before
    assert capsys.readouterr().err.splitlines() == ["[outer] step 1", "[inner] detail", "inner: warning: odd",
                                                    "[outer] step 2"]


def test_a_run_made_with_another_preset_gets_a_preset_hint(tmp_path):
    import json

    from training.config import config_to_dict, preset

    run = tmp_path / "run"
    run.mkdir()
    made = preset("smoke", "stage1").replace(seed=3, method="cs-jepa", epochs=2)
    (run / "config.json").write_text(json.dumps({"config": config_to_dict(made)}))
    args = cli_train.build_parser().parse_args(["stage1", "--data", "d", "--stage0", "s.pt", "--method", "cs-jepa",
                                                "--seed", "3", "--out", str(run), "--set", "epochs=2"])
    assert cli_train._preset_hint(args, "stage1") == " (it was made with --preset smoke: rerun with --preset smoke)"
    args.overrides = []  # other overrides than the run's: no preset explains it
    assert cli_train._preset_hint(args, "stage1") == ""
