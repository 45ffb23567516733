"""The on-disk contract between the data generator (``data_gen``) and the learner (``vdgns.data``).

One HDF5 file per split (``train.h5``, ``test.h5``, ``sweep.h5``) and a ``metadata.json`` beside
them. Layout (schema version :data:`SCHEMA_VERSION`)::

    <split>.h5
      attrs: format="vdgns-trajectories", schema_version, split, n_trajectories,
             config (JSON of the generator config), code_version
      00000/                       one group per trajectory, LagrangeBench style
        position       (T, N, 2) float32   particle positions, every simulation frame (0.01 s)
        particle_type  (N,)      int64     material class index of every particle
        video          (F, 64, 64, 3) uint8 RGB video, row 0 = top of the box (y = 1)
        attrs: material, material_index, friction_angle (degrees), seed, centre (2,), radius,
               colour (3,) in [0, 1], opacity, background (file name), video_stride

This module imports only numpy and h5py, so the physics side never pulls in torch.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

FORMAT = "vdgns-trajectories"
SCHEMA_VERSION = 1
#: Material classes; the class index (one-hot position) is the index in this tuple (paper Table 1 order).
MATERIALS: tuple[str, ...] = ("water", "snow", "sand", "elastic")
SPLITS: tuple[str, ...] = ("train", "test", "sweep")
METADATA_FILE = "metadata.json"
VIDEO_SIZE = 64

REGENERATE = (
    "regenerate it with `make data PRESET=<preset>` (or `python -m data_gen --preset <preset>`)"
)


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


def write_trajectory(f: h5py.File, index: int, traj: Trajectory) -> None:
    """Write ``traj`` as group ``trajectory_name(index)`` of an open file."""
    g = f.create_group(trajectory_name(index))
    g.create_dataset("position", data=np.asarray(traj.position, dtype=np.float32))
    n = traj.position.shape[1]
    g.create_dataset("particle_type", data=np.full(n, traj.material_index, dtype=np.int64))
    g.create_dataset("video", data=np.asarray(traj.video, dtype=np.uint8))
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


def read_trajectory(f: h5py.File, name: str) -> Trajectory:
    g = f[name]
    a = g.attrs
    return Trajectory(
        position=g["position"][()],
        video=g["video"][()],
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
        materials, angles, n_particles = [], [], []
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
            n_particles.append(pos.shape[1])
            n_frames = pos.shape[0] if n_frames is None else min(n_frames, pos.shape[0])
            n_video = vid.shape[0] if n_video is None else min(n_video, vid.shape[0])
        return SplitInfo(
            path=path,
            split=str(f.attrs.get("split", path.stem)),
            names=names,
            materials=materials,
            friction_angles=angles,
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
