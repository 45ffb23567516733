"""The compiled kernels: the edge kernel's tanh and blocks against the torch paths, the motion
maps against theirs, their checks, and their build (once per machine, atomic, with a
fallback)."""

from __future__ import annotations

import contextlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import torch

from vdgns.models import GNS, factored, kernels
from vdgns.models.sparse import edge_plan

ROOT = Path(__file__).resolve().parents[1]


def _compiler_here() -> bool:
    from torch.utils.cpp_extension import is_ninja_available

    return shutil.which(os.environ.get("CXX", "c++")) is not None and is_ninja_available()


@pytest.fixture(scope="module")
def op():
    """The kernel; where a compiler and ninja exist it must build (a failure is a failure)."""
    if not _compiler_here():
        pytest.skip("no C++ compiler or ninja on this machine: the torch paths serve")
    block = kernels.edge_block()
    assert block is not None, "the kernels did not build with the compiler found"
    return block


def _graph(n: int, per_node: int, seed: int):
    """Edges sorted by receiver (as radius_graph gives them), with nodes that receive nothing
    (the first and the last) and one node that receives 60 edges."""
    gen = torch.Generator().manual_seed(seed)
    receivers = torch.randint(1, n - 1, (per_node * n,), generator=gen)
    receivers[:60] = n // 2
    senders = torch.randint(0, n, (per_node * n,), generator=gen)
    order = torch.argsort(receivers * n + senders)
    edge_index = torch.stack([senders[order], receivers[order]])
    x = torch.randn(n, 14, generator=gen)
    return x, edge_index, torch.randn(edge_index.shape[1], 3, generator=gen)


def test_tanh_to_float_precision(op) -> None:
    """One edge per node, no product: the sums are the kernel's tanh of the sender table, within
    a few float roundings of tanh over -12..12 (both tails included)."""
    x = torch.linspace(-12, 12, 48 * 4001, dtype=torch.float64)
    table = x.float().view(-1, 48).contiguous()
    n = table.shape[0]
    index = torch.arange(n)
    zeros = torch.zeros(n, 48)
    out = op(
        table,
        zeros,
        zeros,
        torch.zeros(48, 48),
        None,
        None,
        index,
        index,
        torch.arange(n + 1),
        None,
    )
    error = (out.double() - torch.tanh(table.double())).abs()
    assert error.max() < 5e-7
    small = table.abs() < 1e-3
    assert (error[small] / table.double().abs()[small].clamp_min(1e-30)).max() < 5e-7


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"hidden_size": 32, "latent_size": 24},
        {"hidden_size": 128},
        {"message_passing_steps": 1},
        {"message_passing_steps": 5},
        {"residual": "none"},
    ],
)
def test_kernel_equals_the_torch_paths(op, kwargs: dict) -> None:
    """Node latents of the kernel path (each block's edges in one call, its buffer written over
    the rows just read) equal the run path's and the reference layers', kept buffer or not."""
    torch.manual_seed(3)
    model = GNS(**kwargs)
    x, edge_index, edge_attr = _graph(300, 20, seed=1)
    assert factored.fusable(model, x, edge_attr)
    with torch.no_grad():
        node = model.node_encoder(x)
        outs = {}
        for name, kernel, fast in [
            ("kernel", True, True),
            ("runs", False, True),
            ("ref", False, False),
        ]:
            model.kernel, model.fast = kernel, fast
            outs[name] = model(x, edge_index, edge_attr)
        model.kernel, model.fast = True, True
        with factored.reuse_buffers():
            kept = [model(x, edge_index, edge_attr) for _ in range(2)]
            small = _graph(40, 5, seed=2)
            model.kernel = False
            small_torch = model(*small)
            model.kernel = True
            small_kernel = model(*small)
        fused = factored.process(model, node, edge_index, edge_attr)
    for other in ("runs", "ref"):
        torch.testing.assert_close(outs["kernel"], outs[other], atol=2e-6, rtol=1e-5)
    assert torch.equal(kept[0], outs["kernel"]) and torch.equal(kept[1], outs["kernel"])
    torch.testing.assert_close(small_kernel, small_torch, atol=2e-6, rtol=1e-5)
    assert fused.shape == (300, model.latent)


@pytest.mark.parametrize(
    "kwargs",
    [{"activation": "relu"}, {"hidden_layers": 2}, {"hidden_size": 40}, {"layer_norm": True}],
)
def test_configurations_the_kernel_does_not_serve(kwargs: dict) -> None:
    """Other activations, more hidden layers, widths not in steps of 16, LayerNorm: the torch
    path, the same function."""
    model = GNS(**kwargs)
    x, edge_index, edge_attr = _graph(60, 10, seed=4)
    assert not factored.fusable(model, x, edge_attr)
    with torch.no_grad():
        out = model(x, edge_index, edge_attr)
        model.fast = False
        torch.testing.assert_close(out, model(x, edge_index, edge_attr), atol=1e-5, rtol=1e-4)
    assert not factored.fusable(GNS(), x.double(), edge_attr.double())


def test_kernel_with_gradients_or_unsorted_edges_is_not_taken(op) -> None:
    """Training (gradients on) and edges not sorted by receiver take the torch paths."""
    torch.manual_seed(0)
    model = GNS()
    x, edge_index, edge_attr = _graph(80, 10, seed=5)
    perm = torch.randperm(edge_index.shape[1], generator=torch.Generator().manual_seed(0))
    assert edge_plan(edge_index[:, perm], 80, torch.float32).crow is None
    with torch.no_grad():
        sorted_out = model(x, edge_index, edge_attr)
        shuffled = model(x, edge_index[:, perm], edge_attr[perm])
    torch.testing.assert_close(shuffled, sorted_out, atol=2e-6, rtol=1e-5)
    out = model(x, edge_index, edge_attr)
    assert out.requires_grad
    torch.testing.assert_close(out.detach(), sorted_out, atol=2e-6, rtol=1e-5)


def test_kernel_rejects_bad_input(op) -> None:
    """Indices outside the node table, a crow that does not match, other dtypes: clear errors."""
    n, e = 4, 6
    table = torch.zeros(n, 16)
    src, product = torch.zeros(e, 16), torch.zeros(16, 16)
    receivers = torch.tensor([0, 0, 1, 2, 3, 3])
    crow = torch.tensor([0, 2, 3, 4, 6])
    good = torch.tensor([0, 1, 2, 3, 0, 1])
    assert op(table, table, src, product, None, None, good, receivers, crow, None).shape == (n, 16)
    with pytest.raises(RuntimeError, match="sender indices outside"):
        op(table, table, src, product, None, None, good + 3, receivers, crow, None)
    with pytest.raises(RuntimeError, match="crow does not match"):
        op(table, table, src, product, None, None, good, receivers, crow - 1, None)
    with pytest.raises(RuntimeError, match="contiguous CPU tensor"):
        op(table.double(), table, src, product, None, None, good, receivers, crow, None)
    with pytest.raises(RuntimeError, match="width 20"):
        op(
            torch.zeros(n, 20),
            torch.zeros(n, 20),
            src,
            torch.zeros(16, 20),
            None,
            None,
            good,
            receivers,
            crow,
            None,
        )


def test_motion_maps_equal_the_torch_path(op, dm) -> None:
    """The compiled motion maps equal the torch path's exactly: real training videos of the tiny
    data set, random bytes with still parts and changes at the threshold, 1, 3 and 4 channels,
    pools 1 to 16, thresholds from 0 to the largest change, one frame, a non-contiguous video."""
    from tests.conftest import batches
    from vdgns.models.video import motion_maps

    assert kernels.motion_maps() is not None
    real = batches(dm, dm.train_dataloader(), 1)[0]["video"]
    g = torch.Generator().manual_seed(0)
    noisy = torch.randint(0, 256, (2, 6, 32, 48, 3), dtype=torch.uint8, generator=g)
    noisy[:, :, :16] = 7
    noisy[:, 2:4, 16:20] = noisy[:, 1:2, 16:20] + 5  # changes at the threshold (5 of 5.1)
    videos = [real, noisy, noisy[..., :1], torch.cat([noisy, noisy[..., :1]], -1)]
    videos.append(noisy.transpose(2, 3))  # not contiguous
    for video in videos:
        for threshold, pool in ((0.02, 1), (0.02, 4), (0.1, 2), (0.02, 16), (0.0, 2), (0.999, 1)):
            if video.shape[2] % pool or video.shape[3] % pool:
                continue
            fast = motion_maps(video, threshold, pool)
            with kernels.disabled():
                slow = motion_maps(video, threshold, pool)
            assert fast.dtype == slow.dtype == torch.float32
            assert torch.equal(fast, slow), (tuple(video.shape), threshold, pool)
    for bad in (-0.1, 1.0):
        with pytest.raises(ValueError, match=r"threshold must be in \[0, 1\)"):
            motion_maps(real, bad, 4)
    one = motion_maps(noisy[:, :1], 0.02, 4)
    assert torch.equal(one, torch.zeros(2, 1, 8, 12))
    half = motion_maps(real, 0.02, 4, dtype=torch.bfloat16)
    assert half.dtype == torch.bfloat16
    with kernels.disabled():
        assert torch.equal(half, motion_maps(real, 0.02, 4, torch.bfloat16))


_PROBE = """
import torch, warnings
from vdgns.models import GNS, kernels
with warnings.catch_warnings(record=True) as caught:
    warnings.simplefilter("always")
    op = kernels.edge_block()
torch.manual_seed(0)
x, ei = torch.randn(50, 14), torch.stack([torch.arange(200) % 50, torch.arange(200) // 4])
with torch.no_grad():
    out = GNS()(x, ei, torch.randn(200, 3))
print("op", op is not None, "warned", any("kernels are unavailable" in str(w.message) for w in caught),
      "sum", f"{out.sum().item():.6f}")
"""


def _probe(cache: Path, **env) -> subprocess.Popen:
    environ = {**os.environ, "VDGNS_CACHE": str(cache), "PYTHONPATH": str(ROOT)}
    environ.pop("VDGNS_KERNEL", None)
    environ.update(env)
    return subprocess.Popen(
        [sys.executable, "-c", _PROBE],
        env=environ,
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )


def _result(proc: subprocess.Popen) -> str:
    out, err = proc.communicate(timeout=600)
    assert proc.returncode == 0, err[-2000:]
    return out.strip().splitlines()[-1]


def test_build_is_shared_atomic_and_falls_back(op, tmp_path: Path) -> None:
    """Two processes building into an empty cache at once both get the kernel and leave one
    library and no partial file; a third loads it without building; a cache that cannot be
    written, or VDGNS_KERNEL=0, gives the torch path (one warning for the first), the same
    outputs."""
    cache = tmp_path / "cache"
    first = [_probe(cache) for _ in range(2)]
    results = [_result(p) for p in first]
    assert all(r.startswith("op True warned False") for r in results), results
    built = sorted(p.name for p in (cache / "kernels").iterdir())
    assert built == [f"vdgns_kernels_{kernels.kernel_key()}.so"], built
    again = _result(_probe(cache))
    assert again == results[0]
    unwritable = tmp_path / "file"
    unwritable.write_text("not a directory")
    fallback = _result(_probe(unwritable))
    assert fallback.startswith("op False warned True")
    off = _result(_probe(cache, VDGNS_KERNEL="0"))
    assert off.startswith("op False warned False")
    sums = {float(r.split()[-1]) for r in (again, fallback, off)}
    assert max(sums) - min(sums) < 1e-4, sums


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_neighbours_equal_brute_force(op, dim: int, dtype: torch.dtype) -> None:
    """The compiled cell list itself (not the tree it falls back to) gives the dense search's
    edges in its order: graphs of ~130 particles in an unsorted batch (senders ordered by a
    bitmap), one graph of 6000 (by a sort), duplicates, pairs at exactly r, without self-loops."""
    from vdgns.data.neighbors import radius_graph

    search = kernels.radius_graph()
    assert search is not None
    g = torch.Generator().manual_seed(dim)
    r = 0.12
    pos = torch.rand(900, dim, generator=g, dtype=torch.float64).to(dtype)
    pos[10] = pos[11]  # coincident
    pos[20] = pos[21]
    pos[20, 0] += r  # at exactly r in float64 (rounded in float32)
    batch = torch.randint(0, 7, (900,), generator=g)
    for loop in (True, False):
        expected = radius_graph(pos, r, batch, loop=loop, method="brute")
        assert torch.equal(search(pos, r, batch, loop), expected)
    big = torch.rand(6000, dim, generator=g, dtype=torch.float64).to(dtype) * 3
    expected = radius_graph(big, r, None, loop=True, method="brute")
    assert torch.equal(search(big, r, None, True), expected)
    with pytest.raises(RuntimeError, match=r"\(N, 1..3\) float"):
        search(torch.zeros(5, 4), r, None, True)


@pytest.mark.parametrize("dim", [1, 2, 3])
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_compiled_edge_features_equal_the_torch_path(op, dim: int, dtype: torch.dtype) -> None:
    """The compiled edge attributes equal ``(edge_attributes - mean) / std`` of the torch path
    (the distance to a rounding), on a neighbour graph of 3000 particles in 5 graphs and on
    real states through ``build_graph``; bad input is refused naming the argument."""
    from vdgns.data.features import edge_attributes
    from vdgns.data.neighbors import radius_graph

    features = kernels.edge_features()
    assert features is not None
    g = torch.Generator().manual_seed(dim)
    pos = torch.rand(3000, dim, generator=g, dtype=torch.float64).to(dtype)
    edges = radius_graph(pos, 0.12, torch.randint(0, 5, (3000,), generator=g))
    mean = torch.rand(dim + 1, generator=g, dtype=torch.float64).to(dtype)
    std = (0.5 + torch.rand(dim + 1, generator=g, dtype=torch.float64)).to(dtype)
    got = features(pos, edges, mean, std)
    want = (edge_attributes(pos, edges) - mean) / std
    assert got.dtype == dtype and got.shape == (edges.shape[1], dim + 1) and edges.shape[1] > 10000
    tol = 1e-6 if dtype == torch.float32 else 1e-14
    torch.testing.assert_close(got, want, rtol=tol, atol=tol)
    assert torch.equal(got[:, 1:], (edge_attributes(pos, edges)[:, 1:] - mean[1:]) / std[1:])
    with pytest.raises(RuntimeError, match="edge_index must be a contiguous"):
        features(pos, edges.int(), mean, std)
    with pytest.raises(RuntimeError, match="mean and std"):
        features(pos, edges, mean[:1], std)


def test_build_graph_edge_features_equal_the_torch_path(op, dm) -> None:
    """``build_graph`` through the compiled edge attributes and through the torch path."""
    from vdgns.data.dataset import collate
    from vdgns.data.features import build_graph

    ds = dm.dataset("test")
    raw = collate([ds[i * 5] for i in range(8)])
    graphs = {}
    for name, context in (("kernels", contextlib.nullcontext), ("torch", kernels.disabled)):
        with context():
            graphs[name] = build_graph(raw["window"], raw["batch"], dm.stats, raw["target"])
    assert torch.equal(graphs["kernels"].edge_index, graphs["torch"].edge_index)
    torch.testing.assert_close(
        graphs["kernels"].edge_attr, graphs["torch"].edge_attr, rtol=1e-6, atol=1e-6
    )


def test_compiled_w1_curves_equal_the_exact_solvers(op, dm) -> None:
    """The warm-started assignment in C++ gives the W1 of scipy's assignment and POT's simplex at
    every frame: test trajectories of the tiny data set against themselves lagged and jittered
    (a drifting prediction), random sets with coincident points, one particle, 1 and 3
    dimensions, identical sets; a diverged frame is inf and the frames after it stay exact."""
    from vdgns.evaluation import metrics

    solve = kernels.w1_curves()
    assert solve is not None
    rng = np.random.default_rng(0)
    ds = dm.dataset("test")
    pairs = []
    for k in range(min(4, len(ds.material_index))):
        p = ds.read_positions(k, slice(None)).astype(np.float64)
        lag = 3 + k
        pairs.append((p[:-lag], p[lag:] + 0.002 * rng.standard_normal(p[lag:].shape)))
    for n, d in ((1, 2), (2, 2), (60, 1), (60, 3), (200, 2)):
        true = rng.random((5, n, d))
        pairs.append((true, true + 0.05 * rng.standard_normal(true.shape)))
    dup = rng.random((4, 30, 2))
    dup[:, 10:20] = dup[:, :10]  # coincident points: many optimal plans, one value
    pairs.append((dup, dup[:, ::-1].copy()))
    pairs.append((dup, dup.copy()))
    nan = pairs[0][1].copy()
    nan[2, 0, 0] = np.nan
    pairs.append((pairs[0][0], nan))
    curves = metrics.wasserstein_curves(pairs, "compiled")
    for (t, p), got in zip(pairs, curves):
        for f in range(len(t)):
            if not np.isfinite(p[f]).all():
                assert np.isinf(got[f])
                continue
            want = metrics.wasserstein(t[f], p[f], "assignment")
            assert got[f] == pytest.approx(want, rel=1e-12, abs=1e-15)
            if f % 7 == 0 and len(t[f]) > 1:
                assert got[f] == pytest.approx(metrics.wasserstein(t[f], p[f], "emd"), rel=1e-9)
    np.testing.assert_array_equal(curves[-2], 0.0)
    with kernels.disabled():  # "auto" without the kernel: the per-frame solvers
        for got, want in zip(metrics.wasserstein_curves(pairs[:3]), curves[:3]):
            np.testing.assert_allclose(got, want, rtol=1e-12)


def test_compiled_w1_refuses_what_it_cannot_solve(op) -> None:
    """Unequal sizes go to the simplex under "auto" and are refused under "compiled"; the op
    itself names the shapes and types it needs."""
    from vdgns.evaluation import metrics

    rng = np.random.default_rng(1)
    true, pred = rng.random((3, 10, 2)), rng.random((3, 12, 2))
    want = [metrics.wasserstein(a, b, "emd") for a, b in zip(true, pred)]
    np.testing.assert_allclose(metrics.wasserstein_curve(true, pred), want, rtol=1e-12)
    with pytest.raises(ValueError, match="same shape"):
        metrics.wasserstein_curve(true, pred, "compiled")
    solve = kernels.w1_curves()
    with pytest.raises(RuntimeError, match=r"float64 \(T, N, D\)"):
        solve([torch.zeros(3, 10, 2)], [torch.zeros(3, 10, 2)])
    with pytest.raises(RuntimeError, match="2 true and 1 predicted"):
        solve([torch.zeros(3, 10, 2, dtype=torch.float64)] * 2, [torch.zeros(3, 10, 2)])
