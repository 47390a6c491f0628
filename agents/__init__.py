"""Receiver-local computation (torch only): encoder, GRU memory, predictor, Agent."""
from agents.agent import Agent, init_shared_state
from agents.checkpoint import CheckpointError
from agents.config import AgentConfig
from agents.memory import neighbor_mean, normalized_adjacency
from agents.plan_conditioning import ActionConditionedAgent, PlanEncoder, ValueReadout
from agents.unroll import unroll_sequence, unroll_window, unroll_window_embedded

__all__ = [
    "ActionConditionedAgent",
    "Agent",
    "AgentConfig",
    "CheckpointError",
    "init_shared_state",
    "neighbor_mean",
    "normalized_adjacency",
    "PlanEncoder",
    "unroll_sequence",
    "unroll_window",
    "unroll_window_embedded",
    "ValueReadout",
]
