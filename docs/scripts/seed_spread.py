"""How far apart are two training seeds of the same model on Table 1?

The VDGNS/baseline ratio of one pair of runs mixes the difference between the models with the
difference between two trainings. This prints, per material, the one-step MSE of each given run
(its ``evaluation/one_step.json``) and the ratio of every ordered pair of them with its 95 %
interval from the paired bootstrap over the test trajectories (the interval
``vdgns.compare`` reports): given runs of one model and one recipe, the ratios a second seed
scores against the first, i.e. what a pair's ratio spreads by with no difference of model at all.

Usage: python docs/scripts/seed_spread.py RUN_ID RUN_ID [RUN_ID ...]
"""

from __future__ import annotations

import itertools

import numpy as np

from vdgns import tracking
from vdgns.compare import load_evaluation
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.evaluation.metrics import compare_tables


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(prog="python docs/scripts/seed_spread.py", description=__doc__.split("\n")[0])
    p.add_option("run_ids", nargs="+", help="evaluated runs of vdgns.fit (two or more)")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    if len(args.run_ids) < 2:
        p.error("give two or more runs")
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    evals = [load_evaluation(uri, tracking.get_run(uri, r)) for r in args.run_ids]
    materials = [m for m in evals[0].one_step if all(m in e.one_step for e in evals)]
    print("| run | model | " + " | ".join(f"{m} MSE x1e-8" for m in materials) + " |")
    print("| --- | --- |" + " --- |" * len(materials))
    for e in evals:
        cells = " | ".join(f"{e.one_step[m]['mean'] * 1e8:.4g}" for m in materials)
        print(f"| {e.run_id[:8]} | {e.model} | {cells} |")
    print()
    print("| A / B | " + " | ".join(materials) + " |")
    print("| --- |" + " --- |" * len(materials))
    spread = {m: [] for m in materials}
    for a, b in itertools.permutations(evals, 2):
        table = compare_tables(a.one_step, b.one_step)
        cells = []
        for m in materials:
            row = table[m]
            spread[m].append(row["ratio"])
            cells.append(
                f"{row['ratio']:.2f} [{row['ratio_ci_low']:.2f}, {row['ratio_ci_high']:.2f}]"
            )
        print(f"| {a.run_id[:8]} / {b.run_id[:8]} | " + " | ".join(cells) + " |")
    print()
    for m in materials:
        r = np.array(spread[m])
        print(
            f"{m}: ratios of one run to another {r.min():.2f}-{r.max():.2f}, largest {r.max():.2f}"
        )


if __name__ == "__main__":
    main()
