"""W1 at t = 2, 3 and 3.99 s per material, with and without the walls in the integrator.

    python docs/scripts/rollout_times.py RUN_ID [--trajectories N] [--walls both|on|off]
        [--out FILE.json]

Rolls every test trajectory of the run's data set (or ``N`` of them, balanced over the
materials) out from t = 1 s with :func:`vdgns.evaluation.studies.rollouts`, once with the walls
and once without (``--walls on`` or ``off``: only one), and prints per material the mean W1
with its 95 % trajectory-bootstrap interval, the fraction of particles outside the box and the
mean height error at the last frame. Logs
nothing to MLflow (``vdgns.evaluate`` logs the default rollout, with walls).
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np

os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.evaluate import datamodule_from_run
from vdgns.evaluation import studies

TIMES = (2.0, 3.0, 3.99)


def parse_args(argv: list[str] | None = None):
    p = CommandParser("python docs/scripts/rollout_times.py", __doc__.splitlines()[0])
    p.add_option("run_id", help="MLflow run of `python -m vdgns.fit`")
    p.add_option("--trajectories", type=int, default=None, help="default: every test one")
    p.add_option(
        "--walls", choices=("both", "on", "off"), default="both", help="which integrators (both)"
    )
    add_tracking_argument(p)
    p.add_option("--out", type=Path, default=None, help="write the numbers as JSON here")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    args = parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    run = tracking.get_run(uri, args.run_id)
    dm = datamodule_from_run(tracking.run_config(uri, run), None)
    model = tracking.load_model(uri, run)
    out: dict = {"run_id": args.run_id, "model": model.model_name, "times": TIMES}
    print(
        f"| {model.model_name} {args.run_id[:8]} | walls | "
        + " | ".join(f"W1 at {t} s" for t in TIMES)
        + " | outside at 3.99 s | height error at 3.99 s |"
    )
    print("| --- " * (4 + len(TIMES)) + "|")
    for walls in {"both": (True, False), "on": (True,), "off": (False,)}[args.walls]:
        r = studies.rollouts(model, dm, max_trajectories=args.trajectories, walls=walls, keep=0)
        cols = [int(np.argmin(np.abs(np.asarray(r.time) - t))) for t in TIMES]
        for m, s in r.summary.items():
            cells = [
                f"{s['mean'][c]:.3f} [{s['ci_low'][c]:.3f}, {s['ci_high'][c]:.3f}]" for c in cols
            ]
            outside = r.diagnostics["outside"][m]["mean"][-1]
            height = r.diagnostics["height_error"][m]["mean"][-1]
            print(f"| {m} | {walls} | " + " | ".join(cells) + f" | {outside:.3f} | {height:+.3f} |")
            out.setdefault("walls" if walls else "no_walls", {})[m] = {
                "w1": [float(s["mean"][c]) for c in cols],
                "w1_ci": [[float(s["ci_low"][c]), float(s["ci_high"][c])] for c in cols],
                "outside_final": float(outside),
                "height_error_final": float(height),
                "count": int(s["count"]),
                "n_diverged": int(s["n_diverged"]),
            }
    if args.out:
        args.out.write_text(json.dumps(out, indent=2))


if __name__ == "__main__":
    from vdgns.errors import friendly

    with friendly():
        main()
