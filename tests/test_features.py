"""Graph features on the real tiny data set: ``build_graph`` with Gaussian and random-walk
noise (``NoiseConfig``, the target corrected), the normalisation, and the torch features
against the numpy ones the statistics are computed with."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from vdgns.data import schema
from vdgns.data.dataset import collate
from vdgns.data.features import NoiseConfig, build_graph, mirror_graph
from vdgns.data.statistics import edge_attributes_np
from vdgns.models import semi_implicit_euler


def test_random_walk_noise_corrects_the_target(dm):
    ds = dm.dataset("train")
    raw = collate([ds[i * ds.n_traj] for i in range(4)])
    noise = NoiseConfig(kind="random_walk", random_walk_std=1e-3)
    g = build_graph(
        raw["window"],
        raw["batch"],
        dm.stats,
        raw["target"],
        noise,
        torch.Generator().manual_seed(0),
    )
    # DeepMind's correction: integrating the corrected target from the noisy state moves each
    # particle by its true displacement x_{t+1} - x_t (the target is x_{t+1} + noise of x_t)
    nxt, _ = semi_implicit_euler(g.position, g.velocity, g.target)
    w = raw["window"]
    true_step = (w[:, -1] - w[:, -2]) + raw["target"]
    torch.testing.assert_close(nxt - g.position, true_step, atol=1e-6, rtol=0)
    assert not torch.allclose(g.position, raw["window"][:, -1])


def test_random_walk_noise_is_deepminds(dm):
    """Sanchez-Gonzalez et al.: a random walk on the C velocities (per-step std std / sqrt(C)),
    integrated into the positions from zero noise at the oldest one, and the target corrected."""
    n, c, std = 40_000, 3, 1e-3
    # particles at rest, 1 box apart (no edges but self-loops): every input velocity is pure noise
    # (float64: float32 would round the noise away at coordinates up to 4e4)
    base = torch.stack(
        [torch.arange(n, dtype=torch.float64), torch.zeros(n, dtype=torch.float64)], 1
    )
    window = base[:, None].repeat(1, c + 1, 1)
    noise = NoiseConfig(kind="random_walk", random_walk_std=std)
    stats = dm.stats
    g = build_graph(
        window,
        torch.zeros(n, dtype=torch.long),
        stats,
        torch.zeros(n, 2, dtype=torch.float64),
        noise,
        torch.Generator().manual_seed(0),
    )
    vel = (g.x[:, : 2 * c].view(n, c, 2) * stats.vel_std + stats.vel_mean).double()  # newest first
    for j in range(c):  # slot k = c - j counted from the oldest: variance k std^2 / C
        expected = std * ((c - j) / c) ** 0.5
        assert abs(vel[:, j].std().item() / expected - 1) < 0.02, (j, vel[:, j].std().item())
    # a walk, not independent draws: the newest and the oldest velocity share the first step
    cov = (vel[:, 0] * vel[:, c - 1]).mean().item()
    assert abs(cov / (std**2 / c) - 1) < 0.05
    # the last position's noise: sum over the C velocities of the walk, variance std^2/C sum k^2
    pos_noise = (g.position - base).double()
    expected_var = std**2 / c * sum(k * k for k in range(1, c + 1))
    assert abs(pos_noise.var().item() / expected_var - 1) < 0.03
    # the corrected target undoes the velocity noise: the step it integrates to from the noisy
    # state is the true one, x_{t+1} - x_t = 0 (the target is x_{t+1} plus the noise of x_t)
    nxt, new_velocity = semi_implicit_euler(g.position, g.velocity, g.target)
    torch.testing.assert_close(new_velocity, torch.zeros_like(base), atol=1e-10, rtol=0)
    torch.testing.assert_close(nxt, g.position, atol=1e-10, rtol=0)
    torch.testing.assert_close(g.velocity, vel[:, 0], atol=1e-9, rtol=1e-5)


def test_gaussian_noise_with_corrected_target(dm):
    """``correct_target``: the paper's velocity noise, the target corrected so that the step
    integrated from the noisy velocity is the true one; off (the paper's), the target is clean."""
    ds = dm.dataset("train")
    raw = collate([ds[i * ds.n_traj] for i in range(4)])
    w = raw["window"]
    true_step = (w[:, -1] - w[:, -2]) + raw["target"]
    for correct in (True, False):
        noise = NoiseConfig(kind="gaussian", correct_target=correct)
        g = build_graph(
            w, raw["batch"], dm.stats, raw["target"], noise, torch.Generator().manual_seed(0)
        )
        assert not torch.allclose(g.velocity, w[:, -1] - w[:, -2])  # the velocity is noisy
        nxt, _ = semi_implicit_euler(g.position, g.velocity, g.target)
        if correct:
            torch.testing.assert_close(nxt - g.position, true_step, atol=1e-6, rtol=0)
        else:
            assert torch.equal(g.target, raw["target"])
    assert NoiseConfig(correct_target=True).scaled(0.5).correct_target


def test_a_graphs_edges_serve_the_same_window_under_gaussian_noise(dm):
    """``edge_index=``: a graph built with the edges of another graph of the same window (the
    noise study's levels) equals the one with its own neighbour search where the noise leaves
    the positions (Gaussian), draw for draw; the random walk moves them and is refused."""
    ds = dm.dataset("test")
    raw = collate([ds[i * 7] for i in range(6)])
    clean = build_graph(raw["window"], raw["batch"], dm.stats, raw["target"])
    noise = NoiseConfig(kind="gaussian", edge_std=0.05, wall_std=0.01)
    own = build_graph(
        raw["window"],
        raw["batch"],
        dm.stats,
        raw["target"],
        noise,
        torch.Generator().manual_seed(3),
    )
    given = build_graph(
        raw["window"],
        raw["batch"],
        dm.stats,
        raw["target"],
        noise,
        torch.Generator().manual_seed(3),
        edge_index=clean.edge_index,
    )
    assert not torch.equal(own.edge_attr, clean.edge_attr)  # the edge features are noisy
    for name in ("x", "edge_index", "edge_attr", "target", "velocity", "position"):
        assert torch.equal(getattr(own, name), getattr(given, name)), name
    walk = NoiseConfig(kind="random_walk")
    assert walk.moves_positions and not noise.moves_positions
    with pytest.raises(ValueError, match="random_walk.*edge_index"):
        build_graph(
            raw["window"], raw["batch"], dm.stats, raw["target"], walk, edge_index=clean.edge_index
        )


@pytest.mark.parametrize("kind", ["gaussian", "random_walk"])
def test_velocity_noise_scaled_per_material(dm, kind):
    """``velocity_scale``: the velocity noise of a material's particles is multiplied by its factor
    (0: none), the other materials' noise is the same draw as without it; bad keys are refused."""
    ds = dm.dataset("train")
    first = [int(np.flatnonzero(ds.material_index == k)[0]) for k in range(len(schema.MATERIALS))]
    raw = collate([ds[k * len(ds.frames) * ds.n_traj] for k in first])  # one state per material
    w, b, material = raw["window"], raw["batch"], raw["material"]
    clean = build_graph(w, b, dm.stats, raw["target"])

    def velocity_noise(scale):
        noise = NoiseConfig(kind=kind, edge_std=0.0, velocity_scale=scale)
        g = build_graph(
            w, b, dm.stats, raw["target"], noise, torch.Generator().manual_seed(0), material
        )
        return g.x[:, : 2 * ds.history] - clean.x[:, : 2 * ds.history]

    full, scaled = velocity_noise(None), velocity_noise({"sand": 0.0, "snow": 0.5})
    particle_material = material[b]
    for k, name in enumerate(schema.MATERIALS):
        sel = particle_material == k
        assert sel.any() and full[sel].abs().max() > 0
        factor = {"sand": 0.0, "snow": 0.5}.get(name, 1.0)
        # random walk: the noise enters through positions ~0.5, float32 rounding ~1e-4 of the noise
        tol = 1e-3 * float(full.abs().max())
        torch.testing.assert_close(scaled[sel], factor * full[sel], atol=tol, rtol=0)
    assert NoiseConfig(velocity_scale={"snow": 0.5}).scaled(0.1).velocity_scale == {"snow": 0.5}
    with pytest.raises(ValueError, match="needs each state's material"):
        build_graph(w, b, dm.stats, raw["target"], NoiseConfig(velocity_scale={"sand": 0.1}))
    with pytest.raises(ValueError, match="velocity_scale.*materials"):
        NoiseConfig(velocity_scale={"gravel": 0.5})
    with pytest.raises(ValueError, match="velocity_scale"):
        NoiseConfig(velocity_scale={"sand": -1.0})


def test_target_corrected_per_material(dm):
    """``correct_target: [sand, snow]``: those materials' targets are corrected (the integrated
    step is the true one), the others' stay clean; the same noise draw as ``true``; a list
    outside the materials, empty, or with the random walk is refused."""
    ds = dm.dataset("train")
    first = [int(np.flatnonzero(ds.material_index == k)[0]) for k in range(len(schema.MATERIALS))]
    raw = collate([ds[k * len(ds.frames) * ds.n_traj] for k in first])  # one state per material
    w, b, material, target = raw["window"], raw["batch"], raw["material"], raw["target"]
    true_step = (w[:, -1] - w[:, -2]) + target

    def graph(correct):
        noise = NoiseConfig(kind="gaussian", correct_target=correct)
        return build_graph(
            w, b, dm.stats, target, noise, torch.Generator().manual_seed(0), material
        )

    some, every = graph(["sand", "snow"]), graph(True)
    assert torch.equal(some.velocity, every.velocity)  # the same noisy inputs
    nxt, _ = semi_implicit_euler(some.position, some.velocity, some.target)
    particle_material = material[b]
    for k, name in enumerate(schema.MATERIALS):
        sel = particle_material == k
        if name in ("sand", "snow"):
            torch.testing.assert_close(
                (nxt - some.position)[sel], true_step[sel], atol=1e-6, rtol=0
            )
            assert torch.equal(some.target[sel], every.target[sel])
        else:
            assert torch.equal(some.target[sel], target[sel])
    with pytest.raises(ValueError, match="needs each state's material"):
        build_graph(w, b, dm.stats, target, NoiseConfig(correct_target=["sand"]))
    for bad in (["gravel"], []):
        with pytest.raises(ValueError, match="correct_target"):
            NoiseConfig(correct_target=bad)
    with pytest.raises(ValueError, match="gaussian"):
        NoiseConfig(kind="random_walk", correct_target=["sand"])
    assert NoiseConfig(correct_target=["sand"]).scaled(0.5).correct_target == ["sand"]


def test_normalisation(dm):
    stats = dm.stats
    a = torch.randn(100, 2) * 1e-3
    torch.testing.assert_close(stats.denormalise_acc(stats.normalise_acc(a)), a)
    # z-scored features of clean training states have mean ~0 and std ~1
    ds = dm.dataset("train")
    idx = np.random.default_rng(0).choice(len(ds), 64, replace=False)
    raw = collate([ds[int(i) * ds.n_traj] for i in idx])
    g = build_graph(raw["window"], raw["batch"], stats, raw["target"])
    feats = torch.cat([g.x[:, :6].reshape(-1, 2)])
    assert feats.mean(0).abs().max() < 0.5 and (feats.std(0) - 1).abs().max() < 0.5
    e = g.edge_attr
    assert e.mean(0).abs().max() < 0.3 and (e.std(0) - 1).abs().max() < 0.3
    # the torch edge features equal the numpy ones the statistics were computed with
    pos = raw["window"][raw["batch"] == 0, -1].double().numpy()
    ref = edge_attributes_np(pos, stats.radius)
    ours = (g.edge_attr[: len(ref)] * stats.edge_std + stats.edge_mean).double().numpy()
    np.testing.assert_allclose(np.sort(ours[:, 0]), np.sort(ref[:, 0]), atol=1e-5)


def test_statistics_features_equal_the_models_on_many_states(dm):
    """The normalisation statistics (``vdgns.data.statistics``, numpy, in the generator) are
    computed from the same features the model is fed (``build_graph``, torch): velocities, wall
    distances and every edge attribute agree on states of every training trajectory."""
    from vdgns.data.statistics import wall_distances_np

    stats, ds = dm.stats, dm.dataset("train")
    c = ds.history
    bounds = stats.bounds.double().numpy()
    for k in range(ds.n_traj):
        for t in ds.frames[:: max(1, len(ds.frames) // 3)]:
            window = ds.read_window(k, int(t))[:-1].astype(np.float64)  # x_{t-C} .. x_t
            raw = collate([ds.sample(ds.read_window(k, int(t)), k, int(t), k)])
            g = build_graph(raw["window"].double(), raw["batch"], stats.to(torch.float64))
            vel = (
                g.x[:, : 2 * c].reshape(-1, c, 2) * stats.vel_std.double() + stats.vel_mean.double()
            )
            np.testing.assert_allclose(
                vel.numpy(), np.diff(window, axis=0)[::-1].transpose(1, 0, 2), atol=1e-9
            )
            wall = g.x[:, 2 * c :] * stats.wall_std.double() + stats.wall_mean.double()
            np.testing.assert_allclose(
                wall.numpy(), wall_distances_np(window[-1], bounds, stats.radius), atol=1e-9
            )
            edges = g.edge_attr * stats.edge_std.double() + stats.edge_mean.double()
            ref = edge_attributes_np(window[-1], stats.radius)
            assert len(edges) == len(ref), (k, t)
            order = np.lexsort(ref.T[::-1])
            ours = edges.numpy()
            np.testing.assert_allclose(ours[np.lexsort(ours.T[::-1])], ref[order], atol=1e-9)


@pytest.mark.parametrize("kind", ["gaussian", "random_walk"])
def test_clean_fraction_leaves_whole_states_without_velocity_noise(dm, kind):
    """``clean_fraction``: about that share of the states (drawn per state) have the clean
    velocities and targets, every particle of the others is noisy (and, corrected, its target);
    the noise study's ``scaled`` noise is on every state; a share outside [0, 1) is refused."""
    ds = dm.dataset("train")
    raw = collate([ds[i] for i in range(0, len(ds), len(ds) // 80)][:80])
    w, b, material, target = raw["window"], raw["batch"], raw["material"], raw["target"]
    clean = build_graph(w, b, dm.stats, target)
    noise = NoiseConfig(
        kind=kind, edge_std=0.0, correct_target=kind == "gaussian", clean_fraction=0.25
    )
    g = build_graph(w, b, dm.stats, target, noise, torch.Generator().manual_seed(0), material)
    moved = ((g.x - clean.x).abs().amax(1) > 0) | ((g.target - clean.target).abs().amax(1) > 0)
    per_state = torch.zeros(len(raw["material"]), dtype=torch.long).index_add_(0, b, moved.long())
    size = torch.bincount(b)
    assert bool(((per_state == 0) | (per_state == size)).all())  # whole states, clean or noisy
    share = float((per_state == 0).float().mean())
    assert 0.08 <= share <= 0.45, share  # 80 states, each clean with probability 0.25
    assert NoiseConfig(clean_fraction=0.25).scaled(0.5).clean_fraction == 0.0
    for bad in (1.0, -0.1):
        with pytest.raises(ValueError, match="clean_fraction"):
            NoiseConfig(clean_fraction=bad)


def test_mirror_graph_is_the_graph_of_the_mirrored_window(dm):
    """``mirror_graph`` (features only) equals ``build_graph`` of the window mirrored about the
    middle of the box, x -> x_lo + x_hi - x: velocities, wall distances (left and right
    swapped), edge vectors, positions and targets; mirroring twice gives the graph back."""
    ds = dm.dataset("train")
    raw = collate([ds[i * ds.n_traj + i] for i in range(0, len(ds), len(ds) // 6)])
    stats = dm.stats.to(torch.float64)
    window, target = raw["window"].double(), raw["target"].double()
    g = build_graph(window, raw["batch"], stats, target)
    mirrored = window.clone()
    mirrored[..., 0] = stats.bounds[0].sum() - mirrored[..., 0]
    flip = torch.tensor([-1.0, 1.0], dtype=torch.float64)
    ref = build_graph(mirrored, raw["batch"], stats, target * flip, edge_index=g.edge_index)
    ours = mirror_graph(g, stats)
    for name in ("x", "edge_attr", "position", "velocity", "target"):
        torch.testing.assert_close(getattr(ours, name), getattr(ref, name), atol=1e-9, rtol=0)
    assert not torch.allclose(ours.x, g.x)  # the states are not symmetric themselves
    back = mirror_graph(ours, stats)
    torch.testing.assert_close(back.x, g.x, atol=1e-9, rtol=0)
    torch.testing.assert_close(back.edge_attr, g.edge_attr, atol=1e-9, rtol=0)
