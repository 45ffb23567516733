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
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import torch
import torch.nn.functional as F
from torch import Tensor

from vdgns.models.sparse import EdgePlan, edge_first_layer, edge_plan, scatter_sum

if TYPE_CHECKING:
    from vdgns.models.gns import GNS, InteractionNetwork

__all__ = ["block", "factorable", "factored_block", "process"]


def factorable(gns: GNS) -> bool:
    """Whether :func:`process` keeps the edge latents factored: the edge MLPs end in a bare
    linear layer (no LayerNorm, no output activation), every block's edge MLP has a hidden layer,
    and no per-block residual adds the edge latents up."""
    mlps = [gns.edge_encoder, *(b.edge_mlp for b in gns.processor)]
    plain = all(m.layer_norm is None and not m.activate_output for m in mlps)
    hidden = all(len(b.edge_mlp.linears) > 1 for b in gns.processor)
    return plain and hidden and gns.residual != "block"


def process(gns: GNS, node: Tensor, edge_index: Tensor, edge_attr: Tensor) -> Tensor:
    """Node latents ``(N, latent)`` after the edge encoder and the M blocks of ``gns``.

    Args:
        gns: the model (its ``edge_encoder``, ``processor`` and ``sparse``).
        node: ``(N, latent)`` encoded nodes.
        edge_index: ``(2, E)`` long, row 0 senders, row 1 receivers.
        edge_attr: ``(E, edge_in)`` edge features.
    """
    plan = edge_plan(edge_index, node.shape[0], node.dtype, gns.sparse)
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
