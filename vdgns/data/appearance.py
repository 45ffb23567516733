"""Appearance randomisation: training videos re-rendered with a fresh look at every draw.

A stored video shows one trajectory in one colour, one opacity and over one background photo
(paper, Task & Datasets). With 30 videos per material a video encoder can tell the training
videos apart by their look alone and learn nothing about the motion. With ``kind: random`` every
time a state is paired with a video, that video is rendered again from the stored positions of
its trajectory, through the generator's own renderer (:mod:`data_gen.render`), with a colour,
an opacity and a background drawn anew, and (``mirror``) mirrored left-right half of the time:
the box and gravity are symmetric, so a mirrored trajectory is as physical as the original.
The motion, and so the material, is all that stays the same between draws.

The blob masks depend only on the positions, so they are computed once per trajectory when the
data set opens (packed bits, 40 kB per 80-frame video: 2 s and 33 MB for 800 trajectories) and
a draw costs only the compositing.
A style is drawn from a seed that the sampler fixes per (seed, epoch, sample), so the videos are
the same in any number of DataLoader workers and on every DDP rank.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import h5py
import numpy as np

from data_gen import render
from vdgns.data import schema
from vdgns.data.schema import SplitInfo

KINDS = ("stored", "random")


@dataclass
class AppearanceConfig:
    """How training videos look.

    Args:
        kind: ``random`` (the default) - every draw re-rendered from the stored positions with
            a random colour, opacity and background (validation and test videos are never
            re-rendered); ``stored`` - the videos as ``make data`` rendered them (the paper).
        mirror: with ``random``, mirror half of the draws left-right.
        backgrounds: folder of photographs to draw backgrounds from; ``None``: the pool the data
            set was rendered with (its generator config).
        held_out_backgrounds: the last n photographs of the pool (sorted by file name) are never
            drawn, so only the stored test videos that show them do: a stricter test.
    """

    kind: str = "random"
    mirror: bool = True
    backgrounds: str | None = None
    held_out_backgrounds: int = 0


class Style(NamedTuple):
    """One video's look: colour (3,) in [0, 1], opacity, background index, mirrored or not."""

    colour: np.ndarray
    opacity: float
    background: int
    mirror: bool


class Restyler:
    """Re-renders the videos of one split file with any :class:`Style`.

    Args:
        info: the split (its generator config gives the renderer's settings).
        config: the appearance options.
        video_frames: frames of every video (the first ones).
        option: the option name that error messages cite.
    """

    def __init__(
        self,
        info: SplitInfo,
        config: AppearanceConfig,
        video_frames: int,
        option: str = "data.appearance",
    ) -> None:
        video = info.config.get("video", {})
        self.stride = int(video.get("stride", 5))
        self.size = int(video.get("size", 64))
        self.radius_px = float(video.get("particle_radius_px", 2.0))
        self.closing = int(video.get("closing", 5))
        self.video_frames = int(video_frames)
        self.mirror = bool(config.mirror)
        folder = config.backgrounds if config.backgrounds is not None else video.get("backgrounds")
        try:
            pool = render.load_backgrounds(folder, self.size)
        except ValueError as e:
            raise ValueError(f"{option}.backgrounds: {e}") from None
        n_out = int(config.held_out_backgrounds)
        if not 0 <= n_out < len(pool):
            where = folder or render.BACKGROUND_DIR
            raise ValueError(
                f"{option}.held_out_backgrounds={n_out} leaves no background to draw from: the "
                f"pool ({where}) has {len(pool)} photographs; hold out 0 to {len(pool) - 1}, or "
                f"pass a larger folder with --{option}.backgrounds DIR"
            )
        self.names = [name for name, _ in pool]
        self.images = np.stack([image for _, image in pool])
        self.n_drawn = len(pool) - n_out
        self.held_out = self.names[self.n_drawn :]
        self._masks: dict[int, np.ndarray] = {}
        self._mask_shape = (self.video_frames, self.size, self.size)

    def draw(self, rng: np.random.Generator) -> Style:
        """A random style, drawn as the generator draws one (then the mirror coin)."""
        colour, opacity, background = render.random_style(rng, self.n_drawn)
        mirror = bool(rng.random() < 0.5) if self.mirror else False
        return Style(colour, opacity, background, mirror)

    def stored_style(self, group: h5py.Group) -> Style:
        """The style a trajectory was stored with (its background must be in the pool)."""
        name = str(group.attrs["background"])
        if name not in self.names:
            raise ValueError(
                f"{group.file.filename}: trajectory {group.name} was rendered over {name!r}, "
                f"which is not in the background pool {self.names}"
            )
        a = group.attrs
        return Style(np.asarray(a["colour"]), float(a["opacity"]), self.names.index(name), False)

    def add_mask(self, k: int, position: np.ndarray) -> None:
        """Compute and keep the blob masks of trajectory ``k`` from its positions (T, N, 2)."""
        frames = position[:: self.stride][: self.video_frames]
        mask = render.particle_mask(frames, self.size, self.radius_px, self.closing)
        self._masks[k] = np.packbits(mask, axis=None)

    def mask(self, k: int, group: h5py.Group) -> np.ndarray:
        """Blob masks (F, H, W) bool of trajectory ``k`` (``group``), computed once."""
        if k not in self._masks:
            self.add_mask(k, schema.read(group["position"]))
        packed = self._masks[k]
        count = int(np.prod(self._mask_shape))
        return np.unpackbits(packed, count=count).reshape(self._mask_shape).view(bool)

    def render(self, k: int, group: h5py.Group, style: Style) -> np.ndarray:
        """Video (F, H, W, 3) uint8 of trajectory ``k`` with ``style``."""
        mask, background = self.mask(k, group), self.images[style.background]
        if style.mirror:
            mask, background = mask[:, :, ::-1], background[:, ::-1]
        return render.composite(mask, style.colour, style.opacity, np.ascontiguousarray(background))
