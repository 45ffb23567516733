r"""The video encoder's first layer on full frames, exact and in O(changed pixels) on the CPU.

A still camera sees a background and a moving material: most pixels of a frame equal the
previous frame's. With the frame MLP's first layer on ``x_t = s F_t - o`` (``s = 1/255`` for
``uint8`` frames, ``o`` the pixel offset) and the frame differences
``D_t = x_t - x_{t-1} = s (F_t - F_{t-1})``, ``t = 1 .. T - 1``, of every video:

.. math::
    W x_t + c = (W x_0 + c) + \sum_{u=1}^{t} W D_u, \qquad
    \frac{\partial L}{\partial W} = \Big(\sum_{t} g_t\Big) x_0^\top
        + \sum_{u \ge 1} \Big(\sum_{t \ge u} g_t\Big) D_u^\top, \qquad
    \frac{\partial L}{\partial c} = \sum_t g_t

with ``g_t`` the gradient of the layer's output at frame ``t``. ``D_u`` is zero wherever the
frame equals the previous one, so the two products with ``D`` cost O(nonzeros of D) as gathers
(``embedding_bag``: forward, every difference sums the rows of ``W^T`` of its changed values;
backward, every pixel sums the ``sum_{t >= u} g_t`` of the differences where it changed), the
first-frame terms are products with ``B`` rows instead of ``B * T``, and the sums over time
are cumulative sums of ``(B, T, H)`` tensors, taken in float64. The result equals the dense layer
up to float rounding, with the same parameters.

Differences are found on 8-byte words (8 values of a ``uint8`` frame, 2 of a ``float32``
one): a word that differs contributes all its values, zeros included. :func:`plan_frames`
measures the density (the fraction of words that differ from the previous frame) per batch;
above :data:`SPARSE_MAX_DENSITY` (a moving camera, a noisy clip), off the CPU, or where the video
needs a gradient, the dense product is used. The sparse backward is once differentiable.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
import torch.nn.functional as F
from torch import Tensor
from torch.autograd.function import once_differentiable

__all__ = ["SPARSE_MAX_DENSITY", "FramePlan", "first_layer", "plan_frames"]

#: Word density (fraction of the 8-byte words of the frame differences that are not zero)
#: above which the dense product is faster: the crossover on randomly scattered changes, the
#: sparse products' worst case (docs/benchmarks.md).
SPARSE_MAX_DENSITY = 0.07


@dataclass
class FramePlan:
    """Where the frames of a batch differ from the previous frame of their video.

    Attributes:
        sparse: whether the sparse products are used.
        density: fraction of the words (8 bytes) of the ``B (T - 1)`` frame differences that
            are not zero, in ``[0, 1]`` (``nan`` where it was not measured).
        words: ``(nnz,)`` flat indices ``(q - 1) K_w + w`` of the changed words (word ``w`` of
            the ``K_w`` per frame, frame ``q`` of the ``B T``, never a video's first), in
            increasing order; ``None`` when dense.
        per_word: values per word.
    """

    sparse: bool
    density: float
    words: Tensor | None = None
    per_word: int = 1


def _word_dtype(dtype: torch.dtype) -> tuple[torch.dtype, int]:
    """Integer dtype of a word and values per word for frames of ``dtype``."""
    return torch.int64, 8 // torch.empty((), dtype=dtype).element_size()


def plan_frames(video: Tensor, sparse: bool | None = None) -> FramePlan:
    """The density of the frame differences of a ``(B, T, K)`` batch and the decision.

    Args:
        video: ``(B, T, K)`` flattened frames, ``uint8`` or float.
        sparse: ``None`` decides: sparse on the CPU (not under autocast), for a video without
            gradient and with at least two frames, at a density of at most
            :data:`SPARSE_MAX_DENSITY`; ``True`` or ``False`` forces the choice.
    """
    batch, frames, k = video.shape
    word, per = _word_dtype(video.dtype)
    usable = k % per == 0 and video.is_contiguous() and frames > 1
    decide = sparse is None
    if decide:
        sparse = (
            usable
            and video.device.type == "cpu"
            and not video.requires_grad
            and not torch.is_autocast_enabled("cpu")
        )
    elif sparse and not usable:
        raise ValueError(
            f"sparse first layer: needs at least 2 contiguous frames whose {k} values fill "
            f"{per}-value words, got {tuple(video.shape)}"
        )
    if not sparse:
        return FramePlan(False, float("nan"))
    words = video.view(word).view(batch * frames, k // per)
    changed = words[1:] != words[:-1]  # row q - 1: frame q against frame q - 1, (B T - 1, K_w)
    changed[frames - 1 :: frames] = False  # a video's first frame against the previous video
    count = int(torch.count_nonzero(changed))
    density = count / (batch * (frames - 1) * words.shape[1])
    if decide and density > SPARSE_MAX_DENSITY:
        return FramePlan(False, density)
    return FramePlan(True, density, changed.view(-1).nonzero().squeeze(1), per)


def first_layer(
    video: Tensor,
    weight: Tensor,
    bias: Tensor,
    pixel_offset: float = 0.0,
    sparse: bool | None = None,
) -> Tensor:
    """The frame MLP's first layer ``W (s F_t - o) + c`` on every frame: ``(B * T, H)``.

    Args:
        video: ``(B, T, K)`` flattened frames, ``uint8`` (``s = 1/255``) or float (``s = 1``).
        weight: ``(H, K)``; bias: ``(H,)``.
        pixel_offset: ``o``.
        sparse: ``None`` decides by the measured density (:func:`plan_frames`), ``True`` or
            ``False`` forces the sparse or the dense product.
    """
    batch, frames, k = video.shape
    scale = 1.0 / 255.0 if video.dtype == torch.uint8 else 1.0
    plan = plan_frames(video, sparse)
    if not plan.sparse:
        pixels = video.reshape(batch * frames, k).to(weight.dtype)
        if pixel_offset:  # W (x - o) + c = W x + (c - o * sum_j W_ij)
            bias = bias - pixel_offset * weight.sum(1)
        return torch.addmm(bias, pixels, weight.t(), alpha=scale)
    first = video[:, 0].to(weight.dtype) * scale - pixel_offset  # x_0, (B, K)
    return _SparseFirstLayer.apply(weight, bias, first, video, plan, scale)


class _SparseFirstLayer(torch.autograd.Function):
    """``W x_0 + c + sum_{u <= t} W D_u`` for every frame, with the gradients of ``W``, ``c``."""

    @staticmethod
    def forward(ctx, weight, bias, first, video, plan, scale):  # noqa: D102
        batch, frames, k = video.shape
        hidden, per = weight.shape[0], plan.per_word
        k_w = k // per
        word, _ = _word_dtype(video.dtype)
        frame = torch.div(plan.words, k_w, rounding_mode="floor")  # q - 1, (nnz,)
        col = plan.words - frame * k_w  # w
        frame += 1
        flat = video.view(word).view(-1)
        now = flat[plan.words + k_w].view(video.dtype).to(weight.dtype)
        values = now.sub_(flat[plan.words].view(video.dtype).to(weight.dtype))
        if scale != 1.0:
            values.mul_(scale)  # D at the changed words, (nnz * per,)
        index = (col * per)[:, None] + torch.arange(per, device=col.device)  # (nnz, per)
        offsets = torch.zeros(batch * frames, dtype=torch.long, device=col.device)
        offsets[1:] = torch.cumsum(torch.bincount(frame, minlength=batch * frames) * per, 0)[:-1]
        table = weight.detach().t().contiguous()  # W^T, (K, H)
        steps = F.embedding_bag(
            index.view(-1), table, offsets, mode="sum", per_sample_weights=values
        )  # W D_t, zero at t = 0, (B T, H)
        start = torch.addmm(bias, first, table)  # W x_0 + c, (B, H)
        out = torch.cumsum(steps.view(batch, frames, hidden), 1, dtype=torch.float64)
        out = out.add_(start[:, None]).to(weight.dtype)
        ctx.save_for_backward(first, frame, col, values)
        ctx.sizes = (batch, frames, k_w, per)
        return out.view(batch * frames, hidden)

    @staticmethod
    @once_differentiable
    def backward(ctx, grad):  # noqa: D102
        first, frame, col, values = ctx.saved_tensors
        batch, frames, k_w, per = ctx.sizes
        hidden = grad.shape[1]
        grad_weight = grad_bias = None
        if ctx.needs_input_grad[0]:
            later = grad.view(batch, frames, hidden).flip(1).cumsum(1, dtype=torch.float64)
            later = later.flip(1).to(grad.dtype)  # sum_{t' >= t} g_t', (B, T, H)
            order = torch.argsort(col, stable=True)  # the words by column, then by frame
            col, frame, values = col[order], frame[order], values.view(-1, per)[order]
            count = torch.bincount(col, minlength=k_w)  # (K_w,)
            start = torch.cumsum(count, 0) - count
            # value c of the word of entry e goes to position p start[w] + c n[w] + (e - start[w])
            # (p values per word) of the bags of the K values (bag p w + c: the frames where word
            # w changed)
            base = (per - 1) * start[col] + torch.arange(len(col), device=col.device)  # (nnz,)
            lanes = torch.arange(per, device=col.device)
            position = (base[:, None] + lanes * count[col][:, None]).view(-1)
            index = torch.empty_like(position)
            index[position] = frame[:, None].expand(-1, per).reshape(-1)
            weights = torch.empty_like(values.view(-1))
            weights[position] = values.reshape(-1)
            offsets = (per * start[:, None] + lanes * count[:, None]).view(-1)  # (K,)
            sums = F.embedding_bag(
                index, later.view(-1, hidden), offsets, mode="sum", per_sample_weights=weights
            )  # sum_t (sum_{t' >= t} g_t') D_t^T, transposed: (K, H)
            grad_weight = sums.addmm_(first.t(), later[:, 0]).t()
        if ctx.needs_input_grad[1]:
            grad_bias = grad.sum(0)
        return grad_weight, grad_bias, None, None, None, None
