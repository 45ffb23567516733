"""``python -m vdgns.simulate``: the paper's promise - simulate a material you have only filmed.

Loads a trained VDGNS model from MLflow, infers the physical encoding P of a short video with its
VideoEncoder, and rolls the GNS out from an initial state of your choice::

    python -m vdgns.simulate --run_id ID --video clip.gif --disc 0.5 0.6 0.2 --seconds 3
    python -m vdgns.simulate --run_id ID --test_video 3 --test_state 5 --out outputs/traj.npz

The model is the run's logged model (``--checkpoint PATH``: one of its checkpoints instead;
:func:`vdgns.tracking.load_model`). The video: ``--video FILE`` (``.npy``/``.npz`` array
(F, H, W, 3) uint8, ``.gif``, or ``.mp4`` etc., read with imageio's bundled ffmpeg) or
``--test_video K``, the video of test trajectory K of the run's data set. A video that is
grey, RGBA, channels-first, float or of another (near-square) size is converted to
(F, 64, 64, 3) uint8, and every conversion is printed. The initial state: ``--disc CX CY R``,
a disc of particles at rest sampled as the data generator samples them
(:func:`data_gen.mpm.make_disc`), or ``--test_state K``, test trajectory K at t = 1 s (where
the evaluation's rollouts start; its true future is stored alongside).

A baseline run takes no video: its P is the one-hot class of ``--material`` (or of the test
trajectory given). Writes the trajectory (``.h5`` or ``.npz``: ``positions`` (T, N, 2) of the
predicted frames, ``time`` (T,) in s after the start, ``initial_window`` (C + 1, N, 2),
``encoding`` (P,), the ``video`` used, its source and conversions) and a GIF: the video, the
prediction and, for a test state, the truth, side by side.

For VDGNS it also prints which material P is nearest to, by the P of the run's training videos
(encoded again from its data set; ``--data.root`` if it moved): the nearest material mean and a
linear probe's probabilities, with the probe's accuracy on the run's unseen test videos
(``eval/encoding/linear_acc_test``, logged by :class:`vdgns.evaluation.callbacks.EncodingProbe`).
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from jsonargparse import Namespace

from vdgns import tracking
from vdgns.config import (
    CommandParser,
    add_data_arguments,
    add_mirror_argument,
    add_run_arguments,
    add_tracking_argument,
    boolean,
)
from vdgns.data.schema import MATERIALS, VIDEO_SIZE
from vdgns.errors import UsageError

DEFAULT_OUT = Path("outputs/simulation.h5")
VIDEO_SUFFIXES = (".mp4", ".avi", ".mov", ".mkv", ".webm", ".m4v")
#: Aspect ratios up to this are stretched to a square; wider frames must be cropped first.
MAX_ASPECT = 1.25
#: Frames smaller than this are not blown up to 64 x 64.
MIN_SIDE = 16


class SimulationError(UsageError):
    """A bad video, initial state or option of ``vdgns.simulate``; the message says the fix."""


# --------------------------------------------------------------------------- videos


def read_video_file(path: str | Path) -> tuple[np.ndarray, list[str]]:
    """The frames stored in ``path`` as an array (not yet checked) and notes about reading it."""
    path = Path(path)
    if not path.is_file():
        raise SimulationError(f"--video {path}: no such file")
    suffix = path.suffix.lower()
    if suffix == ".npy":
        try:
            return np.load(path, allow_pickle=False), []
        except ValueError as e:
            raise SimulationError(f"--video {path} is not a plain numpy array ({e})") from None
    if suffix == ".npz":
        with np.load(path, allow_pickle=False) as z:
            keys = list(z.keys())
            if "video" in keys or len(keys) == 1:
                return z["video" if "video" in keys else keys[0]], []
        raise SimulationError(f"--video {path}: an .npz needs an array 'video' (has {keys})")
    if suffix in (".gif", ".png", ".webp"):
        return _read_animation(path)
    if suffix in VIDEO_SUFFIXES:
        return _read_movie(path)
    raise SimulationError(
        f"--video {path}: unknown format {suffix!r}; give a .npy/.npz array (F, H, W, 3), "
        f"a .gif, or a movie ({', '.join(VIDEO_SUFFIXES)})"
    )


def _read_animation(path: Path) -> tuple[np.ndarray, list[str]]:
    from PIL import Image, ImageSequence, UnidentifiedImageError

    try:
        with Image.open(path) as im:
            frames, durations = [], []
            for frame in ImageSequence.Iterator(im):
                frames.append(np.asarray(frame.convert("RGB")))
                durations.append(frame.info.get("duration", 0))
    except (UnidentifiedImageError, OSError) as e:
        raise SimulationError(f"--video {path} cannot be read as an image file ({e})") from None
    notes = []
    ms = [d for d in durations if d]
    if ms and abs(np.median(ms) - 50) > 5:
        notes.append(
            f"{path.name} plays at {1000 / np.median(ms):.0f} fps; the training videos are 20 fps "
            f"(its frames are used as they are)"
        )
    return np.stack(frames), notes


def _read_movie(path: Path) -> tuple[np.ndarray, list[str]]:
    """Every frame of a movie file (imageio with its bundled ffmpeg), and a note on its fps."""
    try:
        import imageio.v3 as iio
    except ImportError:
        raise SimulationError(
            f"--video {path}: reading {path.suffix} needs imageio and imageio-ffmpeg (dependencies "
            f"of vdgns: `pip install imageio imageio-ffmpeg`), or convert it first, e.g. "
            f"`ffmpeg -i {path.name} -vf scale=64:64 -r 20 clip.gif`"
        ) from None
    try:
        frames = np.asarray(iio.imread(path))
        fps = iio.immeta(path).get("fps")
    except Exception as e:  # imageio raises many kinds for a broken or unsupported file
        raise SimulationError(
            f"--video {path} cannot be read as a movie ({type(e).__name__}: {e}); convert it, "
            f"e.g. `ffmpeg -i {path.name} -vf scale=64:64 -r 20 clip.gif`"
        ) from None
    if frames.ndim == 3:  # a single frame
        frames = frames[None]
    notes = []
    if fps and abs(float(fps) - 20.0) > 0.5:
        notes.append(
            f"{path.name} plays at {float(fps):.0f} fps; the training videos are 20 fps (its "
            "frames are used as they are)"
        )
    return frames, notes


def to_model_video(
    video: np.ndarray, name: str = "video", size: int = VIDEO_SIZE
) -> tuple[np.ndarray, list[str]]:
    """Check and convert frames to the encoder's ``(F, size, size, 3)`` uint8.

    Accepts ``(F, H, W)`` grey, ``(F, H, W, C)`` with C in 1 (grey), 2 (grey + alpha), 3, 4
    (RGBA), channels-first ``(F, C, H, W)``, uint8/integer 0..255 or float in [0, 1] / [0, 255],
    and near-square frames of another size (resized). Returns the video and one note per
    conversion made; raises :class:`SimulationError` for anything else.
    """
    a = np.asarray(video)
    notes: list[str] = []
    if not (np.issubdtype(a.dtype, np.integer) or np.issubdtype(a.dtype, np.floating)):
        raise SimulationError(f"{name}: frames must be numbers, got an array of dtype {a.dtype}")
    expect = "(F, H, W, 3) frames (or (F, H, W) grey)"
    if a.ndim == 3 and a.shape[-1] in (3, 4) and min(a.shape[:2]) >= 8:
        raise SimulationError(
            f"{name} has shape {a.shape}: that is one image (H, W, C), not a video; "
            f"a video is {expect}, e.g. np.stack(frames)"
        )
    if a.ndim == 3:
        a = a[..., None]
        notes.append(f"grey frames {video.shape[1:]} -> RGB")
    elif a.ndim == 4 and a.shape[-1] not in (1, 2, 3, 4) and a.shape[1] in (1, 3, 4):
        a = np.moveaxis(a, 1, -1)
        notes.append(f"channels first {video.shape} -> channels last {a.shape}")
    if a.ndim != 4 or a.shape[-1] not in (1, 2, 3, 4):
        raise SimulationError(f"{name} has shape {tuple(np.shape(video))}; expected {expect}")
    f, h, w, c = a.shape
    if f == 0:
        raise SimulationError(f"{name} has no frames (shape {a.shape})")
    if h == 0 or w == 0:
        raise SimulationError(f"{name} has empty frames (shape {a.shape})")
    if c == 1:
        a = np.repeat(a, 3, axis=-1)
        if not notes:
            notes.append("grey frames -> RGB")
    elif c == 2:
        a = np.repeat(a[..., :1], 3, axis=-1)
        notes.append("grey + alpha -> RGB (alpha dropped)")
    elif c == 4:
        a = a[..., :3]
        notes.append("RGBA -> RGB (alpha dropped)")
    a = _to_uint8(a, name, notes)
    if (h, w) != (size, size):
        a = _resize(a, size, name, notes)
    return np.ascontiguousarray(a), notes


def _to_uint8(a: np.ndarray, name: str, notes: list[str]) -> np.ndarray:
    if a.dtype == np.uint8:
        return a
    if np.issubdtype(a.dtype, np.floating) and not np.isfinite(a).all():
        raise SimulationError(f"{name} holds NaN or infinite values")
    lo, hi = float(a.min()), float(a.max())
    if np.issubdtype(a.dtype, np.floating) and lo >= 0 and hi <= 1:
        notes.append(f"{a.dtype} values in [0, 1] -> uint8 0..255")
        return np.round(a * 255).astype(np.uint8)
    if lo >= 0 and hi <= 255:
        notes.append(f"{a.dtype} values in [0, 255] -> uint8")
        return np.round(a).astype(np.uint8)
    raise SimulationError(
        f"{name} has {a.dtype} values in [{lo:g}, {hi:g}]; expected uint8 0..255 or float in "
        f"[0, 1]: rescale it first"
    )


def _resize(a: np.ndarray, size: int, name: str, notes: list[str]) -> np.ndarray:
    from PIL import Image

    h, w = a.shape[1:3]
    aspect = max(h, w) / min(h, w)
    if aspect > MAX_ASPECT:
        raise SimulationError(
            f"{name} has {w}x{h} frames (aspect ratio {aspect:.2f}); the encoder sees the square "
            f"box as {size}x{size}: crop the frames to the box first (e.g. `ffmpeg -vf "
            f"crop=ih:ih,scale={size}:{size}`)"
        )
    if min(h, w) < MIN_SIDE:
        raise SimulationError(
            f"{name} has {w}x{h} frames, too small to blow up to {size}x{size} safely"
        )
    out = np.stack(
        [np.asarray(Image.fromarray(f).resize((size, size), Image.Resampling.LANCZOS)) for f in a]
    )
    stretched = f" (aspect {aspect:.2f} stretched to square)" if aspect > 1.0 else ""
    notes.append(f"resized {w}x{h} -> {size}x{size}{stretched}")
    return out


# --------------------------------------------------------------------------- the run


@dataclass
class TrainedRun:
    """A trained model and what its run knows about its data set."""

    run_id: str
    model: object  # vdgns.models.simulator.Simulator
    model_name: str
    config: dict  # the run's resolved configuration (its config.yaml: data, model, trainer)
    tags: dict[str, str]
    metadata: dict  # the data set's metadata.json as logged with the run ({} if absent)
    metrics: dict[str, float] = field(default_factory=dict)  # the run's latest metric values
    #: splits already opened and checked (:func:`_split`), by path
    splits: dict = field(default_factory=dict, repr=False)

    @property
    def history(self) -> int:
        return int(self.model.hparams.history)

    @property
    def dt(self) -> float:
        return float(self.metadata.get("dt", 0.01))

    def data_root(self, override: str | None = None) -> Path:
        from vdgns.data.dataset import resolve_root

        root = override or (self.config.get("data") or {}).get("root")
        if not root:
            raise SimulationError(
                f"run {self.run_id} records no data.root: pass --data.root DIR (the folder of "
                f"its data set) for --test_video / --test_state"
            )
        return resolve_root(root)

    @property
    def first_frame(self) -> int:
        """The frame the run's evaluation starts from (its ``data.first_frame``: t = 1 s)."""
        return int((self.config.get("data") or {}).get("first_frame", 100))

    def video_frames(self) -> int | None:
        v = (self.config.get("data") or {}).get("video_frames")
        return None if v is None else int(v)


def load_trained_run(
    uri: str,
    run_id: str,
    device: str = "cpu",
    checkpoint: str | None = None,
    mirror_average: bool | None = None,
) -> TrainedRun:
    """The run's model (:func:`vdgns.tracking.load_model`: ``checkpoint``, else the logged
    model, else a checkpoint artifact) in eval mode and the run's data set metadata.
    ``mirror_average``: the model's option of that name set so (None: as trained)."""
    import mlflow

    run = tracking.get_run(uri, run_id)
    model = tracking.load_model(uri, run, checkpoint, device)
    model.to(device).eval()
    if mirror_average is not None:
        model.hparams.mirror_average = bool(mirror_average)
    client = mlflow.MlflowClient(tracking_uri=uri)
    metadata = {}
    if "metadata.json" in {a.path for a in client.list_artifacts(run_id)}:
        with tempfile.TemporaryDirectory() as tmp:
            metadata = json.loads(
                Path(client.download_artifacts(run_id, "metadata.json", tmp)).read_text()
            )
    name = str(getattr(model, "model_name", run.data.tags.get("model", "?")))
    return TrainedRun(
        run_id, model, name, tracking.run_config(uri, run), dict(run.data.tags), metadata,
        dict(run.data.metrics),
    )  # fmt: skip


def _split(trained: TrainedRun, path: Path):
    """``path`` read as training reads a split (:class:`vdgns.data.dataset.StateDataset`),
    with the run's history and video length."""
    from vdgns.data.dataset import StateDataset

    key = str(path)
    if key not in trained.splits:  # read and checked once, also for --test_video and --test_state
        trained.splits[key] = StateDataset(
            path, trained.history, 0, trained.video_frames(), pairing="any"
        )
    return trained.splits[key]


def _test_file(trained: TrainedRun, data_root: str | None, verify: bool | None = None):
    """The run's test split (a :class:`~vdgns.data.dataset.StateDataset`; its data set's sha256
    verified unless ``verify`` is False), and a clear error when it is not there."""
    from vdgns.data import schema

    root = trained.data_root(data_root)
    path = schema.split_path(root, "test")
    if not path.exists():
        raise SimulationError(
            f"{path} does not exist: --test_video / --test_state read the test split of the "
            f"run's data set; pass --data.root DIR or {schema.REGENERATE}"
        )
    run_hash, data_meta = trained.tags.get("dataset_hash"), schema.load_metadata(root)
    data_hash = schema.verify_files(root, data_meta, skip=verify is False).dataset_hash
    if run_hash and data_hash != run_hash:
        print(
            f"WARNING: {root} has dataset_hash {data_hash}, the run was trained on {run_hash}",
            file=sys.stderr,
        )
    return _split(trained, path)


def _check_index(k: int, ds, flag: str) -> str:
    n = ds.n_traj
    if not 0 <= k < n:
        raise SimulationError(
            f"{flag} {k} is out of range: {ds.path} holds {n} test trajectories (0..{n - 1})"
        )
    return ds.names[k]


def read_test_video(
    trained: TrainedRun, k: int, data_root: str | None, verify: bool | None = None
) -> tuple[np.ndarray, str, str]:
    """Video (F, 64, 64, 3) uint8 of test trajectory ``k`` (the frames the model trained on)."""
    ds = _test_file(trained, data_root, verify)
    name = _check_index(k, ds, "--test_video")
    return ds.read_video(k), f"{ds.path}:{name}/video", ds.info.materials[k]


def read_test_state(
    trained: TrainedRun, k: int, data_root: str | None, n_steps: int, verify: bool | None = None
) -> tuple[np.ndarray, np.ndarray, str, str]:
    """Window (N, C + 1, 2) of test trajectory ``k`` at t = 1 s, its true future (T', N, 2)."""
    ds = _test_file(trained, data_root, verify)
    name = _check_index(k, ds, "--test_state")
    t0, c = trained.first_frame, trained.history
    if t0 + 1 >= ds.info.n_frames:
        raise SimulationError(f"{ds.path}: {name} has only {ds.info.n_frames} frames")
    window = ds.read_positions(k, slice(t0 - c, t0 + 1)).transpose(1, 0, 2)
    truth = ds.read_positions(k, slice(t0 + 1, t0 + 1 + n_steps))
    where = f"{ds.path}:{name} at t = {t0 * trained.dt:g} s"
    return window, truth, where, ds.info.materials[k]


def disc_state(
    trained: TrainedRun, centre: tuple[float, float], radius: float, material: str, seed: int = 0
) -> np.ndarray:
    """Window (N, C + 1, 2): a disc sampled like the data generator's, at rest (C + 1 equal frames)."""
    from data_gen.mpm import MPMConfig, make_disc

    solver = dict(trained.metadata.get("config", {}).get("solver", {}))
    cfg = MPMConfig(**solver)
    bounds = np.asarray(trained.model.stats.bounds, dtype=float)
    cx, cy = centre
    if radius <= 0:
        raise SimulationError(f"--disc radius {radius:g} must be positive")
    (x0, x1), (y0, y1) = bounds
    if cx - radius < x0 or cx + radius > x1 or cy - radius < y0 or cy + radius > y1:
        raise SimulationError(
            f"--disc {cx:g} {cy:g} {radius:g} leaves the box: the walls are at x in [{x0:g}, "
            f"{x1:g}], y in [{y0:g}, {y1:g}]; move the centre or shrink the radius"
        )
    disc = make_disc(np.random.default_rng(seed), cfg, material, (cx, cy), radius)
    if len(disc.positions) == 0:
        raise SimulationError(f"--disc radius {radius:g} is too small to hold a particle")
    if radius < cfg.r_min or radius > 0.6:
        print(
            f"note: radius {radius:g} is outside the training discs' {cfg.r_min:g}..0.6",
            file=sys.stderr,
        )
    return np.repeat(disc.positions[:, None], trained.history + 1, axis=1)


# --------------------------------------------------------------------------- simulating


@dataclass
class Simulation:
    """A rollout and where its inputs came from (what :func:`write_trajectory` stores)."""

    positions: np.ndarray  # (T, N, 2) predicted frames x_{t+1} .. x_{t+T}; NaN after divergence
    time: np.ndarray  # (T,) seconds after the initial state
    initial_window: np.ndarray  # (C + 1, N, 2)
    encoding: np.ndarray  # (P,)
    video: np.ndarray | None  # (F, 64, 64, 3) uint8 fed to the encoder (None: baseline)
    video_source: str
    state_source: str
    run_id: str
    model_name: str
    material: str | None = None
    truth: np.ndarray | None = None  # (T', N, 2), T' <= T, for a test state
    error: np.ndarray | None = None  # (T',) Wasserstein-1 distance to the truth (box units)
    video_notes: list[str] = field(default_factory=list)
    nearest: dict | None = None  # :func:`nearest_material` of P (VDGNS)
    nearest_note: str = ""  # why there is none

    @property
    def diverged_frame(self) -> int:
        """Index of the first non-finite predicted frame, -1 when the rollout stayed finite."""
        bad = ~np.isfinite(self.positions).all(axis=(1, 2))
        return int(np.argmax(bad)) if bad.any() else -1


def encode(trained: TrainedRun, video: np.ndarray | None, material: str | None) -> np.ndarray:
    """Physical encoding P (P,): the VideoEncoder's for VDGNS, the one-hot class for the baseline."""
    import torch

    model = trained.model
    with torch.no_grad():
        if not trained.model.takes_video:
            index = torch.tensor([MATERIALS.index(material)], device=model.device)
            return model.material_code(index)[0].cpu().numpy()
        frames = torch.from_numpy(video)[None].to(model.device)
        return model.encode_video(frames)[0].cpu().numpy()


def nearest_material(
    trained: TrainedRun, encoding: np.ndarray, data_root: str | None, chunk: int = 16
) -> tuple[dict | None, str]:
    """Which material ``encoding`` (P,) is nearest to, by the P of the run's training videos.

    Encodes every training video of the run's data set (the frames it trained on) and applies
    :func:`vdgns.evaluation.metrics.nearest_material` (nearest class mean and a linear probe's
    probabilities). Returns ``(result, "")``, or ``(None, why not)`` without a training split.
    """
    import torch

    from vdgns.data import schema
    from vdgns.evaluation import metrics

    try:
        root = trained.data_root(data_root)
    except SimulationError as e:
        return None, str(e)
    path = schema.split_path(root, "train")
    if not path.exists():
        return None, f"{path} does not exist: pass --data.root DIR (the run's data set)"
    ds, model = _split(trained, path), trained.model
    encodings = []
    with torch.no_grad():
        for i in range(0, ds.n_traj, chunk):
            videos = np.stack([ds.read_video(k) for k in range(i, min(i + chunk, ds.n_traj))])
            encodings.append(model.encode_video(torch.from_numpy(videos).to(model.device)).cpu())
    train = torch.cat(encodings).double().numpy()
    return metrics.nearest_material(train, ds.info.materials, encoding), ""


def roll(
    trained: TrainedRun,
    window: np.ndarray,
    encoding: np.ndarray,
    n_steps: int,
    walls: bool | None = None,
):
    """(n_steps, N, 2) predicted positions; NaN after the state diverged (it stops there).

    ``walls``: the MPM solver's walls in the integrator (:func:`vdgns.models.rollout.wall_boundary`;
    None: :data:`vdgns.models.rollout.WALLS`).
    """
    import torch

    from vdgns.models.rollout import WALLS, rollout

    walls = WALLS if walls is None else walls

    model = trained.model
    w = torch.as_tensor(window, dtype=torch.float32, device=model.device)
    batch = torch.zeros(len(w), dtype=torch.long, device=model.device)
    enc = torch.as_tensor(encoding, dtype=torch.float32, device=model.device)[None]
    pos, _ = rollout(model, w, batch, enc, n_steps, walls=walls)
    return pos.cpu().numpy()


# --------------------------------------------------------------------------- outputs


def write_trajectory(path: str | Path, sim: Simulation) -> Path:
    """``.h5`` (datasets + attributes) or ``.npz`` with the arrays and the provenance."""
    from vdgns.tracking.version import code_version

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    arrays = {
        "positions": sim.positions,
        "time": sim.time,
        "initial_window": sim.initial_window,
        "encoding": sim.encoding,
    }
    if sim.video is not None:
        arrays["video"] = sim.video
    if sim.truth is not None:
        arrays["true_positions"] = sim.truth
        arrays["error"] = sim.error
    info = {
        "run_id": sim.run_id,
        "model": sim.model_name,
        "video_source": sim.video_source,
        "video_notes": "; ".join(sim.video_notes),
        "state_source": sim.state_source,
        "material": sim.material or "",
        "diverged_frame": sim.diverged_frame,
        "code_version": code_version(),
    }
    if sim.nearest is not None:
        info["nearest_material"] = sim.nearest["nearest"]
        info["probable_material"] = sim.nearest["probable"]
        info["probability"] = sim.nearest["probability"][sim.nearest["probable"]]
    if path.suffix == ".npz":
        np.savez_compressed(path, **arrays, **{k: np.asarray(v) for k, v in info.items()})
    elif path.suffix in (".h5", ".hdf5"):
        import h5py

        with h5py.File(path, "w") as f:
            for k, v in arrays.items():
                f.create_dataset(k, data=v, compression="gzip" if v.ndim > 1 else None)
            f.attrs.update(info)
    else:
        raise SimulationError(f"--out {path}: write .h5 or .npz")
    return path


def write_animation(
    path: str | Path, sim: Simulation, bounds: np.ndarray, stride: int = 5, size: int = 160
) -> Path:
    """GIF, real time at stride 5 (20 fps): the video (looped), the prediction, the truth."""
    from PIL import Image, ImageDraw

    from vdgns.evaluation.plots import UNIT_BOX, draw_particles, material_colour, save_gif

    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    hex_colour = material_colour(sim.material) if sim.material else "#000000"
    colour = tuple(int(hex_colour[i : i + 2], 16) for i in (1, 3, 5))
    panels = ["video"] if sim.video is not None else []
    panels += ["predicted"] + (["true"] if sim.truth is not None else [])
    gap, r = 4, max(1.0, size / 100)
    (wx0, wy0), (wx1, wy1) = np.asarray(bounds, dtype=float).T * (size - 1)  # the walls
    frames = []
    for j, f in enumerate(range(0, len(sim.positions), stride)):
        img = Image.new("RGB", (len(panels) * (size + gap) - gap, size + 14), "white")
        draw = ImageDraw.Draw(img)
        for p, name in enumerate(panels):
            x_off = p * (size + gap)
            if name == "video":
                frame = Image.fromarray(sim.video[j % len(sim.video)]).resize((size, size))
                img.paste(frame, (x_off, 0))
            else:
                top, bottom = size - 1 - wy1, size - 1 - wy0
                draw.rectangle([x_off + wx0, top, x_off + wx1, bottom], outline=(160, 160, 160))
                data = sim.positions if name == "predicted" else sim.truth
                if f < len(data):
                    draw_particles(draw, data[f], UNIT_BOX, size, x_off, colour, r)
            draw.text((x_off + 3, size + 1), name, fill=(60, 60, 60))
        draw.text((img.width - 48, size + 1), f"{sim.time[f]:.2f} s", fill=(60, 60, 60))
        frames.append(img)
    return save_gif(frames, path, fps=20.0)


# --------------------------------------------------------------------------- command line


def _parser() -> CommandParser:
    p = CommandParser(
        "python -m vdgns.simulate",
        "Simulate the material of a video with a trained VDGNS model (MLflow run).",
        config_file=True,
    )
    add_run_arguments(p)
    add_mirror_argument(p)
    v = p.add_mutually_exclusive_group()
    v.add_option("--video", type=Path, help="video file: .npy/.npz (F, H, W, 3), .gif, .mp4")
    v.add_option("--test_video", type=int, metavar="K", help="the video of test trajectory K")
    s = p.add_mutually_exclusive_group()
    s.add_option(
        "--disc", type=float, nargs=3, metavar=("CX", "CY", "R"), help="a disc at rest (box units)"
    )
    s.add_option("--test_state", type=int, metavar="K", help="test trajectory K at t = 1 s")
    p.add_option(
        "--material",
        choices=MATERIALS,
        help="the baseline's one-hot class; for VDGNS only a label (colours, the output file)",
    )
    p.add_option("--seconds", type=float, default=3.0, help="simulated time (default 3 s)")
    p.add_option(
        "--walls",
        type=boolean,
        nargs="?",
        const=True,
        default=None,
        metavar="BOOL",
        help="the solver's walls in the integrator: a particle stepped beyond a wall goes back on "
        "it, its velocity into the wall removed (default: vdgns.models.rollout.WALLS, on)",
    )
    p.add_option(
        "--no-walls", dest="walls", action="store_const", const=False, help="--walls false"
    )
    p.add_option(
        "--out", type=Path, default=DEFAULT_OUT, help=f"trajectory (default {DEFAULT_OUT})"
    )
    p.add_option("--gif", type=Path, default=None, help="animation (default: --out with .gif)")
    add_data_arguments(p)
    p.add_option("--seed", type=int, default=0, help="seed of the disc's particle sampling")
    p.add_option("--device", default="cpu", help="torch device (cpu, cuda, ...)")
    add_tracking_argument(p)
    return p


def parse_args(argv: list[str] | None = None):
    """The options; one video at most and one initial state, also when a ``--config`` file
    gives them (argparse checks its groups on the command line only)."""
    args = _parser().parse_args(argv)
    if args.video is not None and args.test_video is not None:
        raise SimulationError("--video and --test_video: give one of them")
    if (args.disc is None) == (args.test_state is None):
        raise SimulationError("the initial state: give one of --disc CX CY R and --test_state K")
    return args


def choose_video(
    args: Namespace, trained: TrainedRun, state_material: str | None
) -> tuple[np.ndarray | None, str, list[str], str | None]:
    """The encoder's input: (video (F, 64, 64, 3) or None, its source, notes, material label).

    VDGNS needs ``--video`` or ``--test_video``; the baseline needs a material (``--material``,
    else the test state's or test video's) and ignores any video.
    """
    if not trained.model.takes_video:
        material = args.material or state_material
        if args.test_video is not None and material is None:
            test = read_test_video(trained, args.test_video, args.data.root, args.data.verify)
            material = test[2]
        if material is None:
            raise SimulationError(
                f"run {args.run_id} is a baseline run: it takes no video, only the material "
                f"class: add --material {{{','.join(MATERIALS)}}} (or simulate with a VDGNS run)"
            )
        notes = []
        if args.video is not None or args.test_video is not None:
            notes.append(f"note: a baseline run ignores the video; P = one-hot of {material}")
        return None, f"one-hot {material}", notes, material
    if args.video is None and args.test_video is None:
        raise SimulationError(
            "a VDGNS run infers the material from a video: add --video FILE or --test_video K"
        )
    video_material = None
    if args.video is not None:
        raw, read_notes = read_video_file(args.video)
        source = str(args.video)
    else:
        raw, source, video_material = read_test_video(
            trained, args.test_video, args.data.root, args.data.verify
        )
        read_notes = []
    video, conversions = to_model_video(raw, name=source)
    notes = [f"converted: {c}" for c in conversions] + [f"note: {n}" for n in read_notes]
    trained_frames = trained.video_frames() or trained.metadata.get("video", {}).get("n_frames")
    if trained_frames and len(video) != int(trained_frames):
        notes.append(
            f"note: {len(video)} frames; the model was trained on {trained_frames}-frame videos"
        )
    return video, source, notes, args.material or video_material or state_material


def simulate(args: Namespace) -> tuple[Simulation, TrainedRun]:
    """Everything but the writing: load, read the video, build the state, encode, roll out."""
    from vdgns.evaluation.metrics import wasserstein_curve

    if args.out.suffix not in (".h5", ".hdf5", ".npz"):
        raise SimulationError(f"--out {args.out}: write .h5 or .npz")
    if not args.seconds > 0:
        raise SimulationError(f"--seconds {args.seconds:g} must be positive")
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    tracking.prepare_store(uri)
    trained = load_trained_run(
        uri, args.run_id, args.device, args.checkpoint, mirror_average=args.mirror_average
    )
    n_steps = max(1, round(args.seconds / trained.dt))

    if args.test_state is not None:
        window, truth, state_source, state_material = read_test_state(
            trained, args.test_state, args.data.root, n_steps, args.data.verify
        )
    else:
        truth, state_material = None, None

    video, video_source, notes, material = choose_video(args, trained, state_material)
    if args.disc is not None:
        cx, cy, r = args.disc
        window = disc_state(trained, (cx, cy), r, material or "water", args.seed)
        state_source = f"disc centre ({cx:g}, {cy:g}) radius {r:g}, at rest, seed {args.seed}"

    encoding = encode(trained, video, material)
    nearest, nearest_note = None, ""
    if video is not None:
        nearest, nearest_note = nearest_material(trained, encoding, args.data.root)
    positions = roll(trained, window, encoding, n_steps, walls=args.walls)
    error = None
    if truth is not None:
        error = wasserstein_curve(truth, positions[: len(truth)])
    return Simulation(
        positions=positions,
        time=trained.dt * np.arange(1, n_steps + 1),
        initial_window=window.transpose(1, 0, 2),
        encoding=encoding,
        video=video,
        video_source=video_source,
        state_source=state_source,
        run_id=args.run_id,
        model_name=trained.model_name,
        material=material,
        truth=truth,
        error=error,
        video_notes=notes,
        nearest=nearest,
        nearest_note=nearest_note,
    ), trained


def main(argv: list[str] | None = None) -> Simulation:
    """Simulate, write the trajectory and the GIF, print what was done; returns the simulation."""
    args = parse_args(argv)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    sim, trained = simulate(args)
    n = sim.positions.shape[1]
    print(f"model:    {trained.model_name} run {sim.run_id}")
    print(
        f"video:    {sim.video_source}"
        + (f" ({len(sim.video)} frames)" if sim.video is not None else "")
    )
    for note in sim.video_notes:
        print(f"  {note}")
    print(f"encoding: P = {np.array2string(sim.encoding, precision=3)}")
    if sim.video is not None:
        for line in describe_nearest(sim, trained):
            print(line)
    print(f"state:    {sim.state_source}, {n} particles")
    t = len(sim.positions)
    d = sim.diverged_frame
    status = "stayed finite and in the box" if d < 0 else f"DIVERGED at t = {sim.time[d]:.2f} s"
    from vdgns.models.rollout import WALLS

    walls = "on" if (WALLS if args.walls is None else args.walls) else "off"
    mirror = "; mirror-averaged" if trained.model.option("mirror_average") else ""
    print(
        f"rollout:  {t} frames ({t * trained.dt:.2f} s): {status}; integrator walls {walls}{mirror}"
    )
    if sim.error is not None and len(sim.error):
        print(
            f"error:    Wasserstein-1 to the truth at t = {sim.time[len(sim.error) - 1]:.2f} s: "
            f"{sim.error[-1]:.4f} box units"
        )
    out = write_trajectory(args.out, sim)
    bounds = np.asarray(trained.model.stats.bounds, dtype=float)
    gif = write_animation(args.gif or args.out.with_suffix(".gif"), sim, bounds)
    print(f"wrote:    {out}\n          {gif}")
    return sim


def describe_nearest(sim: Simulation, trained: TrainedRun) -> list[str]:
    """The lines ``main`` prints about the material P is nearest to, and how far to trust it."""
    near = sim.nearest
    if near is None:
        return [f"material: not read from P ({sim.nearest_note})"]
    dist = ", ".join(f"{m} {d:.2f}" for m, d in near["distance"].items())
    prob = ", ".join(f"{m} {p:.2f}" for m, p in near["probability"].items())
    acc = trained.metrics.get("eval/encoding/linear_acc_test")
    chance = trained.metrics.get("eval/encoding/chance")
    trust = (
        f"on the run's unseen test videos it is right {acc:.2f} of the time"
        + (f" (chance {chance:.2f})" if chance is not None else "")
        if acc is not None
        else f"how often it is right is not measured: `python -m vdgns.evaluate --run_id "
        f"{sim.run_id}` logs eval/encoding/linear_acc_test"
    )
    return [
        f"material: P is nearest to {near['nearest']} (distance to each material's mean P of "
        f"the {near['n_train']} training videos, standardised: {dist})",
        f"          linear probe on those videos' P: {prob}; {trust}",
    ]


def cli_main(argv: list[str] | None = None) -> int:
    """``main`` with user errors as one line on stderr and exit status 2."""
    from vdgns.errors import run_main

    return run_main(main, argv)


if __name__ == "__main__":
    sys.exit(cli_main())
