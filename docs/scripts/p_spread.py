"""How much of a VDGNS run's one-step error comes from the spread of P between the videos of
one material?

On every n-th test state, the one-step MSE per material with: each state's class-matched video
of another trajectory (Table 1's pairing and draw, `studies._one_step`), the state's own trajectory's
video, and the mean P of the material's test videos (no spread between videos at all). Beside
it, each material's spread: the mean squared distance of its videos' P from their mean, in P's
units and as the GNS's first layer reads P (``|W_P (p - c)|^2``, W_P the node encoder's
weights on P: the units of `model.material_centre`).

Usage: python docs/scripts/p_spread.py RUN_ID [RUN_ID ...] [--stride N]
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


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(prog="python docs/scripts/p_spread.py", description=__doc__.split("\n")[0])
    p.add_option("run_ids", nargs="+", help="VDGNS runs of vdgns.fit")
    p.add_option("--stride", type=int, default=10, help="every n-th test state (10)")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    print(f"every {args.stride}-th test state; one-step MSE x1e-8 per material, P's spread")
    print("| run | P of | " + " | ".join(MATERIALS) + " |")
    print("| --- | --- |" + " --- |" * len(MATERIALS))
    for run_id in args.run_ids:
        trained = load_trained_run(uri, run_id)
        model = trained.model.eval()
        if not model.takes_video:
            raise SystemExit(f"run {run_id} is not a VDGNS run: it has no P of a video")
        dm = datamodule_from_run(trained.config, None, verify=False)
        ds = dm.dataset("test", args.stride)
        states = np.arange(len(ds))
        traj = states // len(ds.frames)
        material = ds.material_index[traj]
        with torch.no_grad():
            table = studies._video_table(model, ds)
            mean = torch.zeros_like(table)
            spread, read = {}, {}
            reads_p = model.gns.node_encoder.linears[0].weight[:, -table.shape[1] :]
            for k, m in enumerate(MATERIALS):
                rows = torch.as_tensor(np.flatnonzero(ds.material_index == k))
                centre = table[rows].mean(0)
                mean[rows] = centre
                spread[m] = (table[rows] - centre).pow(2).sum(1).mean().item()
                read[m] = ((table[rows] - centre) @ reads_p.T).pow(2).sum(1).mean().item()
            _, _, table1 = studies._one_step(model, dm, ds, table, None, 0, studies.MAX_NODES)
            rows = {
                "another video (Table 1)": table1,
                "its own video": studies._state_mse(model, dm, ds, states, traj, table),
                "the material's mean P": studies._state_mse(model, dm, ds, states, traj, mean),
            }
            for name, mse in rows.items():
                cells = [f"{mse[material == k].mean() * 1e8:.4g}" for k in range(len(MATERIALS))]
                print(f"| {run_id[:8]} | {name} | " + " | ".join(cells) + " |", flush=True)
        print(
            f"| {run_id[:8]} | spread of P | "
            + " | ".join(f"{spread[m]:.3g}" for m in MATERIALS)
            + " |"
        )
        print(
            f"| {run_id[:8]} | spread as the GNS reads P | "
            + " | ".join(f"{read[m]:.3g}" for m in MATERIALS)
            + " |"
        )


if __name__ == "__main__":
    main()
