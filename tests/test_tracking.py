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
