"""``python -m vdgns.fit --model {vdgns,baseline} [--preset tiny] [--section.key value ...]``

Trains VDGNS or the one-hot baseline with the paper's hyper-parameters from ``conf/`` (LightningCLI:
every ``__init__`` argument of the model, the data module and the Trainer is an option, and
``--help`` lists them all), logging everything to MLflow. Examples::

    python -m vdgns.fit --model vdgns
    python -m vdgns.fit --model baseline --preset tiny --trainer.max_epochs 5
    python -m vdgns.fit --model vdgns --model.gns.latent_size 128 --data.pairing any
    python -m vdgns.fit --model vdgns --resume last          # continue the latest vdgns run
    MLFLOW_TRACKING_URI=http://127.0.0.1:5000 python -m vdgns.fit --model vdgns
"""

from __future__ import annotations

import json
import os
import sys
import tempfile
from dataclasses import asdict, is_dataclass
from pathlib import Path

from vdgns.config import PRESETS, fit_files
from vdgns.errors import UsageError
from vdgns.tracking import MLflowConfig


def _pop_choice(argv: list[str], flag: str, choices, default: str) -> tuple[str, list[str]]:
    """Take ``--flag NAME`` / ``--flag=NAME`` (a bare name, not ``--flag.key``) out of argv."""
    rest, value = [], default
    i = 0
    while i < len(argv):
        a = argv[i]
        if a == flag or a.startswith(flag + "="):
            if a == flag:
                if i + 1 >= len(argv):
                    raise UsageError(f"{flag} needs a value: one of {', '.join(choices)}")
                value, i = argv[i + 1], i + 2
            else:
                value, i = a.split("=", 1)[1], i + 1
            if value not in choices:
                raise UsageError(
                    f"{flag} {value!r} is not known: choose one of {', '.join(choices)}"
                )
            continue
        rest.append(a)
        i += 1
    return value, rest


def build_cli(model: str, preset: str, args: list[str]):
    """The LightningCLI of ``model`` (instantiated, not run)."""
    from lightning.pytorch.cli import LightningCLI

    from vdgns.data.datamodule import VideoStateDataModule
    from vdgns.models.simulator import MODELS
    from vdgns.quiet import no_litlogger_tip

    class CLI(LightningCLI):
        def add_arguments_to_parser(self, parser) -> None:
            parser.add_class_arguments(MLflowConfig, "mlflow")
            parser.add_argument(
                "--resume",
                type=str | None,
                default=None,
                help="continue a killed run from its last checkpoint, in the same MLflow run: 'last' "
                "(the latest run of this model in the experiment) or an MLflow run id",
            )
            parser.add_argument(
                "--fork",
                type=str | None,
                default=None,
                help="continue a run's training from its last checkpoint in a new MLflow run "
                "(e.g. to more steps), leaving that run, its model and its evaluation as they "
                "are: an MLflow run id",
            )
            parser.add_argument(
                "--checkpoint_dir",
                type=str,
                default="checkpoints",
                help="checkpoints go to <checkpoint_dir>/<experiment id>/<run id>/",
            )
            parser.add_argument(
                "--checkpoint_every_n_steps",
                type=int | None,
                default=None,
                help="how often last.ckpt is written (default: the config's, 500 steps)",
            )
            parser.add_argument(
                "--ema_decay",
                type=float | None,
                default=None,
                help="validate, select, test and log an exponential moving average of the "
                "weights with this decay per step (e.g. 0.999); default: the weights as trained",
            )
            parser.add_argument(
                "--evaluate",
                type=bool,
                default=True,
                help="run the evaluation callbacks on the test split at the end",
            )
            parser.link_arguments("data.history", "model.history")
            parser.link_arguments("seed_everything", "data.seed", compute_fn=_seed_of)

        def parse_arguments(self, parser, args) -> None:
            check_options(parser, args)
            super().parse_arguments(parser, args)

    description = f"Train {model} ({'--model vdgns|baseline'}); preset {preset!r}. " + (
        __doc__ or ""
    )
    with no_litlogger_tip():
        return CLI(
            MODELS[model],
            VideoStateDataModule,
            args=args,
            run=False,
            save_config_callback=None,
            seed_everything_default=0,
            auto_configure_optimizers=False,
            parser_kwargs={
                "default_config_files": [str(f) for f in fit_files(model, preset)],
                "description": description,
                "prog": "python -m vdgns.fit",
            },
        )


def check_options(parser, args) -> None:
    """A :class:`UsageError` naming the closest valid options for every unknown ``--option``.

    Only options that no known option explains are reported: not a known key, an abbreviation
    of one, or a key below a known group (``--trainer.callbacks...``, ``--model.gns...``).
    """
    import difflib

    known = [k for k in parser._option_string_actions if k.startswith("--")]
    # groups whose sub-keys the parser does not list (a callback's init_args, a logger's)
    free = [k for k in known if not any(o.startswith(k + ".") for o in known)]
    bad = []
    for token in args or []:
        if not token.startswith("--") or "+" in token:
            continue
        key = token.split("=", 1)[0]
        if any(k.startswith(key) for k in known) or any(key.startswith(k + ".") for k in free):
            continue
        close = difflib.get_close_matches(key, known, n=3, cutoff=0.6)
        hint = f" (did you mean {' or '.join(close)}?)" if close else ""
        bad.append(f"{key}{hint}")
    if bad:
        raise UsageError(
            f"unknown option{'s' if len(bad) > 1 else ''} {', '.join(bad)}; "
            "`python -m vdgns.fit --help` lists every option"
        )


def _seed_of(seed) -> int:
    """``seed_everything`` (an int, or True/False) as the data module's pairing seed."""
    return seed if isinstance(seed, int) and not isinstance(seed, bool) else 0


def _check_same_model(
    run_id: str,
    ckpt_path: Path,
    model_name: str,
    model,
    ema_decay: float | None = None,
    fork: bool = False,
) -> None:
    """Stop before resuming (or forking) a run with model options other than those it was
    trained with (a default changed since, or an option given differently): its checkpoint
    would not load, or would go on as another model. A fork may change the options that only
    schedule training (``SCHEDULE_OPTIONS``); a resumed run keeps the options its MLflow params
    record. The same for ``--ema_decay``: a run averaged from its start, or not at all."""
    import torch

    from vdgns.models.simulator import SCHEDULE_OPTIONS, checkpoint_hparams

    def plain(value):
        return asdict(value) if is_dataclass(value) else value

    saved = torch.load(ckpt_path, map_location="cpu", weights_only=False)
    averaged = "current_model_state" in saved
    if averaged != (ema_decay is not None):
        raise UsageError(
            f"run {run_id} was trained "
            + (
                "with --ema_decay: pass its value (the run's param ema_decay)"
                if averaged
                else "without --ema_decay: leave it out"
            )
            + " to resume or fork it"
        )
    trained = checkpoint_hparams(model_name, saved.get("hyper_parameters") or {})
    differ = [
        (k, plain(trained[k]), plain(v))
        for k, v in model.hparams.items()
        if k in trained and plain(trained[k]) != plain(v) and not (fork and k in SCHEDULE_OPTIONS)
    ]
    if differ:
        given = ", ".join(f"--model.{k} {now!r} (the run's: {then!r})" for k, then, now in differ)
        raise UsageError(
            f"run {run_id} was trained with other model options than this command gives: {given}; "
            f"pass the run's values to resume or fork it (its config.yaml has them all)"
        )


def _let_ddp_skip_held_parameters(trainer, model) -> None:
    """A VDGNS with ``model.encoder_steps`` stops giving its video encoder gradients part-way;
    DDP then needs to look for parameters without gradients each step, or it stops at the
    first held step. Switched on here, so the same command runs on one process or several."""
    from lightning.pytorch.strategies import DDPStrategy

    if isinstance(trainer.strategy, DDPStrategy) and model.hparams.get("encoder_steps") is not None:
        trainer.strategy._ddp_kwargs["find_unused_parameters"] = True


def main(argv: list[str] | None = None) -> str | None:
    """Train; returns the MLflow run id (None on ranks other than 0)."""
    argv = list(sys.argv[1:] if argv is None else argv)
    from vdgns.models.simulator import MODELS

    model_name, argv = _pop_choice(argv, "--model", list(MODELS), "vdgns")
    preset, argv = _pop_choice(argv, "--preset", PRESETS, "paper")
    saved, sys.argv = sys.argv, sys.argv[:1]  # the CLI reads `argv` only (DDP re-launches `saved`)
    try:
        cli = build_cli(model_name, preset, argv)
    finally:
        sys.argv = saved
    return run(cli, model_name, preset)


def run(cli, model_name: str, preset: str) -> str | None:
    from lightning.fabric.utilities.rank_zero import rank_zero_only

    from vdgns import tracking
    from vdgns.quiet import no_leafspec_warning
    from vdgns.tracking.checkpoint import AtomicCheckpointIO
    from vdgns.tracking.logger import ResumableMLFlowLogger
    from vdgns.tracking.version import code_version

    cfg = cli.config
    trainer, model, dm = cli.trainer, cli.model, cli.datamodule
    uri = tracking.resolve_tracking_uri(cfg.mlflow.tracking_uri)
    tracking.configure_client()
    tracking.prepare_store(uri)
    rank0 = rank_zero_only.rank == 0

    run_id = ckpt_path = None
    ckpt_root = Path(cfg.checkpoint_dir)
    if cfg.resume and cfg.fork:
        raise UsageError(
            "--resume and --fork both given: --resume continues a run in place, --fork in a new "
            "run; pass one"
        )
    source = cfg.resume or cfg.fork
    if source:
        what = "--resume" if cfg.resume else "--fork"
        previous = (
            tracking.latest_run(uri, cfg.mlflow.experiment, model_name)
            if source == "last"
            else tracking.get_run(uri, source)
        )
        if previous is None:
            raise tracking.TrackingError(
                f"{what} last: no {model_name} run in experiment {cfg.mlflow.experiment!r} of {uri}; "
                f"start one without {what}"
            )
        if previous.data.tags.get("model", model_name) != model_name:
            raise UsageError(
                f"run {previous.info.run_id} is a {previous.data.tags.get('model')} run; "
                f"{what[2:]} it with --model {previous.data.tags.get('model')}"
            )
        source = previous.info.run_id
        trained_on = previous.data.tags.get("dataset_hash")
        if trained_on and trained_on != dm.dataset_hash:
            raise UsageError(
                f"run {source} trained on data set {trained_on}, but {dm.root} is "
                f"{dm.dataset_hash}: {what[2:]} it on the data it started with (--data.root), or "
                f"start a new run without {what}"
            )
        ckpt_path = ckpt_root / previous.info.experiment_id / source / "last.ckpt"
        if not ckpt_path.exists():
            raise UsageError(
                f"run {source} has no checkpoint {ckpt_path} to {what[2:]} from (was it made "
                f"with another --checkpoint_dir?)"
            )
        _check_same_model(source, ckpt_path, model_name, model, cfg.ema_decay, fork=bool(cfg.fork))
        if cfg.resume:
            run_id = source

    meta = dm.metadata
    seed = cfg.seed_everything
    tags = {
        "model": model_name,
        "preset": str(meta.get("preset", preset)),
        "dataset": str(dm.root),
        "dataset_hash": dm.dataset_hash,  # of the files as verified (metadata.json's if skipped)
        "dataset_verified": str(dm.verification.verified).lower(),
        "seed": str(seed),
        "code_version": code_version(),
        **({"forked_from": source} if cfg.fork else {}),
        **cfg.mlflow.tags,
    }
    run_name = cfg.mlflow.run_name or f"{model_name}-{tags['preset']}-s{seed}"
    logger = ResumableMLFlowLogger(
        experiment_name=cfg.mlflow.experiment,
        run_name=run_name,
        tracking_uri=uri,
        tags=tags,
        log_model=False,
        run_id=run_id,
        resume=cfg.resume is not None,
    )
    trainer.loggers = [logger, *trainer.loggers]
    trainer.strategy.checkpoint_io = AtomicCheckpointIO()
    _let_ddp_skip_held_parameters(trainer, model)
    if cfg.ema_decay is not None:  # after the checkpoint writers (vdgns.models.averaging)
        from vdgns.models.averaging import WeightEMA

        trainer.callbacks.append(WeightEMA(cfg.ema_decay))
    if cfg.checkpoint_every_n_steps:
        for cb in trainer.checkpoint_callbacks:
            if cb._every_n_train_steps:  # the step-based last.ckpt writer
                cb._every_n_train_steps = cfg.checkpoint_every_n_steps
    if rank0:
        run_id = logger.run_id
        if cfg.resume is not None:  # a stopped run shows FAILED or KILLED until it ends again
            logger.experiment.update_run(run_id, status="RUNNING")
        ckpt_dir = ckpt_root / logger.experiment_id / run_id
        for cb in trainer.checkpoint_callbacks:
            cb.dirpath = str(ckpt_dir)
        if cfg.resume is None:
            params = {
                k: v
                for k, v in _flatten(cli.parser.dump(cfg, format="json")).items()
                if not k.startswith(("trainer.callbacks", "config"))
            }
            logger.log_hyperparams(params)
            with tempfile.TemporaryDirectory() as tmp:
                (Path(tmp) / "config.yaml").write_text(cli.parser.dump(cfg, skip_none=False))
                (Path(tmp) / "metadata.json").write_text(json.dumps(meta, indent=2))
                logger.experiment.log_artifact(run_id, str(Path(tmp) / "config.yaml"))
                logger.experiment.log_artifact(run_id, str(Path(tmp) / "metadata.json"))
    with no_leafspec_warning():
        trainer.fit(model, datamodule=dm, ckpt_path=str(ckpt_path) if ckpt_path else None)
    if trainer.interrupted:
        if rank0:
            print(
                f"interrupted: resume with `python -m vdgns.fit --model {model_name} --resume {run_id}`"
            )
        return run_id if rank0 else None
    best = next(
        (cb.best_model_path for cb in trainer.checkpoint_callbacks if cb.best_model_path), ""
    )
    if cfg.evaluate:  # test metrics and the evaluation callbacks, on the best weights
        with no_leafspec_warning():
            trainer.test(model, datamodule=dm, ckpt_path=best or None, verbose=False)
    elif best:  # the run's model is its best checkpoint's, evaluated or not
        _load_weights(model, best)
    if not rank0:
        return None
    _log_model(uri, run_id, model, trainer)
    exp = logger.experiment_id
    print(f"\nMLflow run {run_id} ({run_name}) in experiment {cfg.mlflow.experiment!r} [{uri}]")
    print(f"  browse: {tracking.ui_command(uri)}  ->  #/experiments/{exp}/runs/{run_id}")
    print(f"  model:  mlflow.pytorch.load_model('runs:/{run_id}/model')")
    return run_id


def _load_weights(model, path: str) -> None:
    """The weights of the checkpoint at ``path`` (of this run) into ``model``."""
    import torch

    state = torch.load(path, map_location=model.device, weights_only=False)["state_dict"]
    model.load_state_dict(state)


def _log_model(uri: str, run_id: str, model, trainer) -> None:
    """Checkpoints as artifacts and the model with ``mlflow.pytorch`` (loadable by run id)."""
    import mlflow

    from vdgns.quiet import no_pickle_warning

    client = mlflow.MlflowClient(tracking_uri=uri)
    for cb in trainer.checkpoint_callbacks:
        for path in {cb.best_model_path, cb.last_model_path} - {""}:
            if os.path.exists(path):
                client.log_artifact(run_id, path, artifact_path="checkpoints")
    mlflow.set_tracking_uri(uri)
    with mlflow.start_run(run_id=run_id), no_pickle_warning():
        trainer_ref, model._trainer = model._trainer, None  # do not pickle the trainer
        try:
            mlflow.pytorch.log_model(
                model.cpu().eval(),
                name="model",
                serialization_format="pickle",
                pip_requirements=["torch", "lightning", "torch-geometric", "scipy", "vdgns"],
            )
        finally:
            model._trainer = trainer_ref


def _flatten(text: str) -> dict[str, str]:
    out: dict[str, str] = {}

    def walk(node, prefix=""):
        if isinstance(node, dict):
            for k, v in node.items():
                walk(v, f"{prefix}{k}.")
        else:
            out[prefix.rstrip(".")] = (
                json.dumps(node) if isinstance(node, (list, dict)) else str(node)
            )

    walk(json.loads(text))
    return out


def cli_main() -> int:
    """``main`` with user errors as one line on stderr and exit status 2."""
    from vdgns.errors import run_main

    return run_main(main)


if __name__ == "__main__":
    sys.exit(cli_main())
