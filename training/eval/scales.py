"""The fixed scales s_d of the accuracy endpoint (paper equation 8), looked up in one place."""

from __future__ import annotations

from typing import Any

import numpy as np


def fixed_scales(manifest_config: dict[str, Any]) -> np.ndarray:
    """``[10]`` float64: the scale of each collective quantity in the world that a dataset
    manifest's ``config`` names (``physics_server.worlds``; a config without a world is v1's)."""
    from physics_server.worlds import get_world
    from training.data.config import LEGACY_WORLD

    if not isinstance(manifest_config, dict):
        raise TypeError(f"fixed_scales needs the manifest's config mapping, got {type(manifest_config).__name__}")
    return get_world(manifest_config.get("world", LEGACY_WORLD)).scales()  # a fresh copy
