"""Which training states a run's loss is made of: per material and group (moving states after
the first second, the first second, the states at rest), the mean squared z-scored error of
the trained model on a random draw of training states with the run's own training noise, that
error over the group's mean squared target, and the group's share of the weighted loss with the
run's weights (`material_balance`, `phase_balance`, `rest_weight`) and with a factor on the
still states of one material (`--factor snow=20`).

Usage: python docs/scripts/loss_shares.py RUN_ID [--states 3000] [--factor snow=20]
"""

from __future__ import annotations

import numpy as np
import torch

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.data.dataset import collate
from vdgns.data.schema import MATERIALS, REST_SPEED
from vdgns.evaluate import datamodule_from_run
from vdgns.evaluation.studies import evaluating
from vdgns.simulate import load_trained_run

GROUPS = ("moving after 1 s", "first second", "at rest")


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(prog="python docs/scripts/loss_shares.py", description=__doc__.split("\n")[0])
    p.add_option("run_id", help="a run of vdgns.fit")
    p.add_option("--states", type=int, default=3000, help="training states drawn (3000)")
    p.add_option("--factor", default="snow=20", help="MATERIAL=F on its still states (snow=20)")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    name, factor = args.factor.split("=")
    trained = load_trained_run(tracking.resolve_tracking_uri(args.mlflow.tracking_uri), args.run_id)
    model = trained.model
    dm = datamodule_from_run(trained.config, None, verify=False)
    dm.setup("fit")
    ds = dm.dataset("train")
    first = dm.hparams.first_frame + dm.hparams.history
    rng = np.random.default_rng(0)
    generator = torch.Generator().manual_seed(0)
    rows = []  # (material, group, mean squared z-scored error, run's weight)
    with evaluating(model), torch.no_grad():
        for chunk in np.array_split(rng.choice(len(ds), args.states, replace=False), 100):
            codes = [
                int(i) * ds.n_traj + int(rng.choice(ds.candidates[ds.state(int(i))[0]]))
                for i in chunk
            ]
            batch = dm.make_batch(collate([ds[c] for c in codes]), dm.noise, generator, model.stats)
            encoding = model.gns_encoding(model.physical_encoding(batch))
            pred = model.predict_normalized(batch.graph, encoding)
            sq = (pred - model.stats.normalise_acc(batch.graph.target)).pow(2).mean(1)
            n = torch.bincount(batch.graph.batch, minlength=batch.num_states)
            err = torch.zeros(batch.num_states).index_add_(0, batch.graph.batch, sq) / n
            weighted = model.material_balance or model.option("rest_weight")
            weight = model.state_weight(batch) if weighted else torch.ones(len(n))
            group = torch.where(batch.speed < REST_SPEED, 2, (batch.frame < first).long())
            rows += zip(batch.material.tolist(), group.tolist(), err.tolist(), weight.tolist())
    r = np.array(rows)
    boost = np.where((r[:, 0] == MATERIALS.index(name)) & (r[:, 1] == 2), float(factor), 1.0)
    now, boosted = r[:, 2] * r[:, 3], r[:, 2] * r[:, 3] * boost
    print(
        f"{trained.model_name} {args.run_id[:8]}: {len(r)} training states with the run's noise\n"
    )
    print(
        f"| material | group | states | mean squared error (z-scored) | share of the loss | with {name} at rest x{factor} |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for m, material in enumerate(MATERIALS):
        for g, label in enumerate(GROUPS):
            sel = (r[:, 0] == m) & (r[:, 1] == g)
            if sel.any():
                print(
                    f"| {material} | {label} | {int(sel.sum())} | {r[sel, 2].mean():.3g} | "
                    f"{now[sel].sum() / now.sum():.3f} | {boosted[sel].sum() / boosted.sum():.3f} |"
                )


if __name__ == "__main__":
    main()
