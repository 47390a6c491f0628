"""Export a `swarm-run` record to MCAP for Foxglove: ``python -m swarm_runtime.replay RUN --out run.mcap``.

Every saved episode, one message per frame on each frame channel (mcap_schemas.CHANNELS: robot
positions, velocities, communication links, swarm metrics, a 3-D scene) and one per model step with
predictions; the run's config as the ``run`` metadata record. Log times are the simulation clock:
frame f of an episode at f model steps (0.1 s each) after its first frame, and each episode starts
one model step after the previous one's last frame, so that one file plays the episodes in order.
"""

from __future__ import annotations

import json
from collections import Counter
from pathlib import Path
from typing import IO, Iterator

import numpy as np

from swarm_common.atomic import atomic_write
from swarm_runtime.foxglove_messages import (MODEL_STEP_NS, active_links, frame_messages, predictions_message,
                                             robot_colours, run_metadata)
from swarm_runtime.mcap_schemas import CHANNELS


def export_mcap(run_dir: str | Path, out: str | Path, *, z_hat: bool = False) -> Path:
    """Write the record in ``run_dir`` to ``out`` (an .mcap file, written atomically) and return its
    path; ``z_hat`` also puts each robot's whole prediction on /predictions. An unreadable record,
    one without a saved episode or an ``out`` that is a folder -> one-line ValueError."""
    from swarm_runtime.record import check_replayable, load_record
    from swarm_runtime.replay import checked_out_path

    out = checked_out_path(Path(out), ".mcap")
    rec = load_record(run_dir)
    check_replayable(rec)
    if not rec.episodes:
        why = "".join(f"; {name}: {reason}" for name, reason in rec.skipped_files.items())
        raise ValueError(f"{run_dir} holds no saved episode{why}")
    atomic_write(out, lambda handle: write_mcap(rec, handle, z_hat=z_hat))
    return out


def write_mcap(rec, stream: IO[bytes], *, z_hat: bool = False) -> None:
    """Write the MCAP file of ``rec`` (a RunRecord) to the binary ``stream``."""
    from mcap.well_known import MessageEncoding, SchemaEncoding
    from mcap.writer import CompressionType, Writer

    writer = Writer(stream, compression=CompressionType.ZSTD)
    writer.start(profile="", library="csjepa-swarm mcap_export")
    writer.add_metadata("run", run_metadata(rec.config, episodes=len(rec.episodes),
                                            frames=sum(ep["positions"].shape[0] for ep in rec.episodes)))
    channel_ids: dict[str, int] = {}
    sequence: Counter = Counter()
    for topic, log_time_ns, message in record_messages(rec, z_hat=z_hat):
        if topic not in channel_ids:  # a channel appears with its first message
            channel = CHANNELS[topic]
            schema_id = writer.register_schema(channel.schema_name, SchemaEncoding.JSONSchema, channel.schema_bytes())
            channel_ids[topic] = writer.register_channel(topic, MessageEncoding.JSON, schema_id)
        data = json.dumps(message, allow_nan=False, separators=(",", ":")).encode()
        writer.add_message(channel_ids[topic], log_time=log_time_ns, data=data, publish_time=log_time_ns,
                           sequence=sequence[topic])
        sequence[topic] += 1
    writer.finish()


def record_messages(rec, *, z_hat: bool = False) -> Iterator[tuple[str, int, dict]]:
    """(topic, log time in ns, message) of every saved episode, in log-time order."""
    colours = robot_colours(rec.config.robots)
    start_frame = 0
    for e, ep in enumerate(rec.episodes):
        frames = ep["positions"].shape[0]
        for f in range(frames):
            t_ns = (start_frame + f) * MODEL_STEP_NS
            active = ep["active"][f]  # [N]
            for topic, message in frame_messages(
                    e, f, t_ns, positions=ep["positions"][f], altitude_m=ep["altitude_m"][f],
                    velocities=ep["velocities"][f], active=active, links=active_links(ep["adjacency"][f], active),
                    utility=ep["utility"][f], quantities=ep["quantities"][f], colours=colours):
                yield topic, t_ns, message
            if f < rec.z_hat.shape[1] and rec.predicted[e, f].any():
                yield "/predictions", t_ns, predictions_message(
                    e, f, t_ns, predicted=rec.predicted[e, f], counted=rec.predicted_active[e, f],
                    z_hat=rec.z_hat[e, f], neighbours=[np.flatnonzero(row) for row in rec.pred_adjacency[e, f]],
                    used=[np.flatnonzero(row) for row in rec.pred_used[e, f]], with_z_hat=z_hat)
        start_frame += frames + 1  # the next episode's frame 0 one model step after this one's last
