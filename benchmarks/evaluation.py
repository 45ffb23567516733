"""Where the time of a full evaluation goes: each study of a trained run, by part, beside its floor.

``python -m benchmarks.evaluation --run_id ID [--data.root data/paper] [--studies one_step noise ...]``
runs the studies of :mod:`vdgns.evaluation.studies` with the sizes of ``conf/fit/default.yaml``
(what ``default_callbacks("paper")`` runs) on the run's model and prints, per study, its wall
time and the time inside each part: HDF5 reads, the per-state Python (sample, collate), the
graph build (``make_batch``; the neighbour search inside it), the GNS forward
(``predict_acceleration``), the video encoder, the rollout and the W1 curves. The parts are
timed by wrapping those functions for the run (the studies themselves are unchanged).

The floor of each GNS study is the FLOPs the forward computes on every graph it evaluates
(:func:`benchmarks.flops.gns_computed_flops` of the real states' nodes and edges; the rollout's
from the true states of its frames) at the ``torch.mm`` rate of the ``(E, 48) @ (48, 48)``
product into a kept output, measured in the same run (docs/benchmarks.md, "(d) Full evaluation
of a paper run").
"""

from __future__ import annotations

import json
import os
import time
from collections import defaultdict
from collections.abc import Callable

import numpy as np
import torch

from benchmarks.flops import gns_computed_flops
from benchmarks.generation import CpuShare
from benchmarks.learner import mm_out_rate

STUDIES = (
    "one_step",
    "rollouts",
    "noise",
    "sweep",
    "linearity",
    "latent",
    "silhouette",
    "probe",
)

__all__ = ["STUDIES", "floors", "main", "profile"]


class _Timers:
    """Seconds and calls spent inside wrapped functions."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = defaultdict(float)
        self.calls: dict[str, int] = defaultdict(int)
        self._undo: list[tuple[object, str, Callable]] = []

    def wrap(self, owner: object, name: str, label: str) -> None:
        f = getattr(owner, name)

        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return f(*args, **kwargs)
            finally:
                self.seconds[label] += time.perf_counter() - t0
                self.calls[label] += 1

        self._undo.append((owner, name, f))
        setattr(owner, name, timed)

    def restore(self) -> None:
        for owner, name, f in reversed(self._undo):
            setattr(owner, name, f)
        self._undo.clear()


def _calls(studies, model, dm) -> dict[str, Callable[[], object]]:
    """Each study with the sizes of conf/fit/default.yaml (the studies' defaults are those)."""
    out = {
        "one_step": lambda: studies.one_step(model, dm),
        "rollouts": lambda: studies.rollouts(model, dm),
        "noise": lambda: studies.noise_robustness(model, dm),
        "sweep": lambda: studies.friction_sweep(model, dm),
    }
    if model.takes_video:
        out.update(
            linearity=lambda: studies.linearity(model, dm),
            latent=lambda: studies.latent_space(model, dm),
            silhouette=lambda: studies.silhouette_vs_length(model, dm),
            probe=lambda: studies.encoding_probe(model, dm),
        )
    return out


def profile(model, dm, names: list[str]) -> dict[str, dict]:
    """``{study: {"seconds": wall, "parts": {part: seconds}, "calls": {part: n}}}``."""
    from vdgns.data import dataset, features
    from vdgns.data.datamodule import VideoStateDataModule
    from vdgns.evaluation import metrics, studies
    from vdgns.models import rollout

    timers = _Timers()
    timers.wrap(dataset.StateDataset, "read_positions", "HDF5: positions")
    timers.wrap(dataset.StateDataset, "read_video", "HDF5: videos")
    timers.wrap(dataset.StateDataset, "sample", "Python: sample per state")
    timers.wrap(studies, "collate", "Python: collate")
    timers.wrap(VideoStateDataModule, "make_batch", "graph (make_batch)")
    timers.wrap(features, "radius_graph", "  of it: neighbour search")
    timers.wrap(rollout, "build_graph", "graph (rollout steps)")
    timers.wrap(type(model), "predict_acceleration", "GNS forward")
    timers.wrap(studies, "_encode", "video encoder")
    timers.wrap(studies, "rollout", "rollout (graph + forward + integration)")
    timers.wrap(metrics, "wasserstein_curve", "W1 curves")
    calls = _calls(studies, model, dm)
    out = {}
    try:
        for name in names:
            if name not in calls:
                continue
            timers.seconds.clear()
            timers.calls.clear()
            t0 = time.perf_counter()
            calls[name]()
            out[name] = {
                "seconds": time.perf_counter() - t0,
                "parts": dict(timers.seconds),
                "calls": dict(timers.calls),
            }
            _print_study(name, out[name])
    finally:
        timers.restore()
    return out


def _print_study(name: str, r: dict) -> None:
    print(f"{name}: {r['seconds']:.1f} s", flush=True)
    for part, sec in r["parts"].items():
        print(f"    {part:42s} {sec:7.2f} s  ({r['calls'][part]} calls)", flush=True)


def _graph_sizes(model, dm, split: str, stride: int) -> tuple[int, int, int]:
    """(states, nodes, edges) of every state of ``split`` at ``stride``, as the studies batch them."""
    from vdgns.evaluation import studies

    ds = dm.dataset(split, stride)
    states = np.arange(len(ds))
    nodes = edges = 0
    for _, raw in studies._state_batches(ds, states, np.zeros(len(ds), int), studies.MAX_NODES):
        batch = dm.make_batch(raw, stats=model.stats)
        nodes += batch.graph.x.shape[0]
        edges += batch.graph.edge_index.shape[1]
    return len(ds), nodes, edges


def floors(model, dm, rounds: int = 5) -> dict:
    """The FLOP floor of every GNS study (see the module docstring), at 1 x the rate measured."""
    from vdgns.evaluation.studies import NOISE_LEVELS

    one = _graph_sizes(model, dm, "test", 1)
    noise = _graph_sizes(model, dm, "test", 10)
    sweep = _graph_sizes(model, dm, "sweep", 1)
    levels = len(set(NOISE_LEVELS) | {0.0})
    steps = 299  # 1 s -> 4 s of a 400-frame trajectory; the true states of frames 100-398
    ds = dm.dataset("test")
    per_step = np.array(one[1:]) / len(ds.frames)
    sizes = {
        "one_step": one,
        "noise": tuple(levels * v for v in noise),
        "sweep": sweep,
        "rollouts": (ds.n_traj * steps, *(per_step * steps).astype(int)),
    }
    rate = float(np.median([mm_out_rate(500_000, 48, 48) for _ in range(rounds)]))
    out: dict = {"mm_rate_gflops": rate, "studies": {}}
    for name, (states, nodes, edges) in sizes.items():
        flop = gns_computed_flops(model.gns, int(nodes), int(edges))
        out["studies"][name] = {
            "states": int(states),
            "nodes": int(nodes),
            "edges": int(edges),
            "gflop": flop / 1e9,
            "floor_s": flop / 1e9 / rate,
        }
    out["floor_s"] = sum(v["floor_s"] for v in out["studies"].values())
    return out


def parse_args(argv: list[str] | None = None):
    from vdgns.config import (
        CommandParser,
        add_data_arguments,
        add_run_arguments,
        add_tracking_argument,
    )

    p = CommandParser("python -m benchmarks.evaluation", __doc__, raw_description=True)
    add_run_arguments(p)
    add_tracking_argument(p)
    add_data_arguments(p)
    p.add_option("--studies", nargs="+", default=list(STUDIES), choices=STUDIES)
    p.add_option("--no_floor", action="store_true", help="skip the FLOP floors")
    p.add_option("--json", default=None, help="also write the results to this file")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    args = parse_args(argv)
    from vdgns import tracking
    from vdgns.evaluate import datamodule_from_run

    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    run = tracking.get_run(uri, args.run_id)
    model = tracking.load_model(uri, run, args.checkpoint)
    dm = datamodule_from_run(tracking.run_config(uri, run), args.data.root, args.data.verify)
    print(
        f"{model.model_name} run {args.run_id} on {dm.root}, torch threads "
        f"{torch.get_num_threads()}, load average {os.getloadavg()[0]:.1f}",
        flush=True,
    )
    with CpuShare() as share:
        res: dict = {"studies": profile(model, dm, args.studies)}
    res["other_processes_cores"] = share.as_dict()
    print(f"total {sum(r['seconds'] for r in res['studies'].values()):.1f} s; {share.as_dict()}")
    if not args.no_floor:
        res["floor"] = floors(model, dm)
        f = res["floor"]
        print(f"floor at the (E, 48) @ (48, 48) rate, {f['mm_rate_gflops']:.0f} GFLOP/s:")
        for name, v in f["studies"].items():
            print(
                f"    {name:10s} {v['states']:7d} states {v['edges'] / 1e6:7.1f} M edges "
                f"{v['gflop']:7.0f} GFLOP  {v['floor_s']:6.1f} s"
            )
        print(f"    all        {f['floor_s']:.1f} s")
    if args.json:
        with open(args.json, "w") as fh:
            json.dump(res, fh, indent=1, default=float)
    return res


if __name__ == "__main__":
    from vdgns.errors import friendly

    with friendly():
        main()
