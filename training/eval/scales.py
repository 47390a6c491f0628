"""The fixed scales s_d of the accuracy endpoint (paper equation 8), looked up in one place."""

from __future__ import annotations

from typing import Any

import numpy as np


def fixed_scales(manifest_config: dict[str, Any]) -> np.ndarray:
    """``[10]`` float64: the scale of each collective quantity for the world that a dataset
    manifest's ``config`` describes. Every world uses ``physics_server.collective.QUANTITY_SCALES``."""
    from physics_server.collective import QUANTITY_SCALES

    if not isinstance(manifest_config, dict):
        raise TypeError(f"fixed_scales needs the manifest's config mapping, got {type(manifest_config).__name__}")
    return np.array(QUANTITY_SCALES, dtype=np.float64)  # a copy: callers may not edit the shared table
