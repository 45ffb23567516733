"""Where does each material's P sit in the encoder's tanh range, and how far do its videos spread?

For each VDGNS run, on the videos of the training and the test split: each material's mean P
(its centre), the standard deviation of every component of P over the material's videos, the
smallest |component| of the centre (1: a corner of [-1, 1]^P, where tanh holds every video to
one P; near 0: the middle of the range, where the videos of one material can differ), and the
distances between the centres. Only the video encoder runs: a minute or two per run.

Usage: python docs/scripts/p_centres.py RUN_ID [RUN_ID ...] [--splits train test]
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


def _fmt(values, sign: str = "+") -> str:
    return "(" + ", ".join(f"{v:{sign}.2f}" for v in values) + ")"


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(prog="python docs/scripts/p_centres.py", description=__doc__.split("\n")[0])
    p.add_option("run_ids", nargs="+", help="VDGNS runs of vdgns.fit")
    p.add_option("--splits", nargs="+", default=["train", "test"], help="splits (train test)")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    print("| run | split | material | centre | std of each component | min |centre| |")
    print("| --- | --- | --- | --- | --- | --- |")
    distances = []
    for run_id in args.run_ids:
        trained = load_trained_run(uri, run_id)
        model = trained.model.eval()
        if not model.takes_video:
            raise SystemExit(f"run {run_id} is not a VDGNS run: it has no P of a video")
        dm = datamodule_from_run(trained.config, None, verify=False)
        for split in args.splits:
            ds = dm.dataset(split)  # P is per trajectory: the states do not matter here
            with torch.no_grad():
                table = studies._video_table(model, ds).cpu().double()
            centres = []
            for k, m in enumerate(MATERIALS):
                rows = torch.as_tensor(np.flatnonzero(ds.material_index == k))
                if not len(rows):
                    continue
                centre, std = table[rows].mean(0), table[rows].std(0)
                centres.append((m, centre))
                print(
                    f"| {run_id[:8]} | {split} | {m} | {_fmt(centre)} | {_fmt(std, '')} | "
                    f"{centre.abs().min():.2f} |",
                    flush=True,
                )
            pairs = [
                f"{a}-{b} {(ca - cb).norm():.2f}"
                for i, (a, ca) in enumerate(centres)
                for b, cb in centres[i + 1 :]
            ]
            distances.append(f"{run_id[:8]} {split}: " + ", ".join(pairs))
    print("\ndistances between the centres")
    print("\n".join(distances))


if __name__ == "__main__":
    main()
