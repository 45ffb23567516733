"""How much of a material's one-step error is one constant acceleration?

For every checkpoint of a run (its best by ``val/loss`` and ``last.ckpt``), on every n-th test
state of one material, each paired (VDGNS) with a class-matched video of another trajectory as in
Table 1: the one-step MSE, the part of it that is the mean error over all the material's
particles and states (one constant vector, printed), and the part that is each state's own mean
error (a whole pile pushed one way), against the rest (particles against each other).

With ``--noise``, the inputs carry the run's training noise (edges, velocities or both; the
target corrected as in training): does the offset belong to clean inputs?

Usage: python docs/scripts/error_offset.py RUN_ID [RUN_ID ...] [--material sand] [--stride N]
       [--noise none|edges|velocities|both]
"""

from __future__ import annotations

import dataclasses

import numpy as np
import torch

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.data.schema import MATERIALS
from vdgns.evaluate import datamodule_from_run
from vdgns.evaluation import studies
from vdgns.simulate import load_trained_run


def split_error(model, dm, ds, states, videos, noise=None) -> tuple[float, torch.Tensor, float]:
    """(MSE, the mean error vector, the MSE of each state's mean error) over ``states``, with
    input ``noise`` (a :class:`NoiseConfig`, drawn with seed 0, as the noise study draws it) or
    clean inputs."""
    table = studies._video_table(model, ds)
    errors, owner = [], []
    with torch.no_grad():
        for index, err, particle_state in studies.state_errors(
            model, dm, ds, states, videos, table, noise
        ):
            errors.append(err)
            owner.append(torch.as_tensor(index)[particle_state])
    e, state = torch.cat(errors), torch.cat(owner)
    _, state = torch.unique(state, return_inverse=True)
    n = int(state.max()) + 1
    count = torch.bincount(state, minlength=n).to(e.dtype)[:, None]
    per_state = torch.zeros(n, e.shape[1], dtype=e.dtype).index_add_(0, state, e) / count
    return e.pow(2).mean().item(), e.mean(0), per_state[state].pow(2).mean().item()


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(
        prog="python docs/scripts/error_offset.py", description=__doc__.split("\n")[0]
    )
    p.add_option("run_ids", nargs="+", help="runs of vdgns.fit")
    p.add_option("--material", default="sand", choices=list(MATERIALS), help="(sand)")
    p.add_option("--stride", type=int, default=10, help="every n-th test state (10)")
    p.add_option(
        "--noise",
        default="none",
        choices=["none", "edges", "velocities", "both"],
        help="inputs with the run's training noise on the edge attributes, the velocities, both, "
        "or clean (none, as Table 1)",
    )
    add_tracking_argument(p)
    args = p.parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    print(
        f"{args.material}, every {args.stride}-th test state; MSE x1e-8, offset in box units / frame^2"
    )
    print(
        "| run | checkpoint | one-step MSE | mean error (x, y) | its square | each state's mean error |"
    )
    print("| --- | --- | --- | --- | --- | --- |")
    for run_id in args.run_ids:
        trained = load_trained_run(uri, run_id)
        model = trained.model.eval()
        dm = datamodule_from_run(trained.config, None, verify=False)
        ds = dm.dataset("test", args.stride)
        noise = None
        if args.noise != "none":
            keep = {"edges": ("edge_std",), "velocities": ("velocity_std",)}.get(
                args.noise, ("edge_std", "velocity_std")
            )
            off = {k: 0.0 for k in ("edge_std", "velocity_std", "wall_std") if k not in keep}
            noise = dataclasses.replace(dm.noise, **off)
        k = list(MATERIALS).index(args.material)
        frames = len(ds.frames)
        states = np.concatenate(
            [
                np.arange(t * frames, (t + 1) * frames)
                for t in np.flatnonzero(ds.material_index == k)
            ]
        )
        videos = ds.draw_videos(states, np.random.default_rng(0))
        for name in tracking.checkpoint_artifacts(uri, run_id):
            path = tracking.download_checkpoint(uri, run_id, name)
            state = torch.load(path, map_location="cpu", weights_only=False)["state_dict"]
            model.load_state_dict(state)
            mse, offset, per_state = split_error(model, dm, ds, states, videos, noise)
            print(
                f"| {run_id[:8]} | {path.name} | {mse * 1e8:.4f} | "
                f"({offset[0]:.2e}, {offset[1]:.2e}) | {offset.pow(2).mean() * 1e8:.4f} | "
                f"{per_state * 1e8:.4f} |",
                flush=True,
            )


if __name__ == "__main__":
    main()
