"""Tests of the video renderer and the background photographs (data_gen.render)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import scipy.ndimage as ndi
from PIL import Image

from data_gen.render import (
    BACKGROUND_DIR,
    composite,
    load_backgrounds,
    particle_mask,
    random_style,
    render_video,
)

SIZE = 64
GRAY = np.full((SIZE, SIZE, 3), 128, dtype=np.uint8)
RED = np.array([1.0, 0.0, 0.0])


def disc_points(centre: tuple[float, float], radius: float, spacing: float = 0.01) -> np.ndarray:
    """Points of a square lattice inside a disc: (N, 2) float32, like a solver's initial disc."""
    g = np.arange(-radius, radius + 1e-9, spacing)
    x, y = np.meshgrid(g, g)
    keep = x**2 + y**2 <= radius**2
    return (np.stack([x[keep], y[keep]], axis=1) + np.asarray(centre)).astype(np.float32)


def blob(video: np.ndarray, background: np.ndarray) -> np.ndarray:
    """(F, H, W) bool: pixels that differ from the background."""
    return np.any(video != background[None], axis=-1)


def pixel_centroid(mask: np.ndarray) -> np.ndarray:
    """(row, col) centroid of a (H, W) mask in continuous pixel coordinates."""
    r, c = np.nonzero(mask)
    return np.array([r.mean() + 0.5, c.mean() + 0.5])


@pytest.mark.parametrize("centre", [(0.3, 0.7), (0.5, 0.5), (0.8, 0.2), (0.62, 0.41)])
def test_blob_centroid_matches_particles(centre: tuple[float, float]) -> None:
    pts = disc_points(centre, 0.1)
    video = render_video(pts[None], RED, 1.0, GRAY, stride=1)
    got = pixel_centroid(blob(video, GRAY)[0])
    want = np.array([(1 - pts[:, 1].mean()) * SIZE, pts[:, 0].mean() * SIZE])
    assert np.abs(got - want).max() < 1.0


def test_blob_area_close_to_disc_area() -> None:
    pts = disc_points((0.5, 0.5), 0.15)
    area = blob(render_video(pts[None], RED, 1.0, GRAY, stride=1), GRAY)[0].sum()
    # Disc of radius 0.15*64 = 9.6 px, grown by about the particle radius (2 px) at the rim.
    assert np.pi * 9.6**2 < area < np.pi * 11.6**2


def test_orientation_top_is_y_one() -> None:
    top = disc_points((0.5, 0.9), 0.05)
    right = disc_points((0.9, 0.5), 0.05)
    v_top = blob(render_video(top[None], RED, 1.0, GRAY, stride=1), GRAY)[0]
    v_right = blob(render_video(right[None], RED, 1.0, GRAY, stride=1), GRAY)[0]
    rows, cols = np.nonzero(v_top)
    assert rows.max() < SIZE // 4 and abs(cols.mean() + 0.5 - SIZE / 2) < 1
    rows, cols = np.nonzero(v_right)
    assert cols.min() > 3 * SIZE // 4 and abs(rows.mean() + 0.5 - SIZE / 2) < 1


def test_single_particle_is_a_disc_of_radius_two() -> None:
    # Particle at the centre of pixel (32, 16): pixel centres within 2 px -> 13 pixels.
    pos = np.array([[[16.5 / SIZE, 1 - 32.5 / SIZE]]], dtype=np.float32)
    m = particle_mask(pos, SIZE, 2.0, closing=1)[0]
    assert m.sum() == 13 and m[32, 16] and m[30, 16] and m[32, 18] and not m[30, 18]
    # A lone disc survives the 5x5 closing (closing is extensive).
    assert (particle_mask(pos, SIZE, 2.0, closing=5)[0] >= m).all()


def test_closing_merges_particles_and_keeps_border_pixels() -> None:
    rng = np.random.default_rng(0)
    # Sparse particles (gaps wider than a disc) in the interior and hugging all four walls.
    inner = rng.uniform(0.3, 0.7, size=(60, 2))
    walls = np.concatenate(
        [
            np.stack([np.linspace(0, 1, 20), np.full(20, 0.005)], 1),
            np.stack([np.linspace(0, 1, 20), np.full(20, 0.995)], 1),
            np.stack([np.full(20, 0.002), np.linspace(0, 1, 20)], 1),
            np.stack([np.full(20, 0.999), np.linspace(0, 1, 20)], 1),
        ]
    )
    pos = np.concatenate([inner, walls])[None].astype(np.float32)
    raw = particle_mask(pos, SIZE, 2.0, closing=1)[0]
    closed = particle_mask(pos, SIZE, 2.0, closing=5)[0]
    assert (closed >= raw).all(), "closing lost blob pixels"
    assert closed.sum() > raw.sum()
    assert closed[0].all() and closed[-1].all() and closed[:, 0].all() and closed[:, -1].all()
    # Away from the border it is exactly scipy's 5x5 binary closing.
    ref = ndi.binary_closing(raw, structure=np.ones((5, 5), bool))
    assert (closed[5:-5, 5:-5] == ref[5:-5, 5:-5]).all()
    # The interior particles form one connected blob.
    labels, n = ndi.label(closed[12:-12, 12:-12])
    assert n == 1


def test_colour_and_opacity() -> None:
    bg = load_backgrounds()[5][1]
    pts = disc_points((0.5, 0.5), 0.2)[None]
    colour = np.array([0.2, 0.9, 0.4])
    opaque = render_video(pts, colour, 1.0, bg, stride=1)
    m = particle_mask(pts, SIZE)[0]
    assert (opaque[0][m] == np.rint(255 * colour).astype(np.uint8)).all()
    assert (opaque[0][~m] == bg[~m]).all()

    half = render_video(pts, colour, 0.5, bg, stride=1)[0]
    want = np.rint(0.5 * bg.astype(float) + 0.5 * 255 * colour)
    assert np.abs(half[m].astype(float) - want[m]).max() <= 0.5
    assert (half[~m] == bg[~m]).all()

    other = render_video(pts, np.array([0.9, 0.1, 0.1]), 0.7, bg, stride=1)[0]
    assert not np.array_equal(other, half) and not np.array_equal(other, opaque[0])


def test_composite_formula() -> None:
    rng = np.random.default_rng(1)
    bg = rng.integers(0, 256, (SIZE, SIZE, 3), dtype=np.uint8)
    mask = rng.random((3, SIZE, SIZE)) < 0.3
    colour, alpha = rng.random(3), 0.73
    out = composite(mask, colour, alpha, bg)
    m = mask[..., None].astype(float)
    want = bg * (1 - alpha * m) + 255 * colour * alpha * m
    assert out.dtype == np.uint8 and out.shape == (3, SIZE, SIZE, 3)
    assert np.abs(out - want).max() <= 0.5 + 1e-9


@pytest.mark.parametrize("t, stride, frames", [(400, 5, 80), (401, 5, 81), (7, 5, 2), (10, 1, 10)])
def test_frame_count_and_stride(t: int, stride: int, frames: int) -> None:
    pos = np.zeros((t, 30, 2), dtype=np.float32)
    pos[..., 0] = 0.5
    pos[..., 1] = np.linspace(0.9, 0.1, t)[:, None]  # falls steadily
    video = render_video(pos, RED, 1.0, GRAY, stride=stride)
    assert video.shape == (frames, SIZE, SIZE, 3) and video.dtype == np.uint8
    # Frame i shows simulation frame i * stride.
    for i in (0, frames - 1):
        single = render_video(pos[i * stride : i * stride + 1], RED, 1.0, GRAY, stride=1)[0]
        assert np.array_equal(video[i], single)


def test_bad_inputs() -> None:
    pos = np.full((4, 3, 2), 0.5, dtype=np.float32)
    with pytest.raises(ValueError, match="shape"):
        render_video(pos[..., 0], RED, 1.0, GRAY)
    with pytest.raises(ValueError, match="background"):
        render_video(pos, RED, 1.0, GRAY[:32])
    with pytest.raises(ValueError, match="closing"):
        render_video(pos, RED, 1.0, GRAY, closing=4)
    with pytest.raises(ValueError, match="colour"):
        render_video(pos, np.array([2.0, 0, 0]), 1.0, GRAY)


def test_nan_and_outside_particles_are_skipped() -> None:
    pos = np.array([[[np.nan, 0.5], [5.0, 5.0], [0.5, 0.5]]], dtype=np.float32)
    m = particle_mask(pos, SIZE)[0]
    assert m.sum() == particle_mask(pos[:, 2:], SIZE)[0].sum() > 0


def test_random_style_reproducible() -> None:
    a = [random_style(np.random.default_rng(7), 10) for _ in range(2)]
    assert np.array_equal(a[0][0], a[1][0]) and a[0][1:] == a[1][1:]
    rng = np.random.default_rng(0)
    styles = [random_style(rng, 10) for _ in range(300)]
    colours = np.array([s[0] for s in styles])
    opacities = np.array([s[1] for s in styles])
    indices = {s[2] for s in styles}
    assert colours.shape == (300, 3) and colours.min() >= 0 and colours.max() <= 1
    assert opacities.min() >= 0.5 and opacities.max() <= 1.0
    assert indices == set(range(10))
    assert isinstance(styles[0][1], float) and isinstance(styles[0][2], int)


# ---------------------------------------------------------------- backgrounds


def test_ten_bundled_backgrounds_look_like_photos() -> None:
    bgs = load_backgrounds()
    names = [n for n, _ in bgs]
    assert len(bgs) == 10 and names == sorted(names)
    assert (BACKGROUND_DIR / "README.md").exists()
    readme = (BACKGROUND_DIR / "README.md").read_text()
    for name, img in bgs:
        assert name in readme, f"{name} missing from backgrounds/README.md"
        assert img.shape == (SIZE, SIZE, 3) and img.dtype == np.uint8
        # Many distinct colours (a constant image has one, a two-colour pattern two).
        assert len(np.unique(img.reshape(-1, 3), axis=0)) >= 64, name
        # Non-trivial texture: what a linear ramp fitted per channel leaves is large.
        gray = img.astype(float).mean(axis=2)
        rr, cc = np.mgrid[:SIZE, :SIZE]
        design = np.stack([np.ones(SIZE * SIZE), rr.ravel(), cc.ravel()], axis=1)
        coef, *_ = np.linalg.lstsq(design, gray.ravel(), rcond=None)
        assert (gray.ravel() - design @ coef).std() > 10, name
    flat = np.stack([img.astype(float).ravel() for _, img in bgs])
    diffs = np.abs(flat[:, None] - flat[None]).mean(axis=2)
    assert diffs[~np.eye(10, dtype=bool)].min() > 10, "two backgrounds are (nearly) the same"


def test_user_background_folder(tmp_path: Path) -> None:
    rng = np.random.default_rng(0)
    Image.fromarray(rng.integers(0, 256, (120, 200, 3), dtype=np.uint8)).save(tmp_path / "b.png")
    Image.fromarray(rng.integers(0, 256, (50, 30), dtype=np.uint8)).save(tmp_path / "a.JPG")
    rgba = rng.integers(0, 256, (64, 64, 4), dtype=np.uint8)
    Image.fromarray(rgba, "RGBA").save(tmp_path / "c.png")
    (tmp_path / "notes.txt").write_text("not an image")
    bgs = load_backgrounds(tmp_path, size=32)
    assert [n for n, _ in bgs] == ["a.JPG", "b.png", "c.png"]
    for _, img in bgs:
        assert img.shape == (32, 32, 3) and img.dtype == np.uint8
    # The 64x64 RGBA image at 64: only the alpha channel is dropped.
    full = dict(load_backgrounds(tmp_path))
    assert np.array_equal(full["c.png"], rgba[..., :3])


def test_missing_or_empty_background_folder(tmp_path: Path) -> None:
    missing = tmp_path / "nope"
    with pytest.raises(ValueError, match="nope.*does not exist"):
        load_backgrounds(missing)
    (tmp_path / "readme.txt").write_text("x")
    with pytest.raises(ValueError, match=f"{tmp_path.name}.*no image"):
        load_backgrounds(tmp_path)
