"""The W1 of a trained run's test rollouts by the compiled solver and by scipy/POT, timed.

    python docs/scripts/w1_solvers.py RUN_ID [--mlflow.tracking_uri URI]

Rolls every test trajectory of the run's data set out from t = 1 s
(:func:`vdgns.evaluation.studies.rollouts`, walls), then computes the W1 curves of the same
predictions with :func:`vdgns.evaluation.metrics.wasserstein_curves` through the compiled solver
(``vdgns.models.kernels.w1_curves``), through scipy's assignment and POT's simplex
(``kernels.disabled()``), and through the compiled solver again, on torch's threads, and prints
the times and the largest relative difference. Logs nothing.
"""

from __future__ import annotations

import contextlib
import os
import time

import numpy as np
import torch

os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.evaluate import datamodule_from_run
from vdgns.evaluation import metrics, studies
from vdgns.models import kernels


def main(argv: list[str] | None = None) -> None:
    p = CommandParser("python docs/scripts/w1_solvers.py", __doc__.splitlines()[0])
    p.add_option("run_id", help="MLflow run of `python -m vdgns.fit`")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    run = tracking.get_run(uri, args.run_id)
    dm = datamodule_from_run(tracking.run_config(uri, run), None)
    model = tracking.load_model(uri, run)
    seen: dict = {}
    curves = metrics.wasserstein_curves

    def kept(pairs, method="auto", workers=1):
        seen["pairs"] = pairs
        return curves(pairs, method, workers)

    metrics.wasserstein_curves = kept
    t0 = time.perf_counter()
    studies.rollouts(model, dm, keep=0)
    metrics.wasserstein_curves = curves
    pairs, threads = seen["pairs"], torch.get_num_threads()
    print(
        f"{model.model_name} {args.run_id[:8]}: the rollout study {time.perf_counter() - t0:.1f} s"
    )
    out = {}
    for name, ctx in (
        ("compiled", contextlib.nullcontext),
        ("scipy/POT", kernels.disabled),
        ("compiled", contextlib.nullcontext),
    ):
        with ctx():
            t0 = time.perf_counter()
            out.setdefault(name, curves(pairs, "auto", threads))
            seconds = time.perf_counter() - t0
        print(f"  W1 of {len(pairs)} rollouts x {len(pairs[0][0])} frames, {name}: {seconds:.1f} s")
    worst = max(
        float(np.nanmax(np.abs(a - b) / np.maximum(np.abs(b), 1e-300)))
        for a, b in zip(out["compiled"], out["scipy/POT"])
    )
    last = np.mean([c[-1] for c in out["compiled"]])
    print(f"  largest relative difference {worst:.1e}; mean W1 at the last frame {last:.3f}")


if __name__ == "__main__":
    from vdgns.errors import friendly

    with friendly():
        main()
