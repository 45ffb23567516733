"""The multi-layer perceptron every function of the GNS and the video encoder is built from."""

from __future__ import annotations

from collections.abc import Callable, Sequence

from torch import Tensor, nn

__all__ = ["ACTIVATIONS", "MLP", "make_activation"]

ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "tanh": nn.Tanh,
    "relu": nn.ReLU,
    "silu": nn.SiLU,
    "gelu": nn.GELU,
}


def make_activation(name: str) -> nn.Module:
    """A fresh activation module from its name (``"tanh"``, ``"relu"``, ``"silu"``, ``"gelu"``)."""
    try:
        return ACTIVATIONS[name]()
    except KeyError:
        raise ValueError(
            f"unknown activation {name!r}; choose one of {list(ACTIVATIONS)}"
        ) from None


class MLP(nn.Module):
    r"""Multi-layer perceptron :math:`\mathrm{MLP}(x; y; z)` in the notation of the paper.

    .. math::
        h_0 = x, \quad h_k = \sigma(W_k h_{k-1} + b_k) \ (k = 1..K), \quad
        y = W_{K+1} h_K + b_{K+1}

    followed by :math:`\sigma` when ``activate_output`` (the video encoder's frame MLP) and by
    :class:`~torch.nn.LayerNorm` when ``layer_norm`` (DeepMind's GNS normalises the output of
    every encoder and processor MLP). Paper Table 2's :math:`\mathrm{MLP}(14; 48; 48)` is
    ``MLP(14, 48, 48)``: one hidden layer of 48, a linear output of 48.

    Args:
        in_features: input size.
        hidden: hidden layer sizes, either a sequence (``[256, 192]``) or one size repeated
            ``n_hidden`` times (``48`` with ``n_hidden=1``). ``[]`` or ``n_hidden=0`` gives a
            single linear layer.
        out_features: output size.
        n_hidden: number of hidden layers when ``hidden`` is an int.
        activation: ``"tanh"`` (paper), ``"relu"``, ``"silu"`` or ``"gelu"``.
        layer_norm: apply LayerNorm to the output.
        activate_output: apply the activation to the output as well.

    Shapes:
        ``(..., in_features) -> (..., out_features)``.
    """

    def __init__(
        self,
        in_features: int,
        hidden: int | Sequence[int],
        out_features: int,
        n_hidden: int = 1,
        activation: str = "tanh",
        layer_norm: bool = False,
        activate_output: bool = False,
    ) -> None:
        super().__init__()
        make_activation(activation)  # fail early on an unknown name
        if isinstance(hidden, int):
            if n_hidden < 0:
                raise ValueError(f"n_hidden must be >= 0, got {n_hidden}")
            hidden = [hidden] * n_hidden
        self.in_features = in_features
        self.hidden = [int(h) for h in hidden]
        self.out_features = out_features
        self.activation_name = activation
        self.activate_output = activate_output
        sizes = [in_features, *self.hidden, out_features]
        layers: list[nn.Module] = []
        for k, (n_in, n_out) in enumerate(zip(sizes[:-1], sizes[1:])):
            layers.append(nn.Linear(n_in, n_out))
            if k < len(sizes) - 2 or activate_output:
                layers.append(make_activation(activation))
        if layer_norm:
            layers.append(nn.LayerNorm(out_features))
        self.layers = nn.Sequential(*layers)

    @property
    def linears(self) -> list[nn.Linear]:
        """The linear layers, input to output."""
        return [m for m in self.layers if isinstance(m, nn.Linear)]

    @property
    def layer_norm(self) -> nn.LayerNorm | None:
        """The output LayerNorm, or ``None``."""
        last = self.layers[-1]
        return last if isinstance(last, nn.LayerNorm) else None

    def reset_parameters(self) -> None:
        """Re-draw every weight with PyTorch's default initialisation."""
        for module in self.layers:
            if hasattr(module, "reset_parameters"):
                module.reset_parameters()

    def forward(self, x: Tensor) -> Tensor:
        """``(..., in_features) -> (..., out_features)``."""
        return self.layers(x)

    def __repr__(self) -> str:
        sizes = "; ".join(str(s) for s in [self.in_features, *self.hidden, self.out_features])
        extras = [self.activation_name]
        if self.activate_output:
            extras.append("activate_output")
        if self.layer_norm is not None:
            extras.append("layer_norm")
        return f"MLP({sizes}, {', '.join(extras)})"
