"""The committed replication cohort stays reproducible: its data regenerates from this checkout.

What is compared is the data (its content hash), never the simulator's source bytes: a comment
edit in physics_server passes here, a change in what it simulates fails."""
import hashlib
import json
from pathlib import Path

from training.data import open_dataset
from training.data.config import paper_v1
from training.data.identity import CONTENT_KEY, LEGACY_IDENTITIES, content_sha256
from training.data.writer import write_dataset

MANIFEST = Path(__file__).resolve().parents[1] / "results" / "replication" / "data_manifest.json"


def test_the_committed_manifest_is_the_legacy_identity_of_its_content():
    # Its sha256 is what every committed run and evaluation records as dataset_manifest_sha256.
    committed = MANIFEST.read_bytes()
    assert LEGACY_IDENTITIES[content_sha256(json.loads(committed))] == hashlib.sha256(committed).hexdigest()


def test_the_paper_dataset_regenerates_the_committed_cohorts_data(tmp_path):
    manifest = write_dataset(paper_v1(), tmp_path / "data", progress=False)
    committed = MANIFEST.read_bytes()
    assert manifest[CONTENT_KEY] == content_sha256(json.loads(committed)), (
        "`swarm-data --preset paper-v1 --seed 0` no longer regenerates the data of the replication cohort in "
        "results/replication: its runs can no longer be continued or re-evaluated (see COMMANDS.md)")
    assert open_dataset(tmp_path / "data").manifest_sha256 == hashlib.sha256(committed).hexdigest()
    # Byte for byte the committed manifest, but for the informational provenance, the content hash
    # and the settings named since (the world, the point-mass fields added with their v1 values).
    legacy = {key: value for key, value in manifest.items() if key != CONTENT_KEY}
    old = json.loads(committed)
    legacy["provenance"] = old["provenance"]
    assert legacy["config"].pop("world") == "v1"
    added = set(legacy["pointmass_config"]) - set(old["pointmass_config"])
    assert added == {"v_ref", "regime_switches", "regime_min_gap", "task_switch_prob", "target_shift_max"}
    assert {k: legacy["pointmass_config"].pop(k) for k in sorted(added)}["regime_switches"] == [0, 0]
    assert (json.dumps(legacy, indent=1, allow_nan=False) + "\n").encode() == committed
