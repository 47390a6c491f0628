"""Per-episode randomisation of the point-mass world, each episode from its own Generator.

``draw_episode`` draws every random choice of one episode: initial layout (flock / mill / split /
scatter) with its gain scales, law gains, task gain, targets, the static graph, robot dropouts
(and rejoins), velocity kicks and process noise. The order of the draws is part of the dataset's
reproducibility: changing it changes every episode. See docs/world.md.
"""

from __future__ import annotations

import numpy as np

from physics_server.flocking import FlockingGains
from physics_server.pointmass_config import LAYOUT_GAIN_SCALES, LAYOUTS, PointMassConfig


def _initial_layout(layout: str, n: int, task: str, cfg: PointMassConfig,
                    rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Initial positions and velocities [N, 2] of one episode."""
    # Flocking cruises along +x, so it starts in the left part of the arena.
    x_range = (0.15, 0.45) if task == "flocking" else (0.25, 0.75)
    centre = np.array([rng.uniform(*x_range), rng.uniform(0.25, 0.75)])  # [2]
    speed = rng.uniform(*cfg.initial_speed_range, size=n)  # [N]
    radius = np.clip(cfg.layout_spacing * np.sqrt(n) * 0.6, 0.05, 0.3)
    ang = rng.uniform(0.0, 2 * np.pi, size=n)  # [N]
    if layout == "flock":
        r = radius * np.sqrt(rng.uniform(size=n))  # [N]
        pos = centre + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
        heading = rng.uniform(0.0, 2 * np.pi) + rng.normal(0.0, 0.4, size=n)  # [N]
    elif layout == "mill":
        ring = min(max(radius * 1.5, 0.1), 0.3)  # outer radius of the annulus
        centre = np.clip(centre, ring + 0.05, 1.0 - ring - 0.05)  # keep the ring in the arena
        r = rng.uniform(0.6, 1.0, size=n) * ring  # [N]
        pos = centre + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1)
        heading = ang + rng.choice([-1.0, 1.0]) * np.pi / 2 + rng.normal(0.0, 0.2, size=n)
    elif layout == "split":
        axis_ang = rng.uniform(0.0, 2 * np.pi)
        axis = np.array([np.cos(axis_ang), np.sin(axis_ang)])  # [2]
        side = np.where(rng.uniform(size=n) < 0.5, -1.0, 1.0)  # [N]
        r = 0.6 * radius * np.sqrt(rng.uniform(size=n))  # [N]
        pos = (centre + side[:, None] * (0.6 * radius + 0.03) * axis
               + r[:, None] * np.stack([np.cos(ang), np.sin(ang)], axis=-1))
        spread = rng.uniform(0.0, 0.8)
        heading = axis_ang + np.where(side > 0, 0.0, np.pi) + side * spread + rng.normal(0, 0.2, n)
    elif layout == "scatter":
        pos = rng.uniform(0.1, 0.9, size=(n, 2))
        heading = ang
    else:
        raise ValueError(f"unknown layout {layout!r}; known: {', '.join(LAYOUTS)}")
    vel = speed[:, None] * np.stack([np.cos(heading), np.sin(heading)], axis=-1)  # [N, 2]
    return np.clip(pos, 0.02, 0.98), vel


def _episode_gains(cfg: PointMassConfig, layout: str, rng: np.random.Generator) -> np.ndarray:
    """Law gains [4] of one episode: uniform in the ranges times the layout's scales, or exactly
    nominal with probability nominal_gain_prob."""
    ranges = np.array([cfg.alignment_range, cfg.cohesion_range, cfg.separation_range,
                       cfg.cruise_range])  # [4, 2]
    drawn = rng.uniform(ranges[:, 0], ranges[:, 1]) * np.array(LAYOUT_GAIN_SCALES[layout][:4])
    if rng.uniform() < cfg.nominal_gain_prob:
        return FlockingGains().as_array().astype(np.float64)
    return drawn


def _dropout_schedule(cfg: PointMassConfig, n: int, steps: int,
                      rng: np.random.Generator) -> np.ndarray:
    """Active flags [T, N] of one episode: some robots drop out at a random frame, may rejoin."""
    active = np.ones((steps, n), dtype=bool)
    max_drop = int(np.floor(cfg.dropout_max_fraction * n))
    if max_drop < 1 or rng.uniform() >= cfg.dropout_episode_prob:
        return active
    who = rng.choice(n, size=int(rng.integers(1, max_drop + 1)), replace=False)  # [D]
    start = rng.integers(steps // 20, max(steps - steps // 20, steps // 20 + 1), size=len(who))
    back = np.where(rng.uniform(size=len(who)) < cfg.rejoin_prob,
                    start + rng.integers(steps // 10, steps // 2 + 1, size=len(who)), steps)  # [D]
    frames = np.arange(steps)[:, None]  # [T, 1]
    active[:, who] = ~((frames >= start[None, :]) & (frames < back[None, :]))  # [T, D]
    return active


def _kick_schedule(cfg: PointMassConfig, n: int, steps: int,
                   rng: np.random.Generator) -> np.ndarray:
    """Velocity kicks [T, N, 2] of one episode: random subsets pushed together in one direction."""
    kicks = np.zeros((steps, n, 2))
    if rng.uniform() >= cfg.kick_episode_prob:
        return kicks
    for _ in range(int(rng.integers(1, cfg.kick_max_count + 1))):
        t = int(rng.integers(steps // 10, max(steps - steps // 10, steps // 10 + 1)))
        size = max(1, int(round(rng.uniform(*cfg.kick_fraction_range) * n)))
        who = rng.choice(n, size=size, replace=False)
        ang = rng.uniform(0.0, 2 * np.pi)
        kicks[t, who] += rng.uniform(*cfg.kick_speed_range) * np.array([np.cos(ang), np.sin(ang)])
    return kicks


def _draw_layout(cfg: PointMassConfig, rng: np.random.Generator) -> str:
    weights = np.asarray(cfg.layout_weights, dtype=np.float64)
    return LAYOUTS[int(rng.choice(len(LAYOUTS), p=weights / weights.sum()))]


def _task_gain(task_spec, layout: str, rng: np.random.Generator) -> float:
    return float(rng.uniform(*task_spec.task_gain_range) * LAYOUT_GAIN_SCALES[layout][4])


def _switch_frames(cfg: PointMassConfig, steps: int, rng: np.random.Generator) -> np.ndarray:
    """Sorted frames [S] at which the regime switches, each regime_min_gap from the start, the end
    and the other switches (a uniform draw of the gaps' slack)."""
    lo, hi = cfg.regime_switches
    fit = max(steps // cfg.regime_min_gap - 1, 0)  # short episodes take as many as fit
    count = min(int(rng.integers(lo, hi + 1)), fit)
    slack = steps - (count + 1) * cfg.regime_min_gap  # frames free to distribute, >= 0
    cuts = np.sort(rng.integers(0, slack + 1, size=count))  # [S]
    return cfg.regime_min_gap * np.arange(1, count + 1) + cuts


def regime_schedule(cfg: PointMassConfig, task_spec, layout: str, gains: np.ndarray, task_gain: float,
                    rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Per-frame law gains [T, 5], flocking heading angle [T] and target shift [T, 2] of one episode.

    Frame 0's regime is the episode's drawn one; each switch draws a new layout regime and gains as
    at the start, and with task_switch_prob a new goal: a heading uniform on the circle (flocking)
    or the whole target set shifted by up to target_shift_max per axis (target tasks).
    """
    steps = cfg.steps
    law = np.empty((steps, 5))
    law[:] = np.append(gains, task_gain)
    heading = np.zeros(steps)
    shift = np.zeros((steps, 2))
    if cfg.regime_switches[1] == 0:
        return {"law_gains": law, "heading": heading, "target_shift": shift}
    for frame in _switch_frames(cfg, steps, rng):
        regime = _draw_layout(cfg, rng)
        law[frame:] = np.append(_episode_gains(cfg, regime, rng), _task_gain(task_spec, regime, rng))
        if rng.uniform() < cfg.task_switch_prob:
            if task_spec.has_targets:
                shift[frame:] = rng.uniform(-cfg.target_shift_max, cfg.target_shift_max, size=2)
            else:
                heading[frame:] = rng.uniform(0.0, 2 * np.pi)
    return {"law_gains": law, "heading": heading, "target_shift": shift}


def draw_episode(cfg: PointMassConfig, task_spec, graph_kind, n: int,
                  rng: np.random.Generator) -> dict[str, np.ndarray]:
    """Every random choice of one episode, drawn from ``rng`` alone (so an episode does not
    depend on the other episodes of its batch). The regime schedule is drawn last, so a world
    without switches draws exactly what it drew before they existed."""
    steps = cfg.steps
    layout = _draw_layout(cfg, rng)
    pos, vel = _initial_layout(layout, n, task_spec.name, cfg, rng)  # [N, 2] each
    draws = {
        "pos": pos, "vel": vel,
        "targets": task_spec.assign_targets(pos, rng),  # [N, 2]
        "static_adj": (graph_kind.build(n, rng) if not graph_kind.dynamic
                       else np.zeros((n, n), dtype=bool)),  # [N, N]
        "gains": _episode_gains(cfg, layout, rng),  # [4]
        "task_gain": np.asarray(_task_gain(task_spec, layout, rng)),  # []
        "active": _dropout_schedule(cfg, n, steps, rng),  # [T, N]
        "impulse": _kick_schedule(cfg, n, steps, rng)
                   + rng.normal(0.0, cfg.process_noise, size=(steps, n, 2)),  # [T, N, 2]
    }
    draws.update(regime_schedule(cfg, task_spec, layout, draws["gains"], float(draws["task_gain"]),
                                 rng))  # law_gains [T, 5], heading [T], target_shift [T, 2]
    return draws
