"""The states of one HDF5 split, each paired with a video of its class.

A sample is the state of trajectory k at frame t, i.e. the positions x_{t-C} .. x_t, with the
target acceleration a_t = x_{t+1} - 2 x_t + x_{t-1}, and a video of *another* trajectory of the
*same* material (the paper's class-matched batching), chosen anew every time the state is drawn.

The pairing is decided by :class:`PairedSampler`, a ``DistributedSampler`` that yields
``state * n_trajectories + video_trajectory`` codes: it is seeded by (seed, epoch), so every
rank agrees on it, it varies between epochs, and each worker only decodes and reads.
"""

from __future__ import annotations

import os
from pathlib import Path

import h5py
import numpy as np
import torch
from torch.utils.data import Dataset, DistributedSampler

from vdgns.data import schema
from vdgns.data.appearance import AppearanceConfig, Restyler

PAIRINGS = ("other", "any")
REPO = Path(__file__).resolve().parents[2]


class DataError(ValueError):
    """Bad data or data options; the message names the file or option and the fix."""


def resolve_root(root: str | Path) -> Path:
    """``root`` as given, or relative to the repository (so `data/paper` works from anywhere)."""
    p = Path(root)
    if not p.is_absolute() and not p.exists() and (REPO / p).exists():
        return REPO / p
    return p


class StateDataset(Dataset):
    """States of one split. Opens its HDF5 file lazily, once per worker process.

    Args:
        path: split file (``train.h5`` ...).
        history: C, the number of past velocities.
        first_frame: frames before it are never part of a state (the paper drops the first second).
        video_frames: frames of each video fed to the encoder (``None``: all, i.e. the whole 4 s).
        pairing: ``"other"`` - a video of another trajectory of the same material (the authors');
            ``"any"`` - any video of the material, its own trajectory included.
        state_stride: keep every n-th state (cheaper validation).
        appearance: with ``kind: random``, every video drawn is re-rendered with a random look
            (:mod:`vdgns.data.appearance`); the sampler then yields ``(code, style seed)`` pairs.
        cache_bytes: keep up to this many bytes of the trajectories' positions and stored videos
            in memory once read, for the samples drawn after (validation and test: every state of
            a trajectory, and every state paired with the same video, read them again); 0 reads
            every sample from the file. Per process: each DataLoader worker holds its own.
    """

    def __init__(
        self,
        path: str | Path,
        history: int = 3,
        first_frame: int = 100,
        video_frames: int | None = None,
        pairing: str = "other",
        state_stride: int = 1,
        appearance: AppearanceConfig | None = None,
        cache_bytes: int = 0,
    ) -> None:
        if pairing not in PAIRINGS:
            raise DataError(f"pairing={pairing!r}: choose one of {PAIRINGS}")
        if history < 1:
            raise DataError(f"history={history}: need at least one past velocity")
        self.path = Path(path)
        self.info = schema.validate(self.path, min_frames=history + 2)
        self.history, self.pairing = history, pairing
        n_frames = self.info.n_frames
        t0 = first_frame + history  # the whole input window lies after the excluded first second
        if t0 > n_frames - 2:
            raise DataError(
                f"{self.path}: trajectories have {n_frames} frames, too few for first_frame={first_frame} "
                f"and history={history} (need at least {t0 + 2}); lower data.first_frame or make longer trajectories"
            )
        self.frames = np.arange(t0, n_frames - 1, state_stride)  # current frame t of each state
        self.names = self.info.names
        self.material_index = np.array([schema.MATERIALS.index(m) for m in self.info.materials])
        self.friction_angle = np.array(self.info.friction_angles)
        self.n_traj = len(self.names)
        self.video_frames = self.info.n_video_frames if video_frames is None else int(video_frames)
        if not 1 <= self.video_frames <= self.info.n_video_frames:
            raise DataError(
                f"video_frames={video_frames}: the videos of {self.path} have {self.info.n_video_frames} frames"
            )
        self.restyler: Restyler | None = None
        if appearance is not None and appearance.kind == "random":
            try:
                self.restyler = Restyler(self.info, appearance, self.video_frames)
            except ValueError as e:
                raise DataError(str(e)) from None
        self._check_positions()
        # candidate videos of every trajectory: same material (and another trajectory for "other")
        self.candidates: list[np.ndarray] = []
        for k in range(self.n_traj):
            same = np.flatnonzero(self.material_index == self.material_index[k])
            if pairing == "other":
                same = same[same != k]
            if len(same) == 0:
                m = schema.MATERIALS[self.material_index[k]]
                raise DataError(
                    f"{self.path}: material {m!r} has a single trajectory, so no video of another "
                    f"trajectory to pair with; make more trajectories per material or use pairing='any'"
                )
            self.candidates.append(same)
        self._file: h5py.File | None = None
        self._file_pid: int | None = None
        self.cache_bytes = int(cache_bytes)
        self._held: dict[tuple, np.ndarray] = {}
        self._held_bytes = 0

    def _check_positions(self) -> None:
        """Positions that are not a simulation (NaN or inf, every particle at the origin, no
        motion at all: :func:`vdgns.data.schema.check_positions`) would poison training silently:
        refuse them, naming the trajectory. Reading them also checks their Fletcher-32 sums,
        and gives the re-rendering its blob masks (made here once, shared by forked workers),
        and the moments of the target accelerations per material and frame
        (:attr:`target_moments_by_frame`)."""
        #: per material and state frame (``self.frames``): number of target values (particles),
        #: their sum and sum of squares per coordinate (float64), over this split's trajectories
        self.target_moments_by_frame = np.zeros((len(schema.MATERIALS), len(self.frames), 5))
        t = self.frames
        with h5py.File(self.path, "r") as f:
            for k, name in enumerate(self.names):
                position = schema.read(f[name]["position"])
                acc = position[t + 1].astype(np.float64) - 2 * position[t] + position[t - 1]
                rows = self.target_moments_by_frame[self.material_index[k]]
                rows[:, 0] += acc.shape[1]
                rows[:, 1:3] += acc.sum(1)
                rows[:, 3:5] += np.square(acc).sum(1)
                problem = schema.check_positions(position)
                if problem:
                    raise DataError(
                        f"{self.path}: trajectory {name} {problem}; {schema.REGENERATE}"
                    )
                if self.restyler is not None:
                    self.restyler.add_mask(k, position)

    @property
    def target_moments(self) -> np.ndarray:
        """(materials, 5): :attr:`target_moments_by_frame` summed over the frames."""
        return self.target_moments_by_frame.sum(1)

    def __len__(self) -> int:
        return self.n_traj * len(self.frames)

    def state(self, i: int) -> tuple[int, int]:
        """(trajectory, frame t) of state ``i``."""
        return i // len(self.frames), int(self.frames[i % len(self.frames)])

    def draw_videos(self, states: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        """A random class-matched video trajectory for every state index in ``states``."""
        traj = states // len(self.frames)
        u = rng.random(len(states))
        return np.array(
            [self.candidates[k][int(x * len(self.candidates[k]))] for k, x in zip(traj, u)]
        )

    @property
    def file(self) -> h5py.File:
        """The split's HDF5 file, opened in the process that reads it: every DataLoader worker
        opens its own handle, also when forked from a parent that has one open already (an HDF5
        handle must not be shared between processes)."""
        if self._file is None or self._file_pid != os.getpid():
            self._file = h5py.File(self.path, "r")
            self._file_pid = os.getpid()
        return self._file

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_file"] = None
        state["_held"], state["_held_bytes"] = {}, 0
        return state

    def _hold(self, key: tuple, read) -> np.ndarray:
        """``read()``, kept for the next call with ``key`` while the cache has room."""
        arr = self._held.get(key)
        if arr is None:
            arr = read()
            if self._held_bytes + arr.nbytes <= self.cache_bytes:
                self._held[key] = arr
                self._held_bytes += arr.nbytes
        return arr

    def read_positions(self, k: int, frames: slice = slice(None)) -> np.ndarray:
        """Positions of trajectory ``k`` at ``frames``: (T, N, 2) float32 (checked on read)."""
        return schema.read(self.file[self.names[k]]["position"], np.s_[frames])

    def read_window(self, k: int, t: int) -> np.ndarray:
        """Positions x_{t-C} .. x_{t+1}: (C + 2, N, 2) float32."""
        return self.read_positions(k, slice(t - self.history, t + 2))

    def read_video(
        self, k: int, style_seed: int | None = None, frames: int | None = None
    ) -> np.ndarray:
        """Video of trajectory ``k``, its first ``frames`` frames (``None``: ``video_frames``): as
        stored, or re-rendered with the style drawn from ``style_seed`` (only where the dataset
        re-renders, see ``appearance``)."""
        n = self.video_frames if frames is None else int(frames)
        if style_seed is None or self.restyler is None:
            return schema.read(self.file[self.names[k]]["video"], np.s_[:n])
        group = self.file[self.names[k]]
        style = self.restyler.draw(np.random.default_rng(style_seed))
        return self.restyler.render(k, group, style)[:n]

    def sample(
        self, window: np.ndarray, k: int, t: int, video: int, frames: np.ndarray | None = None
    ) -> dict:
        """The sample of state (``k``, ``t``) paired with the video of trajectory ``video``.

        ``window`` is x_{t-C} .. x_{t+1} ``(C + 2, N, 2)``; the target is the acceleration
        a_t = x_{t+1} - 2 x_t + x_{t-1}. ``frames``: the video's frames, or ``None`` where the
        caller encodes videos itself (an empty tensor then).
        """
        w = torch.from_numpy(np.ascontiguousarray(window)).transpose(0, 1)  # (N, C + 2, 2)
        return {
            "window": w[:, :-1],
            "target": w[:, -1] - 2 * w[:, -2] + w[:, -3],
            "video": (
                torch.zeros(0, dtype=torch.uint8) if frames is None else torch.from_numpy(frames)
            ),
            "material": int(self.material_index[k]),
            "video_material": int(self.material_index[video]),
            "trajectory": int(k),
            "video_trajectory": int(video),
            "frame": int(t),
        }

    def __getitem__(self, code: int | tuple[int, int]) -> dict:
        code, style_seed = code if isinstance(code, tuple) else (code, None)
        state, video = divmod(int(code), self.n_traj)
        k, t = self.state(state)
        if not self.cache_bytes:
            window, frames = self.read_window(k, t), self.read_video(video, style_seed)
        else:
            window = self._hold(("position", k), lambda: self.read_positions(k))
            window = window[t - self.history : t + 2].copy()
            if style_seed is None or self.restyler is None:
                frames = self._hold(("video", video), lambda: self.read_video(video))
            else:  # a new look every draw: nothing to keep
                frames = self.read_video(video, style_seed)
        return self.sample(window, k, t, video, frames)


class PairedSampler(DistributedSampler):
    """Shuffles states and pairs each with a class-matched video, anew every epoch.

    Yields ``state * n_trajectories + video_trajectory``, or ``(that code, style seed)`` where
    the dataset re-renders its videos (the seed fixes the video's look). A ``DistributedSampler``: with
    ``num_replicas`` ranks each takes every ``num_replicas``-th code of the same sequence, and
    Lightning calls ``set_epoch`` on it (and does not wrap it again).

    Args:
        per_epoch: draw a new order and new pairings every epoch (training); otherwise one fixed,
            seeded order and pairing (validation and test: comparable across epochs, and a
            partial pass with ``limit_val_batches`` still covers every material).
    """

    def __init__(
        self,
        dataset: StateDataset,
        shuffle: bool = True,
        seed: int = 0,
        num_replicas: int = 1,
        rank: int = 0,
        drop_last: bool = False,
        per_epoch: bool = True,
    ) -> None:
        super().__init__(
            dataset,
            num_replicas=num_replicas,
            rank=rank,
            shuffle=shuffle,
            seed=seed,
            drop_last=drop_last,
        )
        self.per_epoch = per_epoch

    def codes(self) -> np.ndarray:
        """The pairing codes of this epoch, for all ranks."""
        ds: StateDataset = self.dataset
        rng = np.random.default_rng([self.seed, self.epoch if self.per_epoch else 0])
        states = rng.permutation(len(ds)) if self.shuffle else np.arange(len(ds))
        return states * ds.n_traj + ds.draw_videos(states, rng)

    def style_seeds(self, n: int) -> np.ndarray:
        """One seed per drawn sample for the look of its video, from (seed, epoch) like the
        pairing (a separate stream, so the pairing is the same with and without re-rendering)."""
        rng = np.random.default_rng([self.seed, self.epoch if self.per_epoch else 0, 1])
        return rng.integers(2**62, size=n)

    def __iter__(self):
        codes = self.codes()
        if self.drop_last:
            codes = codes[: self.total_size]
        else:
            codes = np.concatenate([codes, codes[: self.total_size - len(codes)]])
        mine = slice(self.rank, self.total_size, self.num_replicas)
        if self.dataset.restyler is None:
            return iter(codes[mine].tolist())
        seeds = self.style_seeds(self.total_size)
        return iter(zip(codes[mine].tolist(), seeds[mine].tolist()))


def window_speed(window: torch.Tensor, batch: torch.Tensor, num_states: int) -> torch.Tensor:
    """(S,) the fastest particle velocity of each state's input window ``(N, C + 1, 2)``
    (positions x_{t-C} .. x_t of the states ``batch`` numbers), in box units per frame."""
    speed = (window[:, 1:] - window[:, :-1]).norm(dim=2).amax(1)
    out = torch.zeros(num_states, dtype=speed.dtype, device=speed.device)
    return out.scatter_reduce_(0, batch, speed, "amax", include_self=True)


def collate(samples: list[dict]) -> dict:
    """Concatenate states of different particle counts into one flat batch."""
    sizes = torch.tensor([s["window"].shape[0] for s in samples])
    out = {
        "window": torch.cat([s["window"] for s in samples]),
        "target": torch.cat([s["target"] for s in samples]),
        "batch": torch.repeat_interleave(torch.arange(len(samples)), sizes),
        "video": torch.stack([s["video"] for s in samples]),
    }
    for key in ("material", "video_material", "trajectory", "video_trajectory", "frame"):
        out[key] = torch.tensor([s[key] for s in samples])
    return out
