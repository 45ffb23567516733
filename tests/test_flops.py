"""The matmul FLOP counts of the benchmarks (benchmarks/flops.py): by hand, and against the
products torch's FLOP counter sees the forward pass run."""

from __future__ import annotations

import pytest
import torch
from torch.utils.flop_counter import FlopCounterMode

from benchmarks.flops import gns_computed_flops, gns_flops, mlp_flops, video_encoder_flops
from vdgns.models import GNS, MLP, VideoEncoder
from vdgns.models.factored import factorable


def _counted(module: torch.nn.Module, *inputs) -> int:
    """FLOPs of the products (mm, addmm, convolutions) one forward pass of ``module`` runs."""
    with torch.no_grad(), FlopCounterMode(display=False) as counter:
        module(*inputs)
    return counter.get_total_flops()


def test_mlp_flops_hand_count() -> None:
    assert mlp_flops(MLP(3, [5, 4], 2), 7) == 2 * 7 * (3 * 5 + 5 * 4 + 4 * 2)
    assert mlp_flops(MLP(3, [], 2, layer_norm=True), 1) == 2 * 3 * 2


def test_gns_flops_hand_count() -> None:
    model = GNS(
        node_in=3, edge_in=2, out_features=2, latent_size=4, hidden_size=5, message_passing_steps=2
    )
    n, e = 6, 10
    node_enc = 2 * n * (3 * 5 + 5 * 4)
    edge_enc = 2 * e * (2 * 5 + 5 * 4)
    node_mlp = 2 * n * (8 * 5 + 5 * 4)
    decoder = 2 * n * (4 * 5 + 5 * 2)
    # The architecture: edge MLP(12; 5; 4) on every edge.
    block = 2 * e * (12 * 5 + 5 * 4) + node_mlp
    assert gns_flops(model, n, e) == node_enc + edge_enc + 2 * block + decoder
    # As computed (factored): the first layer on the edges' 5 hidden values (e rows) and the
    # sender and receiver parts (n rows each), the (5 x 4) @ (4 x 5) and (5 x 4) @ (4,) weight
    # and bias products, the last layer on the n sums; the edge encoder without its last layer.
    assert factorable(model)
    block = 2 * e * 5 * 5 + 2 * 2 * n * 4 * 5 + 2 * 5 * 4 * 5 + 2 * 5 * 4 + 2 * n * 5 * 4
    block += node_mlp
    edge_enc = 2 * e * (2 * 5)
    assert gns_computed_flops(model, n, e) == node_enc + edge_enc + 2 * block + decoder
    # Not factored (per-block residual): split first layer, last layer on the edges.
    model = GNS(
        node_in=3,
        edge_in=2,
        latent_size=4,
        hidden_size=5,
        message_passing_steps=2,
        residual="block",
    )
    assert not factorable(model)
    block = 2 * (e + 2 * n) * (4 * 5) + 2 * e * (5 * 4) + node_mlp
    edge_enc = 2 * e * (2 * 5 + 5 * 4)
    assert gns_computed_flops(model, n, e) == node_enc + edge_enc + 2 * block + decoder
    # Table 2 model, one graph of 150 particles and 45 neighbours each.
    assert 0 < gns_computed_flops(GNS(), 150, 150 * 45) < 0.6 * gns_flops(GNS(), 150, 150 * 45)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"latent_size": 4, "hidden_size": 5},
        {"latent_size": 4, "hidden_size": [6, 5]},
        {"latent_size": 4, "hidden_size": 5, "residual": "block"},
        {"layer_norm": True},
        {"hidden_layers": 0},
        {"message_passing_steps": 0},
    ],
)
def test_gns_computed_flops_are_the_products_forward_runs(kwargs: dict) -> None:
    """``gns_computed_flops`` is what torch counts in ``GNS.forward`` (the plain ops: the CSR
    products of the sum at the receivers are no dense products)."""
    gen = torch.Generator().manual_seed(0)
    n, e = 20, 100
    model = GNS(**kwargs)
    model.sparse = False
    x = torch.randn(n, 14, generator=gen)
    edge_index = torch.randint(0, n, (2, e), generator=gen)
    edge_attr = torch.randn(e, 3, generator=gen)
    assert _counted(model, x, edge_index, edge_attr) == gns_computed_flops(model, n, e)
    model.fast = False  # the reference layers multiply exactly the architecture's count
    assert _counted(model, x, edge_index, edge_attr) == gns_flops(model, n, e)


def test_video_encoder_flops_hand_count() -> None:
    enc = VideoEncoder(
        image_size=2, channels=1, frame_layers=(3, 2), lstm_input=5, lstm_hidden=4, encoding_dim=2
    )
    f = 7
    frame = 2 * f * (4 * 3 + 3 * 2)
    projection = 2 * f * 2 * 5
    lstm = 2 * f * 4 * 4 * (5 + 4)
    head = 2 * 4 * 2
    assert video_encoder_flops(enc, f) == frame + projection + lstm + head


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"inputs": "both", "pool": 2, "conv_channels": (4, 8)},
        {"inputs": "motion", "pool": 4},
        {"lstm_input": None, "frame_layers": (16, 12)},
    ],
)
def test_video_encoder_flops_are_the_products_forward_runs(kwargs: dict) -> None:
    """Convolutions and Linears as torch counts them, plus the LSTM's gate products (which the
    counter does not see)."""
    torch.manual_seed(0)
    enc = VideoEncoder(**kwargs)
    enc._sparse_first_layer = False  # dense products (the sparse first layer is no addmm)
    f = 5
    video = torch.randint(0, 256, (1, f, 64, 64, 3), dtype=torch.uint8)
    lstm = 2 * 4 * enc.lstm.hidden_size * (enc.lstm.input_size + enc.lstm.hidden_size) * f
    assert _counted(enc, video) + lstm == video_encoder_flops(enc, f)
