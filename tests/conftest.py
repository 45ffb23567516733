"""Shared fixtures: the real `tiny` data set, made once per test session by the real generator."""

from __future__ import annotations

import json
import os
from pathlib import Path

import pytest

os.environ.setdefault("TI_LOG_LEVEL", "warn")
os.environ.setdefault("GIT_PYTHON_REFRESH", "quiet")

from data_gen.config import apply_overrides, load_preset  # noqa: E402
from data_gen.generate import generate  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
#: The configuration files the tests pass to the commands.
CONF = Path(__file__).resolve().parent / "conf"


def tiny_config(out: Path, *overrides: str) -> dict:
    return apply_overrides(load_preset("tiny"), [f"out={out}", "jobs=1", *overrides])


@pytest.fixture(scope="session")
def tiny_data(tmp_path_factory) -> Path:
    """``data/tiny`` made by the generator in a temporary folder (a few seconds)."""
    out = tmp_path_factory.mktemp("data") / "tiny"
    generate(tiny_config(out), progress=False)
    return out


#: Known one-step MSE (raw units) logged when a run has no evaluation of its own.
FAKE_MSE = {
    "vdgns": {"water": 12e-8, "snow": 5e-8, "sand": 6e-8, "elastic": 6e-8},
    "baseline": {"water": 8e-8, "snow": 4e-8, "sand": 5e-8, "elastic": 5e-8},
}


#: The evaluation callbacks that make the JSON ``vdgns.compare`` reads, sized for a second.
EVALUATION = CONF / "evaluation.yaml"


def fit_run(model: str, data: Path, root: Path, *extra: str, evaluate: bool = True) -> str:
    """A real, very short ``vdgns.fit`` run into ``sqlite:///<root>/mlflow.db``; its id.

    With ``evaluate`` the real evaluation callbacks (:data:`EVALUATION`) run at the end.
    """
    from vdgns import fit

    return fit.main(
        [
            "--model", model,
            "--preset", "tiny",
            *(["--config", str(EVALUATION)] if evaluate else ["--evaluate", "false"]),
            "--data.root", str(data),
            "--mlflow.tracking_uri", f"sqlite:///{root}/mlflow.db",
            "--checkpoint_dir", str(root / "checkpoints"),
            "--trainer.max_epochs", "1",
            "--trainer.limit_train_batches", "2",
            "--trainer.limit_val_batches", "1",
            "--trainer.limit_test_batches", "1",
            "--trainer.log_every_n_steps", "1",
            "--trainer.enable_progress_bar", "false",
            "--trainer.enable_model_summary", "false",
            *extra,
        ]
    )  # fmt: skip


def ensure_evaluation(uri: str, run_id: str, model: str, scale: float = 1.0) -> None:
    """Log ``evaluation/one_step.json`` + ``rollout.json`` (the callbacks' format) if absent."""
    import mlflow
    import numpy as np

    from vdgns import compare

    client = mlflow.MlflowClient(tracking_uri=uri)
    have = {a.path for a in client.list_artifacts(run_id, "evaluation")}
    if compare.ONE_STEP not in have:
        one = {"model": model}
        for m, v in FAKE_MSE[model].items():
            one[m] = {"mean": v * scale, "std": v / 2, "ci95": v / 10, "count": 20}
            if model == "vdgns":
                one[m]["encoding_variance"] = 0.1
        client.log_text(run_id, json.dumps(one), compare.ONE_STEP)
    if compare.ROLLOUT not in have:
        time = (1.0 + 0.01 * np.arange(1, 31)).tolist()
        curve = np.linspace(0.0, 0.3 if model == "vdgns" else 0.2, 30)
        mats = {
            m: {"mean": (curve * (k + 1)).tolist(), "std": (0.1 * curve).tolist(),
                "ci95": (0.05 * curve).tolist(), "count": 2, "n_diverged": 0}
            for k, m in enumerate(FAKE_MSE[model])
        }  # fmt: skip
        client.log_text(
            run_id, json.dumps({"model": model, "time": time, "materials": mats}), compare.ROLLOUT
        )


def make_tiny_runs(tiny_data: Path, tmp_path_factory) -> dict:
    """The session's MLflow store of tiny runs, made on first use (its index is on disk).

    Experiment ``vdgns``: an old baseline run (no evaluation; known JSON with twice the MSE),
    then a VDGNS and a baseline run evaluated by the real callbacks. Experiment ``bare``: a
    baseline run without evaluation. Returns ``{"uri", "root", "vdgns", "baseline", "old",
    "bare"}``.
    """
    root = tmp_path_factory.getbasetemp() / "tiny_runs"
    index = root / "runs.json"
    if index.exists():
        return json.loads(index.read_text())
    root.mkdir(exist_ok=True)
    uri = f"sqlite:///{root}/mlflow.db"
    with pytest.MonkeyPatch.context() as mp:
        mp.chdir(root)  # the experiments' artifact folders go to root/mlruns, not the repository
        old = fit_run("baseline", tiny_data, root, evaluate=False)
        vdgns = fit_run("vdgns", tiny_data, root)
        baseline = fit_run("baseline", tiny_data, root)
        bare = fit_run("baseline", tiny_data, root, "--mlflow.experiment", "bare", evaluate=False)
    ensure_evaluation(uri, old, "baseline", scale=2.0)
    ensure_evaluation(uri, vdgns, "vdgns")  # no-ops when the evaluation callbacks logged them
    ensure_evaluation(uri, baseline, "baseline")
    runs = {"uri": uri, "root": str(root), "vdgns": vdgns, "baseline": baseline, "old": old,
            "bare": bare}  # fmt: skip
    index.write_text(json.dumps(runs))
    return runs


@pytest.fixture(scope="session")
def tiny_runs(tiny_data, tmp_path_factory) -> dict:
    """Real tiny ``vdgns.fit`` runs in one MLflow store, see :func:`make_tiny_runs`."""
    return make_tiny_runs(tiny_data, tmp_path_factory)


@pytest.fixture(scope="module")
def dm(tiny_data):
    """The tiny data set's ``VideoStateDataModule`` (batches of 8), set up for fitting."""
    from vdgns.data.datamodule import VideoStateDataModule

    dm = VideoStateDataModule(root=str(tiny_data), batch_size=8)
    dm.setup("fit")
    return dm


def batches(dm, loader, n):
    """The first ``n`` batches ``loader`` gives."""
    out = []
    for i, raw in enumerate(loader):
        if i == n:
            break
        out.append(raw)
    return out


def trained_briefly(cls, dm, steps: int = 8):
    """A ``cls`` (VDGNS or Baseline) trained ``steps`` steps on ``dm`` by a real Trainer, no
    logger, no checkpoints, seeded."""
    import lightning as L

    L.seed_everything(0)
    model = cls(lr=1e-3)
    bare_trainer(steps).fit(model, datamodule=dm)
    return model


def bare_trainer(max_steps: int, **kwargs):
    """A Trainer that only trains: no logger, checkpoints, validation or progress output."""
    import lightning as L

    return L.Trainer(
        max_steps=max_steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        **kwargs,
    )
