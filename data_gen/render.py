"""Render particle trajectories as the paper's 64x64 RGB videos (paper, Task & Datasets).

Each particle is a filled disc of about 2 px radius on a black canvas; a ``closing x closing``
morphological closing merges the discs into one blob; the blob gets one RGB colour and one
opacity per video and is alpha-composited over a background photograph::

    out = bg * (1 - alpha * mask) + 255 * colour * alpha * mask

Image orientation: row 0 is the top of the box (y = 1); pixel column = x * size,
pixel row = (1 - y) * size (continuous coordinates, pixel (r, c) has its centre at
(r + 0.5, c + 0.5)).

Everything is vectorised over frames and particles: rendering 80 frames of 300 particles takes a
few milliseconds. This module imports only numpy and Pillow.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np
from PIL import Image, ImageOps

#: The 10 committed background photographs (see ``backgrounds/README.md``).
BACKGROUND_DIR = Path(__file__).resolve().parent / "backgrounds"
#: File suffixes :func:`load_backgrounds` reads (case-insensitive).
IMAGE_SUFFIXES: tuple[str, ...] = (".png", ".jpg", ".jpeg")


def _box_filter(a: np.ndarray, half: int, dilate: bool) -> np.ndarray:
    """Binary dilation (or erosion) of (F, H, W) ``a`` by a (2*half+1)^2 square, per frame.

    Separable shifted ORs (ANDs) along the two image axes. Pixels beyond the array are neutral
    (absent for dilation, present for erosion); the caller pads so this never matters.
    """
    op = np.logical_or if dilate else np.logical_and
    for axis in (1, 2):
        out = a.copy()
        n = a.shape[axis]
        for s in range(1, half + 1):
            hi = [slice(None)] * 3
            lo = [slice(None)] * 3
            hi[axis], lo[axis] = slice(s, None), slice(None, n - s)
            hi_t, lo_t = tuple(hi), tuple(lo)
            op(out[hi_t], a[lo_t], out=out[hi_t])
            op(out[lo_t], a[hi_t], out=out[lo_t])
        a = out
    return a


def particle_mask(
    frames: np.ndarray,
    size: int = 64,
    particle_radius_px: float = 2.0,
    closing: int = 5,
) -> np.ndarray:
    """Blob masks (F, size, size) bool of particle frames (F, N, 2) in the unit box.

    Discs are drawn on a canvas padded on every side, the closing runs on the padded canvas and
    the result is cropped: the blob is what an unbounded canvas would give, so no blob pixel is
    lost at the image border. Non-finite positions are skipped.
    """
    frames = np.asarray(frames, dtype=np.float64)
    if frames.ndim != 3 or frames.shape[2] != 2:
        raise ValueError(f"particle frames must have shape (F, N, 2), got {frames.shape}")
    if closing < 1 or closing % 2 == 0:
        raise ValueError(f"closing must be a positive odd size in pixels, got {closing}")
    if particle_radius_px <= 0:
        raise ValueError(f"particle_radius_px must be positive, got {particle_radius_px}")
    n_frames = frames.shape[0]
    half = closing // 2
    m = int(math.ceil(particle_radius_px))
    # Content drawn beyond the image reaches the image's closing only from within 2*half px.
    pad = 2 * half + 2 * m + 1
    side = size + 2 * pad

    # Continuous pixel coordinates in the padded canvas: (F, N).
    prow = (1.0 - frames[..., 1]) * size + pad
    pcol = frames[..., 0] * size + pad
    ok = np.isfinite(prow) & np.isfinite(pcol)
    prow = np.where(ok, prow, -1.0)
    pcol = np.where(ok, pcol, -1.0)
    base_r = np.floor(prow)
    base_c = np.floor(pcol)
    # Whole stencil inside the padded canvas, else the particle is far outside and dropped.
    ok &= (base_r >= m) & (base_r < side - m) & (base_c >= m) & (base_c < side - m)

    # A point at pixel coordinate p lies in pixel floor(p); every pixel centre within the radius
    # is at most m = ceil(radius) pixels from it along each axis. Squared distance from each
    # particle to the centres of the (2m+1)^2 stencil pixels,
    # separably: row part (F, N, S) + column part (F, N, S) -> (F, N, S, S).
    off = np.arange(-m, m + 1, dtype=np.float32) + 0.5
    dr2 = np.square((base_r - prow).astype(np.float32)[..., None] + off)
    dc2 = np.square((base_c - pcol).astype(np.float32)[..., None] + off)
    dr2[~ok] = np.inf
    inside = dr2[..., :, None] + dc2[..., None, :] <= np.float32(particle_radius_px**2)

    # Flat canvas index of every stencil pixel: particle base + fixed stencil offsets.
    ioff = np.arange(-m, m + 1)
    stencil = (ioff[:, None] * side + ioff[None, :]).astype(np.int64)  # (S, S)
    base = np.where(ok, base_r * side + base_c, 0).astype(np.int64)
    base += (np.arange(n_frames, dtype=np.int64) * side * side)[:, None]
    flat = (base[..., None, None] + stencil)[inside]
    canvas = np.zeros(n_frames * side * side, dtype=bool)
    canvas[flat] = True
    canvas = canvas.reshape(n_frames, side, side)

    if half > 0:
        canvas = _box_filter(_box_filter(canvas, half, dilate=True), half, dilate=False)
    return canvas[:, pad : pad + size, pad : pad + size]


def composite(
    mask: np.ndarray, colour: np.ndarray, opacity: float, background: np.ndarray
) -> np.ndarray:
    """Alpha-composite blob masks (F, H, W) bool over ``background`` (H, W, 3) uint8.

    Returns (F, H, W, 3) uint8: ``bg * (1 - a*m) + 255 * colour * a * m`` rounded.
    """
    colour = np.asarray(colour, dtype=np.float64).reshape(-1)
    if colour.shape != (3,) or not np.all((colour >= 0) & (colour <= 1)):
        raise ValueError(f"colour must be 3 RGB values in [0, 1], got {colour}")
    if not 0.0 <= float(opacity) <= 1.0:
        raise ValueError(f"opacity must be in [0, 1], got {opacity}")
    background = np.asarray(background)
    if background.shape != mask.shape[1:] + (3,) or background.dtype != np.uint8:
        raise ValueError(
            f"background must be a {mask.shape[1]}x{mask.shape[2]}x3 uint8 image, "
            f"got {background.shape} {background.dtype}"
        )
    a = float(opacity)
    blended = background.astype(np.float64) * (1.0 - a) + 255.0 * a * colour
    blended = np.clip(np.rint(blended), 0, 255).astype(np.uint8)
    # The background everywhere, then the blob pixels only (a few percent of a frame): several
    # times faster than a `where` over every byte, and the same values.
    out = np.empty(mask.shape + (3,), dtype=np.uint8)
    out[:] = background
    blob = np.flatnonzero(mask)
    out.reshape(-1, 3)[blob] = blended.reshape(-1, 3)[blob % (mask.shape[1] * mask.shape[2])]
    return out


def render_video(
    position: np.ndarray,
    colour: np.ndarray,
    opacity: float,
    background: np.ndarray,
    stride: int = 5,
    size: int = 64,
    particle_radius_px: float = 2.0,
    closing: int = 5,
) -> np.ndarray:
    """Render simulation frames 0, stride, 2*stride, ... of a trajectory as a video.

    Args:
        position: (T, N, 2) particle positions in the unit box (x right, y up).
        colour: (3,) RGB in [0, 1], one per video.
        opacity: blob opacity alpha in [0, 1] (the generator draws it from [0.5, 1]).
        background: (size, size, 3) uint8 photograph.
        stride: simulation frames per video frame (400 frames, stride 5 -> 80 frames, 20 fps).
        size: image side in pixels.
        particle_radius_px: disc radius of one particle in pixels.
        closing: side in pixels of the square structuring element of the closing (odd).

    Returns:
        (ceil(T / stride), size, size, 3) uint8 video, row 0 = top of the box (y = 1).
    """
    position = np.asarray(position)
    if position.ndim != 3 or position.shape[2] != 2:
        raise ValueError(f"position must have shape (T, N, 2), got {position.shape}")
    if stride < 1:
        raise ValueError(f"stride must be >= 1, got {stride}")
    mask = particle_mask(position[::stride], size, particle_radius_px, closing)
    return composite(mask, colour, opacity, background)


def _square_rgb(image: Image.Image, size: int) -> np.ndarray:
    """Centre-crop a PIL image to a square and resize it (Lanczos) to (size, size, 3) uint8."""
    image = ImageOps.exif_transpose(image).convert("RGB")
    w, h = image.size
    m = min(w, h)
    left, top = (w - m) // 2, (h - m) // 2
    image = image.crop((left, top, left + m, top + m))
    if image.size != (size, size):
        image = image.resize((size, size), Image.Resampling.LANCZOS)
    return np.asarray(image, dtype=np.uint8).copy()


def load_backgrounds(
    directory: str | Path | None = None, size: int = 64
) -> list[tuple[str, np.ndarray]]:
    """Background photographs as (file name, (size, size, 3) uint8) pairs, sorted by file name.

    ``directory=None`` gives the 10 committed photos of ``data_gen/backgrounds``; otherwise every
    png/jpg/jpeg file of ``directory`` (not recursive), centre-cropped to a square and resized.
    """
    folder = BACKGROUND_DIR if directory is None else Path(directory).expanduser()
    hint = (
        "pass a folder that holds .png/.jpg/.jpeg photographs, "
        "or leave the option unset to use the 10 bundled photos"
    )
    if not folder.is_dir():
        raise ValueError(f"background folder {folder} does not exist: {hint}")
    files = sorted(
        p for p in folder.iterdir() if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES
    )
    if not files:
        raise ValueError(f"background folder {folder} holds no image files: {hint}")
    out: list[tuple[str, np.ndarray]] = []
    for p in files:
        try:
            with Image.open(p) as im:
                out.append((p.name, _square_rgb(im, size)))
        except OSError as e:
            raise ValueError(
                f"background image {p} cannot be read ({e}): replace or remove it"
            ) from None
    return out


def random_style(rng: np.random.Generator, n_backgrounds: int) -> tuple[np.ndarray, float, int]:
    """Draw one video's style: (colour (3,) ~ U[0, 1]^3, opacity ~ U[0.5, 1], background index).

    Always three draws in this order, so a seeded generator reproduces the same styles.
    """
    if n_backgrounds < 1:
        raise ValueError(f"n_backgrounds must be >= 1, got {n_backgrounds}")
    colour = rng.uniform(0.0, 1.0, size=3)
    opacity = float(rng.uniform(0.5, 1.0))
    index = int(rng.integers(n_backgrounds))
    return colour, opacity, index
