"""The LightningDataModule: states of the HDF5 splits, each paired with a video of its class.

A sample is the state of trajectory k at frame t, i.e. the positions x_{t-C} .. x_t, with the
target acceleration a_t = x_{t+1} - 2 x_t + x_{t-1}, and a video of *another* trajectory of the
*same* material (the paper's class-matched batching), chosen anew every time the state is drawn.

The pairing is decided by :class:`PairedSampler`, a ``DistributedSampler`` that yields
``state * n_trajectories + video_trajectory`` codes: it is seeded by (seed, epoch), so every
rank agrees on it, it varies between epochs, and each worker only decodes and reads. Graphs are
built after the batch reaches its device (``on_after_batch_transfer``), with training noise only
while the trainer trains; validation and test see clean data.
"""

from __future__ import annotations

import math
import os
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import lightning as L
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader, Dataset, DistributedSampler

from vdgns import schema
from vdgns.appearance import KINDS, AppearanceConfig, Restyler
from vdgns.features import Graph, NoiseConfig, Stats, build_graph

PAIRINGS = ("other", "any")
REPO = Path(__file__).resolve().parents[1]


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
            (:mod:`vdgns.appearance`); the sampler then yields ``(code, style seed)`` pairs.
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

    def _check_positions(self) -> None:
        """Positions that are not a simulation (NaN or inf, every particle at the origin, no
        motion at all: :func:`vdgns.schema.check_positions`) would poison training silently:
        refuse them, naming the trajectory. Reading them also checks their Fletcher-32 sums,
        and gives the re-rendering its blob masks (made here once, shared by forked workers),
        and the moments of the target accelerations per material (:attr:`target_moments`)."""
        #: per material: number of target values (states x particles), their sum and sum of
        #: squares per coordinate (float64), over this split's states
        self.target_moments = np.zeros((len(schema.MATERIALS), 5))
        t = self.frames
        with h5py.File(self.path, "r") as f:
            for k, name in enumerate(self.names):
                position = schema.read(f[name]["position"])
                acc = position[t + 1].astype(np.float64) - 2 * position[t] + position[t - 1]
                row = self.target_moments[self.material_index[k]]
                row[0] += acc.shape[0] * acc.shape[1]
                row[1:3] += acc.sum((0, 1))
                row[3:5] += np.square(acc).sum((0, 1))
                problem = schema.check_positions(position)
                if problem:
                    raise DataError(
                        f"{self.path}: trajectory {name} {problem}; {schema.REGENERATE}"
                    )
                if self.restyler is not None:
                    self.restyler.add_mask(k, position)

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
        return state

    def read_window(self, k: int, t: int) -> np.ndarray:
        """Positions x_{t-C} .. x_{t+1}: (C + 2, N, 2) float32."""
        return schema.read(self.file[self.names[k]]["position"], np.s_[t - self.history : t + 2])

    def read_video(self, k: int, style_seed: int | None = None) -> np.ndarray:
        """Video of trajectory ``k``: as stored, or re-rendered with the style drawn from
        ``style_seed`` (only where the dataset re-renders, see ``appearance``)."""
        if style_seed is None or self.restyler is None:
            return schema.read(self.file[self.names[k]]["video"], np.s_[: self.video_frames])
        group = self.file[self.names[k]]
        style = self.restyler.draw(np.random.default_rng(style_seed))
        return self.restyler.render(k, group, style)

    def __getitem__(self, code: int | tuple[int, int]) -> dict:
        code, style_seed = code if isinstance(code, tuple) else (code, None)
        state, video = divmod(int(code), self.n_traj)
        k, t = self.state(state)
        w = torch.from_numpy(self.read_window(k, t)).transpose(0, 1)  # (N, C + 2, 2)
        return {
            "window": w[:, :-1],
            "target": w[:, -1] - 2 * w[:, -2] + w[:, -3],
            "video": torch.from_numpy(self.read_video(video, style_seed)),
            "material": int(self.material_index[k]),
            "video_material": int(self.material_index[video]),
            "trajectory": k,
            "video_trajectory": video,
            "frame": t,
        }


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


@dataclass
class Batch:
    """What the LightningModules see: the graph and the per-state data."""

    graph: Graph
    video: Tensor  # (S, F, 64, 64, 3) uint8
    material: Tensor  # (S,) class index of the state
    video_material: Tensor  # (S,) class index of the paired video (always equal to material)
    trajectory: Tensor
    video_trajectory: Tensor
    frame: Tensor
    extra: dict = field(default_factory=dict)

    @property
    def num_states(self) -> int:
        return len(self.material)


class VideoStateDataModule(L.LightningDataModule):
    """Class-matched state/video batches of a data set made by ``make data``.

    Args:
        root: data folder with ``train.h5``, ``val.h5``, ``test.h5``, ``sweep.h5``, ``metadata.json``.
        batch_size: states per batch, per device (DDP multiplies it by the number of devices).
        history: C past velocities (3 in the paper).
        radius: connectivity radius R; ``None`` takes the data set's (0.12).
        first_frame: frames before it are excluded (the first second) from validation, test and
            every evaluation.
        train_first_frame: frames before it are excluded from the training states; ``None`` takes
            ``first_frame`` (the paper). A lower value also trains on the first second: the fall
            and the impacts, where the materials differ most.
        video_frames: frames of each video fed to the encoder (``None``: all 80, 4 s at 20 fps).
        pairing: ``"other"`` (a video of another trajectory of the same material, the authors') or
            ``"any"`` (the state's own trajectory allowed).
        noise: training noise (``kind``: gaussian as the paper, random_walk as DeepMind, or none).
        appearance: how training videos look (``kind``: stored as the paper, or random: every
            draw re-rendered with a random colour, opacity, background and mirror image).
        val_split: split used for ``val/*`` and checkpoint selection: ``val``, a split of its own
            (the paper has train and test only; choosing on test would flatter Table 1).
        val_state_stride: validate on every n-th state to keep validation cheap.
        num_workers: DataLoader worker processes (each opens its own HDF5 handle).
        seed: seed of shuffling and pairing.
        verify: check every file against the sha256 that ``metadata.json`` records (once per
            file version, cached: :func:`vdgns.schema.verify_files`); ``False`` trusts it unread.
    """

    def __init__(
        self,
        root: str = "data/paper",
        batch_size: int = 8,
        history: int = 3,
        radius: float | None = None,
        first_frame: int = 100,
        train_first_frame: int | None = None,
        video_frames: int | None = None,
        pairing: str = "other",
        noise: NoiseConfig = NoiseConfig(),  # noqa: B008 - a frozen-by-convention default
        appearance: AppearanceConfig = AppearanceConfig(),  # noqa: B008
        val_split: str = "val",
        val_state_stride: int = 10,
        num_workers: int = 0,
        seed: int = 0,
        verify: bool = True,
    ) -> None:
        super().__init__()
        if pairing not in PAIRINGS:
            raise DataError(f"data.pairing={pairing!r}: choose one of {PAIRINGS}")
        if batch_size < 1:
            raise DataError(f"data.batch_size={batch_size}: must be at least 1")
        if train_first_frame is not None and train_first_frame < 0:
            raise DataError(
                f"data.train_first_frame={train_first_frame}: must be a frame index (0 or more), "
                f"or null to train from data.first_frame"
            )
        self.save_hyperparameters(logger=False)  # the entry point logs the whole config
        self.root = resolve_root(root)
        self.noise = noise if isinstance(noise, NoiseConfig) else NoiseConfig(**noise)
        self.appearance = (
            appearance
            if isinstance(appearance, AppearanceConfig)
            else AppearanceConfig(**appearance)
        )
        if self.appearance.kind not in KINDS:
            raise DataError(f"data.appearance.kind={self.appearance.kind!r}: choose one of {KINDS}")
        self.metadata = schema.load_metadata(self.root)
        #: the files' verified identity; ``dataset_hash`` is what runs record
        self.verification = schema.verify_files(self.root, self.metadata, skip=not verify)
        self.dataset_hash = self.verification.dataset_hash
        self.stats = Stats.from_metadata(self.metadata, radius)
        self._stats_device: dict = {}
        self.datasets: dict[str, StateDataset] = {}

    # ------------------------------------------------------------------ datasets and loaders
    def dataset(self, split: str, state_stride: int = 1) -> StateDataset:
        key = f"{split}/{state_stride}"
        if key not in self.datasets:
            path = schema.split_path(self.root, split)
            if not path.exists() and split == "val":
                preset = self.metadata.get("preset", "<preset>")
                raise DataError(
                    f"{path} is missing: {self.root} was made before the presets had a validation "
                    f"split. Add it with `python -m data_gen --preset {preset} --out {self.root}` "
                    f"(`make data PRESET={preset}`; the existing files stay as they are), or "
                    f"validate on another split with --data.val_split"
                )
            if not path.exists():
                raise DataError(
                    f"{path} is missing: the data folder {self.root} has no {split!r} split; "
                    f"{schema.REGENERATE}"
                )
            h = self.hparams
            first = h.first_frame
            if split == "train" and h.get("train_first_frame") is not None:
                first = h.train_first_frame
            self.datasets[key] = StateDataset(
                path,
                h.history,
                first,
                h.video_frames,
                h.pairing,
                state_stride,
                appearance=self.appearance if split == "train" else None,
            )
        return self.datasets[key]

    def setup(self, stage: str | None = None) -> None:
        if stage in (None, "fit"):
            self.dataset("train")
            self.dataset(self.hparams.val_split, self.hparams.val_state_stride)
        if stage in (None, "test"):
            self.dataset("test")

    def _loader(self, ds: StateDataset, train: bool) -> DataLoader:
        world, rank = 1, 0
        if self.trainer is not None:
            world, rank = self.trainer.world_size, self.trainer.global_rank
        sampler = PairedSampler(
            ds, seed=self.hparams.seed, num_replicas=world, rank=rank, per_epoch=train
        )
        nw = self.hparams.num_workers
        return DataLoader(
            ds,
            batch_size=self.hparams.batch_size,
            sampler=sampler,
            collate_fn=collate,
            num_workers=nw,
            persistent_workers=nw > 0,
            pin_memory=False,
        )

    def train_dataloader(self) -> DataLoader:
        return self._loader(self.dataset("train"), train=True)

    def val_dataloader(self) -> DataLoader:
        return self._loader(
            self.dataset(self.hparams.val_split, self.hparams.val_state_stride), train=False
        )

    def test_dataloader(self) -> DataLoader:
        return self._loader(self.dataset("test"), train=False)

    def material_target_scale(self) -> tuple[Tensor, Tensor]:
        """Per material: the mean squared z-scored target acceleration over the training states
        (z-scored with this data set's statistics), and the number of training states."""
        ds = self.dataset("train")
        mom = ds.target_moments
        mean = self.stats.acc_mean.double().numpy()
        std = self.stats.acc_std.double().numpy()
        n = np.maximum(mom[:, :1], 1.0)
        # E[((a - m) / s)^2] = (E[a^2] - 2 m E[a] + m^2) / s^2, per coordinate, then averaged
        z2 = (mom[:, 3:5] / n - 2 * mean * mom[:, 1:3] / n + mean**2) / std**2
        counts = np.bincount(ds.material_index, minlength=len(schema.MATERIALS)) * len(ds.frames)
        return torch.from_numpy(z2.mean(1)), torch.from_numpy(counts)

    # ------------------------------------------------------------------ graphs on the device
    def stats_on(self, device: torch.device) -> Stats:
        key = str(device)
        if key not in self._stats_device:
            self._stats_device[key] = self.stats.to(device)
        return self._stats_device[key]

    def make_batch(
        self,
        raw: dict,
        noise: NoiseConfig | None = None,
        generator: torch.Generator | None = None,
        stats: Stats | None = None,
    ) -> Batch:
        """Graph features (with ``noise`` if given) of a collated batch, on its device.

        ``stats``: the normalisation statistics of the graph, the model's (``model.stats``, saved
        with it) wherever there is a model; None: this data set's own (``metadata.json``).
        """
        stats = self.stats_on(raw["window"].device) if stats is None else stats
        graph = build_graph(
            raw["window"],
            raw["batch"],
            stats,
            target=raw["target"],
            noise=noise,
            generator=generator,
        )
        return Batch(
            graph=graph,
            video=raw["video"],
            material=raw["material"],
            video_material=raw["video_material"],
            trajectory=raw["trajectory"],
            video_trajectory=raw["video_trajectory"],
            frame=raw["frame"],
        )

    def on_after_batch_transfer(self, batch: dict, dataloader_idx: int) -> Batch:
        """The batch's graph, built with the statistics of the model being trained or evaluated
        (the ones it de-normalises its predictions with), noisy only while training."""
        training = self.trainer is not None and self.trainer.training
        model = self.trainer.lightning_module if self.trainer is not None else None
        stats = model.stats if model is not None and hasattr(model, "stats") else None
        return self.make_batch(batch, self.noise if training else None, stats=stats)


def steps_per_epoch(n_states: int, batch_size: int, world_size: int = 1) -> int:
    return math.ceil(n_states / (batch_size * world_size))
