"""``python -m benchmarks.learner [--data.root data/paper] [--quick]``: where the learner's time goes.

Measured on the ``paper`` data set (made first with ``python -m data_gen --preset paper`` when
``data/paper`` is missing), on real batches of 8 states from :class:`VideoStateDataModule`
(``make bench``; ``docs/benchmarks.md`` explains every number):

(a) graph construction per state: :func:`vdgns.data.features.build_graph` (neighbours, features,
    normalisation, training noise) on batches of 8 states, and the neighbour search alone;
(b) training: forward + backward + Adam step of VDGNS (video encoder on 80-frame videos) and of
    the baseline, on prebuilt batches ("compute step"), split into its parts and profiled by op
    kind, beside the *floor*: the FLOPs of every layer (:mod:`benchmarks.flops`, backward = 2x
    forward except the weight-only gradient of layers fed with data) at the matrix-multiply rate
    ``torch.mm`` reaches here on matrices shaped like the biggest layers, measured in the same
    run; then the whole Lightning training loop (HDF5 reads, graphs, step, logging);
(b') the Table 2 video encoder's first layer with the dense and the sparse products
    (:mod:`vdgns.models.video_sparse`) on the batches' videos, their density and difference,
    and the VDGNS step with each beside the baseline's (alone: ``--video_first_layer``);
(c) rollouts: 300 steps of one test trajectory, and all test trajectories batched, beside the
    MPM solver making the same 3 s (300 frames); then particle-steps per second of 1, 8 and 120
    trajectories batched beside their edge-MLP floor, one step by part and the forward by op,
    the run path against whole tensors in interleaved rounds (alone: ``--rollouts``);
(d) the full evaluation of a paper run (``vdgns.evaluation.callbacks.default_callbacks("paper")``): timed
    with ``--evaluation`` (about an hour on 2 cores), otherwise a marked slot saying how; "not
    available yet" where the callbacks do not exist.

Everything is printed as a table and stored under the key ``"vdgns"`` of ``bench/results.json``.
CPU timings are medians of repeated rounds; beside them the load average and, per section, the
CPU that other processes used meanwhile (the honest measure of contention).
"""

from __future__ import annotations

import importlib
import logging
import subprocess
import sys
import time
import warnings
from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np
import torch
import torch.nn.functional as F
from jsonargparse import Namespace

from benchmarks.flops import (
    first_linear_flops,
    gns_computed_flops,
    gns_flops,
    video_encoder_flops,
)
from benchmarks.generation import RESULTS, CpuShare, load_average, machine_info, update_results
from vdgns.config import CommandParser, add_data_arguments
from vdgns.errors import friendly
from vdgns.models.sparse import CSR_LABEL

REPO = Path(__file__).resolve().parents[1]
DEFAULT_ROOT = REPO / "data" / "paper"
GRAPH_TARGET_MS = 1.0  # per state
FLOOR_TARGET = 1.5  # compute step within 1.5x of the matmul floor
ROLLOUT_TARGET = 2.0  # the 120-trajectory rollout step within 2x of its edge-MLP floor
ROLLOUT_SIZES = (1, 8, 120)  # trajectories per batched rollout in the table of (c)
AUTHORS_GRAPH_MS = 70.0


class BenchError(RuntimeError):
    """A benchmark that cannot run; the message says why and what to do."""


# --------------------------------------------------------------------------- helpers


def median_rounds(fn: Callable[[], None], rounds: int, per_round: int = 1) -> tuple[float, list]:
    """Median over ``rounds`` of the mean seconds per call of ``fn`` (``per_round`` calls each)."""
    times = []
    for _ in range(rounds):
        t0 = time.perf_counter()
        for _ in range(per_round):
            fn()
        times.append((time.perf_counter() - t0) / per_round)
    return float(np.median(times)), times


def ensure_data(root: Path) -> Path:
    """``root``, after making the paper data set there if it is the default and missing."""
    if (root / "metadata.json").exists():
        return root
    if root.resolve() != DEFAULT_ROOT.resolve():
        raise BenchError(
            f"{root} holds no data set (no metadata.json): make it with `python -m data_gen "
            f"--preset paper --out {root}` or point --data.root at a folder made by `make data`"
        )
    print(f"{root} is missing: making it with `python -m data_gen --preset paper` (20-30 s)")
    cmd = [sys.executable, "-m", "data_gen", "--preset", "paper", "--out", str(root), "--quiet"]
    if subprocess.run(cmd, cwd=REPO).returncode != 0:
        raise BenchError(f"making the paper data set failed: run `{' '.join(cmd)}` to see why")
    return root


def mm_rate(m: int, k: int, n: int, rounds: int = 7) -> dict:
    """GFLOP/s of ``torch.mm`` of an (m, k) by a (k, n) float32 matrix (median of rounds)."""
    a, b = torch.randn(m, k), torch.randn(k, n)
    torch.mm(a, b)
    reps = max(1, int(2e8 // (2 * m * k * n)))  # about 0.2 GFLOP per round
    sec, _ = median_rounds(lambda: torch.mm(a, b), rounds, reps)
    return {"shape": [m, k, n], "seconds": sec, "gflops": 2 * m * k * n / sec / 1e9}


def group_rate(shapes: Sequence[tuple[int, int, int]], rounds: int) -> dict:
    """Combined rate of a group of mm shapes: total FLOPs / total time."""
    parts = [mm_rate(*s, rounds=rounds) for s in shapes]
    flops = sum(2 * p["shape"][0] * p["shape"][1] * p["shape"][2] for p in parts)
    return {"parts": parts, "gflops": flops / sum(p["seconds"] for p in parts) / 1e9}


def elementwise_pass(rows: int, cols: int = 48, rounds: int = 7) -> dict:
    """Seconds of one elementwise pass over a (rows, cols) float32 tensor (c = a + b, tanh).

    The edge latents of the GNS are (E, 48): this is the memory-bound cost of every add,
    activation, copy or bias gradient over them, which the FLOP floor does not count.
    """
    a, b, c = torch.randn(rows, cols), torch.randn(rows, cols), torch.empty(rows, cols)
    add, _ = median_rounds(lambda: torch.add(a, b, out=c), rounds, 5)
    tanh, _ = median_rounds(lambda: torch.tanh(a, out=c), rounds, 5)
    return {
        "rows": rows,
        "cols": cols,
        "add_s": add,
        "add_gb_per_s": 3 * 4 * rows * cols / add / 1e9,
        "tanh_s": tanh,
    }


# --------------------------------------------------------------------------- data


def real_batches(dm, n: int) -> tuple[list[dict], dict]:
    """``n`` collated training batches (shuffled, class-matched videos) and the loader's time."""
    loader = dm.train_dataloader()
    it = iter(loader)
    next(it)  # opens the HDF5 file
    raws, times = [], []
    for _ in range(n):
        t0 = time.perf_counter()
        raws.append(next(it))
        times.append(time.perf_counter() - t0)
    ds = dm.dataset("train")
    win, vid = [], []
    for raw in raws[: min(n, 8)]:
        for k, t, v in zip(raw["trajectory"], raw["frame"], raw["video_trajectory"]):
            t0 = time.perf_counter()
            ds.read_window(int(k), int(t))
            t1 = time.perf_counter()
            ds.read_video(int(v))
            win.append(t1 - t0)
            vid.append(time.perf_counter() - t1)
    bs = dm.hparams.batch_size
    info = {
        "loader_ms_per_batch": 1e3 * float(np.median(times)),
        "hdf5_window_ms_per_state": 1e3 * float(np.median(win)),
        "hdf5_video_ms_per_state": 1e3 * float(np.median(vid)),
        "collate_and_rest_ms_per_batch": 1e3
        * (float(np.median(times)) - bs * (float(np.median(win)) + float(np.median(vid)))),
        "video_mb_per_batch": raws[0]["video"].numel() / 1e6,
    }
    return raws, info


def bench_appearance(root: Path, batches: int) -> dict:
    """A training batch loaded with the stored videos and with re-rendered ones
    (``data.appearance.kind: random``), interleaved batch for batch, in the main process."""
    from vdgns.data.datamodule import VideoStateDataModule

    its = {
        kind: iter(
            VideoStateDataModule(root=str(root), appearance={"kind": kind}).train_dataloader()
        )
        for kind in ("stored", "random")
    }
    times: dict[str, list[float]] = {kind: [] for kind in its}
    for it in its.values():
        next(it)  # opens the file (and makes the blob masks)
    for _ in range(batches):
        for kind, it in its.items():
            t0 = time.perf_counter()
            next(it)
            times[kind].append(time.perf_counter() - t0)
    ms = {kind: 1e3 * float(np.median(v)) for kind, v in times.items()}
    return {
        "stored_ms_per_batch": ms["stored"],
        "random_ms_per_batch": ms["random"],
        "extra_ms_per_batch": ms["random"] - ms["stored"],
    }


# --------------------------------------------------------------------------- (a) graphs


def bench_graphs(dm, raws: list[dict], rounds: int) -> dict:
    """Graph construction per state, with training noise, without, and the neighbours alone."""
    from vdgns.data.neighbors import radius_graph

    stats = dm.stats
    states = sum(len(r["material"]) for r in raws)

    def build(noise):
        return lambda: [dm.make_batch(r, noise) for r in raws]

    def neighbours(method: str):
        return lambda: [
            radius_graph(r["window"][:, -1], stats.radius, batch=r["batch"], method=method)
            for r in raws
        ]

    build(dm.noise)()  # warm-up
    out = {}
    for name, fn in (
        ("total_train_noise", build(dm.noise)),
        ("total_no_noise", build(None)),
        ("neighbours_kdtree", neighbours("kdtree")),
        ("neighbours_cells", neighbours("cells")),
    ):
        sec, _ = median_rounds(fn, rounds)
        out[name + "_ms_per_state"] = 1e3 * sec / states
    out["rest_ms_per_state"] = out["total_train_noise_ms_per_state"]
    out["rest_ms_per_state"] -= out["neighbours_kdtree_ms_per_state"]
    batches = [dm.make_batch(r, None) for r in raws]
    out["particles_per_state"] = float(np.mean([b.graph.x.shape[0] for b in batches])) / len(
        raws[0]["material"]
    )
    out["edges_per_state"] = float(
        np.mean([b.graph.edge_index.shape[1] for b in batches]) / len(raws[0]["material"])
    )
    out["target_ms_per_state"] = GRAPH_TARGET_MS
    out["meets_target"] = out["total_train_noise_ms_per_state"] < GRAPH_TARGET_MS
    return out


# --------------------------------------------------------------------------- (b) training


def model_flops(model, n_nodes: float, n_edges: float, batch: int, frames: int) -> dict:
    """Forward and forward+backward FLOPs of one training step of ``model``.

    Two counts of the GNS: ``gns_*`` counts every Linear of the architecture as Table 2 draws it
    (:func:`~benchmarks.flops.gns_flops`: the edge MLP's first layer on its 144 inputs), the
    floor the issue defines; ``gns_*_computed`` counts what ``GNS.forward`` multiplies
    (:func:`~benchmarks.flops.gns_computed_flops`: split first layer, factored edge latents), a
    stricter floor. Backward = 2x forward (input and
    weight gradients), except the first layer of every MLP fed with data (node/edge encoders,
    the video's frame MLP), whose input gradient is never needed.
    """
    n, e = int(round(n_nodes)), int(round(n_edges))
    gns_skip = first_linear_flops(model.gns.node_encoder, n)
    gns_skip += first_linear_flops(model.gns.edge_encoder, e)
    out = {}
    counts = (("", gns_flops(model.gns, n, e)), ("_computed", gns_computed_flops(model.gns, n, e)))
    for key, fwd in counts:
        out[f"gns_forward{key}"] = fwd
        out[f"gns_train{key}"] = 3 * fwd - gns_skip
    enc = getattr(model, "video_encoder", None)
    if enc is not None:
        vid_fwd = batch * video_encoder_flops(enc, frames)
        skip = first_linear_flops(enc.frame_encoder, batch * frames)
        out.update(video_forward=vid_fwd, video_train=3 * vid_fwd - skip)
    return out


def floor_seconds(flops: dict, rates: dict, key: str = "") -> dict:
    """Matmul floor of one step: FLOPs of each network at the rate of its layer shapes.

    ``key`` ``""``: the architecture's layers at the faster of the two GNS shape groups (48- and
    144-wide products), so the floor is a lower bound; ``"_computed"``: what the forward
    multiplies, at the 48-wide rate.
    """
    gns_rate = rates["gns"]["gflops"]
    if key == "":
        gns_rate = max(gns_rate, rates["gns_concatenated_144"]["gflops"])
    out = {"gns": flops[f"gns_train{key}"] / (gns_rate * 1e9)}
    if "video_train" in flops:
        out["video"] = flops["video_train"] / (rates["video"]["gflops"] * 1e9)
    out["total"] = sum(out.values())
    return out


def make_optimizer(model) -> torch.optim.Optimizer:
    """The optimiser the module trains with (its own ``configure_optimizers``)."""
    conf = model.configure_optimizers()
    return conf["optimizer"] if isinstance(conf, dict) else conf


def compute_step(model, opt, batch) -> None:
    """One training step as Lightning runs it: model_step, zero_grad, backward, Adam step."""
    loss, _ = model.model_step(batch)
    opt.zero_grad()
    loss.backward()
    opt.step()


def _timed_parts(model, opt, b, detach_encoding: bool) -> tuple[float, float, float, float]:
    """Seconds of the encoding, the GNS forward + loss, backward and Adam step of one batch."""
    t0 = time.perf_counter()
    enc = model.physical_encoding(b)
    if detach_encoding:
        enc = enc.detach()
    t1 = time.perf_counter()
    pred = model.predict_normalized(b.graph, enc)
    loss = F.mse_loss(pred, model.stats.normalise_acc(b.graph.target))
    t2 = time.perf_counter()
    opt.zero_grad()
    loss.backward()
    t3 = time.perf_counter()
    opt.step()
    return t1 - t0, t2 - t1, t3 - t2, time.perf_counter() - t3


def step_parts(model, opt, batches: list, split_video: bool = False) -> dict:
    """Median seconds of the encoding, the GNS forward + loss, backward and Adam step.

    With ``split_video`` every batch is also run with the encoding detached (the backward of
    the GNS alone), interleaved with the full step so that both see the same machine load;
    the video encoder's backward is the difference of the two medians.
    """
    keys = ("encoding", "gns_forward", "backward", "adam")
    times: dict[str, list[float]] = {k: [] for k in keys}
    gns_backward: list[float] = []
    for b in batches:
        for k, v in zip(keys, _timed_parts(model, opt, b, False)):
            times[k].append(v)
        if split_video:
            gns_backward.append(_timed_parts(model, opt, b, True)[2])
    out = {k: float(np.median(v)) for k, v in times.items()}
    if split_video:
        out["gns_backward_only"] = float(np.median(gns_backward))
    return out


GATHER_SCATTER = "gather/scatter (message passing)"

#: Op kinds of the profile: aten op names (without ``aten::``) or, ending in ``*``, prefixes.
#: Ops under the CSR products of vdgns.models.sparse count as GATHER_SCATTER (profile_step).
CATEGORIES: tuple[tuple[str, tuple[str, ...]], ...] = (
    ("matmul (mm, addmm, bmm)", ("mm", "addmm", "bmm", "matmul", "_mkl*", "mkldnn_linear*")),
    ("LSTM kernels", ("lstm*", "mkldnn_rnn*", "_thnn_fused_lstm*")),
    (
        GATHER_SCATTER,
        (
            "embedding_bag",
            "_embedding_bag*",
            "index",
            "index_select",
            "_index_put_impl_",
            "index_put_",
            "index_add_",
            "scatter*",
            "gather",
            "segment_reduce",
            "_segment_reduce_backward",
        ),
    ),
    (
        "cat / copy / fill / alloc (memory)",
        (
            "cat",
            "copy_",
            "_to_copy",
            "to",
            "fill_",
            "zero_",
            "zeros",
            "zeros_like",
            "empty",
            "empty_strided",
            "empty_like",
            "clone",
            "contiguous",
            "stack",
            "new_zeros",
            "resize_",
        ),
    ),
    ("reductions (sum, loss)", ("sum", "mean", "mse_loss*", "norm", "linalg_vector_norm")),
)


def categorise(name: str) -> str:
    """The op kind of an aten op name (elementwise when nothing else matches)."""
    op = name.removeprefix("aten::")
    for cat, names in CATEGORIES:
        for n in names:
            if op == n or (n.endswith("*") and op.startswith(n[:-1])):
                return cat
    return "elementwise (tanh, add, mul, div, ...)"


def profile_step(model, opt, batches: list) -> dict:
    """Self CPU time per op kind of forward + backward (the Adam step is timed apart)."""
    from torch.profiler import ProfilerActivity, profile

    def fwd_bwd(b):
        loss, _ = model.model_step(b)
        opt.zero_grad()
        loss.backward()

    fwd_bwd(batches[0])
    with profile(activities=[ProfilerActivity.CPU]) as prof:
        t0 = time.perf_counter()
        for b in batches:
            fwd_bwd(b)
        wall = (time.perf_counter() - t0) / len(batches)
    cats: dict[str, float] = {}
    n_ops = 0
    for ev in prof.events():
        if not ev.name.startswith("aten::"):
            continue  # autograd/record_function wrappers: their time is inside the aten ops
        cat = categorise(ev.name)
        parent = ev.cpu_parent
        while parent is not None:  # the CSR products of message passing (vdgns.models.sparse)
            if parent.name == CSR_LABEL:
                cat = GATHER_SCATTER
                break
            parent = parent.cpu_parent
        cats[cat] = cats.get(cat, 0.0) + ev.self_cpu_time_total / 1e6 / len(batches)
        n_ops += 1
    inside = sum(cats.values())
    cats["outside ops (Python, autograd engine, dispatch)"] = max(wall - inside, 0.0)
    return {"profiled_wall_s": wall, "ops_per_step": n_ops / len(batches), "seconds": cats}


def lightning_fit(model_cls, root: Path, warmup: int, steps: int) -> dict:
    """Steps per second of ``Trainer.fit`` (num_workers=0, no validation, logger or checkpoints)."""
    import lightning as L

    from vdgns.data.datamodule import VideoStateDataModule

    stamps: list[float] = []

    class Clock(L.Callback):
        def on_train_batch_end(self, *args, **kwargs) -> None:
            stamps.append(time.perf_counter())

    L.seed_everything(0, verbose=False)
    dm = VideoStateDataModule(root=str(root), batch_size=8)
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        max_steps=warmup + steps,
        limit_val_batches=0,
        num_sanity_val_steps=0,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=[Clock()],
    )
    trainer.fit(model_cls(), datamodule=dm)
    sec = (stamps[-1] - stamps[warmup - 1]) / (len(stamps) - warmup)
    return {"steps": len(stamps) - warmup, "seconds_per_step": sec, "steps_per_s": 1.0 / sec}


def bench_training(dm, raws: list[dict], shapes: dict, args) -> dict:
    """(b) for both models: compute step, floor, parts, profile and the Lightning loop.

    ``shapes``: the mm shapes (m, k, n) whose rate sets the floor, ``{"gns": [...], "video":
    [...]}``; their rate is measured between the rounds of the compute step.
    """
    from vdgns.models.simulator import TABLE2, VDGNS, Baseline

    batches = [dm.make_batch(r, dm.noise) for r in raws]
    bs = len(raws[0]["material"])
    frames = int(raws[0]["video"].shape[1])
    n_nodes = float(np.mean([b.graph.x.shape[0] for b in batches]))
    n_edges = float(np.mean([b.graph.edge_index.shape[1] for b in batches]))
    out = {"batch_size": bs, "video_frames": frames, "nodes": n_nodes, "edges": n_edges}
    for name, cls in (("vdgns", VDGNS), ("baseline", Baseline)):
        torch.manual_seed(0)
        model = VDGNS(video_encoder=TABLE2) if cls is VDGNS else cls()  # Table 2's encoder
        model.set_stats(dm.stats)
        opt = make_optimizer(model)
        for b in batches[:2]:
            compute_step(model, opt, b)  # warm-up (allocator, oneDNN primitives)
        # compute-step rounds interleaved with mm-rate rounds: both see the same machine state
        rounds, measured = [], {k: [] for k in ("gns", "gns_concatenated_144", "video")}
        for _ in range(args.rounds):
            t0 = time.perf_counter()
            for b in batches:
                compute_step(model, opt, b)
            rounds.append(time.perf_counter() - t0)
            for k in measured:
                measured[k].append(group_rate(shapes[k], 3)["gflops"])
        step = float(np.median(rounds)) / len(batches)
        rates = {k: {"gflops": float(np.median(v)), "rounds": v} for k, v in measured.items()}
        flops = model_flops(model, n_nodes, n_edges, bs, frames)
        floor = floor_seconds(flops, rates)
        floor_computed = floor_seconds(flops, rates, "_computed")
        res = {
            "compute_step_s": step,
            "compute_steps_per_s": 1.0 / step,
            "compute_samples_per_s": bs / step,
            "rounds_s_per_step": [r / len(batches) for r in rounds],
            "flops": flops,
            "floor_s": floor,
            "floor_rates": rates,
            "ratio_to_floor": step / floor["total"],
            "meets_target": step / floor["total"] <= FLOOR_TARGET,
            "floor_computed_s": floor_computed,
            "ratio_to_floor_computed": step / floor_computed["total"],
            "parts_s": step_parts(model, opt, batches, split_video=name == "vdgns"),
            "profile": profile_step(model, opt, batches[: args.profile_steps]),
        }
        mm_flops = flops["gns_train_computed"] + flops.get("video_train", 0)
        mm_time = sum(
            v for k, v in res["profile"]["seconds"].items() if k.startswith(("mat", "LS"))
        )
        res["in_situ_matmul_gflops"] = mm_flops / max(mm_time, 1e-9) / 1e9
        if args.lightning_steps > 0:
            res["lightning"] = lightning_fit(
                cls, dm.root, args.lightning_warmup, args.lightning_steps
            )
            res["lightning"]["samples_per_s"] = bs * res["lightning"]["steps_per_s"]
        out[name] = res
        print(f"  {name}: compute step {1e3 * step:.0f} ms ({step / floor['total']:.1f}x floor)")
    return out


def bench_video_first_layer(dm, raws: list[dict], rounds: int) -> dict:
    """(b') Table 2's first video layer (12288 -> 256 on 8 x 80 frames), dense and sparse.

    :func:`vdgns.models.video_sparse.first_layer` with the dense and with the sparse products
    on the real batches' videos: forward + backward (and forward alone) of the layer with the
    weights of a fresh VDGNS, the density of the frame differences, and the compute step of
    VDGNS (Table 2 encoder) with each product beside the baseline's step, and the step of the
    default VDGNS (motion maps pooled 4x4, the material term) with the time of its motion maps
    (:func:`vdgns.models.video.motion_maps` beside the one-line formula it replaced). The steps
    run interleaved batch by batch, so all of them see the same machine load.
    """
    from vdgns.models.simulator import TABLE2, VDGNS, Baseline
    from vdgns.models.video_sparse import SPARSE_MAX_DENSITY, first_layer, plan_frames

    videos = [r["video"].reshape(*r["video"].shape[:2], -1) for r in raws]
    plans = [plan_frames(v) for v in videos]
    torch.manual_seed(0)
    models = {"vdgns": VDGNS(video_encoder=TABLE2), "baseline": Baseline(), "default": VDGNS()}
    for m in models.values():
        m.set_stats(dm.stats)
    opts = {k: make_optimizer(m) for k, m in models.items()}
    enc = models["vdgns"].video_encoder
    lin = enc.frame_encoder.linears[0]
    grad = torch.randn(videos[0].shape[0] * videos[0].shape[1], lin.out_features)

    def layer(video: torch.Tensor, sparse: bool, backward: bool = True) -> None:
        lin.weight.grad = lin.bias.grad = None
        with torch.set_grad_enabled(backward):
            out = first_layer(video, lin.weight, lin.bias, enc.pixel_offset, sparse)
            if backward:
                out.backward(grad)

    def outputs(video: torch.Tensor, sparse: bool) -> list[torch.Tensor]:
        layer(video, sparse)
        with torch.no_grad():
            out = first_layer(video, lin.weight, lin.bias, enc.pixel_offset, sparse)
        return [out, lin.weight.grad.clone(), lin.bias.grad.clone()]

    difference = 0.0  # the largest |sparse - dense| relative to the largest |dense|
    for v in videos:
        for s, d in zip(outputs(v, True), outputs(v, False)):
            difference = max(difference, float((s - d).abs().max() / d.abs().max()))
    times: dict[str, list[float]] = {
        k: [] for k in ("dense", "sparse", "dense_forward", "sparse_forward")
    }
    for v in videos[:2]:
        layer(v, False), layer(v, True)  # warm-up
    for _ in range(rounds):
        for v in videos:
            for sparse, key in ((False, "dense"), (True, "sparse")):
                for backward, suffix in ((True, ""), (False, "_forward")):
                    t0 = time.perf_counter()
                    layer(v, sparse, backward)
                    times[key + suffix].append(time.perf_counter() - t0)
    batches = [dm.make_batch(r, dm.noise) for r in raws]
    keys = ("vdgns_dense", "vdgns_sparse", "baseline", "vdgns_default")
    steps: dict[str, list[float]] = {k: [] for k in keys}
    runs = (
        ("vdgns_dense", "vdgns", False),
        ("vdgns_sparse", "vdgns", None),
        ("baseline", "baseline", None),
        ("vdgns_default", "default", None),
    )
    for b in batches[:2]:
        for _, name, sparse in runs:
            enc._sparse_first_layer = sparse
            compute_step(models[name], opts[name], b)  # warm-up
    for _ in range(rounds):
        for b in batches:
            for key, name, sparse in runs:
                enc._sparse_first_layer = sparse
                t0 = time.perf_counter()
                compute_step(models[name], opts[name], b)
                steps[key].append(time.perf_counter() - t0)
    enc._sparse_first_layer = None
    motion = motion_map_times(models["default"].video_encoder, [r["video"] for r in raws], rounds)
    density = [p.density for p in plans]
    out = {
        "batch_videos": int(videos[0].shape[0]),
        "video_frames": int(videos[0].shape[1]),
        "density_median": float(np.median(density)),
        "density_range": [float(min(density)), float(max(density))],
        "density_threshold": SPARSE_MAX_DENSITY,
        "sparse_batches": sum(p.sparse for p in plans),
        "batches": len(plans),
        "max_relative_difference": difference,
    }
    out.update({f"{k}_s": float(np.median(v)) for k, v in times.items()})
    out.update({f"step_{k}_s": float(np.median(v)) for k, v in steps.items()})
    out["speedup"] = out["dense_s"] / out["sparse_s"]
    out["step_ratio_dense"] = out["step_vdgns_dense_s"] / out["step_baseline_s"]
    out["step_ratio_sparse"] = out["step_vdgns_sparse_s"] / out["step_baseline_s"]
    out["step_ratio_default"] = out["step_vdgns_default_s"] / out["step_baseline_s"]
    out.update(motion)
    return out


def motion_map_times(encoder, videos: list[torch.Tensor], rounds: int) -> dict:
    """Median seconds per batch of the default encoder's motion maps, pooled:
    :func:`~vdgns.models.video.motion_maps` and the formula it replaced (int16 differences,
    ``amax`` over the channels, ``avg_pool2d``), interleaved; they must agree exactly."""
    from vdgns.models.video import motion_maps

    def reference(video: torch.Tensor) -> torch.Tensor:
        x = video.to(torch.int16)
        change = (x[:, 1:] - x[:, :-1]).abs().amax(-1) > encoder.motion_threshold * 255.0
        maps = torch.cat([torch.zeros_like(change[:, :1]), change], dim=1).float()
        return torch.nn.functional.avg_pool2d(maps.flatten(0, 1)[:, None], encoder.pool)

    def fast(video: torch.Tensor) -> torch.Tensor:
        return motion_maps(video, encoder.motion_threshold, encoder.pool).flatten(0, 1)[:, None]

    for v in videos:
        if not torch.equal(fast(v), reference(v)):
            raise AssertionError("motion_maps differs from the reference formula")
    times: dict[str, list[float]] = {"fast": [], "reference": []}
    for _ in range(rounds):
        for v in videos:
            for key, fn in (("fast", fast), ("reference", reference)):
                t0 = time.perf_counter()
                fn(v)
                times[key].append(time.perf_counter() - t0)
    out = {f"motion_maps_{k}_s": float(np.median(v)) for k, v in times.items()}
    return {**out, "motion_pool": int(encoder.pool)}


def format_video_first_layer(v: dict) -> list[str]:
    """The lines of (b')."""
    lo, hi = v["density_range"]
    return [
        f"(b') Table 2 video encoder, first layer 12288 -> 256 on {v['batch_videos']} x "
        f"{v['video_frames']} frames (real batches; dense, sparse, baseline interleaved)",
        f"    density of the frame differences (changed 8-byte words): median "
        f"{v['density_median']:.4f} ({lo:.4f}-{hi:.4f}); sparse taken in {v['sparse_batches']}/"
        f"{v['batches']} batches (dense above {v['density_threshold']}); sparse - dense, output "
        f"and gradients: at most {v['max_relative_difference']:.1e} of the largest value",
        f"    forward + backward: dense {1e3 * v['dense_s']:.1f} ms, sparse "
        f"{1e3 * v['sparse_s']:.1f} ms ({v['speedup']:.1f}x); forward alone: dense "
        f"{1e3 * v['dense_forward_s']:.1f} ms, sparse {1e3 * v['sparse_forward_s']:.1f} ms",
        f"    compute step: VDGNS dense {1e3 * v['step_vdgns_dense_s']:.1f} ms, VDGNS sparse "
        f"{1e3 * v['step_vdgns_sparse_s']:.1f} ms, baseline {1e3 * v['step_baseline_s']:.1f} ms; "
        f"VDGNS/baseline {v['step_ratio_dense']:.2f}x dense, {v['step_ratio_sparse']:.2f}x sparse",
        f"    the default VDGNS (motion maps pooled "
        f"{v['motion_pool']}x{v['motion_pool']}, material term): compute step "
        f"{1e3 * v['step_vdgns_default_s']:.1f} ms, {v['step_ratio_default']:.2f}x the baseline; "
        f"its motion maps {1e3 * v['motion_maps_fast_s']:.1f} ms per batch (the formula they "
        f"replaced: {1e3 * v['motion_maps_reference_s']:.1f} ms)",
    ]


# --------------------------------------------------------------------------- (c) rollouts


def test_states(dm, trajectories: Sequence[int]) -> tuple[torch.Tensor, torch.Tensor, list[int]]:
    """Windows x_{t0-C} .. x_{t0} (t0 = first frame, 1 s) of test trajectories, as one batch."""
    ds = dm.dataset("test")
    t0, c = dm.hparams.first_frame, dm.hparams.history
    windows, sizes = [], []
    for k in trajectories:
        pos = ds.read_positions(k, slice(t0 - c, t0 + 1))
        windows.append(torch.from_numpy(pos).transpose(0, 1))
        sizes.append(pos.shape[1])
    batch = torch.repeat_interleave(torch.arange(len(sizes)), torch.tensor(sizes))
    return torch.cat(windows), batch, sizes


def encodings(model, dm, trajectories: Sequence[int]) -> tuple[torch.Tensor, float]:
    """Physical encodings from a video of another test trajectory of the same material."""
    ds = dm.dataset("test")
    rng = np.random.default_rng(0)
    others = [int(rng.choice(ds.candidates[k])) for k in trajectories]
    videos = torch.from_numpy(np.stack([ds.read_video(v) for v in others]))
    t0 = time.perf_counter()
    with torch.no_grad():
        enc = model.encode_video(videos)
    return enc, time.perf_counter() - t0


def mpm_ground_truth(dm, trajectories: Sequence[int], n_frames: int) -> dict:
    """The MPM solver making ``n_frames`` frames of the same discs (one, and all batched)."""
    from data_gen import mpm

    ds = dm.dataset("test")
    solver = mpm.MPMConfig(**ds.info.config["solver"])
    discs = []
    for k in trajectories:
        g = ds.file[ds.names[k]]
        a = g.attrs
        rng = np.random.default_rng(int(a["seed"]))
        d = mpm.sample_disc(rng, solver, str(a["material"]), float(a["friction_angle"]))
        if not np.array_equal(d.positions, g["position"][0]):
            raise BenchError(f"test trajectory {k}: its seed does not give its initial disc")
        discs.append(d)
    mpm.init_taichi("cpu")
    mpm.simulate(discs[:1], 2, solver)  # compile
    t0 = time.perf_counter()
    mpm.simulate(discs[:1], n_frames + 1, solver)
    single = time.perf_counter() - t0
    out = {"frames": n_frames, "single_s": single, "single_frames_per_s": n_frames / single}
    if len(discs) > 1:
        t0 = time.perf_counter()
        mpm.simulate(discs, n_frames + 1, solver)
        batched = time.perf_counter() - t0
        out.update(batched_trajectories=len(discs), batched_s=batched)
        out["batched_frames_per_s"] = n_frames / batched
    return out


class SteadyModel:
    """A simulator for timing rollouts: the real forward pass every step, then no motion.

    ``predict_acceleration`` runs the wrapped model's full GNS forward on the step's graph and
    returns ``-velocity`` instead of its prediction, so the particles stay where they are at
    t = 1 s. A barely trained model's rollouts diverge, and ``rollout`` stops simulating diverged
    states, which would make the timing depend on the weights; this keeps every state's graph
    at its true size for all steps.
    """

    def __init__(self, model) -> None:
        self.model = model
        self.stats = model.stats

    def predict_acceleration(self, graph, encoding):
        self.model.predict_acceleration(graph, encoding)
        return -graph.velocity


def mm_out_rate(m: int, k: int, n: int, rounds: int = 5) -> float:
    """GFLOP/s of ``torch.mm`` of an (m, k) by a (k, n) float32 matrix into a kept output (the
    rollout's product shape, without the page faults of a fresh output)."""
    a, b, c = torch.randn(m, k), torch.randn(k, n), torch.empty(m, n)
    reps = max(1, int(2e8 // (2 * m * k * n)))
    sec, _ = median_rounds(lambda: torch.mm(a, b, out=c), rounds, reps)
    return 2 * m * k * n / sec / 1e9


def spread(sizes: np.ndarray, n: int) -> list[int]:
    """``n`` test trajectories: the median-sized one for 1, else every (len / n)-th (the split
    lists the materials in turn, so each gets its share)."""
    if n == 1:
        return [int(np.argsort(sizes)[len(sizes) // 2])]
    return list(range(0, len(sizes), max(1, len(sizes) // n)))[:n]


def _step_parts(model, window: torch.Tensor, batch: torch.Tensor, enc: torch.Tensor) -> dict:
    """Seconds of one step's parts at the rollout start: neighbour search, the whole graph build
    (``build_graph``), the model's forward (``predict_acceleration``)."""
    from vdgns.data.features import build_graph
    from vdgns.data.neighbors import radius_graph
    from vdgns.models.factored import reuse_buffers

    stats = model.stats
    out = {}
    with torch.no_grad(), reuse_buffers():
        model.predict_acceleration(build_graph(window, batch, stats), enc)  # the kept buffer
        t0 = time.perf_counter()
        radius_graph(window[:, -1].contiguous(), stats.radius, batch=batch, loop=True)
        t1 = time.perf_counter()
        graph = build_graph(window, batch, stats)
        t2 = time.perf_counter()
        model.predict_acceleration(graph, enc)
        t3 = time.perf_counter()
    out.update(neighbours=t1 - t0, graph=t2 - t1, forward=t3 - t2)
    return out


def forward_ops(model, window: torch.Tensor, batch: torch.Tensor, enc: torch.Tensor) -> dict:
    """Self CPU seconds of the aten ops of one forward (``predict_acceleration``) at the rollout
    start, the six largest by name and the rest together."""
    from torch.profiler import ProfilerActivity, profile

    from vdgns.data.features import build_graph
    from vdgns.models.factored import reuse_buffers

    with torch.no_grad(), reuse_buffers():
        graph = build_graph(window, batch, model.stats)
        model.predict_acceleration(graph, enc)  # the kept buffer
        with profile(activities=[ProfilerActivity.CPU]) as prof:
            model.predict_acceleration(graph, enc)
    ops: dict[str, float] = {}
    for ev in prof.events():
        if ev.name.startswith(("aten::", "vdgns::")):
            ops[ev.name] = ops.get(ev.name, 0.0) + ev.self_cpu_time_total / 1e6
    top = dict(sorted(ops.items(), key=lambda kv: -kv[1])[:6])
    top["other ops"] = sum(ops.values()) - sum(top.values())
    return top


#: the inference paths of ``GNS.forward`` without gradients: (``GNS.in_runs``, ``GNS.kernel``)
PATHS = {"kernel": (True, True), "runs": (True, False), "whole": (False, False)}


def set_path(gns, path: str) -> None:
    """Make ``gns`` take one of :data:`PATHS`: the compiled edge kernel, cache-sized runs of
    eager ops, or eager ops on whole ``(E, H)`` tensors."""
    gns.in_runs, gns.kernel = PATHS[path]


def rollout_table(dm, model, steady, args) -> dict:
    """Particle-steps per second of batched rollouts of 1, 8 and 120 test trajectories beside
    the edge-MLP floor; for each, the step's parts and the three inference paths
    (:data:`PATHS`; the kernel only where it builds), in interleaved rounds.

    The floor: the FLOPs of the edge MLPs as ``GNS.forward`` computes them
    (:func:`~benchmarks.flops.gns_computed_flops` with no nodes) at the ``torch.mm`` rate of the
    ``(E, 48) @ (48, 48)`` product into a kept output, measured here; beside it the same FLOPs at
    the rate of one run's product, ``(RUN_EDGES, 48) @ (48, 48)``, whose operands sit in the cache
    (a stricter floor).
    """
    from vdgns.models import kernels
    from vdgns.models.factored import RUN_EDGES
    from vdgns.models.rollout import rollout

    paths = ["whole", "runs"] + (["kernel"] if kernels.edge_block() is not None else [])
    default = paths[-1]
    ds = dm.dataset("test")
    sizes = np.array(ds.info.n_particles)
    gns = model.gns
    rows = []
    for n in args.rollout_sizes:
        trajs = spread(sizes, n)
        window, batch, _ = test_states(dm, trajs)
        enc, _ = encodings(model, dm, trajs)
        graph_edges = _edges(model, window, batch)
        steps = max(2, int(args.rollout_particle_steps // window.shape[0]))
        steps = min(steps, args.rollout_steps)
        rollout(steady, window, batch, enc, 2)  # warm-up
        times: dict[str, list[float]] = {p: [] for p in [*paths, "no_forward"]}
        parts: dict[str, list[dict]] = {p: [] for p in paths}
        for _ in range(args.rollout_rounds):
            for path in paths:
                set_path(gns, path)
                t0 = time.perf_counter()
                rollout(steady, window, batch, enc, steps)
                times[path].append((time.perf_counter() - t0) / steps)
                parts[path].append(_step_parts(model, window, batch, enc))
            t0 = time.perf_counter()
            rollout(NoForward(model), window, batch, enc, steps)
            times["no_forward"].append((time.perf_counter() - t0) / steps)
        ops = {}
        if n == max(args.rollout_sizes):
            for path in paths:
                set_path(gns, path)
                ops[path] = forward_ops(model, window, batch, enc)
        set_path(gns, default)
        step = {k: float(np.median(v)) for k, v in times.items()}
        part = {
            path: {k: float(np.median([p[k] for p in v])) for k in v[0]}
            for path, v in parts.items()
        }
        edge_flops = gns_computed_flops(gns, 0, graph_edges)
        rate = mm_out_rate(graph_edges, gns.latent, gns.latent)
        floor = edge_flops / (rate * 1e9)
        cached = mm_out_rate(min(graph_edges, RUN_EDGES), gns.latent, gns.latent)
        rows.append(
            {
                "trajectories": len(trajs),
                "particles": int(window.shape[0]),
                "edges": graph_edges,
                "steps": steps,
                "rounds": args.rollout_rounds,
                "path": default,
                "step_s": step[default],
                "step_s_by_path": {p: step[p] for p in paths},
                "step_s_range": [float(min(times[default])), float(max(times[default]))],
                "particle_steps_per_s": window.shape[0] / step[default],
                "particle_steps_per_s_by_path": {p: window.shape[0] / step[p] for p in paths},
                "ab_over_default": {
                    p: float(np.median(np.array(times[p]) / np.array(times[default])))
                    for p in paths
                },
                "parts_s": part[default],
                "parts_s_by_path": part,
                "step_s_no_forward": step["no_forward"],
                "forward_ops_s": ops,
                "edge_gflop": edge_flops / 1e9,
                "edge_gflop_architecture": gns_flops(gns, 0, graph_edges) / 1e9,
                "gns_gflop_computed": gns_computed_flops(gns, window.shape[0], graph_edges) / 1e9,
                "mm_gflops": rate,
                "floor_s": floor,
                "mm_gflops_in_cache": cached,
                "floor_in_cache_s": edge_flops / (cached * 1e9),
                "ratio_to_floor": step[default] / floor,
                "ratio_to_floor_by_path": {p: step[p] / floor for p in paths},
            }
        )
    return {"rows": rows, "paths": paths, "target_ratio": ROLLOUT_TARGET}


def _edges(model, window: torch.Tensor, batch: torch.Tensor) -> int:
    """Edges of the graph at the rollout start."""
    from vdgns.data.features import build_graph

    return int(build_graph(window, batch, model.stats).edge_index.shape[1])


class NoForward(SteadyModel):
    """:class:`SteadyModel` without the GNS forward: a rollout of it times the graph build and
    the rollout's own work (integration, walls, divergence checks, the window)."""

    def predict_acceleration(self, graph, encoding):
        return -graph.velocity


def bench_rollouts(dm, model, args) -> dict:
    """(c) rollout steps per second, single and batched, beside the MPM solver."""
    from vdgns.models.rollout import rollout

    model.eval()
    steady = SteadyModel(model)
    ds = dm.dataset("test")
    sizes = np.array(ds.info.n_particles)
    single = [int(np.argsort(sizes)[len(sizes) // 2])]  # the median-sized test trajectory
    everyone = list(range(len(sizes)))
    out: dict = {"single_trajectory": single[0], "single_particles": int(sizes[single[0]])}
    window, batch, _ = test_states(dm, single)
    enc, enc_s = encodings(model, dm, single)
    out["encode_one_video_s"] = enc_s
    rollout(steady, window, batch, enc, 3)  # warm-up
    t0 = time.perf_counter()
    _, diverged = rollout(steady, window, batch, enc, args.rollout_steps)
    sec = time.perf_counter() - t0
    out.update(single_steps=args.rollout_steps, single_s=sec, single_diverged=int(diverged.sum()))
    out["single_steps_per_s"] = args.rollout_steps / sec
    window, batch, _ = test_states(dm, everyone)
    enc, enc_s = encodings(model, dm, everyone)
    out.update(batched_trajectories=len(everyone), batched_particles=int(sizes.sum()))
    out["encode_all_videos_s"] = enc_s
    t0 = time.perf_counter()
    _, diverged = rollout(steady, window, batch, enc, args.batched_steps)
    sec = time.perf_counter() - t0
    out.update(batched_steps=args.batched_steps, batched_s=sec)
    out["batched_diverged"] = int(diverged.sum())
    out["batched_steps_per_s"] = args.batched_steps / sec
    out["batched_state_steps_per_s"] = len(everyone) * args.batched_steps / sec
    out["batched_300_steps_s_extrapolated"] = 300 * sec / args.batched_steps
    out["mpm"] = mpm_ground_truth(dm, everyone if args.mpm_batched else single, 300)
    out["table"] = rollout_table(dm, model, steady, args)
    return out


# --------------------------------------------------------------------------- (d) evaluation


def bench_evaluation(dm, model, run_it: bool, preset: str = "paper") -> dict:
    """(d) The full evaluation of a paper run: ``default_callbacks("paper")`` at ``on_test_end``.

    Runs ``Trainer.test`` (one test batch: the callbacks evaluate on the whole data sets
    themselves) with the paper's evaluation callbacks and reports each one's time. Only with
    ``run_it`` (``--evaluation``): it takes far longer than the rest of the benchmark.
    """
    try:
        callbacks = importlib.import_module("vdgns.evaluation.callbacks")
    except ImportError:
        return {"available": False, "note": "not available yet (no vdgns.evaluation.callbacks)"}
    factory = getattr(callbacks, "default_callbacks", None)
    if factory is None:
        return {"available": False, "note": "not available yet (no default_callbacks)"}
    if not run_it:
        return {
            "available": True,
            "ran": False,
            "note": "not run here: python -m benchmarks.learner --evaluation (10-15 min on 2 idle cores)",
        }
    import lightning as L

    cbs = list(factory(preset))
    trainer = L.Trainer(
        accelerator="cpu",
        devices=1,
        limit_test_batches=1,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        callbacks=cbs,
    )
    t0 = time.perf_counter()
    trainer.test(model, datamodule=dm, verbose=False)
    total = time.perf_counter() - t0
    parts = {type(cb).__name__: float(getattr(cb, "seconds", float("nan"))) for cb in cbs}
    failed = [type(cb).__name__ for cb in cbs if getattr(cb, "result", None) is None]
    return {
        "available": True,
        "ran": True,
        "callbacks_preset": preset,
        "seconds": total,
        "parts_s": parts,
        "failed": failed,
    }


# --------------------------------------------------------------------------- report


def _ms(x: float) -> str:
    return f"{1e3 * x:8.1f} ms"


def _appearance_lines(res: dict) -> list[str]:
    a = res.get("appearance")
    if a is None:
        return []
    t = res["training"]
    share = {
        k: 100 * a["extra_ms_per_batch"] / (1e3 * t[k]["compute_step_s"])
        for k in t
        if k in ("vdgns", "baseline")
    }
    return [
        f"re-rendered training videos (data.appearance.kind random): {a['random_ms_per_batch']:.1f} ms "
        f"per batch against {a['stored_ms_per_batch']:.1f} ms stored, {a['extra_ms_per_batch']:+.1f} ms: "
        + ", ".join(f"{v:.0f} % of a {k} compute step" for k, v in share.items())
    ]


def format_rollout_table(table: dict) -> list[str]:
    """The particle-steps table of (c) and the step's parts."""
    paths = table["paths"]
    default = paths[-1]
    others = [p for p in paths if p != default]
    lines = [
        "    batched rollouts beside the edge-MLP floor (the edge FLOPs GNS.forward computes at the "
        "torch.mm rate of (E, 48) @ (48, 48));",
        f"    ms/step on the default inference path ({default}); kernel: the compiled edge kernel "
        "(GNS.kernel), runs: eager ops in cache-sized runs of edges (GNS.in_runs), whole: eager "
        "ops on whole (E, 48) tensors, interleaved",
        f"    {'trajectories':>12} {'particles':>9} {'edges':>8} {'ms/step':>8} "
        f"{'particle-steps/s':>16} {'edge GFLOP':>10} {'mm GF/s':>7} {'floor ms':>8} "
        f"{'x floor':>7}" + "".join(f" {p + ' ms':>8} {p + '/' + default:>12}" for p in others),
    ]
    for row in table["rows"]:
        lines.append(
            f"    {row['trajectories']:>12} {row['particles']:>9} {row['edges']:>8} "
            f"{1e3 * row['step_s']:>8.1f} {row['particle_steps_per_s']:>16.0f} "
            f"{row['edge_gflop']:>10.2f} {row['mm_gflops']:>7.0f} {1e3 * row['floor_s']:>8.1f} "
            f"{row['ratio_to_floor']:>7.2f}"
            + "".join(
                f" {1e3 * row['step_s_by_path'][p]:>8.1f} {row['ab_over_default'][p]:>12.2f}"
                for p in others
            )
        )
    lines.append(
        "    in-cache floor (the same FLOPs at the rate of one run's (8192, 48) @ (48, 48)): "
        + ", ".join(
            f"{r['trajectories']}: {1e3 * r['floor_in_cache_s']:.1f} ms "
            f"({r['mm_gflops_in_cache']:.0f} GF/s, {r['step_s'] / r['floor_in_cache_s']:.1f}x)"
            for r in table["rows"]
        )
    )
    big = table["rows"][-1]
    lines.append(
        f"    {big['trajectories']} trajectories within {table['target_ratio']:.0f}x of the floor: "
        f"{'met' if big['ratio_to_floor'] <= table['target_ratio'] else 'NOT met'}"
    )
    lines.append(
        "    one step's parts, each timed alone: the graph (neighbour search + features), the GNS "
        "forward, and the rollout's own work"
    )
    lines.append(
        "    (integration, walls, divergence checks, window: a rollout without the forward, "
        "minus the graph)"
    )
    for row in table["rows"]:
        own = row["step_s_no_forward"] - row["parts_s"]["graph"]
        for path in reversed(paths):
            p = row["parts_s_by_path"][path]
            lines.append(
                f"    {row['trajectories']:>4} ({path:>6}): graph {1e3 * p['graph']:.1f} ms "
                f"(neighbours {1e3 * p['neighbours']:.1f}), GNS forward {1e3 * p['forward']:.1f} "
                f"ms, rollout's own {1e3 * own:.1f} ms; sum "
                f"{1e3 * (p['graph'] + p['forward'] + own):.1f} ms of the measured "
                f"{1e3 * row['step_s_by_path'][path]:.1f}"
            )
        for path, ops in row["forward_ops_s"].items():
            lines.append(
                f"    GNS forward of {row['trajectories']} ({path}) by op, self time: "
                + ", ".join(f"{k.split('::')[-1]} {1e3 * v:.1f}" for k, v in ops.items())
                + " ms"
            )
    return lines


def format_report(res: dict) -> str:
    """The tables printed at the end."""
    m, g, t, r, d = res["machine"], res["graphs"], res["training"], res["rollout"], res["data"]
    lines = [
        f"vdgns benchmark on {res['root']} (torch {res['torch']}, {res['threads']} threads)",
        f"machine: {m['cpu']}, {m['cores']} cores; load average before {m['loadavg']}, "
        f"after {res['loadavg_after']}",
        "other processes used, on average, "
        + ", ".join(
            f"{v['cores_other_processes']:.2f} cores during {k}"
            for k, v in res["cpu_by_section"].items()
        ),
        "",
        f"data loading (DataLoader, num_workers=0): {d['loader_ms_per_batch']:.1f} ms per batch of "
        f"{t['batch_size']} (HDF5 window {d['hdf5_window_ms_per_state']:.2f} ms + video "
        f"{d['hdf5_video_ms_per_state']:.2f} ms per state, {d['video_mb_per_batch']:.1f} MB video)",
        *_appearance_lines(res),
        "",
        f"(a) graph construction, batches of {t['batch_size']} states "
        f"({g['particles_per_state']:.0f} particles, {g['edges_per_state']:.0f} edges per state)",
        f"    total with training noise {g['total_train_noise_ms_per_state']:7.3f} ms/state  "
        f"(target < {GRAPH_TARGET_MS} ms: {'met' if g['meets_target'] else 'NOT met'}; "
        f"authors ~{AUTHORS_GRAPH_MS:.0f} ms)",
        f"    total without noise       {g['total_no_noise_ms_per_state']:7.3f} ms/state",
        f"    neighbours (kd-tree)      {g['neighbours_kdtree_ms_per_state']:7.3f} ms/state  "
        f"(cell list: {g['neighbours_cells_ms_per_state']:.3f})",
        f"    rest (features, normalisation, noise) {g['rest_ms_per_state']:7.3f} ms/state",
        "",
        f"(b) training, batch {t['batch_size']}, {t['nodes']:.0f} nodes and {t['edges']:.0f} "
        f"edges per batch, {t['video_frames']}-frame videos",
        f"    torch.mm rate (forward + backward shapes): GNS (E x 48 @ 48 x 48) "
        f"{res['rates']['gns']['gflops']:.1f} GFLOP/s [E x 144 @ 144 x 48: "
        f"{res['rates']['gns_concatenated_144']['gflops']:.1f}], video (B*80 x 12288 @ 12288 x "
        f"256) {res['rates']['video']['gflops']:.1f} GFLOP/s",
        f"    one elementwise pass over the (E, 48) edge latents: add "
        f"{1e3 * res['rates']['edge_elementwise_pass']['add_s']:.2f} ms "
        f"({res['rates']['edge_elementwise_pass']['add_gb_per_s']:.0f} GB/s), tanh "
        f"{1e3 * res['rates']['edge_elementwise_pass']['tanh_s']:.2f} ms",
        f"    {'':<34}{'VDGNS':>12}{'baseline':>12}",
    ]
    v, b = t["vdgns"], t["baseline"]

    def row(label: str, fn: Callable[[dict], str]) -> None:
        lines.append(f"    {label:<34}{fn(v):>12}{fn(b):>12}")

    row("compute step (fwd+bwd+Adam)", lambda x: f"{1e3 * x['compute_step_s']:.1f} ms")
    row("  steps/s", lambda x: f"{x['compute_steps_per_s']:.2f}")
    row("  samples/s", lambda x: f"{x['compute_samples_per_s']:.1f}")
    row(
        "GFLOP/step, layers (fwd+bwd)",
        lambda x: f"{(x['flops']['gns_train'] + x['flops'].get('video_train', 0)) / 1e9:.2f}",
    )
    row(
        "GFLOP/step, as computed",
        lambda x: (
            f"{(x['flops']['gns_train_computed'] + x['flops'].get('video_train', 0)) / 1e9:.2f}"
        ),
    )
    row("  mm rate, GNS 48 shapes", lambda x: f"{x['floor_rates']['gns']['gflops']:.0f} GF/s")
    row(
        "  mm rate, GNS 144 shapes",
        lambda x: f"{x['floor_rates']['gns_concatenated_144']['gflops']:.0f} GF/s",
    )
    row("  mm rate, video shapes", lambda x: f"{x['floor_rates']['video']['gflops']:.0f} GF/s")
    row("floor: the layers at mm rate", lambda x: f"{1e3 * x['floor_s']['total']:.1f} ms")
    row("  ratio to floor (target 1.5)", lambda x: f"{x['ratio_to_floor']:.2f}x")
    row("floor: as computed", lambda x: f"{1e3 * x['floor_computed_s']['total']:.1f} ms")
    row("  ratio to that floor", lambda x: f"{x['ratio_to_floor_computed']:.2f}x")
    row("  matmul rate inside the step", lambda x: f"{x['in_situ_matmul_gflops']:.1f} GF/s")
    for k in ("encoding", "gns_forward", "backward", "adam"):
        row(f"  part: {k}", lambda x, k=k: f"{1e3 * x['parts_s'][k]:.1f} ms")
    if "gns_backward_only" in v["parts_s"]:
        gns_bwd = v["parts_s"]["gns_backward_only"]
        lines.append(
            f"    VDGNS backward split: GNS {1e3 * gns_bwd:.1f} ms, video encoder "
            f"{1e3 * (v['parts_s']['backward'] - gns_bwd):.1f} ms (by difference)"
        )
    lines.append("    forward + backward by op kind (torch.profiler self time, % of its wall):")
    row("  profiled fwd+bwd wall", lambda x: f"{1e3 * x['profile']['profiled_wall_s']:.1f} ms")
    cats = list(dict.fromkeys([*v["profile"]["seconds"], *b["profile"]["seconds"]]))

    def share(x: dict, c: str) -> str:
        p = x["profile"]
        return f"{100 * p['seconds'].get(c, 0.0) / p['profiled_wall_s']:.0f} %"

    for c in cats:
        row(f"  {c[:32]}", lambda x, c=c: share(x, c))
    row("  aten ops per step", lambda x: f"{x['profile']['ops_per_step']:.0f}")
    pass_s = res["rates"]["edge_elementwise_pass"]["add_s"]

    def passes(x: dict) -> str:
        p = x["profile"]["seconds"]
        other = sum(v for k, v in p.items() if not k.startswith(("mat", "LSTM", "outside")))
        return f"{other / pass_s:.0f}"

    row("  non-matmul ops, in (E,48) adds", passes)
    if "lightning" in v:
        row("Lightning fit: steps/s", lambda x: f"{x['lightning']['steps_per_s']:.2f}")
        row("  samples/s", lambda x: f"{x['lightning']['samples_per_s']:.1f}")
        row("  ms per step", lambda x: f"{1e3 * x['lightning']['seconds_per_step']:.0f} ms")
        load = d["loader_ms_per_batch"] / 1e3
        graph = g["total_train_noise_ms_per_state"] * t["batch_size"] / 1e3

        def extra(x: dict) -> str:
            return f"{1e3 * (x['lightning']['seconds_per_step'] - x['compute_step_s']):.0f} ms"

        row("  minus the compute step", extra)
        lines.append(
            f"      (of which loading {1e3 * load:.0f} ms + graphs {1e3 * graph:.0f} ms; the rest "
            "is Lightning and logging, or noise:"
        )
        lines.append("       the fit draws other batches, whose sizes vary by +-40 %)")
    if "video_first_layer" in res:
        lines += ["", *format_video_first_layer(res["video_first_layer"])]
    lines += ["", *format_rollouts(r)]
    e = res["evaluation"]
    lines += [
        "",
        "(d) FULL EVALUATION OF A PAPER RUN (vdgns.evaluation.callbacks.default_callbacks):",
    ]
    if e.get("ran"):
        lines.append(
            f"    {e['seconds']:.0f} s in all (Trainer.test, callbacks of preset "
            f"{e['callbacks_preset']!r}, model after a few training steps; other processes "
            f"used {res['cpu_by_section']['evaluation']['cores_other_processes']:.2f} cores)"
        )
        for k, v in e["parts_s"].items():
            lines.append(f"      {k:<20} {v:8.1f} s")
        if e["failed"]:
            lines.append(f"    without a result (failed or not applicable): {e['failed']}")
    else:
        lines.append(f"    {e['note']}")
    return "\n".join(lines)


def format_rollouts(r: dict) -> list[str]:
    """The lines of (c)."""
    mp = r["mpm"]
    lines = [
        "(c) rollout from t = 1 s: every step the graph and the GNS forward of VDGNS (weights "
        "after a few steps),",
        "    then the particles are held still (SteadyModel), so no state diverges and every "
        f"graph keeps its size (diverged: {r['single_diverged']} single, "
        f"{r['batched_diverged']} batched)",
        f"    one trajectory ({r['single_particles']} particles): {r['single_steps']} steps in "
        f"{r['single_s']:.2f} s = {r['single_steps_per_s']:.1f} steps/s",
        f"    all {r['batched_trajectories']} test trajectories ({r['batched_particles']} "
        "particles): "
        f"{r['batched_steps_per_s']:.2f} steps/s = {r['batched_state_steps_per_s']:.1f} "
        f"trajectory-steps/s over {r['batched_steps']} steps; 300 steps EXTRAPOLATED: "
        f"{r['batched_300_steps_s_extrapolated']:.0f} s",
        f"    MPM solver, same disc, 300 frames: {mp['single_s']:.2f} s = "
        f"{mp['single_frames_per_s']:.0f} frames/s (Taichi, 1 thread)",
    ]
    if "batched_s" in mp:
        lines.append(
            f"    MPM solver, all {mp['batched_trajectories']} discs in one launch, 300 frames: "
            f"{mp['batched_s']:.1f} s"
        )
    if "table" in r:
        lines += ["", *format_rollout_table(r["table"])]
    return lines


def build_parser() -> CommandParser:
    p = CommandParser("python -m benchmarks.learner", __doc__, raw_description=True)
    add_data_arguments(p, verify=False, root=str(DEFAULT_ROOT), aliases=("--root",))
    p.add_option("--quick", action="store_true", help="fewer batches and steps (a check)")
    p.add_option("--threads", type=int, help="torch threads (default: torch's own)")
    p.add_option("--batches", type=int, help="real batches measured (default 10, quick 4)")
    p.add_option("--rounds", type=int, help="timing rounds over them (default 3, quick 1)")
    p.add_option("--rollout_steps", type=int, help="steps of the single rollout (default 300)")
    p.add_option("--batched_steps", type=int, help="steps of the batched rollout (default 10)")
    p.add_option(
        "--rollout_sizes",
        type=int,
        nargs="+",
        default=list(ROLLOUT_SIZES),
        help="trajectories per rollout in the particle-steps table (default 1 8 120)",
    )
    p.add_option(
        "--rollout_rounds", type=int, help="interleaved rounds of that table (default 3, quick 1)"
    )
    p.add_option(
        "--evaluation", action="store_true", help="also time the full evaluation (d): long"
    )
    p.add_option(
        "--evaluation_preset",
        default="paper",
        help="callback sizes of (d): paper (default) or tiny (a smoke test)",
    )
    p.add_option(
        "--video_first_layer",
        action="store_true",
        help="only (b'): the video encoder's first layer and step, dense and sparse (~2 min)",
    )
    p.add_option(
        "--rollouts",
        action="store_true",
        help="only (c): rollouts, the particle-steps table and the step's parts (1-2 min)",
    )
    p.add_option("--json", type=Path, default=RESULTS, help=f"results file (default {RESULTS})")
    return p


def configure(args: Namespace) -> Namespace:
    """Fill the defaults that depend on ``--quick``."""
    q = args.quick
    args.batches = args.batches or (4 if q else 10)
    args.rounds = args.rounds or (1 if q else 3)
    args.rollout_steps = args.rollout_steps or (30 if q else 300)
    args.batched_steps = args.batched_steps or (2 if q else 10)
    args.rollout_rounds = args.rollout_rounds or (1 if q else 3)
    args.rollout_particle_steps = 3e4 if q else 1.5e5  # per round and path of the table
    args.profile_steps = 2 if q else 3
    args.lightning_warmup = 2 if q else 3
    args.lightning_steps = 3 if q else 20
    args.mpm_batched = not q
    return args


def run(args: Namespace) -> dict:
    """Every measurement; returns the results dictionary."""
    from vdgns.data.datamodule import VideoStateDataModule

    if args.threads:
        torch.set_num_threads(args.threads)
    machine = machine_info()
    root = ensure_data(Path(args.data.root))
    dm = VideoStateDataModule(root=str(root), batch_size=8)
    dm.setup("fit")
    print(f"reading {args.batches} training batches ...", flush=True)
    raws, data = real_batches(dm, args.batches)
    cpu: dict[str, dict] = {}
    print("(a) graphs ...", flush=True)
    with CpuShare() as share:
        graphs = bench_graphs(dm, raws, args.rounds + 2)
        e = int(round(graphs["edges_per_state"] * 8))
        frames = 8 * int(raws[0]["video"].shape[1])
        rounds = 5 if args.quick else 9
        shapes = {  # the biggest layers' shapes as the models compute them, forward + backward
            "gns": [(e, 48, 48), (e, 48, 48), (48, e, 48)],
            "gns_concatenated_144": [(e, 144, 48), (e, 48, 144), (144, e, 48)],
            "video": [(frames, 12288, 256), (12288, frames, 256)],
        }
        rates = {k: group_rate(v, rounds) for k, v in shapes.items()}
        rates["edge_elementwise_pass"] = elementwise_pass(e, 48, rounds)
    cpu["graphs and rates"] = share.as_dict()
    print("(b) training ...", flush=True)
    with CpuShare() as share:
        training = bench_training(dm, raws, shapes, args)
    cpu["training"] = share.as_dict()
    print("(b') video encoder first layer, dense and sparse ...", flush=True)
    with CpuShare() as share:
        video_layer = bench_video_first_layer(dm, raws, args.rounds)
    cpu["video first layer"] = share.as_dict()
    with CpuShare() as share:
        appearance = bench_appearance(root, 10 if args.quick else 40)
    cpu["re-rendering"] = share.as_dict()
    print("(c) rollouts ...", flush=True)
    with CpuShare() as share:
        model = briefly_trained(dm, raws)
        rollout = bench_rollouts(dm, model, args)
    cpu["rollouts"] = share.as_dict()
    print("(d) evaluation ...", flush=True)
    with CpuShare() as share:
        evaluation = bench_evaluation(dm, model, args.evaluation, args.evaluation_preset)
    cpu["evaluation"] = share.as_dict()
    return {
        "root": str(root),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "quick": args.quick,
        "machine": machine,
        "loadavg_after": load_average(),
        "cpu_by_section": cpu,
        "data": data,
        "appearance": appearance,
        "graphs": graphs,
        "rates": rates,
        "training": training,
        "video_first_layer": video_layer,
        "rollout": rollout,
        "evaluation": evaluation,
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def _run_alone(args: Namespace, field: str, bench) -> dict:
    """One section on the real batches, ``bench(dm, raws)``, with the machine's facts."""
    from vdgns.data.datamodule import VideoStateDataModule

    if args.threads:
        torch.set_num_threads(args.threads)
    machine = machine_info()
    dm = VideoStateDataModule(root=str(ensure_data(Path(args.data.root))), batch_size=8)
    dm.setup("fit")
    raws, _ = real_batches(dm, args.batches)
    with CpuShare() as share:
        res = bench(dm, raws)
    return {
        "root": str(args.data.root),
        "torch": torch.__version__,
        "threads": torch.get_num_threads(),
        "machine": machine,
        "loadavg_after": load_average(),
        "cpu": share.as_dict(),
        field: res,
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }


def run_video_first_layer(args: Namespace) -> dict:
    """Only (b'), on the real batches: ``python -m benchmarks.learner --video_first_layer``."""
    return _run_alone(
        args, "video_first_layer", lambda dm, raws: bench_video_first_layer(dm, raws, args.rounds)
    )


def briefly_trained(dm, raws: list[dict]):
    """The VDGNS of (c) and (d): the Table 2 encoder, the weights after a step on each batch
    (the rollouts' speed depends on the graph sizes, not on the weights)."""
    from vdgns.models.simulator import TABLE2, VDGNS

    torch.manual_seed(0)
    model = VDGNS(video_encoder=TABLE2)
    model.set_stats(dm.stats)
    opt = make_optimizer(model)
    for b in [dm.make_batch(r, dm.noise) for r in raws]:
        compute_step(model, opt, b)
    return model


def run_rollouts(args: Namespace) -> dict:
    """Only (c): ``python -m benchmarks.learner --rollouts``."""
    return _run_alone(
        args, "rollout", lambda dm, raws: bench_rollouts(dm, briefly_trained(dm, raws), args)
    )


def _one_section(args, runner, label: str, name: str, lines, field: str) -> int:
    """Run one section alone (``--video_first_layer``, ``--rollouts``), print and record it."""
    try:
        res = runner(args)
    except BenchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    m = res["machine"]
    print(
        f"vdgns benchmark ({label}) on {res['root']} (torch {res['torch']}, {res['threads']} "
        f"threads); load average before {m['loadavg']}, after {res['loadavg_after']}; other "
        f"processes used {res['cpu']['cores_other_processes']:.2f} cores"
    )
    print("\n".join(lines(res[field])))
    path = update_results(f"vdgns_{name}", res, args.json)
    print(f"\nresults: {path} (key 'vdgns_{name}')")
    return 0


def main(argv: list[str] | None = None) -> int:
    args = configure(build_parser().parse_args(argv))
    warnings.filterwarnings("ignore")  # Lightning's advice (num_workers, ...) is not a result
    logging.getLogger("lightning.pytorch").setLevel(logging.ERROR)
    if args.video_first_layer:
        return _one_section(
            args,
            run_video_first_layer,
            "b'",
            "video_first_layer",
            format_video_first_layer,
            "video_first_layer",
        )
    if args.rollouts:
        return _one_section(args, run_rollouts, "c", "rollouts", format_rollouts, "rollout")
    try:
        res = run(args)
    except BenchError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    print()
    print(format_report(res))
    path = update_results("vdgns", res, args.json)
    print(f"\nresults: {path} (key 'vdgns')")
    return 0


if __name__ == "__main__":
    with friendly():
        sys.exit(main())
