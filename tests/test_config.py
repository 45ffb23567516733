"""vdgns.config, and the defaults: what conf/ says equals what the code does without it."""

from __future__ import annotations

import inspect
from dataclasses import asdict

import lightning as L
import pytest
import torch
import yaml

from vdgns import tracking
from vdgns.config import CONF, fit_files, layered, section
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.errors import UsageError
from vdgns.models.simulator import TABLE2, VDGNS, GNSConfig, VideoEncoderConfig


def test_layered_merges_mappings_and_replaces_lists(tmp_path):
    a, b = tmp_path / "a.yaml", tmp_path / "b.yaml"
    a.write_text("x: {p: 1, q: [1, 2]}\ny: 1\n")
    b.write_text("x: {q: [3]}\n")
    assert layered([a, b]) == {"x": {"p": 1, "q": [3]}, "y": 1}
    assert section(layered([a]), "x", "missing") == {}
    with pytest.raises(UsageError, match="no such file"):
        fit_files("vdgns", "paper", [tmp_path / "nope.yaml"])
    with pytest.raises(UsageError, match="--preset 'nope'"):
        fit_files("vdgns", "nope")


def test_the_code_defaults_are_the_trained_models():
    """conf/ and the code's defaults agree, so ``VDGNS()`` (benchmarks, notebooks) is the model
    ``vdgns.fit`` trains, and a default lives in one place with the other as its copy."""
    model = section(yaml.safe_load((CONF / "model" / "vdgns.yaml").read_text()), "model")
    assert model["video_encoder"] == asdict(VideoEncoderConfig())
    assert model["gns"] == asdict(GNSConfig())
    params = inspect.signature(VDGNS.__init__).parameters
    for key, value in model.items():
        if key not in ("gns", "video_encoder"):
            assert params[key].default == value, key
    data = section(yaml.safe_load((CONF / "fit" / "default.yaml").read_text()), "data")
    params = inspect.signature(VideoStateDataModule.__init__).parameters
    for key, value in data.items():
        default = params[key].default
        if key in ("noise", "appearance"):
            conf = dict(value)
            assert {k: asdict(default)[k] for k in conf} == conf, key
        elif key != "root":
            assert default == value, key
    # the paper's encoder: Table 2's frames, as conf/paper_exact.yaml sets it
    exact = section(yaml.safe_load((CONF / "paper_exact.yaml").read_text()), "model")
    assert {k: getattr(TABLE2, k) for k in exact["video_encoder"]} == exact["video_encoder"]


def test_a_checkpoint_made_before_the_encoder_options_loads_as_table_2(tmp_path):
    """A Lightning checkpoint whose hparams lack the encoder options added since (inputs, pool,
    pixel_offset) was a Table 2 model: it loads as one, not with today's defaults."""
    model = VDGNS(video_encoder=TABLE2)
    hparams = dict(model.hparams)
    hparams["video_encoder"] = {
        k: v
        for k, v in asdict(TABLE2).items()
        if k not in ("inputs", "pool", "pixel_offset", "conv_channels", "motion_threshold")
    }
    path = tmp_path / "old.ckpt"
    torch.save(
        {
            "state_dict": model.state_dict(),
            "hyper_parameters": hparams,
            "pytorch-lightning_version": L.__version__,
        },
        path,
    )
    loaded = tracking._load_checkpoint(path, "vdgns", "old", str(path), "cpu")
    assert loaded.hparams.video_encoder == asdict(TABLE2)
    assert loaded.video_encoder.pixel_offset == 0.0
    for k, v in model.state_dict().items():
        assert torch.equal(loaded.state_dict()[k], v), k
