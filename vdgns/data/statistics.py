"""Normalisation statistics of a training split, written to ``metadata.json`` by the generator.

numpy + scipy only (the generator must not import torch). The quantities are exactly the model's
inputs and targets (``vdgns.data.features`` builds them in torch; a test checks both agree):

* velocity ``v_t = x_t - x_{t-1}`` per frame, acceleration ``a_t = x_{t+1} - 2 x_t + x_{t-1}``,
* edge attribute ``[|d|, d_x, d_y]`` with ``d = x_receiver - x_sender`` for pairs closer than R
  (self-loops included),
* the four wall distances ``[x - lo_x, hi_x - x, y - lo_y, hi_y - y]`` clipped to ``[-R, R]``.
"""

from __future__ import annotations

from collections.abc import Iterable

import numpy as np
from scipy.spatial import cKDTree


def edge_attributes_np(pos: np.ndarray, radius: float) -> np.ndarray:
    """(E, 3) edge attributes ``[|d|, d_x, d_y]`` of one state ``pos`` (N, 2), self-loops included."""
    tree = cKDTree(pos)
    pairs = tree.query_pairs(radius, output_type="ndarray", eps=0.0)
    # query_pairs uses <= r; the model uses a strict < r
    d = pos[pairs[:, 1]] - pos[pairs[:, 0]]
    keep = np.linalg.norm(d, axis=1) < radius
    d = d[keep]
    d = np.concatenate([d, -d, np.zeros((len(pos), 2), pos.dtype)])
    return np.concatenate([np.linalg.norm(d, axis=1, keepdims=True), d], axis=1)


def wall_distances_np(pos: np.ndarray, bounds, radius: float) -> np.ndarray:
    """(..., 4) distances to the left, right, bottom and top walls, clipped to [-R, R]."""
    (xlo, xhi), (ylo, yhi) = bounds
    d = np.stack([pos[..., 0] - xlo, xhi - pos[..., 0], pos[..., 1] - ylo, yhi - pos[..., 1]], -1)
    return np.clip(d, -radius, radius)


class _Moments:
    """Streaming mean and standard deviation (float64, per column)."""

    def __init__(self) -> None:
        self.n = 0
        self.s = 0.0
        self.s2 = 0.0

    def add(self, x: np.ndarray) -> None:
        x = np.asarray(x, np.float64).reshape(-1, x.shape[-1])
        self.n += len(x)
        self.s = self.s + x.sum(0)
        self.s2 = self.s2 + (x * x).sum(0)

    def result(self) -> tuple[list[float], list[float]]:
        mean = self.s / max(self.n, 1)
        var = np.maximum(self.s2 / max(self.n, 1) - mean * mean, 0.0)
        std = np.sqrt(var)
        std = np.where(std < 1e-12, 1.0, std)  # a constant feature is left unscaled
        return mean.tolist(), std.tolist()


def dataset_statistics(
    trajectories: Iterable[np.ndarray],
    bounds,
    radius: float,
    history: int,
    first_frame: int,
    state_stride: int = 5,
) -> dict:
    """Mean and std of velocities, accelerations, edge attributes and wall distances.

    The states are those the data module trains on: current frame t from ``first_frame + history``
    (the whole input window after the excluded first second) to T - 2. Velocities cover every
    input velocity of those states, accelerations and wall distances every state, edges every
    ``state_stride``-th state.
    """
    vel, acc, edge, wall = _Moments(), _Moments(), _Moments(), _Moments()
    for pos in trajectories:
        pos = np.asarray(pos, np.float64)
        t0 = first_frame + history
        v = pos[1:] - pos[:-1]  # v[t-1] = x_t - x_{t-1}
        vel.add(v[t0 - history : -1])
        acc.add(pos[t0 + 1 :] - 2 * pos[t0:-1] + pos[t0 - 1 : -2])
        wall.add(wall_distances_np(pos[t0:-1], bounds, radius))
        for t in range(t0, len(pos) - 1, state_stride):
            edge.add(edge_attributes_np(pos[t], radius))
    out = {}
    for name, m in (("vel", vel), ("acc", acc), ("edge", edge), ("wall", wall)):
        out[f"{name}_mean"], out[f"{name}_std"] = m.result()
    return out
