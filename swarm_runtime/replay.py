"""Replay a `swarm-run` record into a trajectory plot.

``python -m swarm_runtime.replay RECORD --out plot.png [--episode E]``: the robots' planar paths
(start o, end x; a robot that died is drawn dashed), and below them the utility and the robots'
prediction dispersion over time. An ``--out`` without an extension gets ``.png``.
"""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

import numpy as np


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:
        print(f"replay: error: {message}", file=sys.stderr)
        raise SystemExit(2)


def plot_record(run_dir: Path, out: Path, episode: int = 0) -> Path:
    """Draw episode ``episode`` of the record in ``run_dir`` to ``out`` (PNG; ``.png`` is appended
    to a name without an extension) and return the path written. A directory as ``out``, an
    unreadable record or an episode it does not hold -> ValueError."""
    out = Path(out)
    if out.is_dir():
        raise ValueError(f"--out {out} is a directory; give a file name such as {out / 'plot.png'}")
    if not out.suffix:
        # matplotlib would append .png itself; do it here so the returned path is the file written.
        out = out.with_name(out.name + ".png")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from swarm_runtime.record import load_record
    from swarm_runtime.stats import prediction_dispersion

    rec = load_record(run_dir)
    if not 0 <= episode < len(rec.episodes):
        why = "".join(f"; {name}: {reason}" for name, reason in rec.skipped_files.items()
                      if not name.startswith("robots"))
        raise ValueError(f"episode {episode} not in the record ({len(rec.episodes)} episode(s) saved{why})")
    ep = rec.episodes[episode]
    pos = ep["positions"]  # [T+1, N, 2]
    active = ep["active"]  # [T+1, N]
    fig, (ax_xy, ax_t) = plt.subplots(2, 1, figsize=(7, 9), gridspec_kw={"height_ratios": [3, 1]})
    colors = plt.cm.viridis(np.linspace(0, 1, pos.shape[1]))
    for i in range(pos.shape[1]):
        alive = active[:, i]
        last = int(np.flatnonzero(alive)[-1]) + 1 if alive.any() else 1
        style = "-" if alive[-1] else "--"
        ax_xy.plot(pos[:last, i, 0], pos[:last, i, 1], style, color=colors[i], lw=1)
        ax_xy.plot(pos[0, i, 0], pos[0, i, 1], "o", color=colors[i], ms=4)
        ax_xy.plot(pos[last - 1, i, 0], pos[last - 1, i, 1], "x", color=colors[i], ms=5)
    ax_xy.set_xlim(0, 1)
    ax_xy.set_ylim(0, 1)
    ax_xy.set_aspect("equal")
    ax_xy.set_title(f"{rec.config.run_id}: episode {episode}, {rec.config.robots} robots, "
                    f"faults {rec.config.faults}, {rec.config.clock}")
    t = np.arange(pos.shape[0]) * 0.1  # s
    ax_t.plot(t, ep["utility"], label="utility")
    disp = [prediction_dispersion(rec.z_hat[episode, s:s + 1], rec.predicted_active[episode, s:s + 1])
            for s in range(rec.z_hat.shape[1])]
    ax_t2 = ax_t.twinx()
    ax_t2.plot(np.arange(len(disp)) * 0.1, disp, color="tab:orange", label="prediction dispersion")
    ax_t.set_xlabel("time (s)")
    ax_t.set_ylabel("utility")
    ax_t2.set_ylabel("dispersion of Z_hat(t+4)")
    fig.tight_layout()
    out.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(out, dpi=110)
    plt.close(fig)
    return out


def main(argv: list[str] | None = None) -> int:
    """CLI entry point."""
    p = _Parser(prog="python -m swarm_runtime.replay", description=__doc__.splitlines()[0])
    p.add_argument("record", type=Path)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--episode", type=int, default=0)
    args = p.parse_args(argv)
    try:
        path = plot_record(args.record, args.out, args.episode)
    except (ValueError, OSError) as exc:
        print(f"replay: error: {exc}", file=sys.stderr)
        return 2
    print(f"wrote {path}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
