"""Replay a `swarm-run` record: a trajectory plot, an animation or an MCAP file.

``python -m swarm_runtime.replay RECORD --out OUT [--episode E]``; the suffix of ``OUT`` picks the
writer: ``.gif`` / ``.mp4`` an animation of episode E (replay_animation.py), ``.mcap`` every episode
for Foxglove (mcap_export.py), anything else a picture of episode E (PNG when ``OUT`` has no suffix):
the robots' paths in metres (start o, end x; a robot that died is drawn dashed), and below them the
utility and the robots' prediction dispersion over time.
"""

from __future__ import annotations

import argparse
import sys
import textwrap
from dataclasses import fields
from pathlib import Path

import numpy as np

from physics_server.units import ARENA_SIDE_M, DT
from swarm_common.one_line import one_line

ANIMATION_SUFFIXES = (".gif", ".mp4")
MCAP_SUFFIX = ".mcap"
DEFAULT_STRIDE = 1
DEFAULT_FPS = 10.0  # with stride 1: one model step (0.1 s) per video frame, real time


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        print(f"replay: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def checked_out_path(out: Path, default_suffix: str = ".png") -> Path:
    """``out`` as the file to write: a directory -> ValueError; no suffix -> ``default_suffix``
    appended (matplotlib would append .png itself; here the returned path is the file written)."""
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"--out {out} is a directory; give a file name such as {out / ('plot' + default_suffix)}")
    return out if out.suffix else out.with_name(out.name + default_suffix)


def load_episode(run_dir: Path, episode: int):
    """(RunRecord, episode arrays) of episode ``episode``; an unreadable record or an episode it does
    not hold -> one-line ValueError (naming the files skipped, if any)."""
    from swarm_runtime.record import check_replayable, load_record

    rec = load_record(run_dir)
    check_replayable(rec)
    if not 0 <= episode < len(rec.episodes):
        why = "".join(f"; {name}: {reason}" for name, reason in rec.skipped_files.items()
                      if not name.startswith("robots"))
        raise ValueError(f"episode {episode} not in the record ({len(rec.episodes)} episode(s) saved{why})")
    return rec, rec.episodes[episode]


def describe_faults(cfg) -> str:
    """The fault model of a run: its preset and every parameter that differs from no faults."""
    from swarm_runtime.config import FaultConfig

    changed = [f"{f.name}={getattr(cfg.fault, f.name)}" for f in fields(FaultConfig)
               if getattr(cfg.fault, f.name) != f.default]
    return f"faults {cfg.faults}" + (f" ({', '.join(changed)})" if changed else "")


def run_title(rec, episode: int) -> str:
    """Two lines naming the run, the episode and its conditions (figure titles)."""
    cfg = rec.config
    head = f"run {cfg.run_id}: episode {episode} of {len(rec.episodes)} saved, {cfg.robots} robots, {cfg.clock} clock"
    return "\n".join([head, *textwrap.wrap(describe_faults(cfg), width=len(head))])


def robot_colours(plt, n: int) -> np.ndarray:
    """[n, 4] RGBA, robot i coloured by its id on viridis (the colour bar of ``add_robot_colour_bar``)."""
    return plt.cm.viridis(np.linspace(0, 1, n))


def add_robot_colour_bar(fig, plt, ax, n: int) -> None:
    """A colour bar beside ``ax`` saying which robot id each colour is."""
    from matplotlib.cm import ScalarMappable
    from matplotlib.colors import Normalize
    from matplotlib.ticker import MaxNLocator

    bar = fig.colorbar(ScalarMappable(Normalize(0, n - 1), plt.cm.viridis), ax=ax, shrink=0.8)
    bar.set_label("robot id")
    bar.locator = MaxNLocator(integer=True)
    bar.update_ticks()


def set_arena_axes(ax) -> None:
    """The arena in metres, square, labelled."""
    ax.set_xlim(0, ARENA_SIDE_M)
    ax.set_ylim(0, ARENA_SIDE_M)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")


def plot_record(run_dir: Path, out: Path, episode: int = 0) -> Path:
    """Draw episode ``episode`` of the record in ``run_dir`` to ``out`` (PNG; ``.png`` is appended
    to a name without an extension) and return the path written. A directory as ``out``, an
    unreadable record or an episode it does not hold -> ValueError."""
    out = checked_out_path(out)
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D

    from swarm_runtime.stats import prediction_dispersion

    rec, ep = load_episode(run_dir, episode)
    pos = ep["positions"] * ARENA_SIDE_M  # [T+1, N, 2] metres
    active = ep["active"]  # [T+1, N]
    fig, (ax_xy, ax_t) = plt.subplots(2, 1, figsize=(7.5, 10), layout="constrained",
                                      gridspec_kw={"height_ratios": [3, 1]})
    colors = robot_colours(plt, pos.shape[1])
    for i in range(pos.shape[1]):
        alive = active[:, i]
        last = int(np.flatnonzero(alive)[-1]) + 1 if alive.any() else 1
        style = "-" if alive[-1] else "--"
        ax_xy.plot(pos[:last, i, 0], pos[:last, i, 1], style, color=colors[i], lw=1)
        ax_xy.plot(pos[0, i, 0], pos[0, i, 1], "o", color=colors[i], ms=4)
        ax_xy.plot(pos[last - 1, i, 0], pos[last - 1, i, 1], "x", color=colors[i], ms=5)
    set_arena_axes(ax_xy)
    ax_xy.set_title(run_title(rec, episode), fontsize="small")
    grey = "0.35"
    ax_xy.legend(handles=[Line2D([], [], marker="o", ls="none", color=grey, ms=4, label="start"),
                          Line2D([], [], marker="x", ls="none", color=grey, ms=5, label="end (last active frame)"),
                          Line2D([], [], ls="-", color=grey, label="active to the end"),
                          Line2D([], [], ls="--", color=grey, label="died (path ends there)")],
                 loc="upper center", bbox_to_anchor=(0.5, -0.08), ncol=2, fontsize="small")
    add_robot_colour_bar(fig, plt, ax_xy, pos.shape[1])
    t = np.arange(pos.shape[0]) * DT  # s, frame f at f model steps
    (utility_line,) = ax_t.plot(t, ep["utility"], color="tab:blue", label="utility (left axis)")
    disp = [prediction_dispersion(rec.z_hat[episode, s:s + 1], rec.predicted_active[episode, s:s + 1])
            for s in range(rec.z_hat.shape[1])]
    ax_t2 = ax_t.twinx()
    (dispersion_line,) = ax_t2.plot(np.arange(len(disp)) * DT, disp, color="tab:orange",
                                    label="prediction dispersion (right axis)")
    ax_t.set_xlabel("time (s)")
    ax_t.set_ylabel("utility (task score)", color="tab:blue")
    ax_t2.set_ylabel("dispersion of Z_hat(t+4)\n(mean sq. distance to centroid)", color="tab:orange")
    ax_t.legend(handles=[utility_line, dispersion_line], loc="lower center", bbox_to_anchor=(0.5, 1.0),
                ncol=2, fontsize="small", frameon=False)
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = _Parser(prog="python -m swarm_runtime.replay", description=__doc__.splitlines()[0],
                formatter_class=argparse.ArgumentDefaultsHelpFormatter)
    p.add_argument("record", type=Path, help="run folder written by swarm-run")
    p.add_argument("--out", type=Path, required=True,
                   help="file to write; its suffix picks the writer: .png (or another image format) a "
                        "picture, .gif / .mp4 an animation (.mp4 needs imageio-ffmpeg), .mcap every episode "
                        "for Foxglove")
    p.add_argument("--episode", type=int, default=0, help="episode to draw or animate (not for .mcap)")
    p.add_argument("--stride", type=int, default=DEFAULT_STRIDE,
                   help="animation: every STRIDE-th model step is a frame (the last one always is)")
    p.add_argument("--fps", type=float, default=DEFAULT_FPS, help="animation: frames per second")
    p.add_argument("--z-hat", action="store_true",
                   help=".mcap: put each robot's whole prediction Z_hat on /predictions (large)")
    args = p.parse_args(argv)
    suffix = args.out.suffix.lower()
    try:
        if suffix in ANIMATION_SUFFIXES:
            from swarm_runtime.replay_animation import animate_record

            path = animate_record(args.record, args.out, args.episode, stride=args.stride, fps=args.fps)
        elif suffix == MCAP_SUFFIX:
            from swarm_runtime.mcap_export import export_mcap

            path = export_mcap(args.record, args.out, z_hat=args.z_hat)
        else:
            path = plot_record(args.record, args.out, args.episode)
    except (ValueError, OSError) as exc:
        print(f"replay: error: {one_line(exc)}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
