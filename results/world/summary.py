"""Print the criteria of oracle reports side by side as a markdown table (results/world/VARIANTS.md).

    python results/world/summary.py NAME=DIR [NAME=DIR ...]

DIR holds an `oracle.json` (`swarm-eval oracle`); each row is one report, each cell the
equal-weighted figure (the mean over the four test families) and, in brackets, how many of the
five scored families (model selection + four test families) pass.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

FAMILIES = ("model_selection", "id_test", "ring", "mutual_knn", "size_ood")


def _passes(criteria: dict, key: str) -> str:
    marks = [criteria[f][key]["pass"] for f in FAMILIES if (criteria.get(f, {}).get(key) or {}).get("pass") is not None]
    return f"{sum(bool(m) for m in marks)}/{len(marks)}" if marks else "-"


def row(name: str, folder: Path) -> str:
    report = json.loads((folder / "oracle.json").read_text())
    crit = report["criteria"]
    eq = crit["equal_weighted"]
    c1 = lambda k: (f"{eq[k]['auc_ratio']:.2f}x, {eq[k]['quantities_beaten']} q [{_passes(crit, k)}]"
                    if (eq.get(k) or {}).get("auc_ratio") is not None else "-")
    b = eq["C1b_R"]["by_budget"]
    c1b = " / ".join(f"{b[k]['probe'] / b[k]['constant']:.1f}x" for k in sorted(b, key=int))
    c2 = min(crit[f]["C2"]["quantities_within"] for f in FAMILIES)
    c3 = eq["C3"]
    return (f"| {name} | {c1('C1_R')} | {c1('C1_Z')} | {c1b} [{_passes(crit, 'C1b_R')}] | "
            f"{c2} [{_passes(crit, 'C2')}] | {c3['ratio_t4']:.3f} / {c3['ratio_t2']:.3f} [{_passes(crit, 'C3')}] |")


def main(argv: list[str]) -> int:
    print("| world | C1 R: constant / CV probe, quantities beaten | C1 Z | C1b R: paper probe / constant at 12 / 24 labels "
          "| C2: fewest quantities >= 0.35 within | C3: persistence / constant, t+4 / t+2 |")
    print("|---|---|---|---|---|---|")
    for item in argv:
        name, _, folder = item.partition("=")
        print(row(name, Path(folder)))
    return 0


if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
