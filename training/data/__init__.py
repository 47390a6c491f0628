"""Datasets of point-mass swarm episodes: config, writer (`swarm-data`) and lazy reader.

`open_dataset(DIR) -> Dataset`; `Dataset.split(name) -> Split`; `Split.load(i) -> Episode`
(docs/contracts.md, on-disk layout in docs/data_format.md).
"""

from training.data.config import SPLIT_NAMES, ConfigError, DataConfig, SplitSpec, paper, preset, smoke
from training.data.manifest import EpisodeMeta, episode_seed, plan_episodes, plan_splits
from training.data.reader import Dataset, DatasetError, Episode, Split, open_dataset

__all__ = [
    "SPLIT_NAMES",
    "ConfigError",
    "DataConfig",
    "Dataset",
    "DatasetError",
    "Episode",
    "EpisodeMeta",
    "Split",
    "SplitSpec",
    "episode_seed",
    "open_dataset",
    "paper",
    "plan_episodes",
    "plan_splits",
    "preset",
    "smoke",
]
