"""The sparse first layer of the Table 2 video encoder equals the dense layer (vdgns.models.video_sparse)."""

from __future__ import annotations

import io
from pathlib import Path

import numpy as np
import pytest
import torch

from vdgns.data.datamodule import VideoStateDataModule
from vdgns.models import video_sparse
from vdgns.models.video import VideoEncoder
from vdgns.models.video_sparse import SPARSE_MAX_DENSITY, first_layer, plan_frames


@pytest.fixture(scope="module")
def tiny_videos(tiny_data: Path) -> torch.Tensor:
    """``(4, 80, 64 * 64 * 3)`` uint8: four training videos of the tiny data set, one a material."""
    ds = VideoStateDataModule(root=str(tiny_data), verify=False).dataset("train")
    picks = [int(np.flatnonzero(ds.material_index == m)[0]) for m in np.unique(ds.material_index)]
    videos = np.stack([ds.read_video(k) for k in picks[:4]])
    return torch.from_numpy(videos).reshape(len(videos), videos.shape[1], -1)


def random_video(batch: int = 2, frames: int = 6, seed: int = 0) -> torch.Tensor:
    """``(B, T, 12288)`` uint8 noise: every frame differs from the previous almost everywhere."""
    gen = torch.Generator().manual_seed(seed)
    return torch.randint(0, 256, (batch, frames, 64 * 64 * 3), generator=gen, dtype=torch.uint8)


def layer_and_grads(video, weight, bias, offset, sparse, grad):
    """The first layer's output and the gradients of ``W`` and ``c`` for the output gradient."""
    w = weight.detach().clone().requires_grad_()
    c = bias.detach().clone().requires_grad_()
    out = first_layer(video, w, c, offset, sparse)
    out.backward(grad)
    return out.detach(), w.grad, c.grad


def weights(dtype: torch.dtype, hidden: int = 32, k: int = 64 * 64 * 3, seed: int = 0):
    gen = torch.Generator().manual_seed(seed)
    w = torch.randn(hidden, k, generator=gen, dtype=dtype) / k**0.5
    return w, torch.randn(hidden, generator=gen, dtype=dtype)


def assert_equal_up_to_rounding(sparse, dense, dtype: torch.dtype) -> None:
    tol = 1e-11 if dtype == torch.float64 else 2e-5  # relative to the largest value
    for name, s, d in zip(("output", "grad W", "grad c"), sparse, dense):
        scale = float(d.abs().max())
        torch.testing.assert_close(s, d, rtol=0, atol=tol * scale, msg=name)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("offset", [0.0, 0.5])
def test_sparse_equals_dense_on_real_videos(tiny_videos, dtype, offset) -> None:
    plan = plan_frames(tiny_videos)
    assert plan.sparse and 0 < plan.density < SPARSE_MAX_DENSITY  # a still camera
    w, c = weights(dtype)
    n = tiny_videos.shape[0] * tiny_videos.shape[1]
    grad = torch.randn(n, w.shape[0], generator=torch.Generator().manual_seed(1), dtype=dtype)
    sparse = layer_and_grads(tiny_videos, w, c, offset, True, grad)
    dense = layer_and_grads(tiny_videos, w, c, offset, False, grad)
    assert_equal_up_to_rounding(sparse, dense, dtype)
    decided = layer_and_grads(tiny_videos, w, c, offset, None, grad)
    for a, b in zip(decided, sparse):
        assert torch.equal(a, b)  # the decision took the sparse products


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("offset", [0.0, 0.5])
def test_dense_random_video_falls_back(dtype, offset) -> None:
    video = random_video()
    plan = plan_frames(video)
    assert not plan.sparse and plan.density > 0.99  # noise: every word changes
    w, c = weights(dtype)
    grad = torch.randn(12, w.shape[0], generator=torch.Generator().manual_seed(2), dtype=dtype)
    dense = layer_and_grads(video, w, c, offset, False, grad)
    decided = layer_and_grads(video, w, c, offset, None, grad)
    for a, b in zip(decided, dense):
        assert torch.equal(a, b)  # the fallback is the dense product itself
    forced = layer_and_grads(video, w, c, offset, True, grad)  # correct, only slow, when dense
    assert_equal_up_to_rounding(forced, dense, dtype)


def test_density_decision_and_its_measure() -> None:
    """The density is the fraction of changed 8-byte words of the B (T - 1) differences; the
    sparse products are taken at most at the threshold, the dense product above it."""
    batch, frames, k_w = 2, 5, 1536
    still = torch.full((batch, frames, 8 * k_w), 7, dtype=torch.uint8)
    plan = plan_frames(still)
    assert plan.sparse and plan.density == 0.0 and plan.words.numel() == 0

    def with_changes(n_words: int) -> torch.Tensor:
        video = still.clone()
        words = video.view(torch.int64)  # (B, T, K_w)
        words[0, 2, :n_words] += 1  # frame 2 differs from frames 1 and 3
        return video

    total = batch * (frames - 1) * k_w
    plan = plan_frames(with_changes(5))
    assert plan.density == 10 / total and plan.words.numel() == 10  # changes in and out
    below = int(SPARSE_MAX_DENSITY * total) // 2
    assert plan_frames(with_changes(below)).sparse
    above = plan_frames(with_changes(below + 2))
    assert not above.sparse and above.density > SPARSE_MAX_DENSITY
    assert plan_frames(with_changes(below + 2), sparse=True).sparse  # forced
    assert not plan_frames(with_changes(5), sparse=False).sparse
    # Changes in a single byte of a word count the word, and only it.
    one = still.clone()
    one[1, 4, 8 * 17 + 2] = 0
    plan = plan_frames(one)
    assert plan.words.tolist() == [(1 * frames + 3) * k_w + 17] and plan.density == 1 / total


def test_dense_where_sparse_cannot_or_should_not_run() -> None:
    video = random_video(frames=3)
    assert not plan_frames(video[:, :1]).sparse  # one frame: no differences
    floats = (video.float() / 255).requires_grad_()
    assert not plan_frames(floats).sparse  # the video needs a gradient
    with torch.autocast("cpu", dtype=torch.bfloat16):
        assert not plan_frames(video).sparse
    with pytest.raises(ValueError, match="at least 2 contiguous frames"):
        plan_frames(video[:, :1], sparse=True)
    with pytest.raises(ValueError, match="fill 8-value words"):
        plan_frames(video[..., :-1].contiguous(), sparse=True)


@pytest.mark.parametrize("frame_dtype", [torch.float32, torch.float64])
def test_float_frames_and_a_still_video(frame_dtype) -> None:
    """Float frames compare bit for bit (two float32 or one float64 value per word); a video
    that never changes has no nonzero difference at all."""
    gen = torch.Generator().manual_seed(3)
    video = (random_video(frames=4).to(frame_dtype) / 255).contiguous()
    video[:, 2] = video[:, 1]  # one frame repeated: its difference is zero
    video[0, 2, 5] += 0.25
    assert plan_frames(video, True).words.numel() < video[0, 0].numel() * 2 * 3
    w, c = weights(torch.float64)
    grad = torch.randn(8, w.shape[0], generator=gen, dtype=torch.float64)
    sparse = layer_and_grads(video, w, c, 0.5, True, grad)
    dense = layer_and_grads(video, w, c, 0.5, False, grad)
    assert_equal_up_to_rounding(sparse, dense, torch.float64)
    still = torch.full((2, 4, 12288), 200, dtype=torch.uint8)
    sparse = layer_and_grads(still, w, c, 0.0, None, grad)
    dense = layer_and_grads(still, w, c, 0.0, False, grad)
    assert_equal_up_to_rounding(sparse, dense, torch.float64)


def test_encoder_same_outputs_gradients_and_state_dict(tiny_videos) -> None:
    """The Table 2 encoder: the same P and gradients with either product; its state dict
    loads into an encoder that uses the dense product and gives the same P."""
    torch.manual_seed(0)
    enc = VideoEncoder(pixel_offset=0.5)
    video = tiny_videos.reshape(*tiny_videos.shape[:2], 64, 64, 3)
    results = {}
    for sparse in (True, False):
        enc._sparse_first_layer = sparse
        enc.zero_grad()
        p = enc(video, lengths=[80, 41, 80, 7][: len(video)])
        p.sum().backward()
        results[sparse] = (p.detach(), {k: q.grad.clone() for k, q in enc.named_parameters()})
    torch.testing.assert_close(results[True][0], results[False][0], atol=1e-6, rtol=0)
    for k, g in results[False][1].items():
        torch.testing.assert_close(results[True][1][k], g, atol=1e-5 * float(g.abs().max()), rtol=0)

    state = enc.state_dict()
    buffer = io.BytesIO()
    torch.save(state, buffer)
    buffer.seek(0)
    other = VideoEncoder(pixel_offset=0.5)
    other.load_state_dict(torch.load(buffer))
    assert list(other.state_dict()) == list(state)  # no new parameter or buffer
    other._sparse_first_layer = False
    p = other(video, lengths=[80, 41, 80, 7][: len(video)])
    torch.testing.assert_close(p, results[True][0], atol=1e-6, rtol=0)


def test_encoder_decides_per_batch(tiny_videos, monkeypatch) -> None:
    calls = []
    real = video_sparse.plan_frames

    def spy(video, sparse=None):
        plan = real(video, sparse)
        calls.append(plan.sparse)
        return plan

    monkeypatch.setattr(video_sparse, "plan_frames", spy)
    enc = VideoEncoder(frame_layers=(16,), lstm_input=8, lstm_hidden=8)
    with torch.no_grad():
        enc(tiny_videos.reshape(*tiny_videos.shape[:2], 64, 64, 3))
        enc(random_video().reshape(2, 6, 64, 64, 3))
    assert calls == [True, False]
    other = VideoEncoder(frame_layers=(16,), lstm_input=8, lstm_hidden=8, pool=2)
    with torch.no_grad():
        other(random_video().reshape(2, 6, 64, 64, 3))
    assert calls == [True, False]  # pooled frames never reach it
