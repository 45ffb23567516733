"""``python -m vdgns.probe``: the video encoder trained on the material labels, logged to MLflow."""

from __future__ import annotations

import json
from pathlib import Path

import mlflow
import pytest

from vdgns import probe
from vdgns.config import CONF
from vdgns.errors import UsageError


def test_probe_learns_the_training_videos_and_logs_a_run(tiny_data, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    args = ["--data.root", str(tiny_data), "--tracking-uri", uri, "--steps", "100"]
    args += ["--eval-every", "50", "--lr", "3e-3", "--video_encoder.frame_layers", "64,32"]
    result = probe.main(args)
    first, last = result["history"][0], result["history"][-1]
    assert [h["step"] for h in result["history"]] == [0, 50, 100]
    # 12 training videos and a direct label: the encoder fits them (it could also fail to)
    assert last["train_accuracy"] > first["train_accuracy"] and last["train_accuracy"] >= 0.5
    cm = result["test_confusion"]
    assert sum(map(sum, cm)) == 8  # every test video counted once
    client = mlflow.MlflowClient(tracking_uri=uri)
    run = client.get_run(result["run_id"])
    assert (
        run.data.tags["kind"] == "probe"
        and run.data.params["video_encoder.frame_layers"] == "[64, 32]"
    )
    assert run.data.params["video_encoder.pixel_offset"] == "0.5"  # from conf/model/vdgns.yaml
    hist = client.get_metric_history(run.info.run_id, "probe/test_accuracy")
    assert [m.step for m in hist] == [0, 50, 100]
    local = Path(client.download_artifacts(run.info.run_id, "probe", str(tmp_path)))
    assert json.loads((local / "probe.json").read_text())["test_confusion"] == cm
    assert "| true \\ predicted |" in (local / "confusion.md").read_text()


def test_probe_bad_input(tmp_path):
    with pytest.raises(UsageError, match="--steps must be >= 1"):
        probe.main(["--steps", "0"])
    with pytest.raises(UsageError, match="--video_frames must be >= 1"):
        probe.main(["--video-frames", "0"])
    with pytest.raises(Exception, match="does not exist"):
        probe.main(["--data.root", str(tmp_path / "nowhere")])


def test_motion_reference_separates_materials_from_their_trajectories(tiny_data):
    """The pixel-free reference: on true positions the four materials are far above chance."""
    import numpy as np

    feats = probe.motion_features(tiny_data, "train")
    assert feats.shape == (12, 6) and np.isfinite(feats).all()
    _, train_y = probe.load_videos(tiny_data, "train", frames=1)
    _, test_y = probe.load_videos(tiny_data, "test", frames=1)
    assert probe.motion_reference(tiny_data, train_y, test_y) >= 0.5


def test_probe_reads_the_paper_exact_config():
    """``--config conf/paper_exact.yaml``: Table 2's encoder on [0, 1] frames and the stored
    videos; options given on the command line still win; the defaults are the motion maps."""
    exact = CONF / "paper_exact.yaml"
    ve = probe.encoder_config({}, exact)
    assert (ve.inputs, ve.pool, ve.pixel_offset, ve.frame_layers) == (
        "frames",
        1,
        0.0,
        [256, 192, 192],
    )
    assert probe.appearance_config({}, exact).kind == "stored"
    assert probe.encoder_config({"pool": 2}, exact).pool == 2
    default = probe.encoder_config({})
    assert (default.inputs, default.pool) == ("motion", 4)
    assert probe.appearance_config({}).kind == "random"
    with pytest.raises(UsageError, match="no such file"):
        probe.encoder_config({}, exact.with_name("missing.yaml"))
