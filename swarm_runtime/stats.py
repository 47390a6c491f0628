"""Run summary: per-episode closed-loop scores, message counts, latency, prediction agreement and,
for planning controllers, decision agreement (``decision_stats``)."""

from __future__ import annotations

import contextlib
import os
from dataclasses import asdict
from pathlib import Path

import msgpack
import numpy as np

from physics_server.collective import QUANTITY_NAMES, R_COLLIDE
from swarm_runtime import codec
from swarm_runtime.config import FaultConfig
from swarm_runtime.decision_stats import decision_agreement, format_agreement
from swarm_runtime.record import RunRecord
from swarm_runtime.wire_spec import WireSpec

_Q = {name: i for i, name in enumerate(QUANTITY_NAMES)}


PROFILE_ENV = "SWARM_RUN_PROFILE"
"""Set to 1 to cProfile the server (RUN/server.prof) and robot 0 (RUN/robots/0.prof) in wall time,
or to ``cpu`` for the calling thread's CPU time (what a crowded machine's wall time hides)."""


@contextlib.contextmanager
def profiled(path: Path, wanted: bool = True):
    """cProfile the block into ``path`` (pstats format) when ``SWARM_RUN_PROFILE`` is 1 (wall time)
    or ``cpu`` (thread CPU time) and ``wanted``."""
    mode = os.environ.get(PROFILE_ENV)
    if not wanted or mode not in ("1", "cpu"):
        yield
        return
    import cProfile
    import time

    prof = cProfile.Profile(time.thread_time) if mode == "cpu" else cProfile.Profile()
    prof.enable()
    try:
        yield
    finally:
        prof.disable()
        path.parent.mkdir(parents=True, exist_ok=True)
        prof.dump_stats(str(path))


def memory_wire_bytes(spec: WireSpec) -> int:
    """Wire size of one memory message of widths ``spec`` (header + 4 B per memory float)."""
    return len(codec.encode_memory(0xFFFFFFFF, 107, 0, 199, 1_700_000_000_000_000_000,
                                   np.zeros(spec.memory_width, dtype=np.float32), spec=spec))


def prediction_record_bytes(cfg) -> int:
    """Size of ``--record full``'s predictions.msgpack for RunConfig ``cfg``: one entry (the
    recorder's framing around a prediction message with every neighbour slot used) per started
    robot, model step and episode."""
    from physics_server.graphs import MAX_DEGREE

    spec = cfg.wire
    message = codec.encode_prediction(0xFFFFFFFF, 511, 999, 99_999, np.zeros(spec.z_shape, np.float32),
                                      np.zeros(spec.obs_width, np.float32), range(MAX_DEGREE), range(MAX_DEGREE),
                                      np.zeros(spec.memory_width, np.float32), spec=spec)
    entry = len(msgpack.packb([511, message], use_bin_type=True))
    return entry * cfg.episodes * cfg.steps * (cfg.robots - len(cfg.absent))


def prediction_dispersion(z_hat: np.ndarray, mask: np.ndarray) -> float:
    """Mean squared distance of the robots' Z_hat(t+4) to their centroid, per element.

    z_hat: [T, N, horizons, tokens, token_width] (NaN rows allowed where mask is False); mask: [T, N]
    bool.
    Averaged over the steps with at least two predicting robots; NaN if there are none.
    """
    z = z_hat[:, :, -1].reshape(z_hat.shape[0], z_hat.shape[1], -1)  # [T, N, tokens * token_width]: t+4
    values = []
    for t in range(z.shape[0]):
        rows = z[t, mask[t]]  # [n_t, tokens * token_width]
        if len(rows) >= 2:
            values.append(float(((rows - rows.mean(axis=0)) ** 2).mean()))
    return float(np.mean(values)) if values else float("nan")


def prediction_spread(z_hat: np.ndarray, mask: np.ndarray) -> float:
    """The dispersion's reference: mean squared distance of every counted Z_hat(t+4) of the episode
    (all steps and robots) to their common centroid, per element; NaN with fewer than two.

    z_hat: [T, N, horizons, tokens, token_width]; mask: [T, N] bool, as for ``prediction_dispersion``.
    A dispersion near it means the robots agree no better than two predictions drawn from anywhere
    in the episode; near 0, that they agree at each step.
    """
    rows = z_hat[:, :, -1].reshape(z_hat.shape[0], z_hat.shape[1], -1)[mask]  # [counted, tokens * token_width]
    if len(rows) < 2:
        return float("nan")
    return float(((rows - rows.mean(axis=0)) ** 2).mean())


NEAR_COLLISION_FACTOR = 2.0
"""A near collision: two active robots closer than this many collision radii (``R_COLLIDE``)."""


def near_collision_frames(positions: np.ndarray, active: np.ndarray,
                          radius: float = NEAR_COLLISION_FACTOR * R_COLLIDE) -> int:
    """Frames at which some pair of active robots is closer than ``radius`` (arena units).

    positions: [T+1, N, 2] arena units; active: [T+1, N] bool.
    """
    from scipy.spatial.distance import pdist

    return int(sum(1 for xy, on in zip(positions, active) if on.sum() >= 2 and pdist(xy[on]).min() < radius))


def configured_loss_rate(fault: FaultConfig) -> float:
    """The share of memory messages the fault model drops in the long run: ``loss_prob``, or with
    ``burst`` the Gilbert-Elliott chain's stationary mix of its good and bad states' drop rates."""
    if not fault.burst:
        return float(fault.loss_prob)
    to_bad, to_good = fault.ge_p_good_bad, fault.ge_p_bad_good
    bad_share = to_bad / (to_bad + to_good) if to_bad + to_good > 0 else 0.0
    return float(bad_share * fault.ge_loss_bad + (1.0 - bad_share) * fault.ge_loss_good)


def _ratio(numerator: float, denominator: float) -> float | None:
    return numerator / denominator if denominator and np.isfinite(denominator) else None


def summarize(rec: RunRecord) -> dict:
    """The summary dict the launcher prints and writes to summary.json."""
    cfg = rec.config
    episodes = []
    for e, ep in enumerate(rec.episodes):
        q = ep["quantities"]  # [T+1, 10]
        active = ep["active"]  # [T+1, N]
        dispersion = prediction_dispersion(rec.z_hat[e], rec.predicted_active[e])
        spread = prediction_spread(rec.z_hat[e], rec.predicted_active[e])
        episodes.append({
            "episode": e, "frames": int(q.shape[0]),
            "utility": float(np.mean(ep["utility"])),
            "utility_final": float(ep["utility"][-1]),
            "task_score": float(np.mean(q[:, _Q["task_score"]])),
            "connectivity": float(np.mean(q[:, _Q["connectivity"]])),
            "collision_fraction": float(np.mean(q[:, _Q["collision_fraction"]])),
            "collision_frames": int(np.sum(q[:, _Q["collision_fraction"]] > 0)),
            "near_collision_frames": near_collision_frames(ep["positions"], active),
            "inactive_robots_at_end": np.flatnonzero(~active[-1]).tolist(),
            "prediction_dispersion": dispersion,
            "prediction_spread": spread,
            "prediction_relative_dispersion": _ratio(dispersion, spread),
        })
    totals = {k: 0 for k in ("received", "delivered", "dropped", "late", "used", "ignored")}
    sent = 0
    rejected: dict[str, int] = {}
    latencies = []
    wait_timeouts = 0
    model_steps = 0
    for st in rec.robots.values():
        sent += st.get("sent", 0)
        model_steps += st.get("model_steps", 0)
        wait_timeouts += st.get("wait_timeouts", 0)
        for link in st.get("links", {}).values():
            for k in totals:
                totals[k] += link.get(k, 0)
        for reason, count in st.get("rejected", {}).items():
            rejected[reason] = rejected.get(reason, 0) + count
        latencies.extend(st.get("latency_us", []))
    for reason, count in rec.server.get("rejected", {}).items():
        rejected[reason] = rejected.get(reason, 0) + count
    if rec.plan_index is not None and (rec.plan_index >= 0).any():
        # Active as the robot observed itself at that step (the prediction's observation).
        per_episode, overall = decision_agreement(rec.plan_index, rec.predicted_active)
        for ep in episodes:
            ep["decision_agreement"] = per_episode[ep["episode"]]
    else:
        overall = None
    agent_steps = agent_step_check(rec.robots)
    wire = memory_wire_bytes(cfg.wire)
    lat = np.asarray(latencies, dtype=np.float64) / 1000.0  # ms
    srv = rec.server
    expected = srv.get("expected_commands", 0)
    silent = sorted(set(range(cfg.robots)) - set(rec.robots))
    # Robots report how many predictions they published (one per model step); a robot that was
    # killed wrote no stats, so only the reporting robots' recorded predictions are compared.
    reporting = sorted(i for i in rec.robots if 0 <= i < cfg.robots)
    recorded = int(rec.predicted[..., reporting].sum()) if reporting else 0
    summary = {
        "run_id": cfg.run_id, "record": cfg.record, "robots": cfg.robots, "faults": cfg.faults, "clock": cfg.clock,
        "fault_overrides": _fault_overrides(cfg), "task": cfg.task, "graph": cfg.graph, "controller": cfg.controller,
        "episodes_completed": len(srv.get("episodes_done", [])), "episodes": episodes,
        "messages": dict(totals, sent=sent, rejected=sum(rejected.values()), rejected_by_reason=rejected,
                         predictions_rejected=rec.pred_rejected, predictions_replayed=rec.pred_replayed,
                         loss_rate=_ratio(totals["dropped"], totals["received"]),
                         loss_rate_configured=configured_loss_rate(cfg.fault)),
        "predictions": {"published": model_steps, "recorded": recorded},
        "decision_agreement": overall,
        "plan_decisions_rejected": rec.plans_rejected,
        "agent_steps": agent_steps,
        "memory_wire_bytes": wire,
        "payload_bytes_per_edge_per_step": wire * sent / model_steps if model_steps else 0.0,
        "memory_latency_ms": {"p50": float(np.percentile(lat, 50)) if lat.size else None,
                              "p99": float(np.percentile(lat, 99)) if lat.size else None,
                              "samples": int(lat.size)},
        "lockstep_wait_timeouts": wait_timeouts,
        # Same seed -> same record holds for lockstep runs in which no deadline passed and nobody
        # died or failed to start (--absent robots are chosen, not timed): those depend on timing.
        "repeatable": (cfg.clock == "lockstep" and wait_timeouts == 0 and not srv.get("missing_commands", 0)
                       and not srv.get("deaths") and not set(srv.get("never_started", [])) - set(cfg.absent)
                       and not srv.get("late_starts") and not srv.get("aborted")
                       and not agent_steps["unfinished"]
                       and len(srv.get("episodes_done", [])) == cfg.episodes),
        "real_time_factor": srv.get("real_time_factor"),
        "wall_s": srv.get("wall_s"), "startup_s": srv.get("startup_s"),
        "late_command_share": srv.get("missing_commands", 0) / expected if expected else None,
        "commands": {"expected": expected, "missing": srv.get("missing_commands", 0),
                     "late": srv.get("late_commands", 0)},
        "step_overruns": srv.get("step_overruns"),
        "dead_robots": srv.get("deaths", {}), "never_started": srv.get("never_started", []),
        "late_starts": srv.get("late_starts", {}),
        "robots_without_stats": silent, "aborted": srv.get("aborted", ""),
    }
    return summary


def agent_step_check(robots: dict[int, dict]) -> dict:
    """Whether every model-step state a robot took ended in an agent step or a counted skip: the
    reporting robots' states (pre-episode rounds left out), model steps, skips, and the states
    that ended in neither (``unfinished``; per robot in ``unfinished_by_robot``). A robot whose
    stats lack a count (or hold a non-integer) is left out of the check."""
    keys = ("states", "pre_episode_states", "model_steps", "skipped")
    out = {"states": 0, "model_steps": 0, "skipped": 0, "unfinished": 0, "unfinished_by_robot": {}}
    for robot, st in sorted(robots.items()):
        values = [st.get(k) for k in keys]
        if not all(isinstance(v, int) and not isinstance(v, bool) for v in values):
            continue
        states, pre_episode, model_steps, skipped = values
        out["states"] += states - pre_episode
        out["model_steps"] += model_steps
        out["skipped"] += skipped
        unfinished = states - pre_episode - model_steps - skipped
        if unfinished:
            out["unfinished"] += unfinished
            out["unfinished_by_robot"][str(robot)] = unfinished
    return out


def _fault_overrides(cfg) -> dict:
    """The fault parameters that flags set away from the ``--faults`` preset's values."""
    preset = asdict(FaultConfig.preset(cfg.faults))
    return {k: v for k, v in asdict(cfg.fault).items() if preset[k] != v}


SUMMARY_DOC = "docs/runtime.md"
"""Where every figure of the printed summary is defined (its "Summary" table)."""


def _percent(share: float | None) -> str:
    return "n/a" if share is None else f"{100 * share:.1f} %"


def _episode_lines(ep: dict, model_dt_s: float) -> list[str]:
    """The two lines of one episode: closed-loop scores, then the robots' prediction agreement."""
    frames = ep["frames"]
    lines = [f"  episode {ep['episode']} ({frames} frames, {(frames - 1) * model_dt_s:.1f} s): "
             f"utility mean {ep['utility']:+.3f} over the frames, final {ep.get('utility_final', float('nan')):+.3f} "
             f"(at most 1); task score mean {ep['task_score']:.3f} (0-1); connectivity mean "
             f"{ep['connectivity']:.3f} (share of robots in the largest group); collisions mean "
             f"{ep['collision_fraction']:.3f} (share of robots in contact; {ep['collision_frames']} frames with any)"
             + (f"; inactive at end {ep['inactive_robots_at_end']}" if ep["inactive_robots_at_end"] else "")]
    relative, spread = ep.get("prediction_relative_dispersion"), ep.get("prediction_spread", float("nan"))
    reference = ("" if relative is None else
                 f" = {relative:.2f} of the episode's prediction spread {spread:.3g} (0: the robots agree at "
                 f"every step; 1: no closer than predictions from anywhere in the episode)")
    lines.append(f"  episode {ep['episode']} predictions of Z(t+4): dispersion {ep['prediction_dispersion']:.3g} "
                 f"(mean squared distance to the step's centroid, per element){reference}")
    if ep.get("decision_agreement") is not None:
        lines.append(f"  episode {ep['episode']} plans: {format_agreement(ep['decision_agreement'])}")
    return lines


def format_summary(s: dict, model_dt_s: float = 0.1) -> str:
    """Human-readable multi-line summary: each figure with its unit and meaning (defined in
    ``SUMMARY_DOC``)."""
    overrides = s["fault_overrides"]
    faults = s["faults"] + (" (" + ", ".join(f"{k}={v}" for k, v in overrides.items()) + ")" if overrides else "")
    lines = [f"run {s['run_id']}: {s['robots']} robots, task={s['task']}, graph={s['graph']}, "
             f"controller={s['controller']}, faults={faults}, clock={s['clock']}, "
             f"{s['episodes_completed']} episode(s) completed"]
    for ep in s["episodes"]:
        lines.extend(_episode_lines(ep, model_dt_s))
    m = s["messages"]
    per_message = f"{m['received'] / m['sent']:.2f} per message sent" if m["sent"] else "none sent"
    rejected = f" {m['rejected_by_reason']}" if m["rejected_by_reason"] else ""
    lines.append(f"  memory messages: sent {m['sent']} (one per robot and model step, unless inactive or skipping); received "
                 f"{m['received']} (counted per edge: one memory sent reaches each robot listening to its "
                 f"sender, {per_message}); dropped {m['dropped']} by the fault model = loss "
                 f"{_percent(m.get('loss_rate'))} of received (configured {_percent(m.get('loss_rate_configured'))}); "
                 f"delivered {m['delivered']}, of which late {m['late']}; rejected {m['rejected']}{rejected}")
    p = s["predictions"]
    if p["recorded"] < p["published"]:
        note = "  (the record is incomplete)"
    elif p["recorded"] > p["published"]:
        note = "  (more than the reporting robots published: some robots wrote no stats)"
    else:
        note = ""
    lines.append(f"  predictions recorded {p['recorded']} of {p['published']} published "
                 f"(one per robot and model step){note}")
    if s.get("decision_agreement") is not None:
        lines.append(f"  plans over every episode: {format_agreement(s['decision_agreement'])}"
                     + (f"; {s['plan_decisions_rejected']} decision entries rejected"
                        if s.get("plan_decisions_rejected") else ""))
    steps = s.get("agent_steps", {})
    if steps.get("unfinished"):
        lines.append(f"  agent steps: {steps['unfinished']} of {steps['states']} states taken ended in neither a "
                     f"model step nor a counted skip (per robot {steps['unfinished_by_robot']}): the robots were "
                     f"stopped while their agent steps lagged behind their commands")
    lat = s["memory_latency_ms"]
    if lat["p50"] is not None:
        lines.append(f"  memory latency (sent to received) p50 {lat['p50']:.2f} ms, p99 {lat['p99']:.2f} ms; "
                     f"{s['memory_wire_bytes']} B per memory message, "
                     f"{s['payload_bytes_per_edge_per_step']:.0f} B per edge per step")
    rtf, share = s["real_time_factor"], s["late_command_share"]
    cmd = s.get("commands", {})
    if s["clock"] == "realtime":
        lines.append(f"  real-time factor {'n/a' if rtf is None else f'{rtf:.3f}'} (simulated / wall time), late commands "
                     f"{'n/a' if share is None else f'{100 * share:.2f} %'}, server step overruns {s['step_overruns']}")
    else:
        missing = (f", commands missing at the deadline {cmd['missing']} of {cmd['expected']}"
                   if cmd.get("missing") else "")
        timing = "" if s["repeatable"] else " (not repeatable: the record depends on timing, not only on the seed)"
        lines.append(f"  lockstep speed {'n/a' if rtf is None else f'{rtf:.2f}x'} real time (simulated / wall time), "
                     f"wait timeouts {s['lockstep_wait_timeouts']}{missing}{timing}")
    if s["aborted"]:
        lines.append(f"  run aborted: {s['aborted']}")
    if s["dead_robots"]:
        lines.append(f"  robots that died (inactive from then on): {s['dead_robots']}")
    if s["never_started"]:
        lines.append(f"  robots that never started: {s['never_started']}")
    if s.get("late_starts"):
        lines.append(f"  robots that came up after the start-up timeout (inactive until the next episode): "
                     f"{s['late_starts']}")
    silent = [i for i in s.get("robots_without_stats", []) if i not in s["never_started"]]
    if silent:
        lines.append(f"  robots that wrote no stats (killed?): {silent}")
    lines.append(f"  every figure is defined in {SUMMARY_DOC} (\"Summary\")")
    return "\n".join(lines)
