"""``OracleConfig``: what ``swarm-eval oracle`` scores and the thresholds of its criteria.

The probes it fits follow ``eval`` (an ``EvalConfig``: budgets, draws, stride, the paper's alpha);
the oracle's own fields say which families it scores, the alpha grid of its cross-validated probe
and the criteria's thresholds (``training.eval.oracle`` has their meaning).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from typing import Any, Sequence

from swarm_common.strict_keys import checked_fields
from training.eval.pipeline import FAMILIES, SELECTION_SPLIT, EvalConfig, EvalConfigError, preset

# Rows of the report: the constant, persistence, and the probes on the true targets.
ROWS = ("constant", "persistence_t2", "persistence_t4", "paper_R", "paper_Z", "paper_y_t", "cv_R", "cv_Z")
STAGE0_ROWS = ("paper_Z", "cv_Z")  # need the stage-0 target encoder
# The grid of the replication's alpha sensitivity analysis (results/replication/COMMANDS.md).
ALPHA_GRID = (1e-3, 1e-1, 1e1, 1e3, 1e5, 1e7)


@dataclass(frozen=True)
class SelectionScoringConfig(EvalConfig):
    """An ``EvalConfig`` that may score the selection split. ``EvalConfig`` refuses it because a
    stage-1 method selected its checkpoint on it; the oracle reads no method (only the dataset and,
    for Z, stage 0), so scoring that split leaks nothing. Every other check still applies, also to
    the copies ``dataclasses.replace`` makes (the constant probe makes one)."""

    def __post_init__(self) -> None:
        families = self.families
        others = tuple(f for f in families if f != SELECTION_SPLIT) or FAMILIES
        object.__setattr__(self, "families", others)  # the checks see the families without it
        try:
            super().__post_init__()
        finally:
            object.__setattr__(self, "families", families)


@dataclass(frozen=True)
class OracleConfig:
    """The oracle's settings; ``eval.families`` and ``eval.ridge_alpha_grid`` are not used (the
    oracle's ``families`` and ``ridge_alpha_grid`` are)."""

    eval: EvalConfig = field(default_factory=EvalConfig)
    families: tuple[str, ...] = (SELECTION_SPLIT, *FAMILIES)
    ridge_alpha_grid: tuple[float, ...] = ALPHA_GRID  # the cross-validated probe's grid
    short_horizon: int = 2  # persistence is also scored against y(t + this)
    c1_ratio: float = 2.0  # C1: constant AUC / CV-probe AUC at least this
    c1_min_quantities: int = 8  # C1: the CV probe beats the constant on at least this many quantities
    c1b_budgets: tuple[int, ...] = (12, 24)  # C1b: the paper probe no worse than the constant here
    c2_within_share: float = 0.35  # C2: within-episode share of label variance at least this ...
    c2_min_quantities: int = 7  # ... for at least this many quantities
    c3_persistence_share: float = 0.10  # C3: persistence error at t+4 / constant AUC at least this
    change_tolerance: float = 1e-6  # a quantity changes when |y(t+1) - y(t)| > this * its scale
    eigen_floor: float = 1e-6  # eigenvalues below this * the largest are counted as vanishing

    def __post_init__(self) -> None:
        if not isinstance(self.eval, EvalConfig):
            raise EvalConfigError("oracle config: eval must be an eval config")
        if self.eval.ridge_alpha_grid:
            raise EvalConfigError("oracle config: the paper probe has a fixed alpha; set the oracle's "
                                  "ridge_alpha_grid instead of the eval config's")
        if not self.families or len(set(self.families)) != len(self.families) \
                or not all(isinstance(f, str) and f for f in self.families):
            raise EvalConfigError(f"families must be distinct split names, got {list(self.families)}")
        if self.eval.label_split in self.families:
            raise EvalConfigError(f"label_split {self.eval.label_split!r} is also a scored family: the probe "
                                  "would be scored on its own training episodes")
        if not self.ridge_alpha_grid:
            raise EvalConfigError("ridge_alpha_grid must not be empty")
        dataclasses.replace(self.eval, ridge_alpha_grid=self.ridge_alpha_grid)  # validates grid and folds
        for key in ("short_horizon", "c1_min_quantities", "c2_min_quantities"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, int) or value < 1:
                raise EvalConfigError(f"{key} must be an integer >= 1, got {value!r}")
        for key in ("c1_ratio", "c2_within_share", "c3_persistence_share", "change_tolerance", "eigen_floor"):
            value = getattr(self, key)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not value >= 0:
                raise EvalConfigError(f"{key} must be a number >= 0, got {value!r}")
        missing = sorted(set(self.c1b_budgets) - set(self.eval.budgets))
        if not self.c1b_budgets or missing:
            raise EvalConfigError(f"c1b_budgets must be label budgets of the eval config "
                                  f"({list(self.eval.budgets)}), got {list(self.c1b_budgets)}")

    def probe_config(self, cross_validated: bool) -> EvalConfig:
        """The ``EvalConfig`` that scores a probe row on ``families``: the paper's fixed alpha, or the
        alpha chosen per quantity by cross-validation over ``ridge_alpha_grid``."""
        grid = self.ridge_alpha_grid if cross_validated else ()
        values = {**{f.name: getattr(self.eval, f.name) for f in dataclasses.fields(self.eval)},
                  "families": self.families, "ridge_alpha_grid": grid}
        return SelectionScoringConfig(**values)

    def to_dict(self) -> dict[str, Any]:
        """JSON-ready dict (tuples as lists, ``eval`` nested)."""
        out = {f.name: getattr(self, f.name) for f in dataclasses.fields(self)}
        out["eval"] = self.eval.to_dict()
        return {k: list(v) if isinstance(v, tuple) else v for k, v in out.items()}

    @classmethod
    def from_dict(cls, data: dict[str, Any]) -> "OracleConfig":
        """Strict constructor: unknown keys (here or in ``eval``) are an ``EvalConfigError``."""
        data = checked_fields(cls, data, what="oracle config", error=EvalConfigError)
        values = {k: tuple(v) if isinstance(v, list) else v for k, v in data.items()}
        if "eval" in values:
            values["eval"] = EvalConfig.from_dict(dict(values["eval"]))
        return cls(**values)


def oracle_preset(name: str) -> OracleConfig:
    """``paper`` (the paper's protocol) or ``smoke`` (the eval smoke preset, 2 folds for its smallest
    budget of 2; C1b at its budgets 4, 8)."""
    if name == "paper":
        return OracleConfig()
    if name == "smoke":
        return OracleConfig(eval=dataclasses.replace(preset("smoke"), cv_folds=2), c1b_budgets=(4, 8))
    raise EvalConfigError(f"unknown oracle preset {name!r} (choose from paper, smoke)")


def resolve_oracle_config(preset_name: str, overrides: Sequence[tuple[str, str]]) -> OracleConfig:
    """The preset, then ``KEY=VALUE`` overrides in order: a key of ``OracleConfig`` sets it, any
    other key of ``EvalConfig`` sets the eval config's (lists comma-separated)."""
    data = oracle_preset(preset_name).to_dict()
    eval_data = data["eval"]
    budgets_set = weights_set = False
    for key, raw in overrides:
        if key in data and key != "eval":
            target, hints = data, typing.get_type_hints(OracleConfig)
        elif key in eval_data and key not in ("families", "ridge_alpha_grid"):
            target, hints = eval_data, typing.get_type_hints(EvalConfig)
            budgets_set |= key == "budgets"
            weights_set |= key == "auc_weights"
        else:
            known = sorted((set(data) | set(eval_data)) - {"eval"})
            raise EvalConfigError(f"--set expects KEY=VALUE with a known key, got {f'{key}={raw}'!r} "
                                  f"(known: {', '.join(known)})")
        target[key] = _parsed(key, raw, target[key], hints[key])
    if budgets_set and not weights_set:  # the preset's weights belong to its own budgets
        eval_data["auc_weights"] = None
    return OracleConfig.from_dict(data)


def _parsed(key: str, raw: str, default: Any, hint: Any) -> Any:
    """``raw`` typed like the field: a list by its element annotation, else by the default's type."""
    try:
        if isinstance(default, list) or default is None:
            options = typing.get_args(hint) if typing.get_origin(hint) is not tuple else (hint,)
            kind = next(typing.get_args(o)[0] for o in options if typing.get_origin(o) is tuple)
            return [kind(part) for part in raw.split(",") if part.strip()]
        if isinstance(default, bool):
            raise ValueError
        return type(default)(raw)
    except (ValueError, StopIteration):
        raise EvalConfigError(f"--set {key}: cannot parse {raw!r}") from None
