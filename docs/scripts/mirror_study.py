"""A trained run evaluated with and without ``model.mirror_average`` (the prediction averaged
over the state and its mirror image): Table 1, the rollouts' W1 and the resting piles.

    python docs/scripts/mirror_study.py RUN_ID [RUN_ID ...] [--mirror-average on|off]
        [--mirrored-piles] [--out-dir DIR]

Per run, with the option as given (``on`` by default; ``off``: the run as trained and
evaluated), on the run's test split: the one-step MSE of every test state per material with its
trajectory-bootstrap interval (:func:`vdgns.evaluation.studies.one_step`), W1 at 3.99 s of every
test trajectory's rollout from t = 1 s with the walls and the fraction of particles outside the
box (:func:`vdgns.evaluation.studies.rollouts`), and the resting-pile check on sand and snow
(:func:`vdgns.resting.resting_pile`, walls); with ``--mirrored-piles`` the resting check also on
the piles' mirror images (``resting_mirrored``: does a pile fail where it is, or wherever the
model meets it?). The option changes no weight, so this is what the
same run trained with ``--model.mirror_average true`` evaluates to (its checkpoint choice aside).
With ``--out-dir`` each run's numbers go to ``DIR/<run>-mirror-<on|off>.json`` in the layout of
``docs/scripts/seed_records.py`` (its ``table`` command reads them: the ratio over pairs). Logs
nothing to MLflow.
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
from vdgns.resting import resting_pile

KEEP = ("mean", "ci_low", "ci_high", "n_trajectories", "trajectories")


def resting(model, dm, mirrored: bool) -> dict:
    return {
        r.material: {
            "kept": int(r.passed["walls"].sum()),
            "piles": len(r.names),
            "motion": r.model_motion["walls"].tolist(),
            "tolerance": r.tolerance,
        }
        for r in (resting_pile(model, dm, m, mirrored=mirrored) for m in ("sand", "snow"))
    }


def failing(piles: dict) -> list[int]:
    """The piles (their indices in the check) that move farther than its tolerance."""
    return np.flatnonzero(np.array(piles["motion"]) > piles["tolerance"]).tolist()


def study(uri: str, run_id: str, mirror: bool, mirrored_piles: bool = False) -> dict:
    run = tracking.get_run(uri, run_id)
    dm = datamodule_from_run(tracking.run_config(uri, run), None, verify=False)
    model = tracking.load_model(uri, run)
    model.hparams.mirror_average = mirror
    one = studies.one_step(model, dm).table()
    roll = studies.rollouts(model, dm, walls=True, keep=0)
    last = len(roll.time) - 1
    tags = run.data.tags
    return {
        "run_id": run_id,
        "model": model.model_name,
        "seed": None if tags.get("seed") in (None, "None") else int(tags["seed"]),
        "code_version": tags.get("code_version"),
        "dataset_hash": tags.get("dataset_hash"),
        "mirror_average": mirror,
        "one_step": {
            m: {k: row[k] for k in KEEP if k in row}
            for m, row in one.items()
            if isinstance(row, dict) and "mean" in row
        },
        "w1_final": {m: float(s["mean"][last]) for m, s in roll.summary.items()},
        "w1_time": float(roll.time[last]),
        "outside_final": {m: float(s["mean"][-1]) for m, s in roll.diagnostics["outside"].items()},
        "resting": resting(model, dm, mirrored=False),
        **({"resting_mirrored": resting(model, dm, mirrored=True)} if mirrored_piles else {}),
    }


def main(argv: list[str] | None = None) -> None:
    p = CommandParser("python docs/scripts/mirror_study.py", __doc__.splitlines()[0])
    p.add_option("run_ids", nargs="+", help="runs of `python -m vdgns.fit`")
    p.add_option("--mirror-average", choices=("on", "off"), default="on", help="(on)")
    p.add_option(
        "--mirrored-piles", action="store_true", help="the resting check on mirror images too"
    )
    p.add_option("--out-dir", type=Path, default=None, help="write each run's numbers here")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    mirror = args.mirror_average == "on"
    print(
        f"| run (mirror_average {args.mirror_average}) | one-step MSE x1e-8 | W1 at 3.99 s, walls "
        "| outside | snow piles kept | sand piles kept |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for run_id in args.run_ids:
        r = study(uri, run_id, mirror, args.mirrored_piles)
        mse = " / ".join(f"{v['mean'] * 1e8:.3g}" for v in r["one_step"].values())
        w1 = " / ".join(f"{v:.3f}" for v in r["w1_final"].values())
        outside = max(r["outside_final"].values())
        rest = r["resting"]
        print(
            f"| {r['model']} {run_id[:8]} | {mse} | {w1} | {outside:.3f} | "
            f"{rest['snow']['kept']}/{rest['snow']['piles']} "
            f"(max {np.max(rest['snow']['motion']):.4f}) | "
            f"{rest['sand']['kept']}/{rest['sand']['piles']} |"
        )
        if "resting_mirrored" in r:
            m = r["resting_mirrored"]
            print(
                f"| the same piles mirrored | | | | {m['snow']['kept']}/{m['snow']['piles']} "
                f"(failing {failing(m['snow'])}; as they are {failing(rest['snow'])}) | "
                f"{m['sand']['kept']}/{m['sand']['piles']} |"
            )
        if args.out_dir is not None:
            args.out_dir.mkdir(parents=True, exist_ok=True)
            out = args.out_dir / f"{run_id[:8]}-mirror-{args.mirror_average}.json"
            tmp = out.with_suffix(".tmp")
            tmp.write_text(json.dumps(r, indent=1) + "\n")
            tmp.replace(out)


if __name__ == "__main__":
    from vdgns.errors import friendly

    with friendly():
        main()
