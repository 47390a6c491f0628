"""The committed replication cohort stays reproducible: its data regenerates from this checkout."""
import json
from pathlib import Path

from training.data.writer import _provenance

MANIFEST = Path(__file__).resolve().parents[1] / "results" / "replication" / "data_manifest.json"


def test_simulator_source_matches_the_committed_cohort():
    # The dataset manifest hashes every physics_server/*.py file; a different hash means
    # `swarm-data --preset paper --seed 0` no longer regenerates the cohort's data, and evaluation
    # would refuse the committed runs. Change the simulator only together with a new cohort.
    committed = json.loads(MANIFEST.read_text())["provenance"]["physics_server_sha256"]
    assert _provenance()["physics_server_sha256"] == committed, (
        "physics_server/ changed: the replication cohort in results/replication can no longer be "
        "continued or re-evaluated from regenerated data (see results/replication/COMMANDS.md)")
