"""What `swarm-run` flies when flags are left out: the shipped CS-JEPA planner by default, the
file's own controller with ``--agent`` alone, a planner's own world unless ``--world`` is given;
and the shipped models themselves (package data, made by ``swarm-train planner``)."""

from __future__ import annotations

import json
import logging

import pytest

from agents.agent import Agent
from agents.config import AgentConfig
from planner_support import write_planner
from swarm_runtime.config import RunConfig
from swarm_runtime.controllers import PLANNER_CONTROLLERS
from swarm_runtime.planner_models import load_run_planner, planner_path, shipped_planner_path
from swarm_runtime.run_cli import _controller_of_agent, _planner_world
from swarm_runtime.wire_spec import WireSpec


def test_agent_alone_picks_the_files_controller(tmp_path):
    folder = write_planner(tmp_path / "fr", seed=2, method="future-recon")
    assert _controller_of_agent(folder, "cs-jepa") == "future-recon"
    assert _controller_of_agent(folder / "planner.pt", "cs-jepa") == "future-recon"
    Agent(AgentConfig(), seed=0).export(tmp_path / "deploy.pt", {})
    assert _controller_of_agent(tmp_path / "deploy.pt", "cs-jepa") == "nominal"
    (tmp_path / "empty").mkdir()
    assert _controller_of_agent(tmp_path / "empty", "cs-jepa") == "cs-jepa"  # refused later, as a planner folder


def test_a_planner_flies_its_own_world_unless_told():
    cfg, notes = RunConfig(robots=4, controller="cs-jepa", world="v2"), []
    assert _planner_world(cfg, {"world": "v1"}, False, notes).world == "v1"
    assert _planner_world(cfg, {"world": "v1"}, True, notes).world == "v2"
    assert [level for level, _ in notes] == [logging.INFO, logging.WARNING] and "trained in world v1" in notes[1][1]
    assert _planner_world(cfg, {}, False, notes).world == "v2"  # a planner that names none


@pytest.mark.parametrize("method", PLANNER_CONTROLLERS)
def test_the_shipped_planners_load_and_name_how_they_were_made(method):
    path = planner_path(method, None)
    assert path == shipped_planner_path(method) and path.is_file()
    run = load_run_planner(path, WireSpec.default(), method)
    manifest = json.loads((path.parent / "manifest.json").read_text())
    assert manifest["method"] == run.meta["method"] == method
    assert manifest["command"].startswith("swarm-train planner ") and f"--method {method}" in manifest["command"]
    for key in ("seed", "git_commit", "branches_sha256", "deploy_sha256", "world", "planner_sha256"):
        assert manifest[key] not in (None, ""), key
    assert manifest["world"] == run.meta["world"]
