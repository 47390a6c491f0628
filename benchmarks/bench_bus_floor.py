"""How much of a lockstep model step at N robots is the work each robot must do, and how much the runtime.

`swarm-run`'s lockstep step is one bus round trip: the server publishes a state to every robot;
each robot sends its command, waits for its neighbours' memories of the previous step, then
publishes its memory (to its neighbours) and its prediction (to the recorder). This script runs
that message pattern with the runtime's processes and bus settings (one router, a server and a
recorder, N robot processes forked before any session exists, callback subscribers handing off
to the main thread through a SimpleQueue, congestion control BLOCK, the robots' small Zenoh
runtime), on a ring lattice of ``--degree`` neighbours, with no physics at all, and one of:

* ``--work bare``: prebuilt payloads of the runtime's wire sizes (the step number in their first 4
  bytes), nothing computed: the floor of Zenoh, Python and the processes themselves;
* ``--work real``: what a robot of the runtime must compute and nothing else: the validating
  codec for every message, the nominal flocking law, the neighbour mean and one agent step +
  prediction (batch 1, an untrained agent built before the fork, as `swarm-run` does). No fault
  model, inbox, statistics, record or physics.

``--with-runtime`` interleaves each repeat with a real lockstep `swarm-run` of the same N (combined
faults, Crazyflie physics). The script prints the speed (sim time over wall time, 0.1 s per model
step) and the CPU per model step by role (``/proc``, steady state only). If ``--work real`` alone
needs more CPU than the cores have, no runtime with one process per robot can reach real time on
this machine, however lean its own machinery.

Usage: ``python benchmarks/bench_bus_floor.py [--robots 108] [--degree 4] [--steps 100] [--repeats 3]
[--work bare|real|both] [--with-runtime]``.
"""

from __future__ import annotations

import argparse
import collections
import json
import multiprocessing
import os
import queue
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import zenoh

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))
from bus_floor_work import RUN_HASH, WIRE, WORK, RealWork, ring_neighbours  # noqa: E402  (sibling modules)
from swarm_run_measure import cpu_seconds, proc_stat_fields, run_swarm  # noqa: E402
from swarm_runtime import codec  # noqa: E402
from swarm_runtime.bus import Keys, closing, declare_data_publisher, free_port, open_client  # noqa: E402
from swarm_runtime.robot_process import ZENOH_ROBOT_RUNTIME  # noqa: E402

MODEL_STEP_S = 0.1
WARMUP_STEPS = 10


def robot_body(me: int, n: int, degree: int, port: int, run_id: str, work_kind: str) -> None:
    """One robot: state -> command; memories of step s-1 from every neighbour -> memory + prediction."""
    signal.signal(signal.SIGINT, signal.default_int_handler)
    keys, neighbours = Keys(run_id), ring_neighbours(me, n, degree)
    work = WORK[work_kind](me, n, neighbours)
    events: queue.SimpleQueue = queue.SimpleQueue()
    lock, heard = threading.Lock(), {}  # step -> {neighbour: its memory payload}
    wanted: list[int | None] = [None]  # the step whose memories the main thread waits for

    def on_mem(sender: int, sample) -> None:
        payload = sample.payload.to_bytes()
        if work_kind == "real":
            memory = codec.decode_memory(payload, RUN_HASH, n, spec=WIRE)
            step, value = memory.step, memory.h
        else:
            step, value = work.step_of("mem", payload), None
        with lock:
            got = heard.setdefault(step, {})
            got[sender] = value
            if wanted[0] == step and len(got) == len(neighbours):
                events.put(("mems", step))

    os.environ.setdefault("ZENOH_RUNTIME", ZENOH_ROBOT_RUNTIME)  # the robots' small thread pools
    session = open_client(port)
    with closing(session):
        subs = [session.declare_subscriber(keys.state(me), lambda s: events.put(("state", s.payload.to_bytes())))]
        subs += [session.declare_subscriber(keys.mem(j), lambda s, j=j: on_mem(j, s)) for j in neighbours]
        cmd, mem, pred = (declare_data_publisher(session, k) for k in (keys.cmd(me), keys.mem(me), keys.pred(me)))
        token = session.liveliness().declare_token(keys.robot_alive(me))
        backlog: collections.deque = collections.deque()  # states that came in during a wait
        try:
            while True:
                kind, payload = backlog.popleft() if backlog else events.get()
                if kind != "state":
                    continue
                if payload == b"stop":
                    break
                step, command = work.command(payload)
                cmd.put(command)
                memories = {}
                if step > 0:
                    with lock:
                        done = len(heard.get(step - 1, ())) == len(neighbours)
                        wanted[0] = None if done else step - 1
                    while not done:  # the next state may come first: the server has every command
                        kind, got = events.get()
                        if kind == "state":
                            backlog.append((kind, got))
                        done = kind == "mems" and got == step - 1
                    with lock:
                        memories = heard.pop(step - 1, {})
                mem_payload, pred_payload = work.think(step, memories)
                mem.put(mem_payload)
                pred.put(pred_payload)
        except KeyboardInterrupt:
            pass
        finally:
            signal.signal(signal.SIGINT, signal.SIG_IGN)  # a late stop must not cut the close short
            token.undeclare()
            for sub in subs:
                sub.undeclare()


def run_floor(n: int, degree: int, steps: int, work_kind: str) -> dict:
    """One run of the pattern; returns speed and CPU per model step by role."""
    if work_kind == "real":  # built once before the fork, as swarm-run's launcher does
        import torch

        from agents.agent import Agent

        torch.set_num_threads(1)
        RealWork.agent = Agent(seed=0).eval()
    port, run_id = free_port(), f"floor-{os.getpid()}-{time.time_ns()}"
    keys = Keys(run_id)
    with tempfile.TemporaryDirectory() as tmp:
        log = open(Path(tmp) / "router.log", "w")
        router = subprocess.Popen([sys.executable, "-m", "swarm_runtime.bus", "--router", str(port)],
                                  stdout=log, stderr=subprocess.STDOUT, process_group=0)
        robots = []
        try:
            ctx = multiprocessing.get_context("fork")  # this process has opened no session yet
            for i in range(n):
                p = ctx.Process(target=robot_body, args=(i, n, degree, port, run_id, work_kind),
                                daemon=True)
                p.start()
                robots.append(p)
            works = [WORK[work_kind](i, n, ring_neighbours(i, n, degree)) for i in range(n)]
            return _drive(keys, port, n, steps, router.pid, [p.pid for p in robots], works)
        finally:
            deadline = time.monotonic() + 5  # robots leave on the stop state; stragglers get SIGINT
            for p in robots:
                p.join(max(0.0, deadline - time.monotonic()))
            for p in robots:
                if p.is_alive():
                    os.kill(p.pid, signal.SIGINT)
            deadline = time.monotonic() + 5
            for p in robots:
                p.join(max(0.0, deadline - time.monotonic()))
                if p.is_alive():
                    p.kill()
                    p.join()
            router.send_signal(signal.SIGINT)
            try:
                router.wait(5)
            except subprocess.TimeoutExpired:
                router.kill()
                router.wait()
            log.close()


def _drive(keys: Keys, port: int, n: int, steps: int, router_pid: int, robot_pids: list[int], works: list) -> dict:
    """The server and the recorder, on two sessions of this process (they are separate processes in
    the runtime; here their CPU is counted together as 'server + recorder')."""
    commands, preds = queue.SimpleQueue(), [0]
    alive: set[str] = set()
    all_alive = threading.Event()

    def on_alive(sample) -> None:
        if sample.kind == zenoh.SampleKind.PUT:
            alive.add(str(sample.key_expr))
            if len(alive) == n:
                all_alive.set()

    def on_pred(_sample) -> None:
        preds[0] += 1

    server, recorder = open_client(port), open_client(port)
    with closing(server), closing(recorder):
        on_cmd = lambda s: commands.put(works[0].step_of("cmd", s.payload.to_bytes()))  # noqa: E731
        subs = [server.declare_subscriber(f"{keys.root}/cmd/*", on_cmd),
                server.liveliness().declare_subscriber(keys.all_robots_alive(), on_alive, history=True),
                recorder.declare_subscriber(f"{keys.root}/pred/*", on_pred)]
        if not all_alive.wait(60):
            raise RuntimeError(f"only {len(alive)} of {n} robots came up")
        time.sleep(1.0)  # let every subscription settle
        states = [declare_data_publisher(server, keys.state(i)) for i in range(n)]
        pids = {"robots": robot_pids, "router": [router_pid], "server + recorder": [os.getpid()]}
        marks = {}
        for step in range(steps + 2 * WARMUP_STEPS):
            if step in (WARMUP_STEPS, steps + WARMUP_STEPS):
                cpu = {role: sum(cpu_seconds(proc_stat_fields(p)) for p in ps) for role, ps in pids.items()}
                marks[step] = (time.monotonic(), cpu)
            for pub, work in zip(states, works):
                pub.put(work.state(step))
            for answered in range(n):
                try:
                    got = commands.get(timeout=30)
                except queue.Empty:
                    raise RuntimeError(f"step {step}: only {answered} of {n} robots sent a command "
                                       "within 30 s") from None
                if got != step:
                    raise RuntimeError(f"command of step {got} while waiting for step {step}")
        for pub in states:
            pub.put(b"stop")
        for sub in subs:
            sub.undeclare()
    (t0, c0), (t1, c1) = marks[WARMUP_STEPS], marks[steps + WARMUP_STEPS]
    wall = t1 - t0
    return {"speed": steps * MODEL_STEP_S / wall,
            "cpu_ms_per_step": {r: 1e3 * (c1[r] - c0[r]) / steps for r in pids},
            "predictions": preds[0]}


def _one_run_in_child(robots: int, degree: int, steps: int, work: str) -> dict:
    """One run in a fresh interpreter: robots must be forked from a process that never opened a
    Zenoh session, and the driver of a previous run has."""
    cmd = [sys.executable, __file__, "--one-run", "--robots", str(robots), "--degree", str(degree),
           "--steps", str(steps), "--work", work]
    out = subprocess.run(cmd, capture_output=True, text=True, timeout=900, process_group=0)
    if out.returncode != 0:
        tail = (out.stderr.strip().splitlines() or ["no output"])[-1]
        raise RuntimeError(f"{work} run failed (exit {out.returncode}): {tail}")
    return json.loads(out.stdout.strip().splitlines()[-1])


def _runtime_run(robots: int, steps: int) -> dict:
    """One lockstep `swarm-run` (combined faults), in the shape of a floor run's result."""
    with tempfile.TemporaryDirectory() as tmp:
        res = run_swarm(Path(tmp) / "run", robots, "lockstep", steps, cpu=True)
    cpu = {role: 1e3 * sec for role, sec in (res.get("cpu_per_step") or {}).items()}
    return {"speed": res["summary"]["real_time_factor"], "cpu_ms_per_step": cpu,
            "predictions": res["summary"]["predictions"]["recorded"]}


def _line(label: str, res: dict, robots: int) -> str:
    cpu = res["cpu_ms_per_step"]
    roles = ", ".join(f"{k} {v:.1f} ms" for k, v in cpu.items())
    per_robot = cpu.get("robots", float("nan")) / robots
    return (f"{label:>8}: {res['speed']:.2f}x real time; CPU per model step {sum(cpu.values()):.0f} ms "
            f"({roles}; {per_robot:.3f} ms per robot)")


def main(argv: list[str] | None = None) -> int:
    """Run the repeats (each run in its own interpreter) and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--robots", type=int, default=108)
    p.add_argument("--degree", type=int, default=4, help="neighbours per robot (even; the runtime's mean is ~4)")
    p.add_argument("--steps", type=int, default=100, help="measured model steps (plus 10 before and after)")
    p.add_argument("--repeats", type=int, default=3)
    p.add_argument("--work", choices=[*sorted(WORK), "both"], default="both")
    p.add_argument("--with-runtime", action="store_true", help="interleave a real lockstep swarm-run of the same N")
    p.add_argument("--one-run", action="store_true", help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.robots < 3 or args.degree < 2 or args.degree % 2 or args.degree >= args.robots:
        p.error("need --robots >= 3 and an even --degree in [2, robots)")
    if args.steps < 10 or args.repeats < 1:
        p.error("need --steps >= 10 and --repeats >= 1")
    if args.one_run:
        if args.work == "both":
            p.error("--one-run takes one --work")
        print(json.dumps(run_floor(args.robots, args.degree, args.steps, args.work)))
        return 0
    if args.with_runtime and args.steps < 30:
        p.error("--with-runtime needs --steps >= 30 (its CPU window skips 10 steps at each end)")
    cores = os.cpu_count() or 1
    kinds = sorted(WORK) if args.work == "both" else [args.work]
    labels = kinds + (["runtime"] if args.with_runtime else [])
    print(f"machine: {cores} CPU cores, load average {os.getloadavg()[0]:.1f} at start; lockstep pattern, "
          f"N={args.robots}, degree {args.degree}, {args.steps} steps, {args.repeats} interleaved repeats of "
          f"{', '.join(labels)}")
    runs: dict[str, list[dict]] = {label: [] for label in labels}
    for r in range(args.repeats):
        for label in labels:
            if label == "runtime":
                res = _runtime_run(args.robots, args.steps)
            else:
                res = _one_run_in_child(args.robots, args.degree, args.steps, label)
            runs[label].append(res)
            print(f"repeat {r} {_line(label, res, args.robots)}", flush=True)
    for label, results in runs.items():
        speed = float(np.median([r["speed"] for r in results]))
        total = float(np.median([sum(r["cpu_ms_per_step"].values()) for r in results]))
        robot = float(np.median([r["cpu_ms_per_step"]["robots"] for r in results])) / args.robots
        # /proc counts CPU in clock ticks (10 ms): a tiny run may read as none at all.
        bound = f"{cores * 1e3 * MODEL_STEP_S / total:.2f}x" if total > 0 else "n/a (below /proc's resolution)"
        print(f"median {label:>8}: {speed:.2f}x real time, {total:.0f} ms of CPU per {1e3 * MODEL_STEP_S:.0f} ms "
              f"model step ({robot:.3f} ms per robot) -> {cores} cores cannot exceed {bound}")
    print(f"load average at end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
