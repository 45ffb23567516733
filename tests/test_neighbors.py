"""Neighbour search: every back end equals the dense brute force, edge for edge and in order."""

from __future__ import annotations

import pytest
import torch

from vdgns.data.neighbors import METHODS, radius_graph

FAST = ["compiled", "kdtree", "cells", "auto"]


def _edge_set(edge_index: torch.Tensor) -> set[tuple[int, int]]:
    return set(map(tuple, edge_index.t().tolist()))


def _reference(pos: torch.Tensor, r: float, batch: torch.Tensor | None, loop: bool) -> set:
    """Plain Python double loop in float64: the definition, independent of the module."""
    n = pos.shape[0]
    p = pos.double()
    out = set()
    for i in range(n):
        for j in range(n):
            if (i == j and not loop) or (batch is not None and batch[i] != batch[j]):
                continue
            if float((p[i] - p[j]).norm()) < r:
                out.add((j, i))
    return out


def _batch(sizes: list[int]) -> torch.Tensor:
    return torch.cat([torch.full((s,), b, dtype=torch.long) for b, s in enumerate(sizes)])


LAYOUTS = {
    "single": [60],
    "several": [40, 7, 25, 1],
    "empty_graph_inside": [30, 0, 20, 0],
    "empty_graph_first": [0, 35],
}


def _assert_same(edge_index: torch.Tensor, expected: torch.Tensor) -> None:
    assert edge_index.dtype == torch.long and edge_index.shape[0] == 2
    assert torch.equal(edge_index, expected)


@pytest.mark.parametrize("method", FAST)
@pytest.mark.parametrize("layout", list(LAYOUTS))
@pytest.mark.parametrize("loop", [True, False])
@pytest.mark.parametrize("dim", [2, 3])
def test_methods_equal_brute_force(method: str, layout: str, loop: bool, dim: int) -> None:
    sizes = LAYOUTS[layout]
    gen = torch.Generator().manual_seed(10 * list(LAYOUTS).index(layout) + dim)
    pos = torch.rand(sum(sizes), dim, generator=gen)
    batch = _batch(sizes) if len(sizes) > 1 else None
    r = 0.3 if dim == 3 else 0.2
    expected = radius_graph(pos, r, batch, loop=loop, method="brute")
    # The dense back end itself against the plain definition (sorted by receiver, then sender).
    assert _edge_set(expected) == _reference(pos, r, batch, loop)
    key = expected[1] * pos.shape[0] + expected[0]
    assert torch.all(key[1:] > key[:-1])
    _assert_same(radius_graph(pos, r, batch, loop=loop, method=method), expected)


@pytest.mark.parametrize("method", METHODS)
def test_unsorted_batch_and_larger_cloud(method: str) -> None:
    gen = torch.Generator().manual_seed(1)
    pos = torch.rand(500, 2, generator=gen)
    batch = torch.randint(0, 5, (500,), generator=gen)  # graphs interleaved, not contiguous
    expected = radius_graph(pos, 0.12, batch, method="brute")
    _assert_same(radius_graph(pos, 0.12, batch, method=method), expected)
    assert torch.all(batch[expected[0]] == batch[expected[1]])


@pytest.mark.parametrize("method", METHODS)
@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_strict_radius_and_duplicates(method: str, dtype: torch.dtype) -> None:
    r = 0.125  # dyadic, so that the distance r is exactly representable
    pos = torch.tensor(
        [
            [0.5, 0.5],
            [0.5 + r, 0.5],  # exactly at distance r from 0: no edge
            [0.5, 0.5],  # duplicate of 0: distance 0 < r, an edge
            [0.5, 0.5 - r],  # exactly r from 0 and 2: no edge
            [0.5 + r, 0.5 - r],  # r from 1 and 3, r sqrt(2) from 0: no edge
            [0.9, 0.9],  # isolated
        ],
        dtype=dtype,
    )
    edges = _edge_set(radius_graph(pos, r, loop=False, method=method))
    assert edges == {(0, 2), (2, 0)}
    edges = _edge_set(radius_graph(pos, r, loop=True, method=method))
    assert edges == {(0, 2), (2, 0)} | {(i, i) for i in range(6)}
    # Just beyond r, the pairs at distance exactly r become edges.
    edges = _edge_set(radius_graph(pos, r * 1.001, loop=False, method=method))
    assert {(0, 1), (1, 0), (0, 3), (3, 0), (1, 4), (3, 4)} <= edges


@pytest.mark.parametrize("method", FAST)
def test_near_boundary_pairs_agree(method: str) -> None:
    """Many pairs within rounding of r: all back ends share the exact test and agree."""
    gen = torch.Generator().manual_seed(2)
    r = 0.1
    centre = torch.rand(200, 2, generator=gen)
    angle = torch.rand(200, generator=gen) * 6.283
    dist = r * (1 + (torch.rand(200, generator=gen) - 0.5) * 1e-6)
    other = centre + dist[:, None] * torch.stack([angle.cos(), angle.sin()], dim=1)
    pos = torch.cat([centre, other])
    batch = torch.arange(400) % 200  # each centre with its partner, 200 graphs of 2
    expected = radius_graph(pos, r, batch, method="brute")
    _assert_same(radius_graph(pos, r, batch, method=method), expected)
    n_pairs = (expected.shape[1] - 400) // 2
    assert 0 < n_pairs < 200  # the test really straddles the boundary


def test_cells_chunking_gives_same_edges() -> None:
    from vdgns.data.neighbors import _cells

    gen = torch.Generator().manual_seed(3)
    pos = torch.rand(300, 2, generator=gen)
    batch = _batch([100, 150, 50])
    expected = radius_graph(pos, 0.15, batch, method="brute")
    _assert_same(_cells(pos, 0.15, batch, True, max_candidates=97), expected)


@pytest.mark.parametrize("method", METHODS)
def test_edge_cases(method: str) -> None:
    empty = radius_graph(torch.zeros(0, 2), 0.1, method=method)
    assert empty.shape == (2, 0) and empty.dtype == torch.long
    one = radius_graph(torch.zeros(1, 3), 0.1, method=method)
    assert one.tolist() == [[0], [0]]
    assert radius_graph(torch.zeros(1, 3), 0.1, loop=False, method=method).shape == (2, 0)
    # 1-D and far-apart clusters (many empty cells in between).
    pos = torch.tensor([[0.0], [0.05], [1000.0], [1000.05]])
    assert _edge_set(radius_graph(pos, 0.1, loop=False, method=method)) == {
        (0, 1),
        (1, 0),
        (2, 3),
        (3, 2),
    }


def test_bad_inputs() -> None:
    pos = torch.rand(5, 2)
    with pytest.raises(ValueError, match="method"):
        radius_graph(pos, 0.1, method="octree")
    with pytest.raises(ValueError, match=r"\(N, D\)"):
        radius_graph(torch.rand(5), 0.1)
    with pytest.raises(ValueError, match="r must be > 0"):
        radius_graph(pos, 0.0)
    with pytest.raises(ValueError, match="batch must have shape"):
        radius_graph(pos, 0.1, torch.zeros(4, dtype=torch.long))
    with pytest.raises(ValueError, match="integer"):
        radius_graph(pos, 0.1, torch.zeros(5))
    with pytest.raises(ValueError, match="float"):
        radius_graph(torch.zeros(5, 2, dtype=torch.long), 0.1)


@pytest.mark.skipif(not torch.cuda.is_available(), reason="needs CUDA")
@pytest.mark.parametrize("method", METHODS)
def test_cuda_matches_cpu(method: str) -> None:
    gen = torch.Generator().manual_seed(4)
    pos = torch.rand(1200, 2, generator=gen)
    batch = _batch([150] * 8)
    expected = radius_graph(pos, 0.12, batch, method="brute")
    out = radius_graph(pos.cuda(), 0.12, batch.cuda(), method=method)
    assert out.device.type == "cuda"
    _assert_same(out.cpu(), expected)
