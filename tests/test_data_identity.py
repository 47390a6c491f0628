"""A dataset's identity is the content hash of its data: code versions are informational, an edited
manifest is refused, and manifests written before content hashes still open with their old identity."""
import hashlib
import json

import pytest

from training.data import DatasetError, open_dataset
from training.data.identity import CONTENT_KEY, content_sha256


def _rewrite(path, change):
    manifest = json.loads(path.read_text())
    change(manifest)
    path.write_text(json.dumps(manifest, indent=1) + "\n")


def test_the_manifest_records_its_content_hash_and_code_version(smoke_data_dir):
    ds = open_dataset(smoke_data_dir)
    assert ds.manifest[CONTENT_KEY] == content_sha256(ds.manifest) == ds.manifest_sha256
    assert {"csjepa_swarm", "numpy"} <= set(ds.manifest["provenance"])
    assert not any("sha256" in key for key in ds.manifest["provenance"])  # no source hashes


def test_the_code_version_does_not_change_the_identity(smoke_data_dir, tmp_path):
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(smoke_data_dir, copy)
    _rewrite(copy / "manifest.json", lambda m: m["provenance"].update(git_commit="0" * 40, csjepa_swarm="9.9"))
    assert open_dataset(copy).manifest_sha256 == open_dataset(smoke_data_dir).manifest_sha256


@pytest.mark.parametrize("edit", ["file_hash", "episode_seed", "content_hash"])
def test_a_manifest_whose_content_hash_does_not_match_is_refused(smoke_data_dir, tmp_path, edit):
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(smoke_data_dir, copy)

    def change(manifest):
        if edit == "file_hash":
            entry = next(iter(manifest["files"].values()))
            entry["sha256"] = "0" * 64
        elif edit == "episode_seed":
            manifest["splits"][0]["episodes"][0]["seed"] += 1
        else:
            manifest[CONTENT_KEY] = "f" * 64

    _rewrite(copy / "manifest.json", change)
    with pytest.raises(DatasetError, match="content_sha256 does not match") as info:
        open_dataset(copy)
    assert "\n" not in str(info.value)


def test_a_manifest_from_before_content_hashes_opens_with_its_sha256(smoke_data_dir, tmp_path):
    import shutil

    copy = tmp_path / "ds"
    shutil.copytree(smoke_data_dir, copy)
    _rewrite(copy / "manifest.json", lambda m: m.pop(CONTENT_KEY))
    ds = open_dataset(copy)
    assert ds.manifest_sha256 == hashlib.sha256((copy / "manifest.json").read_bytes()).hexdigest()
    assert ds.verify() == len(ds.manifest["files"])
