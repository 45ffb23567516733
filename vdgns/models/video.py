"""The video encoder: a short video of a material -> its physical encoding ``P``.

Paper section 2 and Appendix B, Table 2: every frame is flattened
(64 * 64 * 3 = 12288 values) and encoded by MLP(12288; 256; 192; 192) with tanh after every
layer, linearly mapped to the LSTM input (32), the sequence runs through a single-layer LSTM with
a 32-dimensional hidden state, and the LSTM output at the last frame is mapped to
``P = tanh(W h + b)`` with 4 values (the size of the baseline's one-hot material class).

Beyond Table 2, three options change what the frame encoder sees (all off by default):
``inputs`` feeds the frame differences ``F^t - F^{t-1}`` (zero wherever a still camera sees no
motion, so the background drops out) instead of, or beside, the frames, or binary motion maps,
``pool`` averages p x p pixel blocks, and ``conv_channels`` puts a stack of 3x3 stride-2
convolutions (ReLU) before the frame MLP.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

import torch
from torch import Tensor, nn

from vdgns.models import kernels
from vdgns.models.mlp import MLP
from vdgns.models.video_sparse import first_layer

__all__ = ["INPUTS", "VideoEncoder", "motion_maps"]

#: What the frame encoder is fed: the frames, their differences, both as channels, or motion
#: maps (one channel: where the frame changed since the previous one).
INPUTS = ("frames", "differences", "both", "motion")


def motion_maps(
    video: Tensor, threshold: float, pool: int = 1, dtype: torch.dtype = torch.float32
) -> Tensor:
    """``(B, F, H / pool, W / pool)`` motion maps of ``(B, F, H, W, C)`` videos: the share of
    each ``pool x pool`` pixel block where any colour channel changed by more than ``threshold``
    (in [0, 1] pixel units; ``threshold * 255`` for uint8) since the previous frame; 0 at the
    first frame. With ``pool = 1`` the binary maps themselves.

    Equal to ``avg_pool2d`` of ``(x[:, 1:] - x[:, :-1]).abs().amax(-1) > threshold`` (a
    block's sum is an exact small integer either way; ``tests/test_models.py``), in fewer passes
    over the video: a uint8 ``|a - b|`` is ``max(a, b) - min(a, b)`` over each video's frames as
    flat byte rows (no int16 copy), the channels fold by an elementwise maximum, the comparison
    is against an integer (``d > t`` is ``d > floor(t)`` for integer ``d``) and the blocks are
    summed as bytes before anything becomes float. A uint8 video on the CPU goes through the
    compiled kernel (:func:`vdgns.models.kernels.motion_maps`, one read of the bytes, the same
    maps) where it builds, outside :func:`vdgns.models.kernels.disabled`.
    """
    if not 0 <= threshold < 1:
        raise ValueError(f"motion_maps: threshold must be in [0, 1) (pixel units), got {threshold}")
    batch, frames, height, width, channels = video.shape
    if video.dtype == torch.uint8 and video.device.type == "cpu":
        op = kernels.motion_maps()
        if op is not None and pool < 256 and height % pool == 0 and width % pool == 0:
            maps = op(video.contiguous(), math.floor(threshold * 255.0), pool)
            return maps if dtype == torch.float32 else maps.to(dtype)
    flat = video.reshape(batch, frames, -1)
    a, b = flat[:, 1:], flat[:, :-1]
    if video.dtype == torch.uint8:
        change = torch.maximum(a, b).sub_(torch.minimum(a, b))
        threshold = math.floor(threshold * 255.0)
    else:
        change = (a - b).abs_()
    change = change.view(batch, frames - 1, height * width, channels)
    largest = change[..., 0]
    for c in range(1, channels):
        largest = torch.maximum(largest, change[..., c])
    h, w = height // pool, width // pool
    moved = largest > threshold  # (B, F - 1, H * W)
    if pool > 1:  # rows of each block, then its columns: ~2x faster than one sum over both
        kind = torch.uint8 if pool * pool < 256 else torch.int32
        rows = moved.view(-1, pool, width).sum(1, dtype=kind)  # (B * (F - 1) * h, W)
        moved = rows.view(-1, w, pool).sum(-1, dtype=kind)
    maps = video.new_zeros((batch, frames, h, w), dtype=dtype)
    maps[:, 1:] = moved.view(batch, frames - 1, h, w)
    return maps / (pool * pool) if pool > 1 else maps


class VideoEncoder(nn.Module):
    r"""Frame MLP + LSTM video encoder, :math:`f: F^{t_1:t_n} \mapsto P`.

    .. math::
        u_t = W_p\, \mathrm{MLP}(\mathrm{vec}(F^{t})) + b_p, \quad
        h_t = \mathrm{LSTM}(u_t, h_{t-1}), \quad
        P = \tanh(W_o h_{t_n} + b_o) \in (-1, 1)^{4}

    All frames of all videos go through the frame MLP as one ``(B * F, H * W * C)`` batch.
    ``P`` is the LSTM output at the last frame, or with ``lengths`` at every video's own last
    valid frame: the LSTM is causal, so this equals encoding each video cut to its length (the
    padding after it is never read), which the silhouette-vs-video-length study relies on.
    With ``inputs="frames"`` on full frames (Table 2) the first layer is
    :func:`vdgns.models.video_sparse.first_layer`: on the CPU, where few pixels change from
    frame to frame (a still camera), it works on the frame differences, in O(changed pixels),
    with the same numbers as the dense product up to float rounding.

    Args:
        image_size: frame height and width in pixels (64), or ``(height, width)``.
        channels: colour channels (3, RGB, channels last).
        frame_layers: sizes of the frame MLP's layers, every one followed by the activation
            (Table 2: ``(256, 192, 192)``).
        lstm_input: size of the linear map from the frame encoding to the LSTM input (32);
            ``None`` feeds the frame encoding to the LSTM directly.
        lstm_hidden: LSTM hidden state size (32).
        encoding_dim: size of ``P`` (4).
        activation: activation of the frame MLP (``"tanh"``).
        pixel_offset: subtracted from the [0, 1] pixel values (0.5 centres them); folded into
            the first layer's bias, so it costs nothing.
        inputs: ``"frames"`` (Table 2), ``"differences"`` (``F^t - F^{t-1}``, zero for the first
            frame), ``"both"`` (frames and differences as 2C channels) or ``"motion"`` (one
            channel, 1 where any colour channel changed by more than ``motion_threshold`` since
            the previous frame: for a still camera the background and the colours drop out and
            what is left is where the material moves).
        motion_threshold: change (in [0, 1] pixel units) that counts as motion.
        pool: average ``pool x pool`` pixel blocks before the frame encoder (1: none).
        conv_channels: output channels of 3x3, stride-2 convolutions (ReLU) applied to every
            frame before the frame MLP, e.g. ``(16, 32, 32)``; empty: none (Table 2).

    Shapes:
        ``video`` ``(B, F, H, W, C)``: float in ``[0, 1]``, or ``uint8`` (then divided by 255
        here); ``lengths`` ``(B,)`` integers in ``[1, F]`` ``->`` ``P`` ``(B, encoding_dim)``.
    """

    def __init__(
        self,
        image_size: int | tuple[int, int] = 64,
        channels: int = 3,
        frame_layers: Sequence[int] = (256, 192, 192),
        lstm_input: int | None = 32,
        lstm_hidden: int = 32,
        encoding_dim: int = 4,
        activation: str = "tanh",
        pixel_offset: float = 0.0,
        inputs: str = "frames",
        pool: int = 1,
        conv_channels: Sequence[int] = (),
        motion_threshold: float = 0.02,
    ) -> None:
        super().__init__()
        self.pixel_offset = float(pixel_offset)
        if not frame_layers:
            raise ValueError("frame_layers needs at least one layer size, e.g. (256, 192, 192)")
        if inputs not in INPUTS:
            raise ValueError(f"inputs={inputs!r}: choose one of {INPUTS}")
        height, width = (image_size, image_size) if isinstance(image_size, int) else image_size
        if pool < 1 or height % pool or width % pool:
            raise ValueError(
                f"pool={pool} must be a positive divisor of the frame size {height}x{width}"
            )
        self.frame_shape = (int(height), int(width), int(channels))
        self.inputs, self.pool = inputs, int(pool)
        if not 0 <= motion_threshold < 1:
            raise ValueError(
                "VideoEncoder: motion_threshold must be in [0, 1) (pixel units), got "
                f"{motion_threshold}"
            )
        self.motion_threshold = float(motion_threshold)
        frame_layers = [int(s) for s in frame_layers]
        c = {"both": 2 * channels, "motion": 1}.get(inputs, channels)
        h, w = height // pool, width // pool
        convs: list[nn.Module] = []
        for out in conv_channels:
            convs += [nn.Conv2d(c, int(out), 3, stride=2, padding=1), nn.ReLU()]
            c, h, w = int(out), (h + 1) // 2, (w + 1) // 2
        self.conv = nn.Sequential(*convs)
        self.frame_encoder = MLP(
            c * h * w,
            frame_layers[:-1],
            frame_layers[-1],
            activation=activation,
            activate_output=True,
        )
        self.projection: nn.Module = (
            nn.Linear(frame_layers[-1], lstm_input) if lstm_input is not None else nn.Identity()
        )
        self.lstm = nn.LSTM(lstm_input or frame_layers[-1], lstm_hidden, batch_first=True)
        self.head = nn.Linear(lstm_hidden, encoding_dim)
        self.encoding_dim = encoding_dim
        #: Table 2's first layer on full frames: ``None`` chooses the sparse or the dense
        #: product by the density of the frame differences, ``True``/``False`` forces one.
        self._sparse_first_layer: bool | None = None

    @property
    def _full_frames(self) -> bool:
        """Whether the first layer sees the whole flattened frames (Table 2's layer).

        Computed from the configuration rather than stored, so that an encoder unpickled from
        an MLflow model logged by an earlier version of this class has it too."""
        return self.inputs == "frames" and self.pool == 1 and not len(self.conv)

    def reset_parameters(self) -> None:
        """Re-draw every weight with PyTorch's default initialisation."""
        self.frame_encoder.reset_parameters()
        for layer in self.conv:
            if isinstance(layer, nn.Conv2d):
                layer.reset_parameters()
        if isinstance(self.projection, nn.Linear):
            self.projection.reset_parameters()
        self.lstm.reset_parameters()
        self.head.reset_parameters()

    def forward(self, video: Tensor, lengths: Tensor | Sequence[int] | None = None) -> Tensor:
        """Physical encoding ``P`` ``(B, encoding_dim)`` in ``(-1, 1)``.

        Args:
            video: ``(B, F, H, W, C)`` float in ``[0, 1]`` or ``uint8``.
            lengths: optional ``(B,)`` number of valid frames of every (padded) video.
        """
        batch, frames = self._check_video(video)
        dtype = self.head.weight.dtype
        if video.dtype != torch.uint8 and not video.is_floating_point():
            raise ValueError(
                f"VideoEncoder: video must be float in [0, 1] or uint8, got {video.dtype}"
            )
        if self._full_frames:
            first = self.frame_encoder.linears[0]
            hidden = first_layer(  # sparse in the frame differences where they are sparse
                video.reshape(batch, frames, -1),
                first.weight,
                first.bias,
                self.pixel_offset,
                getattr(self, "_sparse_first_layer", None),
            )
            encoded = self.frame_encoder.layers[1:](hidden)  # (B * F, 192)
        else:
            encoded = self.frame_encoder(self._flat_features(video, dtype))
        sequence = self.projection(encoded).reshape(batch, frames, -1)  # (B, F, 32)
        outputs, _ = self.lstm(sequence)  # (B, F, hidden)
        if lengths is None:
            last = outputs[:, -1]
        else:
            index = self._check_lengths(lengths, batch, frames, outputs.device)
            last = outputs[torch.arange(batch, device=outputs.device), index - 1]
        return torch.tanh(self.head(last))

    def _flat_features(self, video: Tensor, dtype: torch.dtype) -> Tensor:
        """``(B * F, D)`` input of the frame MLP; without convolutions flattened channels last,
        as the Table 2 layer flattens a frame."""
        x = self._frame_features(video, dtype)
        return x.flatten(1) if len(self.conv) else x.permute(0, 2, 3, 1).flatten(1)

    def _frame_features(self, video: Tensor, dtype: torch.dtype) -> Tensor:
        """``(B * F, C', H', W')`` input of the frame MLP: frames, differences and/or motion
        maps, pooled, through the convolutions."""
        if self.inputs == "motion":
            maps = motion_maps(video, self.motion_threshold, self.pool, dtype)
            return self.conv(maps.flatten(0, 1)[:, None])  # (B * F, 1, H / pool, W / pool)
        x = video.to(dtype)
        if video.dtype == torch.uint8:
            x = x / 255.0
        parts = []
        if self.inputs in ("frames", "both"):
            parts.append(x - self.pixel_offset)
        if self.inputs in ("differences", "both"):
            parts.append(torch.cat([torch.zeros_like(x[:, :1]), x[:, 1:] - x[:, :-1]], dim=1))
        x = torch.cat(parts, dim=-1).flatten(0, 1).permute(0, 3, 1, 2)  # (B * F, C', H, W)
        if self.pool > 1:
            x = nn.functional.avg_pool2d(x, self.pool)
        return self.conv(x)

    def _check_video(self, video: Tensor) -> tuple[int, int]:
        """``(B, F)`` of a well-formed video, else a ValueError that shows both shapes."""
        h, w, c = self.frame_shape
        expected = f"(B, F, {h}, {w}, {c}) (batch, frames, height, width, channels)"
        if not isinstance(video, Tensor):
            raise ValueError(f"VideoEncoder expects a tensor of shape {expected}, got {video!r}")
        if video.dim() != 5 or tuple(video.shape[2:]) != self.frame_shape:
            hint = ""
            if video.dim() == 4 and tuple(video.shape[1:]) == self.frame_shape:
                hint = "; for a single video add the batch dimension: video[None]"
            elif video.dim() == 5 and tuple(video.shape[2:]) == (c, h, w):
                hint = "; channels must come last: video.permute(0, 1, 3, 4, 2)"
            raise ValueError(
                f"VideoEncoder expects a video of shape {expected}, got {tuple(video.shape)}{hint}"
            )
        if video.shape[1] == 0:
            raise ValueError("VideoEncoder: the video has no frames (F = 0)")
        return video.shape[0], video.shape[1]

    @staticmethod
    def _check_lengths(
        lengths: Tensor | Sequence[int], batch: int, frames: int, device: torch.device
    ) -> Tensor:
        lengths = torch.as_tensor(lengths, device=device)
        if lengths.shape != (batch,) or lengths.is_floating_point():
            raise ValueError(
                f"VideoEncoder: lengths must be ({batch},) integers, got {tuple(lengths.shape)} "
                f"{lengths.dtype}"
            )
        if len(lengths) and (int(lengths.min()) < 1 or int(lengths.max()) > frames):
            raise ValueError(
                f"VideoEncoder: lengths must lie in [1, F={frames}], got {lengths.tolist()}"
            )
        return lengths.long()

    def __repr__(self) -> str:
        h, w, c = self.frame_shape
        proj = self.projection
        projection = (
            f"Linear({proj.in_features}, {proj.out_features})"
            if isinstance(proj, nn.Linear)
            else "Identity"
        )
        return (
            f"{self.__class__.__name__}(\n"
            f"  frame=({h}, {w}, {c}) -> {self.frame_encoder!r},\n"
            f"  projection={projection},\n"
            f"  lstm=LSTM({self.lstm.input_size}, hidden={self.lstm.hidden_size}),\n"
            f"  head=tanh(Linear({self.head.in_features}, {self.head.out_features})))"
        )
