"""The Graph Network-based Simulator: encode, process (M message-passing blocks), decode.

Battaglia et al. 2018 ("Relational inductive biases, deep learning, and graph networks"),
Sanchez-Gonzalez et al. 2020 ("Learning to Simulate Complex Physics with Graph Networks"), with
the sizes of the VDGNS paper, Appendix B, Table 2. The network maps the
(normalised) node and edge features of one state to per-particle (normalised) accelerations;
:func:`semi_implicit_euler` turns the de-normalised acceleration into the next state.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torch_geometric.nn import MessagePassing

from vdgns.models.mlp import MLP
from vdgns.models.sparse import EdgePlan, edge_first_layer, edge_plan, scatter_sum

__all__ = ["GNS", "RESIDUALS", "InteractionNetwork", "semi_implicit_euler"]

RESIDUALS = ("processor", "block", "none")


class InteractionNetwork(MessagePassing):
    r"""One message-passing block of the processor (an interaction network).

    For every edge :math:`j \to i` (``edge_index[0] = j`` sender, ``edge_index[1] = i``
    receiver) and every node :math:`i`:

    .. math::
        e'_{ij} &= \phi_e([\,e_{ij},\ v_j,\ v_i\,]) \\
        v'_i &= \phi_v([\,v_i,\ \textstyle\sum_{j \to i} e'_{ij}\,])

    i.e. the edge latents are updated first (edge MLP on ``[edge, sender, receiver]``,
    ``3 * latent`` = 144 inputs in Table 2; the table's comment says "two edge embeddings and a
    node embedding", a slip: it is one edge and two node embeddings) and the updated edge latents
    are summed at their receiver (``aggr="add"``) for the node MLP on ``[node, sum]``
    (``2 * latent`` = 96 inputs). With ``residual=True`` (DeepMind) the block returns
    :math:`v + v'` and :math:`e + e'` instead.

    Args:
        latent: size of node and edge latents (48).
        hidden: hidden layer size of both MLPs (48), or a list of sizes.
        n_hidden: number of hidden layers when ``hidden`` is an int (1).
        activation: activation name (``"tanh"``).
        layer_norm: LayerNorm on the output of both MLPs.
        residual: add the input latents to the outputs.

    Shapes:
        ``x`` ``(N, latent)``, ``edge_index`` ``(2, E)`` long, ``edge_attr`` ``(E, latent)``
        ``->`` ``(N, latent)``, ``(E, latent)``.
    """

    def __init__(
        self,
        latent: int = 48,
        hidden: int | list[int] = 48,
        n_hidden: int = 1,
        activation: str = "tanh",
        layer_norm: bool = False,
        residual: bool = False,
    ) -> None:
        super().__init__(aggr="add", flow="source_to_target")
        self.latent = latent
        self.residual = residual
        self.edge_mlp = MLP(3 * latent, hidden, latent, n_hidden, activation, layer_norm)
        self.node_mlp = MLP(2 * latent, hidden, latent, n_hidden, activation, layer_norm)

    def reset_parameters(self) -> None:
        """Re-draw the weights of both MLPs."""
        super().reset_parameters()
        self.edge_mlp.reset_parameters()
        self.node_mlp.reset_parameters()

    def forward(
        self, x: Tensor, edge_index: Tensor, edge_attr: Tensor, plan: EdgePlan | None = None
    ) -> tuple[Tensor, Tensor]:
        """Updated ``(node latents (N, latent), edge latents (E, latent))``.

        ``plan``: :func:`~vdgns.models.sparse.edge_plan` of ``edge_index`` (built here if not
        given; :class:`GNS` builds it once for all its blocks).
        """
        if plan is None:
            plan = edge_plan(edge_index, x.shape[0], x.dtype)
        edge_new = self.edge_update(x, edge_attr, plan)
        aggregated = self._aggregate(edge_index, edge_new, plan)
        node_new = self.node_mlp(torch.cat([x, aggregated], dim=-1))
        if self.residual:
            return x + node_new, edge_attr + edge_new
        return node_new, edge_new

    def edge_update(self, x: Tensor, edge_attr: Tensor, plan: EdgePlan) -> Tensor:
        """:math:`\\phi_e([e_{ij}, v_j, v_i])` (``j`` sender, ``i`` receiver).

        The first layer of :math:`\\phi_e` is applied as ``W_e e_ij + (W_s v + b)_j + (W_r v)_i``:
        the same numbers as the layer on the concatenation, but the sender and receiver parts (and
        the bias) are computed once per node instead of once per edge (about 40 edges per node
        here), and the (E, 3 latent) concatenation is never built; the gathers and their
        backward are :func:`~vdgns.models.sparse.edge_first_layer`.
        """
        first = self.edge_mlp.linears[0]
        h = self._first_layer(x, edge_attr, first.weight[:, : self.latent], first.bias, plan)
        return self.edge_mlp.layers[1:](h)

    def _first_layer(
        self, x: Tensor, edge_in: Tensor, edge_weight: Tensor, bias: Tensor, plan: EdgePlan
    ) -> Tensor:
        """``edge_in @ edge_weight.T + (W_s x + bias)[senders] + (W_r x)[receivers]``, (E, H)."""
        w, lat = self.edge_mlp.linears[0].weight, self.latent
        sender = F.linear(x, w[:, lat : 2 * lat], bias)
        receiver = F.linear(x, w[:, 2 * lat :])
        return edge_first_layer(edge_in, edge_weight, sender, receiver, plan)

    def _aggregate(self, edge_index: Tensor, h: Tensor, plan: EdgePlan) -> Tensor:
        """Sum of the edge rows ``h`` at their receivers, ``(N, H)``: PyG's ``propagate``
        (``aggr="add"``) with the sum done by :func:`~vdgns.models.sparse.scatter_sum`."""
        n = plan.n_nodes
        return self.propagate(edge_index, message_in=h, plan=plan, size=(n, n))

    def aggregate(self, inputs: Tensor, index: Tensor, plan: EdgePlan, dim_size=None) -> Tensor:
        """The sum at the receivers (``index`` = ``plan.receivers``)."""
        return scatter_sum(inputs, plan)

    def forward_factored(
        self,
        x: Tensor,
        edge_index: Tensor,
        hidden: Tensor,
        weight: Tensor,
        bias: Tensor,
        plan: EdgePlan,
    ) -> tuple[Tensor, Tensor, Tensor, Tensor]:
        r"""The same block with the edge latents kept *before* their last linear layer.

        The edge MLPs (encoder and blocks) end in a linear layer, ``e = W h + c``, whose only
        consumers are linear too: the next block's first layer and the sum at the receivers. So
        ``e`` never has to exist: the first layer becomes ``(W_e W) h + (W_e c + b + W_s v)_j +
        (W_r v)_i`` (a 48x48 product of weights, once per step) and the sum at node ``i`` is
        :math:`W \sum_j h_{ij} + \deg(i)\, c`. That removes one (E x 48) @ (48 x 48) product in
        forward and two in backward per block, and the passes over its (E, 48) output. Same
        numbers as :meth:`forward` up to rounding (``GNS`` uses it when nothing sits after the
        edge MLPs' last layer: no LayerNorm, no per-block residual).

        Args:
            x: ``(N, latent)`` node latents.
            edge_index: ``(2, E)``.
            hidden: ``(E, H)`` edge latents before the last linear layer of their MLP.
            weight, bias: that layer, ``(latent, H)`` and ``(latent,)``.
            plan: :func:`~vdgns.models.sparse.edge_plan` of ``edge_index`` (its ``degree``:
                the number of incoming edges per node).

        Returns:
            ``(node latents, hidden, weight, bias)`` of the block's output, in the same form.
        """
        first, last = self.edge_mlp.linears[0], self.edge_mlp.linears[-1]
        w_e = first.weight[:, : self.latent]
        h = self._first_layer(x, hidden, w_e @ weight, F.linear(bias, w_e, first.bias), plan)
        h = self.edge_mlp.layers[1:-1](h)
        summed = self._aggregate(edge_index, h, plan)
        aggregated = F.linear(summed, last.weight) + plan.degree * last.bias
        return self.node_mlp(torch.cat([x, aggregated], dim=-1)), h, last.weight, last.bias

    def message(self, message_in: Tensor) -> Tensor:
        """The message of an edge is its updated latent (summed at the receiver)."""
        return message_in

    def flops(self, n_nodes: int, n_edges: int) -> int:
        """Matmul FLOPs of the block's layers: ``2 * in * out`` per row of every Linear."""
        return self.edge_mlp.flops(n_edges) + self.node_mlp.flops(n_nodes)

    def computed_flops(self, n_nodes: int, n_edges: int, factored: bool) -> int:
        """Matmul FLOPs as :meth:`forward` (``factored=False``) or :meth:`forward_factored`
        computes them: the first layer split into an edge part and per-node sender/receiver
        parts; factored, also without the last layer on the edges (it runs on the ``n_nodes``
        sums instead) plus the ``latent^3`` weight product."""
        lins = self.edge_mlp.linears
        first, lat = lins[0], self.latent
        total = 2 * first.out_features * lat * (n_edges + 2 * n_nodes)
        middle = sum(2 * lin.in_features * lin.out_features for lin in lins[1:-1])
        last = 2 * lins[-1].in_features * lins[-1].out_features
        total += middle * n_edges + self.node_mlp.flops(n_nodes)
        if factored:
            return total + last * n_nodes + 2 * first.out_features * lat * lat
        return total + last * n_edges

    def __repr__(self) -> str:
        res = ", residual" if self.residual else ""
        return f"{self.__class__.__name__}(edge={self.edge_mlp!r}, node={self.node_mlp!r}{res})"


class GNS(nn.Module):
    r"""Encode-Process-Decode graph network predicting per-particle accelerations.

    .. math::
        v^0 = \varepsilon_v(x), \quad e^0 = \varepsilon_e(\mathrm{edge\_attr}), \quad
        (v^{m}, e^{m}) = \mathrm{IN}_m(v^{m-1}, e^{m-1}) \ (m = 1..M), \quad
        \hat a = \delta(v^M \,[+\, v^0])

    with :math:`M` :class:`InteractionNetwork` blocks with *unshared* weights. Defaults are
    paper Table 2: node encoder MLP(14; 48; 48), edge encoder MLP(3; 48; 48), M = 3 blocks with
    edge MLP(144; 48; 48) and node MLP(96; 48; 48), decoder MLP(48; 48; 2), one hidden layer,
    tanh, linear outputs. The table counts 10 node inputs (3 past 2-D velocities + P = 4); the
    authors also fed the 4 wall distances, hence ``node_in = 14``.

    Residual connections (``residual``):

    * ``"processor"`` (authors' code): one skip around the whole processor,
      :math:`\hat a = \delta(v^0 + v^M)`, node latents only (the decoder reads nodes only);
    * ``"block"`` (DeepMind): every block adds its input, :math:`v^m = v^{m-1} + \Delta v`,
      :math:`e^m = e^{m-1} + \Delta e`;
    * ``"none"``: :math:`\hat a = \delta(v^M)`.

    Args:
        node_in: node feature size (14: 3 velocities x 2, 4 wall distances, P = 4).
        edge_in: edge feature size (3: ``[|d|, d_x, d_y]``).
        out_features: output size (2: the acceleration).
        latent_size: node and edge latent size (48).
        hidden_size: hidden layer size of every MLP (48), or a list of sizes.
        hidden_layers: number of hidden layers when ``hidden_size`` is an int (1).
        message_passing_steps: :math:`M` (3).
        activation: ``"tanh"`` (paper), ``"relu"``, ``"silu"`` or ``"gelu"``.
        layer_norm: LayerNorm on the outputs of the encoder and processor MLPs (DeepMind; the
            authors used none). The decoder never has one.
        residual: ``"processor"``, ``"block"`` or ``"none"``, see above.

    Shapes:
        ``x`` ``(N, node_in)``, ``edge_index`` ``(2, E)`` long (row 0 senders, row 1
        receivers), ``edge_attr`` ``(E, edge_in)`` ``->`` ``(N, out_features)``.
    """

    def __init__(
        self,
        node_in: int = 14,
        edge_in: int = 3,
        out_features: int = 2,
        latent_size: int = 48,
        hidden_size: int | list[int] = 48,
        hidden_layers: int = 1,
        message_passing_steps: int = 3,
        activation: str = "tanh",
        layer_norm: bool = False,
        residual: str = "processor",
    ) -> None:
        super().__init__()
        if residual not in RESIDUALS:
            raise ValueError(f"residual must be one of {RESIDUALS}, got {residual!r}")
        if message_passing_steps < 0:
            raise ValueError(f"message_passing_steps must be >= 0, got {message_passing_steps}")
        self.node_in = node_in
        self.edge_in = edge_in
        self.out_features = out_features
        latent = self.latent = latent_size
        self.residual = residual
        #: message passing through CSR products: True, False, or None (on the CPU for graphs of
        #: at least vdgns.models.sparse.SPARSE_MIN_EDGES edges; the same numbers either way)
        self.sparse: bool | None = None
        mlp = dict(hidden=hidden_size, n_hidden=hidden_layers, activation=activation)
        self.node_encoder = MLP(node_in, out_features=latent, layer_norm=layer_norm, **mlp)
        self.edge_encoder = MLP(edge_in, out_features=latent, layer_norm=layer_norm, **mlp)
        self.processor = nn.ModuleList(
            InteractionNetwork(latent, layer_norm=layer_norm, residual=residual == "block", **mlp)
            for _ in range(message_passing_steps)
        )
        self.decoder = MLP(latent, out_features=out_features, layer_norm=False, **mlp)

    def reset_parameters(self) -> None:
        """Re-draw every weight."""
        self.node_encoder.reset_parameters()
        self.edge_encoder.reset_parameters()
        for block in self.processor:
            block.reset_parameters()
        self.decoder.reset_parameters()

    def forward(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor) -> Tensor:
        """Per-particle output ``(N, out_features)`` (normalised accelerations).

        Args:
            x: ``(N, node_in)`` node features.
            edge_index: ``(2, E)`` long, row 0 senders, row 1 receivers.
            edge_attr: ``(E, edge_in)`` edge features.

        In the paper's configuration (and any without LayerNorm or per-block residuals) the edge
        latents stay factored through the processor (:attr:`factored`,
        :meth:`InteractionNetwork.forward_factored`): the same function, ~1.5x faster to train.
        """
        self._check_inputs(x, edge_index, edge_attr)
        node = encoded = self.node_encoder(x)
        plan = edge_plan(edge_index, x.shape[0], x.dtype, self.sparse)
        if self.factored:
            enc = self.edge_encoder
            hidden, last = enc.layers[:-1](edge_attr), enc.linears[-1]
            weight, bias = last.weight, last.bias
            for block in self.processor:
                node, hidden, weight, bias = block.forward_factored(
                    node, edge_index, hidden, weight, bias, plan
                )
        else:
            edge = self.edge_encoder(edge_attr)
            for block in self.processor:
                node, edge = block(node, edge_index, edge, plan)
        if self.residual == "processor":
            node = node + encoded
        return self.decoder(node)

    @property
    def factored(self) -> bool:
        """Whether :meth:`forward` keeps the edge latents factored (see
        :meth:`InteractionNetwork.forward_factored`): the edge MLPs end in a bare linear layer
        (no LayerNorm), every block's edge MLP has a hidden layer, and no per-block residual adds
        the edge latents up."""
        mlps = [self.edge_encoder, *(b.edge_mlp for b in self.processor)]
        plain = all(m.layer_norm is None and not m.activate_output for m in mlps)
        hidden = all(len(b.edge_mlp.linears) > 1 for b in self.processor)
        return plain and hidden and self.residual != "block"

    def _check_inputs(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor) -> None:
        """Clear errors for the usual mistakes (swapped arguments, wrong feature sizes)."""
        if edge_index.dim() != 2 or edge_index.shape[0] != 2 or edge_index.is_floating_point():
            raise ValueError(
                "GNS.forward(x, edge_index, edge_attr): edge_index must be a (2, E) integer "
                f"tensor, got {tuple(edge_index.shape)} {edge_index.dtype} (arguments swapped?)"
            )
        if x.dim() != 2 or x.shape[1] != self.node_in:
            raise ValueError(
                f"GNS: x must be (N, node_in={self.node_in}), got {tuple(x.shape)}; build the "
                "model with node_in matching the node features"
            )
        if edge_attr.dim() != 2 or edge_attr.shape != (edge_index.shape[1], self.edge_in):
            raise ValueError(
                f"GNS: edge_attr must be (E={edge_index.shape[1]}, edge_in={self.edge_in}), got "
                f"{tuple(edge_attr.shape)}"
            )

    def flops(self, n_nodes: int, n_edges: int) -> int:
        """Forward-pass FLOPs of the architecture on a graph of ``n_nodes`` nodes, ``n_edges`` edges.

        ``2 * in * out`` per row of every Linear (a multiply-add is 2 FLOPs): node MLPs run on
        ``n_nodes`` rows, edge MLPs on ``n_edges`` rows, the edge MLP's first layer on its full
        ``3 * latent`` input, as the paper's Table 2 draws the network. Biases, activations,
        LayerNorm, concatenations, gathers and the scatter-sum are not counted: this is the
        matmul floor a benchmark compares the measured speed with. :meth:`computed_flops` counts
        what :meth:`forward` actually multiplies (fewer).
        """
        total = self.node_encoder.flops(n_nodes) + self.edge_encoder.flops(n_edges)
        total += sum(block.flops(n_nodes, n_edges) for block in self.processor)
        return total + self.decoder.flops(n_nodes)

    def computed_flops(self, n_nodes: int, n_edges: int) -> int:
        """Matmul FLOPs :meth:`forward` performs (see :meth:`InteractionNetwork.computed_flops`)."""
        factored = self.factored
        total = self.node_encoder.flops(n_nodes) + self.edge_encoder.flops(n_edges)
        if factored:
            last = self.edge_encoder.linears[-1]
            total -= 2 * last.in_features * last.out_features * n_edges
        total += sum(b.computed_flops(n_nodes, n_edges, factored) for b in self.processor)
        return total + self.decoder.flops(n_nodes)

    def __repr__(self) -> str:
        m = len(self.processor)
        processor = f"{m} x {self.processor[0]!r}" if m else "[]"
        return (
            f"{self.__class__.__name__}(\n"
            f"  node_encoder={self.node_encoder!r},\n"
            f"  edge_encoder={self.edge_encoder!r},\n"
            f"  processor={processor} (unshared),\n"
            f"  decoder={self.decoder!r},\n"
            f"  residual={self.residual!r})"
        )


def semi_implicit_euler(
    position: Tensor, velocity: Tensor, acceleration: Tensor
) -> tuple[Tensor, Tensor]:
    r"""One semi-implicit Euler step with :math:`\Delta t = 1` frame.

    .. math::
        v_{t+1} = v_t + a_t, \qquad x_{t+1} = x_t + v_{t+1}

    with :math:`v_t = x_t - x_{t-1}` and :math:`a_t = x_{t+1} - 2 x_t + x_{t-1}` per frame (no
    ``dt`` factor), so integrating the true acceleration reproduces :math:`x_{t+1}`.

    Args:
        position: ``(N, 2)`` positions :math:`x_t`.
        velocity: ``(N, 2)`` velocities :math:`v_t` (per frame).
        acceleration: ``(N, 2)`` de-normalised accelerations :math:`a_t` (per frame^2).

    Returns:
        ``(next_position, next_velocity)``, each ``(N, 2)``.
    """
    next_velocity = velocity + acceleration
    return position + next_velocity, next_velocity
