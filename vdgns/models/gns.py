"""The Graph Network-based Simulator: encode, process (M message-passing blocks), decode.

Battaglia et al. 2018 ("Relational inductive biases, deep learning, and graph networks"),
Sanchez-Gonzalez et al. 2020 ("Learning to Simulate Complex Physics with Graph Networks"), with
the sizes of the VDGNS paper, Appendix B, Table 2. The network maps the
(normalised) node and edge features of one state to per-particle (normalised) accelerations;
:func:`semi_implicit_euler` turns the de-normalised acceleration into the next state.

The layers here are the reference, written as the equations read; :meth:`GNS.forward` runs its
edge encoder and processor through :mod:`vdgns.models.factored`, the same function with fewer
products (``GNS.fast``).
"""

from __future__ import annotations

import torch
from torch import Tensor, nn
from torch_geometric.nn import MessagePassing

from vdgns.models import factored
from vdgns.models.mlp import MLP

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
    are summed at their receiver (PyG's ``aggr="add"``) for the node MLP on ``[node, sum]``
    (``2 * latent`` = 96 inputs). With ``residual=True`` (DeepMind) the block returns
    :math:`v + v'` and :math:`e + e'` instead. :func:`vdgns.models.factored.block` computes the
    same block without the ``(E, 3 latent)`` concatenation.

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

    def forward(self, x: Tensor, edge_index: Tensor, edge_attr: Tensor) -> tuple[Tensor, Tensor]:
        """Updated ``(node latents (N, latent), edge latents (E, latent))``."""
        senders, receivers = edge_index
        edge_new = self.edge_mlp(torch.cat([edge_attr, x[senders], x[receivers]], dim=-1))
        aggregated = self.aggr_module(edge_new, receivers, dim_size=x.shape[0])  # sum over j -> i
        node_new = self.node_mlp(torch.cat([x, aggregated], dim=-1))
        if self.residual:
            return x + node_new, edge_attr + edge_new
        return node_new, edge_new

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

    #: run the edge encoder and the processor through :func:`vdgns.models.factored.process`, the
    #: same function with fewer products (False: through the :class:`InteractionNetwork` blocks)
    fast: bool = True
    #: without gradients, run the fast path over the edges in cache-sized runs
    #: (:data:`vdgns.models.factored.RUN_EDGES`; False: over whole (E, H) tensors)
    in_runs: bool = True
    #: without gradients on the CPU, run each block's edges through the compiled kernel of
    #: :mod:`vdgns.models.kernels` where it builds (False: the torch paths above)
    kernel: bool = True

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
        #: the fast path's message passing through CSR products: True, False, or None (on the
        #: CPU for graphs of at least vdgns.models.sparse.SPARSE_MIN_EDGES edges)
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
        """
        self._check_inputs(x, edge_index, edge_attr)
        node = encoded = self.node_encoder(x)
        if self.fast:
            node = factored.process(self, node, edge_index, edge_attr)
        else:
            edge = self.edge_encoder(edge_attr)
            for block in self.processor:
                node, edge = block(node, edge_index, edge)
        if self.residual == "processor":
            node = node + encoded
        return self.decoder(node)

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
