"""Parity: lockstep, clean faults, N = 4 — the robots' per-process predictions equal the batched
unroll (agents.unroll.unroll_sequence + predict_collective) of the recorded episode."""

from __future__ import annotations

import json

import numpy as np
import torch

from agents.agent import Agent
from agents.unroll import unroll_sequence
from physics_server.observation import build_observation
from swarm_runtime.record import load_record
from test_runtime_support import swarm  # noqa: F401  (fixture)


def test_robot_processes_match_batched_unroll(swarm):
    run = swarm("parity", "--robots", "4", "--graph", "ring", "--faults", "clean", "--steps", "25",
                "--seed", "5")
    rc, out, err = run.finish()
    assert rc == 0, out + err[-3000:]
    rec = load_record(run.out)
    assert rec.predicted.all()  # every robot predicted at every step
    # one bus round trip per model step: one state per step (+ the pre-episode round), 4 ticks each
    server = json.loads((run.out / "server.json").read_text())
    assert server["ticks"] == 4 * 25 and server["expected_commands"] == 4 * 25
    for i in range(4):
        assert json.loads((run.out / "robots" / f"{i}.json").read_text())["states"] == 25 + 1
    ep = rec.episodes[0]
    steps = rec.config.steps
    # the observations the robots stepped are the recorded episode's frames 0..T-1
    obs_rec = build_observation(ep["positions"][:steps], ep["velocities"][:steps], ep["task_vectors"][:steps],
                                ep["active"][:steps])  # [T, N, 10]
    np.testing.assert_allclose(rec.pred_obs[0], obs_rec, atol=1e-6)
    np.testing.assert_array_equal(rec.pred_adjacency[0], ep["adjacency"][:steps])
    assert rec.pred_adjacency[0].any()
    assert not rec.pred_used[0, 0].any()  # no memories exist before the first step
    np.testing.assert_array_equal(rec.pred_used[0, 1:], rec.pred_adjacency[0, 1:])  # clean: all arrived
    agent = Agent.load(run.out / "agent.pt")
    with torch.no_grad():
        obs = torch.from_numpy(obs_rec).unsqueeze(0)  # [1, T, N, 10]
        adj = torch.from_numpy(ep["adjacency"][:steps]).unsqueeze(0)  # [1, T, N, N]
        h = unroll_sequence(agent, obs, adj)  # [1, T, N, 64]
        z = agent.predict_collective(h[0])  # [T, N, 2, 17, 65]
    np.testing.assert_allclose(rec.pred_h[0], h[0].numpy(), atol=1e-5, rtol=0)
    diff = np.abs(rec.z_hat[0] - z.numpy()).max()
    assert diff <= 1e-5, diff
