"""Which particle of each resting pile moves farthest in the resting-pile check, and where it sits.

The check of `vdgns.resting` (every test state of the material at rest at 2 s, 300 predicted
steps, walls in the integrator) fails a pile when its farthest-moving particle leaves the
tolerance. Per pile this prints that particle's largest displacement, the second largest of the
pile (close to the first: the pile moves as a whole; far below: one particle alone), the
particle's start (height above the floor, depth below the top of its column, distance to the
nearest side wall), its neighbours within the connectivity radius against the pile's median,
and its displacement after the last step.

Usage: python docs/scripts/rest_movers.py RUN_ID [RUN_ID ...] [--material snow]
"""

from __future__ import annotations

import numpy as np
from rest_drift import pile_rollout  # docs/scripts/rest_drift.py, beside this script

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument

COLUMN = 0.01  # half width (box units) of the column above a particle


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(prog="python docs/scripts/rest_movers.py", description=__doc__.split("\n")[0])
    p.add_option("run_ids", nargs="+", help="runs of vdgns.fit")
    p.add_option("--material", default="snow", help="sand or snow (snow)")
    p.add_option("--start", type=int, default=200, help="first frame (200: t = 2 s)")
    p.add_option("--steps", type=int, default=300, help="predicted steps (300, the check's)")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    for run_id in args.run_ids:
        trained, _, trajs, window, pred, bounds = pile_rollout(
            uri, run_id, args.material, args.start, args.steps
        )
        model = trained.model
        start = window[:, -1].numpy()
        motion = (pred - window[:, -1][None]).norm(dim=2).numpy().max(0)  # (N,)
        final = pred[-1].numpy() - start
        lo, hi = model.stats.bounds[:, 0].numpy(), model.stats.bounds[:, 1].numpy()
        radius = model.stats.radius
        print(
            f"\n{trained.model_name} {run_id[:8]}: {args.material}, {len(trajs)} piles at rest at "
            f"frame {args.start}, {args.steps} steps, walls; the farthest-moving particle of each\n"
        )
        print(
            "| pile | particles | its largest motion | second largest | height above floor | "
            "below the top of its column | to the nearest side wall | neighbours (pile median) "
            "| its displacement dx, dy |"
        )
        print("| --- | --- | --- | --- | --- | --- | --- | --- | --- |")
        for i, (a, b) in enumerate(zip(bounds[:-1], bounds[1:])):
            pile, moved = start[a:b], motion[a:b]
            j = int(moved.argmax())
            x, y = pile[j]
            column = np.abs(pile[:, 0] - x) < COLUMN
            near = (np.linalg.norm(pile[:, None] - pile[None], axis=2) < radius).sum(1)
            dx, dy = final[a + j]
            print(
                f"| {i} | {b - a} | {moved[j]:.4f} | {np.sort(moved)[-2]:.4f} | {y - lo[1]:.3f} | "
                f"{pile[column, 1].max() - y:.3f} | {min(x - lo[0], hi[0] - x):.3f} | "
                f"{near[j]} ({int(np.median(near))}) | {dx:+.4f}, {dy:+.4f} |"
            )


if __name__ == "__main__":
    main()
