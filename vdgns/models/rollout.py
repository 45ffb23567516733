"""Rollouts: the learned simulator applied to its own predictions, many trajectories at once.

Uses the same feature construction as training (:func:`vdgns.data.features.build_graph`, no noise)
and the semi-implicit Euler integrator with dt = 1 frame. With ``walls`` the integrator also
applies the box boundary of the MPM solver after every predicted step (:func:`wall_boundary`).
"""

from __future__ import annotations

import torch
from torch import Tensor

from vdgns.data.features import build_graph
from vdgns.models import semi_implicit_euler
from vdgns.models.factored import reuse_buffers

#: Walls in the integrator by default (every rollout path: evaluation, simulate): chosen by
#: the W1 over time of the same trained models with and without (docs/results.md, Rollouts).
WALLS = True


def wall_boundary(
    position: Tensor, velocity: Tensor, bounds: Tensor
) -> tuple[Tensor, Tensor, Tensor]:
    """The MPM solver's walls applied to one predicted step of (N, 2) positions and velocities.

    A particle beyond a wall (``bounds`` (2, 2): [[x_lo, x_hi], [y_lo, y_hi]]) is put back on the
    wall and its velocity component into that wall is removed, as the solver zeroes the grid
    velocity that points into a wall. Particles inside the box are returned unchanged.

    Returns:
        positions, velocities and the (N, 2) bool mask of the components put back on a wall.
    """
    lo, hi = bounds[:, 0], bounds[:, 1]
    below, above = position < lo, position > hi
    pos = torch.where(below, lo, torch.where(above, hi, position))
    into = (below & (velocity < 0)) | (above & (velocity > 0))
    return pos, torch.where(into, torch.zeros_like(velocity), velocity), below | above


def advance_window(window: Tensor, position: Tensor, velocity: Tensor, contact: Tensor) -> Tensor:
    """The next (N, C + 1, 2) window: ``window`` shifted by one frame and ``position`` appended.

    The window holds the velocities as differences of positions. Where a wall moved a particle
    (``contact``, from :func:`wall_boundary`), its older positions are moved by one offset so
    that the newest velocity is ``velocity`` and the older ones stay as they were; elsewhere the
    window is shifted as it is.
    """
    shift = torch.where(contact, position - velocity - window[:, -1], torch.zeros_like(position))
    return torch.cat([window[:, 1:] + shift[:, None], position[:, None]], dim=1)


@torch.no_grad()
def rollout(
    model,
    window: Tensor,
    batch: Tensor,
    encoding: Tensor,
    n_steps: int,
    escape: float | None = 0.5,
    max_neighbours: int = 400,
    walls: bool = WALLS,
) -> tuple[Tensor, Tensor]:
    """Roll ``n_steps`` frames forward from the (N, C + 1, 2) ``window`` of S states.

    Args:
        model: a :class:`vdgns.models.simulator.Simulator` (uses its statistics and GNS).
        window: positions x_{t-C} .. x_t of every particle.
        batch: (N,) state index of every particle.
        encoding: (S, P) physical encoding of every state.
        n_steps: frames to predict.
        escape: a state whose particles leave the box by more than this (box units) is diverged
            (None: never; a state whose positions become non-finite always is).
        max_neighbours: a state whose particles have more neighbours than this on average has
            collapsed (its graph grows towards N^2 edges) and is diverged too.
        walls: after each predicted step, put particles beyond a wall (``model.stats.bounds``)
            back on it and remove their velocity into it (:func:`wall_boundary`), as the MPM
            solver does; the model's inputs (wall distances included) are built as without.

    Returns:
        positions (n_steps, N, 2) of the predicted frames x_{t+1} .. x_{t+n} (NaN for the frames
        of a state after it diverged; diverged states are no longer simulated), and a (S,) bool
        tensor of diverged states.
    """
    stats = model.stats
    n_states = encoding.shape[0]
    diverged = torch.zeros(n_states, dtype=torch.bool, device=window.device)
    out = torch.full(
        (n_steps, window.shape[0], 2), float("nan"), dtype=window.dtype, device=window.device
    )
    reach = float("inf") if escape is None else escape
    lo, hi = stats.bounds[:, 0] - reach, stats.bounds[:, 1] + reach
    window = window.clone()  # advanced in place below; the caller keeps its own
    alive = torch.arange(window.shape[0], device=window.device)  # nodes still simulated
    with reuse_buffers():  # the GNS's edge buffer is kept from step to step
        for step in range(n_steps):
            if alive.numel() == 0:
                break
            w, b = window[alive], batch[alive]
            graph = build_graph(w, b, stats)
            acc = model.predict_acceleration(graph, encoding)
            pos, vel = semi_implicit_euler(graph.position, graph.velocity, acc)
            if walls:
                pos, vel, contact = wall_boundary(pos, vel, stats.bounds)
            bad_node = ~torch.isfinite(pos).all(1) | (pos < lo).any(1) | (pos > hi).any(1)
            bad = torch.zeros_like(diverged).index_fill_(0, b[bad_node], True)
            degree = torch.bincount(b[graph.edge_index[1]], minlength=n_states)
            size = torch.bincount(b, minlength=n_states).clamp(min=1)
            bad |= degree > max_neighbours * size
            diverged |= bad
            keep = ~diverged[b]
            if walls:
                window[alive] = advance_window(w, pos, vel, contact)
            else:
                window[alive] = torch.cat([w[:, 1:], pos[:, None]], dim=1)
            out[step, alive[keep]] = pos[keep]
            alive = alive[keep]
    return out, diverged
