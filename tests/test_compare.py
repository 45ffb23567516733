"""``python -m vdgns.compare`` on two real tiny runs (VDGNS + baseline) in a real MLflow store.

:func:`tiny_runs` - real ``vdgns.fit`` runs with the real evaluation callbacks, made once per
test session - is shared with the simulate and notebook tests. A run without evaluation JSON
gets a small, known one in the callbacks' format (:func:`ensure_evaluation`).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import mlflow
import numpy as np
import pytest

from vdgns import compare, fit
from vdgns.tracking import TrackingError

#: Known one-step MSE (raw units) logged when a run has no evaluation of its own.
FAKE_MSE = {
    "vdgns": {"water": 12e-8, "snow": 5e-8, "sand": 6e-8, "elastic": 6e-8},
    "baseline": {"water": 8e-8, "snow": 4e-8, "sand": 5e-8, "elastic": 5e-8},
}


#: The evaluation callbacks that make the JSON ``vdgns.compare`` reads, sized for a second.
EVALUATION = """
trainer:
  callbacks:
    - class_path: vdgns.callbacks.OneStepMSE
      init_args: {state_stride: 60}
    - class_path: vdgns.callbacks.Rollout
      init_args: {steps: 4, max_trajectories: 4, n_animations: 1, gif_stride: 2}
    - class_path: vdgns.callbacks.Figure1
"""


def fit_run(model: str, data: Path, root: Path, *extra: str, evaluate: bool = True) -> str:
    """A real, very short ``vdgns.fit`` run into ``sqlite:///<root>/mlflow.db``; its id.

    With ``evaluate`` the real evaluation callbacks (:data:`EVALUATION`) run at the end.
    """
    config = root / "evaluation.yaml"
    config.write_text(EVALUATION)
    return fit.main(
        [
            "--model", model,
            "--preset", "tiny",
            *(["--config", str(config)] if evaluate else ["--evaluate", "false"]),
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


def read_one_step(uri: str, run_id: str) -> dict:
    client = mlflow.MlflowClient(tracking_uri=uri)
    return json.loads(Path(client.download_artifacts(run_id, compare.ONE_STEP)).read_text())


def tiny_runs(tiny_data: Path, tmp_path_factory) -> dict:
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


@pytest.fixture(scope="module")
def store(tiny_data, tmp_path_factory) -> dict:
    return tiny_runs(tiny_data, tmp_path_factory)


def check_comparison(uri: str, run_id: str, vdgns: str, baseline: str) -> None:
    client = mlflow.MlflowClient(tracking_uri=uri)
    run = client.get_run(run_id)
    tags = run.data.tags
    assert run.info.status == "FINISHED"
    assert tags["kind"] == "comparison" and "model" not in tags
    assert tags["vdgns_run"] == vdgns and tags["baseline_run"] == baseline
    assert tags["dataset_hash"] == client.get_run(vdgns).data.tags["dataset_hash"]
    assert tags["dataset_mismatch"] == "false"
    arts = {a.path for a in client.list_artifacts(run_id, "comparison")}
    assert {
        "comparison/table1.md",
        "comparison/table1.csv",
        "comparison/comparison.json",
        "comparison/rollout_error.png",
    } <= arts
    v, b = read_one_step(uri, vdgns), read_one_step(uri, baseline)
    metrics = run.data.metrics
    materials = [m for m in v if isinstance(v[m], dict) and m in b]
    assert materials
    for m in materials:
        expected = v[m]["mean"] / b[m]["mean"]
        assert math.isclose(metrics[f"compare/ratio/{m}"], expected, rel_tol=1e-9), m
        assert math.isclose(metrics[f"compare/vdgns/{m}"], v[m]["mean"], rel_tol=1e-9)
    csv_text = Path(client.download_artifacts(run_id, "comparison/table1.csv")).read_text()
    rows = [line.split(",") for line in csv_text.strip().splitlines()]
    assert rows[0][:2] == ["material", "vdgns"] and len(rows) == len(materials) + 1
    assert {r[0] for r in rows[1:]} == set(materials)
    md = Path(client.download_artifacts(run_id, "comparison/table1.md")).read_text()
    assert "[x1e-08]" in md and "Ratio VDGNS / Baseline" in md


def test_compare_latest_runs(store, capsys):
    new = compare.main(["--tracking-uri", store["uri"]])
    out = capsys.readouterr().out
    # the latest finished runs, not the older baseline run
    check_comparison(store["uri"], new, store["vdgns"], store["baseline"])
    assert new in out and "mlflow ui --backend-store-uri" in out
    assert "One-step MSE [x1e-08] VDGNS" in out
    v, b = (
        read_one_step(store["uri"], store["vdgns"]),
        read_one_step(store["uri"], store["baseline"]),
    )
    # the printed table is in the paper's units (x 1e-8)
    assert f"{v['water']['mean'] / 1e-8:.4g}" in out and f"{b['water']['mean'] / 1e-8:.4g}" in out
    # a comparison run is not a training run: the next default compare still finds the models
    again = compare.compare(store["uri"], log=False)
    assert again.vdgns.run_id == store["vdgns"] and again.baseline.run_id == store["baseline"]


def test_compare_explicit_runs(store, capsys):
    new = compare.main(
        ["--tracking-uri", store["uri"], "--vdgns", store["vdgns"], "--baseline", store["old"]]
    )
    check_comparison(store["uri"], new, store["vdgns"], store["old"])
    assert store["old"] in capsys.readouterr().out


def test_compare_warns_on_other_dataset(store, capsys):
    client = mlflow.MlflowClient(tracking_uri=store["uri"])
    client.set_tag(store["old"], "dataset_hash", "0123456789abcdef")
    try:
        cmp = compare.compare(store["uri"], vdgns_run=store["vdgns"], baseline_run=store["old"])
    finally:
        real = client.get_run(store["vdgns"]).data.tags["dataset_hash"]
        client.set_tag(store["old"], "dataset_hash", real)
    err = capsys.readouterr().err
    assert "WARNING" in err and "DIFFERENT data sets" in err and "0123456789abcdef" in err
    tags = client.get_run(cmp.run_id).data.tags
    assert tags["dataset_mismatch"] == "true" and tags["dataset_hash"].startswith("mismatch:")


def test_compare_errors(store, capsys):
    uri = store["uri"]
    with pytest.raises(TrackingError, match="there is no MLflow run 'nope'"):
        compare.compare(uri, vdgns_run="nope", log=False)
    with pytest.raises(TrackingError, match="is a baseline run, but --vdgns needs a vdgns run"):
        compare.compare(uri, vdgns_run=store["baseline"], log=False)
    with pytest.raises(TrackingError, match="no FINISHED vdgns run in experiment 'bare'"):
        compare.compare(uri, experiment="bare", log=False)
    with pytest.raises(TrackingError, match="no FINISHED vdgns run in experiment 'elsewhere'"):
        compare.compare(uri, experiment="elsewhere", log=False)
    bare = store["bare"]
    with pytest.raises(
        compare.MissingEvaluation,
        match=rf"run {bare} has no evaluation/one_step.json.*python -m vdgns.evaluate --run-id {bare}",
    ):
        compare.compare(uri, vdgns_run=store["vdgns"], baseline_run=bare, log=False)
    # through the command line: one line on stderr, exit status 2
    capsys.readouterr()
    with pytest.raises(SystemExit) as e:
        compare.cli_main(["--tracking-uri", uri, "--vdgns", "nope"])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert err.startswith("error: there is no MLflow run 'nope'") and err.count("\n") == 1


def test_compare_without_rollout_curves(store, capsys):
    """A run whose rollout evaluation is missing still gets Table 1, without the figure."""
    client = mlflow.MlflowClient(tracking_uri=store["uri"])
    exp = client.create_experiment("partial", artifact_location=f"{store['root']}/partial")
    run = client.create_run(exp, tags={"model": "baseline", "dataset_hash": "x"})
    one = read_one_step(store["uri"], store["baseline"])
    client.log_text(run.info.run_id, json.dumps(one), compare.ONE_STEP)
    client.set_terminated(run.info.run_id)
    cmp = compare.compare(store["uri"], vdgns_run=store["vdgns"], baseline_run=run.info.run_id)
    assert f"has no {compare.ROLLOUT}" in capsys.readouterr().err
    arts = {a.path for a in client.list_artifacts(cmp.run_id, "comparison")}
    assert "comparison/table1.md" in arts and "comparison/rollout_error.png" not in arts
    assert set(cmp.table) == {m for m in one if m != "model"}
