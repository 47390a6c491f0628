"""A dataset's identity: the content hash of what was generated, never the code that generated it.

``content_sha256(manifest)`` hashes the data a manifest describes: every group file's sha256 (the
raw .npy bytes, dtype and shape included) under its path, and the split records that say which
file row is which episode. Regenerating a dataset gives the same content hash whatever changed in
the code, unless the data changed; the manifest's ``provenance`` (package version, git commit) is
informational only.

``dataset_identity`` is what training runs and evaluations record as ``dataset_manifest_sha256``
(the name predates content hashes) and compare. Manifests written before content hashes have no
``content_sha256`` field; their identity stays the sha256 of their bytes, as it was then.
"""

from __future__ import annotations

import hashlib
import json
from typing import Any

CONTENT_KEY = "content_sha256"

# Data first published with a manifest from before content hashes keeps that manifest's sha256 as
# its identity, so runs trained on it match the regenerated data: content sha256 -> identity.
LEGACY_IDENTITIES = {
    # `swarm-data --preset paper --seed 0`: results/replication/data_manifest.json, whose sha256 the
    # committed runs and evaluations under results/ record.
    "f9160d76e298df373b00aca0524b59aa73b8cd49d1b3fc529b1a8c404927d6e4":
        "57ec3f18454b53b1b6e23a56ec53bf292b9f25f03792a3712b8708745126a208",
}


def content_sha256(manifest: dict[str, Any]) -> str:
    """Hex sha256 of the data `manifest` describes: its files' sha256 by path and its splits."""
    content = {"files": {rel: entry["sha256"] for rel, entry in manifest["files"].items()},
               "splits": manifest["splits"]}
    blob = json.dumps(content, sort_keys=True, separators=(",", ":"), allow_nan=False)
    return hashlib.sha256(blob.encode("utf-8")).hexdigest()


def dataset_identity(manifest: dict[str, Any], manifest_bytes: bytes) -> str:
    """The identity runs record for the dataset of `manifest` (read from `manifest_bytes`)."""
    if CONTENT_KEY not in manifest:  # written before content hashes
        return hashlib.sha256(manifest_bytes).hexdigest()
    content = manifest[CONTENT_KEY]
    return LEGACY_IDENTITIES.get(content, content)
