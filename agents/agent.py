"""The deployed agent: encoder + GRU memory + role-conditioned predictor, batch-first [B, N, ...]."""
from __future__ import annotations

import math
import os

import torch
from torch import nn

from agents.checkpoint import agent_config_from_dict, check_state_shapes, load_deploy, load_state_strict, save_deploy
from agents.config import ACTIVE_CHANNEL, AgentConfig
from agents.encoder import LocalEncoder
from agents.memory import MemoryCell
from agents.predictor import CollectivePredictor


def _uniform_(tensor: torch.Tensor, bound: float, generator: torch.Generator) -> None:
    with torch.no_grad():
        tensor.copy_(torch.rand(tensor.shape, generator=generator, dtype=tensor.dtype) * (2 * bound) - bound)


def initialize_parameters_(module: nn.Module, generator: torch.Generator) -> None:
    """Re-initialise every parameter of ``module`` from ``generator`` (PyTorch default ranges).

    Linear: U(+-1/sqrt(fan_in)) for weight and bias; GRUCell: U(+-1/sqrt(hidden)); a free
    parameter (role / horizon embedding): U(+-1/sqrt(width)). Linear weights inside a module that
    sets ``preserve_scale_init = True`` (the deep encoder) are He-uniform, U(+-sqrt(6/fan_in)):
    PyTorch's default shrinks activations ~1.7x per layer, which left a 5-layer encoder with
    embedding std ~0.004 and made stage 0 spend its budget growing the scale (and collapse to one
    direction while doing so). Traversal order is the module's fixed registration order, so the same
    seed gives bitwise-identical parameters.
    """
    he_weights = {id(sub.weight) for owner in module.modules() if getattr(owner, "preserve_scale_init", False)
                  for sub in owner.modules() if isinstance(sub, nn.Linear)}
    handled: set[int] = set()
    for sub in module.modules():
        if isinstance(sub, nn.Linear):
            bound = 1.0 / math.sqrt(sub.in_features)
            for param in sub.parameters(recurse=False):
                scale = math.sqrt(6.0) if id(param) in he_weights else 1.0
                _uniform_(param, bound * scale, generator)
                handled.add(id(param))
        elif isinstance(sub, nn.GRUCell):
            bound = 1.0 / math.sqrt(sub.hidden_size)
            for param in sub.parameters(recurse=False):
                _uniform_(param, bound, generator)
                handled.add(id(param))
    for param in module.parameters():
        if id(param) not in handled:
            _uniform_(param, 1.0 / math.sqrt(param.shape[-1]), generator)


class Agent(nn.Module):
    """Receiver-local CS-JEPA agent. Holds only deployed parameters (encoder, memory, predictor).

    ``seed`` drives a private torch.Generator that overwrites every parameter, so the weights never
    depend on the global RNG (the nn layers' own default initialisation still draws from it, and is
    discarded) and two agents built with the same config and seed are bitwise identical.
    """

    def __init__(self, cfg: AgentConfig | None = None, *, seed: int = 0) -> None:
        super().__init__()
        self.cfg = cfg if cfg is not None else AgentConfig()
        self.encoder = LocalEncoder(self.cfg)
        self.memory = MemoryCell(self.cfg)
        self.predictor = CollectivePredictor(self.cfg)
        generator = torch.Generator().manual_seed(int(seed))
        initialize_parameters_(self, generator)

    # ----- the one agent step -----
    def encode(self, obs: torch.Tensor) -> torch.Tensor:
        """obs[B,N,10] -> e[B,N,64] (any leading axes)."""
        return self.encoder(obs)

    def step(self, obs: torch.Tensor, neighbor_mean: torch.Tensor, h: torch.Tensor) -> torch.Tensor:
        """obs[B,N,10], neighbour mean[B,N,64], h[B,N,64] -> h'[B,N,64]; inactive robots get 0."""
        active = obs[..., ACTIVE_CHANNEL] > 0.5  # [B, N]
        return self.step_embedded(self.encode(obs), active, neighbor_mean, h)

    def step_embedded(
        self, e: torch.Tensor, active: torch.Tensor, neighbor_mean: torch.Tensor, h: torch.Tensor
    ) -> torch.Tensor:
        """Same as ``step`` from a precomputed embedding e[B,N,64] and active[B,N] (bool)."""
        h_next = self.memory(e, neighbor_mean, h)  # [B, N, 64]
        # Inactive robots neither send nor keep memory (bool promotes to h's dtype: one op, same values).
        return h_next * active.unsqueeze(-1)  # [B, N, 64]

    def predict_collective(self, h: torch.Tensor) -> torch.Tensor:
        """h[B,N,64] -> Z_hat[B,N,n_horizons,17,65] from the robot's own memory only."""
        return self.predictor(h)

    # ----- deployment checkpoint -----
    def deployed_parameter_count(self) -> int:
        """Number of deployed parameters (everything this module holds)."""
        return sum(p.numel() for p in self.parameters())

    def export(self, path: str | os.PathLike, meta: dict) -> None:
        """Write the deployment checkpoint (deployed params only) atomically."""
        save_deploy(path, self.cfg.to_dict(), self.state_dict(), meta)

    @classmethod
    def load(cls, path: str | os.PathLike) -> "Agent":
        """Strictly load a deployment checkpoint written by ``export``; errors -> CheckpointError.

        Everything is checked before the agent is built: the payload (``load_deploy``), then the
        tensor names and shapes against a weightless copy of the agent its config describes."""
        payload = load_deploy(path)
        cfg = agent_config_from_dict(payload["agent_config"], str(path))
        # Shapes first: a config within bounds can still describe far more weights than the file holds.
        check_state_shapes(state_shapes(cfg), payload["state_dict"], str(path))
        agent = cls(cfg)
        load_state_strict(agent, payload["state_dict"], str(path))
        agent.eval()
        return agent

    @staticmethod
    def load_meta(path: str | os.PathLike) -> dict:
        """The ``meta`` dict of a deployment checkpoint (validated like ``load``)."""
        return load_deploy(path)["meta"]


def state_shapes(cfg: AgentConfig) -> dict[str, tuple[int, ...]]:
    """Name -> shape of every tensor in ``Agent(cfg).state_dict()``, without allocating any weight
    (the parts are built on the meta device, in ``Agent.__init__``'s attribute names and order)."""
    with torch.device("meta"):
        parts = {"encoder": LocalEncoder(cfg), "memory": MemoryCell(cfg), "predictor": CollectivePredictor(cfg)}
    return {f"{prefix}.{name}": tuple(tensor.shape)
            for prefix, part in parts.items() for name, tensor in part.state_dict().items()}


def init_shared_state(agent_cfg: AgentConfig, seed: int) -> dict[str, torch.Tensor]:
    """Deployed-parameter initial state for a seed: identical for CS-JEPA and Future-Recon."""
    return Agent(agent_cfg, seed=seed).state_dict()
