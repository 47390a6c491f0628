"""An animated replay of one episode of a `swarm-run` record: ``.gif`` (Pillow) or ``.mp4`` (ffmpeg).

Each frame shows the arena in metres: every robot's path so far (coloured by its id), where it is
now (a dot; a robot that died is a grey x where it left), the communication links of that frame,
and the simulated time, utility and robots alive in the title. ``.mp4`` takes ffmpeg from the
``imageio-ffmpeg`` package (``pip install imageio-ffmpeg``).
"""

from __future__ import annotations

import math
import subprocess
import tempfile
from pathlib import Path

import numpy as np

from physics_server.units import ARENA_SIDE_M, DT
from swarm_common.atomic import atomic_write
from swarm_runtime.replay import (DEFAULT_FPS, DEFAULT_STRIDE, add_robot_colour_bar, checked_out_path, load_episode,
                                  robot_colours, run_title, set_arena_axes)

MAX_FPS = 120.0


def animation_frames(n_frames: int, stride: int) -> list[int]:
    """The record frames an animation shows: every ``stride``-th from frame 0, and the last one."""
    frames = list(range(0, n_frames, stride))
    if frames[-1] != n_frames - 1:
        frames.append(n_frames - 1)
    return frames


def _writer(suffix: str, fps: float):
    """The matplotlib animation writer for ``suffix``; .mp4 without imageio-ffmpeg -> ValueError."""
    from matplotlib import animation, rcParams

    if suffix == ".gif":
        return animation.PillowWriter(fps=fps)
    try:
        import imageio_ffmpeg
    except ImportError:
        raise ValueError("an .mp4 needs ffmpeg: pip install imageio-ffmpeg (or write a .gif)") from None
    rcParams["animation.ffmpeg_path"] = imageio_ffmpeg.get_ffmpeg_exe()
    # yuv420p: the pixel format every player decodes (libx264 would otherwise keep RGB's 4:4:4).
    return animation.FFMpegWriter(fps=fps, codec="libx264", extra_args=["-pix_fmt", "yuv420p"])


def _link_segments(pos: np.ndarray, adjacency: np.ndarray) -> np.ndarray:
    """[L, 2, 2] one segment per undirected link (i < j) of one frame; pos [N, 2], adjacency [N, N]."""
    i, j = np.nonzero(np.triu(adjacency, k=1))
    return np.stack([pos[i], pos[j]], axis=1)


def animate_record(run_dir: Path, out: Path, episode: int = 0, *, stride: int = DEFAULT_STRIDE,
                   fps: float = DEFAULT_FPS) -> Path:
    """Animate episode ``episode`` of the record in ``run_dir`` into ``out`` (.gif or .mp4, by its
    suffix) and return the path written; a bad flag, record or episode -> one-line ValueError."""
    out = checked_out_path(out, ".gif")
    suffix = out.suffix.lower()
    if suffix not in (".gif", ".mp4"):
        raise ValueError(f"--out {out}: an animation is a .gif or an .mp4")
    if stride < 1:
        raise ValueError(f"--stride {stride} must be at least 1")
    if not (math.isfinite(fps) and 0 < fps <= MAX_FPS):
        raise ValueError(f"--fps {fps} must lie in (0, {MAX_FPS:g}]")
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib import animation
    from matplotlib.collections import LineCollection

    writer = _writer(suffix, fps)  # before the work: a missing ffmpeg is said at once
    rec, ep = load_episode(run_dir, episode)
    pos = ep["positions"] * ARENA_SIDE_M  # [T+1, N, 2] metres
    active = ep["active"]  # [T+1, N]
    adjacency = ep["adjacency"]  # [T+1, N, N]
    utility = ep["utility"]  # [T+1]
    n = pos.shape[1]
    colors = robot_colours(plt, n)
    fig, ax = plt.subplots(figsize=(7, 6.2), layout="constrained")
    set_arena_axes(ax)
    add_robot_colour_bar(fig, plt, ax, n)
    links = LineCollection([], colors="0.6", linewidths=0.6, zorder=1)
    ax.add_collection(links)
    trails = [ax.plot([], [], "-", color=colors[i], lw=0.8, alpha=0.6, zorder=2)[0] for i in range(n)]
    robots = ax.scatter(pos[0, :, 0], pos[0, :, 1], s=24, c=colors, zorder=3, label="robot (colour: id)")
    dead = ax.scatter([], [], s=30, marker="x", c="0.4", zorder=3, label="died")
    ax.plot([], [], color="0.6", lw=0.6, label="communication link")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), ncol=3, fontsize="small", frameon=False)
    title = run_title(rec, episode)

    def draw(frame: int):
        alive = active[frame]
        seen = active[:frame + 1]  # [frame+1, N]
        # Up to a robot's last active frame: where a robot that died left (an absent one never shows).
        ends = np.where(seen.any(axis=0), frame + 1 - np.argmax(seen[::-1], axis=0), 0)  # [N]
        gone = ~alive & (ends > 0)
        robots.set_offsets(pos[frame, alive].reshape(-1, 2))
        robots.set_facecolor(colors[alive])
        dead.set_offsets(pos[ends[gone] - 1, np.flatnonzero(gone)].reshape(-1, 2))
        links.set_segments(_link_segments(pos[frame], adjacency[frame] & alive[:, None] & alive[None, :]))
        for i, trail in enumerate(trails):
            trail.set_data(pos[:ends[i], i, 0], pos[:ends[i], i, 1])
        ax.set_title(f"{title}\nt = {frame * DT:.1f} s (frame {frame} of {len(utility) - 1}), "
                     f"utility {utility[frame]:+.3f}, alive {int(alive.sum())}/{n}", fontsize="small")
        return [robots, dead, links, *trails]

    draw(len(utility) - 1)  # the longest title: lay the figure out once, not per frame
    fig.canvas.draw()
    fig.set_layout_engine("none")
    anim = animation.FuncAnimation(fig, draw, frames=animation_frames(len(utility), stride), blit=False,
                                   repeat=False, cache_frame_data=False)
    try:
        with tempfile.TemporaryDirectory(prefix=".replay-", dir=out.parent if out.parent.is_dir() else None) as tmp:
            rendered = Path(tmp) / f"animation{suffix}"
            try:
                anim.save(rendered, writer=writer, dpi=100)
            except subprocess.CalledProcessError as exc:  # ffmpeg refused: its own words are on stderr
                raise ValueError(f"ffmpeg failed writing {out} (exit code {exc.returncode})") from None
            atomic_write(out, lambda handle: handle.write(rendered.read_bytes()))
    finally:
        plt.close(fig)
    return out
