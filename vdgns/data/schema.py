"""The on-disk contract between the data generator (``data_gen``) and the learner (``vdgns.data``).

One HDF5 file per split (``train.h5``, ``val.h5``, ``test.h5``, ``sweep.h5``) and a
``metadata.json`` beside them. Layout (schema version :data:`SCHEMA_VERSION`)::

    <split>.h5
      attrs: format="vdgns-trajectories", schema_version, split, n_trajectories,
             config (JSON of the generator config), code_version
      00000/                       one group per trajectory, LagrangeBench style
        position       (T, N, 2) float32   particle positions, every simulation frame (0.01 s)
        particle_type  (N,)      int64     material class index of every particle
        video          (F, 64, 64, 3) uint8 RGB video, row 0 = top of the box (y = 1)
        attrs: material, material_index, friction_angle (degrees), seed, centre (2,), radius,
               colour (3,) in [0, 1], opacity, background (file name), video_stride

Every dataset is chunked (:data:`CHUNK_FRAMES` frames a chunk) with HDF5's Fletcher-32 checksum
filter, so a changed byte fails on read (:func:`read`); files written before the filter (contiguous
datasets) read the same. :func:`verify_files` checks each file's sha256 against ``metadata.json``
(cached per file version), :func:`check_positions` refuses trajectories that are not a simulation.

This module imports only numpy, h5py and the standard library, so the physics side never pulls in
torch.
"""

from __future__ import annotations

import hashlib
import json
import os
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

FORMAT = "vdgns-trajectories"
SCHEMA_VERSION = 1
#: Material classes; the class index (one-hot position) is the index in this tuple (paper Table 1 order).
MATERIALS: tuple[str, ...] = ("water", "snow", "sand", "elastic")
#: A state is at rest when no particle of its input window moves faster than this (box units
#: per frame): the resting-pile check (``vdgns.resting``) and ``model.rest_weight``.
REST_SPEED = 1e-4
#: Split names. A split's position here is part of every trajectory seed: append, never reorder.
SPLITS: tuple[str, ...] = ("train", "test", "sweep", "val")
METADATA_FILE = "metadata.json"
VIDEO_SIZE = 64

REGENERATE = (
    "regenerate it with `make data PRESET=<preset>` (or `python -m data_gen --preset <preset>`)"
)
#: Frames per HDF5 chunk of ``position`` and ``video``: a state window (C + 2 = 5 frames) touches at
#: most two position chunks, and each chunk carries its own Fletcher-32 checksum.
CHUNK_FRAMES = {"position": 10, "video": 8}
#: Cache of verified sha256 per file version, in the data folder (or the user cache if read-only).
VERIFIED_FILE = ".verified.json"
#: A file modified less than this before it was hashed is not cached: a later write within the
#: file system's timestamp granularity could leave its size and mtime unchanged.
VERIFY_RACY_NS = 2_000_000_000


class SchemaError(ValueError):
    """A data file that does not follow this schema; the message names the file and the fix."""


@dataclass
class Trajectory:
    """One simulated trajectory and its video."""

    position: np.ndarray  # (T, N, 2) float32
    video: np.ndarray  # (F, 64, 64, 3) uint8
    material: str
    friction_angle: float
    seed: int
    centre: np.ndarray  # (2,)
    radius: float
    colour: np.ndarray  # (3,) in [0, 1]
    opacity: float
    background: str
    video_stride: int

    @property
    def material_index(self) -> int:
        return MATERIALS.index(self.material)


def split_path(root: str | os.PathLike, split: str) -> Path:
    return Path(root) / f"{split}.h5"


def trajectory_name(index: int) -> str:
    return f"{index:05d}"


def _checked_dataset(g: h5py.Group, key: str, data: np.ndarray) -> None:
    """A dataset chunked along its first axis (:data:`CHUNK_FRAMES`) with a Fletcher-32 checksum."""
    chunk = (min(CHUNK_FRAMES.get(key, len(data)), len(data)), *data.shape[1:])
    g.create_dataset(key, data=data, chunks=chunk, fletcher32=True)


def write_trajectory(f: h5py.File, index: int, traj: Trajectory) -> None:
    """Write ``traj`` as group ``trajectory_name(index)`` of an open file."""
    g = f.create_group(trajectory_name(index))
    _checked_dataset(g, "position", np.asarray(traj.position, dtype=np.float32))
    n = traj.position.shape[1]
    _checked_dataset(g, "particle_type", np.full(n, traj.material_index, dtype=np.int64))
    _checked_dataset(g, "video", np.asarray(traj.video, dtype=np.uint8))
    g.attrs.update(
        material=traj.material,
        material_index=traj.material_index,
        friction_angle=float(traj.friction_angle),
        seed=int(traj.seed),
        centre=np.asarray(traj.centre, dtype=np.float64),
        radius=float(traj.radius),
        colour=np.asarray(traj.colour, dtype=np.float64),
        opacity=float(traj.opacity),
        background=traj.background,
        video_stride=int(traj.video_stride),
    )


def read(ds: h5py.Dataset, selection=()) -> np.ndarray:
    """``ds[selection]``, with a :class:`SchemaError` naming the file, the trajectory and the fix
    when HDF5 cannot read it (a failed Fletcher-32 checksum: bytes changed after writing)."""
    try:
        return ds[selection]
    except OSError as e:
        name = ds.name.strip("/")
        traj, _, key = name.partition("/")
        # HDF5 reports a failed checksum as "filter returned failure" (Fletcher-32 is our only filter)
        checksum = ds.fletcher32 and ("filter" in str(e) or "fletcher32" in str(e).lower())
        why = (
            "fails its Fletcher-32 checksum (the bytes on disk changed after it was written)"
            if checksum
            else f"cannot be read ({e})"
        )
        raise SchemaError(
            f"{ds.file.filename}: trajectory {traj} ({key or name}) {why}: delete the file and "
            f"{REGENERATE}; the generator remakes only missing files"
        ) from None


def read_trajectory(f: h5py.File, name: str) -> Trajectory:
    g = f[name]
    a = g.attrs
    return Trajectory(
        position=read(g["position"]),
        video=read(g["video"]),
        material=str(a["material"]),
        friction_angle=float(a["friction_angle"]),
        seed=int(a["seed"]),
        centre=np.asarray(a["centre"]),
        radius=float(a["radius"]),
        colour=np.asarray(a["colour"]),
        opacity=float(a["opacity"]),
        background=str(a["background"]),
        video_stride=int(a["video_stride"]),
    )


def write_file_attrs(f: h5py.File, split: str, n: int, config: dict, code_version: str) -> None:
    f.attrs.update(
        format=FORMAT,
        schema_version=SCHEMA_VERSION,
        split=split,
        n_trajectories=n,
        config=json.dumps(config, sort_keys=True),
        code_version=code_version,
    )


@dataclass
class SplitInfo:
    """What :func:`validate` learned about a split file."""

    path: Path
    split: str
    names: list[str]
    materials: list[str]  # per trajectory
    friction_angles: list[float]
    backgrounds: list[str]  # per trajectory: the photograph its video was rendered over
    n_frames: int
    n_video_frames: int
    n_particles: list[int]
    config: dict


def validate(path: str | os.PathLike, min_frames: int = 2) -> SplitInfo:
    """Check that ``path`` is a complete split file of this schema; raise :class:`SchemaError` if not.

    Reads only attributes and shapes (cheap), never the arrays themselves.
    """
    path = Path(path)
    if not path.exists():
        raise SchemaError(f"{path} does not exist: {REGENERATE}")
    try:
        f = h5py.File(path, "r")
    except OSError as e:
        raise SchemaError(
            f"{path} is not a readable HDF5 file ({e}); it may be truncated: delete it and {REGENERATE}"
        ) from None
    with f:
        fmt = f.attrs.get("format")
        if fmt != FORMAT:
            raise SchemaError(
                f"{path} is not a vdgns data file (attribute 'format' is {fmt!r}, expected {FORMAT!r}): "
                f"point the option at a folder made by `make data`, or {REGENERATE}"
            )
        version = int(f.attrs.get("schema_version", -1))
        if version != SCHEMA_VERSION:
            raise SchemaError(
                f"{path} has schema version {version}, this code reads version {SCHEMA_VERSION}: {REGENERATE}"
            )
        names = sorted(k for k in f.keys())
        expected = int(f.attrs["n_trajectories"])
        if len(names) != expected:
            raise SchemaError(
                f"{path} holds {len(names)} trajectories but says it has {expected}: "
                f"it is incomplete; {REGENERATE}"
            )
        if not names:
            raise SchemaError(f"{path} holds no trajectories: {REGENERATE}")
        materials, angles, backgrounds, n_particles = [], [], [], []
        n_frames = n_video = None
        for name in names:
            g = f[name]
            for key in ("position", "particle_type", "video"):
                if key not in g:
                    raise SchemaError(
                        f"{path}: trajectory {name} has no dataset '{key}': {REGENERATE}"
                    )
            pos, vid = g["position"], g["video"]
            if pos.ndim != 3 or pos.shape[2] != 2 or pos.dtype != np.float32:
                raise SchemaError(
                    f"{path}: {name}/position has shape {pos.shape} {pos.dtype}, expected (T, N, 2) float32: {REGENERATE}"
                )
            if (
                vid.ndim != 4
                or vid.shape[1:] != (VIDEO_SIZE, VIDEO_SIZE, 3)
                or vid.dtype != np.uint8
            ):
                raise SchemaError(
                    f"{path}: {name}/video has shape {vid.shape} {vid.dtype}, "
                    f"expected (F, {VIDEO_SIZE}, {VIDEO_SIZE}, 3) uint8: {REGENERATE}"
                )
            if pos.shape[0] < min_frames:
                raise SchemaError(
                    f"{path}: {name} has {pos.shape[0]} frames, fewer than the {min_frames} needed "
                    f"(history + 1 + target); use a longer data set or a shorter history"
                )
            material = str(g.attrs.get("material", ""))
            if material not in MATERIALS:
                raise SchemaError(
                    f"{path}: {name} has material {material!r}, expected one of {MATERIALS}: {REGENERATE}"
                )
            materials.append(material)
            angles.append(float(g.attrs.get("friction_angle", 0.0)))
            backgrounds.append(str(g.attrs.get("background", "")))
            n_particles.append(pos.shape[1])
            n_frames = pos.shape[0] if n_frames is None else min(n_frames, pos.shape[0])
            n_video = vid.shape[0] if n_video is None else min(n_video, vid.shape[0])
        return SplitInfo(
            path=path,
            split=str(f.attrs.get("split", path.stem)),
            names=names,
            materials=materials,
            friction_angles=angles,
            backgrounds=backgrounds,
            n_frames=int(n_frames),
            n_video_frames=int(n_video),
            n_particles=n_particles,
            config=json.loads(f.attrs.get("config", "{}")),
        )


def load_metadata(root: str | os.PathLike) -> dict:
    """Read ``root/metadata.json`` with a clear error when it is missing or of another schema."""
    path = Path(root) / METADATA_FILE
    if not Path(root).is_dir():
        raise SchemaError(
            f"data folder {root} does not exist: {REGENERATE}, or pass the right --data.root"
        )
    if not path.exists():
        raise SchemaError(f"{path} is missing: {REGENERATE}")
    try:
        meta = json.loads(path.read_text())
    except json.JSONDecodeError as e:
        raise SchemaError(f"{path} is not valid JSON ({e}): {REGENERATE}") from None
    if int(meta.get("schema_version", -1)) != SCHEMA_VERSION:
        raise SchemaError(
            f"{path} has schema version {meta.get('schema_version')}, this code reads "
            f"{SCHEMA_VERSION}: {REGENERATE}"
        )
    return meta


def atomic_write_text(path: str | os.PathLike, text: str) -> None:
    """Write a text file so that a crash leaves either the old file or the new one, never half."""
    path = Path(path)
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(text)
    os.replace(tmp, path)


# --------------------------------------------------------------------------- impossible data


def check_positions(pos: np.ndarray) -> str | None:
    """Why the positions ``pos`` (T, N, 2) of one trajectory cannot be a simulation, or ``None``.

    Non-finite values, a frame where every particle sits at the origin (outside the walls; also
    what HDF5 returns for a chunk that was never written), or particles that never move at all
    over the frames (a simulation under gravity always moves).
    """
    if not np.isfinite(pos).all():
        return "has non-finite positions (NaN or inf)"
    at_origin = np.flatnonzero((pos == 0).all(axis=(1, 2)))
    if len(at_origin):
        return (
            f"has every particle at the origin (0, 0) in {len(at_origin)} of its {len(pos)} frames "
            f"(first: frame {at_origin[0]}), outside the box"
        )
    if len(pos) > 1 and (pos == pos[:1]).all():
        return f"has particles that never move over its {len(pos)} frames"
    return None


# --------------------------------------------------------------------------- sha256 of the files


def file_sha256(path: str | os.PathLike, block: int = 1 << 22) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        while chunk := f.read(block):
            h.update(chunk)
    return h.hexdigest()


def dataset_hash(config: dict, file_hashes: dict[str, str]) -> str:
    """The 16-hex-digit identity of a data set: its generator config and the sha256 of each split."""
    text = json.dumps({"config": config, "files": file_hashes}, sort_keys=True)
    return hashlib.sha256(text.encode()).hexdigest()[:16]


def _cache_paths(root: Path) -> list[Path]:
    """Where the verification cache of ``root`` lives: the folder itself, else the user cache."""
    base = Path(os.environ.get("XDG_CACHE_HOME") or Path.home() / ".cache") / "vdgns" / "verified"
    key = hashlib.sha256(str(root.resolve()).encode()).hexdigest()[:16]
    return [root / VERIFIED_FILE, base / f"{key}.json"]


def _read_cache(root: Path) -> dict:
    for path in _cache_paths(root):
        try:
            return json.loads(path.read_text())
        except (OSError, ValueError):
            continue
    return {}


def _write_cache(root: Path, cache: dict) -> None:
    """Write the cache atomically (a unique temporary file, renamed) where it can be written."""
    for path in _cache_paths(root):
        tmp = None
        try:
            path.parent.mkdir(parents=True, exist_ok=True)
            fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=path.name, suffix=".partial")
            with os.fdopen(fd, "w") as f:
                json.dump(cache, f, indent=1, sort_keys=True)
            os.chmod(tmp, 0o644)
            os.replace(tmp, path)
            return
        except OSError:
            if tmp is not None:
                Path(tmp).unlink(missing_ok=True)


@dataclass
class Verification:
    """What :func:`verify_files` found: the data set's hash and how it was established."""

    dataset_hash: str  # from the files' actual sha256 when verified, metadata.json's otherwise
    verified: bool  # False when skipped
    hashed: list[str]  # files hashed now (the others came from the cache)
    seconds: float


def verify_files(
    root: str | os.PathLike, meta: dict | None = None, skip: bool = False
) -> Verification:
    """Check every split file listed in ``root/metadata.json`` against its recorded sha256.

    Each file is hashed once per version: the result is cached in ``root/.verified.json`` (or
    the user cache when the folder is read-only) under its name, size and mtime, so a second
    open of an unchanged data set reads no data. A missing file is left to the reader that needs
    it. Raises :class:`SchemaError` naming the file and the fix on a mismatch; ``skip`` trusts
    ``metadata.json`` without reading anything.
    """
    root = Path(root)
    meta = load_metadata(root) if meta is None else meta
    t0 = time.perf_counter()
    splits = meta.get("splits", {})
    claimed = str(meta.get("dataset_hash"))
    if skip:
        return Verification(claimed, False, [], 0.0)
    cache = _read_cache(root)
    fresh = dict(cache)
    actual, hashed = {}, []
    for split, entry in splits.items():
        path = root / entry.get("file", f"{split}.h5")
        try:
            st = path.stat()
        except FileNotFoundError:
            actual[split] = entry.get("sha256")
            continue
        key = {"size": st.st_size, "mtime_ns": st.st_mtime_ns}
        hit = cache.get(path.name)
        if hit and {k: hit.get(k) for k in key} == key and "sha256" in hit:
            sha = hit["sha256"]
        else:
            stat_time = time.time_ns()
            sha = file_sha256(path)
            hashed.append(path.name)
            if st.st_mtime_ns < stat_time - VERIFY_RACY_NS:
                fresh[path.name] = {**key, "sha256": sha}
        actual[split] = sha
        if sha != entry.get("sha256"):
            preset = meta.get("preset", "<preset>")
            raise SchemaError(
                f"{path} was changed after it was made (sha256 {sha[:12]}..., {METADATA_FILE} "
                f"records {str(entry.get('sha256'))[:12]}...): delete it and run `python -m "
                f"data_gen --preset {preset} --out {root}` again (with the overrides it was made "
                f"with, if any: {METADATA_FILE} 'config'), which remakes only missing files"
            )
    if fresh != cache:
        _write_cache(root, fresh)
    verified = dataset_hash(meta["config"], actual) if "config" in meta else claimed
    if verified != claimed:
        raise SchemaError(
            f"{root / METADATA_FILE} says dataset_hash {claimed}, but its config and files hash to "
            f"{verified}: metadata.json was edited. Delete it and run `python -m data_gen --preset "
            f"{meta.get('preset', '<preset>')} --out {root}` again to rewrite it"
        )
    return Verification(verified, True, hashed, time.perf_counter() - t0)
