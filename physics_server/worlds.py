"""Named worlds: the settings the paper leaves open, fixed together under one name.

A world is the point-mass configuration its episodes are drawn with (speed scale, layouts, gains,
drop-outs, kicks, within-episode regime switches) plus the fixed scales s_d of the accuracy
endpoint read in it. Datasets record their world (``DataConfig.world``), the Crazyflie engine
takes its speed scale from it (``EngineConfig.v_ref``), evaluation its scales. See docs/world.md.

- ``v1``: the world of the first replication (results/replication/): cruise 0.30 m/s, one regime
  per episode. Its future is almost its present and its labels vary mostly between episodes.
- ``v2``: cruise 1.5 m/s, two to four regime switches per episode (a new layout regime's gains)
  and compact layouts 0.16 apart, chosen by the method-free criteria of docs/worlds.md; the default.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np

from physics_server.collective import QUANTITY_NAMES, QUANTITY_SCALES
from physics_server.pointmass_config import PointMassConfig


@dataclass(frozen=True)
class World:
    """One named world: its point-mass configuration and the fixed scales of its endpoint."""

    name: str
    pointmass: PointMassConfig
    quantity_scales: tuple[float, ...]  # s_d per quantity, QUANTITY_NAMES order
    scale_rule: str  # how the scales were fixed (read by no method)

    def __post_init__(self) -> None:
        if len(self.quantity_scales) != len(QUANTITY_NAMES) or min(self.quantity_scales) <= 0:
            raise ValueError(f"world {self.name}: need {len(QUANTITY_NAMES)} positive quantity scales")

    @property
    def v_ref(self) -> float:
        """Arena units per second of one normalised velocity unit."""
        return self.pointmass.v_ref

    def scales(self) -> np.ndarray:
        """The fixed scales [10] as float64."""
        return np.asarray(self.quantity_scales, dtype=np.float64)


def label_std_scales(labels: np.ndarray) -> tuple[float, ...]:
    """The scale rule of world v2: each quantity's population standard deviation over every frame
    of ``labels [..., 10]`` (the paper train split's), rounded to 2 significant digits."""
    std = np.asarray(labels, dtype=np.float64).reshape(-1, len(QUANTITY_NAMES)).std(axis=0)  # [10]
    if not np.all(std > 0):
        raise ValueError("a quantity is constant over these labels: it has no spread to scale by")
    return tuple(float(f"{s:.2g}") for s in std)


V1 = World(
    name="v1",
    pointmass=PointMassConfig(),
    quantity_scales=tuple(float(s) for s in QUANTITY_SCALES),
    scale_rule="physical judgement per quantity (physics_server.collective.QUANTITY_SCALES)",
)

V2 = World(
    name="v2",
    pointmass=replace(PointMassConfig(), v_ref=0.15, regime_switches=(2, 4), layout_spacing=0.16),
    quantity_scales=(0.28, 0.27, 0.14, 0.063, 0.22, 0.22, 0.15, 0.035, 0.12, 0.29),
    scale_rule="label standard deviation over the frames of the paper train split, 2 significant digits",
)

WORLDS: dict[str, World] = {w.name: w for w in (V1, V2)}
DEFAULT_WORLD = "v2"


def get_world(name: str) -> World:
    """The world called ``name``; ValueError (one line, listing the known ones) otherwise."""
    try:
        return WORLDS[name]
    except KeyError:
        raise ValueError(f"unknown world {name!r} (known: {', '.join(WORLDS)})") from None
