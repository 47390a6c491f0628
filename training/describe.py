"""Parameter counts of both methods (``swarm-train describe``), next to the paper's figures."""
from __future__ import annotations

from torch import nn

from agents.agent import Agent
from agents.config import AgentConfig
from agents.encoder import LocalEncoder
from training.heads import AnchorHead, RawDecoder

METHODS = ("cs-jepa", "future-recon")
N_QUANTITIES = 10  # the ridge probe maps Z_hat(t+4) (1105) to ten collective quantities
PAPER_COUNTS = {
    "deployed": 123_713,
    "deployed_with_probe": 134_773,
    "trainable_stage1": {"cs-jepa": 139_137, "future-recon": 148_744},
    "raw_decoder": 9_607,
}


def _count(module: nn.Module) -> int:
    return sum(p.numel() for p in module.parameters())


def parameter_counts(method: str, cfg: AgentConfig | None = None) -> dict[str, int]:
    """Counts for ``method``: deployed (encoder + GRU + predictor), deployed_with_probe, trainable in
    stage 1 (GRU + predictor + anchor head [+ raw decoder]; the encoders are frozen), training_only
    (anchor head, raw decoder, frozen target encoder), total = deployed + training_only, plus parts."""
    if method not in METHODS:
        raise ValueError(f"unknown method {method!r} (choose from {', '.join(METHODS)})")
    cfg = cfg if cfg is not None else AgentConfig()
    agent = Agent(cfg)
    encoder, memory, predictor = _count(agent.encoder), _count(agent.memory), _count(agent.predictor)
    anchor = _count(AnchorHead(cfg))
    decoder = _count(RawDecoder(cfg)) if method == "future-recon" else 0
    target_encoder = _count(LocalEncoder(cfg))
    deployed = encoder + memory + predictor
    probe = cfg.target_dim * N_QUANTITIES + N_QUANTITIES
    training_only = anchor + decoder + target_encoder
    return {
        "encoder": encoder,
        "memory": memory,
        "predictor": predictor,
        "anchor_head": anchor,
        "raw_decoder": decoder,
        "target_encoder": target_encoder,
        "deployed": deployed,
        "deployed_with_probe": deployed + probe,
        "trainable_stage1": memory + predictor + anchor + decoder,
        # The paper's "online trainable pretraining parameters" (139,137 = 123,713 deployed + a
        # 15,424 anchor head) count the whole online branch, encoder included.
        "online_paper_style": deployed + anchor + decoder,
        "training_only": training_only,
        "total": deployed + training_only,
    }


def describe_text(cfg: AgentConfig | None = None) -> str:
    """Human-readable table of both methods' counts against the paper, with the differences explained."""
    rows = []
    counts = {m: parameter_counts(m, cfg) for m in METHODS}
    header = f"{'quantity':<22}{'cs-jepa':>10}{'future-recon':>14}{'paper cs':>10}{'paper fr':>10}"
    rows.append(header)
    rows.append("-" * len(header))
    paper = {
        "deployed": (PAPER_COUNTS["deployed"],) * 2,
        "deployed_with_probe": (PAPER_COUNTS["deployed_with_probe"],) * 2,
        "online_paper_style": (PAPER_COUNTS["trainable_stage1"]["cs-jepa"], PAPER_COUNTS["trainable_stage1"]["future-recon"]),
        "raw_decoder": (0, PAPER_COUNTS["raw_decoder"]),
    }
    for key in ("encoder", "memory", "predictor", "anchor_head", "raw_decoder", "target_encoder",
                "deployed", "deployed_with_probe", "trainable_stage1", "online_paper_style", "training_only",
                "total"):
        ref = paper.get(key, ("", ""))
        rows.append(f"{key:<22}{counts['cs-jepa'][key]:>10,}{counts['future-recon'][key]:>14,}"
                    f"{ref[0] if ref[0] == '' else format(ref[0], ','):>10}{ref[1] if ref[1] == '' else format(ref[1], ','):>10}")
    deployed_diff = counts["cs-jepa"]["deployed"] - PAPER_COUNTS["deployed"]
    online_diff = counts["cs-jepa"]["online_paper_style"] - PAPER_COUNTS["trainable_stage1"]["cs-jepa"]
    rows.append("")
    rows.append(
        f"Both methods deploy {counts['cs-jepa']['deployed']:,} parameters "
        f"({deployed_diff:+,} vs the paper's 123,713). The paper does not give layer shapes; ours: encoder "
        "7->128->128->128->128->64 (the clock and action channels have no weights), GRUCell([e, mean] 128 -> 64), "
        "predictor W_h h + role + horizon (+ W_z sg(z_t+2)) -> 128 -> 65. The predictor is kept to one hidden "
        "layer because it runs on 2 x 17 tokens per robot and dominates a stage-1 step; the frozen, "
        "precomputed encoder carries the capacity instead."
    )
    rows.append(
        f"The paper's 139,137 / 148,744 count the whole online branch (deployed + anchor head [+ decoder]); "
        f"ours counted that way ('online_paper_style') differ by {online_diff:+,}, because our anchor head "
        "([h, horizon one-hot] -> 128 -> 64) has 16,832 parameters against the paper's implied 15,424. "
        "What stage 1 actually optimises ('trainable_stage1') excludes the frozen encoder. "
        "The raw decoder ([token, horizon one-hot] -> 128 -> 7, token-wise) matches the paper's 9,607 exactly, "
        "so Future-Recon adds the same 9,607 trainable parameters."
    )
    return "\n".join(rows)
