"""The paper's Results computed from a trained simulator and its data module: plain functions.

No Lightning trainer and no MLflow here: a model (a :class:`vdgns.models.simulator.Simulator`, VDGNS or
the baseline) and a :class:`vdgns.data.datamodule.VideoStateDataModule` in, numpy results out. Every
function runs under ``torch.no_grad()`` in eval mode on the model's device and batches many
states into one graph (at most ``max_nodes`` particles per forward pass); the numbers are then
reduced by :mod:`vdgns.evaluation.metrics`:

* :func:`one_step` - one-step acceleration MSE of every (strided) state -> Table 1;
* :func:`rollouts` - 1 s -> 4 s rollouts of the test trajectories, Wasserstein-1 per frame;
* :func:`noise_robustness` - one-step MSE under the training noise scaled by each level;
* :func:`latent_space` - PCA + KDE of the test videos' encodings (VDGNS only);
* :func:`silhouette_vs_length` - silhouette score of the encodings vs video length (VDGNS);
* :func:`encoding_probe` - the material read from the test videos' P by classifiers fitted on
  the training videos' P (VDGNS);
* :func:`linearity` - R^2 of predictions along encoding interpolations (VDGNS);
* :func:`friction_sweep` - one-step MSE per friction angle of the ``sweep`` split.

Pairing: as in training, a state is paired with a video of *another* trajectory of the same
class, drawn with a fixed seed (the data module's ``pairing`` decides for :func:`one_step`);
in the friction sweep a class is a friction angle, so the video is of another trajectory with
the same angle, or the state's own one when the angle has a single trajectory. Each video is
encoded once and its encoding reused by every state it is paired with (identical to encoding
it per state); an :class:`EncodingCache` passed as ``encodings`` to several studies of one
evaluation (the callbacks do) encodes each split's videos once for all of them. The baseline
has no video: its P is the one-hot class of the state (sand for the whole sweep); the
latent-space studies do not apply to it.

MSEs are in raw units (box units per frame^2), the plain mean over the particles and the two
dimensions of a state, i.e. without the authors' 4x error.
"""

from __future__ import annotations

from collections.abc import Iterator, Sequence
from contextlib import contextmanager
from dataclasses import dataclass

import numpy as np
import torch
from sklearn.decomposition import PCA
from torch import Tensor

from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.dataset import DataError, StateDataset, collate
from vdgns.data.features import NoiseConfig
from vdgns.data.schema import MATERIALS
from vdgns.evaluation import metrics
from vdgns.models.factored import reuse_buffers
from vdgns.models.rollout import WALLS, rollout

#: Most particles in one graph (one forward pass); bounds the memory of the edge latents.
MAX_NODES = 30_000
#: Videos encoded per forward pass of the video encoder.
VIDEO_CHUNK = 16
NOISE_LEVELS: tuple[float, ...] = (0.0, 0.1, 0.25, 0.5, 1.0, 2.0)
VIDEO_LENGTHS: tuple[int, ...] = (5, 10, 20, 40, 80)

__all__ = [
    "EncodingCache",
    "EncodingProbeResult",
    "FrictionResult",
    "LatentResult",
    "LinearityResult",
    "NoiseResult",
    "OneStepResult",
    "RolloutResult",
    "SilhouetteResult",
    "encode_videos",
    "encoding_probe",
    "friction_sweep",
    "latent_space",
    "linearity",
    "noise_robustness",
    "one_step",
    "rollouts",
    "silhouette_vs_length",
]


# --------------------------------------------------------------------------- helpers


def _require_video(model, what: str) -> None:
    if not model.takes_video:
        raise ValueError(
            f"{what} needs a VDGNS model: the {getattr(model, 'model_name', 'given')} model has "
            f"no video encoder"
        )


@contextmanager
def evaluating(model):
    """``torch.no_grad()`` and eval mode, restoring the model's previous mode afterwards."""
    was_training = model.training
    model.eval()
    try:
        with torch.no_grad():
            yield
    finally:
        model.train(was_training)


def _device(model) -> torch.device:
    return next(model.parameters()).device


def read_videos(ds: StateDataset, trajectories: Sequence[int], frames: int | None) -> np.ndarray:
    """(K, F, 64, 64, 3) uint8 videos; ``frames=None`` takes the data module's ``video_frames``."""
    return np.stack([ds.read_video(k, frames=frames) for k in trajectories])


def _encode(model, videos: np.ndarray) -> Tensor:
    """(K, P) encodings on the model's device of uint8 videos ``(K, F, 64, 64, 3)``, chunked."""
    device = _device(model)
    out = [
        model.encode_video(torch.from_numpy(videos[i : i + VIDEO_CHUNK]).to(device))
        for i in range(0, len(videos), VIDEO_CHUNK)
    ]
    return torch.cat(out)


class EncodingCache:
    """Encodings of whole splits' videos, each split encoded once per model and frame count and
    the same tensor handed to every study that asks again (identical numbers).

    Valid only while the model's weights stay as they are: :mod:`vdgns.evaluation.callbacks`
    keeps one per evaluation round.
    """

    def __init__(self) -> None:
        self._tables: dict[tuple, Tensor] = {}

    def table(self, model, ds: StateDataset, frames: int | None = None) -> Tensor:
        """(K, P) encodings of the videos of every trajectory of ``ds`` on the model's device;
        ``frames=None``: the data module's ``video_frames``."""
        n = ds.video_frames if frames is None else int(frames)
        key = (id(model), str(ds.path), n)
        if key not in self._tables:
            with evaluating(model):
                self._tables[key] = _encode(model, read_videos(ds, range(ds.n_traj), n))
        return self._tables[key]


def encode_videos(
    model, ds: StateDataset, frames: int | None = None, encodings: EncodingCache | None = None
) -> np.ndarray:
    """(K, P) physical encodings of the videos of every trajectory of ``ds`` (VDGNS).

    ``frames``: the first ``frames`` frames of each video; ``None`` the data module's
    ``video_frames`` (what the model was trained on). ``encodings``: taken from (and kept in)
    that cache.
    """
    _require_video(model, "encode_videos")
    cache = EncodingCache() if encodings is None else encodings
    return cache.table(model, ds, frames).cpu().double().numpy()


def _state_batches(
    ds: StateDataset, states: np.ndarray, videos: np.ndarray, max_nodes: int
) -> Iterator[tuple[np.ndarray, dict]]:
    """Collated batches of the states ``states`` (indices into ``ds``) paired with ``videos``.

    Yields ``(positions in states, raw batch)`` with at most ``max_nodes`` particles per batch
    (at least one state). Each trajectory's positions are read once per run of its states.
    """
    c = ds.history
    samples: list[dict] = []
    index: list[int] = []
    nodes = 0
    cached_k, positions = -1, None
    for i, (s, v) in enumerate(zip(states, videos)):
        k, t = ds.state(int(s))
        if k != cached_k:
            cached_k, positions = k, ds.read_positions(k)
        n = positions.shape[1]
        if samples and nodes + n > max_nodes:
            yield np.array(index), collate(samples)
            samples, index, nodes = [], [], 0
        samples.append(ds.sample(positions[t - c : t + 2], k, t, int(v)))
        index.append(i)
        nodes += n
    if samples:
        yield np.array(index), collate(samples)


def _to(raw: dict, device: torch.device) -> dict:
    return {k: v.to(device) for k, v in raw.items()}


def _per_state_mean(values: Tensor, batch: Tensor, n_states: int) -> Tensor:
    """(S,) mean over the particles of each state of per-particle ``values (N,)``."""
    total = torch.zeros(n_states, dtype=values.dtype, device=values.device)
    total.index_add_(0, batch, values)
    return total / torch.bincount(batch, minlength=n_states).clamp(min=1)


def state_errors(
    model,
    dm: VideoStateDataModule,
    ds: StateDataset,
    states: np.ndarray,
    videos: np.ndarray,
    table: Tensor | None,
    noise: NoiseConfig | None = None,
    seed: int = 0,
    max_nodes: int = MAX_NODES,
):
    """Yield ``(index, error, owner)`` per batch of ``states``: ``error`` the ``(N, D)`` float64
    one-step error of every particle (prediction minus target), ``owner`` its state's position
    in the batch, ``index`` the batch's positions in ``states``. P = ``table[video trajectory]``
    (VDGNS) or one-hot; ``noise``: input noise as in training, drawn with ``seed``."""
    for index, _, err, owner in noisy_state_errors(
        model, dm, ds, states, videos, table, [noise], seed, max_nodes
    ):
        yield index, err, owner


def noisy_state_errors(
    model,
    dm: VideoStateDataModule,
    ds: StateDataset,
    states: np.ndarray,
    videos: np.ndarray,
    table: Tensor | None,
    noises: Sequence[NoiseConfig | None],
    seed: int = 0,
    max_nodes: int = MAX_NODES,
):
    """:func:`state_errors` under several noises at once: yield ``(index, j, error, owner)`` for
    every batch and every ``noises[j]``, each noise drawn from its own stream seeded with
    ``seed`` (the numbers of one :func:`state_errors` call per noise). Each batch is read and
    collated once; its neighbour search is done once for all the noises that leave the
    positions as they are."""
    device = _device(model)
    live = [n if n is not None and n.kind != "none" else None for n in noises]
    generators = [
        None if n is None else torch.Generator(device=device).manual_seed(seed) for n in live
    ]
    with reuse_buffers():  # one edge buffer for every batch: no fresh (E, H) tensor per batch
        for index, raw in _state_batches(ds, states, videos, max_nodes):
            raw, edges = _to(raw, device), None
            for j, (noise, generator) in enumerate(zip(live, generators)):
                moves = noise is not None and noise.moves_positions
                batch = dm.make_batch(
                    raw, noise, generator, stats=model.stats, edge_index=None if moves else edges
                )
                if not moves:
                    edges = batch.graph.edge_index
                encoding = (
                    model.physical_encoding(batch)
                    if table is None
                    else table[batch.video_trajectory]
                )
                pred = model.predict_acceleration(batch.graph, encoding)
                err = pred.double() - batch.graph.target.double()
                yield index, j, err, batch.graph.batch


def _state_mse(model, dm: VideoStateDataModule, ds: StateDataset, states: np.ndarray, *rest, **kw):
    """(S,) one-step MSE of each state: :func:`state_errors` (the same arguments) per state."""
    out = np.empty(len(states))
    for index, err, owner in state_errors(model, dm, ds, states, *rest, **kw):
        out[index] = _per_state_mean(err.pow(2).mean(1), owner, len(index)).cpu().numpy()
    return out


def _video_table(model, ds: StateDataset, encodings: EncodingCache | None = None) -> Tensor | None:
    """(K, P) encodings of every trajectory's video on the device (VDGNS), else None."""
    if not model.takes_video:
        return None
    return (EncodingCache() if encodings is None else encodings).table(model, ds)


def _others_of_class(classes: np.ndarray, k: int) -> np.ndarray:
    """Trajectories of the class of ``k`` other than ``k``; ``[k]`` when it is alone."""
    same = np.flatnonzero(classes == classes[k])
    other = same[same != k]
    return other if len(other) else np.array([k])


def _materials_present(material_index: np.ndarray) -> list[str]:
    present = set(np.asarray(material_index).tolist())
    return [m for i, m in enumerate(MATERIALS) if i in present]


# --------------------------------------------------------------------------- one-step MSE


@dataclass
class OneStepResult:
    """Per-state one-step MSE of a split; Table 1 via :meth:`table`.

    Attributes:
        mse: ``(S,)`` one-step MSE of each state (raw units).
        material, trajectory, frame, video_trajectory: ``(S,)`` per state.
        encodings: ``(K, P)`` encodings of the split's videos, one per trajectory (VDGNS), or None.
        encoding_material: ``(K,)`` class index of each video.
    """

    model: str
    split: str
    mse: np.ndarray
    material: np.ndarray
    trajectory: np.ndarray
    frame: np.ndarray
    video_trajectory: np.ndarray
    encodings: np.ndarray | None
    encoding_material: np.ndarray

    def table(self) -> dict[str, dict[str, float]]:
        """:func:`vdgns.evaluation.metrics.one_step_mse_table`: mean, std, the 95 % interval of the mean
        from a bootstrap over the trajectories, count[, encoding_variance]."""
        if self.encodings is None:
            return metrics.one_step_mse_table(self.mse, self.material, groups=self.trajectory)
        return metrics.one_step_mse_table(
            self.mse, self.material, self.encodings, self.encoding_material, self.trajectory
        )


def _one_step(
    model,
    dm: VideoStateDataModule,
    ds: StateDataset,
    table: Tensor | None,
    noise: NoiseConfig | None,
    seed: int,
    max_nodes: int,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(states, paired videos, per-state MSE) of every state of ``ds``."""
    states = np.arange(len(ds))
    videos = ds.draw_videos(states, np.random.default_rng(seed))
    return states, videos, _state_mse(model, dm, ds, states, videos, table, noise, seed, max_nodes)


def one_step(
    model,
    dm: VideoStateDataModule,
    split: str = "test",
    state_stride: int = 1,
    noise: NoiseConfig | None = None,
    seed: int = 0,
    max_nodes: int = MAX_NODES,
    encodings: EncodingCache | None = None,
) -> OneStepResult:
    """One-step MSE of every ``state_stride``-th state of ``split`` (Table 1).

    Each state is paired with a class-matched video drawn with ``seed`` (the data module's
    pairing: another trajectory by default). ``noise``: input noise as in training (seeded by
    ``seed``), None for clean inputs (the paper's evaluation).
    """
    ds = dm.dataset(split, state_stride)
    with evaluating(model):
        table = _video_table(model, ds, encodings)
        states, videos, mse = _one_step(model, dm, ds, table, noise, seed, max_nodes)
    traj = states // len(ds.frames)
    return OneStepResult(
        model=model.model_name,
        split=split,
        mse=mse,
        material=ds.material_index[traj],
        trajectory=traj,
        frame=ds.frames[states % len(ds.frames)],
        video_trajectory=videos,
        encodings=None if table is None else table.cpu().double().numpy(),
        encoding_material=ds.material_index.copy(),
    )


# --------------------------------------------------------------------------- noise


@dataclass
class NoiseResult:
    """One-step MSE per noise level (fractions of the training noise) and its % increase.

    Attributes:
        levels: ``(L,)`` noise levels, ascending, 0 included.
        mse: ``{material: [mean MSE at each level]}``.
        increase: ``{material: [% increase over level 0 at each level]}``.
        increase_ci: ``{material: [[low, high] % at each level]}``, the 95 % interval of the
            increase from a paired bootstrap over the trajectories (the same resampled
            trajectories at the level and at 0).
    """

    model: str
    levels: list[float]
    mse: dict[str, list[float]]
    increase: dict[str, list[float]]
    count: dict[str, int]
    increase_ci: dict[str, list[list[float]]] | None = None

    def increase_by_level(self) -> dict[str, dict[float, float]]:
        """``{material: {level: %}}``, the layout of :func:`vdgns.evaluation.plots.plot_noise_robustness`."""
        return {m: dict(zip(self.levels, v)) for m, v in self.increase.items()}


def noise_robustness(
    model,
    dm: VideoStateDataModule,
    levels: Sequence[float] = NOISE_LEVELS,
    split: str = "test",
    state_stride: int = 10,
    seed: int = 0,
    max_nodes: int = MAX_NODES,
    encodings: EncodingCache | None = None,
) -> NoiseResult:
    """One-step MSE with the training noise ``dm.noise.scaled(level)`` at every level.

    Every level sees the same states, videos and standard-normal draws (one seed), scaled: the
    curves differ only by the noise size. Level 0 (clean inputs) is added when missing.
    """
    levels = sorted({float(x) for x in levels} | {0.0})
    if levels[0] < 0:
        raise ValueError(f"noise levels must be >= 0, got {levels}")
    ds = dm.dataset(split, state_stride)
    by_level: dict[float, dict[str, float]] = {}
    sums: dict[float, dict[str, tuple[np.ndarray, np.ndarray]]] = {}
    states = np.arange(len(ds))
    videos = ds.draw_videos(states, np.random.default_rng(seed))
    noises = [dm.noise.scaled(level) if level > 0 else None for level in levels]
    per_level = np.empty((len(levels), len(states)))
    with evaluating(model):
        table = _video_table(model, ds, encodings)
        for index, j, err, owner in noisy_state_errors(
            model, dm, ds, states, videos, table, noises, seed, max_nodes
        ):
            per_level[j, index] = _per_state_mean(err.pow(2).mean(1), owner, len(index)).cpu()
    traj = states // len(ds.frames)
    material = ds.material_index[traj]
    for level, mse in zip(levels, per_level):
        by_level[level] = {
            m: row["mean"] for m, row in metrics.one_step_mse_table(mse, material).items()
        }
        sums[level] = {
            m: metrics.group_sums(mse[material == i], traj[material == i])
            for i, m in enumerate(MATERIALS)
            if (material == i).any()
        }
    increase = metrics.noise_increase(by_level)
    counts = metrics.one_step_mse_table(mse, material)
    ci = {
        m: [
            [100.0 * (r - 1.0) for r in metrics.bootstrap_ratio_ci(sums[lv][m], sums[0.0][m])]
            for lv in levels
        ]
        for m in increase
    }
    return NoiseResult(
        model=model.model_name,
        levels=levels,
        mse={m: [by_level[lv][m] for lv in levels] for m in by_level[0.0]},
        increase={m: [inc[lv] for lv in levels] for m, inc in increase.items()},
        count={m: int(row["count"]) for m, row in counts.items()},
        increase_ci=ci,
    )


# --------------------------------------------------------------------------- rollouts


@dataclass
class RolloutResult:
    """Rollouts of the test trajectories and their Wasserstein-1 error over time.

    Attributes:
        time: ``(T,)`` time in seconds of each evaluated frame (frame index x dt).
        curves: ``(R, T)`` W1 distance (box units) of each rollout, ``inf`` once diverged.
        material: ``(R,)`` class index; names: trajectory names; video_trajectory: the video
            used for P (index into the split).
        diverged: ``(R,)`` rollouts that left the box or became non-finite.
        summary: :func:`vdgns.evaluation.metrics.summarise_rollouts` per material.
        animations: ``[{"name", "material", "true", "pred"}]`` with ``(steps, N, 2)`` positions of
            the first few trajectories (one per material first), for GIFs.
        walls: whether the integrator applied the walls (:func:`vdgns.models.rollout.wall_boundary`).
        outside: ``(R, T)`` fraction of each rollout's particles outside the box, per frame.
        height_error: ``(R, T)`` mean predicted minus mean true height (box units), per frame.
        diagnostics: ``{"outside": ..., "height_error": ...}``, each summarised per material
            like ``summary`` (:func:`vdgns.evaluation.metrics.summarise_rollouts`).
    """

    model: str
    start: int
    steps: int
    dt: float
    time: np.ndarray
    curves: np.ndarray
    material: np.ndarray
    names: list[str]
    video_trajectory: np.ndarray
    diverged: np.ndarray
    summary: dict[str, dict]
    animations: list[dict]
    walls: bool = WALLS
    outside: np.ndarray | None = None
    height_error: np.ndarray | None = None
    diagnostics: dict[str, dict[str, dict]] | None = None


def _balanced(material_index: np.ndarray, n: int | None) -> np.ndarray:
    """Trajectory indices ordered round-robin over materials (first of each material first)."""
    rank = np.zeros(len(material_index), dtype=int)
    for m in np.unique(material_index):
        sel = np.flatnonzero(material_index == m)
        rank[sel] = np.arange(len(sel))
    order = np.lexsort((material_index, rank))
    return order if n is None else order[:n]


def rollouts(
    model,
    dm: VideoStateDataModule,
    start: int | None = None,
    steps: int = 300,
    max_trajectories: int | None = None,
    seed: int = 0,
    split: str = "test",
    frame_stride: int = 1,
    keep: int = 4,
    max_error: float | None = None,
    escape: float | None = None,
    walls: bool = WALLS,
) -> RolloutResult:
    """Roll every test trajectory out from frame ``start`` for ``steps`` frames (to 4 s);
    ``start=None`` is the data module's ``first_frame`` (1 s, the paper's).

    The input window is x_{start-C} .. x_start of the truth; P comes from the video of another
    trajectory of the same material (seeded) or the one-hot class. All trajectories are rolled
    out in one batched :func:`vdgns.models.rollout.rollout`. ``steps`` is cut to the frames the data
    holds (400 frames: 299 steps, to t = 3.99 s). W1 is evaluated every ``frame_stride``-th
    frame and at the last one. A rollout that diverges (non-finite, its graph collapsing, leaving
    the box by more than ``escape`` or W1 above ``max_error``; both None by default, as the
    paper, which averages every rollout however far it drifts) is counted in ``n_diverged``, not
    averaged.

    Beside W1, per frame: the fraction of particles outside the box and the mean height error
    (predicted minus true mean y), summarised per material in ``diagnostics``.

    Args:
        max_trajectories: at most this many trajectories, balanced over materials (None: all).
        keep: predicted positions of this many trajectories are kept for animations.
        walls: the MPM solver's walls in the integrator (:func:`vdgns.models.rollout.rollout`).
    """
    ds = dm.dataset(split)
    c = ds.history
    start = dm.hparams.first_frame if start is None else int(start)
    steps = min(int(steps), ds.info.n_frames - 1 - start)
    if start < c or steps < 1:
        raise DataError(
            f"rollout from frame {start} needs {c} earlier frames and at least one later one; "
            f"{ds.path} has {ds.info.n_frames} frames"
        )
    trajs = _balanced(ds.material_index, max_trajectories)
    rng = np.random.default_rng(seed)
    videos = np.array([rng.choice(_others_of_class(ds.material_index, k)) for k in trajs])
    positions = [ds.read_positions(k, slice(start - c, start + steps + 1)) for k in trajs]
    sizes = [p.shape[1] for p in positions]
    window = torch.from_numpy(np.concatenate([p[: c + 1] for p in positions], axis=1))
    window = window.transpose(0, 1).contiguous()  # (N, C + 1, 2)
    batch = torch.repeat_interleave(torch.arange(len(trajs)), torch.tensor(sizes))
    material = torch.from_numpy(ds.material_index[trajs])
    device = _device(model)
    with evaluating(model):
        if model.takes_video:
            encoding = _encode(model, read_videos(ds, videos, None))
        else:
            encoding = model.material_code(material.to(device))
        pred, diverged = rollout(
            model, window.to(device), batch.to(device), encoding, steps, escape=escape, walls=walls
        )
    pred = pred.cpu().numpy()
    frames = np.unique(np.r_[np.arange(0, steps, max(1, int(frame_stride))), steps - 1])
    bounds = np.cumsum([0, *sizes])
    pairs = [
        (p[c + 1 :][frames], pred[frames, bounds[r] : bounds[r + 1]])
        for r, p in enumerate(positions)
    ]
    curves = np.stack(metrics.wasserstein_curves(pairs, workers=torch.get_num_threads()))
    box = model.stats.bounds.cpu().numpy()
    outside = np.stack(
        [
            metrics.outside_fraction_curve(pred[frames, bounds[r] : bounds[r + 1]], box)
            for r in range(len(positions))
        ]
    )
    height = np.stack(
        [
            metrics.height_error_curve(p[c + 1 :][frames], pred[frames, bounds[r] : bounds[r + 1]])
            for r, p in enumerate(positions)
        ]
    )
    names = [ds.names[k] for k in trajs]
    animations = [
        {
            "name": names[r],
            "material": MATERIALS[int(material[r])],
            "true": positions[r][c + 1 :],
            "pred": pred[:, bounds[r] : bounds[r + 1]],
        }
        for r in range(min(keep, len(trajs)))
    ]
    dt = float(dm.metadata.get("dt", 0.01))
    return RolloutResult(
        model=model.model_name,
        start=int(start),
        steps=steps,
        dt=dt,
        time=(start + 1 + frames) * dt,
        curves=curves,
        material=material.numpy(),
        names=names,
        video_trajectory=videos,
        diverged=diverged.cpu().numpy(),
        summary=metrics.summarise_rollouts(curves, material.numpy(), max_error),
        animations=animations,
        walls=bool(walls),
        outside=outside,
        height_error=height,
        diagnostics={
            "outside": metrics.summarise_rollouts(outside, material.numpy()),
            "height_error": metrics.summarise_rollouts(height, material.numpy()),
        },
    )


# --------------------------------------------------------------------------- latent space


@dataclass
class LatentResult:
    """Encodings of the test videos, their 2-D PCA and per-material KDE contour levels.

    Attributes:
        encodings: ``(K, P)``; material: ``(K,)`` class index; names: trajectory names.
        points_2d: ``(K, 2)`` PCA projection; pca: the fitted :class:`sklearn.decomposition.PCA`.
        levels: ``{material: density level of the quantile contour}`` (NaN: no 2-D KDE).
        encoding_variance: ``{material: mean per-dimension variance of its encodings}``.
    """

    model: str
    encodings: np.ndarray
    material: np.ndarray
    names: list[str]
    points_2d: np.ndarray
    pca: PCA
    quantile: float
    levels: dict[str, float]
    encoding_variance: dict[str, float]


def latent_space(
    model,
    dm: VideoStateDataModule,
    split: str = "test",
    quantile: float = 0.85,
    grid_size: int = 100,
    encodings: EncodingCache | None = None,
) -> LatentResult:
    """Encodings of all ``split`` videos -> PCA to 2-D -> KDE per material (VDGNS only)."""
    _require_video(model, "the latent space")
    ds = dm.dataset(split)
    enc = encode_videos(model, ds, encodings=encodings)
    points, pca = metrics.pca_2d(enc)
    grid = metrics.kde_grid(points, n=grid_size)
    names = np.array([MATERIALS[i] for i in ds.material_index])
    levels, variance = {}, {}
    for m in _materials_present(ds.material_index):
        try:
            levels[m] = metrics.kde_levels(points[names == m], grid, quantile)[1]
        except ValueError:  # fewer than 3 videos, or on a line: no 2-D density
            levels[m] = float("nan")
        variance[m] = metrics.encoding_variance(enc[names == m])
    return LatentResult(
        model=model.model_name,
        encodings=enc,
        material=ds.material_index.copy(),
        names=list(ds.names),
        points_2d=points,
        pca=pca,
        quantile=quantile,
        levels=levels,
        encoding_variance=variance,
    )


# --------------------------------------------------------------------------- silhouette


@dataclass
class SilhouetteResult:
    """Silhouette score of the encodings (labels: material) per video length in frames."""

    model: str
    fps: float
    scores: dict[int, float]


def silhouette_vs_length(
    model,
    dm: VideoStateDataModule,
    lengths: Sequence[int] = VIDEO_LENGTHS,
    split: str = "test",
) -> SilhouetteResult:
    """Silhouette score of the encodings of the videos cut to their first ``L`` frames.

    The encoder's LSTM is causal, so a cut video gives the encoding at frame L of the whole
    one. Lengths longer than the stored videos are left out (VDGNS only).
    """
    _require_video(model, "the silhouette study")
    ds = dm.dataset(split)
    n_video = ds.info.n_video_frames
    keep = sorted({int(L) for L in lengths if 1 <= int(L) <= n_video})
    if not keep:
        raise ValueError(f"no video length in {list(lengths)} fits videos of {n_video} frames")
    with evaluating(model):
        videos = read_videos(ds, range(ds.n_traj), max(keep))
        by_length = {L: _encode(model, videos[:, :L]).cpu().double().numpy() for L in keep}
    fps = float(dm.metadata.get("video", {}).get("fps", 20.0))
    scores = metrics.silhouette_by_length(by_length, ds.material_index)
    return SilhouetteResult(model=model.model_name, fps=fps, scores=scores)


# --------------------------------------------------------------------------- encoding probe


@dataclass
class EncodingProbeResult:
    """The material read from P of videos the classifiers never saw (VDGNS).

    Attributes:
        probe: :func:`vdgns.evaluation.metrics.encoding_probe` of the ``fit_split`` videos' P (the
            classifiers are fitted on it) and the ``eval_split`` videos' (scored on it).
        names: trajectory names of the ``eval_split`` videos (the order of ``probe["predicted"]``).
        material: ``(S',)`` their class indices.
    """

    model: str
    fit_split: str
    eval_split: str
    probe: dict
    names: list[str]
    material: np.ndarray


def encoding_probe(
    model,
    dm: VideoStateDataModule,
    k: int = 5,
    C: float = 1.0,
    fit_split: str = "train",
    eval_split: str = "test",
    encodings: EncodingCache | None = None,
) -> EncodingProbeResult:
    """Encode the ``fit_split`` and ``eval_split`` videos, fit a linear probe and a k-NN on the
    first and score both on the second (:func:`vdgns.evaluation.metrics.encoding_probe`; VDGNS only).

    Also the share of P's variance between materials and between the videos' background
    photographs (:func:`vdgns.evaluation.metrics.variance_share`), per split: ``material_share_<split>``,
    ``background_share_<split>`` in ``probe`` (an encoder that reads the photograph, not the
    motion, has most of its variance between backgrounds)."""
    _require_video(model, "the encoding probe")
    fit_ds, eval_ds = dm.dataset(fit_split), dm.dataset(eval_split)
    fit_enc = encode_videos(model, fit_ds, encodings=encodings)
    eval_enc = encode_videos(model, eval_ds, encodings=encodings)
    probe = metrics.encoding_probe(
        fit_enc, fit_ds.material_index, eval_enc, eval_ds.material_index, k=k, C=C
    )
    for split, ds, enc in ((eval_split, eval_ds, eval_enc), (fit_split, fit_ds, fit_enc)):
        probe[f"material_share_{split}"] = metrics.variance_share(enc, ds.material_index)
        backgrounds = [str(ds.file[n].attrs.get("background", "")) for n in ds.names]
        probe[f"background_share_{split}"] = metrics.variance_share(enc, backgrounds)
    return EncodingProbeResult(
        model=model.model_name,
        fit_split=fit_split,
        eval_split=eval_split,
        probe=probe,
        names=list(eval_ds.names),
        material=eval_ds.material_index.copy(),
    )


# --------------------------------------------------------------------------- linearity


@dataclass
class LinearityResult:
    """R^2 of the model's predictions along interpolations between material mean encodings.

    Attributes:
        materials: the K materials (rows and columns of ``r2``).
        r2: ``(K, K)`` the paper's pooled R^2, symmetric, ones on the diagonal.
        r2_centred: ``(K, K)`` the R^2 of the P-dependent part (each particle's predictions
            centred over the interpolation path, :func:`vdgns.evaluation.metrics.linearity_scores`).
        mean_encodings: ``(K, P)``.
    """

    model: str
    materials: list[str]
    r2: np.ndarray
    mean_encodings: np.ndarray
    n_interp: int
    endpoints: bool
    n_states: int
    r2_centred: np.ndarray | None = None

    def off_diagonal(self, centred: bool = False) -> np.ndarray:
        r2 = self.r2_centred if centred else self.r2
        return r2[~np.eye(len(r2), dtype=bool)]


def linearity(
    model,
    dm: VideoStateDataModule,
    n_interp: int = 10,
    n_states: int = 16,
    seed: int = 0,
    endpoints: bool = False,
    split: str = "test",
    encodings: EncodingCache | None = None,
) -> LinearityResult:
    """:func:`vdgns.evaluation.metrics.linearity_r2` on ``n_states`` fixed random states of ``split``.

    Mean encoding per material over the split's videos; ``n_interp`` encodings between every
    pair (``endpoints=False``: the interior points, the paper's "10 intermediate encodings");
    every encoding is fed to all evaluation states at once (VDGNS only).
    """
    _require_video(model, "the linearity study")
    ds = dm.dataset(split)
    enc = encode_videos(model, ds, encodings=encodings)
    materials = _materials_present(ds.material_index)
    means = np.stack([enc[ds.material_index == MATERIALS.index(m)].mean(0) for m in materials])
    rng = np.random.default_rng(seed)
    states = np.sort(rng.choice(len(ds), min(n_states, len(ds)), replace=False))
    videos = np.zeros(len(states), dtype=int)  # unused: P is set by hand
    _, raw = next(_state_batches(ds, states, videos, max_nodes=np.iinfo(np.int64).max))
    device = _device(model)
    batch = dm.make_batch(_to(raw, device), stats=model.stats)

    def predict(e: np.ndarray) -> np.ndarray:
        p = torch.as_tensor(e, dtype=torch.float32, device=device).expand(batch.num_states, -1)
        return model.predict_acceleration(batch.graph, p).double().cpu().numpy()

    with evaluating(model), reuse_buffers():
        r2 = metrics.linearity_scores(predict, means, n_interp=n_interp, endpoints=endpoints)
    return LinearityResult(
        model=model.model_name,
        materials=materials,
        r2=r2["pooled"],
        r2_centred=r2["centred"],
        mean_encodings=means,
        n_interp=int(n_interp),
        endpoints=bool(endpoints),
        n_states=len(states),
    )


# --------------------------------------------------------------------------- friction sweep


@dataclass
class FrictionResult:
    """One-step MSE per friction angle of the sweep split (and, VDGNS, the sweep encodings).

    Attributes:
        angles: ``(A,)`` friction angles in degrees; mean, std, ci95, count: ``(A,)`` per angle;
            ci_low, ci_high: ``(A,)`` the 95 % interval of the mean from a bootstrap over the
            angle's trajectories (``ci95``: its half-width).
        mse, sample_angle: ``(S,)`` per state.
        encodings: ``(K, P)`` sweep video encodings, video_angle ``(K,)``, points_2d ``(K, 2)``
            projected into the PCA plane of the test videos (reference_points ``(K_t, 2)``,
            reference_material ``(K_t,)``); pc1: the rank correlation of the angle with the
            sweep videos' first principal component of P (:func:`vdgns.evaluation.metrics.
            friction_pc1_correlation`, PC1 of the reference videos); all None for the baseline.
    """

    model: str
    angles: np.ndarray
    mean: np.ndarray
    std: np.ndarray
    ci95: np.ndarray
    count: np.ndarray
    mse: np.ndarray
    sample_angle: np.ndarray
    encodings: np.ndarray | None = None
    video_angle: np.ndarray | None = None
    points_2d: np.ndarray | None = None
    reference_points: np.ndarray | None = None
    reference_material: np.ndarray | None = None
    pc1: dict | None = None  # :func:`vdgns.evaluation.metrics.friction_pc1_correlation` (VDGNS)
    ci_low: np.ndarray | None = None
    ci_high: np.ndarray | None = None


def friction_sweep(
    model,
    dm: VideoStateDataModule,
    state_stride: int = 1,
    seed: int = 0,
    split: str = "sweep",
    reference_split: str = "test",
    max_nodes: int = MAX_NODES,
    encodings: EncodingCache | None = None,
) -> FrictionResult:
    """One-step MSE per friction angle on the ``sweep`` split (sand, 0 -> 45 degrees).

    VDGNS: each state is paired with the video of another trajectory of the same angle (its
    own when the angle has one trajectory), and the sweep videos' encodings are projected into
    the PCA plane of the ``reference_split`` videos. Baseline: P is the sand one-hot for every
    angle, since it cannot be told the angle.
    """
    ds = dm.dataset(split, state_stride)
    angle = np.round(ds.friction_angle, 6)
    states = np.arange(len(ds))
    traj = states // len(ds.frames)
    rng = np.random.default_rng(seed)
    pick = [_others_of_class(angle, k) for k in range(ds.n_traj)]
    videos = np.array([rng.choice(pick[k]) for k in traj])
    with evaluating(model):
        table = _video_table(model, ds, encodings)
        mse = _state_mse(model, dm, ds, states, videos, table, None, seed, max_nodes)
    angles, mean, std = metrics.friction_sweep_mse(mse, angle[traj])
    count = np.array([(angle[traj] == a).sum() for a in angles])
    ends = np.array(
        [metrics.bootstrap_mean_ci(mse[angle[traj] == a], traj[angle[traj] == a]) for a in angles],
        dtype=float,
    ).reshape(len(angles), 2)
    ci95 = (ends[:, 1] - ends[:, 0]) / 2.0
    result = FrictionResult(
        model=model.model_name,
        angles=angles,
        mean=mean,
        std=std,
        ci95=ci95,
        count=count,
        mse=mse,
        sample_angle=angle[traj],
        ci_low=ends[:, 0],
        ci_high=ends[:, 1],
    )
    if table is not None:
        ref = dm.dataset(reference_split)
        ref_enc = encode_videos(model, ref, encodings=encodings)
        result.encodings = table.cpu().double().numpy()
        result.video_angle = angle
        result.reference_points, pca = metrics.pca_2d(ref_enc)
        result.points_2d = pca.transform(result.encodings)
        result.reference_material = ref.material_index.copy()
        result.pc1 = metrics.friction_pc1_correlation(
            result.encodings, angle, ref_enc, ref.material_index
        )
    return result
