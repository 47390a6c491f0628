"""Receiver-local planners: plan heads trained on counterfactual branches (``swarm-train planner``)."""
