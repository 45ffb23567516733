"""How a trained simulator's resting pile moves: the particle speeds of each step of the
resting-pile rollout (`vdgns.resting`: every test state of the material at rest at 2 s, 300
steps, walls in the integrator).

Per step: the median, 90th percentile and largest particle speed over the piles' particles,
and the median over the piles of each pile's centroid speed (the part of the motion the whole
pile shares), of its horizontal part and of its vertical velocity (signed). A pile whose largest speed settles at v moves about 300 v in the check, whose
tolerance for snow is 0.0164 (v below about 5.5e-5 box units per frame). The solver's own
speeds at 2 s are printed below.

Usage: python docs/scripts/rest_drift.py RUN_ID [RUN_ID ...] [--material snow]
"""

from __future__ import annotations

import numpy as np
import torch

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.evaluation.studies import evaluating
from vdgns.models.rollout import rollout
from vdgns.resting import _windows, at_rest, encodings
from vdgns.simulate import load_trained_run

STEPS = (1, 2, 3, 5, 10, 20, 50, 100, 200, 300)


def pile_rollout(uri: str, run_id: str, material: str, start: int, steps: int):
    """The resting-pile check's rollout of a run (walls in the integrator): the trained run, the
    test split, the at-rest trajectories, their window ``(N, C + 1, 2)``, the predicted
    positions ``(steps, N, 2)`` and each pile's particle span (``bounds``)."""
    trained = load_trained_run(uri, run_id)
    model = trained.model
    ds = VideoStateDataModule(root=str(trained.data_root(None))).dataset("test")
    trajs = at_rest(ds, material, start)
    window, batch, bounds = _windows(ds, trajs, start, ds.history)
    with evaluating(model):
        pred, _ = rollout(
            model, window, batch, encodings(model, ds, trajs), steps, escape=None, walls=True
        )
    return trained, ds, trajs, window, pred.cpu(), bounds


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(prog="python docs/scripts/rest_drift.py", description=__doc__.split("\n")[0])
    p.add_option("run_ids", nargs="+", help="runs of vdgns.fit")
    p.add_option("--material", default="snow", help="sand or snow (snow)")
    p.add_option("--start", type=int, default=200, help="first frame (200: t = 2 s)")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    for run_id in args.run_ids:
        trained, ds, trajs, window, pred, bounds = pile_rollout(
            uri, run_id, args.material, args.start, STEPS[-1]
        )
        path = torch.cat([window[:, -1:].transpose(0, 1), pred]).numpy()  # (T + 1, N, 2)
        v = np.diff(path, axis=0)  # v[s - 1]: the velocity of predicted step s
        speed = np.linalg.norm(v, axis=2)
        spans = list(zip(bounds[:-1], bounds[1:]))
        print(
            f"\n{trained.model_name} {run_id[:8]}: {args.material}, {len(trajs)} piles at rest "
            f"at frame {args.start}, particle speed per predicted step [box units / frame]\n"
        )
        print(
            "| step | median | 90th percentile | largest | centroid speed | its horizontal "
            "part | its vertical velocity |"
        )
        print("| --- | --- | --- | --- | --- | --- | --- |")
        for s in STEPS:
            centroid = np.stack([v[s - 1, a:b].mean(0) for a, b in spans])  # (piles, 2)
            med = np.median(np.linalg.norm(centroid, axis=1))
            q = speed[s - 1]
            print(
                f"| {s} | {np.median(q):.2e} | {np.quantile(q, 0.9):.2e} | {q.max():.2e} | "
                f"{med:.2e} | {np.median(np.abs(centroid[:, 0])):.2e} | "
                f"{np.median(centroid[:, 1]):+.2e} |"
            )
    now = [ds.read_positions(k, slice(args.start - 1, args.start + 1)) for k in trajs]
    solver = np.concatenate([np.linalg.norm(q[1] - q[0], axis=1) for q in now])
    print(
        f"\nsolver at frame {args.start}: median {np.median(solver):.2e}, largest {solver.max():.2e}"
    )


if __name__ == "__main__":
    main()
