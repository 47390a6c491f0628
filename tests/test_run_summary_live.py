"""A tiny real `swarm-run`: every line of the printed summary names its figures with their unit
and meaning, and points to the document that defines them; ``--record`` keeps what it says and
the default run folder is ``runs/swarm/<run id>``."""

from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
TINY = ["--robots", "5", "--steps", "20", "--faults", "loss", "-q"]


def _swarm_run(cwd: Path, *flags: str) -> subprocess.CompletedProcess:
    proc = subprocess.run([sys.executable, "-m", "swarm_runtime.run_cli", *TINY, *flags], cwd=cwd,
                          capture_output=True, text=True, timeout=180)
    assert proc.returncode == 0, proc.stderr[-3000:]
    return proc


@pytest.fixture(scope="module")
def summary_run(tmp_path_factory):
    """One run with --record summary into --out: (stdout lines, run folder)."""
    out = tmp_path_factory.mktemp("live") / "run"
    proc = _swarm_run(REPO, "--out", str(out), "--record", "summary")
    return proc.stdout.strip().splitlines(), out


PLAN_PARTS = ["plan decisions", "all-receiver agreement", "replanning steps",
                  "(every active robot chose the same plan)", "pairwise disagreement",
                  "(share of active robot pairs choosing different plans, mean over those steps)"]
"""The decision-agreement figures of the default controller (the shipped CS-JEPA planner)."""
# Each line of the summary: what it starts with -> the units and meanings it must state.
EXPECTED = {
    "run ": ["5 robots", "faults=loss", "1 episode(s) completed"],
    "  episode 0 (21 frames, 2.0 s): utility mean": ["over the frames", "final", "(at most 1)",
                                                    "task score mean", "(0-1)", "connectivity mean",
                                                    "share of robots in the largest group", "collisions mean",
                                                    "share of robots in contact", "frames with any"],
    "  episode 0 predictions of Z(t+4): dispersion": ["mean squared distance to the step's centroid, per element",
                                                      "of the episode's prediction spread",
                                                      "0: the robots agree at every step"],
    "  episode 0 plans: ": PLAN_PARTS,
    "  memory messages: sent": ["one per robot and model step", "counted per edge",
                                "one memory sent reaches each robot listening to its sender", "per message sent",
                                "dropped", "by the fault model = loss", "% of received", "(configured 20.0 %)",
                                "delivered", "late", "rejected"],
    "  predictions recorded": ["published", "one per robot and model step"],
    "  plans over every episode: ": PLAN_PARTS,
    "  memory latency (sent to received) p50": [" ms, p99 ", " ms;", "B per memory message"],
    "  lockstep speed": ["x real time (simulated / wall time)", "wait timeouts"],
    "  every figure is defined in docs/runtime.md": ['("Summary")'],
    "run record: ": ["(--record summary)"],
}


def test_every_summary_line_names_its_unit_and_meaning(summary_run):
    lines, out = summary_run
    assert len(lines) == len(EXPECTED), lines
    for line, (start, parts) in zip(lines, EXPECTED.items()):
        assert line.startswith(start), (start, line)
        for part in parts:
            assert part in line, (part, line)
    summary = json.loads((out / "summary.json").read_text())
    ep = summary["episodes"][0]
    assert f"utility mean {ep['utility']:+.3f} over the frames, final {ep['utility_final']:+.3f}" in lines[1]
    m = summary["messages"]
    assert m["loss_rate"] == pytest.approx(m["dropped"] / m["received"]) and m["loss_rate_configured"] == 0.2
    assert f"received {m['received']} (counted per edge" in lines[4] and m["received"] > m["sent"]
    measured = float(re.search(r"loss ([0-9.]+) % of received", lines[4]).group(1))
    assert measured == pytest.approx(100 * m["loss_rate"], abs=0.06)
    assert 0 <= ep["prediction_relative_dispersion"] <= 1.5
    assert (REPO / "docs" / "runtime.md").read_text().count("## Summary") == 1


def test_record_summary_keeps_the_record_but_the_predictions(summary_run):
    _, out = summary_run
    assert not (out / "predictions.msgpack").exists()
    assert (out / "episodes" / "episode_000.npz").exists() and (out / "robots").is_dir()
    assert json.loads((out / "summary.json").read_text())["predictions"]["recorded"] > 0  # counted before deletion


def test_record_none_in_the_default_folder_keeps_only_the_summary_and_the_config(tmp_path):
    proc = _swarm_run(tmp_path, "--record", "none")
    runs = list((tmp_path / "runs" / "swarm").iterdir())
    assert len(runs) == 1 and proc.stdout.strip().splitlines()[-1] == f"run record: {Path('runs/swarm') / runs[0].name} (--record none)"
    assert sorted(p.name for p in runs[0].iterdir()) == ["config.json", "router.log", "server.log", "summary.json"]
    assert json.loads((runs[0] / "config.json").read_text())["run_id"] == runs[0].name
