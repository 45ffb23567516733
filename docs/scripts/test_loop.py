"""Lightning's test loop (the ``test/*`` metrics) of a trained run, with each video read and
encoded once and with every state reading and encoding its own, timed.

    python docs/scripts/test_loop.py RUN_ID [--batches N] [--threads N] [--mlflow.tracking_uri URI]

Runs ``trainer.test`` without callbacks on the run's test split twice: as ``vdgns.fit`` and
``vdgns.evaluate`` do now (the test split keeps each trajectory's positions and each video once
read, ``StateDataset.cache_bytes``; VDGNS encodes each paired video once per loop,
``Simulator.reuse_encodings``), and with both off (every state reads its window and its paired
video from the HDF5 file and encodes that video, as before). Prints the seconds and the
``test/*`` metrics of each and their largest relative difference, after a warm-up of two
batches. Logs nothing.
"""

from __future__ import annotations

import os
import time

import torch

os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.evaluate import datamodule_from_run
from vdgns.quiet import no_leafspec_warning, no_litlogger_tip


def test_loop(model, dm, batches: float | int, once: bool) -> tuple[float, dict[str, float]]:
    import lightning as L

    dm.datasets.clear()  # a fresh split, nothing held from the other variant
    if not once:  # the split the loop reads (setup("test") takes this one) reads every sample
        dm.dataset("test").cache_bytes = 0
    model.reuse_encodings = once
    with no_litlogger_tip():
        trainer = L.Trainer(
            logger=False,
            callbacks=[],
            accelerator="cpu",
            devices=1,
            enable_checkpointing=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            limit_test_batches=batches,
        )
    t0 = time.perf_counter()
    with no_leafspec_warning():
        (out,) = trainer.test(model, datamodule=dm, verbose=False)
    seconds = time.perf_counter() - t0
    return seconds, {k: float(v) for k, v in out.items()}


def main(argv: list[str] | None = None) -> None:
    p = CommandParser("python docs/scripts/test_loop.py", __doc__.splitlines()[0])
    p.add_option("run_id", help="MLflow run of `python -m vdgns.fit`")
    p.add_option("--batches", type=int, default=0, help="test batches (0: all)")
    p.add_option("--threads", type=int, default=2, help="torch threads")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    torch.set_num_threads(args.threads)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    run = tracking.get_run(uri, args.run_id)
    dm = datamodule_from_run(tracking.run_config(uri, run), None, verify=False)
    model = tracking.load_model(uri, run)
    batches = args.batches or 1.0
    test_loop(model, dm, 2, True)  # warm-up: imports, the compiled kernels, the first reads
    results = {}
    for once in (True, False):
        seconds, values = test_loop(model, dm, batches, once)
        results[once] = values
        what = "once per video" if once else "per state (before)"
        held = dm.dataset("test")._held_bytes / 2**20
        print(
            f"{what:<20} {seconds:7.1f} s  {dm.hparams.batch_size}-state batches, {batches}; "
            f"the test split held {held:.0f} MiB"
        )
        for key, value in values.items():
            print(f"    {key:<28} {value:.6g}")
    diff = max(
        abs(results[True][k] - results[False][k]) / max(abs(results[False][k]), 1e-30)
        for k in results[False]
    )
    print(f"largest relative difference of the test/* metrics: {diff:.2e}")


if __name__ == "__main__":
    main()
