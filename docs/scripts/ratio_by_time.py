"""Where in time a pair's one-step VDGNS/baseline ratio comes from, for one material.

On every n-th test state, Table 1's one-step MSE (`studies.one_step`, its pairing and draw) of
both runs, for the states of ``--material``: the mean MSE of each run and their ratio in
windows of frames (the first of them from t = 1 s, where Table 1 starts), and the spread of
the ratio over the test trajectories (each trajectory's mean MSE, VDGNS over baseline).

Usage: python docs/scripts/ratio_by_time.py BASELINE_RUN VDGNS_RUN [--material sand] [--stride N]
"""

from __future__ import annotations

import numpy as np
import torch

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.data.schema import MATERIALS
from vdgns.evaluate import datamodule_from_run
from vdgns.evaluation import studies
from vdgns.simulate import load_trained_run

#: frame windows (100 frames per second)
WINDOWS = ((100, 150), (150, 200), (200, 300), (300, 400))


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(
        prog="python docs/scripts/ratio_by_time.py", description=__doc__.split("\n")[0]
    )
    p.add_option("baseline", help="baseline run of vdgns.fit")
    p.add_option("vdgns", help="VDGNS run of vdgns.fit (trained on the same data)")
    p.add_option("--material", default="sand", choices=list(MATERIALS), help="(sand)")
    p.add_option("--stride", type=int, default=5, help="every n-th test state (5)")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    results = []
    for run_id in (args.baseline, args.vdgns):
        trained = load_trained_run(uri, run_id)
        dm = datamodule_from_run(trained.config, None, verify=False)
        with torch.no_grad():
            results.append(studies.one_step(trained.model.eval(), dm, state_stride=args.stride))
    base, vd = results
    if not np.array_equal(base.trajectory, vd.trajectory) or not np.array_equal(
        base.frame, vd.frame
    ):
        raise SystemExit("the two runs' test states differ: were they trained on the same data?")
    sel = base.material == MATERIALS.index(args.material)
    frame, traj = base.frame[sel], base.trajectory[sel]
    b, v = base.mse[sel] * 1e8, vd.mse[sel] * 1e8
    print(f"{args.material}, every {args.stride}-th test state; one-step MSE x1e-8")
    print("| frames | states | baseline | VDGNS | ratio |")
    print("| --- | --- | --- | --- | --- |")
    for lo, hi in (*WINDOWS, (WINDOWS[0][0], WINDOWS[-1][1])):
        w = (frame >= lo) & (frame < hi)
        if w.any():
            print(
                f"| {lo}-{hi - 1} | {int(w.sum())} | {b[w].mean():.4g} | {v[w].mean():.4g} "
                f"| {v[w].mean() / b[w].mean():.2f} |"
            )
    ratio = np.array([v[traj == t].mean() / b[traj == t].mean() for t in np.unique(traj)])
    q = np.percentile(ratio, [0, 25, 50, 75, 100])
    print(
        f"per-trajectory ratio over {len(ratio)} trajectories: min {q[0]:.2f}, quartiles "
        f"{q[1]:.2f} / {q[2]:.2f} / {q[3]:.2f}, max {q[4]:.2f}"
    )


if __name__ == "__main__":
    main()
