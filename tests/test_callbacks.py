"""The evaluation callbacks end to end: ``python -m vdgns.fit`` (VDGNS and baseline, tiny preset,
a few steps) logs every metric, figure, table, JSON and GIF into a real MLflow store, and
``python -m vdgns.evaluate`` re-runs the evaluation into the same run."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import mlflow
import numpy as np
import pytest
import yaml

from tests.conftest import CONF as TESTS_CONF
from vdgns import evaluate, fit
from vdgns.config import CONF
from vdgns.data.dataset import DataError
from vdgns.data.schema import MATERIALS
from vdgns.evaluation import callbacks
from vdgns.tracking import TrackingError

#: Every evaluation callback, sized for seconds, and a checkpoint.
CALLBACKS = TESTS_CONF / "callbacks.yaml"
FIGURES = ["noise", "rollout", "latent", "silhouette", "linearity", "friction", "figure1"]
FIGURES += ["friction_pc1"]
JSONS = ["one_step", "rollout", "noise", "latent", "silhouette", "linearity", "friction"]
JSONS += ["encoding"]
VIDEO_ONLY = {"latent", "silhouette", "linearity", "encoding", "friction_pc1"}


@pytest.fixture(scope="module")
def store(tiny_data, tmp_path_factory):
    """Both models trained a few steps by ``vdgns.fit`` with :data:`CALLBACKS` into one sqlite
    store."""
    tmp = tmp_path_factory.mktemp("callbacks")
    config = CALLBACKS
    uri = f"sqlite:///{tmp}/mlflow.db"
    runs = {}
    for model in ("vdgns", "baseline"):
        runs[model] = fit.main(
            [
                "--model", model, "--preset", "tiny", "--config", str(config),
                "--data.root", str(tiny_data), "--mlflow.tracking_uri", uri,
                "--checkpoint_dir", str(tmp / "checkpoints"),
                "--trainer.max_epochs", "1", "--trainer.limit_train_batches", "4",
                "--trainer.limit_val_batches", "1", "--trainer.limit_test_batches", "1",
                "--trainer.log_every_n_steps", "1",
                "--trainer.enable_progress_bar", "false",
            ]
        )  # fmt: skip
    return {"uri": uri, "runs": runs, "config": config, "tmp": tmp, "data": tiny_data}


def artifacts(client, run_id: str, path: str = "evaluation") -> set[str]:
    out = set()
    for a in client.list_artifacts(run_id, path):
        out |= artifacts(client, run_id, a.path) if a.is_dir else {a.path}
    return out


def load_json(client, run_id: str, path: str, tmp: Path) -> dict:
    return json.loads(Path(client.download_artifacts(run_id, path, str(tmp))).read_text())


@pytest.mark.parametrize("model", ["vdgns", "baseline"])
def test_fit_logs_every_result(model, store, tmp_path):
    client = mlflow.MlflowClient(tracking_uri=store["uri"])
    run_id = store["runs"][model]
    video = model == "vdgns"
    arts = artifacts(client, run_id)
    assert not any(a.startswith("evaluation/errors") for a in arts), arts
    expect = {"evaluation/table1.md", "evaluation/table1.csv"}
    expect |= {f"evaluation/{k}.json" for k in JSONS if video or k not in VIDEO_ONLY}
    expect |= {f"evaluation/{k}.png" for k in FIGURES if video or k not in VIDEO_ONLY}
    assert expect <= arts, expect - arts
    if video:
        assert "evaluation/friction_latent.png" in arts
        assert {"evaluation/latent_train.json", "evaluation/silhouette_train.png"} <= arts
        train = load_json(client, run_id, "evaluation/latent_train.json", tmp_path)
        test = load_json(client, run_id, "evaluation/latent.json", tmp_path)
        assert len(train["trajectories"]) == 12 and len(test["trajectories"]) == 8  # tiny splits
    else:
        assert not any(f"evaluation/{k}." in a for k in VIDEO_ONLY for a in arts)
    gifs = sorted(a for a in arts if a.startswith("evaluation/rollouts/") and a.endswith(".gif"))
    assert len(gifs) == 2 and "_water_" in gifs[0] and "_snow_" in gifs[1]

    metrics = client.get_run(run_id).data.metrics
    keys = ["eval/one_step_mse", "eval/rollout_diverged", "eval/friction_mse"]
    for m in MATERIALS:
        keys += [f"eval/one_step_mse/{m}", f"eval/one_step_mse_std/{m}", f"eval/noise_increase/{m}"]
        keys += [f"eval/rollout_w1_mean/{m}", f"eval/rollout_diverged/{m}"]
        if video:
            keys.append(f"eval/encoding_variance/{m}")
    if video:
        keys += ["eval/silhouette", "eval/linearity_r2_min", "eval/latent_explained_variance/pc1"]
        keys += ["eval/linearity_r2_centred_mean"]
        keys += [f"eval/encoding/{k}" for k in callbacks.ENCODING_METRICS]
        keys += [f"eval/encoding/confusion/{m}/{n}" for m in MATERIALS for n in MATERIALS]
        keys += ["eval/friction_pc1_spearman", "eval/friction_pc1_spearman_own"]
    assert not set(keys) - set(metrics), set(keys) - set(metrics)
    assert video == ("eval/silhouette" in metrics)
    assert video == any(k.startswith("eval/encoding/") or "pc1" in k for k in metrics)

    def steps(key):
        return [m.step for m in client.get_metric_history(run_id, key)]

    assert steps("eval/noise_increase/water") == [0, 1, 2]  # step = level index
    assert steps("eval/friction_mse") == [0, 1, 2]  # step = angle index
    assert len(steps("eval/one_step_mse/water")) == 2  # every_n_epochs=1: validation and test
    if video:
        assert sorted(steps("eval/silhouette")) == [5, 20, 80]  # step = frames
        assert steps("eval/silhouette_train") == [80]
        assert len(steps("eval/encoding/linear_acc_test")) == 2  # every_n_epochs=1, and test
    noise = client.get_metric_history(run_id, "eval/noise_increase/water")
    assert noise[0].value == 0.0

    # the JSON contract vdgns.compare reads
    one = load_json(client, run_id, "evaluation/one_step.json", tmp_path)
    assert one["model"] == model and set(one) == {"model", *MATERIALS}
    for m in MATERIALS:
        row = one[m]
        assert {"mean", "std", "ci95", "count"} <= set(row) and row["count"] > 0
        # the interval of the mean: a bootstrap over the test trajectories of the material
        assert row["ci_low"] <= row["mean"] <= row["ci_high"]
        assert row["n_trajectories"] == len(row["trajectories"]["id"]) >= 2
        assert row["mean"] == pytest.approx(metrics[f"eval/one_step_mse/{m}"])
        assert ("encoding_variance" in row) == video
    roll = load_json(client, run_id, "evaluation/rollout.json", tmp_path)
    assert roll["model"] == model and len(roll["time"]) == 3  # frames 0, 5 and the last (9)
    assert roll["time"][0] == pytest.approx(1.01) and roll["time"][-1] == pytest.approx(1.10)
    assert list(roll["materials"]) == list(MATERIALS)
    for s in roll["materials"].values():
        assert {"mean", "std", "ci95", "count", "n_diverged"} <= set(s)
        assert len(s["mean"]) == len(s["std"]) == len(s["ci95"]) == 3
        assert s["count"] + s["n_diverged"] == 1
    # beside W1: particles outside the box (none: the integrator's walls are on by default)
    # and the mean height error, per material, in the JSON, the metrics and a table and figure
    assert roll["walls"] is True
    assert list(roll["diagnostics"]) == ["outside", "height_error"]
    for key in ("outside", "height_error"):
        assert list(roll["diagnostics"][key]) == list(MATERIALS)
        assert all(len(s["mean"]) == 3 for s in roll["diagnostics"][key].values())
    for m in MATERIALS:
        assert metrics[f"eval/rollout_outside_max/{m}"] == 0.0
        h = roll["diagnostics"]["height_error"][m]["mean"][-1]
        assert metrics[f"eval/rollout_height_error_final/{m}"] == pytest.approx(h)
    assert {"evaluation/rollout_table.md", "evaluation/rollout_diagnostics.png"} <= arts
    friction = load_json(client, run_id, "evaluation/friction.json", tmp_path)
    assert friction["angles"] == [0.0, 22.5, 45.0] and ("points_2d" in friction) == video
    table = Path(client.download_artifacts(run_id, "evaluation/table1.md", str(tmp_path)))
    assert "| water |" in table.read_text() and "95% CI" in table.read_text()


def test_encoding_probe_logs_what_the_encodings_give(store, tmp_path):
    """The logged probe is the metric function on the run's own train and test encodings (the
    latent JSONs of the same evaluation), and the sweep's rank correlation likewise."""
    from vdgns.evaluation import metrics as M

    client = mlflow.MlflowClient(tracking_uri=store["uri"])
    run_id = store["runs"]["vdgns"]
    logged = client.get_run(run_id).data.metrics
    test = load_json(client, run_id, "evaluation/latent.json", tmp_path)
    train = load_json(client, run_id, "evaluation/latent_train.json", tmp_path)
    expect = M.encoding_probe(
        train["encodings"], train["materials"], test["encodings"], test["materials"], k=3
    )
    for name in callbacks.ENCODING_METRICS:
        if "_share_" not in name:  # the variance shares: below
            assert logged[f"eval/encoding/{name}"] == pytest.approx(expect[name], abs=1e-9), name
    assert logged["eval/encoding/chance"] == 0.25  # tiny test split: 2 videos per material
    for m in MATERIALS:  # each row of the confusion: shares of that material's test videos
        row = [logged[f"eval/encoding/confusion/{m}/{n}"] for n in MATERIALS]
        assert sum(row) == pytest.approx(1.0) and all(0 <= v <= 1 for v in row)
    probe = load_json(client, run_id, "evaluation/encoding.json", tmp_path)
    assert probe["fit_split"] == "train" and probe["eval_split"] == "test"
    assert probe["n_train"] == 12 and probe["n_test"] == 8 and probe["k"] == 3
    assert probe["trajectories"] == test["trajectories"] and probe["true"] == test["materials"]
    with h5py.File(Path(store["data"]) / "test.h5", "r") as f:
        backgrounds = [f[n].attrs["background"] for n in test["trajectories"]]
    share = M.variance_share(test["encodings"], backgrounds)
    assert logged["eval/encoding/background_share_test"] == pytest.approx(share)
    assert 0 <= share <= 1 and 0 <= logged["eval/encoding/material_share_train"] <= 1
    assert probe["predicted"] == expect["predicted"]
    assert probe["confusion"] == expect["confusion"].tolist()
    md = Path(client.download_artifacts(run_id, "evaluation/encoding.md", str(tmp_path)))
    assert "fitted on the 12 train videos' P, scored on the 8 test videos' P" in md.read_text()

    friction = load_json(client, run_id, "evaluation/friction.json", tmp_path)
    c = M.friction_pc1_correlation(
        friction["encodings"], friction["video_angles"], test["encodings"], test["materials"]
    )
    assert friction["pc1"]["rho"] == pytest.approx(c["rho"], nan_ok=True)
    assert friction["pc1"]["pc1"] == pytest.approx(c["pc1"].tolist())
    if np.isfinite(c["rho"]):
        assert logged["eval/friction_pc1_spearman"] == pytest.approx(c["rho"])


def test_compare_shows_the_encoding_rows(store, capsys):
    from vdgns import compare

    uri, runs = store["uri"], store["runs"]
    cmp_id = compare.main(
        ["--vdgns", runs["vdgns"], "--baseline", runs["baseline"], "--tracking-uri", uri]
    )
    out = capsys.readouterr().out
    client = mlflow.MlflowClient(tracking_uri=uri)
    acc = client.get_run(runs["vdgns"]).data.metrics["eval/encoding/linear_acc_test"]
    assert f"| linear probe accuracy, test videos | {acc:.3g} | n/a |" in out
    assert "| k-NN accuracy, test videos |" in out and "| silhouette, training videos |" in out
    run = client.get_run(cmp_id)
    assert run.data.metrics["compare/encoding_linear_acc_test"] == pytest.approx(acc)
    arts = {a.path for a in client.list_artifacts(cmp_id, "comparison")}
    assert "comparison/encoding.md" in arts
    payload = json.loads(
        Path(client.download_artifacts(cmp_id, "comparison/comparison.json")).read_text()
    )
    row = payload["encoding"]["eval/encoding/linear_acc_test"]
    assert row == {"vdgns": pytest.approx(acc), "baseline": None}


def test_evaluate_reruns_into_the_same_run(store, capsys):
    uri, run_id = store["uri"], store["runs"]["baseline"]
    client = mlflow.MlflowClient(tracking_uri=uri)
    before = len(client.get_metric_history(run_id, "eval/one_step_mse/sand"))
    logged = evaluate.main(
        ["--run-id", run_id, "--tracking-uri", uri, "--config", str(store["config"]),
         "--limit-test-batches", "1"]
    )  # fmt: skip
    out = capsys.readouterr().out
    assert "logged into MLflow run" in out and "mlflow ui --backend-store-uri" in out
    assert "test/* metrics, 1 batch (--limit_test_batches)" in out  # the loop's own time
    assert "evaluation/rollout.json" in logged["rollout"] and logged["latent"] == []
    history = client.get_metric_history(run_id, "eval/one_step_mse/sand")
    assert len(history) == before + 1
    assert history[-1].step == history[0].step  # logged at the run's last training step
    assert client.get_run(run_id).info.status == "FINISHED"
    seconds = client.get_run(run_id).data.metrics  # each callback's cost, for the user to see
    assert 0 < seconds["eval/seconds/one_step"] < 600 and "eval/seconds/rollout" in seconds


def test_evaluate_errors(store, tmp_path, capsys, monkeypatch):
    uri = store["uri"]
    with pytest.raises(TrackingError, match="there is no MLflow run 'nope'"):
        evaluate.main(["--run-id", "nope", "--tracking-uri", uri])
    monkeypatch.setattr("sys.argv", ["vdgns.evaluate", "--run-id", "nope", "--tracking-uri", uri])
    with pytest.raises(SystemExit) as e:
        evaluate.cli_main()
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.startswith("error: there is no MLflow run")
    assert len(err.strip().splitlines()) == 1  # one line, no traceback

    baseline_ckpt = next(
        (store["tmp"] / "checkpoints").glob(f"*/{store['runs']['baseline']}/*.ckpt")
    )
    with pytest.raises(fit.UsageError, match="is a baseline checkpoint but run .* is a vdgns run"):
        evaluate.main(
            ["--run-id", store["runs"]["vdgns"], "--tracking-uri", uri,
             "--checkpoint", str(baseline_ckpt)]
        )  # fmt: skip
    with pytest.raises(DataError, match="does not exist: pass --data.root"):
        evaluate.main(
            ["--run-id", store["runs"]["vdgns"], "--tracking-uri", uri,
             "--data-root", str(tmp_path / "nowhere")]
        )  # fmt: skip


def test_callbacks_of_a_round_share_the_video_encodings():
    import lightning as L

    trainer = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False)
    one, probe = callbacks.OneStepMSE(), callbacks.EncodingProbe()
    cache = one.encodings(trainer)
    assert probe.encodings(trainer) is cache
    probe.on_test_start(trainer, None)  # a new round: the weights may have changed
    assert one.encodings(trainer) is not cache
    other = L.Trainer(logger=False, enable_checkpointing=False, enable_progress_bar=False)
    assert one.encodings(other) is not one.encodings(trainer)


def test_preset_callbacks():
    paper = {type(cb).__name__: cb for cb in callbacks.default_callbacks("paper")}
    tiny = {type(cb).__name__: cb for cb in callbacks.default_callbacks("tiny")}
    names = ["OneStepMSE", "Rollout", "NoiseRobustness", "LatentSpace", "Silhouette"]
    names += ["EncodingProbe", "Linearity", "FrictionSweep", "Figure1"]
    assert list(paper) == list(tiny) == names
    assert paper["OneStepMSE"].state_stride == 1 and paper["Rollout"].steps == 300
    assert paper["Rollout"].max_trajectories is None and paper["Linearity"].n_interp == 10
    assert paper["NoiseRobustness"].levels == (0.0, 0.1, 0.25, 0.5, 1.0, 2.0)
    assert paper["Silhouette"].lengths == (5, 10, 20, 40, 80)
    assert tiny["OneStepMSE"].state_stride > 1 and tiny["Rollout"].max_trajectories == 4
    assert all(cb.every_n_epochs is None for cb in paper.values())
    # tiny.yaml repeats default.yaml's other callbacks (a list replaces the earlier one)
    conf = CONF / "fit"
    lists = [
        [c for c in yaml.safe_load((conf / f).read_text())["trainer"]["callbacks"]
         if not c["class_path"].startswith("vdgns.")]
        for f in ("default.yaml", "tiny.yaml")
    ]  # fmt: skip
    assert lists[0] == lists[1] and len(lists[0]) == 3
    with pytest.raises(fit.UsageError, match="--preset 'huge' is not known"):
        callbacks.default_callbacks("huge")
    with pytest.raises(ValueError, match=r"split='sweep': choose one of \('test', 'train'\)"):
        callbacks.Silhouette(split="sweep")
    assert paper["EncodingProbe"].k == 5 and paper["EncodingProbe"].C == 1.0
    with pytest.raises(ValueError, match="EncodingProbe: k=0 must be >= 1"):
        callbacks.EncodingProbe(k=0)


def test_a_failing_result_does_not_stop_the_others(tiny_data):
    """Without a logger the results are kept on the callbacks; one that fails only warns."""
    import lightning as L

    from vdgns.data.datamodule import VideoStateDataModule
    from vdgns.models.simulator import VDGNS

    broken = callbacks.Silhouette(lengths=[1000])  # longer than the 80-frame videos
    table = callbacks.OneStepMSE(state_stride=100)
    trainer = L.Trainer(
        logger=False,
        callbacks=[broken, table],
        limit_test_batches=1,
        enable_progress_bar=False,
        enable_model_summary=False,
    )
    with pytest.warns(UserWarning, match="Silhouette: computing failed: ValueError: no video"):
        trainer.test(VDGNS(), datamodule=VideoStateDataModule(root=str(tiny_data)), verbose=False)
    assert broken.result is None and broken.fresh
    assert table.result is not None and table.logged == []
    assert set(table.result.table()) == set(MATERIALS)
