"""Preview one trajectory of a split file: particle positions above the video, as in the paper.

Usage::

    python -m data_gen.preview data/train.h5 --trajectory 3 [--out PATH] [--frames 6] [--gif]

Writes ``<file stem>_traj<K>.png`` beside the file (or ``--out``): top row the particle
positions at several times, bottom row the video frame at the same times. ``--gif`` also writes
an animated GIF (same name, ``.gif``) of the positions beside the video over the whole
trajectory. Prints the paths written.

Figures are drawn on Matplotlib's Agg canvas directly (no pyplot, no global backend switch), so
the functions are safe to call from notebooks and headless jobs alike.
"""

from __future__ import annotations

import sys
from pathlib import Path

import h5py
import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure

from vdgns.config import CommandParser
from vdgns.data.schema import SchemaError, Trajectory, read_trajectory, validate
from vdgns.evaluation.plots import save_gif

#: Seconds between simulation frames.
FRAME_DT = 0.01
#: Scatter colour per material (the video colour may be too pale to see on white).
MATERIAL_COLOURS = {
    "water": "tab:blue",
    "snow": "tab:gray",
    "sand": "tab:orange",
    "elastic": "tab:green",
}


def _sim_frame(traj: Trajectory, video_frame: int) -> int:
    """Simulation frame shown by video frame ``video_frame``."""
    return min(video_frame * max(traj.video_stride, 1), traj.position.shape[0] - 1)


def _title(traj: Trajectory) -> str:
    text = f"{traj.material}, {traj.position.shape[1]} particles, seed {traj.seed}"
    if traj.material == "sand":
        text += f", friction angle {traj.friction_angle:.1f} deg"
    return text


def _draw_box(ax: Axes) -> None:
    """Unit box with thick walls, equal aspect, no ticks."""
    ax.plot([0, 1, 1, 0, 0], [0, 0, 1, 1, 0], color="black", lw=2)
    ax.set_xlim(-0.02, 1.02)
    ax.set_ylim(-0.02, 1.02)
    ax.set_aspect("equal")
    ax.set_xticks([])
    ax.set_yticks([])
    for spine in ax.spines.values():
        spine.set_visible(False)


def _marker_size(n_particles: int) -> float:
    return float(np.clip(600.0 / max(n_particles, 1), 1.0, 12.0))


def plot_trajectory(traj: Trajectory, n_frames: int = 6) -> Figure:
    """Figure with ``n_frames`` columns evenly spaced over the video: positions above, video below.

    Position panels use the unit box (x right, y up); video panels are drawn over the same box
    (row 0 of the image = y = 1), so the two rows line up.
    """
    n_video = traj.video.shape[0]
    if n_video < 1:
        raise ValueError("trajectory has no video frames")
    n_frames = max(1, min(int(n_frames), n_video))
    shown = np.unique(np.linspace(0, n_video - 1, n_frames).round().astype(int))
    colour = MATERIAL_COLOURS.get(traj.material, "tab:blue")
    size = _marker_size(traj.position.shape[1])

    fig = Figure(figsize=(2.0 * len(shown), 4.3), layout="constrained")
    FigureCanvasAgg(fig)
    axes = fig.subplots(2, len(shown), squeeze=False)
    for j, vf in enumerate(shown):
        sf = _sim_frame(traj, int(vf))
        top, bottom = axes[0, j], axes[1, j]
        p = traj.position[sf]
        top.scatter(p[:, 0], p[:, 1], s=size, c=colour, linewidths=0)
        _draw_box(top)
        top.set_title(f"t = {sf * FRAME_DT:.2f} s", fontsize=9)
        bottom.imshow(traj.video[vf], extent=(0, 1, 0, 1), interpolation="nearest")
        _draw_box(bottom)
    axes[0, 0].set_ylabel("positions")
    axes[1, 0].set_ylabel("video")
    fig.suptitle(_title(traj), fontsize=10)
    return fig


def write_animation(traj: Trajectory, path: str | Path, fps: int | None = None) -> Path:
    """Animated GIF of the positions (left) beside the video (right), one frame per video frame.

    ``fps`` defaults to real time: 1 / (video_stride * FRAME_DT) (20 fps for stride 5).
    """
    path = Path(path)
    stride = max(traj.video_stride, 1)
    if fps is None:
        fps = max(1, round(1.0 / (stride * FRAME_DT)))
    colour = MATERIAL_COLOURS.get(traj.material, "tab:blue")

    fig = Figure(figsize=(5.0, 2.7), dpi=80, layout="constrained")
    canvas = FigureCanvasAgg(fig)
    left, right = fig.subplots(1, 2)
    p0 = traj.position[0]
    scatter = left.scatter(
        p0[:, 0], p0[:, 1], s=_marker_size(traj.position.shape[1]), c=colour, linewidths=0
    )
    _draw_box(left)
    image = right.imshow(traj.video[0], extent=(0, 1, 0, 1), interpolation="nearest")
    _draw_box(right)
    title = fig.suptitle("", fontsize=9)

    frames = []
    for vf in range(traj.video.shape[0]):
        sf = _sim_frame(traj, vf)
        scatter.set_offsets(traj.position[sf])
        image.set_data(traj.video[vf])
        title.set_text(f"{traj.material}  t = {sf * FRAME_DT:.2f} s")
        canvas.draw()
        frames.append(np.asarray(canvas.buffer_rgba())[..., :3].copy())
    return save_gif(frames, path, fps)


def _parser() -> CommandParser:
    p = CommandParser(
        "python -m data_gen.preview",
        "Plot one trajectory of a vdgns split file: positions above its video.",
    )
    p.add_option("file", type=Path, help="split HDF5 file written by the generator (train.h5 ...)")
    p.add_option("--trajectory", "-k", type=int, required=True, help="trajectory index K")
    p.add_option(
        "--out", type=Path, default=None, help="PNG path (default <stem>_traj<K>.png beside FILE)"
    )
    p.add_option("--frames", type=int, default=6, help="number of time columns (default 6)")
    p.add_option("--gif", action="store_true", help="also write an animated GIF")
    return p


def main(argv: list[str] | None = None) -> int:
    """Command line entry point; returns the exit status (0 ok, 2 bad input)."""
    try:
        args = _parser().parse_args(argv)
        if args.frames < 1:
            raise ValueError(f"--frames must be >= 1, got {args.frames}")
        info = validate(args.file)
        n = len(info.names)
        k = args.trajectory
        if not 0 <= k < n:
            raise ValueError(
                f"--trajectory {k} is out of range: {args.file} holds {n} trajectories, "
                f"valid range 0..{n - 1}"
            )
        with h5py.File(args.file, "r") as f:
            traj = read_trajectory(f, info.names[k])
    except (SchemaError, ValueError, OSError) as e:
        print(f"preview: error: {e}", file=sys.stderr)
        return 2

    out = args.out or args.file.with_name(f"{args.file.stem}_traj{k}.png")
    out.parent.mkdir(parents=True, exist_ok=True)
    fig = plot_trajectory(traj, args.frames)
    fig.savefig(out, dpi=120)
    print(out)
    if args.gif:
        print(write_animation(traj, out.with_suffix(".gif")))
    return 0


if __name__ == "__main__":
    sys.exit(main())
