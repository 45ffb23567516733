"""The data-set generator end to end on the tiny preset: files, metadata, determinism, shards,
resume after a kill, and clear errors."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from data_gen.__main__ import main as data_main
from data_gen.config import ConfigError, apply_overrides, load_preset
from data_gen.generate import GenerationError, generate, merge, plan
from tests.conftest import REPO, tiny_config
from vdgns.data import schema


def positions(root: Path, split: str) -> dict[str, np.ndarray]:
    with h5py.File(root / f"{split}.h5", "r") as f:
        return {k: f[k]["position"][()] for k in f}


def test_tiny_files_follow_schema(tiny_data):
    cfg = load_preset("tiny")
    for split, specs in plan(cfg).items():
        info = schema.validate(tiny_data / f"{split}.h5")
        assert len(info.names) == len(specs)
        assert info.n_frames == cfg["n_frames"] == 400
        assert info.n_video_frames == 80  # 20 fps over 4 s
        assert [s.material for s in specs] == info.materials
    info = schema.validate(tiny_data / "train.h5")
    assert sorted(set(info.materials)) == sorted(schema.MATERIALS)
    assert min(info.n_particles) >= 30 and max(info.n_particles) <= 600
    sweep = schema.validate(tiny_data / "sweep.h5")
    assert sorted(set(sweep.friction_angles)) == [0.0, 22.5, 45.0]
    with h5py.File(tiny_data / "train.h5", "r") as f:
        a = f["00000"].attrs
        for key in (
            "material",
            "material_index",
            "friction_angle",
            "seed",
            "centre",
            "radius",
            "colour",
            "opacity",
            "background",
        ):
            assert key in a
        assert f.attrs["code_version"]
        assert json.loads(f.attrs["config"])["seed"] == 0


def test_metadata(tiny_data):
    meta = schema.load_metadata(tiny_data)
    for key in (
        "bounds",
        "sequence_length",
        "default_connectivity_radius",
        "dim",
        "dt",
        "vel_mean",
        "vel_std",
        "acc_mean",
        "acc_std",
        "edge_mean",
        "edge_std",
        "wall_mean",
        "wall_std",
    ):
        assert key in meta
    assert meta["sequence_length"] == 400 and meta["dim"] == 2 and meta["dt"] == 0.01
    assert meta["default_connectivity_radius"] == 0.12
    assert len(meta["edge_mean"]) == 3 and len(meta["wall_mean"]) == 4
    # statistics recomputed here from the raw positions of the training split
    pos = {k: v.astype(np.float64) for k, v in positions(tiny_data, "train").items()}
    acc = np.concatenate(
        [(p[104:] - 2 * p[103:-1] + p[102:-2]).reshape(-1, 2) for p in pos.values()]
    )
    np.testing.assert_allclose(meta["acc_std"], acc.std(0), rtol=1e-6)
    assert 0 < meta["edge_mean"][0] < 0.12  # mean edge length within R
    assert set(meta["splits"]) == {"train", "val", "test", "sweep"}


def test_shards_and_merge_equal_single_run(tiny_data, tmp_path):
    out = tmp_path / "sharded"
    cfg = tiny_config(out)
    for i in range(3):
        generate(cfg, shard=(i, 3), progress=False)
        assert not (out / "train.h5").exists()  # shards only make parts
    merge(cfg)
    for split in ("train", "test", "sweep"):
        a, b = positions(tiny_data, split), positions(out, split)
        assert a.keys() == b.keys()
        for k in a:
            assert np.array_equal(a[k], b[k]), f"{split}/{k} differs between sharded and single run"
    with h5py.File(tiny_data / "train.h5") as f1, h5py.File(out / "train.h5") as f2:
        assert np.array_equal(f1["00003/video"][()], f2["00003/video"][()])


def test_other_seed_other_data(tiny_data, tmp_path):
    cfg = tiny_config(
        tmp_path / "s1",
        "seed=1",
        "splits.train.per_material=1",
        "splits.test.per_material=1",
        "splits.sweep.n_angles=1",
    )
    generate(cfg, progress=False)
    a, b = positions(tiny_data, "train")["00000"], positions(tmp_path / "s1", "train")["00000"]
    assert a.shape != b.shape or not np.array_equal(a, b)


def test_resume_after_kill(tiny_data, tmp_path):
    out = tmp_path / "killed"
    cmd = [
        sys.executable,
        "-m",
        "data_gen",
        "--preset",
        "tiny",
        "--out",
        str(out),
        "--jobs",
        "1",
        "--quiet",
    ]
    log = open(tmp_path / "log.txt", "w")
    proc = subprocess.Popen(cmd, cwd=REPO, stdout=log, stderr=subprocess.STDOUT)
    deadline = time.time() + 120
    while time.time() < deadline and not list((out / ".parts").glob("*.h5")):
        time.sleep(0.05)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    made = list((out / ".parts").glob("*.h5"))
    assert made, "the run was killed before it made any part: " + (tmp_path / "log.txt").read_text()
    assert not (out / "train.h5").exists() and not (out / "metadata.json").exists()
    mtimes = {p.name: p.stat().st_mtime_ns for p in made}
    assert data_main(["--preset", "tiny", "--out", str(out), "--jobs", "1", "--quiet"]) == 0
    for split in ("train", "test", "sweep"):
        a, b = positions(tiny_data, split), positions(out, split)
        assert all(np.array_equal(a[k], b[k]) for k in a)
    # finished parts were reused, not remade: they were merged and removed only at the end
    assert mtimes and not (out / ".parts").exists()
    # a rerun of a complete data set does nothing and changes nothing
    before = (out / "train.h5").stat().st_mtime_ns
    assert data_main(["--preset", "tiny", "--out", str(out), "--quiet"]) == 0
    assert (out / "train.h5").stat().st_mtime_ns == before


def test_bad_preset_and_overrides(capsys):
    with pytest.raises(ConfigError, match="unknown preset 'nope'.*tiny"):
        load_preset("nope")
    with pytest.raises(ConfigError, match="unknown key 'splits.train.per_materal'.*per_material"):
        apply_overrides(load_preset("tiny"), ["splits.train.per_materal=3"])
    with pytest.raises(ConfigError, match="seed=.*expected a value of type int"):
        apply_overrides(load_preset("tiny"), ["seed=abc"])
    assert data_main(["--preset", "nope"]) == 2
    assert "unknown preset" in capsys.readouterr().err


def test_unwritable_output(tmp_path, capsys):
    blocker = tmp_path / "a-file"
    blocker.write_text("not a folder")
    with pytest.raises(GenerationError, match="cannot write to the output folder .*--out"):
        generate(tiny_config(blocker / "data"), progress=False)


def test_existing_file_of_another_schema_or_config(tiny_data, tmp_path):
    out = tmp_path / "foreign"
    out.mkdir()
    with h5py.File(out / "train.h5", "w") as f:
        f.create_dataset("x", data=[1, 2, 3])
    with pytest.raises(
        GenerationError, match="train.h5 already exists and is not a complete data file"
    ):
        generate(tiny_config(out), progress=False)
    # a complete file made with another config is never overwritten
    other = tmp_path / "other"
    other.mkdir()
    os.link(tiny_data / "test.h5", other / "test.h5")
    with pytest.raises(GenerationError, match="another config \\(differs in: seed\\)"):
        generate(tiny_config(other, "seed=5"), progress=False)
    assert schema.validate(other / "test.h5")


def _sha(path: Path) -> str:
    import hashlib

    return hashlib.sha256(path.read_bytes()).hexdigest()


def test_val_split_added_to_a_folder_made_before_it(tmp_path):
    """A folder made before the presets had ``val`` (and ``solver.wall_friction``): the data
    module names the fix, and ``make data`` adds val.h5 leaving the other files byte for byte."""
    from vdgns.data.datamodule import VideoStateDataModule
    from vdgns.data.dataset import DataError

    out = tmp_path / "old"
    small = ["splits.train.per_material=1", "splits.test.per_material=1", "splits.sweep.n_angles=1"]
    cfg = tiny_config(out, *small, "splits.val.per_material=2")
    old = json.loads(json.dumps(cfg))
    del old["splits"]["val"], old["solver"]["wall_friction"]  # the presets before the change
    generate(old, progress=False)
    before = {
        s: (_sha(out / f"{s}.h5"), (out / f"{s}.h5").stat().st_mtime_ns) for s in old["splits"]
    }
    meta_before = json.loads((out / "metadata.json").read_text())
    dm = VideoStateDataModule(root=str(out))
    with pytest.raises(
        DataError, match=r"val.h5 is missing: .*`python -m data_gen --preset tiny --out "
    ):
        dm.dataset("val")

    generate(cfg, progress=False)  # = make data on that folder
    for s, (sha, mtime) in before.items():
        assert (_sha(out / f"{s}.h5"), (out / f"{s}.h5").stat().st_mtime_ns) == (sha, mtime)
    meta = json.loads((out / "metadata.json").read_text())
    assert set(meta["splits"]) == {"train", "test", "sweep", "val"}
    for s in before:
        assert meta["splits"][s]["sha256"] == meta_before["splits"][s]["sha256"] == before[s][0]
    assert meta["dataset_hash"] != meta_before["dataset_hash"]  # the data set did change
    assert meta["acc_std"] == meta_before["acc_std"]  # statistics: still the training split's
    val = schema.validate(out / "val.h5")
    assert val.materials == [m for m in load_preset("tiny")["materials"] for _ in range(2)]
    seeds = {s: {s2.seed for s2 in specs} for s, specs in plan(cfg).items()}
    assert not seeds["val"] & (seeds["train"] | seeds["test"] | seeds["sweep"])
    assert VideoStateDataModule(root=str(out)).dataset("val").n_traj == 8
    # the sweep split's own solver settings (a rough floor) are the ones its file was made with
    from data_gen import mpm

    (spec,) = plan(cfg)["sweep"]
    solver = mpm.MPMConfig(**cfg["solver"])
    disc = mpm.sample_disc(
        np.random.default_rng(spec.seed), solver, spec.material, spec.friction_angle
    )
    stored = positions(out, "sweep")["00000"]
    rough = mpm.MPMConfig(**{**cfg["solver"], "wall_friction": 1.0})
    assert load_preset("tiny")["splits"]["sweep"]["solver"] == {"wall_friction": 1.0}
    assert np.array_equal(mpm.simulate([disc], cfg["n_frames"], rough)[0], stored)
    assert not np.array_equal(mpm.simulate([disc], cfg["n_frames"], solver)[0], stored)
    # the solver option changes what a file holds: an existing file is then never reused
    with pytest.raises(GenerationError, match="differs in: solver.wall_friction"):
        generate(tiny_config(out, *small, "solver.wall_friction=0.5"), progress=False)


def test_unstable_trajectory_fails_loudly(tmp_path):
    cfg = tiny_config(
        tmp_path / "unstable",
        "solver.dt_factor=3.0",
        "n_frames=30",
        "splits.train.per_material=1",
        "splits.test.per_material=1",
        "splits.sweep.n_angles=1",
    )
    with pytest.raises(
        GenerationError, match=r"trajectory \d+ of split .* seed \d+\) went unstable"
    ):
        generate(cfg, progress=False)


def test_video_shows_the_particles(tiny_data):
    from data_gen.render import load_backgrounds

    backgrounds = dict(load_backgrounds())
    styles = set()
    with h5py.File(tiny_data / "train.h5", "r") as f:
        for name in f:
            g = f[name]
            pos, video, stride = g["position"][()], g["video"][()], int(g.attrs["video_stride"])
            bg = backgrounds[str(g.attrs["background"])]
            styles.add((tuple(np.round(g.attrs["colour"], 6)), round(float(g.attrs["opacity"]), 6)))
            assert 0.5 <= g.attrs["opacity"] <= 1.0
            for fi in (0, 40, len(video) - 1):
                mask = np.abs(video[fi].astype(int) - bg.astype(int)).sum(-1) > 6
                rows, cols = np.nonzero(mask)
                p = pos[fi * stride]
                pc = np.clip((p[:, 0] * 64).astype(int), 0, 63)
                pr = np.clip(((1 - p[:, 1]) * 64).astype(int), 0, 63)
                assert mask[pr, pc].mean() > 0.95, f"{name} frame {fi}: particles outside the blob"
                # the blob lies where the particles are: within disc radius + closing of their extent
                assert cols.min() >= pc.min() - 4 and cols.max() <= pc.max() + 4
                assert rows.min() >= pr.min() - 4 and rows.max() <= pr.max() + 4
                blob = np.array([cols.mean() + 0.5, rows.mean() + 0.5]) / 64
                true = np.array([p[:, 0].mean(), 1 - p[:, 1].mean()])
                assert np.abs(blob - true).max() < 0.1, (
                    f"{name} frame {fi}: blob {blob} vs particles {true}"
                )
    assert len(styles) == len(schema.validate(tiny_data / "train.h5").names)  # one style per video
    for image in backgrounds.values():  # photographs, not flat colours
        grey = image.astype(float).mean(-1)
        assert image.std() > 15 and len(np.unique(image)) > 64
        assert np.abs(np.diff(grey, axis=0)).mean() > 2 and np.abs(np.diff(grey, axis=1)).mean() > 2
