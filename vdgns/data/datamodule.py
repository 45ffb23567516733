"""The LightningDataModule: loaders of class-matched state/video samples
(:mod:`vdgns.data.dataset`), and their graphs.

Graphs are built after the batch reaches its device (``on_after_batch_transfer``), with training
noise only while the trainer trains; validation and test see clean data.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import lightning as L
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import DataLoader

from vdgns.data import schema
from vdgns.data.appearance import KINDS, AppearanceConfig
from vdgns.data.dataset import (
    PAIRINGS,
    DataError,
    PairedSampler,
    StateDataset,
    collate,
    resolve_root,
    window_speed,
)
from vdgns.data.features import Graph, NoiseConfig, Stats, build_graph

#: Bytes of positions and videos an evaluation split (every split but ``train``) keeps in memory
#: once read (:class:`StateDataset`'s ``cache_bytes``): the `paper` test split needs ~0.2 GB.
EVAL_CACHE_BYTES = 1 << 30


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
    #: (S,) the fastest particle velocity of each state's input window, before any noise
    speed: Tensor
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
            file version, cached: :func:`vdgns.data.schema.verify_files`); ``False`` trusts it unread.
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
                cache_bytes=0 if split == "train" else EVAL_CACHE_BYTES,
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

    def material_target_scale(self, split_frame: int | None = None) -> tuple[Tensor, Tensor]:
        """Per material: the mean squared z-scored target acceleration over the training states
        (z-scored with this data set's statistics), and the number of training states.

        ``split_frame``: the same, (2, materials), for the states from that frame on (row 0) and
        before it (row 1); ``first_frame + history`` splits the states whose window reaches into
        the first second from those after it."""
        ds = self.dataset("train")
        by_frame = ds.target_moments_by_frame
        n_traj = np.bincount(ds.material_index, minlength=len(schema.MATERIALS))
        if split_frame is None:
            groups = [np.ones(len(ds.frames), bool)]
        else:
            later = ds.frames >= split_frame
            groups = [later, ~later]
        mean = self.stats.acc_mean.double().numpy()
        std = self.stats.acc_std.double().numpy()
        scales, counts = [], []
        for sel in groups:
            mom = by_frame[:, sel].sum(1)
            n = np.maximum(mom[:, :1], 1.0)
            # E[((a - m) / s)^2] = (E[a^2] - 2 m E[a] + m^2) / s^2, per coordinate, then averaged
            z2 = (mom[:, 3:5] / n - 2 * mean * mom[:, 1:3] / n + mean**2) / std**2
            scales.append(z2.mean(1) * (mom[:, 0] > 0))
            counts.append(n_traj * int(sel.sum()))
        if split_frame is None:
            return torch.from_numpy(scales[0]), torch.from_numpy(counts[0])
        return torch.from_numpy(np.stack(scales)), torch.from_numpy(np.stack(counts))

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
        edge_index: Tensor | None = None,
    ) -> Batch:
        """Graph features (with ``noise`` if given) of a collated batch, on its device.

        ``stats``: the normalisation statistics of the graph, the model's (``model.stats``, saved
        with it) wherever there is a model; None: this data set's own (``metadata.json``).
        ``edge_index``: the edges of a graph of the same batch built before, where ``noise``
        leaves the positions as they are (:func:`vdgns.data.features.build_graph`).
        """
        stats = self.stats_on(raw["window"].device) if stats is None else stats
        graph = build_graph(
            raw["window"],
            raw["batch"],
            stats,
            target=raw["target"],
            noise=noise,
            generator=generator,
            material=raw["material"],
            edge_index=edge_index,
        )
        return Batch(
            graph=graph,
            video=raw["video"],
            material=raw["material"],
            video_material=raw["video_material"],
            trajectory=raw["trajectory"],
            video_trajectory=raw["video_trajectory"],
            frame=raw["frame"],
            speed=window_speed(raw["window"], raw["batch"], len(raw["material"])),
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
