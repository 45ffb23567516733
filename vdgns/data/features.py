"""Feature construction: velocities, wall distances, edges, normalisation and training noise.

One implementation used by training, evaluation and rollouts alike, so a rollout sees exactly the
features the model was trained on (DeepMind's learning_to_simulate).

Shapes: a batch of S states with N particles in all. ``window`` (N, C + 1, 2) holds the positions
x_{t-C} .. x_t (oldest first) of every particle, ``batch`` (N,) the state each particle belongs to.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from vdgns.data.neighbors import radius_graph
from vdgns.data.schema import MATERIALS


@dataclass
class Stats:
    """Normalisation statistics of the training split (``metadata.json``) and the box geometry."""

    vel_mean: Tensor
    vel_std: Tensor
    acc_mean: Tensor
    acc_std: Tensor
    edge_mean: Tensor
    edge_std: Tensor
    wall_mean: Tensor
    wall_std: Tensor
    bounds: Tensor  # (2, 2): [[x_lo, x_hi], [y_lo, y_hi]]
    radius: float

    @classmethod
    def from_metadata(cls, meta: dict, radius: float | None = None) -> Stats:
        t = {
            k: torch.tensor(meta[k], dtype=torch.float32)
            for k in cls.__dataclass_fields__
            if k in meta
        }
        return cls(
            **{
                k: t[k]
                for k in (
                    "vel_mean",
                    "vel_std",
                    "acc_mean",
                    "acc_std",
                    "edge_mean",
                    "edge_std",
                    "wall_mean",
                    "wall_std",
                    "bounds",
                )
            },
            radius=float(meta["default_connectivity_radius"] if radius is None else radius),
        )

    def to(self, device) -> Stats:
        return Stats(
            **{k: v.to(device) if isinstance(v, Tensor) else v for k, v in vars(self).items()}
        )

    def normalise_acc(self, acc: Tensor) -> Tensor:
        return (acc - self.acc_mean) / self.acc_std

    def denormalise_acc(self, acc: Tensor) -> Tensor:
        return acc * self.acc_std + self.acc_mean


@dataclass
class NoiseConfig:
    """Training noise. ``gaussian``: the paper's i.i.d. noise, std ``edge_std`` on the normalised
    edge attributes and ``velocity_std`` on the velocities (per frame, box units), optionally
    ``wall_std`` on the wall distances (the authors' code). ``random_walk``: DeepMind's random walk on
    the input velocities (std ``random_walk_std`` at the newest one), integrated into the positions
    (:func:`random_walk_noise`), with the target corrected so that the model learns to undo it.

    ``correct_target`` (gaussian only): the target is corrected for the noise of the newest input
    velocity, a_t - n_t, so that the predicted step restores the true velocity x_{t+1} - x_t
    (the random walk's correction applied to the paper's noise); off, as the paper: clean targets,
    which teach the model to ignore velocities smaller than the noise. ``true`` corrects every
    particle's target, a list of materials (e.g. ``[sand, snow]``) only those materials'.

    ``velocity_scale``: per material, a factor on the velocity noise (``velocity_std`` and
    ``random_walk_std``) of that material's particles, e.g. ``{sand: 0.1, snow: 0.1}``; materials
    not named keep the factor 1 (None: every material the same noise, the paper).

    ``clean_fraction``: the share of training states (drawn per state) whose velocities carry no
    noise, so that the model also sees the clean inputs it is evaluated on (0: every state
    noisy, the paper). The edge and wall noise are not affected.
    """

    kind: str = "gaussian"  # "gaussian" | "random_walk" | "none"
    edge_std: float = 0.05
    velocity_std: float = 0.002
    wall_std: float = 0.0
    random_walk_std: float = 6.7e-4
    correct_target: bool | list[str] = False
    velocity_scale: dict[str, float] | None = None
    clean_fraction: float = 0.0

    def __post_init__(self) -> None:
        if not 0.0 <= self.clean_fraction < 1.0:
            raise ValueError(
                f"noise.clean_fraction={self.clean_fraction!r}: the share of states without "
                "velocity noise lies in [0, 1), e.g. 0.25"
            )
        if self.kind not in ("gaussian", "random_walk", "none"):
            raise ValueError(
                f"noise.kind={self.kind!r}: choose 'gaussian', 'random_walk' or 'none'"
            )
        for name, factor in (self.velocity_scale or {}).items():
            if name not in MATERIALS or not factor >= 0:
                raise ValueError(
                    f"noise.velocity_scale={self.velocity_scale!r}: keys must be materials "
                    f"{MATERIALS} and factors >= 0, e.g. {{sand: 0.1}}"
                )
        if not isinstance(self.correct_target, bool) and (
            self.kind != "gaussian"
            or not set(self.correct_target) <= set(MATERIALS)
            or not self.correct_target
        ):
            raise ValueError(
                f"noise.correct_target={self.correct_target!r}: true, false or a non-empty list "
                f"of materials {MATERIALS} (gaussian noise only), e.g. [sand, snow]"
            )

    @property
    def moves_positions(self) -> bool:
        """Whether the noise changes the input positions (and with them the graph's edges):
        the random walk does; the Gaussian noise is on the velocities, walls and edge features."""
        return self.kind == "random_walk"

    def velocity_factor(self, material: Tensor | None, batch: Tensor) -> Tensor | float:
        """(N, 1, 1) velocity-noise factor of each particle, from the class index ``material``
        (S,) of its state ``batch`` (N,); 1.0 without ``velocity_scale``."""
        if not self.velocity_scale:
            return 1.0
        if material is None:
            raise ValueError("noise.velocity_scale needs each state's material: pass material=")
        table = [float(self.velocity_scale.get(name, 1.0)) for name in MATERIALS]
        return _per_particle(table, material, batch)[:, None, None]

    def corrected(self, material: Tensor | None, batch: Tensor) -> Tensor | float:
        """(N, 1) 1 where a particle's target is corrected for its velocity noise, else 0, from
        the class index ``material`` (S,) of its state ``batch`` (N,); a float for every
        particle alike (``correct_target`` true or false)."""
        if isinstance(self.correct_target, bool):
            return float(self.correct_target)
        if material is None:
            raise ValueError("noise.correct_target by material needs each state's material")
        table = [float(name in self.correct_target) for name in MATERIALS]
        return _per_particle(table, material, batch)[:, None]

    def scaled(self, fraction: float) -> NoiseConfig:
        """The same noise with every std multiplied by ``fraction`` (the paper's noise study),
        on every state (``clean_fraction`` is a training option)."""
        return NoiseConfig(
            self.kind,
            self.edge_std * fraction,
            self.velocity_std * fraction,
            self.wall_std * fraction,
            self.random_walk_std * fraction,
            self.correct_target,
            self.velocity_scale,
        )


def _per_particle(table: list[float], material: Tensor, batch: Tensor) -> Tensor:
    """(N,) ``table[m]`` of each particle's material m: the class index ``material`` (S,) of
    its state ``batch`` (N,)."""
    return torch.tensor(table, device=material.device)[material][batch]


@dataclass
class Graph:
    """Model inputs of a batch of states (physical encoding not yet appended)."""

    x: Tensor  # (N, 2C + 4) normalised velocities (newest first) and wall distances
    edge_index: Tensor  # (2, E) senders, receivers
    edge_attr: Tensor  # (E, 3) normalised [|d|, d_x, d_y]
    batch: Tensor  # (N,) state index of every particle
    position: Tensor  # (N, 2) current positions x_t (noisy when noise is on)
    velocity: Tensor  # (N, 2) current velocity x_t - x_{t-1} (noisy when noise is on)
    target: Tensor | None = None  # (N, 2) raw target acceleration (corrected for random-walk noise)


def velocities(window: Tensor) -> Tensor:
    """(N, C, 2) velocities v_t, v_{t-1}, ... (newest first) of a (N, C + 1, 2) window."""
    return (window[:, 1:] - window[:, :-1]).flip(1)


def wall_distances(pos: Tensor, bounds: Tensor, radius: float) -> Tensor:
    """(N, 4) distances to the left, right, bottom, top walls, clipped to [-R, R]."""
    d = torch.stack(
        [
            pos[:, 0] - bounds[0, 0],
            bounds[0, 1] - pos[:, 0],
            pos[:, 1] - bounds[1, 0],
            bounds[1, 1] - pos[:, 1],
        ],
        dim=1,
    )
    return d.clamp(-radius, radius)


def edge_attributes(pos: Tensor, edge_index: Tensor) -> Tensor:
    """(E, 3) raw ``[|d|, d_x, d_y]`` with d = x_receiver - x_sender."""
    d = pos.index_select(0, edge_index[1]) - pos.index_select(0, edge_index[0])
    return torch.cat([d.norm(dim=1, keepdim=True), d], dim=1)


def edge_features(pos: Tensor, edge_index: Tensor, stats: Stats) -> Tensor:
    """(E, 3) normalised edge attributes ``(edge_attributes - edge_mean) / edge_std``; on the
    CPU in one pass of the compiled kernel where it builds (:mod:`vdgns.models.kernels`), the
    same numbers up to the rounding of ``|d|``."""
    from vdgns.models import kernels

    mean, std = stats.edge_mean, stats.edge_std
    if pos.device.type == "cpu" and not pos.requires_grad and pos.shape[1] <= 3:
        op = kernels.edge_features()
        if op is not None and pos.dtype in (torch.float32, torch.float64):
            return op(
                pos.contiguous(),
                edge_index.contiguous(),
                mean.to(pos.dtype).contiguous(),
                std.to(pos.dtype).contiguous(),
            )
    return (edge_attributes(pos, edge_index) - mean) / std


def random_walk_noise(
    window: Tensor, std_last_step: Tensor | float, randn_like=torch.randn_like
) -> Tensor:
    """(N, C + 1, 2) position noise of Sanchez-Gonzalez et al. (2020) for a (N, C + 1, 2) window.

    The C velocities get a random walk: independent steps N(0, (std / sqrt(C))^2), summed from the
    oldest velocity to the newest, so the velocity noise of slot k (1 = oldest) has variance
    k std^2 / C and the newest has std ``std_last_step``. The positions integrate that velocity
    noise, starting from zero noise at the oldest position (learning_to_simulate,
    ``get_random_walk_noise_for_position_sequence``). ``std_last_step``: a float, or (N, 1, 1)
    per particle.
    """
    c = window.shape[1] - 1
    velocity_noise = (randn_like(window[:, 1:]) * (std_last_step / c**0.5)).cumsum(1)
    return torch.cat([torch.zeros_like(window[:, :1]), velocity_noise.cumsum(1)], dim=1)


def build_graph(
    window: Tensor,
    batch: Tensor,
    stats: Stats,
    target: Tensor | None = None,
    noise: NoiseConfig | None = None,
    generator: torch.Generator | None = None,
    material: Tensor | None = None,
    edge_index: Tensor | None = None,
) -> Graph:
    """Graph of a batch of states: edges within R, normalised node and edge features, noise.

    ``target`` is the raw acceleration x_{t+1} - 2 x_t + x_{t-1}; with random-walk noise it is
    corrected so that the model learns to undo the noise (Sanchez-Gonzalez et al. 2020).
    ``material`` (S,): each state's class index, for ``noise.velocity_scale``.
    ``edge_index``: the edges of a graph built before from the same window with noise that
    leaves the positions as they are (none or Gaussian), instead of a new neighbour search.
    """
    noise = noise if noise is not None and noise.kind != "none" else None
    if edge_index is not None and noise is not None and noise.moves_positions:
        raise ValueError(
            f"noise.kind={noise.kind!r} moves the positions, so the edges of another graph of the "
            f"window do not hold: build the graph without edge_index"
        )

    def randn_like(x: Tensor) -> Tensor:
        return torch.randn(x.shape, generator=generator, device=x.device, dtype=x.dtype)

    factor = 1.0 if noise is None else noise.velocity_factor(material, batch)
    if noise is not None and noise.clean_fraction > 0 and batch.numel():
        noisy = torch.rand(int(batch.max()) + 1, generator=generator, device=batch.device)
        factor = factor * (noisy >= noise.clean_fraction)[batch].to(window.dtype)[:, None, None]
    if noise is not None and noise.kind == "random_walk":
        walk = random_walk_noise(window, noise.random_walk_std * factor, randn_like)
        window = window + walk
        if target is not None:  # x_{t+1} + n_t - 2 (x_t + n_t) + (x_{t-1} + n_{t-1})
            target = target - walk[:, -1] + walk[:, -2]
    vel = velocities(window)  # (N, C, 2)
    if noise is not None and noise.kind == "gaussian" and noise.velocity_std > 0:
        vel_noise = randn_like(vel) * (noise.velocity_std * factor)
        vel = vel + vel_noise
        if noise.correct_target and target is not None:  # v_t + n_t + a_t - n_t = v_{t+1}
            target = target - vel_noise[:, 0] * noise.corrected(material, batch)
    pos = window[:, -1].contiguous()
    wall = wall_distances(pos, stats.bounds, stats.radius)
    if noise is not None and noise.kind == "gaussian" and noise.wall_std > 0:
        wall = wall + randn_like(wall) * noise.wall_std
    if edge_index is None:
        edge_index = radius_graph(pos, stats.radius, batch=batch, loop=True)
    edge_attr = edge_features(pos, edge_index, stats)
    if noise is not None and noise.kind == "gaussian" and noise.edge_std > 0:
        edge_attr = edge_attr + randn_like(edge_attr) * noise.edge_std
    x = torch.cat(
        [
            ((vel - stats.vel_mean) / stats.vel_std).flatten(1),
            (wall - stats.wall_mean) / stats.wall_std,
        ],
        dim=1,
    )
    return Graph(
        x=x,
        edge_index=edge_index,
        edge_attr=edge_attr,
        batch=batch,
        position=pos,
        velocity=vel[:, 0],
        target=target,
    )


def mirror_graph(graph: Graph, stats: Stats) -> Graph:
    """``graph`` mirrored left-right about the middle of the box (x -> x_lo + x_hi - x), built
    from its features: the x components of the velocities and edge vectors change sign, the
    left and right wall distances swap; the edges stay (mirroring keeps every distance). The
    same features as :func:`build_graph` of the mirrored window. The box and gravity are
    mirror-symmetric, so the mirrored state is as physical as the original."""
    c = (graph.x.shape[1] - 4) // 2
    x = graph.x.clone()
    mean, std = stats.vel_mean[0], stats.vel_std[0]
    x[:, 0 : 2 * c : 2] = -x[:, 0 : 2 * c : 2] - 2 * mean / std  # (-v - m) / s
    wm, ws = stats.wall_mean, stats.wall_std
    left, right = 2 * c, 2 * c + 1
    raw_left, raw_right = graph.x[:, left] * ws[0] + wm[0], graph.x[:, right] * ws[1] + wm[1]
    x[:, left], x[:, right] = (raw_right - wm[0]) / ws[0], (raw_left - wm[1]) / ws[1]
    edge_attr = graph.edge_attr.clone()
    edge_attr[:, 1] = -edge_attr[:, 1] - 2 * stats.edge_mean[1] / stats.edge_std[1]
    position = graph.position.clone()
    position[:, 0] = stats.bounds[0].sum() - position[:, 0]
    velocity = graph.velocity * graph.velocity.new_tensor([-1.0, 1.0])
    target = None if graph.target is None else graph.target * graph.target.new_tensor([-1.0, 1.0])
    return Graph(x, graph.edge_index, edge_attr, graph.batch, position, velocity, target)


def node_feature_size(history: int) -> int:
    """Size of ``Graph.x``: 2 C velocities + 4 wall distances."""
    return 2 * history + 4
