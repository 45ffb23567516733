r"""The GNS processor as :meth:`GNS.forward <vdgns.models.gns.GNS.forward>` runs it.

The same function as the edge encoder and the :class:`~vdgns.models.gns.InteractionNetwork`
blocks of :mod:`vdgns.models.gns`, up to rounding (``tests/test_models.py`` compares outputs and
gradients), with fewer products. Two rewrites of the reference layers:

* **Split first layer** (every configuration). The first layer of an edge MLP on
  ``[e_ij, v_j, v_i]`` is ``W_e e_ij + (W_s v + b)_j + (W_r v)_i``: the sender and receiver parts
  (and the bias) are computed once per node instead of once per edge (about 40 edges per node
  here), and the ``(E, 3 latent)`` concatenation is never built. The gathers, the sum at the
  receivers and their backward go through one :class:`~vdgns.models.sparse.EdgePlan` per
  forward pass, shared by every block (CSR products on the CPU, :mod:`vdgns.models.sparse`).
* **Factored edge latents** (:func:`factorable` configurations: the paper's). The edge MLPs end
  in a linear layer, ``e = W h + c``, whose only consumers are linear too: the next block's first
  layer and the sum at the receivers. So ``e`` never has to exist: the first layer becomes
  ``(W_e W) h + (W_e c + b + W_s v)_j + (W_r v)_i`` (a latent x latent product of weights, once
  per step) and the sum at node ``i`` is :math:`W \sum_j h_{ij} + \deg(i)\, c`. That removes one
  ``(E, H) @ (H, latent)`` product in forward and two in backward per block, and the passes over
  its ``(E, latent)`` output.

Without gradients (rollouts, evaluation; ``GNS.in_runs``) a factorable model on a CPU graph above
the CSR threshold runs the edges in runs of :data:`RUN_EDGES` edges (:func:`_process_in_runs`):
every edge op of a block (the gathers, the product, the activation, the sum at the receivers) goes
over one run while it sits in the core's cache, and no ``(E, H)`` tensor but the hidden edge
latents that the next block reads is allocated. Inside :func:`reuse_buffers` (a rollout's steps)
even that one is kept from call to call. The same numbers up to rounding (``tests/test_models.py``,
``tests/test_rollout.py``).

Faster still, where the compiled kernels build (:mod:`vdgns.models.kernels`; ``GNS.kernel``), a
:func:`fusable` model (the paper's) without gradients on the CPU runs each block's edges in one
C++ pass (:func:`_process_fused`), for any graph whose edges are sorted by receiver.
"""

from __future__ import annotations

import contextlib
import contextvars
from collections.abc import Iterator
from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from vdgns.models import kernels
from vdgns.models.sparse import EdgePlan, _use_csr, edge_first_layer, edge_plan, scatter_sum

if TYPE_CHECKING:
    from vdgns.models.gns import GNS, InteractionNetwork

__all__ = [
    "RUN_EDGES",
    "block",
    "factorable",
    "factored_block",
    "fusable",
    "process",
    "reuse_buffers",
]

#: Edges per run of the inference path: the (RUN_EDGES, 48) float32 tensors of a run (~1.5 MB)
#: stay in a core's L2 cache; the measurement is in docs/benchmarks.md, "(c) Rollouts".
RUN_EDGES = 8192

#: The buffer :func:`reuse_buffers` keeps between calls (None outside it).
_KEPT: contextvars.ContextVar[list | None] = contextvars.ContextVar("vdgns_kept", default=None)


@contextlib.contextmanager
def reuse_buffers() -> Iterator[None]:
    """Inside, the inference path keeps its ``(E, H)`` edge buffer from one call to the next.

    A fresh tensor of a rollout's size (~100 MB) is paid for in page faults at every step
    (docs/benchmarks.md, "(c) Rollouts"); the rollout loop (:func:`vdgns.models.rollout.rollout`)
    runs its steps inside this context, and the buffer is freed when it ends.
    """
    token = _KEPT.set([])
    try:
        yield
    finally:
        _KEPT.reset(token)


def _edge_buffer(n_edges: int, width: int, like: Tensor) -> Tensor:
    """An uninitialised ``(n_edges, width)`` tensor, the kept one inside :func:`reuse_buffers`."""
    kept = _KEPT.get()
    if kept is None:
        return like.new_empty(n_edges, width)
    numel = n_edges * width
    if not kept or kept[0].numel() < numel or kept[0].dtype != like.dtype:
        kept[:] = [like.new_empty(int(numel * 1.25))]  # room for the graph to grow a little
    return kept[0][:numel].view(n_edges, width)


def factorable(gns: GNS) -> bool:
    """Whether :func:`process` keeps the edge latents factored: the edge MLPs end in a bare
    linear layer (no LayerNorm, no output activation), every block's edge MLP has a hidden layer,
    and no per-block residual adds the edge latents up."""
    mlps = [gns.edge_encoder, *(b.edge_mlp for b in gns.processor)]
    plain = all(m.layer_norm is None and not m.activate_output for m in mlps)
    hidden = all(len(b.edge_mlp.linears) > 1 for b in gns.processor)
    return plain and hidden and gns.residual != "block"


def fusable(gns: GNS, node: Tensor, edge_attr: Tensor) -> bool:
    """Whether the compiled kernel (:mod:`vdgns.models.kernels`) can run the edges of ``gns``:
    a :func:`factorable` model whose edge MLPs (encoder and blocks) are ``Linear, Tanh, Linear``
    with a hidden width of 16..128 in steps of 16 (the paper's: 48), at least one block, float32
    CPU tensors outside autocast."""
    if not gns.processor or not factorable(gns):
        return False
    if node.device.type != "cpu" or torch.is_autocast_enabled("cpu"):
        return False
    if node.dtype != torch.float32 or edge_attr.dtype != torch.float32:
        return False
    for mlp in [gns.edge_encoder, *(b.edge_mlp for b in gns.processor)]:
        layers = list(mlp.layers)
        if len(layers) != 3 or not isinstance(layers[1], nn.Tanh):
            return False
        width = layers[0].out_features
        if width % 16 or not 16 <= width <= 128:
            return False
    return True


def process(
    gns: GNS, node: Tensor, edge_index: Tensor, edge_attr: Tensor, run_edges: int = RUN_EDGES
) -> Tensor:
    """Node latents ``(N, latent)`` after the edge encoder and the M blocks of ``gns``.

    Args:
        gns: the model (its ``edge_encoder``, ``processor``, ``sparse`` and ``in_runs``).
        node: ``(N, latent)`` encoded nodes.
        edge_index: ``(2, E)`` long, row 0 senders, row 1 receivers.
        edge_attr: ``(E, edge_in)`` edge features.
        run_edges: edges per run of the inference path (:func:`_process_in_runs`).
    """
    plan = edge_plan(edge_index, node.shape[0], node.dtype, gns.sparse)
    if gns.kernel and not torch.is_grad_enabled() and fusable(gns, node, edge_attr):
        op = kernels.edge_block()
        crow = plan.crow if op is not None else None
        if crow is not None:
            return _process_fused(gns, node, edge_attr, plan, crow, op)
    inference = gns.in_runs and not torch.is_grad_enabled()
    if inference and factorable(gns) and _use_csr(plan, node, edge_attr):
        runs = plan.runs(run_edges)
        if runs is not None and len(gns.processor) > 0:
            return _process_in_runs(gns, node, edge_attr, plan, runs)
    if not factorable(gns):
        edge = gns.edge_encoder(edge_attr)
        for layer in gns.processor:
            node, edge = block(layer, node, edge, plan)
        return node
    encoder = gns.edge_encoder
    hidden, last = encoder.layers[:-1](edge_attr), encoder.linears[-1]
    weight, bias = last.weight, last.bias
    for layer in gns.processor:
        node, hidden, weight, bias = factored_block(layer, node, hidden, weight, bias, plan)
    return node


def block(
    layer: InteractionNetwork, x: Tensor, edge_attr: Tensor, plan: EdgePlan
) -> tuple[Tensor, Tensor]:
    """``layer(x, edge_index, edge_attr)`` with the split first layer: ``(N, latent)``,
    ``(E, latent)``."""
    first = layer.edge_mlp.linears[0]
    h = _first_layer(layer, x, edge_attr, first.weight[:, : layer.latent], first.bias, plan)
    edge_new = layer.edge_mlp.layers[1:](h)
    node_new = layer.node_mlp(torch.cat([x, scatter_sum(edge_new, plan)], dim=-1))
    if layer.residual:
        return x + node_new, edge_attr + edge_new
    return node_new, edge_new


def factored_block(
    layer: InteractionNetwork,
    x: Tensor,
    hidden: Tensor,
    weight: Tensor,
    bias: Tensor,
    plan: EdgePlan,
) -> tuple[Tensor, Tensor, Tensor, Tensor]:
    """``layer`` on edge latents kept before their last linear layer, ``e = hidden @ weight.T +
    bias`` (for :func:`factorable` models).

    Args:
        layer: the block.
        x: ``(N, latent)`` node latents.
        hidden: ``(E, H)`` edge latents before the last linear layer of their MLP.
        weight, bias: that layer, ``(latent, H)`` and ``(latent,)``.
        plan: the :class:`~vdgns.models.sparse.EdgePlan` of the graph (its ``degree``: the
            number of incoming edges per node).

    Returns:
        ``(node latents, hidden, weight, bias)`` of the block's output, in the same form.
    """
    first, last = layer.edge_mlp.linears[0], layer.edge_mlp.linears[-1]
    w_e = first.weight[:, : layer.latent]
    h = _first_layer(layer, x, hidden, w_e @ weight, F.linear(bias, w_e, first.bias), plan)
    h = layer.edge_mlp.layers[1:-1](h)
    aggregated = F.linear(scatter_sum(h, plan), last.weight) + plan.degree * last.bias
    return layer.node_mlp(torch.cat([x, aggregated], dim=-1)), h, last.weight, last.bias


def _first_layer(
    layer: InteractionNetwork,
    x: Tensor,
    edge_in: Tensor,
    edge_weight: Tensor,
    bias: Tensor,
    plan: EdgePlan,
) -> Tensor:
    """``edge_in @ edge_weight.T + (W_s x + bias)[senders] + (W_r x)[receivers]``, ``(E, H)``:
    the first layer of ``layer.edge_mlp`` with its sender and receiver parts per node."""
    w, lat = layer.edge_mlp.linears[0].weight, layer.latent
    sender = F.linear(x, w[:, lat : 2 * lat], bias)
    receiver = F.linear(x, w[:, 2 * lat :])
    return edge_first_layer(edge_in, edge_weight, sender, receiver, plan)


def _process_in_runs(
    gns: GNS, node: Tensor, edge_attr: Tensor, plan: EdgePlan, runs: list
) -> Tensor:
    """:func:`process` of a :func:`factorable` model without gradients, run by run of edges.

    Per block and run ``e0 .. e1`` (received by nodes ``n0 .. n1``): the first layer (both
    gathers in one ``embedding_bag``, the edge product added in place), the hidden layers, the
    run's sum at its receivers (its CSR incidence matrix), and the run's hidden latents written
    over the rows the block has just read (one ``(E, H)`` buffer for all blocks). The first block
    computes the edge encoder's hidden layers on its run; the last one keeps nothing.
    """
    encoder, lat = gns.edge_encoder, gns.latent
    weight, bias = encoder.linears[-1].weight, encoder.linears[-1].bias
    hidden: Tensor | None = None  # (E, H) hidden latents of the previous block; None: encoder
    n_nodes, n_edges = node.shape[0], edge_attr.shape[0]
    blocks = list(gns.processor)
    for k, layer in enumerate(blocks):
        first, last = layer.edge_mlp.linears[0], layer.edge_mlp.linears[-1]
        w_e, w = first.weight[:, :lat], first.weight
        product = (w_e @ weight).t()
        sender = F.linear(node, w[:, lat : 2 * lat], F.linear(bias, w_e, first.bias))
        table = torch.cat([sender, F.linear(node, w[:, 2 * lat :])])
        inner = layer.edge_mlp.layers[1:-1]
        width = last.in_features
        if k + 1 == len(blocks):
            store = None  # the last block's hidden latents are not needed
        elif hidden is not None and hidden.shape[1] == width:
            store = hidden  # written over the rows just read
        elif hidden is None:
            store = _edge_buffer(n_edges, width, node)
        else:  # another width: a buffer of its own (the kept one holds ``hidden``)
            store = node.new_empty(n_edges, width)
        summed = node.new_zeros(n_nodes, width)
        for n0, n1, e0, e1, matrix in runs:
            if hidden is None:  # the edge encoder's hidden layers (a Linear first) on the run
                src = _hidden_layers(encoder.layers[:-1], edge_attr[e0:e1], None)
            else:
                src = hidden[e0:e1]
            h = F.embedding_bag(plan.bags[e0:e1], table, mode="sum")
            h = _hidden_layers(
                inner, h.addmm_(src, product), None if store is None else store[e0:e1]
            )
            summed[n0:n1] = matrix @ h
        aggregated = F.linear(summed, last.weight) + plan.degree * last.bias
        node = layer.node_mlp(torch.cat([node, aggregated], dim=-1))
        hidden, weight, bias = store, last.weight, last.bias
    return node


def _process_fused(
    gns: GNS, node: Tensor, edge_attr: Tensor, plan: EdgePlan, crow: Tensor, op
) -> Tensor:
    """:func:`process` of a :func:`fusable` model without gradients, each block's edges in one
    call of the compiled kernel (:func:`vdgns.models.kernels.edge_block`).

    Per block: the sender and receiver projections per node (the folded biases on the sender's),
    the kernel over the edges (the first block computes the edge encoder's hidden layer on the
    fly from the edge attributes), the sum at the receivers through the block's last linear
    layer, the node MLP. The hidden edge latents the next block reads are kept in one ``(E, H)``
    buffer, written over the rows just read; the last block keeps none.
    """
    encoder, lat = gns.edge_encoder, gns.latent
    pre = encoder.linears[0]
    pre_weight, pre_bias = pre.weight.t().contiguous(), pre.bias.contiguous()
    weight, bias = encoder.linears[-1].weight, encoder.linears[-1].bias
    senders, receivers = plan.senders.contiguous(), plan.receivers.contiguous()
    src, store = edge_attr.contiguous(), None
    blocks = list(gns.processor)
    for k, layer in enumerate(blocks):
        first, last = layer.edge_mlp.linears[0], layer.edge_mlp.linears[-1]
        w_e, w = first.weight[:, :lat], first.weight
        product = (w_e @ weight).t().contiguous()
        sender = F.linear(node, w[:, lat : 2 * lat], F.linear(bias, w_e, first.bias))
        receiver = F.linear(node, w[:, 2 * lat :])
        keep = None
        if k + 1 < len(blocks):
            keep = store = (
                store
                if store is not None
                else _edge_buffer(edge_attr.shape[0], last.in_features, node)
            )
        first_block = k == 0
        summed = op(
            sender.contiguous(),
            receiver.contiguous(),
            src,
            product,
            pre_weight if first_block else None,
            pre_bias if first_block else None,
            senders,
            receivers,
            crow,
            keep,
        )
        aggregated = F.linear(summed, last.weight) + plan.degree * last.bias
        node = layer.node_mlp(torch.cat([node, aggregated], dim=-1))
        src, weight, bias = keep, last.weight, last.bias
    return node


def _hidden_layers(layers: nn.Sequential, h: Tensor, out: Tensor | None) -> Tensor:
    """``layers(h)`` on one run of edges, the result written into ``out`` when given.

    A tanh runs in place (the last one straight into ``out``), which saves a pass over the run
    and an allocation per run; other layers run as they are. ``h`` is overwritten when the
    first layer is a tanh (the callers pass their own scratch, or a Linear comes first).
    """
    modules = list(layers)
    for i, module in enumerate(modules):
        dest = out if i == len(modules) - 1 else None
        if isinstance(module, nn.Tanh):
            h = torch.tanh(h, out=h if dest is None else dest)
        else:
            h = module(h)
            h = h if dest is None else dest.copy_(h)
    return h
