"""The run record of `swarm-run` and how to read it back.

Layout of a run folder::

    config.json                  resolved RunConfig
    agent.pt                     the deployed weights every robot used (random-init export or a copy)
    pids.json                    router / server / robot process ids (for tests and tooling)
    episodes/episode_EEE.npz     the server's EngineRecord (states, commands, graph, quantities)
    predictions.msgpack          stream of the robots' raw pred/<robot> messages (recorder)
    robots/<id>.json             per-robot message stats (written by each robot at exit)
    server.json                  server stats (real-time factor, late commands, deaths)
    summary.json                 the summary the launcher printed

Every file is written atomically or as an append-only stream, so a run that was cut short still
loads: ``load_record`` keeps whatever complete frames exist.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from swarm_runtime import codec
from swarm_runtime.config import RunConfig


@dataclass
class RunRecord:
    """Everything a run left behind, as numpy arrays (see module docstring).

    episodes: per episode a dict of the engine record arrays (positions [T+1, N, 2], ...).
    z_hat: [E, T, N, 2, 17, 65] float32, NaN where a robot made no prediction at that step.
    pred_obs: [E, T, N, 10] observation each robot stepped; pred_h: [E, T, N, 64] its new memory.
    pred_adjacency: [E, T, N, N] bool, neighbours the server reported to robot i at step t.
    pred_used: [E, T, N, N] bool, neighbours whose memory entered robot i's mean at step t.
    """

    run_dir: Path
    config: RunConfig
    episodes: list[dict[str, np.ndarray]]
    z_hat: np.ndarray
    pred_obs: np.ndarray
    pred_h: np.ndarray
    pred_adjacency: np.ndarray
    pred_used: np.ndarray
    pred_rejected: int
    robots: dict[int, dict] = field(default_factory=dict)
    server: dict = field(default_factory=dict)

    @property
    def predicted(self) -> np.ndarray:
        """[E, T, N] bool: whether robot n published a prediction at step t."""
        return ~np.isnan(self.pred_h[..., 0])

    @property
    def predicted_active(self) -> np.ndarray:
        """[E, T, N] bool: robot n predicted at step t while active (its observation's active bit)."""
        return self.predicted & (np.nan_to_num(self.pred_obs[..., 6]) > 0.5)


def read_json(path: Path) -> dict:
    """A JSON file as a dict, {} if it is missing or half written."""
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError):
        return {}


def write_json_atomic(path: Path, data: dict, indent: int | None = None) -> None:
    """Write ``data`` as JSON to ``path`` via a temporary file and a rename: a reader (or a run cut
    short mid-write) sees the old file or the new one, never half of one."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(".tmp")
    tmp.write_text(json.dumps(data, indent=indent))
    os.replace(tmp, path)


def iter_stream(path: Path):
    """Yield the complete msgpack objects of an append-only stream (a torn tail is skipped)."""
    if not path.exists():
        return
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=64 * 1024 * 1024)
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            unpacker.feed(chunk)
            while True:
                try:
                    yield next(unpacker)
                except StopIteration:
                    break
                except (msgpack.ExtraData, msgpack.FormatError, msgpack.StackError, ValueError):
                    return


def load_record(run_dir: str | Path) -> RunRecord:
    """Read a run folder written by `swarm-run` (complete or cut short)."""
    run_dir = Path(run_dir)
    cfg_dict = read_json(run_dir / "config.json")
    if not cfg_dict:
        raise ValueError(f"{run_dir} is not a swarm-run record (no config.json)")
    cfg = RunConfig.from_dict(cfg_dict)
    episodes = []
    for e in range(cfg.episodes):
        path = run_dir / "episodes" / f"episode_{e:03d}.npz"
        if not path.exists():
            break
        with np.load(path) as data:
            episodes.append({k: data[k] for k in data.files})
    e_n, t_n, n = cfg.episodes, cfg.steps, cfg.robots
    z_hat = np.full((e_n, t_n, n) + codec.Z_SHAPE, np.nan, dtype=np.float32)  # [E, T, N, 2, 17, 65]
    pred_obs = np.full((e_n, t_n, n, codec.OBS_DIM), np.nan, dtype=np.float32)  # [E, T, N, 10]
    pred_h = np.full((e_n, t_n, n, codec.MEMORY_DIM), np.nan, dtype=np.float32)  # [E, T, N, 64]
    adjacency = np.zeros((e_n, t_n, n, n), dtype=bool)  # [E, T, N, N]
    used = np.zeros((e_n, t_n, n, n), dtype=bool)  # [E, T, N, N]
    rh = codec.run_hash(cfg.run_id)
    rejected = 0
    for raw in iter_stream(run_dir / "predictions.msgpack"):
        try:
            p = codec.decode_prediction(raw, rh, n) if isinstance(raw, bytes) else None
        except codec.MessageRejected:
            p = None
        if p is None or not (0 <= p.episode < e_n and 0 <= p.step < t_n):
            rejected += 1
            continue
        z_hat[p.episode, p.step, p.sender] = p.z_hat
        pred_obs[p.episode, p.step, p.sender] = p.obs
        pred_h[p.episode, p.step, p.sender] = p.h
        adjacency[p.episode, p.step, p.sender, list(p.neighbors)] = True
        used[p.episode, p.step, p.sender, list(p.used)] = True
    robots = {}
    for path in sorted((run_dir / "robots").glob("*.json")):
        data = read_json(path)
        if data:
            robots[int(data["robot"])] = data
    return RunRecord(run_dir, cfg, episodes, z_hat, pred_obs, pred_h, adjacency, used, rejected,
                     robots, read_json(run_dir / "server.json"))
