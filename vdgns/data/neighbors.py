"""Fixed-radius neighbour search: the edges of the particle graph.

The GNS connects every pair of particles of the same graph closer than the connectivity radius
``R`` (the paper: ``R = 0.12``, 12 % of the box width, self-loops included). PyG's own
:func:`torch_geometric.nn.radius_graph` needs ``torch-cluster``; this module needs only torch and
scipy and offers four interchangeable back ends that return *identical* edge sets in an
identical order:

* ``"compiled"``: a cell list in C++ (:mod:`vdgns.models.kernels`, built once per machine), CPU,
  up to three dimensions; where it cannot be built, the tree below;
* ``"kdtree"``: :class:`scipy.spatial.cKDTree` on the CPU, one tree for the whole batch (each
  graph shifted far apart along the first axis so that no two graphs can meet);
* ``"cells"``: a cell list in pure, vectorised torch (sorting + :func:`torch.searchsorted`), so
  it runs on the GPU; memory is bounded by expanding candidate pairs in chunks;
* ``"brute"``: a dense ``(N, N)`` distance matrix, for tests and tiny graphs.

The trees and the cell lists only collect *candidate* pairs (a superset of the answer, found with a
slightly enlarged radius); every back end then decides with the same exact test,
:func:`_distance` ``< r``, so pairs within rounding of ``r`` are decided alike by all three.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

__all__ = ["METHODS", "radius_graph"]

METHODS = ("auto", "compiled", "kdtree", "cells", "brute")

# Relative slack of the candidate search (tree radius, cell size). Candidates are filtered by the
# exact test afterwards, so the slack only adds a few candidates and never an edge.
_SLACK = 1e-5
# Most candidate pairs the cell list expands at once (a few int64 tensors of that length).
_MAX_CANDIDATES = 1 << 23


@torch.no_grad()
def radius_graph(
    pos: Tensor,
    r: float,
    batch: Tensor | None = None,
    loop: bool = True,
    method: str = "auto",
) -> Tensor:
    r"""All ordered pairs of particles of the same graph closer than ``r``.

    An edge :math:`j \to i` (sender :math:`j`, receiver :math:`i`) exists when
    :math:`\mathrm{batch}_i = \mathrm{batch}_j` and :math:`\lVert x_i - x_j \rVert_2 < r`
    (strictly: a pair at distance exactly ``r`` is not an edge), :math:`i = j` included only
    when ``loop`` is true. Coincident particles (distance 0) are neighbours. The distance is
    computed in ``pos.dtype`` as ``sqrt(sum_d (x_i[d] - x_j[d])^2)``, summed over ``d`` in
    order, and compared with ``r`` cast to ``pos.dtype``; all methods give the same bits.

    Args:
        pos: ``(N, D)`` float particle positions, any ``D >= 1``.
        r: connectivity radius, ``> 0``.
        batch: ``(N,)`` integer graph index of every particle (any order; gaps, i.e. empty
            graphs, allowed); ``None`` means a single graph.
        loop: include the self-loops ``i -> i``.
        method: ``"compiled"`` (C++ cell list, CPU, ``D <= 3``; ``"kdtree"`` where it cannot
            be built), ``"kdtree"`` (scipy, CPU; a CUDA input makes a round trip to the host),
            ``"cells"`` (torch cell list, any device), ``"brute"`` (dense, ``O(N^2)`` memory)
            or ``"auto"``: ``"compiled"`` for CPU tensors of ``D <= 3``, ``"kdtree"`` for other
            CPU tensors, ``"cells"`` otherwise.

    Returns:
        ``(2, E)`` long ``edge_index`` on ``pos.device``: row 0 the senders, row 1 the
        receivers (PyG's ``flow="source_to_target"``: messages go from ``edge_index[0]`` to
        ``edge_index[1]``), sorted by receiver, then sender. Every edge appears in both
        directions.

    Example:
        >>> pos = torch.tensor([[0.0, 0.0], [0.1, 0.0], [0.5, 0.0]])
        >>> radius_graph(pos, 0.12, loop=False)
        tensor([[1, 0],
                [0, 1]])
    """
    batch = _check_inputs(pos, r, batch, method)
    if method == "auto":
        method = "compiled" if pos.device.type == "cpu" else "cells"
    if pos.shape[0] == 0:
        return torch.empty(2, 0, dtype=torch.long, device=pos.device)
    if method == "compiled":
        edges = _compiled(pos, r, batch, loop)
        if edges is not None:
            return edges
        method = "kdtree"
    if method == "brute":
        return _brute(pos, r, batch, loop)
    if method == "kdtree":
        return _kdtree(pos, r, batch, loop)
    return _cells(pos, r, batch, loop)


def _check_inputs(pos: Tensor, r: float, batch: Tensor | None, method: str) -> Tensor | None:
    """Validate the arguments of :func:`radius_graph`; return ``batch`` as long on pos's device."""
    if method not in METHODS:
        raise ValueError(f"radius_graph: method must be one of {METHODS}, got {method!r}")
    if not isinstance(pos, Tensor) or pos.dim() != 2 or pos.shape[1] < 1:
        shape = tuple(pos.shape) if isinstance(pos, Tensor) else type(pos).__name__
        raise ValueError(f"radius_graph: pos must be an (N, D) tensor with D >= 1, got {shape}")
    if not pos.is_floating_point():
        raise ValueError(f"radius_graph: pos must be a float tensor, got {pos.dtype}")
    if not r > 0:
        raise ValueError(f"radius_graph: r must be > 0, got {r}")
    if batch is None:
        return None
    if batch.shape != (pos.shape[0],):
        raise ValueError(
            f"radius_graph: batch must have shape ({pos.shape[0]},), one graph index per row of "
            f"pos, got {tuple(batch.shape)}"
        )
    if batch.dtype.is_floating_point or batch.dtype.is_complex or batch.dtype == torch.bool:
        raise ValueError(f"radius_graph: batch must be an integer tensor, got {batch.dtype}")
    batch = batch.to(device=pos.device, dtype=torch.long)
    if batch.numel() and int(batch.min()) < 0:
        raise ValueError("radius_graph: batch indices must be >= 0")
    return batch


def _distance(pos: Tensor, receivers: Tensor, senders: Tensor) -> Tensor:
    """``|pos[receivers] - pos[senders]|``, coordinate by coordinate, summed in a fixed order.

    The one exact test of every back end (``_distance(...) < r``). Index tensors may broadcast
    (the dense back end passes ``(N, 1)`` and ``(1, N)``).
    """
    sq = None
    for d in range(pos.shape[1]):
        col = pos[:, d]
        term = (col[receivers] - col[senders]).square()
        sq = term if sq is None else sq + term
    return sq.sqrt()


def _keep(
    pos: Tensor, r: float, loop: bool, receivers: Tensor, senders: Tensor
) -> tuple[Tensor, Tensor]:
    """Apply the exact test to candidate pairs: distance ``< r`` and, unless loop, ``i != j``."""
    keep = _distance(pos, receivers, senders) < r
    if not loop:
        keep &= receivers != senders
    return receivers[keep], senders[keep]


def _from_keys(keys: Tensor, n: int) -> tuple[Tensor, Tensor]:
    """Decode sorted pair keys ``receiver * n + sender`` into ``(receivers, senders)``."""
    receivers = torch.div(keys, n, rounding_mode="floor")
    return receivers, keys - receivers * n


def _brute(pos: Tensor, r: float, batch: Tensor | None, loop: bool) -> Tensor:
    """Dense reference: the ``(N, N)`` matrix of distances, indexed ``[receiver, sender]``."""
    idx = torch.arange(pos.shape[0], device=pos.device)
    mask = _distance(pos, idx[:, None], idx[None, :]) < r
    if batch is not None:
        mask &= batch[:, None] == batch[None, :]
    if not loop:
        mask.fill_diagonal_(False)
    receivers, senders = mask.nonzero(as_tuple=True)  # row-major: sorted by receiver, sender
    return torch.stack([senders, receivers])


def _compiled(pos: Tensor, r: float, batch: Tensor | None, loop: bool) -> Tensor | None:
    """Edges from the C++ cell list of :mod:`vdgns.models.kernels` (cells of side
    ``r (1 + slack)``, the exact test of :func:`_distance`, each receiver's senders in order);
    None where it does not serve (not on the CPU, ``D > 3``, a dtype other than float32/64, or
    the kernels unavailable)."""
    from vdgns.models import kernels

    if (
        pos.device.type != "cpu"
        or pos.shape[1] > 3
        or pos.dtype not in (torch.float32, torch.float64)
    ):
        return None
    op = kernels.radius_graph()
    if op is None:
        return None
    return op(
        pos.detach().contiguous(), float(r), None if batch is None else batch.contiguous(), loop
    )


def _kdtree(pos: Tensor, r: float, batch: Tensor | None, loop: bool) -> Tensor:
    """Edges from one :class:`scipy.spatial.cKDTree` ``query_pairs`` call for the whole batch.

    Graph ``b`` is shifted by ``b * (extent + 2 r)`` along the first axis, so particles of
    different graphs are more than ``2 r`` apart. The unordered pairs ``i < j`` that pass the
    exact test are turned into keys ``i * n + j`` and ``j * n + i`` (plus ``i * (n + 1)`` for
    the loops); sorting the keys (numpy's sort of integers is fast) orders the edges by receiver,
    then sender.
    """
    from scipy.spatial import cKDTree

    n = pos.shape[0]
    x = pos.detach().to("cpu", torch.float64).numpy()
    if batch is not None:
        x = x.copy()
        extent = float(x[:, 0].max() - x[:, 0].min())
        x[:, 0] += batch.cpu().numpy() * (extent + 2.0 * r)
    pairs = torch.from_numpy(cKDTree(x).query_pairs(r * (1.0 + _SLACK), output_type="ndarray"))
    # The exact test on the unordered pairs only: the distance is symmetric to the bit.
    pairs = pairs[_distance(pos.cpu(), pairs[:, 0], pairs[:, 1]) < r].numpy()
    first, second = pairs[:, 0], pairs[:, 1]
    parts = [first * n + second, second * n + first]
    if loop:  # a particle is always at distance 0 < r of itself
        parts.append(np.arange(n, dtype=np.int64) * (n + 1))
    keys = np.concatenate(parts)
    if n * n < 2**31:
        keys = keys.astype(np.int32)  # sorts about twice as fast as int64
    keys = torch.from_numpy(np.sort(keys)).to(device=pos.device, dtype=torch.long)
    receivers, senders = _from_keys(keys, n)
    return torch.stack([senders, receivers])


def _cells(
    pos: Tensor,
    r: float,
    batch: Tensor | None,
    loop: bool,
    max_candidates: int = _MAX_CANDIDATES,
) -> Tensor:
    """Edges from a cell list in vectorised torch (runs on any device).

    Particles are hashed to cubic cells of side ``r (1 + slack)`` (so that two neighbours lie in
    the same or adjacent cells despite rounding); the cell key is the row-major index of
    ``(graph, cell_0 + 1, ..., cell_{D-1} + 1)`` in a grid padded by one cell on each side, so
    that a neighbouring cell never wraps into another row or graph. No per-cell array is built:
    the particles are sorted by key and, for each of the ``3^D`` cell offsets,
    :func:`torch.searchsorted` gives every particle the range of sorted particles in that
    neighbouring cell. The ranges are expanded into candidate pairs in chunks of about
    ``max_candidates`` pairs, each filtered by the exact test at once, so the peak memory is one
    chunk plus the answer. The Python loops run over the ``3^D`` offsets and the chunks, never
    over particles.
    """
    n, dim = pos.shape
    device = pos.device
    x = pos.detach().to(torch.float64)
    coords = torch.floor((x - x.min(dim=0).values) / (r * (1.0 + _SLACK))).long() + 1
    sizes = (coords.max(dim=0).values + 2).tolist()  # padded grid: coordinates 0 .. max + 1
    strides = [1] * dim
    for d in range(dim - 2, -1, -1):
        strides[d] = strides[d + 1] * sizes[d + 1]
    n_cells = strides[0] * sizes[0]
    n_graphs = 1 if batch is None else int(batch.max()) + 1
    if n_cells * n_graphs >= 2**62 or n * n >= 2**62:
        raise ValueError(
            f"radius_graph(method='cells'): {n_cells} cells of side {r} per graph overflow the "
            "int64 cell key (the particles span too many cells); use method='kdtree'"
        )
    stride_t = torch.tensor(strides, dtype=torch.long, device=device)
    key = (coords * stride_t).sum(dim=1)
    if batch is not None:
        key = key + batch * n_cells
    sorted_key, order = torch.sort(key)

    # Linear offsets of the 3^D neighbouring cells (the padding keeps them inside the graph).
    steps = torch.tensor([-1, 0, 1], dtype=torch.long, device=device)
    grid = torch.cartesian_prod(*[steps] * dim).reshape(-1, dim)
    offsets = (grid * stride_t).sum(dim=1).tolist()

    particles = torch.arange(n, device=device)
    pair_keys = []
    for offset in offsets:
        target = key + offset
        start = torch.searchsorted(sorted_key, target, side="left")
        count = torch.searchsorted(sorted_key, target, side="right") - start
        cum = torch.cumsum(count, dim=0)
        total = int(cum[-1])
        if total == 0:
            continue
        bounds = []  # receiver chunks [lo, hi) of about max_candidates pairs each
        if total > max_candidates:
            marks = torch.arange(max_candidates, total, max_candidates, device=device)
            bounds = torch.searchsorted(cum, marks, side="right").tolist()
        lo = 0
        for hi in [*bounds, n]:
            if hi <= lo:
                continue
            c = count[lo:hi]
            receivers = torch.repeat_interleave(particles[lo:hi], c)
            # Rank of every pair inside its receiver's range: 0, 1, ..., count - 1.
            first = (torch.cumsum(c, dim=0) - c)[receivers - lo]
            rank = torch.arange(receivers.numel(), device=device) - first
            senders = order[start[receivers] + rank]
            receivers, senders = _keep(pos, r, loop, receivers, senders)
            pair_keys.append(receivers * n + senders)
            lo = hi
    if not pair_keys:
        return torch.empty(2, 0, dtype=torch.long, device=device)
    receivers, senders = _from_keys(torch.sort(torch.cat(pair_keys)).values, n)
    return torch.stack([senders, receivers])
