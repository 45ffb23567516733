"""The MLflow store plumbing: several runs starting at once on a fresh SQLite store."""

from __future__ import annotations

import multiprocessing as mp
from pathlib import Path

import mlflow
import pytest

from vdgns.tracking import prepare_store


def _start_run(uri: str, barrier, k: int, queue) -> None:
    try:
        barrier.wait(timeout=60)
        prepare_store(uri)
        client = mlflow.MlflowClient(tracking_uri=uri)
        exp = client.get_experiment_by_name(f"e{k}")
        exp_id = exp.experiment_id if exp else client.create_experiment(f"e{k}")
        run = client.create_run(exp_id)
        client.log_metric(run.info.run_id, "m", float(k))
        queue.put((k, "ok"))
    except Exception as e:  # reported to the test
        queue.put((k, f"{type(e).__name__}: {e}"))


def test_concurrent_starts_on_a_fresh_sqlite_store(tmp_path: Path) -> None:
    """Without the lock, the second process's schema migration fails with `duplicate column`."""
    uri = f"sqlite:///{tmp_path / 'sub' / 'mlflow.db'}"
    ctx = mp.get_context("spawn")
    n = 3
    barrier, queue = ctx.Barrier(n), ctx.Queue()
    procs = [ctx.Process(target=_start_run, args=(uri, barrier, k, queue)) for k in range(n)]
    for p in procs:
        p.start()
    results = dict(queue.get(timeout=180) for _ in procs)
    for p in procs:
        p.join(timeout=60)
    assert results == {k: "ok" for k in range(n)}, results
    client = mlflow.MlflowClient(tracking_uri=uri)
    runs = [
        r
        for k in range(n)
        for r in client.search_runs([client.get_experiment_by_name(f"e{k}").experiment_id])
    ]
    assert sorted(r.data.metrics["m"] for r in runs) == [0.0, 1.0, 2.0]


def test_prepare_store_names_an_unreachable_server() -> None:
    from vdgns.tracking import TrackingError

    with pytest.raises(TrackingError, match="does not answer"):
        prepare_store("http://127.0.0.1:9")


def test_modules_of_the_flat_layout_still_import_and_unpickle():
    """Models pickled by MLflow and run configs made before the layout by role name the old
    modules (``vdgns.features.Stats``, ``class_path: vdgns.callbacks.Rollout``): they resolve to
    the moved modules themselves."""
    import importlib
    import pickle

    from vdgns import MOVED
    from vdgns.data.features import NoiseConfig

    for old, new in MOVED.items():
        assert importlib.import_module(old) is importlib.import_module(new), old
    text = pickle.dumps(NoiseConfig(edge_std=0.1), protocol=0)
    old_text = text.replace(b"vdgns.data.features", b"vdgns.features")
    assert old_text != text
    assert pickle.loads(old_text) == NoiseConfig(edge_std=0.1)


def test_a_run_without_its_logged_model_loads_its_best_checkpoint(
    tiny_data, tmp_path: Path, monkeypatch
) -> None:
    """``load_model`` falls back to the best checkpoint artifact when the logged model is gone,
    and says what to pass when the checkpoints are gone too."""
    import shutil
    from urllib.parse import urlparse

    import torch

    from tests.conftest import fit_run
    from vdgns.errors import UsageError
    from vdgns.tracking import checkpoint_artifacts, download_checkpoint, load_model

    monkeypatch.chdir(tmp_path)
    run_id = fit_run("baseline", tiny_data, tmp_path, evaluate=False)
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    names = checkpoint_artifacts(uri, run_id)
    assert names and all(n.endswith(".ckpt") for n in names) and names == sorted(names)
    best = next(n for n in names if n.startswith("best"))
    expected = torch.load(download_checkpoint(uri, run_id, best), weights_only=False)["state_dict"]

    logged = list((tmp_path / "mlruns").rglob("MLmodel"))  # MLflow 3 keeps it beside the run
    assert len(logged) == 1
    shutil.rmtree(logged[0].parent)
    mlflow.set_tracking_uri(uri)
    with pytest.raises((mlflow.exceptions.MlflowException, OSError)):
        mlflow.pytorch.load_model(f"runs:/{run_id}/model")
    model = load_model(uri, run_id)
    state = model.state_dict()
    assert state.keys() == expected.keys()
    assert all(torch.equal(state[k], expected[k]) for k in state)

    run = mlflow.MlflowClient(tracking_uri=uri).get_run(run_id)
    artifacts = Path(urlparse(run.info.artifact_uri).path)
    shutil.rmtree(artifacts / "checkpoints")
    assert checkpoint_artifacts(uri, run_id) == []
    with pytest.raises(UsageError, match="--checkpoint PATH"):
        load_model(uri, run_id)
