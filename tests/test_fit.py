"""``python -m vdgns.fit`` end to end on the real tiny data set into a real MLflow store: the
run, its tags, params, metrics, artifacts and model, its output, ``--help`` and usage errors."""

from __future__ import annotations

import json
import logging

import mlflow
import pytest
import torch

from tests.conftest import fit_run
from vdgns import fit


def fit_args(tiny_data, tmp_path, *extra):
    return [
        "--preset",
        "tiny",
        "--data.root",
        str(tiny_data),
        "--mlflow.tracking_uri",
        f"sqlite:///{tmp_path}/mlflow.db",
        "--checkpoint_dir",
        str(tmp_path / "checkpoints"),
        "--trainer.max_epochs",
        "1",
        "--trainer.limit_train_batches",
        "6",
        "--trainer.log_every_n_steps",
        "2",
        "--trainer.limit_val_batches",
        "2",
        "--trainer.enable_progress_bar",
        "false",
        "--evaluate",  # the evaluation callbacks are tested in test_callbacks.py
        "false",
        *extra,
    ]


@pytest.mark.parametrize("model", ["vdgns", "baseline"])
def test_fit_end_to_end(model, tiny_data, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    run_id = fit.main(["--model", model, *fit_args(tiny_data, tmp_path)])
    out = capsys.readouterr().out
    assert run_id in out and "mlflow ui --backend-store-uri" in out
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    tags = run.data.tags
    assert tags["model"] == model and tags["preset"] == "tiny" and tags["seed"] == "0"
    meta = json.loads((tiny_data / "metadata.json").read_text())
    assert tags["dataset_hash"] == meta["dataset_hash"] and tags["code_version"]
    params = run.data.params
    assert params["model.gns.latent_size"] == "48" and params["data.batch_size"] == "8"
    assert params["model.lr"] == "0.0001" and params["data.pairing"] == "other"
    metrics = run.data.metrics
    for key in ("train/loss", "val/loss", "val/one_step_mse"):
        assert key in metrics, key
    if model == "vdgns":  # the encoder in a group of its own at encoder_lr (conf/model/vdgns.yaml)
        assert metrics["lr-Adam/gns"] == 1e-4 and metrics["lr-Adam/video_encoder"] == 1e-3
        assert "train/material_ce" in metrics
    else:
        assert "lr-Adam" in metrics
    assert any(k.startswith("val/one_step_mse/") for k in metrics)
    arts = {a.path for a in client.list_artifacts(run_id)}
    assert {"config.yaml", "metadata.json", "checkpoints"} <= arts
    loaded = mlflow.pytorch.load_model(f"runs:/{run_id}/model")
    assert type(loaded).__name__ == {"vdgns": "VDGNS", "baseline": "Baseline"}[model]
    assert bool(loaded.stats_ready)
    torch.testing.assert_close(loaded.acc_std, torch.tensor(meta["acc_std"], dtype=torch.float32))


def test_fit_output_has_no_third_party_noise(tiny_data, tmp_path, recwarn):
    """Fit, test and model logging without Lightning's litlogger tip, torch's LeafSpec
    deprecation (raised by Lightning once per stage) or MLflow's pickle warning; Lightning's
    other lines still come through."""
    from lightning.fabric.utilities.rank_zero import rank_zero_module

    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    loggers = [rank_zero_module.log, logging.getLogger("mlflow.pytorch")]  # where they log
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    try:
        fit_run("baseline", tiny_data, tmp_path)
    finally:
        for logger, level in zip(loggers, levels):
            logger.removeHandler(handler)
            logger.setLevel(level)
    lines = [r.getMessage() for r in records] + [str(w.message) for w in recwarn]
    for noise in ("Tip: For seamless cloud logging", "LeafSpec", "by Pickle or CloudPickle"):
        assert not [line for line in lines if noise in line], noise
    assert any(line.startswith("GPU available") for line in lines)


def test_fit_help_and_usage_errors(capsys):
    with pytest.raises(SystemExit) as e:
        fit.main(["--model", "baseline", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for opt in (
        "--model.gns.latent_size",
        "--data.pairing",
        "--trainer.max_epochs",
        "--resume",
        "--mlflow.tracking_uri",
    ):
        assert opt in text
    with pytest.raises(
        fit.UsageError, match="--model 'vdgnz' is not known: choose one of vdgns, baseline"
    ):
        fit.main(["--model", "vdgnz"])


def test_fit_with_a_moving_average_of_the_weights(tiny_data, tmp_path, monkeypatch):
    """``--ema_decay``: training itself is unchanged (the current weights equal those of a run
    without it, same seed); every checkpoint holds the average and the current weights; the best
    checkpoint's average is what ``trainer.test`` and the logged model use (and, without the
    option, the logged model is the best checkpoint's too); a resume must repeat the option."""
    monkeypatch.chdir(tmp_path)
    steps = ("--trainer.limit_train_batches", "6", "--trainer.val_check_interval", "3")
    a, b = tmp_path / "a", tmp_path / "b"
    plain = fit_run("baseline", tiny_data, a, *steps, evaluate=False)
    # last.ckpt written at the end of steps 3 and 6, before the average has seen the step
    every3 = ("--checkpoint_every_n_steps", "3")
    ema = fit_run("baseline", tiny_data, a, "--ema_decay", "0.5", *steps, *every3, evaluate=False)
    # with trainer.test at the end (the evaluation config keeps Lightning's one checkpoint)
    tested = fit_run("baseline", tiny_data, b, "--ema_decay", "0.5", *steps)

    def saved(root, run_id, pattern):
        (path,) = (root / "checkpoints").glob(f"*/{run_id}/{pattern}")
        return torch.load(path, map_location="cpu", weights_only=False)

    last_plain = saved(a, plain, "last.ckpt")
    first = saved(a, ema, "last.ckpt")
    assert first["global_step"] == int(first["averaging_state"]["n_averaged"]) == 6
    assert first["callbacks"]["WeightEMA"] == {"latest_update_step": 6}
    assert "current_model_state" not in last_plain
    for last in (saved(a, ema, "last.ckpt"), saved(b, tested, "*.ckpt")):
        current, average = last["current_model_state"], last["state_dict"]
        assert current.keys() == last_plain["state_dict"].keys() == average.keys()
        for k, v in last_plain["state_dict"].items():
            torch.testing.assert_close(current[k], v, rtol=0, atol=0, msg=k)
        weights = [k for k, v in current.items() if k.startswith("gns.") and v.is_floating_point()]
        assert weights and all(not torch.equal(current[k], average[k]) for k in weights)
        for k in ("acc_std", "stats_ready"):  # buffers are copied
            assert torch.equal(current[k], average[k]), k

    for root, run_id, best in ((a, plain, "best-*"), (a, ema, "best-*"), (b, tested, "*.ckpt")):
        mlflow.set_tracking_uri(f"sqlite:///{root}/mlflow.db")
        logged = mlflow.pytorch.load_model(f"runs:/{run_id}/model").state_dict()
        for k, v in saved(root, run_id, best)["state_dict"].items():
            torch.testing.assert_close(logged[k], v, rtol=0, atol=0, msg=k)
    params = mlflow.MlflowClient(f"sqlite:///{a}/mlflow.db").get_run(ema).data.params
    assert params["ema_decay"] == "0.5"

    with pytest.raises(fit.UsageError, match="with --ema_decay: pass its value"):
        fit_run("baseline", tiny_data, a, *steps, "--resume", ema, evaluate=False)
    with pytest.raises(fit.UsageError, match="without --ema_decay: leave it out"):
        fit_run("baseline", tiny_data, a, "--ema_decay", "0.9", "--resume", plain, evaluate=False)
    resumed = fit_run(
        "baseline", tiny_data, a, "--ema_decay", "0.5", *steps, *every3, "--resume", ema,
        "--trainer.max_epochs", "2", evaluate=False,
    )  # fmt: skip
    assert resumed == ema
    after = saved(a, ema, "last.ckpt")  # the resumed average took every step once
    assert after["global_step"] == 12 and int(after["averaging_state"]["n_averaged"]) == 12
    assert after["callbacks"]["WeightEMA"] == {"latest_update_step": 12}
    with pytest.raises(fit.UsageError, match=r"--ema_decay 1.0 must lie in \(0, 1\)"):
        fit_run("baseline", tiny_data, a, "--ema_decay", "1", evaluate=False)
