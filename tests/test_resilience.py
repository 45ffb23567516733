"""Nothing lost: SIGKILL in the middle of training and resume, atomic checkpoints, a real MLflow
tracking server, an unreachable one, and DDP on two CPU processes."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
import torch

from tests.conftest import REPO
from vdgns.tracking import TrackingError, check_reachable
from vdgns.tracking.checkpoint import AtomicCheckpointIO


def fit_cmd(tiny_data: Path, tmp_path: Path, uri: str, *extra: str) -> list[str]:
    return [
        sys.executable,
        "-m",
        "vdgns.fit",
        "--model",
        "baseline",
        "--preset",
        "tiny",
        "--data.root",
        str(tiny_data),
        "--mlflow.tracking_uri",
        uri,
        "--checkpoint_dir",
        str(tmp_path / "checkpoints"),
        "--trainer.enable_progress_bar",
        "false",
        "--evaluate",
        "false",
        *extra,
    ]


def run_fit(cmd: list[str], cwd: Path, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.run(cmd, cwd=cwd, capture_output=True, text=True, timeout=timeout, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return proc


@pytest.mark.slow
def test_sigkill_and_resume_same_run(tiny_data, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = [
        "--trainer.max_epochs",
        "3",
        "--trainer.limit_train_batches",
        "12",
        "--trainer.limit_val_batches",
        "2",
        "--trainer.log_every_n_steps",
        "1",
        "--checkpoint_every_n_steps",
        "4",
    ]
    cmd = fit_cmd(tiny_data, tmp_path, uri, *args)
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    log = open(tmp_path / "first.log", "w")
    proc = subprocess.Popen(cmd, cwd=tmp_path, stdout=log, stderr=subprocess.STDOUT, env=env)
    ckpts = tmp_path / "checkpoints"
    deadline = time.time() + 240
    killed_at = None
    while time.time() < deadline and proc.poll() is None:
        last = list(ckpts.glob("*/*/last.ckpt"))
        if last:
            step = torch.load(last[0], map_location="cpu", weights_only=False)["global_step"]
            if step >= 16:  # in the middle of the second epoch
                os.kill(proc.pid, signal.SIGKILL)
                killed_at = step
                break
        time.sleep(0.2)
    proc.wait()
    assert killed_at is not None, (
        "training ended before it could be killed: " + (tmp_path / "first.log").read_text()[-2000:]
    )
    client = mlflow.MlflowClient(tracking_uri=uri)
    (run,) = client.search_runs([client.get_experiment_by_name("vdgns").experiment_id])
    assert run.info.status == "RUNNING"  # killed: never finalised
    before = {m.step for m in client.get_metric_history(run.info.run_id, "train/loss")}
    # a checkpoint at global_step n follows batches 0 .. n-1, whose losses are logged at steps
    # 0 .. n-1; Lightning logs a batch's metrics after its on_train_batch_end hooks, where the
    # checkpoint is written, so a kill in between loses that one point (step n - 1), no other
    assert before and max(before) >= killed_at - 2

    out = run_fit(cmd + ["--resume", "last"], tmp_path)
    runs = client.search_runs([run.info.experiment_id])
    assert len(runs) == 1 and runs[0].info.run_id == run.info.run_id  # the same MLflow run
    assert runs[0].info.status == "FINISHED"
    history = client.get_metric_history(run.info.run_id, "train/loss")
    steps = [m.step for m in history]
    assert len(steps) == len(set(steps)), "metric points duplicated by the resume"
    missing = set(range(min(steps), 36)) - set(steps)  # 3 epochs x 12 steps
    assert missing <= {killed_at - 1}, f"metric points lost: {sorted(missing)}"
    ckpt = torch.load(next(ckpts.glob("*/*/last.ckpt")), map_location="cpu", weights_only=False)
    assert ckpt["global_step"] == 36  # the step count continued
    assert run.info.run_id in out.stdout


def test_checkpoint_write_is_atomic(tmp_path):
    path = tmp_path / "last.ckpt"
    io = AtomicCheckpointIO()
    io.save_checkpoint({"global_step": 1, "w": torch.zeros(3)}, path)
    # a writer killed while saving a big checkpoint over it
    script = (
        "import torch, sys; from vdgns.tracking.checkpoint import AtomicCheckpointIO;"
        f"AtomicCheckpointIO().save_checkpoint({{'global_step': 2, 'w': torch.zeros(100_000_000)}}, r'{path}')"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    proc = subprocess.Popen([sys.executable, "-c", script], env=env)
    partial = path.with_name(path.name + ".partial")
    deadline = time.time() + 60
    while time.time() < deadline and not (partial.exists() and partial.stat().st_size > 1e6):
        time.sleep(0.01)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    assert torch.load(path, weights_only=False)["global_step"] == 1  # the old one is intact


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture
def mlflow_server(tmp_path):
    port = free_port()
    cmd = [
        sys.executable,
        "-m",
        "mlflow",
        "server",
        "--host",
        "127.0.0.1",
        "--port",
        str(port),
        "--backend-store-uri",
        f"sqlite:///{tmp_path}/server.db",
        "--artifacts-destination",
        str(tmp_path / "artifacts"),
        "--workers",
        "1",
    ]
    proc = subprocess.Popen(
        cmd,
        cwd=tmp_path,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    uri = f"http://127.0.0.1:{port}"
    deadline = time.time() + 90
    while time.time() < deadline:
        try:
            check_reachable(uri, timeout=1)
            break
        except TrackingError:
            time.sleep(0.5)
    else:
        os.killpg(proc.pid, signal.SIGTERM)
        pytest.fail("mlflow server did not start")
    yield uri
    os.killpg(proc.pid, signal.SIGTERM)
    try:
        proc.wait(timeout=5)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
        proc.wait()


@pytest.mark.slow
def test_training_against_a_tracking_server(tiny_data, tmp_path, mlflow_server):
    args = [
        "--trainer.max_epochs",
        "1",
        "--trainer.limit_train_batches",
        "4",
        "--trainer.limit_val_batches",
        "2",
        "--trainer.log_every_n_steps",
        "1",
    ]
    env_cmd = fit_cmd(tiny_data, tmp_path, mlflow_server, *args)
    run_fit(env_cmd, tmp_path)
    mlflow.set_tracking_uri(mlflow_server)
    runs = mlflow.search_runs(experiment_names=["vdgns"])
    assert len(runs) == 1 and runs.iloc[0]["tags.model"] == "baseline"
    run_id = runs.iloc[0]["run_id"]
    client = mlflow.MlflowClient(tracking_uri=mlflow_server)
    arts = {a.path for a in client.list_artifacts(run_id)}
    assert {"config.yaml", "metadata.json", "checkpoints"} <= arts  # artifacts through the server
    assert (tmp_path / "artifacts").exists()


def test_unreachable_tracking_uri_fails_fast(tiny_data, tmp_path):
    port = free_port()
    t0 = time.time()
    env = {**os.environ, "PYTHONPATH": str(REPO), "MLFLOW_TRACKING_URI": f"http://127.0.0.1:{port}"}
    cmd = fit_cmd(tiny_data, tmp_path, "", "--trainer.max_epochs", "1")
    cmd.remove("--mlflow.tracking_uri")
    cmd.remove("")
    proc = subprocess.run(cmd, cwd=tmp_path, capture_output=True, text=True, timeout=120, env=env)
    assert proc.returncode == 2
    assert f"http://127.0.0.1:{port} does not answer" in proc.stderr
    assert "make mlflow-server" in proc.stderr and "Traceback" not in proc.stderr
    assert time.time() - t0 < 60  # start-up cost only, no retry loop


@pytest.mark.slow
def test_ddp_two_cpu_processes(tiny_data, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = [
        "--trainer.strategy",
        "ddp",
        "--trainer.devices",
        "2",
        "--trainer.accelerator",
        "cpu",
        "--trainer.max_epochs",
        "1",
        "--trainer.limit_train_batches",
        "4",
        "--trainer.limit_val_batches",
        "2",
        "--trainer.log_every_n_steps",
        "1",
    ]
    out = run_fit(fit_cmd(tiny_data, tmp_path, uri, *args), tmp_path, timeout=400)
    client = mlflow.MlflowClient(tracking_uri=uri)
    runs = client.search_runs([client.get_experiment_by_name("vdgns").experiment_id])
    assert len(runs) == 1, "ranks other than zero must not create runs"
    run = runs[0]
    assert run.info.status == "FINISHED"
    steps = [m.step for m in client.get_metric_history(run.info.run_id, "train/loss")]
    assert steps == sorted(set(steps)) and len(steps) == 4  # logged once (rank zero), 4 steps
    assert {"config.yaml", "metadata.json"} <= {
        a.path for a in client.list_artifacts(run.info.run_id)
    }
    assert out.stdout.count("MLflow run") == 1


@pytest.mark.slow
def test_ddp_with_the_video_encoder_held_part_way(tiny_data, tmp_path):
    """From ``model.encoder_steps`` on the encoder gets no gradients; DDP runs on all the same
    (it is told to look for parameters without gradients), with the command unchanged."""
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    cmd = fit_cmd(tiny_data, tmp_path, uri, "--model.encoder_steps", "2")
    cmd[cmd.index("--model") + 1] = "vdgns"
    cmd += [
        *("--trainer.strategy", "ddp", "--trainer.devices", "2", "--trainer.accelerator", "cpu"),
        *("--trainer.max_epochs", "1", "--trainer.limit_train_batches", "4"),
        *("--trainer.limit_val_batches", "2", "--trainer.log_every_n_steps", "1"),
    ]
    run_fit(cmd, tmp_path, timeout=400)
    client = mlflow.MlflowClient(tracking_uri=uri)
    (run,) = client.search_runs([client.get_experiment_by_name("vdgns").experiment_id])
    assert run.info.status == "FINISHED"
    assert [m.step for m in client.get_metric_history(run.info.run_id, "train/loss")] == [
        0,
        1,
        2,
        3,
    ]
