"""Benchmark of the distributed runtime on this machine.

Prints (medians over repeats):
- realtime mode, N = 16: real-time factor and share of late commands (targets RTF >= 1, late <= 1 %),
  and the model steps whose physics overran the next boundary;
- lockstep speed at N = 16 (target >= 3x real time) and N = 108 (target >= 1x), with the engine's
  own time per model step (the bound no bus can beat) and, at N = 108, the steady-state CPU per
  model step of every role (robots, server, router, recorder) and the speed bound it implies;
- memory latency p50 / p99 of the bus next to a raw UDP baseline on the same pattern (N processes,
  one 283 B memory per 0.1 s step to each of 4 ring neighbours, received by a callback thread and
  picked up by the main thread), target p99 within 3x; plus the latency measured inside real runs;
- wire bytes per memory message (target <= 300);
- start-up time and total PSS of all processes at N = 16 and N = 108 (targets N = 108: < 10 s, < 3 GB).

Usage: ``python benchmarks/bench_runtime.py [--quick] [--skip-108]`` (quick: shorter runs, one repeat; skip-108: no N = 108 runs).

``--auth-overhead [--repeats K]`` measures only the cost of the bus credentials and access control:
K lockstep N = 16 runs with them and K with ``--no-bus-auth``, interleaved, then the latency pattern
likewise, and prints the medians of lockstep speed, in-run and pattern memory latency p50 / p99 and
steady-state CPU per model step (the router's and all processes'; less sensitive to other load on
the machine than wall-clock figures) of both (target: within 10 %).
"""

from __future__ import annotations

import argparse
import multiprocessing
import os
import queue
import socket
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from swarm_runtime import bus_auth, codec
from swarm_runtime.bus import Keys
from swarm_runtime.stats import memory_wire_bytes
from swarm_runtime.wire_spec import WireSpec
from swarm_run_measure import run_swarm, thread_cpu_ns  # a sibling module (benchmarks/ is the script's path)

WIRE = WireSpec.default()  # the widths of swarm-run's messages


# ----- latency pattern: Zenoh vs raw UDP -------------------------------------------------------------
PATTERN_KEYS = Keys("bench")  # the latency pattern's keys: a run's memory keys, of run "bench"


def _pattern_worker(kind: str, me: int, n: int, steps: int, port: int, base_port: int, out_q,
                    auth_dir: str | None = None) -> None:
    """One process of the latency pattern: send a memory to 4 ring neighbours every 0.1 s (``auth_dir``:
    as robot ``me``, with the credentials ``bus_auth`` wrote there)."""
    nbrs = [(me + d) % n for d in (-2, -1, 1, 2)]
    inbox: queue.Queue = queue.Queue()
    h = np.zeros(WIRE.memory_width, dtype=np.float32)
    lat = []
    if kind == "udp":
        sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        sock.bind(("127.0.0.1", base_port + me))
        sock.settimeout(0.2)

        def recv_loop() -> None:
            while True:
                try:
                    data = sock.recv(2048)
                except socket.timeout:
                    continue
                except OSError:
                    return
                if data == b"end":
                    return
                inbox.put(data)

        thread = threading.Thread(target=recv_loop, daemon=True)
        thread.start()
        send = lambda payload: [sock.sendto(payload, ("127.0.0.1", base_port + j)) for j in nbrs]
        close = sock.close
    else:
        from swarm_runtime.bus import declare_data_publisher, open_client

        credentials = bus_auth.run_credentials(auth_dir, bus_auth.robot_role(me)) if auth_dir else None
        session = open_client(port, credentials=credentials)
        pub = declare_data_publisher(session, PATTERN_KEYS.mem(me))  # as the robots publish memories
        subs = [session.declare_subscriber(PATTERN_KEYS.mem(j), lambda s: inbox.put(s.payload.to_bytes()))
                for j in nbrs]
        send = pub.put

        def close() -> None:
            for s in subs:
                s.undeclare()
            session.close()
    time.sleep(1.0)  # everyone up
    t0 = time.monotonic()
    for step in range(steps):
        send(codec.encode_memory(1, me, 0, step, time.time_ns(), h, spec=WIRE))
        next_t = t0 + (step + 1) * 0.1
        while (remaining := next_t - time.monotonic()) > 0:
            try:
                raw = inbox.get(timeout=remaining)
            except queue.Empty:
                break
            msg = codec.decode_memory(raw, 1, n, spec=WIRE)
            lat.append((time.time_ns() - msg.sent_ns) / 1e6)
    close()
    out_q.put(lat)


def latency_pattern(kind: str, n: int, steps: int, auth: bool = False) -> tuple[float, float]:
    """p50 / p99 latency (ms) of the memory pattern over ``kind`` = 'zenoh' or 'udp' (``auth``: Zenoh
    with a run's credentials and access control, as swarm-run's router)."""
    from swarm_runtime.bus import free_port

    port = free_port()
    router = None
    with tempfile.TemporaryDirectory() as auth_dir:
        if auth:
            bus_auth.write_run_credentials(auth_dir, PATTERN_KEYS.run_id, list(range(n)))
        if kind == "zenoh":
            settings = [str(bus_auth.router_file(auth_dir))] if auth else []
            router = subprocess.Popen([sys.executable, "-m", "swarm_runtime.bus", "--router", str(port), *settings])
            time.sleep(1.0)
        return _run_pattern(kind, n, steps, port, router, auth_dir if auth else None)


def _run_pattern(kind: str, n: int, steps: int, port: int, router, auth_dir: str | None) -> tuple[float, float]:
    base = 20000 + (os.getpid() % 2000) * 10
    ctx = multiprocessing.get_context("fork")
    out_q = ctx.Queue()
    procs = [ctx.Process(target=_pattern_worker, args=(kind, i, n, steps, port, base, out_q, auth_dir))
             for i in range(n)]
    for p in procs:
        p.start()
    lat = []
    for _ in procs:
        lat.extend(out_q.get(timeout=steps * 0.1 + 60))
    for p in procs:
        p.join(10)
    if router is not None:
        router.terminate()
        router.wait(10)
    arr = np.asarray(lat)
    return float(np.percentile(arr, 50)), float(np.percentile(arr, 99))


def router_cpu_per_message(auth: bool, messages: int = 20_000) -> float:
    """Router CPU (microseconds) per memory message forwarded from robot 0 to robot 1, both clients
    in this process, back to back; ``auth``: with a run's credentials and access control."""
    from swarm_runtime.bus import closing, declare_data_publisher, free_port, open_client, port_open

    port = free_port()
    with tempfile.TemporaryDirectory() as auth_dir:
        settings, creds = [], {0: None, 1: None}
        if auth:
            bus_auth.write_run_credentials(auth_dir, PATTERN_KEYS.run_id, [0, 1])
            settings = [str(bus_auth.router_file(auth_dir))]
            creds = {i: bus_auth.run_credentials(auth_dir, bus_auth.robot_role(i)) for i in creds}
        router = subprocess.Popen([sys.executable, "-m", "swarm_runtime.bus", "--router", str(port), *settings])
        try:
            while not port_open(port):
                time.sleep(0.05)
            got = threading.Semaphore(0)
            with closing(open_client(port, credentials=creds[0])) as sender, \
                    closing(open_client(port, credentials=creds[1])) as receiver:
                sub = receiver.declare_subscriber(PATTERN_KEYS.mem(0), lambda _: got.release())
                pub = declare_data_publisher(sender, PATTERN_KEYS.mem(0))
                payload = codec.encode_memory(1, 0, 0, 0, 0, np.zeros(WIRE.memory_width, dtype=np.float32), spec=WIRE)
                time.sleep(0.5)
                pub.put(payload)  # the route is set up before the measurement
                got.acquire()
                before = thread_cpu_ns(router.pid)
                for _ in range(messages):
                    pub.put(payload)
                for _ in range(messages):
                    got.acquire()
                spent = (thread_cpu_ns(router.pid) - before) / 1e9
                sub.undeclare()
        finally:
            router.terminate()
            router.wait(10)
    return 1e6 * spent / messages


def auth_overhead(repeats: int, steps: int, robots: int = 16) -> None:
    """Lockstep runs with and without bus authentication, interleaved (so a change of machine load
    hits both alike); prints the medians and the relative differences."""
    figures: dict[str, list[dict]] = {"with": [], "without": []}
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(repeats):
            for label, flags in (("with", ()), ("without", ("--no-bus-auth",))):
                x = run_swarm(Path(tmp) / f"{label}{r}", robots, "lockstep", steps, "clean", cpu=True, flags=flags)
                s, cpu = x["summary"], x.get("cpu_per_step", {})
                if s["predictions"]["recorded"] != s["predictions"]["published"]:
                    raise RuntimeError(f"run {label} {r} lost predictions: not comparable")
                f = {"speed": s["real_time_factor"], "p50": s["memory_latency_ms"]["p50"],
                     "p99": s["memory_latency_ms"]["p99"], "router_ms": 1e3 * cpu.get("router", np.nan),
                     "cpu_ms": 1e3 * sum(cpu.values()) if cpu else np.nan}
                figures[label].append(f)
                print(f"  run {r} {label:7s} bus auth: lockstep {f['speed']:.2f}x, memory latency "
                      f"p50 {f['p50']:.2f} ms p99 {f['p99']:.2f} ms; CPU per model step: router "
                      f"{f['router_ms']:.2f} ms, all {f['cpu_ms']:.1f} ms", flush=True)
    pattern: dict[str, list[tuple[float, float]]] = {"with": [], "without": []}
    for r in range(repeats):
        for label in ("with", "without"):
            pattern[label].append(latency_pattern("zenoh", robots, steps, auth=label == "with"))
            print(f"  pattern {r} {label:7s} bus auth: p50 {pattern[label][-1][0]:.2f} ms p99 "
                  f"{pattern[label][-1][1]:.2f} ms", flush=True)
    per_message: dict[str, list[float]] = {"with": [], "without": []}
    for r in range(repeats):
        for label in ("with", "without"):
            per_message[label].append(router_cpu_per_message(auth=label == "with"))
    med = {label: {k: float(np.median([f[k] for f in runs])) for k in runs[0]} for label, runs in figures.items()}
    w, wo = med["with"], med["without"]
    print(f"lockstep N={robots}, faults clean ({steps} steps, {repeats} runs each, interleaved), medians:")
    for label in ("with", "without"):
        print(f"  {label:7s} bus auth: {med[label]['speed']:.2f}x real time, memory latency "
              f"p50 {med[label]['p50']:.2f} ms p99 {med[label]['p99']:.2f} ms; CPU per model step (steady state): "
              f"router {med[label]['router_ms']:.2f} ms, all processes {med[label]['cpu_ms']:.1f} ms")
    pat = {label: np.median(np.asarray(runs), axis=0) for label, runs in pattern.items()}
    print(f"memory latency pattern alone ({robots} processes, 4 neighbours, 10 Hz, {steps} steps, {repeats} runs "
          f"each, interleaved), medians:")
    for label in ("with", "without"):
        print(f"  {label:7s} bus auth: p50 {pat[label][0]:.2f} ms p99 {pat[label][1]:.2f} ms")
    us = {label: float(np.median(v)) for label, v in per_message.items()}
    print(f"router CPU per forwarded memory message (20000 back to back, {repeats} routers each, interleaved), "
          f"medians: with bus auth {us['with']:.1f} us, without {us['without']:.1f} us")
    print(f"bus auth cost: lockstep speed {100 * (w['speed'] / wo['speed'] - 1):+.1f} %, memory latency p99 in runs "
          f"{100 * (w['p99'] / wo['p99'] - 1):+.1f} %, in the pattern alone "
          f"{100 * (pat['with'][1] / pat['without'][1] - 1):+.1f} % (target: within 10 %); CPU per model step "
          f"{100 * (w['cpu_ms'] / wo['cpu_ms'] - 1):+.1f} % (router {w['router_ms'] - wo['router_ms']:+.2f} ms), router CPU "
          f"per message {100 * (us['with'] / us['without'] - 1):+.1f} %")


def main(argv: list[str] | None = None) -> int:
    """Run every measurement and print the figures."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--quick", action="store_true", help="short runs, one repeat")
    p.add_argument("--skip-108", action="store_true", help="leave out the N = 108 runs")
    p.add_argument("--auth-overhead", action="store_true",
                   help="only the cost of bus authentication: lockstep N = 16 with and without, interleaved")
    p.add_argument("--repeats", type=int, default=4, help="--auth-overhead: runs of each kind")
    args = p.parse_args(argv)
    if args.repeats < 1:
        p.error("--repeats must be at least 1")
    if args.auth_overhead:
        print(f"machine: {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f} at start")
        auth_overhead(args.repeats, 50 if args.quick else 200)
        print(f"load average at end {os.getloadavg()[0]:.1f}")
        return 0
    repeats = 1 if args.quick else 3
    rt_steps, ls16_steps, ls108_steps = (50, 50, 30) if args.quick else (200, 200, 100)
    print(f"machine: {os.cpu_count()} CPU cores, load average {os.getloadavg()[0]:.1f} at start")
    print(f"wire bytes per memory message: {memory_wire_bytes(WIRE)} (target <= 300)")
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        rt = [run_swarm(tmp / f"rt{r}", 16, "realtime", rt_steps) for r in range(repeats)]
        rtf = np.median([x["summary"]["real_time_factor"] for x in rt])
        late = np.median([x["summary"]["late_command_share"] for x in rt])
        print(f"realtime N=16 ({rt_steps} steps x{repeats}): real-time factor {rtf:.3f} (target >= 1.0), "
              f"late commands {100 * late:.2f} % (target <= 1 %), server overruns "
              f"{np.median([x['server']['step_overruns'] for x in rt]):.0f} of {rt_steps} model steps")
        in_run = [x["summary"]["memory_latency_ms"] for x in rt]
        ls = [run_swarm(tmp / f"ls{r}", 16, "lockstep", ls16_steps) for r in range(repeats)]
        speed16 = np.median([x["summary"]["real_time_factor"] for x in ls])
        phys = np.median([x["server"]["physics_s"] / x["server"]["stepping_wall_s"] for x in ls])
        eng_ms = np.median([1e3 * x["server"]["physics_s"] / ls16_steps for x in ls])
        print(f"lockstep N=16 ({ls16_steps} steps x{repeats}): {speed16:.2f}x real time (target >= 3x); "
              f"physics engine share of wall time {100 * phys:.0f} % ({eng_ms:.1f} ms per model step)")
        for label, runs in (("N=16", ls),):
            print(f"start-up {label}: all robots alive {np.median([x['launch']['all_alive_s'] for x in runs]):.2f} s "
                  f"after the first fork ({np.median([x['launch']['since_launch_s'] for x in runs]):.2f} s after "
                  f"swarm-run start), total PSS {np.median([x['launch']['pss']['bytes'] for x in runs]) / 2**20:.0f} MiB "
                  f"over {runs[0]['launch']['pss']['processes']} processes")
        if not args.skip_108:
            big_n = 108
            big = [run_swarm(tmp / f"big{r}", big_n, "lockstep", ls108_steps, cpu=True)
                   for r in range(1 if args.quick else 2)]
            speed108 = np.median([x["summary"]["real_time_factor"] for x in big])
            phys = np.median([x["server"]["physics_s"] / x["server"]["stepping_wall_s"] for x in big])
            eng_ms = np.median([1e3 * x["server"]["physics_s"] / ls108_steps for x in big])
            wait_ms = np.median([x["server"]["step_wait_ms"]["p50"] for x in big])
            print(f"lockstep N=108 ({ls108_steps} steps): {speed108:.2f}x real time (target >= 1x); "
                  f"physics engine share of wall time {100 * phys:.0f} % ({eng_ms:.1f} ms per model step; "
                  f"engine-only bound {100.0 / eng_ms:.2f}x), state -> all commands p50 {wait_ms:.0f} ms")
            cpu_runs = [x["cpu_per_step"] for x in big if "cpu_per_step" in x]
            if cpu_runs:
                roles = {k: 1e3 * np.median([c[k] for c in cpu_runs]) for k in cpu_runs[0]}
                total_ms = sum(roles.values())
                cores = os.cpu_count() or 1
                print(f"lockstep N=108 CPU per model step (steady state, median of {len(cpu_runs)}): robots "
                      f"{roles['robots']:.0f} ms ({roles['robots'] / big_n:.2f} ms per robot), server {roles['server']:.0f} ms, "
                      f"router {roles['router']:.0f} ms, launcher/recorder {roles['launcher']:.0f} ms, other "
                      f"{roles['other']:.0f} ms; total {total_ms:.0f} ms of CPU per 100 ms of sim time -> "
                      f"{cores} cores cannot exceed {cores * 100.0 / total_ms:.2f}x real time")
            print(f"start-up N=108: all robots alive {np.median([x['launch']['all_alive_s'] for x in big]):.2f} s "
                  f"after the first fork (target < 10 s; {np.median([x['launch']['since_launch_s'] for x in big]):.2f} s "
                  f"after swarm-run start), total PSS "
                  f"{np.median([x['launch']['pss']['bytes'] for x in big]) / 2**30:.2f} GiB (target < 3 GB) over "
                  f"{big[0]['launch']['pss']['processes']} processes")
        # A figure from a run that lost predictions on the bus is not comparable (less work was done).
        swarm_runs = {"realtime N=16": rt, "lockstep N=16": ls, **({} if args.skip_108 else {"lockstep N=108": big})}
        lossy = [f"{label} run {r}: {x['summary']['predictions']['recorded']} of "
                 f"{x['summary']['predictions']['published']}"
                 for label, runs in swarm_runs.items() for r, x in enumerate(runs)
                 if x["summary"]["predictions"]["recorded"] != x["summary"]["predictions"]["published"]]
        n_runs = sum(len(runs) for runs in swarm_runs.values())
        print(f"run records: every published prediction recorded in {n_runs - len(lossy)} of {n_runs} swarm runs"
              + (f" (INCOMPLETE: {'; '.join(lossy)})" if lossy else ""))
    lat_steps = 50 if args.quick else 200
    z = [latency_pattern("zenoh", 16, lat_steps) for _ in range(repeats)]
    u = [latency_pattern("udp", 16, lat_steps) for _ in range(repeats)]
    z50, z99 = np.median([a for a, _ in z]), np.median([b for _, b in z])
    u50, u99 = np.median([a for a, _ in u]), np.median([b for _, b in u])
    print(f"memory latency pattern (16 processes, 4 neighbours, 10 Hz): Zenoh p50 {z50:.2f} ms p99 {z99:.2f} ms; "
          f"raw UDP p50 {u50:.2f} ms p99 {u99:.2f} ms; p99 ratio {z99 / u99:.2f} (target <= 3)")
    print("memory latency inside realtime N=16 runs (send -> filed in the receiver's inbox by its Zenoh callback): "
          f"p50 {np.median([x['p50'] for x in in_run]):.2f} ms, p99 {np.median([x['p99'] for x in in_run]):.2f} ms")
    print(f"load average at end {os.getloadavg()[0]:.1f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
