"""`swarm-run` with the agent's arithmetic replaced by nothing: the speed bound of the runtime itself.

The robots still do everything else a model step needs (state decode, controller, command,
memory wait, neighbour mean, memory and prediction messages), but ``Agent.step`` returns the memory
it was given and ``predict_collective`` a cached zero tensor of the right shape. Used by
``bench_runtime_bound.py`` only; the robots are forked from this process, so they inherit the patch.
Run as ``python benchmarks/agent_free_swarm_run.py <swarm-run flags>``.
"""

from __future__ import annotations

import sys

import torch

from agents.agent import Agent
from swarm_runtime import run_cli


def _patch_agent() -> None:
    zeros: dict[tuple, torch.Tensor] = {}

    def step(self, obs, neighbor_mean, h):  # the memory stays as it was (zero from episode start)
        return h

    def predict_collective(self, h):
        shape = (*h.shape[:-1], self.cfg.n_horizons, self.cfg.n_tokens, self.cfg.token_dim)
        if shape not in zeros:
            zeros[shape] = torch.zeros(shape)
        return zeros[shape]

    Agent.step = step
    Agent.predict_collective = predict_collective


if __name__ == "__main__":
    _patch_agent()
    sys.exit(run_cli.main(sys.argv[1:]))
