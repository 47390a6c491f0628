"""Compare two ``swarm-eval`` results over the same outer seeds: how a change that both
evaluations share per seed (longer training, another probe, another ridge alpha) moves each
method and the paired contrast.

    python -m training.eval.compare BASE/results.json OTHER/results.json [--seeds 0,1,2,3] [--out FILE.md]

Per probe kind, metric and family it reports, over the seeds both results pair:
* the contrast Future-Recon minus CS-JEPA error AUC (positive favours CS-JEPA) in BASE and in OTHER,
  each a paired effect over seeds (bootstrap interval, exact sign-flip p), as ``swarm-eval`` does;
* the change of that contrast, OTHER minus BASE per seed (positive: OTHER favours CS-JEPA more);
* each method's own change, BASE minus OTHER error AUC per seed (positive: OTHER is better).
Bootstrap and test settings are BASE's (``n_bootstrap``, ``confidence``, ``stats_seed``).  Results of
different datasets or families, a seed missing from either, and unreadable files are one-line errors.
"""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from swarm_common.atomic import atomic_write_text
from swarm_common.cli import OneLineParser, UsageError, run_cli
from swarm_common.one_line import first_line
from training.eval.cohort import CANDIDATE_METHOD, METRICS, REFERENCE_METHOD
from training.eval.pipeline import FEATURE_KINDS
from training.eval.reports import FAMILY_LABELS, KIND_LABELS, METHOD_LABELS, effect_cell, p_text
from training.eval.statistics import paired_effect

PROG = "python -m training.eval.compare"
METRIC_LABELS = {"acc": "accuracy", "agr": "agreement"}


def load_results(path: Path) -> dict[str, Any]:
    """A ``swarm-eval`` ``results.json`` (or its folder); ``UsageError`` if it is not one."""
    path = path / "results.json" if path.is_dir() else path
    try:
        results = json.loads(path.read_text())
        for key in ("config", "pairs", "per_run", "dataset_manifest_sha256"):
            results[key]  # noqa: B018  (a KeyError names what is missing)
    except (OSError, ValueError, KeyError, TypeError) as exc:
        raise UsageError(f"{PROG}: error: {path} is not a swarm-eval results.json "
                         f"({type(exc).__name__}: {first_line(str(exc))})") from None
    return results


def seed_aucs(results: dict[str, Any], seeds: Sequence[int], kind: str, metric: str,
              group: str) -> dict[str, np.ndarray]:
    """``{method: [S] error AUC}`` of each method's run of every seed, in ``seeds`` order."""
    by_seed = {pair["seed"]: pair for pair in results["pairs"]}
    return {method: np.array([results["per_run"][by_seed[s][method]][kind][metric][group]["auc"] for s in seeds])
            for method in (REFERENCE_METHOD, CANDIDATE_METHOD)}


def compare(base: dict[str, Any], other: dict[str, Any], seeds: Sequence[int] | None = None) -> dict[str, Any]:
    """Paired effects of BASE, OTHER and their differences (module docstring) as a JSON-ready dict
    ``{"seeds", "notes", "effects": {kind: {metric: {group: {...}}}}}``."""
    if base["dataset_manifest_sha256"] != other["dataset_manifest_sha256"]:
        raise UsageError(f"{PROG}: error: the two results evaluate different datasets "
                         f"({base['dataset_manifest_sha256'][:12]}... vs {other['dataset_manifest_sha256'][:12]}...)")
    families = list(base["config"]["families"])
    if families != list(other["config"]["families"]):
        raise UsageError(f"{PROG}: error: the two results score different families "
                         f"({families} vs {other['config']['families']})")
    paired = [sorted(p["seed"] for p in r["pairs"]) for r in (base, other)]
    if seeds is None:
        seeds = sorted(set(paired[0]) & set(paired[1]))
    missing = [(name, s) for name, have in zip(("BASE", "OTHER"), paired) for s in seeds if s not in have]
    if missing:
        raise UsageError(f"{PROG}: error: seed {missing[0][1]} has no pair in {missing[0][0]}")
    if not seeds:
        raise UsageError(f"{PROG}: error: the two results share no seed")
    notes = []
    names = [r.get("quantity_names") for r in (base, other)]
    if names[0] != names[1]:
        notes.append(f"The two results average different quantities ({len(names[0] or [])} vs {len(names[1] or [])}: "
                     f"{', '.join(sorted(set(names[0] or []) ^ set(names[1] or [])))} in one only), so the "
                     "methods' improvements compare different endpoints; only the change of the contrast reads "
                     "as an effect.")
    scalings = [r["config"].get("quantity_scaling", "fixed") for r in (base, other)]  # older results: fixed
    if scalings[0] != scalings[1]:
        notes.append(f"The two results scale the quantities differently ({scalings[0]} vs {scalings[1]}), so "
                     "their error AUCs are in different units: the change and the improvements are no effect "
                     "sizes; compare each contrast's favourable seeds and p.")
    stats = dict(n_resamples=base["config"]["n_bootstrap"], confidence=base["config"]["confidence"],
                 seed=base["config"]["stats_seed"])
    effects: dict[str, Any] = {}
    for kind in FEATURE_KINDS:
        effects[kind] = {}
        for metric in METRICS:
            effects[kind][metric] = {}
            for group in families + ["equal_weighted"]:
                b, o = (seed_aucs(r, seeds, kind, metric, group) for r in (base, other))
                contrast_b = b[REFERENCE_METHOD] - b[CANDIDATE_METHOD]  # [S]
                contrast_o = o[REFERENCE_METHOD] - o[CANDIDATE_METHOD]  # [S]
                effects[kind][metric][group] = {
                    "base": paired_effect(b[REFERENCE_METHOD], b[CANDIDATE_METHOD], **stats).to_dict(),
                    "other": paired_effect(o[REFERENCE_METHOD], o[CANDIDATE_METHOD], **stats).to_dict(),
                    "change": paired_effect(contrast_o, contrast_b, **stats).to_dict(),
                    **{f"{method} improvement": paired_effect(b[method], o[method], **stats).to_dict()
                       for method in (CANDIDATE_METHOD, REFERENCE_METHOD)},
                }
    return {"seeds": list(seeds), "notes": notes, "effects": effects}


def _cell(effect: dict[str, Any]) -> str:
    """``mean [low, high], favourable/seeds, p value`` of one paired effect."""
    return f"{effect_cell(effect)}, {effect['n_favourable']}/{effect['n_seeds']}, p {p_text(effect['p_value'])}"


def markdown(comparison: dict[str, Any], base_name: str, other_name: str) -> str:
    """The comparison as markdown tables, one per probe kind and metric."""
    seeds = comparison["seeds"]
    parts = [f"# {other_name} against {base_name}", "",
             f"Seeds {', '.join(map(str, seeds))} ({len(seeds)} pairs). Contrast = Future-Recon minus CS-JEPA "
             "error AUC (positive favours CS-JEPA), mean [interval], favourable seeds, exact sign-flip p. "
             "Change = OTHER's contrast minus BASE's (positive: OTHER favours CS-JEPA more). "
             "Improvement = BASE minus OTHER error AUC of one method (positive: OTHER is better).", ""]
    parts += [f"**Note:** {note}\n" for note in comparison.get("notes", [])]
    for kind, by_metric in comparison["effects"].items():
        for metric, by_group in by_metric.items():
            parts += [f"## {KIND_LABELS.get(kind, kind)}, {METRIC_LABELS.get(metric, metric)}", "",
                      f"| Split | contrast, {base_name} | contrast, {other_name} | change | "
                      f"{METHOD_LABELS[CANDIDATE_METHOD]} improvement | "
                      f"{METHOD_LABELS[REFERENCE_METHOD]} improvement |",
                      "|---|---|---|---|---|---|"]
            for group, e in by_group.items():
                parts.append(f"| {FAMILY_LABELS.get(group, group)} | {_cell(e['base'])} | {_cell(e['other'])} | "
                             f"{_cell(e['change'])} | {_cell(e[f'{CANDIDATE_METHOD} improvement'])} | "
                             f"{_cell(e[f'{REFERENCE_METHOD} improvement'])} |")
            parts.append("")
    return "\n".join(parts)


def _parse_seeds(text: str) -> list[int]:
    try:
        seeds = [int(part) for part in text.split(",") if part.strip()]
    except ValueError:
        raise UsageError(f"{PROG}: error: --seeds expects comma-separated integers, got {text!r}") from None
    if not seeds or len(set(seeds)) != len(seeds):
        raise UsageError(f"{PROG}: error: --seeds must list distinct seeds, got {text!r}")
    return seeds


def run(argv: Sequence[str] | None) -> int:
    """Parse ``argv``, compare, print (and with ``--out`` write) the markdown and its JSON."""
    parser = OneLineParser(prog=PROG, description="compare two swarm-eval results over the same seeds")
    parser.add_argument("base", help="BASE results.json (or its folder)")
    parser.add_argument("other", help="OTHER results.json (or its folder)")
    parser.add_argument("--seeds", help="comma-separated seeds (default: every seed both results pair)")
    parser.add_argument("--out", help="write FILE.md and FILE.json next to it")
    args = parser.parse_args(argv)
    base_path, other_path = Path(args.base), Path(args.other)
    comparison = compare(load_results(base_path), load_results(other_path),
                         _parse_seeds(args.seeds) if args.seeds is not None else None)
    name = lambda p: (p if p.is_dir() else p.parent).name  # noqa: E731  (the evaluation's folder)
    text = markdown(comparison, name(base_path), name(other_path))
    if args.out:
        out = Path(args.out).with_suffix(".md")
        record = {"base": str(base_path), "other": str(other_path), **comparison}  # as given: relative stays relative
        try:
            for path, content in ((out, text + "\n"), (out.with_suffix(".json"), json.dumps(record, indent=1) + "\n")):
                atomic_write_text(path, content)
        except OSError as exc:
            raise UsageError(f"{PROG}: error: cannot write {out}: {exc.strerror or exc}") from None
    print(text)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Entry point (returns the exit code)."""
    return run_cli(PROG, run, argv)


if __name__ == "__main__":
    sys.exit(main())
