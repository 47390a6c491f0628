"""The committed value study: its report is what the committed per-run endpoints give."""
from __future__ import annotations

import json
from pathlib import Path

from training.value.report import table_markdown
from training.value.study import value_study

ROOT = Path(__file__).resolve().parents[1] / "results" / "value-v1"


def test_committed_value_report_recomputes_from_its_runs():
    endpoints: dict[int, dict[str, dict]] = {}
    for path in sorted((ROOT / "runs").glob("*-seed*/endpoints.json")):
        method, seed = path.parent.name.rsplit("-seed", 1)
        endpoints.setdefault(int(seed), {})[method] = json.loads(path.read_text())["endpoints"]
    assert sorted(endpoints) == list(range(8)) and all(len(v) == 2 for v in endpoints.values())
    study = value_study(endpoints)
    committed = json.loads((ROOT / "report" / "results.json").read_text())
    assert committed["meta"]["world"] == "v1" and committed["meta"]["seeds"] == list(range(8))
    assert table_markdown(study).rstrip("\n") == (ROOT / "report" / "table.md").read_text().rstrip("\n")
    for path in (ROOT / "runs").glob("*/config.json"):
        assert json.loads(path.read_text())["branches"] == committed["meta"]["branches"]
