"""The networks: Table 2 sizes, message passing, residual variants, video encoder, integrator."""

from __future__ import annotations

import pytest
import torch
from torch import nn

from vdgns.models import GNS, MLP, InteractionNetwork, VideoEncoder, factored, semi_implicit_euler
from vdgns.models.sparse import SPARSE_MIN_EDGES, edge_first_layer, edge_plan, scatter_sum


def _sizes(mlp: MLP) -> list[tuple[int, int]]:
    return [(lin.in_features, lin.out_features) for lin in mlp.linears]


def _graph(n: int = 7, node_in: int = 14, edge_in: int = 3, seed: int = 0):
    """A small random directed graph with self-loops, some nodes without incoming edges."""
    gen = torch.Generator().manual_seed(seed)
    senders = torch.randint(0, n, (3 * n,), generator=gen)
    receivers = torch.randint(0, n - 2, (3 * n,), generator=gen)  # last two nodes: no inbox
    edge_index = torch.cat([torch.stack([senders, receivers]), torch.arange(n).repeat(2, 1)], 1)
    x = torch.randn(n, node_in, generator=gen)
    edge_attr = torch.randn(edge_index.shape[1], edge_in, generator=gen)
    return x, edge_index, edge_attr


# --- MLP -----------------------------------------------------------------------------------


def test_mlp_layout_and_activation_placement() -> None:
    mlp = MLP(10, 48, 48)
    assert [type(m) for m in mlp.layers] == [nn.Linear, nn.Tanh, nn.Linear]  # linear output
    assert repr(mlp) == "MLP(10; 48; 48, tanh)"
    deep = MLP(5, 16, 3, n_hidden=3, activation="relu", layer_norm=True)
    assert _sizes(deep) == [(5, 16), (16, 16), (16, 16), (16, 3)]
    assert (
        isinstance(deep.layers[-1], nn.LayerNorm)
        and sum(isinstance(m, nn.ReLU) for m in deep.layers) == 3
    )
    frame = MLP(12, [8, 6], 4, activate_output=True)
    assert _sizes(frame) == [(12, 8), (8, 6), (6, 4)]
    assert isinstance(frame.layers[-1], nn.Tanh)
    assert _sizes(MLP(4, [], 2)) == [(4, 2)]
    for name, cls in [("silu", nn.SiLU), ("gelu", nn.GELU)]:
        assert isinstance(MLP(2, 3, 1, activation=name).layers[1], cls)
    with pytest.raises(ValueError, match="unknown activation"):
        MLP(2, 3, 1, activation="sigmoid")


# --- GNS: architecture ---------------------------------------------------------------------


def test_gns_defaults_are_table_2() -> None:
    model = GNS()
    assert _sizes(model.node_encoder) == [(14, 48), (48, 48)]
    assert _sizes(model.edge_encoder) == [(3, 48), (48, 48)]
    assert len(model.processor) == 3
    for block in model.processor:
        assert isinstance(block, InteractionNetwork) and block.aggr == "add"
        assert _sizes(block.edge_mlp) == [(144, 48), (48, 48)]
        assert _sizes(block.node_mlp) == [(96, 48), (48, 48)]
    assert _sizes(model.decoder) == [(48, 48), (48, 2)]
    tanhs = [m for m in model.modules() if isinstance(m, nn.Tanh)]
    assert len(tanhs) == 2 + 2 * 3 + 1  # one per MLP, after its single hidden layer
    assert not any(isinstance(m, nn.LayerNorm) for m in model.modules())
    assert model.residual == "processor"
    text = repr(model)
    assert "MLP(14; 48; 48, tanh)" in text and "3 x InteractionNetwork" in text
    assert "MLP(144; 48; 48, tanh)" in text and "MLP(48; 48; 2, tanh)" in text
    # The paper's own count (velocities + P only) gives its MLP(10; 48; 48).
    assert _sizes(GNS(node_in=10).node_encoder) == [(10, 48), (48, 48)]


def test_gns_configurable() -> None:
    model = GNS(
        node_in=6,
        edge_in=2,
        out_features=3,
        latent_size=16,
        hidden_size=8,
        hidden_layers=2,
        message_passing_steps=5,
        activation="gelu",
    )
    assert _sizes(model.node_encoder) == [(6, 8), (8, 8), (8, 16)]
    assert len(model.processor) == 5
    assert _sizes(model.processor[0].edge_mlp) == [(48, 8), (8, 8), (8, 16)]
    assert _sizes(model.decoder) == [(16, 8), (8, 8), (8, 3)]
    assert any(isinstance(m, nn.GELU) for m in model.modules())
    x, edge_index, edge_attr = _graph(node_in=6, edge_in=2)
    assert model(x, edge_index, edge_attr).shape == (7, 3)
    with pytest.raises(ValueError, match="residual"):
        GNS(residual="dense")


def test_block_weights_unshared() -> None:
    model = GNS()
    pointers = [p.data_ptr() for block in model.processor for p in block.parameters()]
    assert len(set(pointers)) == len(pointers)
    w = [block.edge_mlp.linears[0].weight for block in model.processor]
    assert not torch.equal(w[0], w[1]) and not torch.equal(w[1], w[2])


def test_layer_norm_when_asked() -> None:
    model = GNS(layer_norm=True)
    for mlp in [model.node_encoder, model.edge_encoder]:
        assert mlp.layer_norm is not None and mlp.layer_norm.normalized_shape == (48,)
    for block in model.processor:
        assert block.edge_mlp.layer_norm is not None and block.node_mlp.layer_norm is not None
    assert model.decoder.layer_norm is None
    assert sum(isinstance(m, nn.LayerNorm) for m in model.modules()) == 2 + 2 * 3
    encoded = model.node_encoder(torch.randn(5, 14))
    assert torch.allclose(encoded.mean(-1), torch.zeros(5), atol=1e-5)


# --- GNS: behaviour ------------------------------------------------------------------------


def _reference_block(block: InteractionNetwork, x, edge_index, edge_attr):
    """Plain-torch interaction network: gather, edge MLP, index_add at receivers, node MLP."""
    senders, receivers = edge_index
    edge_new = block.edge_mlp(torch.cat([edge_attr, x[senders], x[receivers]], dim=1))
    inbox = torch.zeros(x.shape[0], edge_new.shape[1]).index_add_(0, receivers, edge_new)
    node_new = block.node_mlp(torch.cat([x, inbox], dim=1))
    if block.residual:
        return x + node_new, edge_attr + edge_new
    return node_new, edge_new


@pytest.mark.parametrize("residual", [False, True])
def test_message_passing_matches_index_add(residual: bool) -> None:
    torch.manual_seed(0)
    block = InteractionNetwork(latent=4, hidden=5, residual=residual)
    x = torch.randn(4, 4)
    # 0 -> 1, 2 -> 1, 1 -> 0, 3 -> 3: node 2 receives nothing, node 1 two messages.
    edge_index = torch.tensor([[0, 2, 1, 3], [1, 1, 0, 3]])
    edge_attr = torch.randn(4, 4)
    node, edge = block(x, edge_index, edge_attr)
    ref_node, ref_edge = _reference_block(block, x, edge_index, edge_attr)
    torch.testing.assert_close(node, ref_node)
    torch.testing.assert_close(edge, ref_edge)
    for sparse in (True, False):  # the fast path's block, on both message-passing paths
        plan = edge_plan(edge_index, 4, torch.float32, sparse=sparse)
        fast_node, fast_edge = factored.block(block, x, edge_attr, plan)
        torch.testing.assert_close(fast_node, ref_node)
        torch.testing.assert_close(fast_edge, ref_edge)
    # Sum at the receiver, sender first: edge 0's latent is phi_e([e_0, x_0, x_1]).
    torch.testing.assert_close(
        edge[0] - (edge_attr[0] if residual else 0),
        block.edge_mlp(torch.cat([edge_attr[0], x[0], x[1]])),
    )
    # A node without incoming edges sees a zero aggregate.
    no_inbox = block.node_mlp(torch.cat([x[2], torch.zeros(4)]))
    torch.testing.assert_close(node[2] - (x[2] if residual else 0), no_inbox)


def _reference_gns(model: GNS, x, edge_index, edge_attr):
    node, edge = model.node_encoder(x), model.edge_encoder(edge_attr)
    encoded = node
    for block in model.processor:
        node, edge = _reference_block(block, node, edge_index, edge)
    if model.residual == "processor":
        node = node + encoded
    return model.decoder(node)


def _output_and_gradients(model: GNS, x, edge_index, edge_attr):
    """The output and every parameter's gradient of a fixed linear probe of it."""
    model.zero_grad()
    out = model(x, edge_index, edge_attr)
    (out * torch.linspace(-1, 1, out.numel()).reshape(out.shape)).sum().backward()
    return out.detach(), {k: p.grad.clone() for k, p in model.named_parameters()}


def _assert_same_function(run, other) -> None:
    """Two ``_output_and_gradients`` results equal up to float32 rounding. A weight gradient
    sums products over every edge in an order that depends on the CPU and its threads, so its
    tolerance scales with the gradient's largest entry (1e-5 of it: ~80 float32 epsilons)."""
    (out, grads), (other_out, other_grads) = run, other
    torch.testing.assert_close(out, other_out, atol=1e-6, rtol=1e-5)
    for k in grads:
        atol = 1e-6 + 1e-5 * float(other_grads[k].abs().max())
        torch.testing.assert_close(grads[k], other_grads[k], atol=atol, rtol=1e-5, msg=k)


def _assert_fast_path_is_the_reference(model: GNS, graph) -> None:
    """``model`` with ``fast`` (the default) and without: the same outputs and gradients."""
    fast = _output_and_gradients(model, *graph)
    model.fast = False
    _assert_same_function(fast, _output_and_gradients(model, *graph))


def test_residual_variants_differ_and_match_reference() -> None:
    x, edge_index, edge_attr = _graph()
    torch.manual_seed(0)
    state = GNS().state_dict()
    outputs = {}
    for residual in ["processor", "block", "none"]:
        model = GNS(residual=residual)
        model.load_state_dict(state)  # the variants share parameter names and shapes
        out = model(x, edge_index, edge_attr)
        assert out.shape == (7, 2) and torch.isfinite(out).all()
        torch.testing.assert_close(out, _reference_gns(model, x, edge_index, edge_attr))
        model.fast = False  # the reference layers
        torch.testing.assert_close(model(x, edge_index, edge_attr), out)
        outputs[residual] = out
    assert not torch.allclose(outputs["processor"], outputs["block"])
    assert not torch.allclose(outputs["processor"], outputs["none"])
    assert not torch.allclose(outputs["block"], outputs["none"])


@pytest.mark.parametrize("fast", [True, False])
@pytest.mark.parametrize("residual", ["processor", "block", "none"])
@pytest.mark.parametrize("layer_norm", [False, True])
def test_gradient_reaches_every_parameter(residual: str, layer_norm: bool, fast: bool) -> None:
    model = GNS(residual=residual, layer_norm=layer_norm)
    model.fast = fast
    x, edge_index, edge_attr = _graph()
    model(x, edge_index, edge_attr).square().sum().backward()
    for name, p in model.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name


def test_permutation_equivariance() -> None:
    model = GNS(residual="block", layer_norm=True)
    x, edge_index, edge_attr = _graph(n=9, seed=3)
    out = model(x, edge_index, edge_attr)
    perm = torch.randperm(9, generator=torch.Generator().manual_seed(1))
    inverse = torch.argsort(perm)  # new index of old node k is inverse[k]
    edge_perm = torch.randperm(edge_index.shape[1], generator=torch.Generator().manual_seed(2))
    out_perm = model(x[perm], inverse[edge_index][:, edge_perm], edge_attr[edge_perm])
    torch.testing.assert_close(out_perm, out[perm], atol=1e-5, rtol=1e-5)


def test_gns_input_errors() -> None:
    model = GNS()
    x, edge_index, edge_attr = _graph()
    with pytest.raises(ValueError, match="swapped"):
        model(x, edge_attr, edge_index)
    with pytest.raises(ValueError, match="node_in=14"):
        model(x[:, :10], edge_index, edge_attr)
    with pytest.raises(ValueError, match="edge_in=3"):
        model(x, edge_index, edge_attr[:, :2])


def test_reset_parameters_redraws() -> None:
    model = GNS(layer_norm=True)
    with torch.no_grad():
        for p in model.parameters():
            p.fill_(0.5)
    model.reset_parameters()
    for module in model.modules():
        if isinstance(module, nn.Linear):  # PyTorch default: U(-1/sqrt(fan_in), 1/sqrt(fan_in))
            bound = module.in_features**-0.5
            assert module.weight.abs().max() <= bound and module.weight.std() > 0.1 * bound
        elif isinstance(module, nn.LayerNorm):
            assert torch.all(module.weight == 1) and torch.all(module.bias == 0)


@pytest.mark.parametrize(
    "kwargs",
    [{}, {"hidden_layers": 2}, {"hidden_size": [6, 5]}, {"residual": "none"}, {"latent_size": 5}],
)
def test_factored_forward_equals_plain_with_gradients(kwargs: dict) -> None:
    """The factored processor is the same function as the reference layers (``fast = False``,
    themselves equal to plain torch: test_residual_variants_differ_and_match_reference),
    gradients included."""
    torch.manual_seed(1)
    model = GNS(**kwargs)
    assert factored.factorable(model)
    _assert_fast_path_is_the_reference(model, _graph(n=9, seed=4))


@pytest.mark.parametrize(
    "kwargs", [{"layer_norm": True}, {"residual": "block"}, {"hidden_layers": 0}]
)
def test_fast_path_equals_reference_layers_when_not_factorable(kwargs: dict) -> None:
    """Without the factoring the fast path still splits the first layer: the same function as the
    reference layers, gradients included."""
    torch.manual_seed(3)
    model = GNS(**kwargs)
    assert not factored.factorable(model)
    _assert_fast_path_is_the_reference(model, _graph(n=9, seed=6))


def _sorted_graph(n: int = 40, seed: int = 0):
    """A random graph with its edges sorted by receiver, then sender (as radius_graph gives
    them): nodes 0 and n - 1 receive no edge, node n // 2 receives more than a run of 16."""
    gen = torch.Generator().manual_seed(seed)
    receivers = torch.randint(1, n - 1, (6 * n,), generator=gen)
    receivers[:40] = n // 2
    senders = torch.randint(0, n, (6 * n,), generator=gen)
    order = torch.argsort(receivers * n + senders)
    edge_index = torch.stack([senders[order], receivers[order]])
    x = torch.randn(n, 14, generator=gen)
    return x, edge_index, torch.randn(edge_index.shape[1], 3, generator=gen)


@pytest.mark.parametrize(
    "kwargs",
    [
        {},
        {"hidden_layers": 2},
        {"hidden_size": [6, 5]},
        {"residual": "none"},
        {"activation": "relu"},
    ],
)
def test_inference_in_runs_equals_reference(kwargs: dict) -> None:
    """Without gradients the factored path runs the edges in runs cut between receivers: the
    node latents of the reference layers for any run size (one edge, 16, all), with nodes that
    receive nothing and a node with more edges than a run, and with its buffer kept between
    calls of different sizes (reuse_buffers)."""
    torch.manual_seed(5)
    model = GNS(**kwargs)
    model.sparse = True  # the CSR products, which the run path needs, on a small graph
    model.kernel = False  # the compiled kernel would take the paper's configuration
    x, edge_index, edge_attr = _sorted_graph()
    plan = edge_plan(edge_index, len(x), torch.float32, sparse=True)
    runs = plan.runs(16)
    assert len(runs) > 10 and runs[0][0] == 0 and runs[-1][1] == len(x)
    assert [r[2] for r in runs[1:]] == [r[3] for r in runs[:-1]]  # consecutive, every edge once
    assert max(e1 - e0 for _, _, e0, e1, _ in runs) >= 40  # node n // 2 in one run of its own
    with torch.no_grad():
        node = model.node_encoder(x)
        edge = model.edge_encoder(edge_attr)
        reference = node
        for block in model.processor:
            reference, edge = block(reference, edge_index, edge)
        for run_edges in (1, 16, edge_index.shape[1]):
            out = factored.process(model, node, edge_index, edge_attr, run_edges=run_edges)
            torch.testing.assert_close(out, reference, atol=1e-6, rtol=1e-5)
        model.fast = False
        full = model(x, edge_index, edge_attr)
        model.fast = True
        small = _sorted_graph(n=20, seed=1)
        with factored.reuse_buffers():
            for graph, expected in [((x, edge_index, edge_attr), full), (small, None)] * 2:
                out = model(*graph)
                if expected is not None:
                    torch.testing.assert_close(out, expected, atol=1e-6, rtol=1e-5)
            assert factored._KEPT.get()  # the run path ran and kept its buffer
        assert factored._KEPT.get() is None


def test_inference_on_unsorted_edges_takes_the_whole_tensors() -> None:
    """Edges not sorted by receiver have no runs: the forward takes the whole-tensor path, the
    same function."""
    torch.manual_seed(6)
    model = GNS()
    model.sparse = True
    x, edge_index, edge_attr = _sorted_graph(seed=2)
    perm = torch.randperm(edge_index.shape[1], generator=torch.Generator().manual_seed(0))
    edge_index, edge_attr = edge_index[:, perm], edge_attr[perm]
    assert edge_plan(edge_index, len(x), torch.float32, sparse=True).runs(16) is None
    with torch.no_grad():
        out = model(x, edge_index, edge_attr)
        model.fast = False
        torch.testing.assert_close(out, model(x, edge_index, edge_attr), atol=1e-6, rtol=1e-5)


def test_plain_path_when_not_factorable() -> None:
    assert factored.factorable(GNS())
    assert not factored.factorable(GNS(layer_norm=True))
    assert not factored.factorable(GNS(residual="block"))
    assert not factored.factorable(GNS(hidden_layers=0))


# --- Video encoder -------------------------------------------------------------------------


def test_video_encoder_is_table_2() -> None:
    enc = VideoEncoder()
    assert _sizes(enc.frame_encoder) == [(12288, 256), (256, 192), (192, 192)]
    assert sum(isinstance(m, nn.Tanh) for m in enc.frame_encoder.layers) == 3  # after each
    assert (enc.projection.in_features, enc.projection.out_features) == (192, 32)
    assert (enc.lstm.input_size, enc.lstm.hidden_size, enc.lstm.num_layers) == (32, 32, 1)
    assert (enc.head.in_features, enc.head.out_features) == (32, 4)
    assert "MLP(12288; 256; 192; 192" in repr(enc)


@pytest.fixture(scope="module")
def small_encoder() -> VideoEncoder:
    torch.manual_seed(0)
    return VideoEncoder(image_size=8, frame_layers=(16, 12), lstm_input=6, lstm_hidden=5)


def test_video_encoder_output_range_and_dependence(small_encoder: VideoEncoder) -> None:
    gen = torch.Generator().manual_seed(0)
    videos = torch.rand(3, 10, 8, 8, 3, generator=gen)
    p = small_encoder(videos)
    assert p.shape == (3, 4)
    assert torch.all(p.abs() < 1)
    assert not torch.allclose(p[0], p[1], atol=1e-6)  # different videos, different P
    # The full-size encoder on a real-size video.
    full = VideoEncoder()(torch.rand(2, 4, 64, 64, 3, generator=gen))
    assert full.shape == (2, 4) and torch.all(full.abs() < 1)
    assert not torch.allclose(full[0], full[1], atol=1e-7)


def test_video_encoder_lengths_equal_truncated_videos(small_encoder: VideoEncoder) -> None:
    gen = torch.Generator().manual_seed(1)
    videos = torch.rand(3, 9, 8, 8, 3, generator=gen)
    lengths = torch.tensor([9, 4, 1])
    p = small_encoder(videos, lengths)
    for b, length in enumerate(lengths.tolist()):
        alone = small_encoder(videos[b : b + 1, :length])
        torch.testing.assert_close(p[b : b + 1], alone, atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(small_encoder(videos, [9, 9, 9]), small_encoder(videos))
    assert not torch.allclose(p[1], small_encoder(videos)[1])
    with pytest.raises(ValueError, match="lengths"):
        small_encoder(videos, torch.tensor([0, 3, 3]))
    with pytest.raises(ValueError, match="lengths"):
        small_encoder(videos, torch.tensor([10, 3, 3]))


def test_video_encoder_uint8_equals_float(small_encoder: VideoEncoder) -> None:
    gen = torch.Generator().manual_seed(2)
    raw = torch.randint(0, 256, (2, 5, 8, 8, 3), generator=gen, dtype=torch.uint8)
    torch.testing.assert_close(small_encoder(raw), small_encoder(raw.float() / 255.0))


def test_video_encoder_shape_errors(small_encoder: VideoEncoder) -> None:
    with pytest.raises(ValueError, match=r"\(B, F, 8, 8, 3\).*got \(5, 8, 8, 3\).*video\[None\]"):
        small_encoder(torch.rand(5, 8, 8, 3))
    with pytest.raises(ValueError, match=r"got \(2, 5, 3, 8, 8\).*channels must come last"):
        small_encoder(torch.rand(2, 5, 3, 8, 8))
    with pytest.raises(ValueError, match=r"\(B, F, 64, 64, 3\).*got \(1, 2, 32, 32, 3\)"):
        VideoEncoder()(torch.rand(1, 2, 32, 32, 3))
    with pytest.raises(ValueError, match="no frames"):
        small_encoder(torch.rand(2, 0, 8, 8, 3))


def test_video_encoder_gradients_and_reset(small_encoder: VideoEncoder) -> None:
    enc = VideoEncoder(image_size=8, frame_layers=(16, 12), lstm_input=6, lstm_hidden=5)
    enc(torch.rand(2, 4, 8, 8, 3)).sum().backward()
    for name, p in enc.named_parameters():
        assert p.grad is not None and p.grad.abs().sum() > 0, name
    before = enc.head.weight.detach().clone()
    enc.reset_parameters()
    assert not torch.equal(before, enc.head.weight)
    direct = VideoEncoder(image_size=8, frame_layers=(16, 12), lstm_input=None, lstm_hidden=5)
    assert direct.lstm.input_size == 12 and direct(torch.rand(1, 3, 8, 8, 3)).shape == (1, 4)


# --- Integrator ----------------------------------------------------------------------------


def test_semi_implicit_euler_reproduces_trajectory() -> None:
    gen = torch.Generator().manual_seed(0)
    x = torch.cumsum(torch.randn(6, 20, 2, generator=gen, dtype=torch.float64) * 0.01, 0)
    for t in range(1, 5):
        velocity = x[t] - x[t - 1]
        acceleration = x[t + 1] - 2 * x[t] + x[t - 1]
        next_x, next_v = semi_implicit_euler(x[t], velocity, acceleration)
        torch.testing.assert_close(next_x, x[t + 1], atol=1e-14, rtol=0)
        torch.testing.assert_close(next_v, x[t + 1] - x[t], atol=1e-14, rtol=0)
    # Constant acceleration from rest: v' = a, x' = x + a (dt = 1 frame).
    next_x, next_v = semi_implicit_euler(torch.zeros(1, 2), torch.zeros(1, 2), torch.ones(1, 2))
    assert next_x.tolist() == [[1.0, 1.0]] and next_v.tolist() == [[1.0, 1.0]]


def test_video_pixel_offset_is_folded_into_the_first_bias() -> None:
    """``pixel_offset`` = the frame MLP on ``pixels / 255 - offset``, uint8 or float input."""
    torch.manual_seed(0)
    video = torch.randint(0, 256, (2, 3, 8, 8, 3), dtype=torch.uint8)
    plain = VideoEncoder(image_size=8, frame_layers=(6, 5), lstm_input=4, lstm_hidden=3)
    shifted = VideoEncoder(
        image_size=8, frame_layers=(6, 5), lstm_input=4, lstm_hidden=3, pixel_offset=0.5
    )
    shifted.load_state_dict(plain.state_dict())  # same parameters, no new ones
    x = video.float() / 255
    torch.testing.assert_close(shifted(video), plain(x - 0.5), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(shifted(x), plain(x - 0.5), atol=1e-6, rtol=1e-5)
    torch.testing.assert_close(plain(video), plain(x), atol=1e-6, rtol=1e-5)
    assert not torch.allclose(shifted(video), plain(video))


# --- Message passing through CSR products (vdgns.models.sparse) ------------------------------


@pytest.mark.parametrize("seed", [0, 1])
def test_csr_first_layer_and_scatter_equal_plain_ops(seed: int) -> None:
    """Unsorted senders and receivers, self-loops, nodes without edges: the CSR products give
    the plain gather/index_add numbers, gradients included (float64)."""
    x, edge_index, _ = _graph(n=9, seed=seed)
    gen = torch.Generator().manual_seed(seed)
    n, e = x.shape[0], edge_index.shape[1]
    edge_in = torch.randn(e, 5, generator=gen, dtype=torch.float64)
    weight = torch.randn(6, 5, generator=gen, dtype=torch.float64)
    sender = torch.randn(n, 6, generator=gen, dtype=torch.float64)
    receiver = torch.randn(n, 6, generator=gen, dtype=torch.float64)
    h = torch.randn(e, 6, generator=gen, dtype=torch.float64)
    for fn, args in ((edge_first_layer, (edge_in, weight, sender, receiver)), (scatter_sum, (h,))):
        results = []
        for sparse in (True, False):
            leaves = [t.clone().requires_grad_() for t in args]
            plan = edge_plan(edge_index, n, torch.float64, sparse=sparse)
            assert plan.sparse == sparse
            out = fn(*leaves, plan)
            probe = torch.linspace(-1, 1, out.numel(), dtype=out.dtype).reshape(out.shape)
            (out * probe).sum().backward()
            results.append((out.detach(), [t.grad for t in leaves]))
        (out_s, grads_s), (out_p, grads_p) = results
        torch.testing.assert_close(out_s, out_p)
        for gs, gp in zip(grads_s, grads_p):
            torch.testing.assert_close(gs, gp)
    senders, receivers = edge_index
    reference = edge_in @ weight.T + sender[senders] + receiver[receivers]
    plan = edge_plan(edge_index, n, torch.float64)
    torch.testing.assert_close(edge_first_layer(edge_in, weight, sender, receiver, plan), reference)
    inbox = torch.zeros(n, 6, dtype=torch.float64).index_add_(0, receivers, h)
    torch.testing.assert_close(scatter_sum(h, plan), inbox)
    torch.testing.assert_close(plan.degree[:, 0], torch.bincount(receivers, minlength=n).double())


def test_csr_plan_without_edges() -> None:
    plan = edge_plan(torch.zeros(2, 0, dtype=torch.long), 3, torch.float32)
    assert scatter_sum(torch.zeros(0, 4), plan).shape == (3, 4)
    out = edge_first_layer(
        torch.zeros(0, 2), torch.zeros(4, 2), torch.ones(3, 4), torch.ones(3, 4), plan
    )
    assert out.shape == (0, 4)


@pytest.mark.parametrize("kwargs", [{}, {"layer_norm": True}, {"residual": "block"}])
def test_gns_sparse_equals_plain_with_gradients(kwargs: dict) -> None:
    """The whole GNS gives the same outputs and gradients on both message-passing paths."""
    x, edge_index, edge_attr = _graph(n=9, seed=5)
    torch.manual_seed(2)
    model = GNS(**kwargs)
    runs = []
    for sparse in (True, False):
        model.sparse = sparse
        runs.append(_output_and_gradients(model, x, edge_index, edge_attr))
    _assert_same_function(*runs)


def test_gns_under_bfloat16_autocast_on_a_large_graph() -> None:
    """MKL's sparse products have no bfloat16 kernels: under autocast (Lightning's
    ``precision="bf16-mixed"`` on a CPU) a graph above the CSR threshold takes the plain ops."""
    gen = torch.Generator().manual_seed(0)
    n = 600
    receivers = torch.arange(n).repeat_interleave(8)
    senders = torch.randint(0, n, (receivers.numel(),), generator=gen)
    edge_index = torch.stack([senders, receivers])
    assert edge_index.shape[1] >= SPARSE_MIN_EDGES
    x = torch.randn(n, 14, generator=gen)
    edge_attr = torch.randn(edge_index.shape[1], 3, generator=gen)
    torch.manual_seed(0)
    model = GNS()
    with torch.autocast("cpu", dtype=torch.bfloat16):
        out = model(x, edge_index, edge_attr)
    out.float().square().sum().backward()
    assert out.dtype == torch.bfloat16 and torch.isfinite(out.float()).all()
    reference = model(x, edge_index, edge_attr)  # float32, through the CSR products
    torch.testing.assert_close(out.float(), reference, atol=0.05, rtol=0.05)


def test_csr_plan_only_where_it_pays(monkeypatch) -> None:
    """Default plans: CSR on the CPU from SPARSE_MIN_EDGES edges, where torch has MKL's sparse
    products (probed once); plain ops below the threshold or without them."""
    from vdgns.models import sparse

    assert sparse.csr_products_available()  # the Linux CPU wheel this project pins
    small = torch.zeros(2, SPARSE_MIN_EDGES - 1, dtype=torch.long)
    large = torch.zeros(2, SPARSE_MIN_EDGES, dtype=torch.long)
    assert not edge_plan(small, 1, torch.float32).sparse
    assert edge_plan(large, 1, torch.float32).sparse
    monkeypatch.setattr(sparse, "csr_products_available", lambda: False)
    assert not edge_plan(large, 1, torch.float32).sparse


def _two_looks() -> tuple[torch.Tensor, torch.Tensor]:
    """One falling blob rendered twice by the generator's renderer: red on grey, green on blue."""
    import numpy as np

    from data_gen.render import render_video

    t = np.arange(12)[:, None, None]
    grid = np.stack(np.meshgrid(np.linspace(0.4, 0.6, 6), np.linspace(0.0, 0.2, 6)), -1)
    pos = grid.reshape(1, -1, 2) + np.array([0.0, 0.5]) - 0.04 * t * np.array([0.0, 1.0])
    pos = np.clip(pos, 0.05, 0.95)
    looks = [((1.0, 0.0, 0.0), 120), ((0.0, 1.0, 0.0), 20)]
    videos = []
    for colour, grey in looks:
        bg = np.full((64, 64, 3), grey, np.uint8)
        bg[..., 2] = 200 if grey == 20 else grey
        videos.append(render_video(pos, np.array(colour), 1.0, bg, stride=1))
    return tuple(torch.from_numpy(v)[None] for v in videos)


def test_motion_inputs_drop_the_appearance() -> None:
    """With ``inputs: motion`` a video's P depends on where the material moves, not on its
    colour or background; the Table 2 encoder on the frames sees the difference."""
    torch.manual_seed(0)
    red, green = _two_looks()
    motion = VideoEncoder(inputs="motion", pool=4, frame_layers=(16,), lstm_input=8, lstm_hidden=8)
    assert torch.equal(motion(red), motion(green))
    frames = VideoEncoder(frame_layers=(16,), lstm_input=8, lstm_hidden=8, pixel_offset=0.5)
    assert not torch.allclose(frames(red), frames(green), atol=1e-4)
    still = red[:, :1].expand(1, 12, 64, 64, 3)  # nothing moves: a motion map of zeros
    assert torch.equal(motion._frame_features(still, torch.float32), torch.zeros(12, 1, 16, 16))


def test_motion_maps_equal_the_reference(dm) -> None:
    """:func:`motion_maps` gives the maps of ``|x_t - x_{t-1}|.amax(channels) > threshold``
    exactly: on real training videos of the tiny data set (appearance re-rendered), a random
    video with still parts, as uint8 and as float, pooled or not; a single frame has no motion."""
    from tests.conftest import batches
    from vdgns.models.video import motion_maps

    def reference(video: torch.Tensor, threshold: float, pool: int) -> torch.Tensor:
        x = video.to(torch.int16) if video.dtype == torch.uint8 else video
        limit = threshold * 255.0 if video.dtype == torch.uint8 else threshold
        change = (x[:, 1:] - x[:, :-1]).abs().amax(-1) > limit
        maps = torch.cat([torch.zeros_like(change[:, :1]), change], dim=1).float()
        return nn.functional.avg_pool2d(maps.flatten(0, 1)[:, None], pool).view(
            *maps.shape[:2], 64 // pool, 64 // pool
        )

    real = batches(dm, dm.train_dataloader(), 1)[0]["video"]
    g = torch.Generator().manual_seed(0)
    noisy = torch.randint(0, 256, (2, 6, 64, 64, 3), dtype=torch.uint8, generator=g)
    noisy[:, :, :32] = 7  # a still half
    noisy[:, 2:4, 32:40] = noisy[:, 1:2, 32:40] + 5  # changes at the threshold (5 of 5.1)
    for video in (real, noisy, real.float() / 255.0):
        for threshold, pool in ((0.02, 1), (0.02, 4), (0.1, 2), (0.02, 16)):
            maps = motion_maps(video, threshold, pool)
            assert maps.dtype == torch.float32 and maps.shape == (
                *video.shape[:2],
                64 // pool,
                64 // pool,
            )
            assert torch.equal(maps, reference(video, threshold, pool))
    assert torch.equal(motion_maps(noisy[:, :1], 0.02, 4), torch.zeros(2, 1, 16, 16))
    assert 0 < motion_maps(real, 0.02).mean() < 0.2  # the real videos move, a little


@pytest.mark.parametrize(
    "kwargs",
    [
        {"inputs": "differences"},
        {"inputs": "both", "pool": 2},
        {"inputs": "motion", "pool": 4},
        {"inputs": "both", "conv_channels": (4, 8)},
    ],
)
def test_video_encoder_input_options(kwargs: dict) -> None:
    torch.manual_seed(0)
    enc = VideoEncoder(frame_layers=(16,), lstm_input=8, lstm_hidden=8, **kwargs)
    video = torch.randint(0, 256, (2, 5, 64, 64, 3), dtype=torch.uint8)
    p = enc(video)
    assert p.shape == (2, 4) and torch.allclose(p, enc(video.float() / 255), atol=1e-5)
    p.sum().backward()
    assert all(q.grad is not None and q.grad.abs().sum() > 0 for q in enc.parameters())


def test_video_encoder_frames_fast_path_equals_the_plain_layers() -> None:
    """The folded first layer (1/255 and the offset in the product) is the plain MLP on x/255 - o."""
    torch.manual_seed(0)
    enc = VideoEncoder(frame_layers=(16, 8), lstm_input=8, lstm_hidden=8, pixel_offset=0.5)
    video = torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8)
    plain = enc.frame_encoder(enc._flat_features(video, torch.float32))
    hidden = plain.reshape(2, 3, -1)
    expected = torch.tanh(enc.head(enc.lstm(enc.projection(hidden))[0][:, -1]))
    assert torch.allclose(enc(video), expected, atol=1e-5)


def test_video_encoder_option_errors() -> None:
    with pytest.raises(ValueError, match="inputs='optical_flow'"):
        VideoEncoder(inputs="optical_flow")
    with pytest.raises(ValueError, match="pool=5 must be a positive divisor"):
        VideoEncoder(pool=5)
