"""``python -m vdgns.evaluate --run_id ID [--mlflow.tracking_uri URI] [--checkpoint PATH]
[--data.root DIR] [--preset paper|tiny] [--config FILE]``

Re-runs the paper's evaluation (:mod:`vdgns.evaluation.callbacks`) on a trained run and logs it into that
same MLflow run: the model is the run's logged model (``runs:/ID/model``; else its best
checkpoint artifact) or ``--checkpoint``; the data module is the run's, rebuilt from the ``data``
section of its logged ``config.yaml`` (``--data.root`` moves it); the evaluation sizes are those of the
preset (the run's ``preset`` tag by default) in ``conf/fit/``, or of the ``trainer.callbacks``
list of ``--config``. Examples::

    python -m vdgns.evaluate --run_id 0123abcd...
    python -m vdgns.evaluate --run_id 0123abcd... --preset tiny --data.root data/tiny
    python -m vdgns.evaluate --run_id 0123abcd... --checkpoint checkpoints/1/0123abcd.../best.ckpt
"""

from __future__ import annotations

import inspect
import os
import sys
import time

from vdgns import tracking
from vdgns.config import (
    PRESETS,
    CommandParser,
    add_data_arguments,
    add_run_arguments,
    add_tracking_argument,
)
from vdgns.errors import UsageError

#: Metrics whose last step is the run's last training step (Lightning logs ``epoch`` with all).
STEP_KEYS = ("epoch", "train/loss", "val/loss")


def _batches(text: str | int | float) -> int | float:
    """Lightning's limit convention: "3" is three batches, "0.5" half of them, "1.0" all."""
    import argparse

    if isinstance(text, int | float):
        return text
    try:
        return int(text) if text.isdigit() else float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"expected a fraction (1.0 = all) or a count of batches, got {text!r}"
        ) from None


def parse_args(argv: list[str]):
    p = CommandParser(
        "python -m vdgns.evaluate",
        "Evaluate a trained vdgns/baseline run (Table 1, Figure 1, rollouts) and "
        "log the results into the same MLflow run.",
    )
    add_run_arguments(p)
    add_tracking_argument(p)
    add_data_arguments(p)
    p.add_option(
        "--preset", choices=PRESETS, default=None, help="evaluation sizes (default: run's tag)"
    )
    p.add_option(
        "--config",
        default=None,
        help="a YAML file whose trainer.callbacks list replaces the preset's (vdgns.fit layout)",
    )
    p.add_option("--accelerator", default="auto", help="Lightning accelerator (auto, cpu, gpu)")
    p.add_option(
        "--limit_test_batches",
        type=_batches,
        default=1.0,
        help="test batches of the test loop's test/* metrics: a fraction (1.0 = all) or a count",
    )
    return p.parse_args(argv)


# ---------------------------------------------------------------------------- the data


def datamodule_from_run(config: dict, root: str | None, verify: bool | None = None):
    """The run's :class:`VideoStateDataModule`, from the ``data`` section of its logged
    ``config.yaml`` (:func:`vdgns.tracking.run_config`), at ``root`` if given.

    Whether the files are verified is this evaluation's choice (``verify``, default the data
    module's), never the training run's. Options the run has and this version does not are
    left out (a run made by an older version).
    """
    from vdgns.data.datamodule import VideoStateDataModule
    from vdgns.data.dataset import DataError, resolve_root

    known = set(inspect.signature(VideoStateDataModule.__init__).parameters) - {"self", "verify"}
    kwargs = {k: v for k, v in (config.get("data") or {}).items() if k in known}
    if verify is not None:
        kwargs["verify"] = verify
    if root is not None:
        kwargs["root"] = root
    if not kwargs.get("root"):
        raise UsageError("the run's config.yaml has no data.root: pass --data.root DIR")
    path = resolve_root(kwargs["root"])
    if not path.is_dir():
        where = "--data.root" if root is not None else "the run's data.root"
        raise DataError(
            f"data folder {path} ({where}) does not exist: pass --data.root DIR, or make it "
            f"with `make data PRESET=<preset>`"
        )
    kwargs["root"] = str(path)
    kwargs["num_workers"] = 0
    return VideoStateDataModule(**kwargs)


def _last_step(uri: str, run_id: str) -> int | None:
    """The run's last logged training step (the evaluation is logged at it), if any."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    steps = [m.step for key in STEP_KEYS for m in client.get_metric_history(run_id, key)]
    return max(steps, default=None)


# ---------------------------------------------------------------------------- main


def main(argv: list[str] | None = None) -> dict[str, list[str]]:
    """Evaluate; returns ``{callback key: names logged}``."""
    args = parse_args(list(sys.argv[1:] if argv is None else argv))
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    tracking.configure_client()
    tracking.prepare_store(uri)
    run = tracking.get_run(uri, args.run_id)
    tags = run.data.tags
    preset = args.preset or (tags.get("preset") if tags.get("preset") in PRESETS else "paper")
    dm = datamodule_from_run(tracking.run_config(uri, run), args.data.root, args.data.verify)
    if tags.get("dataset_hash") not in (None, dm.dataset_hash):
        print(
            f"WARNING: {dm.root} is data set {dm.dataset_hash}, the run trained on "
            f"{tags['dataset_hash']}",
            file=sys.stderr,
        )
    model = tracking.load_model(uri, run, args.checkpoint)

    import lightning as L
    from lightning.pytorch.loggers import MLFlowLogger

    from vdgns.evaluation.callbacks import default_callbacks
    from vdgns.quiet import no_leafspec_warning, no_litlogger_tip

    callbacks = default_callbacks(preset, args.config)
    step = _last_step(uri, args.run_id)
    for cb in callbacks:
        cb.log_step = step
    logger = MLFlowLogger(tracking_uri=uri, run_id=args.run_id)
    with no_litlogger_tip():
        trainer = L.Trainer(
            logger=logger,
            callbacks=callbacks,
            accelerator=args.accelerator,
            devices=1,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            limit_test_batches=args.limit_test_batches,
        )
    print(f"evaluating {tags.get('model')} run {args.run_id} on {dm.root} (preset {preset})")
    t0 = time.perf_counter()
    with no_leafspec_warning():
        trainer.test(model, datamodule=dm, verbose=False)
    loop = time.perf_counter() - t0 - sum(cb.seconds for cb in callbacks if cb.applies(model))
    n = args.limit_test_batches
    if isinstance(n, int):
        share = f"{n} batch{'es' * (n != 1)}"
    else:
        share = "all" if n == 1 else f"{n:g} of the batches"
    print(f"  {'test loop':<11} {loop:6.1f} s  test/* metrics, {share} (--limit_test_batches)")

    logged = {cb.key: cb.logged for cb in callbacks}
    for cb in callbacks:
        if not cb.applies(model):
            print(f"  {cb.key:<11} n/a for {model.model_name}")
            continue
        names = [n for n in cb.logged if n.startswith("evaluation/")]
        n_metrics = len(set(cb.logged) - set(names))
        status = "FAILED (see evaluation/errors)" if cb.result is None else f"{cb.seconds:6.1f} s"
        print(f"  {cb.key:<11} {status}  {n_metrics:3d} metrics  {', '.join(names)}")
    print(f"\nlogged into MLflow run {args.run_id} [{uri}]")
    exp = run.info.experiment_id
    print(f"  browse: {tracking.ui_command(uri)}  ->  #/experiments/{exp}/runs/{args.run_id}")
    return logged


def cli_main() -> int:
    """``main`` with user errors as one line on stderr and exit status 2."""
    from vdgns.errors import run_main

    return run_main(main)


if __name__ == "__main__":
    sys.exit(cli_main())
