"""How much of a VDGNS run's one-step error comes from P read wrong?

On every n-th test state, each paired (as in Table 1) with a class-matched video of another
trajectory: the one-step MSE per material with P of that video (as evaluated), split by whether
a linear probe fitted on the training videos' P reads the video's material right, and with
every P replaced by the mean P of the training videos of the state's material (P read right
and the same for every video of a class, as the baseline's one-hot is).

Usage: python docs/scripts/p_readout.py RUN_ID [--stride N] [--mlflow.tracking_uri URI]
"""

from __future__ import annotations

import numpy as np
import torch

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.data.schema import MATERIALS
from vdgns.evaluate import datamodule_from_run
from vdgns.evaluation import metrics, studies
from vdgns.simulate import load_trained_run


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(prog="python docs/scripts/p_readout.py", description=__doc__.split("\n")[0])
    p.add_option("run_id", help="a VDGNS run")
    p.add_option("--stride", type=int, default=10, help="every n-th test state (10)")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    trained = load_trained_run(uri, args.run_id)
    model = trained.model.eval()
    dm = datamodule_from_run(trained.config, None, verify=False)  # the run's noise and splits
    train, test = dm.dataset("train"), dm.dataset("test", args.stride)
    cache = studies.EncodingCache()
    with torch.no_grad():
        p_train = cache.table(model, train).cpu()
        p_test = cache.table(model, test).cpu()
    probe = metrics.linear_probe(p_train.numpy(), train.material_index)
    read = np.array(probe.predict(p_test.numpy())) == np.array(
        [MATERIALS[k] for k in test.material_index]
    )
    states = np.arange(len(test))
    videos = test.draw_videos(states, np.random.default_rng(0))
    mat = test.material_index[states // len(test.frames)]
    class_mean = torch.stack(
        [
            p_train[torch.from_numpy(train.material_index == k)].mean(0)
            for k in range(len(MATERIALS))
        ]
    )
    with torch.no_grad():
        as_read = studies._state_mse(model, dm, test, states, videos, p_test)
        mean_p = studies._state_mse(
            model, dm, test, states, videos, class_mean[test.material_index]
        )
    right = read[videos]
    print(f"VDGNS run {args.run_id}, every {args.stride}-th test state, one-step MSE x1e-8")
    print(
        "| material | videos read right | P as read: read right / read wrong / all | P = class mean |"
    )
    print("| --- | --- | --- | --- | --- |")
    for k, name in enumerate(MATERIALS):
        sel = mat == k
        ok, bad = sel & right, sel & ~right
        wrong = f"{as_read[bad].mean() * 1e8:.4g}" if bad.any() else "-"
        print(
            f"| {name} | {read[test.material_index == k].mean():.2f} | "
            f"{as_read[ok].mean() * 1e8:.4g} / {wrong} / {as_read[sel].mean() * 1e8:.4g} | "
            f"{mean_p[sel].mean() * 1e8:.4g} |"
        )


if __name__ == "__main__":
    main()
