"""Data that cannot be silently wrong: one generator per folder, Fletcher-32 checksums in the
files, sha256 verification against ``metadata.json`` (cached), and no impossible trajectories.

Every fault is injected into a copy of the real tiny data set (or a real generator run) and must
end in one line that names the file and the fix.
"""

from __future__ import annotations

import fcntl
import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import h5py
import numpy as np
import pytest

from data_gen.generate import (
    LOCK_FILE,
    PARTS,
    GenerationError,
    _check_parts,
    chunk_lock,
    generate,
    output_lock,
    part_path,
)
from tests.conftest import REPO, tiny_config
from vdgns.data import schema
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.dataset import DataError

SPLIT_FILES = ("train.h5", "val.h5", "test.h5", "sweep.h5")


@pytest.fixture
def data_copy(tiny_data, tmp_path) -> Path:
    out = tmp_path / "data"
    shutil.copytree(tiny_data, out, ignore=shutil.ignore_patterns(schema.VERIFIED_FILE))
    return out


def generator(out: Path, *extra: str, cwd: Path) -> subprocess.Popen:
    """``python -m data_gen --preset tiny --out OUT`` in a process of its own."""
    cmd = [sys.executable, "-m", "data_gen", "--preset", "tiny", "--out", str(out), "--quiet"]
    env = {**os.environ, "PYTHONPATH": str(REPO), "OMP_NUM_THREADS": "1"}
    return subprocess.Popen(
        [*cmd, "--jobs", "1", *extra],
        cwd=cwd,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def split_files(root: Path) -> list[Path]:
    return [root / name for name in SPLIT_FILES if (root / name).exists()]


def flip_byte(path: Path, offset: int) -> None:
    """Invert one byte of ``path`` in place, keeping its size and modification time (bit rot)."""
    st = path.stat()
    with open(path, "r+b") as f:
        f.seek(offset)
        b = f.read(1)
        f.seek(offset)
        f.write(bytes([b[0] ^ 0xFF]))
    os.utime(path, ns=(st.st_atime_ns, st.st_mtime_ns))


def chunk_offset(path: Path, dataset: str, chunk: int) -> int:
    """File offset of the middle of chunk ``chunk`` of ``dataset``."""
    with h5py.File(path, "r") as f:
        info = f[dataset].id.get_chunk_info(chunk)
    return info.byte_offset + info.size // 2


def rewrite_without_checksums(root: Path) -> None:
    """Turn the data set at ``root`` into what the generator wrote before the Fletcher-32 filter:
    contiguous datasets, same values and attributes, metadata.json hashes of those files."""
    meta = json.loads((root / schema.METADATA_FILE).read_text())
    for path in split_files(root):
        tmp = path.with_name(path.name + ".old")
        with h5py.File(path, "r") as src, h5py.File(tmp, "w") as dst:
            dst.attrs.update(src.attrs)
            for name in src:
                g = dst.create_group(name)
                g.attrs.update(src[name].attrs)
                for key in src[name]:
                    g.create_dataset(key, data=src[name][key][()])
        os.replace(tmp, path)
        split = path.stem
        meta["splits"][split]["sha256"] = schema.file_sha256(path)
    meta["dataset_hash"] = schema.dataset_hash(
        meta["config"], {s: v["sha256"] for s, v in meta["splits"].items()}
    )
    (root / schema.METADATA_FILE).write_text(json.dumps(meta, indent=2))


def age(root: Path, seconds: float = 3600.0) -> None:
    """Date the files back (a data set made an hour ago: old enough to be cached when hashed)."""
    t = time.time_ns() - int(seconds * 1e9)
    for path in root.iterdir():
        os.utime(path, ns=(t, t))


# --------------------------------------------------------------------------- one writer per folder


def test_two_generators_on_one_folder(tiny_data, tmp_path):
    """Started together: one makes the data set, bit for bit the single run's; the other stops at
    once with one line naming the folder and the process that holds it."""
    out = tmp_path / "both"
    procs = [generator(out, cwd=tmp_path) for _ in range(2)]
    outputs = [p.communicate(timeout=300) for p in procs]
    codes = [p.returncode for p in procs]
    assert sorted(codes) == [0, 2], outputs
    winner, loser = codes.index(0), codes.index(2)
    err = outputs[loser][1]
    assert err.count("\n") == 1 and "Traceback" not in err, err
    assert err.startswith(f"error: another generator is writing {out} (pid {procs[winner].pid} on ")
    assert f"lock {out / LOCK_FILE}" in err and "--wait" in err
    assert "made 31 trajectories" in outputs[winner][0]
    for path in split_files(tiny_data):
        assert schema.file_sha256(out / path.name) == schema.file_sha256(path), path.name
    same = [json.loads((d / schema.METADATA_FILE).read_text()) for d in (tiny_data, out)]
    assert same[0]["dataset_hash"] == same[1]["dataset_hash"]
    assert not (out / PARTS).exists()


def test_wait_for_the_other_generator(data_copy, tmp_path):
    """``--wait`` says it waits, for whom, and goes on when the lock is released."""
    with output_lock(data_copy, "a test holding the folder"):
        proc = generator(data_copy, "--wait", cwd=tmp_path)
        shard = generator(data_copy, "--shard", "0/2", cwd=tmp_path)  # shards are locked out too
        waiting = proc.stderr.readline()  # blocks until it waits
        assert shard.wait(timeout=120) == 2
        assert "another generator is writing" in shard.communicate()[1]
        assert proc.poll() is None
    assert waiting.startswith(f"waiting for the generator writing {data_copy} (pid {os.getpid()} ")
    assert "a test holding the folder" in waiting
    assert proc.wait(timeout=120) == 0
    assert "nothing to do" in proc.communicate()[0]


def test_a_live_part_is_never_removed(tmp_path):
    """A ``.partial`` whose chunk a writer holds is being written (a shard beside this one);
    only one that nobody holds is a leftover of a killed run."""
    cfg = tiny_config(tmp_path / "d")
    part = part_path(tmp_path / "d", "train", 0)
    part.parent.mkdir(parents=True)
    partial = part.with_name(part.name + ".partial")
    with chunk_lock(part):
        partial.write_bytes(b"being written")
        _check_parts(cfg, tmp_path / "d")
        assert partial.exists()
    _check_parts(cfg, tmp_path / "d")
    assert not partial.exists()


# --------------------------------------------------------------------------- Fletcher-32


def test_files_carry_fletcher32_checksums(tiny_data):
    with h5py.File(tiny_data / "train.h5", "r") as f:
        for name in f:
            for key in ("position", "particle_type", "video"):
                assert f[name][key].fletcher32, f"{name}/{key}"
            assert f[name]["position"].chunks[0] == schema.CHUNK_FRAMES["position"]
            assert f[name]["video"].chunks[0] == schema.CHUNK_FRAMES["video"]


def test_flipped_byte_fails_its_checksum(data_copy):
    """Bit rot after verification (size and mtime unchanged, so the cached sha256 still holds):
    Fletcher-32 catches it on read, in positions at setup and in videos when drawn."""
    age(data_copy)
    assert VideoStateDataModule(root=str(data_copy)).verification.hashed  # cached from now on
    train = data_copy / "train.h5"
    flip_byte(train, chunk_offset(train, "00002/position", 17))
    dm = VideoStateDataModule(root=str(data_copy))
    assert dm.verification.hashed == []  # the cache says: unchanged
    with pytest.raises(
        schema.SchemaError,
        match=r"train.h5: trajectory 00002 \(position\) fails its Fletcher-32 checksum.*"
        r"delete the file and regenerate it with `make data",
    ):
        dm.setup("fit")

    test = data_copy / "test.h5"
    flip_byte(test, chunk_offset(test, "00001/video", 3))
    ds = VideoStateDataModule(root=str(data_copy), verify=False).dataset("test")
    ds.read_video(0)  # other videos read
    with pytest.raises(schema.SchemaError, match=r"trajectory 00001 \(video\) fails its Fletcher"):
        ds.read_video(1)


# --------------------------------------------------------------------------- sha256 verification


def test_finite_edit_of_an_old_file_is_caught_by_sha256(data_copy, tmp_path, capsys):
    """A file without checksums (written before the filter) still reads; 64 bytes of finite
    values written into it are caught by its sha256, in the data module and in ``fit``."""
    rewrite_without_checksums(data_copy)
    with h5py.File(data_copy / "train.h5", "r") as f:
        assert not f["00003/position"].fletcher32 and f["00003/position"].chunks is None
        offset = f["00003/position"].id.get_offset() + 4000
    dm = VideoStateDataModule(root=str(data_copy))
    dm.setup("fit")  # old files read as before
    assert dm.dataset_hash == dm.metadata["dataset_hash"] and dm.verification.verified

    with open(data_copy / "train.h5", "r+b") as f:
        f.seek(offset)
        f.write(np.full(16, 0.5, np.float32).tobytes())
    with pytest.raises(
        schema.SchemaError,
        match=r"train.h5 was changed after it was made \(sha256 .*records .*\): delete it and "
        r"run `python -m data_gen --preset tiny --out .*data` again",
    ):
        VideoStateDataModule(root=str(data_copy))

    # `python -m vdgns.fit --model baseline --data.root D` (its cli_main, in this process)
    from vdgns import fit
    from vdgns.errors import run_main

    args = ["--model", "baseline", "--preset", "tiny", "--data.root", str(data_copy),
            "--mlflow.tracking_uri", f"sqlite:///{tmp_path}/m.db"]  # fmt: skip
    capsys.readouterr()
    with pytest.raises(SystemExit) as exit_:
        run_main(fit.main, args)
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and err.count("\n") == 1, err
    assert err.startswith(f"error: {data_copy / 'train.h5'} was changed after it was made")
    assert not (tmp_path / "m.db").exists()  # stopped before any run was made


def test_verification_is_cached_per_file_version(data_copy, capsys):
    age(data_copy)
    t0 = time.perf_counter()
    first = schema.verify_files(data_copy)
    t1 = time.perf_counter()
    second = schema.verify_files(data_copy)
    t2 = time.perf_counter()
    assert sorted(first.hashed) == sorted(p.name for p in split_files(data_copy))
    assert second.hashed == [] and second.dataset_hash == first.dataset_hash
    meta = schema.load_metadata(data_copy)
    assert first.dataset_hash == meta["dataset_hash"]
    with capsys.disabled():
        mb = sum(p.stat().st_size for p in split_files(data_copy)) / 1e6
        print(f"\n  verify {mb:.0f} MB: first {t1 - t0:.3f} s, cached {1e3 * (t2 - t1):.2f} ms")
    assert t2 - t1 < (t1 - t0) / 5
    # a new version of one file (same bytes, new mtime) is hashed again, alone
    os.utime(data_copy / "sweep.h5", ns=(1, 1))
    assert schema.verify_files(data_copy).hashed == ["sweep.h5"]
    # a file hashed within the timestamp granularity of its last write is not trusted later
    os.utime(data_copy / "test.h5")
    assert schema.verify_files(data_copy).hashed == ["test.h5"]
    assert schema.verify_files(data_copy).hashed == ["test.h5"]


def test_cache_goes_to_the_user_cache_where_the_folder_cannot_hold_it(
    data_copy, tmp_path, monkeypatch
):
    monkeypatch.setenv("XDG_CACHE_HOME", str(tmp_path / "cache"))
    age(data_copy)
    (data_copy / schema.VERIFIED_FILE).mkdir()  # not writable as a file (tests run as root)
    assert schema.verify_files(data_copy).hashed
    assert len(list((tmp_path / "cache" / "vdgns" / "verified").glob("*.json"))) == 1
    assert schema.verify_files(data_copy).hashed == []


def alter(root: Path) -> None:
    """A finite, plausible edit of ten frames of one trajectory, checksummed anew by HDF5."""
    with h5py.File(root / "train.h5", "a") as f:
        f["00001/position"][200:210] += np.float32(1e-4)


def test_skip_verification(data_copy):
    """``verify=False`` (``--data.verify false``) reads an altered file without hashing it."""
    alter(data_copy)
    with pytest.raises(schema.SchemaError, match="train.h5 was changed after it was made"):
        VideoStateDataModule(root=str(data_copy))
    dm = VideoStateDataModule(root=str(data_copy), verify=False)
    assert not dm.verification.verified and dm.verification.hashed == []
    assert dm.dataset_hash == schema.load_metadata(data_copy)["dataset_hash"]
    dm.setup("fit")
    assert not (data_copy / schema.VERIFIED_FILE).exists()  # nothing was hashed


def test_runs_record_the_verified_hash(tiny_runs, tiny_data):
    import mlflow

    client = mlflow.MlflowClient(tiny_runs["uri"])
    verified = schema.verify_files(tiny_data)
    for key in ("vdgns", "baseline"):
        tags = client.get_run(tiny_runs[key]).data.tags
        assert tags["dataset_verified"] == "true"
        assert tags["dataset_hash"] == verified.dataset_hash


@pytest.mark.slow
def test_a_run_without_verification_says_so(data_copy, tmp_path, monkeypatch):
    """``fit --data.verify false`` trains on the altered file and records
    ``dataset_verified=false`` beside the hash metadata.json claims."""
    import mlflow

    from tests.conftest import fit_run

    alter(data_copy)
    monkeypatch.chdir(tmp_path)
    run_id = fit_run("baseline", data_copy, tmp_path, "--data.verify", "false", evaluate=False)
    tags = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db").get_run(run_id).data.tags
    assert tags["dataset_verified"] == "false"
    assert tags["dataset_hash"] == schema.load_metadata(data_copy)["dataset_hash"]


def test_the_generator_repairs_what_it_is_told_to(tiny_data, data_copy):
    """A rerun over a changed file says so instead of "nothing to do" (and never writes a
    metadata.json that blesses it); deleting the file, as the message says, remakes it."""
    alter(data_copy)
    with pytest.raises(GenerationError, match="train.h5 was changed after it was made"):
        generate(tiny_config(data_copy), progress=False)
    (data_copy / "train.h5").unlink()
    generate(tiny_config(data_copy), progress=False)
    assert schema.file_sha256(data_copy / "train.h5") == schema.file_sha256(tiny_data / "train.h5")
    assert (
        VideoStateDataModule(root=str(data_copy)).dataset_hash
        == (schema.load_metadata(tiny_data)["dataset_hash"])
    )


def test_edited_metadata_hash_is_caught(data_copy):
    meta = json.loads((data_copy / schema.METADATA_FILE).read_text())
    meta["dataset_hash"] = "0123456789abcdef"
    (data_copy / schema.METADATA_FILE).write_text(json.dumps(meta))
    with pytest.raises(schema.SchemaError, match="says dataset_hash 0123456789abcdef, but its"):
        VideoStateDataModule(root=str(data_copy))


# --------------------------------------------------------------------------- impossible data


def test_generator_refuses_particles_that_never_move(tmp_path):
    out = tmp_path / "still"
    cfg = tiny_config(
        out,
        "solver.gravity=0.0",  # a disc at rest without gravity: exactly nothing moves
        "n_frames=30",
        "splits.train.per_material=1",
        "splits.test.per_material=1",
        "splits.sweep.n_angles=1",
    )
    with pytest.raises(
        GenerationError,
        match=r"trajectory 0 of split 'train' \(material water, friction angle 45.0, seed \d+\) "
        r"has particles that never move over its 30 frames: that is not a simulation, so it was "
        r"not written",
    ):
        generate(cfg, progress=False)
    assert not list((out / PARTS).glob("*.h5")) and not (out / "train.h5").exists()


@pytest.mark.parametrize(
    ("edit", "message"),
    [
        (
            lambda p: np.zeros_like(p),
            r"has every particle at the origin \(0, 0\) in 400 of its 400",
        ),
        (lambda p: np.broadcast_to(p[:1], p.shape), "has particles that never move over its 400"),
    ],
)
def test_reader_reports_impossible_positions(data_copy, edit, message):
    """The trajectory the concurrent generators once left (all zeros), or a frozen one: the
    reader names it even when verification is skipped."""
    with h5py.File(data_copy / "train.h5", "a") as f:
        ds = f["00000/position"]
        ds[...] = edit(ds[()])
    dm = VideoStateDataModule(root=str(data_copy), verify=False)
    with pytest.raises(DataError, match=f"train.h5: trajectory 00000 {message}.*make data"):
        dm.setup("fit")


def test_check_positions():
    rng = np.random.default_rng(0)
    pos = (0.5 + 0.1 * rng.standard_normal((20, 7, 2))).astype(np.float32)
    assert schema.check_positions(pos) is None
    unwritten = pos.copy()
    unwritten[10:20] = 0.0  # a chunk HDF5 never wrote reads as its fill value
    assert "in 10 of its 20 frames (first: frame 10)" in schema.check_positions(unwritten)
    one = pos.copy()
    one[3, 2] = np.inf
    assert "non-finite" in schema.check_positions(one)
    assert schema.check_positions(pos[:1]) is None  # one frame: motion is undefined


def test_killed_generator_leaves_no_lock(tmp_path):
    """The lock dies with its process: after SIGKILL the next generator starts at once."""
    out = tmp_path / "killed"
    proc = generator(out, cwd=tmp_path)
    deadline = time.time() + 120
    while time.time() < deadline and not (out / LOCK_FILE).exists():
        time.sleep(0.05)
    while time.time() < deadline and not (out / LOCK_FILE).read_text():
        time.sleep(0.05)
    assert str(proc.pid) in (out / LOCK_FILE).read_text()
    proc.kill()
    proc.wait()
    fd = os.open(out / LOCK_FILE, os.O_RDWR)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)  # free at once, no stale lock
    finally:
        os.close(fd)
    t0 = time.perf_counter()
    with output_lock(out, "the rerun"):
        assert time.perf_counter() - t0 < 0.5


def test_every_entry_point_verifies(tiny_runs, data_copy, tmp_path, monkeypatch):
    """evaluate, simulate and the probe check the files too, and each can be told not to."""
    import mlflow

    from vdgns import evaluate, probe, simulate

    alter(data_copy)
    uri, changed = tiny_runs["uri"], "train.h5 was changed after it was made"
    with pytest.raises(schema.SchemaError, match=changed):
        evaluate.main(["--run-id", tiny_runs["baseline"], "--tracking-uri", uri,
                       "--data-root", str(data_copy)])  # fmt: skip
    sim = ["--run-id", tiny_runs["vdgns"], "--tracking-uri", uri, "--seconds", "0.05",
           "--test-state", "1", "--test-video", "2", "--data-root", str(data_copy),
           "--out", str(tmp_path / "sim.npz")]  # fmt: skip
    with pytest.raises(schema.SchemaError, match=changed):
        simulate.main(sim)
    simulate.main([*sim, "--data.verify", "false"])
    assert (tmp_path / "sim.npz").exists()

    monkeypatch.chdir(tmp_path)
    args = ["--data.root", str(data_copy), "--steps", "1", "--eval-every", "1",
            "--tracking-uri", f"sqlite:///{tmp_path}/probe.db"]  # fmt: skip
    with pytest.raises(schema.SchemaError, match=changed):
        probe.main(args)
    probe.main([*args, "--data.verify", "false"])
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/probe.db")
    (run,) = client.search_runs([client.get_experiment_by_name("vdgns-probe").experiment_id])
    assert run.data.tags["dataset_verified"] == "false"
