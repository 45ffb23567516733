"""Which part of a VDGNS run's one-step excess over its baseline is a constant acceleration?

Each test state's one-step error (prediction minus target, every particle) splits into its mean
over the state's particles -- one acceleration of the whole body, a wrong total force -- and
the rest (the error of the body's shape). Per material, and per fifth of the states ordered by
their mean speed, this prints the MSE of the VDGNS run (Table 1's pairing with another video of
the material, and the material's mean P over its test videos) and of the baseline, the part of
each that is the mean, and the VDGNS/baseline ratio of the whole and of the rest.

With ``--towards MATERIAL``, for that material's states and each model fed its own material
codes (the VDGNS's materials' mean P, the baseline's one-hot), the median cosine between the
per-state mean error and the change of the per-state mean prediction when the code is switched
to another material's: positive where the error leans the way that material would.

Usage: python docs/scripts/mean_error.py VDGNS_RUN_ID BASELINE_RUN_ID [--stride N] [--towards M]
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


def _errors(model, dm, ds, states, videos, table):
    """(S,) MSE, (S,) squared per-state mean error and (S, D) per-state mean error."""
    mse, mean = np.empty(len(states)), None
    for index, err, owner in studies.state_errors(model, dm, ds, states, videos, table):
        n = len(index)
        mse[index] = studies._per_state_mean(err.pow(2).mean(1), owner, n).cpu().numpy()
        centre = [studies._per_state_mean(err[:, d], owner, n) for d in range(err.shape[1])]
        if mean is None:
            mean = np.empty((len(states), err.shape[1]))
        mean[index] = torch.stack(centre, 1).cpu().numpy()
    return mse, (mean**2).mean(1), mean


def _codes(ds, table):
    """Each material's code for every trajectory: ``{k: (K, P) table}``, the materials' mean P
    over the split's videos (VDGNS) or the one-hot (baseline)."""
    if table is None:
        eye = torch.eye(len(MATERIALS))
        return {k: eye[k].expand(len(ds.material_index), -1) for k in range(len(MATERIALS))}
    return {
        k: table[torch.as_tensor(np.flatnonzero(ds.material_index == k))].mean(0).expand_as(table)
        for k in range(len(MATERIALS))
    }


def _leaning(model, dm, ds, states, videos, table, own: int) -> dict[int, np.ndarray]:
    """(S,) cosine per other material k between the per-state mean error with material ``own``'s
    code and the change of the per-state mean prediction from ``own``'s code to k's."""
    codes = _codes(ds, table)
    error = _errors(model, dm, ds, states, videos, codes[own])[2]
    out = {}
    for k, code in codes.items():
        if k != own:
            change = _errors(model, dm, ds, states, videos, code)[2] - error
            norms = np.linalg.norm(error, axis=1) * np.linalg.norm(change, axis=1)
            out[k] = (error * change).sum(1) / np.maximum(norms, 1e-30)
    return out


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(prog="python docs/scripts/mean_error.py", description=__doc__.split("\n")[0])
    p.add_option("vdgns_run", help="a VDGNS run of vdgns.fit")
    p.add_option("baseline_run", help="the baseline run to compare with (same data set)")
    p.add_option("--stride", type=int, default=5, help="every n-th test state (5)")
    p.add_option("--towards", choices=MATERIALS, help="the leaning of this material's error")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    rows: dict[str, tuple[np.ndarray, ...]] = {}
    leaning: dict[str, dict[int, np.ndarray]] = {}
    first = None  # the VDGNS run's test split
    for run_id in (args.vdgns_run, args.baseline_run):
        trained = load_trained_run(uri, run_id)
        model = trained.model.eval()
        dm = datamodule_from_run(trained.config, None, verify=False)
        ds = dm.dataset("test", args.stride)
        states = np.arange(len(ds))
        if first is None:
            first = ds
        elif len(ds) != len(first) or not np.array_equal(ds.material_index, first.material_index):
            raise SystemExit(f"run {run_id}: its test split is not that of run {args.vdgns_run}")
        videos = ds.draw_videos(states, np.random.default_rng(0))  # Table 1's draw
        with torch.no_grad():
            table = studies._video_table(model, ds)
            if (table is not None) != (run_id == args.vdgns_run):
                raise SystemExit(f"run {run_id}: give the VDGNS run first, then its baseline")
            name = "VDGNS" if table is not None else "baseline"
            if args.towards:
                own = MATERIALS.index(args.towards)
                of = np.flatnonzero(ds.material_index[states // len(ds.frames)] == own)
                leaning[name] = _leaning(model, dm, ds, states[of], videos[of], table, own)
            if table is None:
                rows["baseline"] = _errors(model, dm, ds, states, videos, None)
                continue
            rows["VDGNS"] = _errors(model, dm, ds, states, videos, table)
            codes = _codes(ds, table)  # each video's material's mean P
            mean = torch.stack([codes[int(k)][0] for k in ds.material_index])
            rows["VDGNS, mean P"] = _errors(model, dm, ds, states, videos, mean)
    speed, material, cached = np.empty(len(states)), np.empty(len(states), int), -1
    for i, s in enumerate(states):
        k, t = ds.state(int(s))
        if k != cached:
            cached, positions = k, ds.read_positions(k)
        speed[i] = np.linalg.norm(positions[t] - positions[t - 1], axis=1).mean()
        material[i] = ds.material_index[k]
    base_mse, base_mean, _ = rows["baseline"]
    print(f"every {args.stride}-th test state; MSE x1e-8 (the part that is the per-state mean)")
    print(
        "| material | speed [box units / frame] | "
        + " | ".join(rows)
        + " | ratio | ratio of the rest | ratio, mean P |"
    )
    print("| --- | --- |" + " --- |" * (len(rows) + 3))
    for k, m in enumerate(MATERIALS):
        own = material == k
        if not own.any():
            continue
        edges = np.quantile(speed[own], np.linspace(0, 1, 6))
        bins = [
            (f"{lo:.1e}-{hi:.1e}", own & (speed >= lo) & (speed <= hi))
            for lo, hi in zip(edges[:-1], edges[1:])
        ]
        for label, sel in [*bins, ("all", own)]:
            cells = [
                f"{r[0][sel].mean() * 1e8:.3g} ({r[1][sel].mean() * 1e8:.3g})"
                for r in rows.values()
            ]
            v_mse, v_mean, _ = rows["VDGNS"]
            ratio = v_mse[sel].mean() / base_mse[sel].mean()
            rest = (v_mse - v_mean)[sel].mean() / (base_mse - base_mean)[sel].mean()
            mean_p = rows["VDGNS, mean P"][0][sel].mean() / base_mse[sel].mean()
            print(
                f"| {m} | {label} | "
                + " | ".join(cells)
                + f" | {ratio:.3f} | {rest:.3f} | {mean_p:.3f} |",
                flush=True,
            )

    if args.towards:
        own = material == MATERIALS.index(args.towards)
        edges = np.quantile(speed[own], np.linspace(0, 1, 6))
        fifth = np.clip(np.searchsorted(edges, speed[own], side="right") - 1, 0, 4)
        others = [m for m in MATERIALS if m != args.towards]
        print(
            f"\n{args.towards}: median cosine of the per-state mean error with the change "
            "towards another material's code, per fifth by speed (slowest first)"
        )
        print("| model | " + " | ".join(others) + " |")
        print("| --- |" + " --- |" * len(others))
        for name, cosines in leaning.items():
            cells = [
                " / ".join(f"{np.median(c[fifth == f]):+.2f}" for f in range(5))
                for k, c in cosines.items()
            ]
            print(f"| {name} | " + " | ".join(cells) + " |")


if __name__ == "__main__":
    main()
