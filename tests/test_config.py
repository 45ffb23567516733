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


@pytest.mark.parametrize("model", ["baseline", "vdgns"])
def test_the_rollout_recipe_changes_only_what_it_says(model, tiny_data, monkeypatch):
    """``--config conf/rollout_recipe.yaml`` on top of the defaults: the eight changes it names,
    every other noise option and the model's own defaults (VDGNS's material term) as before;
    the overrides its comment gives take back what they say."""
    from vdgns.fit import build_cli

    monkeypatch.setattr("sys.argv", ["vdgns.fit"])

    def built(*extra: str):
        cli = build_cli(model, "tiny", ["--data.root", str(tiny_data), *extra])
        return cli.datamodule, cli.model.hparams, cli.config.ema_decay

    recipe = ("--config", str(CONF / "rollout_recipe.yaml"))
    (dm, hp, ema), (dm0, hp0, ema0) = built(*recipe), built()
    assert (ema, ema0) == (0.999, None)
    assert dm.hparams.train_first_frame == 0 and dm0.hparams.train_first_frame is None
    noise = ("velocity_std", "correct_target", "clean_fraction")
    assert tuple(getattr(dm.noise, k) for k in noise) == (2e-4, True, 0.25)
    assert tuple(getattr(dm0.noise, k) for k in noise) == (2e-3, False, 0.0)
    assert {k: v for k, v in asdict(dm.noise).items() if k not in noise} == {
        k: v for k, v in asdict(dm0.noise).items() if k not in noise
    }
    weights = ("material_balance", "phase_balance", "rest_weight", "mirror_average")
    assert tuple(hp[k] for k in weights) == (1.0, True, {"snow": 20.0}, True)
    assert tuple(hp0[k] for k in weights) == (0.0, False, None, False)
    assert {k: v for k, v in hp.items() if k not in weights} == {
        k: v for k, v in hp0.items() if k not in weights
    }
    dm1, _, ema1 = built(*recipe, "--ema_decay", "null", "--data.noise.clean_fraction", "0")
    assert ema1 is None and dm1.noise.clean_fraction == 0.0
    assert (dm1.noise.velocity_std, dm1.noise.correct_target) == (2e-4, True)
    _, hp2, _ = built(*recipe, "--model.rest_weight", "null")
    assert hp2["rest_weight"] is None and hp2["material_balance"] == 1.0
    _, hp3, _ = built(*recipe, "--model.mirror_average", "false")
    assert hp3["mirror_average"] is False and hp3["rest_weight"] == {"snow": 20.0}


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


# ------------------------------------------------------------------ the command line of every command


def _rollout_times():
    import importlib.util

    path = CONF.parent / "docs" / "scripts" / "rollout_times.py"
    spec = importlib.util.spec_from_file_location("rollout_times", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def _parsers() -> dict:
    import benchmarks.checksums
    import benchmarks.evaluation
    import benchmarks.gpu
    import benchmarks.learner
    import data_gen.friction_study
    from vdgns import compare, evaluate, probe, resting, simulate

    return {
        "vdgns.evaluate": evaluate.parse_args,
        "vdgns.compare": compare.parse_args,
        "vdgns.simulate": simulate.parse_args,
        "vdgns.probe": probe.parse_args,
        "vdgns.resting": resting.parse_args,
        "benchmarks.evaluation": benchmarks.evaluation.parse_args,
        "benchmarks.learner": lambda argv: benchmarks.learner.build_parser().parse_args(argv),
        "benchmarks.checksums": benchmarks.checksums.parse_args,
        "benchmarks.gpu": benchmarks.gpu.parse_args,
        "data_gen.friction_study": data_gen.friction_study.parse_args,
        "docs/scripts/rollout_times.py": _rollout_times().parse_args,
    }


URI = "sqlite:///elsewhere.db"
#: Per command: the older dashed spellings, the same options in the primary spelling, and the
#: values they must give (``key.sub`` = ``args.key.sub``).
SPELLINGS = {
    "vdgns.evaluate": (
        ["--run-id", "R", "--tracking-uri", URI, "--data-root", "D", "--limit-test-batches", "3"],
        ["--run_id", "R", "--mlflow.tracking_uri", URI, "--data.root", "D",
         "--limit_test_batches", "3"],
        {"run_id": "R", "mlflow.tracking_uri": URI, "data.root": "D", "limit_test_batches": 3},
    ),
    "vdgns.compare": (
        ["--tracking-uri", URI, "--experiment", "E"],
        ["--mlflow.tracking_uri", URI, "--mlflow.experiment", "E"],
        {"mlflow.tracking_uri": URI, "mlflow.experiment": "E"},
    ),
    "vdgns.simulate": (
        ["--run-id", "R", "--test-video", "3", "--test-state", "5", "--data-root", "D",
         "--no-walls", "--tracking-uri", URI],
        ["--run_id", "R", "--test_video", "3", "--test_state", "5", "--data.root", "D",
         "--walls", "false", "--mlflow.tracking_uri", URI],
        {"run_id": "R", "test_video": 3, "test_state": 5, "walls": False, "data.root": "D"},
    ),
    "vdgns.probe": (
        ["--batch-size", "4", "--eval-every", "7", "--video-frames", "9", "--run-name", "N",
         "--experiment", "E", "--tracking-uri", URI, "--data-root", "D"],
        ["--batch_size", "4", "--eval_every", "7", "--video_frames", "9", "--mlflow.run_name",
         "N", "--mlflow.experiment", "E", "--mlflow.tracking_uri", URI, "--data.root", "D"],
        {"batch_size": 4, "eval_every": 7, "video_frames": 9, "mlflow.run_name": "N",
         "mlflow.experiment": "E", "data.root": "D"},
    ),
    "vdgns.resting": (
        ["--run-id", "R", "--data-root", "D", "--tracking-uri", URI],
        ["--run_id", "R", "--data.root", "D", "--mlflow.tracking_uri", URI],
        {"run_id": "R", "data.root": "D", "mlflow.tracking_uri": URI},
    ),
    "benchmarks.evaluation": (
        ["--run-id", "R", "--tracking-uri", URI, "--data-root", "D", "--no-floor"],
        ["--run_id", "R", "--mlflow.tracking_uri", URI, "--data.root", "D", "--no_floor"],
        {"run_id": "R", "mlflow.tracking_uri": URI, "data.root": "D", "no_floor": True},
    ),
    "benchmarks.learner": (
        ["--root", "D", "--rollout-steps", "5", "--batched-steps", "2", "--rollout-sizes", "1",
         "8", "--rollout-rounds", "2", "--evaluation-preset", "tiny", "--video-first-layer"],
        ["--data.root", "D", "--rollout_steps", "5", "--batched_steps", "2", "--rollout_sizes",
         "1", "8", "--rollout_rounds", "2", "--evaluation_preset", "tiny", "--video_first_layer"],
        {"data.root": "D", "rollout_steps": 5, "rollout_sizes": [1, 8], "video_first_layer": True},
    ),
    "benchmarks.checksums": (
        ["--data", "D", "--sha256-only"],
        ["--data.root", "D", "--sha256_only"],
        {"data.root": "D", "sha256_only": True},
    ),
    "benchmarks.gpu": (
        ["--gpu-steps", "7", "--cpu-steps", "3"],
        ["--gpu_steps", "7", "--cpu_steps", "3"],
        {"gpu_steps": 7, "cpu_steps": 3},
    ),
    "data_gen.friction_study": (
        ["--wall-friction", "0", "1", "--paired"],
        ["--wall_friction", "0", "1", "--paired"],
        {"wall_friction": [0.0, 1.0], "paired": True},
    ),
    "docs/scripts/rollout_times.py": (
        ["R", "--tracking-uri", URI],
        ["R", "--mlflow.tracking_uri", URI],
        {"run_id": "R", "mlflow.tracking_uri": URI},
    ),
}  # fmt: skip


@pytest.mark.parametrize("command", list(SPELLINGS))
def test_every_command_takes_the_primary_and_the_dashed_spelling(command, capsys):
    """One option style (``--run_id``, ``--data.root``, ``--mlflow.tracking_uri``) for every
    command, and every older dashed spelling still gives the same parsed value."""
    parse = _parsers()[command]
    dashed, primary, expected = SPELLINGS[command]
    old, new = parse(dashed), parse(primary)
    assert old == new
    for key, value in expected.items():
        assert new[key] == value, key
    with pytest.raises(SystemExit) as e:
        parse(["--help"])
    text = capsys.readouterr().out
    assert e.value.code == 0
    for token in primary:  # --help lists every primary spelling
        if token.startswith("--"):
            assert token in text, token


def test_bad_options_are_one_line_naming_the_option(tmp_path, capsys):
    from vdgns import evaluate, simulate

    cases = [
        (["--run_id", "R", "--data.verify", "maybe"], "--data.verify: expected true or false"),
        (["--run_id", "R", "--limit_test_batches", "x"], "--limit_test_batches"),
        (["--run_id", "R", "--data.roots", "D"], r"unknown option --data.roots \(did you mean "),
        (["--data.root", "D"], "--run_id is required"),
        (["--run_id", "R", "--preset", "huge"], "--preset: invalid choice: 'huge'"),
    ]
    for argv, message in cases:
        with pytest.raises(UsageError, match=message) as e:
            evaluate.parse_args(argv)
        assert "\n" not in str(e.value) and "python -m vdgns.evaluate --help" in str(e.value)
    with pytest.raises(UsageError, match="--test_state/--test-state: invalid int value: 'x'"):
        simulate.parse_args(["--run_id", "R", "--test_state", "x"])
    with pytest.raises(UsageError, match="not allowed with argument --video"):
        simulate.parse_args(["--run_id", "R", "--video", "v.gif", "--test_video", "1"])
    (tmp_path / "both.yaml").write_text("video: v.gif\ntest_video: 1\ntest_state: 0\n")
    with pytest.raises(UsageError, match="--video and --test_video: give one of them"):
        simulate.parse_args(["--run_id", "R", "--config", str(tmp_path / "both.yaml")])
    with pytest.raises(UsageError, match="give one of --disc CX CY R and --test_state K"):
        simulate.parse_args(["--run_id", "R"])
    # through the command: one line on stderr, exit status 2
    with pytest.raises(SystemExit) as e:
        simulate.cli_main(["--run-id", "R", "--disc", "0.5", "0.5"])
    err = capsys.readouterr().err
    assert e.value.code == 2 and err.startswith("error: argument --disc") and err.count("\n") == 1


def test_print_config_writes_a_config_file_the_command_reads_back(tmp_path, capsys):
    from vdgns import simulate

    argv = ["--run-id", "R", "--test-state", "2", "--data-root", "D", "--seconds", "1.5"]
    with pytest.raises(SystemExit) as e:
        simulate.parse_args([*argv, "--print_config"])
    text = capsys.readouterr().out
    assert e.value.code == 0
    assert yaml.safe_load(text)["data"]["root"] == "D" and "mlflow:" in text
    (tmp_path / "sim.yaml").write_text(text)
    again = simulate.parse_args(["--config", str(tmp_path / "sim.yaml")])
    assert again.run_id == "R" and again.test_state == 2 and again.seconds == 1.5
    assert again.data.root == "D"
