"""Benchmark of the batched point-mass simulator.

Prints, in one run:
1. robot-steps per second of a plain per-robot Python loop of the dynamics (written below), of
   the batched dynamics (``advance`` and the simulator's inner step ``fast_step`` on a batch of
   256 episodes) and of ``simulate_episodes`` with draws and labels (256 episodes), the loops'
   agreement with the batched step, and the speed-up ratios (target >= 50x);
2. the wall time of the paper split family through ``simulate`` (labels every frame included;
   target < 60 s), once per (split, task, N) group and once per episode, and the regime spread;
3. the wall time of ``swarm-data --preset paper --out <tmpdir>`` when that command works.

Usage: python benchmarks/bench_pointmass.py [--quick] [--repeats R] [--seed S]
"""

from __future__ import annotations

import argparse
import math
import resource
import shutil
import subprocess
import sys
import tempfile
import time

import numpy as np

from physics_server.collective import format_regime_spread, regime_spread
from physics_server.flocking import (A_MAX, K_WALL, L_ARRIVE, L_COH, R_SEP, V_CRUISE, W_SEP_MAX,
                                     WALL_MARGIN, FlockingGains, flocking_acceleration)
from physics_server.graphs import neighbour_slots, restrict_to_active, small_world_adjacency
from physics_server.pointmass import (PointMassConfig, advance, fast_step, integrate, neighbour_mean,
                                      pack_gains, pair_geometry, pair_workspace, simulate,
                                      simulate_episodes)
from physics_server.units import V_MAX, V_REF

# Paper split family (Table "Label-efficiency data family"): (split, graph, sizes, episodes).
PAPER_SPLITS = [("train", "small_world", (10, 18), 120), ("model_selection", "small_world", (10, 18), 30),
                ("id_test", "small_world", (10, 18), 30), ("ring", "ring", (10, 18), 30),
                ("mutual_knn", "mutual_knn", (10, 18), 30), ("size_ood", "small_world", (36, 72, 108), 27)]
TASKS = ("flocking", "formation", "coverage")


def reference_step(pos, vel, q, act, act_next, adj, gains, impulse, dt, n_avoid):
    """The dynamics of ``pointmass.advance`` as a plain per-robot Python loop (lists of floats).

    pos, vel, q, impulse: [E][N][2] lists; act, act_next: [E][N] bools; adj: [E][N][N] bools;
    gains: [E][5] (alignment, cohesion, separation, cruise, task).
    """
    new_pos, new_vel = [], []
    for e in range(len(pos)):
        k_al, k_co, k_se, k_cr, k_task = gains[e]
        n = len(pos[e])
        ep_pos, ep_vel = [], []
        for i in range(n):
            px, py = pos[e][i]
            vx, vy = vel[e][i]
            nbrs = [j for j in range(n) if adj[e][i][j]][:4]
            sx = sy = cx = cy = 0.0
            for j in nbrs:
                sx += vel[e][j][0] - vx
                sy += vel[e][j][1] - vy
                cx += pos[e][j][0] - px
                cy += pos[e][j][1] - py
            cnt = max(len(nbrs), 1)
            others = sorted((((pos[e][j][0] - px) ** 2 + (pos[e][j][1] - py) ** 2, j)
                             for j in range(n) if j != i and act[e][i] and act[e][j]))
            rx = ry = 0.0
            for _, j in others[:min(n_avoid, n - 1)]:
                dx, dy = pos[e][j][0] - px, pos[e][j][1] - py
                d = max(math.hypot(dx, dy), 1e-9)
                w = min(max(R_SEP / d - 1.0, 0.0), W_SEP_MAX)
                rx -= w * dx / d
                ry -= w * dy / d
            speed = math.hypot(vx, vy)
            hx, hy = (vx / speed, vy / speed) if speed > 1e-9 else (0.0, 0.0)
            qx, qy = q[e][i]
            qn = max(math.hypot(qx, qy), L_ARRIVE)
            ax = (k_al * sx / cnt + k_co * cx / cnt / L_COH + k_se * rx
                  + k_cr * (V_CRUISE - speed) * hx + k_task * (V_CRUISE * qx / qn - vx))
            ay = (k_al * sy / cnt + k_co * cy / cnt / L_COH + k_se * ry
                  + k_cr * (V_CRUISE - speed) * hy + k_task * (V_CRUISE * qy / qn - vy))
            an = math.hypot(ax, ay)
            if an > A_MAX:
                ax, ay = ax * A_MAX / an, ay * A_MAX / an
            for axis, p in enumerate((px, py)):
                wall = K_WALL * (max(WALL_MARGIN - p, 0.0) - max(p - (1 - WALL_MARGIN), 0.0)) / WALL_MARGIN
                if axis == 0:
                    ax += wall
                else:
                    ay += wall
            nvx = vx + dt * ax + impulse[e][i][0]
            nvy = vy + dt * ay + impulse[e][i][1]
            ns = math.hypot(nvx, nvy)
            if ns > V_MAX:
                nvx, nvy = nvx * V_MAX / ns, nvy * V_MAX / ns
            if not (act[e][i] and act_next[e][i]):
                nvx = nvy = 0.0
            npx, npy = px + dt * V_REF * nvx, py + dt * V_REF * nvy
            if not 0.0 <= npx <= 1.0:
                nvx, npx = 0.0, min(max(npx, 0.0), 1.0)
            if not 0.0 <= npy <= 1.0:
                nvy, npy = 0.0, min(max(npy, 0.0), 1.0)
            ep_pos.append([npx, npy])
            ep_vel.append([nvx, nvy])
        new_pos.append(ep_pos)
        new_vel.append(ep_vel)
    return new_pos, new_vel


def reference_step_numpy(pos, vel, q, act, act_next, adj, gains_arr, impulse, dt, n_avoid):
    """The same dynamics as a per-robot loop that calls the numpy law once per robot, as each
    robot process of the distributed runtime does. Arrays as in ``advance``; gains_arr [E, 5]."""
    new_pos, new_vel = np.empty_like(pos), np.empty_like(vel)
    n = pos.shape[1]
    for e in range(pos.shape[0]):
        gains = FlockingGains(*gains_arr[e])
        for i in range(n):
            nbrs = np.flatnonzero(adj[e, i])[:4]
            d2 = ((pos[e] - pos[e, i]) ** 2).sum(axis=-1)
            d2 = np.where(act[e] & act[e, i] & (np.arange(n) != i), d2, np.inf)
            near = np.argsort(d2, kind="stable")[:min(n_avoid, n - 1)]
            acc = flocking_acceleration(pos[e, nbrs] - pos[e, i], vel[e, nbrs] - vel[e, i],
                                        np.ones(len(nbrs), dtype=bool), vel[e, i], q[e, i], gains,
                                        avoid_rel_pos=pos[e, near] - pos[e, i],
                                        avoid_mask=d2[near] < np.inf)
            p1, v1 = integrate(pos[e, i][None, None], vel[e, i][None, None], acc[None, None],
                               act[e, i][None, None], act_next[e, i][None, None],
                               impulse[e, i][None, None], dt)
            new_pos[e, i], new_vel[e, i] = p1[0, 0], v1[0, 0]
    return new_pos, new_vel


def bench_step(n_ep_loop: int, n_ep_batch: int, n: int, steps: int, repeats: int, seed: int,
               sim_episodes: int) -> None:
    """Batched vs per-robot loop on the same small-world states, flocking task.

    The loops' rate does not depend on the batch size (they visit robot after robot), so they
    run n_ep_loop episodes; the batched step runs a realistic batch of n_ep_batch episodes whose
    first n_ep_loop episodes are the loops' ones (agreement is checked on those).
    """
    rng = np.random.default_rng(seed)
    pos0 = rng.uniform(0.3, 0.6, size=(n_ep_batch, n, 2))
    vel0 = rng.normal(0.0, 1.0, size=(n_ep_batch, n, 2))
    act = np.ones((n_ep_batch, n), dtype=bool)
    adj = restrict_to_active(np.stack([small_world_adjacency(n, rng) for _ in range(n_ep_batch)]), act)
    gains_arr = np.tile([0.9, 0.12, 1.8, 0.55, 0.3], (n_ep_batch, 1))
    gains = FlockingGains(*(gains_arr[:, k:k + 1] for k in range(5)))
    q = np.broadcast_to([1.0, 0.0], pos0.shape).copy()
    noise = rng.normal(0.0, 0.02, size=(steps, n_ep_batch, n, 2))
    el = slice(0, n_ep_loop)  # the loops' episodes

    def run_advance():  # public one-step API: neighbour slots from the adjacency every call
        pos, vel = pos0, vel0
        for t in range(steps):
            pos, vel = advance(pos, vel, q, act, act, adj, gains, noise[t], 0.1, 4)
        return pos, vel

    def run_simulator_step():  # the simulator's inner loop: graph operator once, buffers reused
        idx, mask = neighbour_slots(adj)  # [E, N, K]
        nbr_flat = (idx + (np.arange(n_ep_batch) * n)[:, None, None]).reshape(n_ep_batch * n, -1)
        nbr_op = neighbour_mean(nbr_flat, mask.reshape(n_ep_batch * n, -1))
        law_gains, work = pack_gains(gains), pair_workspace(n_ep_batch, n)
        q_planes, noise_planes = np.moveaxis(q, -1, 0), np.ascontiguousarray(np.moveaxis(noise, -1, 1))
        state = np.ascontiguousarray(np.moveaxis(np.concatenate([pos0, vel0], axis=-1), -1, 0))
        for t in range(steps):  # state [4, E, N]
            pairs = pair_geometry(state[0], state[1], act, work)
            state = fast_step(state, q_planes, act, act, nbr_op, law_gains, noise_planes[t], pairs,
                              0.1, 4)
        return np.moveaxis(state[:2], 0, -1), np.moveaxis(state[2:], 0, -1)

    def run_loop():
        pos, vel = pos0[el].tolist(), vel0[el].tolist()
        a, g, ql, ad = act[el].tolist(), gains_arr[el].tolist(), q[el].tolist(), adj[el].tolist()
        for t in range(steps):
            pos, vel = reference_step(pos, vel, ql, a, a, ad, g, noise[t, el].tolist(), 0.1, 4)
        return np.array(pos), np.array(vel)

    def run_numpy_loop():
        pos, vel = pos0[el], vel0[el]
        for t in range(steps):
            pos, vel = reference_step_numpy(pos, vel, q[el], act[el], act[el], adj[el],
                                            gains_arr[el], noise[t, el], 0.1, 4)
        return pos, vel

    def sim():
        simulate_episodes(PointMassConfig(), task="flocking", n_robots=n, graph="small_world",
                          rngs=[np.random.default_rng([seed, e]) for e in range(sim_episodes)])
        return None, None

    loop_steps, batch_steps = n_ep_loop * n * steps, n_ep_batch * n * steps
    sim_steps = sim_episodes * n * PointMassConfig().steps
    cases = (("python_loop", run_loop, loop_steps),
             ("numpy_per_robot_loop", run_numpy_loop, loop_steps),
             ("batched_advance", run_advance, batch_steps),
             ("batched_simulator_step", run_simulator_step, batch_steps),
             ("simulate_with_labels", sim, sim_steps))
    # Interleaved repeats (every case once per round): load swings on the shared machine then hit
    # the baseline and the batched runs alike instead of skewing the ratio.
    wall = {name: [] for name, _, _ in cases}
    cpu = {name: [] for name, _, _ in cases}
    results = {}
    for _ in range(repeats):
        for name, fn, _ in cases:
            w0, c0 = time.perf_counter(), time.process_time()
            results[name] = fn()
            wall[name].append(time.perf_counter() - w0)
            cpu[name].append(time.process_time() - c0)
    rows = {name: (work / float(np.median(wall[name])), work / float(np.median(cpu[name])),
                   results[name]) for name, _, work in cases}
    base_wall, base_cpu = rows["python_loop"][:2]
    print(f"[dynamics] N={n}, small world, median of {repeats}; loops: E={n_ep_loop}, batched "
          f"steps: E={n_ep_batch}, {steps} steps; simulate_episodes(): E={sim_episodes}, 200 steps "
          f"incl. per-episode draws and labels. Rates in robot-steps/s; the machine is shared, so "
          f"CPU-time rates are the steadier figure.")
    print(f"  {'':24} {'wall rate':>12} {'cpu rate':>12} {'x loop (wall)':>14} {'x loop (cpu)':>13}")
    for name, (rate_wall, rate_cpu, _) in rows.items():
        print(f"  {name:24} {rate_wall:12,.0f} {rate_cpu:12,.0f} {rate_wall / base_wall:14.1f} "
              f"{rate_cpu / base_cpu:13.1f}")
    for batched in ("batched_advance", "batched_simulator_step"):
        pb, vb = rows[batched][2]
        for name in ("python_loop", "numpy_per_robot_loop"):
            pl, vl = rows[name][2]
            dev = max(np.abs(pb[el] - np.asarray(pl)).max(), np.abs(vb[el] - np.asarray(vl)).max())
            print(f"  max |{batched} - {name}| after {steps} steps: {dev:.2e} (same dynamics)")
    print("  target: batched step >= 50x the per-robot pure-Python loop")


def bench_split_family(episode_scale: float, seed: int, repeats: int,
                       per_episode: bool = False) -> None:
    """Simulate the paper split family (labels included), print wall time and regime spread.

    per_episode: one ``simulate(n_episodes=1)`` call per episode, each with its own seed (what a
    dataset writer that seeds every episode does without ``simulate_episodes``); otherwise one
    ``simulate`` call per (split, task, N) group. The regime spread is printed for groups only.
    """
    cfg = PointMassConfig()
    times, cpu_times, all_labels, robot_steps = [], [], [], 0
    for rep in range(repeats):
        rng = np.random.default_rng(seed)
        per_split: dict[str, list[np.ndarray]] = {}
        t0, c0 = time.perf_counter(), time.process_time()
        for split, graph, sizes, total in PAPER_SPLITS:
            combos = [(task, n) for task in TASKS for n in sizes]
            count = max(1, int(round(total * episode_scale)))
            per_combo = np.full(len(combos), count // len(combos))
            per_combo[:count % len(combos)] += 1
            for (task, n), e in zip(combos, per_combo):
                if e == 0:
                    continue
                if per_episode:
                    for k in range(int(e)):
                        simulate(cfg, task=task, n_robots=n, graph=graph, n_episodes=1,
                                 rng=np.random.default_rng([seed, n, k]))
                else:
                    batch = simulate(cfg, task=task, n_robots=n, graph=graph, n_episodes=int(e),
                                     rng=rng)
                    per_split.setdefault(split, []).append(batch.labels)
                if rep == 0:
                    robot_steps += int(e) * n * cfg.steps
        times.append(time.perf_counter() - t0)
        cpu_times.append(time.process_time() - c0)
        all_labels = per_split
    wall, cpu = float(np.median(times)), float(np.median(cpu_times))
    mode = "one simulate() call per episode" if per_episode else "one simulate() call per (split, task, N)"
    print(f"[split family] episode scale {episode_scale:g}, {mode}, "
          f"median of {repeats}: {wall:.2f} s wall, {cpu:.2f} s CPU for {robot_steps:,} robot-steps "
          f"with labels ({robot_steps / wall:,.0f} robot-steps/s wall; target < 60 s at scale 1)")
    if per_episode:
        return
    for split in ("train", "size_ood", "mutual_knn"):
        labels = np.concatenate(all_labels[split])
        print(f"regime spread, split {split}:")
        print(format_regime_spread(regime_spread(labels)))


def bench_swarm_data(timeout_s: float) -> None:
    """Wall time of `swarm-data --preset paper` if that command works."""
    exe = shutil.which("swarm-data")
    if exe is None:
        print("[swarm-data] skipped: command not found")
        return
    with tempfile.TemporaryDirectory() as tmp:
        cpu0 = resource.getrusage(resource.RUSAGE_CHILDREN)
        t0 = time.perf_counter()
        try:
            proc = subprocess.run([exe, "--preset", "paper", "--out", f"{tmp}/data"],
                                  capture_output=True, text=True, timeout=timeout_s)
        except subprocess.TimeoutExpired:
            print(f"[swarm-data] skipped: exceeded {timeout_s:.0f} s")
            return
        wall = time.perf_counter() - t0
        cpu1 = resource.getrusage(resource.RUSAGE_CHILDREN)
    cpu = (cpu1.ru_utime - cpu0.ru_utime) + (cpu1.ru_stime - cpu0.ru_stime)
    if proc.returncode != 0:
        last = (proc.stderr.strip() or proc.stdout.strip()).splitlines()[-1:] or ["(no output)"]
        print(f"[swarm-data] skipped: exit code {proc.returncode}: {last[0][:200]}")
        return
    print(f"[swarm-data] --preset paper: {wall:.2f} s wall, {cpu:.2f} s CPU (target < 60 s)")


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="small sizes, one repeat, no swarm-data")
    parser.add_argument("--repeats", type=int, default=None, help="timing repeats (median)")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    repeats = args.repeats or (1 if args.quick else 5)
    if repeats < 1:
        parser.error("--repeats must be >= 1")
    if args.quick:
        bench_step(n_ep_loop=2, n_ep_batch=32, n=18, steps=10, repeats=repeats, seed=args.seed,
                   sim_episodes=32)
        bench_split_family(episode_scale=0.1, seed=args.seed, repeats=repeats)
        print("[swarm-data] skipped: --quick")
    else:
        bench_step(n_ep_loop=20, n_ep_batch=256, n=18, steps=20, repeats=repeats, seed=args.seed,
                   sim_episodes=256)
        bench_split_family(episode_scale=1.0, seed=args.seed, repeats=repeats)
        bench_split_family(episode_scale=1.0, seed=args.seed, repeats=1, per_episode=True)
        bench_swarm_data(timeout_s=600)
    return 0


if __name__ == "__main__":
    sys.exit(main())
