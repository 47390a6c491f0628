"""The closed-loop fault matrix through the multi-process runtime (swarm-experiment faults, the paper's Table V)."""
