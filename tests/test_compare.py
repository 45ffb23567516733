"""``python -m vdgns.compare`` on two real tiny runs (VDGNS + baseline) in a real MLflow store.

The runs are the session fixture ``tiny_runs`` of ``conftest.py`` (real ``vdgns.fit`` runs with
the real evaluation callbacks), shared with the simulate and notebook tests.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import mlflow
import pytest

from vdgns import compare
from vdgns.tracking import TrackingError


def read_one_step(uri: str, run_id: str) -> dict:
    client = mlflow.MlflowClient(tracking_uri=uri)
    return json.loads(Path(client.download_artifacts(run_id, compare.ONE_STEP)).read_text())


@pytest.fixture(scope="module")
def store(tiny_runs) -> dict:
    return tiny_runs


def check_comparison(uri: str, run_id: str, vdgns: str, baseline: str) -> None:
    client = mlflow.MlflowClient(tracking_uri=uri)
    run = client.get_run(run_id)
    tags = run.data.tags
    assert run.info.status == "FINISHED"
    assert tags["kind"] == "comparison" and "model" not in tags
    assert tags["vdgns_run"] == vdgns and tags["baseline_run"] == baseline
    assert tags["dataset_hash"] == client.get_run(vdgns).data.tags["dataset_hash"]
    assert tags["dataset_mismatch"] == "false"
    assert tags["mirror_average"] == "false/false"  # the tiny runs' model.mirror_average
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
        if "trajectories" in v[m] and "trajectories" in b[m]:  # evaluated by the callbacks
            # the ratio's interval: a paired bootstrap over the same test trajectories
            lo, hi = metrics[f"compare/ratio_ci_low/{m}"], metrics[f"compare/ratio_ci_high/{m}"]
            assert lo <= expected <= hi, m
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
        match=rf"run {bare} has no evaluation/one_step.json.*python -m vdgns.evaluate --run_id {bare}",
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


def test_compare_several_pairs(store, capsys):
    """Two pairs: each model's mean over its runs, the ratio of the means with a bootstrap
    interval over the pairs, every pair's own ratio logged at its step."""
    uri, v, b, old = store["uri"], store["vdgns"], store["baseline"], store["old"]
    new = compare.main(["--tracking-uri", uri, "--vdgns", v, v, "--baseline", b, old])
    out = capsys.readouterr().out
    assert "Table 1 over 2 pairs" in out and old in out and new in out
    client = mlflow.MlflowClient(tracking_uri=uri)
    run = client.get_run(new)
    assert run.data.tags["vdgns_runs"] == f"{v},{v}"
    assert run.data.tags["baseline_runs"] == f"{b},{old}" and run.data.tags["pairs"] == "2"
    one_v, one_b, one_old = (read_one_step(uri, r) for r in (v, b, old))
    materials = [m for m in one_v if isinstance(one_v[m], dict) and m in one_b]
    assert materials
    for m in materials:
        # the old baseline's known evaluation holds twice the MSE of its own: (V + V) / (B + 2B')
        mean_b = (one_b[m]["mean"] + one_old[m]["mean"]) / 2
        expected = one_v[m]["mean"] / mean_b
        assert math.isclose(run.data.metrics[f"compare/pairs_ratio/{m}"], expected, rel_tol=1e-9)
        lo = run.data.metrics[f"compare/pairs_ratio_ci_low/{m}"]
        hi = run.data.metrics[f"compare/pairs_ratio_ci_high/{m}"]
        per_pair = [one_v[m]["mean"] / one_b[m]["mean"], one_v[m]["mean"] / one_old[m]["mean"]]
        assert min(per_pair) - 1e-12 <= lo < expected < hi <= max(per_pair) + 1e-12, m
        history = client.get_metric_history(new, f"compare/ratio/{m}")
        assert [h.step for h in sorted(history, key=lambda h: h.step)] == [0, 1]
        got = [h.value for h in sorted(history, key=lambda h: h.step)]
        assert got == pytest.approx(per_pair, rel=1e-9)
    md = Path(client.download_artifacts(new, "comparison/pairs.md")).read_text()
    assert "Ratio of the means [95% CI]" in md and "mean of 2 runs" in md
    # unequal counts: one line naming both options and the fix
    with pytest.raises(SystemExit) as e:
        compare.cli_main(["--tracking-uri", uri, "--vdgns", v, v, "--baseline", b])
    assert e.value.code == 2
    err = capsys.readouterr().err
    assert "--vdgns has 2 runs and --baseline 1" in err and "the i-th with the i-th" in err
