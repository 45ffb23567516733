"""The gathers and the scatter-sum of message passing, as CSR products on the CPU.

A message-passing block moves (E, latent) edge tensors between nodes and edges three times: the
first edge layer gathers the sender and receiver projections, and the updated edge latents are
summed at their receivers; backward, each gather becomes a scatter-sum and the sum a gather.
On a CPU torch's ``index_add_``/``scatter_add_`` run single-threaded through an expanded index
and cost ~3x a CSR product (``torch.sparse`` on MKL) over the same numbers; the gathers of the
first layer also cost two passes and an add. :class:`EdgePlan` holds the edge list of one graph
as two (N x E) CSR incidence matrices (edges by receiver, edges by sender), built once per
forward pass (by :func:`vdgns.models.factored.process`) and shared by every block, and the two
autograd functions below use them:

* :func:`edge_first_layer` ``= edge_in @ W.T + P[senders] + Q[receivers]`` in one output
  buffer (``embedding_bag`` sums both gathers, ``addmm`` adds the product in place); backward,
  ``grad_P = S_senders @ grad`` and ``grad_Q = S_receivers @ grad``;
* :func:`scatter_sum` ``= S_receivers @ h`` (the sum of every node's incoming edges); backward,
  a gather.

Both are the same numbers as the plain ops up to rounding (``tests/test_models.py``). On other
devices (CUDA: atomics make ``index_add_`` fast), for graphs under :data:`SPARSE_MIN_EDGES`
edges, under autocast, and on torch builds without MKL's sparse routines (macOS),
:func:`edge_plan` and the functions fall back to ``index_select``/``index_add_``.
"""

from __future__ import annotations

import functools
import warnings

import torch
import torch.nn.functional as F
from torch import Tensor

__all__ = [
    "CSR_LABEL",
    "SPARSE_MIN_EDGES",
    "EdgePlan",
    "csr_products_available",
    "edge_first_layer",
    "edge_plan",
    "scatter_sum",
]


#: Below this many edges the plain ops are faster (the CSR products have fixed costs); the
#: measurement is in docs/benchmarks.md, "Where CSR message passing pays".
SPARSE_MIN_EDGES = 4096


class EdgePlan:
    """One graph's edges, ready for :func:`edge_first_layer` and :func:`scatter_sum`.

    Attributes:
        senders, receivers: ``(E,)`` long, ``edge_index[0]`` and ``edge_index[1]``.
        n_nodes: N.
        sparse: whether the CSR products are used.
        degree: ``(N, 1)`` number of incoming edges of every node, in the latents' dtype.
        by_receiver, by_sender: ``(N, E)`` CSR incidence matrices (row i holds a 1 for every edge
            received, resp. sent, by node i), built on first use (``by_sender`` serves only the
            backward pass, so a rollout never builds it).
    """

    def __init__(self, edge_index: Tensor, n_nodes: int, dtype: torch.dtype, sparse: bool):
        self.senders, self.receivers = edge_index[0], edge_index[1]
        self.n_nodes, self.dtype = n_nodes, dtype
        self.sparse = sparse and edge_index.shape[1] > 0
        count = torch.bincount(self.receivers, minlength=n_nodes)
        self.degree = count.to(dtype)[:, None]
        self._count = count
        self._by_receiver: Tensor | None = None
        self._by_sender: Tensor | None = None
        self._bags: Tensor | None = None
        self._crow: Tensor | bool | None = None

    @property
    def bags(self) -> Tensor:
        """``(E, 2)``: rows ``senders`` and ``N + receivers`` of the (2N, H) table of
        :func:`edge_first_layer` (one bag of two rows per edge), built once for all blocks."""
        if self._bags is None:
            self._bags = torch.stack([self.senders, self.receivers + self.n_nodes], dim=1)
        return self._bags

    @property
    def crow(self) -> Tensor | None:
        """``(N + 1,)`` long: receiver ``i`` gets the edges ``crow[i] .. crow[i + 1] - 1``; None
        when the edges are not sorted by receiver (built once)."""
        if self._crow is None:
            if not bool((self.receivers[1:] >= self.receivers[:-1]).all()):
                self._crow = False
            else:
                crow = self._count.new_zeros(self.n_nodes + 1)
                torch.cumsum(self._count, 0, out=crow[1:])
                self._crow = crow
        return None if self._crow is False else self._crow

    def runs(self, size: int) -> list[tuple[int, int, int, int, Tensor]] | None:
        """The edges in consecutive runs of about ``size``, cut between receivers, for the
        chunked inference path (:func:`vdgns.models.factored.process`).

        Returns ``(n0, n1, e0, e1, matrix)`` per run: nodes ``n0 .. n1 - 1`` receive exactly the
        edges ``e0 .. e1 - 1``, and ``matrix`` is the ``(n1 - n0, e1 - e0)`` CSR incidence
        matrix of that run (its scatter-sum; every run has edges, and nodes without any lie
        inside a run as empty rows); ``None`` when the edges are not sorted by receiver
        (:func:`vdgns.data.neighbors.radius_graph` sorts them) or the CSR products are off.
        """
        if not self.sparse:
            return None
        crow = self.crow
        if crow is None:
            return None
        n_edges = self.receivers.numel()
        marks = torch.arange(size, max(size, n_edges), size, device=crow.device)
        cuts = torch.searchsorted(crow, marks, side="left").tolist()
        nodes = sorted({0, self.n_nodes, *cuts})
        starts = crow[nodes].tolist()
        # int32 indices, as MKL takes them (int64 ones are converted at every product)
        index = torch.int32 if n_edges < 2**31 else torch.long
        crow = crow.to(index)
        column = torch.arange(n_edges, dtype=index, device=crow.device)
        ones = torch.ones(n_edges, dtype=self.dtype, device=crow.device)
        out = []
        with warnings.catch_warnings():  # "Sparse CSR tensor support is in beta state"
            warnings.simplefilter("ignore", UserWarning)
            for n0, n1, e0, e1 in zip(nodes[:-1], nodes[1:], starts[:-1], starts[1:]):
                matrix = torch.sparse_csr_tensor(
                    crow[n0 : n1 + 1] - e0,
                    column[: e1 - e0],
                    ones[: e1 - e0],
                    size=(n1 - n0, e1 - e0),
                    check_invariants=False,
                )
                out.append((n0, n1, e0, e1, matrix))
        return out

    @property
    def by_receiver(self) -> Tensor:
        if self._by_receiver is None:
            self._by_receiver = _incidence(self.receivers, self._count, self.dtype)
        return self._by_receiver

    @property
    def by_sender(self) -> Tensor:
        if self._by_sender is None:
            count = torch.bincount(self.senders, minlength=self.n_nodes)
            self._by_sender = _incidence(self.senders, count, self.dtype)
        return self._by_sender


def _incidence(index: Tensor, count: Tensor, dtype: torch.dtype) -> Tensor:
    """``(N, E)`` CSR matrix with a 1 at (index[e], e); ``count``: the row counts."""
    n_nodes = count.numel()
    crow = torch.zeros(n_nodes + 1, dtype=torch.long, device=index.device)
    torch.cumsum(count, 0, out=crow[1:])
    if bool((index[1:] >= index[:-1]).all()):
        col = torch.arange(index.numel(), device=index.device)
    else:
        col = torch.argsort(index, stable=True)
    ones = torch.ones(index.numel(), dtype=dtype, device=index.device)
    with warnings.catch_warnings():  # "Sparse CSR tensor support is in beta state"
        warnings.simplefilter("ignore", UserWarning)
        return torch.sparse_csr_tensor(
            crow, col, ones, size=(n_nodes, index.numel()), check_invariants=False
        )


@functools.cache
def csr_products_available() -> bool:
    """Whether this torch build multiplies CPU CSR matrices with MKL (Linux and Windows wheels
    do; macOS builds have no MKL sparse routines, and there the plain ops are used)."""
    if not torch.backends.mkl.is_available():
        return False
    try:  # outside any autocast or grad mode of the first caller
        with torch.autocast("cpu", enabled=False), torch.no_grad():
            matrix = _incidence(torch.tensor([0, 1]), torch.tensor([1, 1]), torch.float32)
            return bool(torch.equal(matrix @ torch.ones(2, 1), torch.ones(2, 1)))
    except (RuntimeError, NotImplementedError):
        return False


def edge_plan(
    edge_index: Tensor, n_nodes: int, dtype: torch.dtype, sparse: bool | None = None
) -> EdgePlan:
    """The :class:`EdgePlan` of ``edge_index`` (``(2, E)``: row 0 senders, row 1 receivers).

    ``sparse``: use the CSR products; by default on the CPU for graphs of at least
    :data:`SPARSE_MIN_EDGES` edges.
    """
    if sparse is None:
        sparse = (
            edge_index.device.type == "cpu"
            and edge_index.shape[1] >= SPARSE_MIN_EDGES
            and csr_products_available()
        )
    return EdgePlan(edge_index, n_nodes, dtype, sparse)


CSR_LABEL = "vdgns::csr_mm"


def _csr_mm(matrix: Tensor, dense: Tensor) -> Tensor:
    """``matrix @ dense`` for a CSR ``matrix``; labelled for the profiler (``benchmarks.learner`` counts
    the ops under :data:`CSR_LABEL` as gathers/scatters, not as dense matmuls)."""
    with torch.profiler.record_function(CSR_LABEL):
        return matrix @ dense


class _EdgeFirstLayer(torch.autograd.Function):
    @staticmethod
    def forward(ctx, edge_in: Tensor, weight: Tensor, sender: Tensor, receiver: Tensor, plan):
        table = torch.cat([sender, receiver])  # (2N, H): rows n (senders) and N + n (receivers)
        out = F.embedding_bag(plan.bags, table, mode="sum")
        torch.addmm(out, edge_in, weight.t(), out=out)
        ctx.save_for_backward(edge_in, weight)
        ctx.plan = plan
        return out

    @staticmethod
    def backward(ctx, grad: Tensor):
        edge_in, weight = ctx.saved_tensors
        plan = ctx.plan
        grad = grad.contiguous()
        g_in = grad @ weight if ctx.needs_input_grad[0] else None
        g_w = grad.t() @ edge_in if ctx.needs_input_grad[1] else None
        g_s = _csr_mm(plan.by_sender, grad) if ctx.needs_input_grad[2] else None
        g_r = _csr_mm(plan.by_receiver, grad) if ctx.needs_input_grad[3] else None
        return g_in, g_w, g_s, g_r, None


class _ScatterSum(torch.autograd.Function):
    @staticmethod
    def forward(ctx, h: Tensor, plan):
        ctx.plan = plan
        return _csr_mm(plan.by_receiver, h)

    @staticmethod
    def backward(ctx, grad: Tensor):
        return grad.index_select(0, ctx.plan.receivers), None


def _use_csr(plan: EdgePlan, *tensors: Tensor) -> bool:
    """The CSR products serve float32/float64 tensors of the plan's dtype outside autocast (MKL's
    sparse products have no bfloat16/half kernels; under autocast the plain ops cast as usual)."""
    if not plan.sparse or plan.dtype not in (torch.float32, torch.float64):
        return False
    if torch.is_autocast_enabled(plan.senders.device.type):
        return False
    return all(t.dtype == plan.dtype for t in tensors)


def edge_first_layer(
    edge_in: Tensor, weight: Tensor, sender: Tensor, receiver: Tensor, plan: EdgePlan
) -> Tensor:
    """``edge_in @ weight.T + sender[senders] + receiver[receivers]``, ``(E, H)``.

    ``edge_in`` ``(E, K)``, ``weight`` ``(H, K)``, ``sender`` and ``receiver`` ``(N, H)`` (the
    node projections; a bias goes into ``sender``).
    """
    if _use_csr(plan, edge_in, weight, sender, receiver):
        return _EdgeFirstLayer.apply(edge_in, weight, sender, receiver, plan)
    h = torch.addmm(sender.index_select(0, plan.senders), edge_in, weight.t())
    return h + receiver.index_select(0, plan.receivers)


def scatter_sum(h: Tensor, plan: EdgePlan) -> Tensor:
    """``(N, H)`` sum of the edge rows of ``h`` ``(E, H)`` at their receivers."""
    if _use_csr(plan, h):
        return _ScatterSum.apply(h.contiguous(), plan)
    out = h.new_zeros(plan.n_nodes, h.shape[1])
    return out.index_add_(0, plan.receivers, h)
