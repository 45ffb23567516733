"""The graph's normalised edge attributes on one batch of test states: eager torch against the
compiled kernel (`vdgns.models.kernels.edge_features`), the median of interleaved calls.

Usage: python docs/scripts/edge_features_ab.py RUN_ID DATA_ROOT [--calls N]
"""

from __future__ import annotations

import time

import numpy as np

from vdgns import tracking
from vdgns.config import CommandParser, add_tracking_argument
from vdgns.data.features import edge_attributes, edge_features
from vdgns.data.neighbors import radius_graph
from vdgns.evaluate import datamodule_from_run
from vdgns.evaluation import studies
from vdgns.simulate import load_trained_run


def main(argv: list[str] | None = None) -> None:
    p = CommandParser(
        prog="python docs/scripts/edge_features_ab.py", description=__doc__.split("\n")[0]
    )
    p.add_option("run_id", help="a run of vdgns.fit (its statistics)")
    p.add_option("data_root", help="the data set whose test states are batched")
    p.add_option("--calls", type=int, default=10, help="calls of each (10)")
    add_tracking_argument(p)
    args = p.parse_args(argv)
    trained = load_trained_run(tracking.resolve_tracking_uri(args.mlflow.tracking_uri), args.run_id)
    stats = trained.model.stats
    dm = datamodule_from_run(trained.config, args.data_root, verify=False)
    ds = dm.dataset("test", 10)
    states = np.arange(len(ds))
    videos = ds.draw_videos(states, np.random.default_rng(0))
    _, raw = next(iter(studies._state_batches(ds, states, videos, studies.MAX_NODES)))
    pos = raw["window"][:, -1].contiguous()
    edges = radius_graph(pos, stats.radius, batch=raw["batch"])
    torch_s, kernel_s = [], []
    for _ in range(args.calls):
        t = time.perf_counter()
        (edge_attributes(pos, edges) - stats.edge_mean) / stats.edge_std
        torch_s.append(time.perf_counter() - t)
        t = time.perf_counter()
        edge_features(pos, edges, stats)
        kernel_s.append(time.perf_counter() - t)
    print(f"{pos.shape[0]} particles, {edges.shape[1]} edges")
    print(f"torch {np.median(torch_s) * 1e3:.1f} ms, kernel {np.median(kernel_s) * 1e3:.1f} ms")


if __name__ == "__main__":
    main()
