"""The action-conditioned agent step: batched over [plans, robots] equals one robot at a time."""
from __future__ import annotations

import pytest
import torch

from agents import ActionConditionedAgent, Agent, AgentConfig, PlanEncoder


def _conditioned(seed: int = 0, horizon: int = 4) -> ActionConditionedAgent:
    model = ActionConditionedAgent(Agent(AgentConfig(), seed=seed), horizon, seed=seed)
    with torch.no_grad():  # a trained-looking encoder and readout (the fresh ones are zero at the end)
        for param in model.plan_encoder.parameters():
            param.copy_(torch.randn(param.shape, generator=torch.Generator().manual_seed(7)) * 0.3)
        model.readout.set_weights(torch.randn(model.readout.n_features, generator=torch.Generator().manual_seed(8)) * 0.01, 0.1)
    return model


def test_fresh_plan_encoder_leaves_the_prediction_unchanged():
    model = ActionConditionedAgent(Agent(AgentConfig(), seed=3), 4, seed=3)
    h = torch.randn(2, 5, 64)
    alphas = torch.randn(2, 5, 4)
    assert torch.equal(model.predict_conditioned(h, alphas), model.agent.predict_collective(h))


def test_batched_plans_and_robots_equal_one_robot_at_a_time():
    model = _conditioned()
    plans, robots = 25, 6
    h = torch.randn(robots, 64, generator=torch.Generator().manual_seed(1))
    alphas = torch.randn(plans, 4, generator=torch.Generator().manual_seed(2))
    batched = model.value(h.unsqueeze(0).expand(plans, robots, 64), alphas.unsqueeze(1).expand(plans, robots, 4))  # [P, N]
    for robot in range(robots):
        alone = model.score_plans(h[robot], alphas)  # [P], one batch of P for one robot
        torch.testing.assert_close(alone, batched[:, robot], rtol=1e-5, atol=1e-6)
        for plan in (0, 12, 24):  # batch 1, as a robot scoring a single plan
            one = model.value(h[robot].reshape(1, 1, 64), alphas[plan].reshape(1, 1, 4))
            torch.testing.assert_close(one.reshape(()), batched[plan, robot], rtol=1e-5, atol=1e-6)


def test_plans_change_the_value_and_the_agent_stays_frozen():
    model = _conditioned()
    h = torch.randn(64)
    scores = model.score_plans(h, torch.linspace(-1, 1, 5).unsqueeze(1).repeat(1, 4))
    assert scores.unique().numel() == 5
    assert not any(p.requires_grad for p in model.agent.parameters())
    assert all(p.requires_grad for p in model.plan_encoder.parameters())


def test_same_seed_same_plan_encoder_and_bad_plan_width_is_refused():
    a, b = PlanEncoder(AgentConfig(), 4, seed=5), PlanEncoder(AgentConfig(), 4, seed=5)
    assert all(torch.equal(x, y) for x, y in zip(a.state_dict().values(), b.state_dict().values()))
    with pytest.raises(ValueError, match="expects 4"):
        a(torch.zeros(3, 2))
    with pytest.raises(ValueError, match="positive int"):
        PlanEncoder(AgentConfig(), 0)
