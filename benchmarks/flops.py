"""Matmul FLOPs of the networks: the floor :mod:`benchmarks.learner` compares measured speed with.

Every count is ``2 * in * out`` per row of every Linear (a multiply-add is 2 FLOPs), plus the
convolutions' and the LSTM's products. Biases, activations, LayerNorm, concatenations, gathers
and the scatter-sum are not counted (``O(out)`` per row against ``O(in * out)``).

Two counts of the GNS: :func:`gns_flops`, the network as paper Table 2 draws it (every edge MLP's
first layer on its ``3 * latent`` inputs), and :func:`gns_computed_flops`, what
:meth:`GNS.forward <vdgns.models.gns.GNS.forward>` multiplies through
:mod:`vdgns.models.factored` (split first layer, factored edge latents: fewer).
"""

from __future__ import annotations

from torch import nn

from vdgns.models.factored import factorable
from vdgns.models.gns import GNS, InteractionNetwork
from vdgns.models.mlp import MLP
from vdgns.models.video import VideoEncoder

__all__ = [
    "first_linear_flops",
    "gns_computed_flops",
    "gns_flops",
    "linear_flops",
    "mlp_flops",
    "video_encoder_flops",
]


def linear_flops(layer: nn.Linear, rows: int) -> int:
    """``2 * in * out * rows``."""
    return 2 * layer.in_features * layer.out_features * rows


def mlp_flops(mlp: MLP, rows: int) -> int:
    """Every Linear of ``mlp`` on ``rows`` rows."""
    return sum(linear_flops(lin, rows) for lin in mlp.linears)


def first_linear_flops(mlp: MLP, rows: int) -> int:
    """The first Linear of ``mlp`` on ``rows`` rows (the layer whose input needs no gradient when
    it is the data)."""
    return linear_flops(mlp.linears[0], rows)


def gns_flops(gns: GNS, n_nodes: int, n_edges: int) -> int:
    """Forward FLOPs of the architecture on a graph of ``n_nodes`` nodes and ``n_edges`` edges:
    node MLPs on ``n_nodes`` rows, edge MLPs on ``n_edges`` rows."""
    total = mlp_flops(gns.node_encoder, n_nodes) + mlp_flops(gns.edge_encoder, n_edges)
    for block in gns.processor:
        total += mlp_flops(block.edge_mlp, n_edges) + mlp_flops(block.node_mlp, n_nodes)
    return total + mlp_flops(gns.decoder, n_nodes)


def gns_computed_flops(gns: GNS, n_nodes: int, n_edges: int) -> int:
    """Forward FLOPs :meth:`GNS.forward <vdgns.models.gns.GNS.forward>` performs, through
    :func:`vdgns.models.factored.process`: the first layer of every block split into an edge part
    and per-node sender/receiver parts; factored (:func:`~vdgns.models.factored.factorable`),
    the edge MLPs' last layers on the ``n_nodes`` sums instead of the edges, and per block the
    products of the first layer's weight and bias with the pending last layer."""
    total = mlp_flops(gns.node_encoder, n_nodes) + mlp_flops(gns.decoder, n_nodes)
    if not factorable(gns):
        total += mlp_flops(gns.edge_encoder, n_edges)
        for block in gns.processor:
            total += _split_first_layer_flops(block, block.latent, n_nodes, n_edges)
            total += sum(linear_flops(lin, n_edges) for lin in block.edge_mlp.linears[1:])
            total += mlp_flops(block.node_mlp, n_nodes)
        return total
    total += sum(linear_flops(lin, n_edges) for lin in gns.edge_encoder.linears[:-1])
    pending = gns.edge_encoder.linears[-1]  # e = W h + c, never applied on the edges
    for block in gns.processor:
        linears, lat = block.edge_mlp.linears, block.latent
        out, width = linears[0].out_features, pending.in_features
        total += 2 * out * lat * (width + 1)  # W_e W and W_e c, once per step
        total += _split_first_layer_flops(block, width, n_nodes, n_edges)
        total += sum(linear_flops(lin, n_edges) for lin in linears[1:-1])
        total += linear_flops(linears[-1], n_nodes) + mlp_flops(block.node_mlp, n_nodes)
        pending = linears[-1]
    return total


def _split_first_layer_flops(
    block: InteractionNetwork, edge_in: int, n_nodes: int, n_edges: int
) -> int:
    """The first layer of ``block``'s edge MLP as :func:`vdgns.models.factored.block` runs it:
    ``edge_in`` inputs per edge, the sender and receiver parts on the nodes."""
    out, lat = block.edge_mlp.linears[0].out_features, block.latent
    return 2 * out * (edge_in * n_edges + 2 * lat * n_nodes)


def video_encoder_flops(encoder: VideoEncoder, n_frames: int) -> int:
    """Forward FLOPs of one video of ``n_frames`` frames (multiply by ``B``): the convolutions
    and every Linear of the frame MLP and the projection on ``n_frames`` rows, per frame the
    LSTM's gate products ``2 * 4 * hidden * (input + hidden)``, the head on one row. The LSTM's
    elementwise gate arithmetic is not counted."""
    height, width, _ = encoder.frame_shape
    h, w = height // encoder.pool, width // encoder.pool
    conv = 0
    for layer in encoder.conv:
        if isinstance(layer, nn.Conv2d):
            (kh, kw), (sh, sw), (ph, pw) = layer.kernel_size, layer.stride, layer.padding
            h, w = (h + 2 * ph - kh) // sh + 1, (w + 2 * pw - kw) // sw + 1
            conv += 2 * layer.in_channels * layer.out_channels * kh * kw * h * w
    total = conv * n_frames + mlp_flops(encoder.frame_encoder, n_frames)
    if isinstance(encoder.projection, nn.Linear):
        total += linear_flops(encoder.projection, n_frames)
    hidden, inputs = encoder.lstm.hidden_size, encoder.lstm.input_size
    total += 2 * 4 * hidden * (inputs + hidden) * n_frames
    return total + linear_flops(encoder.head, 1)
