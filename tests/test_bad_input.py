"""Every bad input gets one sentence that names the problem and the fix, not a deep traceback."""

from __future__ import annotations

import os
import shutil
import subprocess
import sys

import h5py
import numpy as np
import pytest

from tests.conftest import REPO
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.dataset import DataError
from vdgns.data.schema import SchemaError, validate


@pytest.fixture
def data_copy(tiny_data, tmp_path):
    out = tmp_path / "data"
    shutil.copytree(tiny_data, out)
    return out


def cli(*args, cwd):
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.run(
        [sys.executable, "-m", "vdgns.fit", *args],
        cwd=cwd,
        capture_output=True,
        text=True,
        timeout=180,
        env=env,
    )


def test_missing_folder_and_split(tmp_path, data_copy):
    with pytest.raises(SchemaError, match=r"data folder .*nowhere does not exist.*make data"):
        VideoStateDataModule(root=str(tmp_path / "nowhere"))
    (data_copy / "test.h5").unlink()
    dm = VideoStateDataModule(root=str(data_copy))
    with pytest.raises(DataError, match=r"test.h5 is missing.*no 'test' split.*make data"):
        dm.setup("test")


def test_other_schema_version_and_truncated(data_copy):
    path = data_copy / "train.h5"
    with h5py.File(path, "a") as f:
        f.attrs["schema_version"] = 99
    with pytest.raises(
        SchemaError, match="schema version 99, this code reads version 1.*make data"
    ):
        validate(path)
    with h5py.File(path, "a") as f:
        f.attrs["format"] = "something-else"
    with pytest.raises(SchemaError, match="is not a vdgns data file"):
        validate(path)
    size = path.stat().st_size
    with open(path, "r+b") as f:
        f.truncate(size // 3)
    with pytest.raises(SchemaError, match="not a readable HDF5 file.*truncated"):
        validate(path)


def test_wrong_video_and_nan_positions(data_copy):
    path = data_copy / "train.h5"
    with h5py.File(path, "a") as f:
        video = f["00001/video"][()]
        del f["00001/video"]
        f["00001/video"] = video.astype(np.float32)
    with pytest.raises(
        SchemaError, match=r"00001/video has shape \(80, 64, 64, 3\) float32.*uint8"
    ):
        validate(path)
    with h5py.File(path, "a") as f:
        del f["00001/video"]
        f["00001/video"] = video
        f["00002/position"][150, 3] = np.nan
    # edited on purpose: past the sha256 check (test_data_integrity.py) to the reader's own
    dm = VideoStateDataModule(root=str(data_copy), verify=False)
    with pytest.raises(DataError, match="trajectory 00002 has non-finite positions"):
        dm.setup("fit")


def test_material_without_videos_to_pair_with(data_copy):
    path = data_copy / "test.h5"
    with h5py.File(path, "a") as f:  # leave a single water trajectory
        waters = [k for k in f if f[k].attrs["material"] == "water"]
        for k in waters[1:]:
            del f[k]
        f.attrs["n_trajectories"] = len(f.keys())
    dm = VideoStateDataModule(root=str(data_copy), verify=False)  # edited on purpose
    with pytest.raises(DataError, match="material 'water' has a single trajectory.*pairing='any'"):
        dm.setup("test")
    VideoStateDataModule(root=str(data_copy), pairing="any", verify=False).setup("test")


def test_fewer_frames_than_history(data_copy):
    path = data_copy / "sweep.h5"
    with h5py.File(path, "a") as f:
        for k in f:
            pos = f[k]["position"][:3]
            del f[k]["position"]
            f[k]["position"] = pos
    with pytest.raises(SchemaError, match="has 3 frames, fewer than the 5 needed"):
        validate(path, min_frames=5)


def test_cli_errors(tiny_data, tmp_path):
    base = [
        "--preset",
        "tiny",
        "--data.root",
        str(tiny_data),
        "--mlflow.tracking_uri",
        f"sqlite:///{tmp_path}/mlflow.db",
    ]
    r = cli("--model", "vdgns", *base, "--model.gns.latnt_size", "3", cwd=tmp_path)
    assert r.returncode == 2 and "unknown option --model.gns.latnt_size" in r.stderr
    assert "did you mean --model.gns.latent_size" in r.stderr and "Traceback" not in r.stderr
    # two at once, each with its closest keys; a valid nested key and a list append pass
    r = cli(
        "--model",
        "vdgns",
        *base,
        "--data.batchsize",
        "3",
        "--trainer.max_epohcs",
        "2",
        cwd=tmp_path,
    )
    assert r.returncode == 2 and "unknown options --data.batchsize" in r.stderr
    assert "did you mean --data.batch_size" in r.stderr and "--trainer.max_epochs" in r.stderr
    r = cli("--model", "vdgns", *base, "--trainer.max_epochs", "0", "--print_config", cwd=tmp_path)
    assert r.returncode == 0 and "max_epochs: 0" in r.stdout
    r = cli("--model", "vdgns", *base, "--data.batch_size", "abc", cwd=tmp_path)
    assert r.returncode == 2 and 'Parser key "data.batch_size"' in r.stderr and "int" in r.stderr
    r = cli("--model", "gns2", *base, cwd=tmp_path)
    assert (
        r.returncode == 2
        and "--model 'gns2' is not known: choose one of vdgns, baseline" in r.stderr
    )
    r = cli("--model", "vdgns", *base, "--resume", "0123456789abcdef", cwd=tmp_path)
    assert r.returncode == 2 and "there is no MLflow run '0123456789abcdef'" in r.stderr
    for res in (r,):
        assert "Traceback" not in res.stderr


def _tiny_fit_args(tiny_data, tmp_path, uri: str) -> list[str]:
    """``vdgns.fit`` arguments of a run of two tiny training batches, no evaluation."""
    return [
        *("--preset", "tiny", "--data.root", str(tiny_data), "--mlflow.tracking_uri", uri),
        *("--checkpoint_dir", str(tmp_path / "ck"), "--evaluate", "false"),
        *("--trainer.limit_train_batches", "2", "--trainer.limit_val_batches", "1"),
        *("--trainer.enable_progress_bar", "false"),
    ]


def test_resume_a_run_of_the_other_model(tiny_data, tmp_path, monkeypatch):
    from vdgns import fit

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    common = [*_tiny_fit_args(tiny_data, tmp_path, uri), "--trainer.max_epochs", "1"]
    run_id = fit.main(["--model", "baseline", *common])
    with pytest.raises(
        fit.UsageError, match=f"run {run_id} is a baseline run; resume it with --model baseline"
    ):
        fit.main(["--model", "vdgns", *common, "--resume", run_id])
    # a run resumes only on the data set it started on (its recorded, verified dataset_hash)
    import mlflow

    mlflow.MlflowClient(uri).set_tag(run_id, "dataset_hash", "0123456789abcdef")
    with pytest.raises(
        fit.UsageError, match=f"run {run_id} trained on data set 0123456789abcdef, but .* is "
    ):
        fit.main(["--model", "baseline", *common, "--resume", run_id])


def test_a_resumed_run_shows_running_while_it_trains(tiny_data, tmp_path, monkeypatch):
    """A run stopped by an error (FAILED) and resumed is RUNNING in MLflow while it trains, and
    FINISHED when it ends."""
    import lightning as L
    import mlflow

    from vdgns import fit

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    common = ["--model", "baseline", *_tiny_fit_args(tiny_data, tmp_path, uri)]
    run_id = fit.main([*common, "--trainer.max_epochs", "1"])
    client = mlflow.MlflowClient(uri)
    client.set_terminated(run_id, "FAILED")
    seen = []
    original = L.Trainer.fit

    def fit_and_look(self, *args, **kwargs):
        seen.append(client.get_run(run_id).info.status)
        return original(self, *args, **kwargs)

    monkeypatch.setattr(L.Trainer, "fit", fit_and_look)
    assert fit.main([*common, "--trainer.max_epochs", "2", "--resume", run_id]) == run_id
    assert seen == ["RUNNING"]
    assert client.get_run(run_id).info.status == "FINISHED"


def test_a_forked_run_continues_in_a_new_run_and_leaves_its_source(
    tiny_data, tmp_path, monkeypatch
):
    """``--fork RUN`` trains on from the run's last checkpoint (its step count, weights and
    optimiser) in a new MLflow run tagged ``forked_from``; the source run's metrics, model,
    artifacts and checkpoints stay as they were. With ``--resume`` too it stops."""
    import hashlib

    import mlflow

    from vdgns import fit

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    common = [
        *("--model", "baseline", *_tiny_fit_args(tiny_data, tmp_path, uri)),
        *("--trainer.log_every_n_steps", "1"),
    ]
    source = fit.main([*common, "--trainer.max_epochs", "1"])
    client = mlflow.MlflowClient(uri)

    def state(run_id):
        steps = [m.step for m in client.get_metric_history(run_id, "train/loss")]
        files = sorted((tmp_path / "ck").glob(f"*/{run_id}/*.ckpt"))
        digests = {f.name: hashlib.sha256(f.read_bytes()).hexdigest() for f in files}
        artifacts = sorted(a.path for a in client.list_artifacts(run_id))
        return steps, digests, artifacts

    before = state(source)
    assert before[1] and before[0]
    with pytest.raises(fit.UsageError, match="--resume and --fork both given"):
        fit.main([*common, "--trainer.max_epochs", "2", "--resume", source, "--fork", source])
    fork = fit.main([*common, "--trainer.max_epochs", "2", "--fork", source])
    assert fork != source
    assert state(source) == before
    run = client.get_run(fork)
    assert run.data.tags["forked_from"] == source and run.info.status == "FINISHED"
    steps, digests, artifacts = state(fork)
    assert steps and min(steps) > max(before[0])  # the step count goes on from the source's
    assert "last.ckpt" in digests and "config.yaml" in artifacts
    with pytest.raises(fit.UsageError, match=f"run {source} is a baseline run; fork it with"):
        fit.main([*common[2:], "--model", "vdgns", "--fork", source])


def test_a_fork_may_hold_the_video_encoder(tiny_data, tmp_path, monkeypatch):
    """``--model.encoder_steps`` schedules training, so a fork may set it where its source had
    none: from that step on the video encoder (and the material head) keep their weights while
    the GNS trains on. A resumed run keeps its options: there it stops."""
    import torch

    from vdgns import fit

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    common = ["--model", "vdgns", *_tiny_fit_args(tiny_data, tmp_path, uri)]
    source = fit.main([*common, "--trainer.max_epochs", "1"])
    (src_ckpt,) = (tmp_path / "ck").glob(f"*/{source}/last.ckpt")
    before = torch.load(src_ckpt, map_location="cpu", weights_only=False)
    held = ["--model.encoder_steps", str(before["global_step"])]
    with pytest.raises(fit.UsageError, match=r"--model.encoder_steps \d+ \(the run's: None\)"):
        fit.main([*common, *held, "--trainer.max_epochs", "2", "--resume", source])
    fork = fit.main([*common, *held, "--trainer.max_epochs", "2", "--fork", source])
    (fork_ckpt,) = (tmp_path / "ck").glob(f"*/{fork}/last.ckpt")
    after = torch.load(fork_ckpt, map_location="cpu", weights_only=False)
    assert after["global_step"] > before["global_step"]
    old, new = before["state_dict"], after["state_dict"]
    frozen = [k for k in old if k.startswith(("video_encoder.", "material_head."))]
    trained = [k for k in old if k.startswith("gns.")]
    assert frozen and trained
    assert all(torch.equal(old[k], new[k]) for k in frozen)
    assert any(not torch.equal(old[k], new[k]) for k in trained)
    with pytest.raises(ValueError, match="model.encoder_steps=-1"):
        fit.main([*common, "--model.encoder_steps", "-1", "--trainer.max_epochs", "1"])


def test_a_held_encoder_keeps_the_weight_average(tiny_data, tmp_path, monkeypatch):
    """With ``--ema_decay``, ``model.encoder_hold: average`` (the default) holds the encoder at
    its weight average at the hold step: the weights validation saw, which the average then
    keeps. ``trained`` holds the weights training had reached. Another value stops."""
    import torch

    from vdgns import fit

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    common = ["--model", "vdgns", *_tiny_fit_args(tiny_data, tmp_path, uri), "--ema_decay", "0.9"]
    source = fit.main([*common, "--trainer.max_epochs", "1"])
    (src_ckpt,) = (tmp_path / "ck").glob(f"*/{source}/last.ckpt")
    before = torch.load(src_ckpt, map_location="cpu", weights_only=False)
    average, trained = before["state_dict"], before["current_model_state"]
    frozen = [k for k in average if k.startswith(("video_encoder.", "material_head."))]
    assert frozen and any(not torch.equal(average[k], trained[k]) for k in frozen)
    held = ["--model.encoder_steps", str(before["global_step"]), "--trainer.max_epochs", "2"]

    def fork(*extra: str) -> dict:
        run = fit.main([*common, *held, *extra, "--fork", source])
        (ckpt,) = (tmp_path / "ck").glob(f"*/{run}/last.ckpt")
        after = torch.load(ckpt, map_location="cpu", weights_only=False)
        assert after["global_step"] > before["global_step"]
        return after

    after = fork()
    for state in (after["state_dict"], after["current_model_state"]):
        assert all(torch.equal(average[k], state[k]) for k in frozen)
    after = fork("--model.encoder_hold", "trained")
    assert all(torch.equal(trained[k], after["current_model_state"][k]) for k in frozen)
    with pytest.raises(ValueError, match="model.encoder_hold='latest'"):
        fit.main([*common, "--model.encoder_hold", "latest", "--trainer.max_epochs", "1"])


def test_resume_with_other_model_options(tiny_data, tmp_path, monkeypatch):
    """A run resumes only as the model it was trained as: another model option (given, or a
    default changed since) stops with the run's value to pass; a checkpoint that lacks an option
    added since counts as trained with the option's old value (``OPTIONS_BEFORE``)."""
    import torch

    from vdgns import fit
    from vdgns.models.simulator import OPTIONS_BEFORE

    monkeypatch.chdir(tmp_path)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    common = [*_tiny_fit_args(tiny_data, tmp_path, uri), "--trainer.max_epochs", "1"]
    run_id = fit.main(["--model", "vdgns", *common, "--model.material_supervision", "0.5"])
    with pytest.raises(
        fit.UsageError,
        match=rf"run {run_id} was trained with other model options .*"
        r"--model.material_supervision 0.0 \(the run's: 0.5\)",
    ):
        fit.main(
            ["--model", "vdgns", *common, "--model.material_supervision", "0", "--resume", run_id]
        )
    # a checkpoint made before the option existed: trained without the term
    old_id = fit.main(["--model", "vdgns", *common, "--model.material_supervision", "0"])
    (ckpt,) = (tmp_path / "ck").glob(f"*/{old_id}/last.ckpt")
    saved = torch.load(ckpt, map_location="cpu", weights_only=False)
    del saved["hyper_parameters"]["material_supervision"]
    torch.save(saved, ckpt)
    assert OPTIONS_BEFORE["material_supervision"] == 0.0
    with pytest.raises(fit.UsageError, match=r"material_supervision 0.5 \(the run's: 0.0\)"):
        fit.main(
            ["--model", "vdgns", *common, "--model.material_supervision", "0.5", "--resume", old_id]
        )
    resumed = fit.main(
        [
            *("--model", "vdgns", *common, "--model.material_supervision", "0"),
            *("--trainer.max_epochs", "2", "--resume", old_id),
        ]
    )
    assert resumed == old_id
