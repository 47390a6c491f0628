"""The run record of `swarm-run` and how to read it back.

Layout of a run folder::

    config.json                  resolved RunConfig, with the WireSpec its messages were written with
    agent.pt                     the deployed weights every robot used (random-init export or a copy)
    pids.json                    router / server / robot process ids (for tests and tooling)
    episodes/episode_EEE.npz     the server's EngineRecord (states, commands, graph, quantities)
    predictions.msgpack          stream of [robot id of the key, raw pred/<robot> message] (recorder)
    robots/<id>.json             per-robot message stats (written by each robot at exit)
    robots/<id>.plans.msgpack    planning controllers: each replan's chosen plan and scores (decision_log)
    planner.pt                   planning controllers: the planner every robot flew (agent.pt is its agent)
    server.json                  server stats (real-time factor, late commands, deaths)
    summary.json                 the summary the launcher printed

``--record summary`` deletes predictions.msgpack once the summary is written, ``--record none``
everything but ``KEPT_BY_NONE`` (``trim_record``); the replay tools refuse such records
(``check_replayable``).

Every file is written atomically or as an append-only stream, so a run that was cut short still
loads: ``load_record`` keeps whatever complete frames exist. A damaged or tampered record loads as
far as it can: an unreadable episode file ends the episode list, an unreadable robot stats file is
skipped (both are listed in ``RunRecord.skipped_files``), a corrupt stream tail is dropped; only a
missing or invalid config.json is an error (ValueError).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import msgpack
import numpy as np

from physics_server.engine_record import RECORD_FIELDS, EngineRecord
from physics_server.observation import ACTIVE_CHANNEL
from swarm_runtime import codec
from swarm_runtime.config import RunConfig
from swarm_runtime.decision_log import load_decisions


@dataclass
class RunRecord:
    """Everything a run left behind, as numpy arrays (see module docstring).

    episodes: per episode a dict of the engine record arrays (positions [T+1, N, 2], ...).
    z_hat: [E, T, N, horizons, tokens, token_width] float32 (the widths of ``config.wire``), NaN
        where a robot made no prediction at that step.
    pred_obs: [E, T, N, obs_width] observation each robot stepped; pred_h: [E, T, N, memory_width]
        its new memory.
    pred_adjacency: [E, T, N, N] bool, neighbours the server reported to robot i at step t.
    pred_used: [E, T, N, N] bool, neighbours whose memory entered robot i's mean at step t.
    skipped_files: files of the record that exist but could not be used, path relative to run_dir
        -> why (the first unreadable episode file, unreadable robot stats files).
    pred_rejected: prediction messages refused (undecodable, outside the run, under another robot's
        key, or a second one of the same robot, episode and step); pred_replayed: those last ones.
    plan_index: [E, T, N] int16 plan robot n chose at replanning step t, -1 where it did not replan
        (always, for a state-only controller); plan_scores: [E, T, N, P] float32 its P scores (NaN
        there); plans_rejected: decision entries that did not fit the run (``decision_log``).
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
    skipped_files: dict[str, str] = field(default_factory=dict)
    pred_replayed: int = 0
    plan_index: np.ndarray | None = None
    plan_scores: np.ndarray | None = None
    plans_rejected: int = 0

    @property
    def predicted(self) -> np.ndarray:
        """[E, T, N] bool: whether robot n published a prediction at step t."""
        return ~np.isnan(self.pred_h[..., 0])

    @property
    def predicted_active(self) -> np.ndarray:
        """[E, T, N] bool: robot n predicted at step t while active (its observation's active bit)."""
        return self.predicted & (np.nan_to_num(self.pred_obs[..., ACTIVE_CHANNEL]) > 0.5)


PREDICTIONS_FILE = "predictions.msgpack"
KEPT_BY_NONE = ("config.json", "summary.json", "router.log", "server.log")
_WRITTEN_BY_A_RUN = ("agent.pt", "planner.pt", "planner_manifest.json", "pids.json", "launch.json", "server.json", "server.prof", PREDICTIONS_FILE,
                     "episodes", "robots")  # all that --record none deletes (nothing a run did not write)


def trim_record(run_dir: Path, mode: str) -> None:
    """Delete what ``--record MODE`` does not keep (``RECORD_MODES``), once summary.json is written."""
    import shutil

    drop = {"full": (), "summary": (PREDICTIONS_FILE,), "none": _WRITTEN_BY_A_RUN}[mode]
    for name in drop:
        path = run_dir / name
        if path.is_dir() and not path.is_symlink():
            shutil.rmtree(path, ignore_errors=True)
        elif path.exists() or path.is_symlink():
            path.unlink(missing_ok=True)


def check_replayable(rec: "RunRecord") -> None:
    """A record written with ``--record summary`` or ``none`` holds no predictions (and ``none`` no
    episodes) for the replay tools: one-line ValueError saying so."""
    run_dir, cfg = rec.run_dir, rec.config
    if cfg.record != "full":
        kept = "no episodes or predictions" if cfg.record == "none" else f"no {PREDICTIONS_FILE}"
        raise ValueError(f"{run_dir} was recorded with --record {cfg.record}: it keeps {kept} to replay; "
                         f"rerun swarm-run with --record full (its summary is in {run_dir / 'summary.json'})")


def read_json(path: Path) -> dict:
    """A JSON file as a dict, {} if it is missing, half written or not a JSON object."""
    try:
        data = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError):  # RecursionError: absurdly nested (tampered) JSON
        return {}
    return data if isinstance(data, dict) else {}


def iter_stream(path: Path):
    """Yield the complete msgpack objects of an append-only stream; reading stops at a torn or
    corrupt tail (including an object too large for the 64 MB buffer), keeping what came before."""
    if not path.exists():
        return
    unpacker = msgpack.Unpacker(raw=False, max_buffer_size=64 * 1024 * 1024)
    with open(path, "rb") as fh:
        while chunk := fh.read(1 << 20):
            try:
                unpacker.feed(chunk)  # BufferFull here: an object larger than the buffer
            except msgpack.UnpackException:
                return
            while True:
                try:
                    yield next(unpacker)
                except StopIteration:
                    break
                except (msgpack.UnpackException, ValueError):
                    return


def _read_config(run_dir: Path) -> RunConfig:
    """The RunConfig of a record; a missing or invalid config.json -> one-line ValueError."""
    path = run_dir / "config.json"
    if not path.is_file():
        raise ValueError(f"{run_dir} is not a swarm-run record (no config.json)")
    try:
        values = json.loads(path.read_text())
    except (OSError, ValueError, RecursionError) as exc:
        raise ValueError(f"{path} is unreadable: not valid JSON ({exc})") from None
    if not isinstance(values, dict):
        raise ValueError(f"{path} is invalid: not a JSON object")
    # from_dict does not check types; these fields size the arrays and hash the messages below,
    # and checking them first names the field instead of a bare comparison TypeError.
    for name in ("robots", "episodes", "steps"):
        value = values.get(name, 1)
        if not isinstance(value, int) or isinstance(value, bool):
            raise ValueError(f"{path} is invalid: {name}={value!r} is not an integer")
    if not isinstance(values.get("run_id", ""), str):
        raise ValueError(f"{path} is invalid: run_id={values['run_id']!r} is not a string")
    try:
        return RunConfig.from_dict(values)
    except (TypeError, ValueError, KeyError) as exc:
        raise ValueError(f"{path} is invalid: {exc}") from None


# Arrays that readers of an episode use (replay, stats.summarize), by shape: T frames, N robots
# (all of them EngineRecord fields, so EngineRecord.load has already required them).
_EPISODE_ARRAYS = {"positions": ("T", "N", 2), "active": ("T", "N"), "utility": ("T",),
                   "quantities": ("T", 10)}


def _load_episode(path: Path, n_robots: int) -> dict[str, np.ndarray]:
    """All arrays of one episode file; unreadable file, missing array or wrong shape -> ValueError."""
    try:
        record = EngineRecord.load(path)  # the server wrote it with EngineRecord.save
    except ValueError as exc:
        raise ValueError(str(exc).replace(f"{path}: ", "")) from None
    arrays = {name: getattr(record, name) for name in RECORD_FIELDS}  # load() requires every field
    frames = arrays["positions"].shape[0] if arrays["positions"].ndim else 0
    if frames < 1:
        raise ValueError(f"positions has shape {arrays['positions'].shape}, expected at least one frame")
    for name, dims in _EPISODE_ARRAYS.items():
        expected = tuple({"T": frames, "N": n_robots}.get(d, d) for d in dims)
        arr = arrays[name]
        if arr.shape != expected:
            raise ValueError(f"{name} has shape {arr.shape}, expected {expected}")
        kind_ok = arr.dtype == bool if name == "active" else np.issubdtype(arr.dtype, np.number)
        if not kind_ok:
            raise ValueError(f"{name} has dtype {arr.dtype}")
    return arrays


def load_record(run_dir: str | Path) -> RunRecord:
    """Read a run folder written by `swarm-run` (complete, cut short or damaged: see module
    docstring); a missing or invalid config.json -> ValueError."""
    run_dir = Path(run_dir)
    cfg = _read_config(run_dir)
    skipped: dict[str, str] = {}
    episodes = []
    if (run_dir / "episodes").exists() and not (run_dir / "episodes").is_dir():
        skipped["episodes"] = "not a folder"
    for e in range(cfg.episodes):
        path = run_dir / "episodes" / f"episode_{e:03d}.npz"
        if not path.exists():
            break
        try:
            episodes.append(_load_episode(path, cfg.robots))
        except ValueError as exc:
            # Episodes are saved in order, so nothing after an unreadable one counts as complete.
            skipped[str(path.relative_to(run_dir))] = str(exc)
            break
    e_n, t_n, n, wire = cfg.episodes, cfg.steps, cfg.robots, cfg.wire
    z_hat = np.full((e_n, t_n, n) + wire.z_shape, np.nan, dtype=np.float32)  # [E, T, N, *z_shape]
    pred_obs = np.full((e_n, t_n, n, wire.obs_width), np.nan, dtype=np.float32)  # [E, T, N, obs_width]
    pred_h = np.full((e_n, t_n, n, wire.memory_width), np.nan, dtype=np.float32)  # [E, T, N, memory_width]
    adjacency = np.zeros((e_n, t_n, n, n), dtype=bool)  # [E, T, N, N]
    used = np.zeros((e_n, t_n, n, n), dtype=bool)  # [E, T, N, N]
    rh = codec.run_hash(cfg.run_id)
    rejected = replayed = 0
    stream_path = run_dir / "predictions.msgpack"
    stream = iter_stream(stream_path)
    if stream_path.exists() and not stream_path.is_file():
        skipped["predictions.msgpack"] = "not a file"
        stream = ()
    for entry in stream:
        # [key sender, payload] (the recorder keeps the key's robot id); a bare payload in older records.
        key_sender, raw = entry if isinstance(entry, list) and len(entry) == 2 else (None, entry)
        try:
            p = codec.decode_prediction(raw, rh, n, spec=wire) if isinstance(raw, bytes) else None
        except codec.MessageRejected:
            p = None
        if (p is None or not (0 <= p.episode < e_n and 0 <= p.step < t_n)
                or (key_sender is not None and key_sender != p.sender)):  # published under another robot's key
            rejected += 1
            continue
        if not np.isnan(pred_h[p.episode, p.step, p.sender, 0]):
            # A robot publishes one prediction per model step: a second one is a replay (the
            # genuine one came first), refused so that it cannot overwrite what the robot predicted.
            rejected += 1
            replayed += 1
            continue
        z_hat[p.episode, p.step, p.sender] = p.z_hat
        pred_obs[p.episode, p.step, p.sender] = p.obs
        pred_h[p.episode, p.step, p.sender] = p.h
        adjacency[p.episode, p.step, p.sender, list(p.neighbors)] = True
        used[p.episode, p.step, p.sender, list(p.used)] = True
    robots = {}
    for path in sorted((run_dir / "robots").glob("*.json")):
        data = read_json(path)
        robot = data.get("robot")
        if not isinstance(robot, int) or isinstance(robot, bool) or not 0 <= robot < n:
            skipped[str(path.relative_to(run_dir))] = f"not robot stats (robot={robot!r})"
            continue
        robots[robot] = data
    plan_index, plan_scores, plans_rejected = load_decisions(run_dir, e_n, t_n, n)
    return RunRecord(run_dir, cfg, episodes, z_hat, pred_obs, pred_h, adjacency, used, rejected,
                     robots, read_json(run_dir / "server.json"), skipped, replayed,
                     plan_index, plan_scores, plans_rejected)
