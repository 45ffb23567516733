"""Tests of the trajectory preview tool (data_gen.preview)."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import h5py
import numpy as np
import pytest
from PIL import Image

from data_gen.preview import main, plot_trajectory, write_animation
from data_gen.render import load_backgrounds, random_style, render_video
from vdgns.data.schema import Trajectory, write_file_attrs, write_trajectory

REPO = Path(__file__).resolve().parents[1]
STRIDE = 5


def falling_disc(seed: int, material: str, n_frames: int = 40) -> Trajectory:
    """A disc of particles falling under gravity onto the floor, rendered like the generator."""
    rng = np.random.default_rng(seed)
    centre = rng.uniform(0.3, 0.7, size=2)
    radius = 0.12
    g = np.arange(-radius, radius + 1e-9, 0.02)
    x, y = np.meshgrid(g, g)
    keep = x**2 + y**2 <= radius**2
    p0 = np.stack([x[keep], y[keep]], axis=1) + centre
    t = np.arange(n_frames) * 0.01
    drop = 0.5 * 9.8 * t**2
    pos = np.repeat(p0[None], n_frames, axis=0)
    pos[..., 1] -= drop[:, None]
    low = pos[..., 1].min(axis=1, keepdims=True)
    pos[..., 1] += np.maximum(0.02 - low, 0.0)  # rest on the floor
    pos = pos.astype(np.float32)
    backgrounds = load_backgrounds()
    colour, opacity, bg = random_style(rng, len(backgrounds))
    video = render_video(pos, colour, opacity, backgrounds[bg][1], stride=STRIDE)
    return Trajectory(
        position=pos,
        video=video,
        material=material,
        friction_angle=45.0 if material == "sand" else 0.0,
        seed=seed,
        centre=centre,
        radius=radius,
        colour=colour,
        opacity=opacity,
        background=backgrounds[bg][0],
        video_stride=STRIDE,
    )


@pytest.fixture(scope="module")
def split_file(tmp_path_factory: pytest.TempPathFactory) -> Path:
    path = tmp_path_factory.mktemp("data") / "test.h5"
    trajs = [falling_disc(0, "sand"), falling_disc(1, "water")]
    with h5py.File(path, "w") as f:
        write_file_attrs(f, "test", len(trajs), {"preset": "unit-test"}, "test")
        for i, traj in enumerate(trajs):
            write_trajectory(f, i, traj)
    return path


def check_image(path: Path, frames: int | None = None) -> None:
    assert path.exists() and path.stat().st_size > 0
    with Image.open(path) as im:
        im.verify()
    if frames is not None:
        with Image.open(path) as im:
            assert im.n_frames == frames


def test_main_writes_png_and_gif(split_file: Path, tmp_path: Path, capsys) -> None:
    out = tmp_path / "preview" / "sand.png"
    assert (
        main([str(split_file), "--trajectory", "0", "--out", str(out), "--frames", "4", "--gif"])
        == 0
    )
    printed = capsys.readouterr().out.split()
    assert printed == [str(out), str(out.with_suffix(".gif"))]
    check_image(out)
    check_image(out.with_suffix(".gif"), frames=40 // STRIDE)


def test_default_output_beside_file(split_file: Path) -> None:
    assert main([str(split_file), "--trajectory", "1"]) == 0
    check_image(split_file.with_name("test_traj1.png"))


def test_trajectory_out_of_range(split_file: Path, capsys) -> None:
    assert main([str(split_file), "--trajectory", "2"]) != 0
    err = capsys.readouterr().err
    assert "out of range" in err and "0..1" in err
    assert main([str(split_file), "--trajectory", "-1"]) != 0


def test_missing_file(tmp_path: Path, capsys) -> None:
    assert main([str(tmp_path / "absent.h5"), "--trajectory", "0"]) != 0
    assert "absent.h5 does not exist" in capsys.readouterr().err


def test_plot_functions(split_file: Path, tmp_path: Path) -> None:
    traj = falling_disc(2, "elastic", n_frames=12)
    fig = plot_trajectory(traj, n_frames=10)  # more columns than video frames: clamped
    assert len(fig.axes) == 2 * traj.video.shape[0]
    path = write_animation(traj, tmp_path / "a.gif")
    check_image(path, frames=traj.video.shape[0])


def test_subprocess_cli(split_file: Path, tmp_path: Path) -> None:
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    out = tmp_path / "cli.png"
    ok = subprocess.run(
        [
            sys.executable,
            "-m",
            "data_gen.preview",
            str(split_file),
            "--trajectory",
            "1",
            "--out",
            str(out),
        ],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.strip() == str(out)
    check_image(out)
    bad = subprocess.run(
        [sys.executable, "-m", "data_gen.preview", str(split_file), "--trajectory", "5"],
        cwd=REPO,
        env=env,
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert bad.returncode != 0 and "valid range 0..1" in bad.stderr
