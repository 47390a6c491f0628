"""The scalar ridge readout of u(a) and the per-receiver test predictions.

Rows are (branch, receiver) pairs with the receiver active at the context frame: every receiver
keeps its own estimate (robots are not averaged). Features are ``ValueReadout.features``: the
receiver's conditioned prediction of the last horizon (17 x 65) and its plan (W numbers).
"""
from __future__ import annotations

import numpy as np
import torch

from agents import ActionConditionedAgent
from training.eval.probes import RidgeStats, fit_ridge
from training.value.branch_tensors import SizeGroupTensors

_CONTEXTS_PER_CHUNK = 8  # contexts (x P plans x N receivers) per feature pass: bounded memory


@torch.no_grad()
def _feature_chunks(model: ActionConditionedAgent, group: SizeGroupTensors):
    """Yield (contexts [c], features [c, P, N, D] float64) over a size group."""
    plans, n = group.n_plans, group.n_robots
    for start in range(0, group.n_contexts, _CONTEXTS_PER_CHUNK):
        ctx = torch.arange(start, min(start + _CONTEXTS_PER_CHUNK, group.n_contexts))
        h = group.h[ctx].unsqueeze(1).expand(-1, plans, -1, -1).reshape(-1, n, group.h.shape[-1])  # [c*P, N, 64]
        alphas = group.alphas.unsqueeze(0).unsqueeze(2).expand(len(ctx), -1, n, -1).reshape(len(ctx) * plans, n, -1)
        z_a = model.predict_conditioned(h, alphas)  # [c*P, N, H, 17, 65]
        features = model.readout.features(z_a, alphas)  # [c*P, N, D]
        yield ctx, features.reshape(len(ctx), plans, n, -1).double()


def fit_readout(model: ActionConditionedAgent, groups: dict[int, SizeGroupTensors], alpha: float) -> dict:
    """Fit the ridge readout on every active receiver of every training branch; install it in ``model``."""
    stats = RidgeStats.zeros(model.readout.n_features, 1)
    for group in groups.values():
        for ctx, features in _feature_chunks(model, group):
            active = group.active_t[ctx].unsqueeze(1).expand(-1, group.n_plans, -1)  # [c, P, N]
            u = group.utility[ctx].unsqueeze(-1).expand(-1, -1, group.n_robots)  # [c, P, N]
            stats.add(RidgeStats.from_rows(features[active].numpy(), u[active].numpy()[:, None]))
    probe = fit_ridge(stats, alpha)
    model.readout.set_weights(torch.from_numpy(probe.weight[:, 0]).float(), float(probe.bias[0]))
    return {"rows": int(stats.n), "alpha": float(alpha)}


@torch.no_grad()
def predict_rows(model: ActionConditionedAgent, groups: dict[int, SizeGroupTensors]) -> dict[str, np.ndarray]:
    """Every active receiver's u_hat for every test branch, as the columns of ``ValueRows``.

    ``group`` numbers (context, receiver) pairs across the whole split, ``context`` the contexts."""
    columns: dict[str, list[np.ndarray]] = {k: [] for k in ("group", "context", "n_robots", "plan", "alphas",
                                                             "u_true", "u_hat")}
    context_offset = 0
    max_n = max(groups) if groups else 0
    for group in groups.values():
        weight = model.readout.linear.weight[0].double()  # [D]
        bias = float(model.readout.linear.bias[0])
        for ctx, features in _feature_chunks(model, group):
            u_hat = features @ weight + bias  # [c, P, N]
            active = group.active_t[ctx].unsqueeze(1).expand(-1, group.n_plans, -1)  # [c, P, N]
            c_idx, p_idx, r_idx = torch.nonzero(active, as_tuple=True)
            global_ctx = (ctx[c_idx] + context_offset).numpy()
            columns["group"].append(global_ctx * max_n + r_idx.numpy())
            columns["context"].append(global_ctx)
            columns["n_robots"].append(np.full(len(c_idx), group.n_robots))
            columns["plan"].append(p_idx.numpy())
            columns["alphas"].append(group.alphas[p_idx].double().numpy())
            columns["u_true"].append(group.utility[ctx][c_idx, p_idx].numpy())
            columns["u_hat"].append(u_hat[c_idx, p_idx, r_idx].numpy())
        context_offset += group.n_contexts
    return {k: np.concatenate(v) if v else np.zeros(0) for k, v in columns.items()}
