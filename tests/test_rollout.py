"""Rollouts: the walls in the integrator (by hand, with a constant-acceleration model, and on the
real GNS path with a model trained a few steps on the tiny data), the fast inference path against
the reference layers, the rollout diagnostics, and graphs built from the model's own
normalisation statistics."""

from __future__ import annotations

import copy
from dataclasses import replace

import lightning as L
import numpy as np
import pytest
import torch

from tests.conftest import trained_briefly
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.features import NoiseConfig, Stats, build_graph, velocities
from vdgns.evaluation import metrics, studies
from vdgns.models import factored
from vdgns.models.rollout import advance_window, rollout, wall_boundary
from vdgns.models.simulator import Baseline
from vdgns.models.sparse import edge_plan

BOUNDS = torch.tensor([[0.0625, 0.9375], [0.0625, 0.9375]])


@pytest.fixture(scope="module")
def dm(tiny_data) -> VideoStateDataModule:
    return VideoStateDataModule(root=str(tiny_data), batch_size=8)


@pytest.fixture(scope="module")
def baseline(dm) -> Baseline:
    """A baseline trained for a few steps (real Trainer, no logger)."""
    return trained_briefly(Baseline, dm).eval()


class ConstantAcceleration(torch.nn.Module):
    """Stands in for the GNS in the integrator test only: every particle accelerates by ``acc``."""

    def __init__(self, acc, stats: Stats) -> None:
        super().__init__()
        self.acc, self.stats = torch.tensor(acc), stats

    def predict_acceleration(self, graph, encoding):
        return self.acc.expand(len(graph.position), 2)


def test_wall_boundary_by_hand():
    pos = torch.tensor([[0.5, 0.05], [0.95, 0.5], [0.5, 0.5], [0.02, 0.97]])
    vel = torch.tensor([[0.01, -0.02], [0.03, 0.01], [-0.01, -0.01], [0.004, -0.001]])
    p, v, contact = wall_boundary(pos, vel, BOUNDS)
    expected_pos = [[0.5, 0.0625], [0.9375, 0.5], [0.5, 0.5], [0.0625, 0.9375]]
    torch.testing.assert_close(p, torch.tensor(expected_pos))
    # only the velocity into the wall goes: the floor's -y, the right wall's +x; a particle
    # beyond the left wall moving back in keeps its +x, one above the top moving down its -y
    expected_vel = [[0.01, 0.0], [0.0, 0.01], [-0.01, -0.01], [0.004, -0.001]]
    torch.testing.assert_close(v, torch.tensor(expected_vel))
    assert contact.tolist() == [[False, True], [True, False], [False, False], [True, True]]


def test_advance_window_keeps_the_older_velocities():
    window = torch.tensor([[[0.5, 0.10], [0.5, 0.09], [0.51, 0.07], [0.52, 0.064]]])  # (1, 4, 2)
    pos, vel, contact = wall_boundary(
        torch.tensor([[0.53, 0.055]]), torch.tensor([[0.01, -0.009]]), BOUNDS
    )
    nxt = advance_window(window, pos, vel, contact)
    v_new, v_old = velocities(nxt), velocities(window)
    torch.testing.assert_close(nxt[:, -1], torch.tensor([[0.53, 0.0625]]))
    torch.testing.assert_close(v_new[:, 0], torch.tensor([[0.01, 0.0]]))  # the wall's velocity
    torch.testing.assert_close(v_new[:, 1:], v_old[:, :2])  # the older ones as they were
    # no contact: the window is shifted and nothing else moves, bit for bit
    free = advance_window(window, pos, vel, torch.zeros_like(contact))
    assert torch.equal(free, torch.cat([window[:, 1:], pos[:, None]], dim=1))


def test_walls_stop_a_falling_particle(dm):
    """Constant gravity-like acceleration: with walls the particles land on the floor and stay
    there with zero vertical velocity; the bare integrator lets them fall through."""
    stats = dm.stats
    g = 1e-3  # box units per frame^2
    model = ConstantAcceleration([0.0, -g], stats)
    start = torch.tensor([[0.3, 0.2], [0.6, 0.4]])
    drift = torch.tensor([[0.002, 0.0], [-0.001, 0.0]])  # horizontal velocity, kept throughout
    window = torch.stack([start - (3 - i) * drift for i in range(4)], dim=1)  # (2, 4, 2)
    batch = torch.zeros(2, dtype=torch.long)
    n = 60
    free, _ = rollout(model, window, batch, torch.zeros(1, 4), n, escape=None, walls=False)
    walled, diverged = rollout(model, window, batch, torch.zeros(1, 4), n, walls=True)
    assert not diverged.any()
    t = torch.arange(1, n + 1, dtype=torch.float32)[:, None]
    # the bare integrator is x_t = x_0 + v t - g t (t + 1) / 2 (semi-implicit Euler)
    expected_y = start[:, 1] - g * t * (t + 1) / 2
    torch.testing.assert_close(free[..., 1], expected_y, atol=5e-5, rtol=0)  # float32 sums
    assert (free[-1, :, 1] < stats.bounds[1, 0]).all()
    lo = stats.bounds[1, 0]
    assert (walled[..., 1] >= lo).all()
    landed = walled[:, :, 1] == lo
    first = landed.float().argmax(0)
    for k in range(2):  # before the floor the same path; after, on the floor for good
        torch.testing.assert_close(walled[: first[k], k], free[: first[k], k])
        assert landed[first[k] :, k].all()
    # horizontal motion goes on untouched by the floor
    torch.testing.assert_close(walled[..., 0], free[..., 0])


def test_walls_on_the_gns_path(baseline, dm):
    """The real model, accelerations made 1e4 times too large: without walls the particles
    leave the box; with walls none is outside, at every frame, and the diagnostics say so."""
    wild = copy.deepcopy(baseline)
    wild.acc_std.mul_(1e4)
    free = studies.rollouts(wild, dm, steps=20, frame_stride=5, keep=8, walls=False)
    walled = studies.rollouts(wild, dm, steps=20, frame_stride=5, keep=8, walls=True)
    assert not free.walls and walled.walls
    assert free.outside[:, -1].max() > 0.5
    assert np.all(walled.outside == 0)
    for s in walled.diagnostics["outside"].values():
        np.testing.assert_array_equal(s["mean"], 0.0)
    lo, hi = wild.stats.bounds[:, 0].numpy(), wild.stats.bounds[:, 1].numpy()
    for a in walled.animations:
        assert ((a["pred"] >= lo) & (a["pred"] <= hi)).all()
    # the first step is the model's own where no particle reaches a wall
    calm_free = studies.rollouts(baseline, dm, steps=3, keep=8, walls=False)
    calm = studies.rollouts(baseline, dm, steps=3, keep=8, walls=True)
    for a, b in zip(calm_free.animations, calm.animations):
        inside = ((a["pred"][0] > lo) & (a["pred"][0] < hi)).all(1)
        np.testing.assert_array_equal(a["pred"][0][inside], b["pred"][0][inside])


def test_a_mirror_averaged_rollout_is_the_mirror_of_the_mirrored_rollout(baseline, dm):
    """With ``model.mirror_average`` the rollout (walls in the integrator) from a mirrored
    window is, step after step, the mirror of the rollout from the window; the model trained
    a few steps without the option is not, and the option leaves its weights alone."""
    from vdgns.resting import _windows

    ds = dm.dataset("test")
    trajs = list(range(min(4, ds.n_traj)))
    window, batch, _ = _windows(ds, trajs, 150, ds.history)
    code = baseline.material_code(torch.as_tensor(ds.material_index[trajs]))
    centre = float(baseline.stats.bounds[0].sum())

    def mirrored(x):
        x = x.clone()
        x[..., 0] = centre - x[..., 0]
        return x

    model = copy.deepcopy(baseline)
    runs = {}
    for option in (False, True):
        model.hparams.mirror_average = option
        with torch.no_grad():
            pred, _ = rollout(model, window, batch, code, 30, escape=None, walls=True)
            pred_m, _ = rollout(model, mirrored(window), batch, code, 30, escape=None, walls=True)
        runs[option] = (pred, mirrored(pred_m))
    gap = {k: (b - p).abs().amax(dim=(1, 2)) for k, (p, b) in runs.items()}  # (steps,)
    assert gap[True][0] < 1e-6  # the float rounding of the mirrored positions, integrated
    assert (gap[True] < 1e-3 * gap[False]).all()
    for a, b in zip(model.state_dict().values(), baseline.state_dict().values()):
        assert torch.equal(a, b)


def test_rollout_diagnostics(baseline, dm):
    res = studies.rollouts(baseline, dm, steps=12, frame_stride=5, keep=8, walls=False)
    ds = dm.dataset("test")
    assert res.outside.shape == res.height_error.shape == res.curves.shape
    box = baseline.stats.bounds.numpy()
    frames = [0, 5, 10, 11]
    for r, a in enumerate(res.animations):
        pred, true = a["pred"][frames], a["true"][frames]
        out = ((pred < box[:, 0]) | (pred > box[:, 1])).any(2).mean(1)
        np.testing.assert_allclose(res.outside[r], out)
        np.testing.assert_allclose(
            res.height_error[r],
            pred[..., 1].astype(float).mean(1) - true[..., 1].astype(float).mean(1),
            rtol=1e-9,
        )
    for key in ("outside", "height_error"):
        summary = res.diagnostics[key]
        assert sum(s["count"] for s in summary.values()) == ds.n_traj
        for m, s in summary.items():
            sel = np.array([metrics.material_name(int(i)) == m for i in res.material])
            values = res.outside if key == "outside" else res.height_error
            np.testing.assert_allclose(s["mean"], values[sel].mean(0))
    table = metrics.rollout_table_markdown(res.time, res.summary, res.diagnostics, at=(1.06, 9))
    assert "t = 1.06 s" in table and "t = 1.12 s" in table and table.count("| water |") == 3


def _test_windows(dm) -> tuple[torch.Tensor, torch.Tensor]:
    """The windows at the rollout start of every test trajectory, as one batch."""
    ds = dm.dataset("test")
    t0, c = dm.hparams.first_frame, dm.hparams.history
    windows = [
        torch.from_numpy(ds.read_positions(k, slice(t0 - c, t0 + 1))) for k in range(ds.n_traj)
    ]
    sizes = torch.tensor([w.shape[1] for w in windows])
    window = torch.cat(windows, dim=1).transpose(0, 1).contiguous()
    return window, torch.repeat_interleave(torch.arange(ds.n_traj), sizes)


def test_rollout_in_runs_equals_the_reference_layers(baseline, dm):
    """Every tiny test trajectory in one rollout (~39 k edges per step) gives the same positions
    through the compiled edge kernel (where it builds), the run path (five runs of RUN_EDGES
    edges, its buffer kept between steps), the whole-tensor fast path and the reference layers
    (GNS.fast False), to float tolerance."""
    window, batch = _test_windows(dm)
    graph = build_graph(window, batch, baseline.stats)
    plan = edge_plan(graph.edge_index, len(batch), torch.float32)
    assert len(plan.runs(factored.RUN_EDGES)) >= 4
    encoding = baseline.material_code(torch.from_numpy(dm.dataset("test").material_index))
    model = copy.deepcopy(baseline)
    paths = {}
    for name, fast, in_runs, kernel in [
        ("kernel", True, True, True),
        ("runs", True, True, False),
        ("whole", True, False, False),
        ("ref", False, False, False),
    ]:
        model.gns.fast, model.gns.in_runs, model.gns.kernel = fast, in_runs, kernel
        paths[name] = rollout(model, window, batch, encoding, 20)
    pos, diverged = paths["runs"]
    assert not diverged.any() and torch.isfinite(pos).all()
    assert (pos[-1] - window[:, -1]).abs().max() > 1e-3  # the particles moved
    for name in ("kernel", "whole", "ref"):
        torch.testing.assert_close(pos, paths[name][0], atol=2e-6, rtol=0, msg=name)
        assert torch.equal(diverged, paths[name][1])


def _other_stats(stats: Stats) -> Stats:
    """Statistics of 'another data set': every mean shifted, every std doubled."""
    return replace(
        stats,
        **{
            f"{n}_{s}": getattr(stats, f"{n}_{s}") * (2.0 if s == "std" else 1.0)
            + (0.01 if s == "mean" else 0.0)
            for n in ("vel", "acc", "edge", "wall")
            for s in ("mean", "std")
        },
    )


def test_graphs_use_the_models_statistics(baseline, tiny_data, dm):
    """A data module whose metadata differs from the model's: one-step MSE, rollouts and the
    training batches are built with the model's statistics, not the data module's."""
    other = VideoStateDataModule(root=str(tiny_data), batch_size=8, noise=NoiseConfig(kind="none"))
    other.stats = _other_stats(dm.stats)
    assert not torch.equal(other.stats.vel_std, baseline.stats.vel_std)
    a = studies.one_step(baseline, dm, state_stride=40)
    b = studies.one_step(baseline, other, state_stride=40)
    np.testing.assert_array_equal(a.mse, b.mse)
    ra = studies.rollouts(baseline, dm, steps=5, keep=2)
    rb = studies.rollouts(baseline, other, steps=5, keep=2)
    np.testing.assert_array_equal(ra.curves, rb.curves)
    # training (and validation) batches: their normalised velocities are the model's z-scores
    model = copy.deepcopy(baseline).train()
    seen: list[tuple[torch.Tensor, torch.Tensor]] = []

    class Record(L.Callback):
        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx):
            seen.append((batch.graph.x[:, :2].clone(), batch.graph.velocity.clone()))

    L.Trainer(
        max_steps=2,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        callbacks=[Record()],
    ).fit(model, datamodule=other)
    assert len(seen) == 2
    mine = model.stats
    for x, v in seen:
        torch.testing.assert_close(x, (v - mine.vel_mean) / mine.vel_std)
    torch.testing.assert_close(model.vel_std, baseline.vel_std)  # the model kept its own


class Damped(ConstantAcceleration):
    """Stops every particle in one step (a = -v): a pile that stays exactly where it is."""

    takes_video = False  # P is the one-hot class, as the baseline's

    def __init__(self, stats: Stats) -> None:
        super().__init__([0.0, 0.0], stats)
        self.dummy = torch.nn.Parameter(torch.zeros(1))

    def predict_acceleration(self, graph, encoding):
        return -graph.velocity

    def material_code(self, material):
        return torch.nn.functional.one_hot(material, 4).float()


class Falling(Damped):
    """Falls at a constant acceleration whatever its inputs."""

    def predict_acceleration(self, graph, encoding):
        return torch.tensor([0.0, -5e-3]).expand(len(graph.position), 2)


def test_resting_pile_check(baseline, dm):
    """The check runs on the tiny data with the trained model; its tolerance is the solver's own
    motion times the factor; a model that holds the pile passes, one that lets it fall fails."""
    from vdgns import resting

    ds = dm.dataset("test")
    start, steps = 300, 10
    res = resting.resting_pile(baseline, dm, "sand", start=start, steps=steps, rest_speed=1e-3)
    assert res.names and len(res.solver_motion) == len(res.names)
    solver = []
    for name in res.names:
        p = ds.file[name]["position"][start:]
        solver.append(np.linalg.norm(p - p[0], axis=2).max())
    np.testing.assert_allclose(res.solver_motion, solver)
    assert res.tolerance == pytest.approx(resting.TOLERANCE_FACTOR * max(solver))
    for key in ("walls", "no_walls"):
        assert res.model_motion[key].shape == (len(res.names),)
        np.testing.assert_array_equal(res.passed[key], res.model_motion[key] <= res.tolerance)
    assert set(res.probe) >= {"rest", "pressed", "down_0.001"}
    assert "| sand |" in resting.to_markdown([res])
    held = resting.resting_pile(Damped(dm.stats), dm, "sand", start=start, steps=steps,
                                rest_speed=1e-3)  # fmt: skip
    assert held.passed["walls"].all() and held.passed["no_walls"].all()
    assert held.probe["down_0.001"] == pytest.approx(1e-3, abs=1e-4)  # stops it (+ its own v)
    fell = resting.resting_pile(Falling(dm.stats), dm, "sand", start=start, steps=steps,
                                rest_speed=1e-3)  # fmt: skip
    assert not fell.passed["no_walls"].any()
    assert (fell.height_change["no_walls"] < 0).all()
    with pytest.raises(ValueError, match="at rest"):
        resting.resting_pile(baseline, dm, "sand", start=start, rest_speed=0.0)


def test_the_resting_check_on_mirrored_piles(baseline, dm):
    """``mirrored``: the same piles' mirror images, the solver's motion (a distance) unchanged;
    a mirror-averaged model moves each mirrored pile as far as the pile itself, the model
    without the option does not."""
    from vdgns import resting

    model = copy.deepcopy(baseline)
    kw = dict(start=300, steps=10, rest_speed=1e-3)
    motion = {}
    for option in (False, True):
        model.hparams.mirror_average = option
        res = [resting.resting_pile(model, dm, "sand", mirrored=m, **kw) for m in (False, True)]
        assert res[0].names == res[1].names
        np.testing.assert_array_equal(res[0].solver_motion, res[1].solver_motion)
        motion[option] = [r.model_motion["walls"] for r in res]
    np.testing.assert_allclose(*motion[True], rtol=1e-3, atol=1e-7)
    assert (
        np.abs(motion[False][0] - motion[False][1]).max()
        > 1e3 * np.abs(motion[True][0] - motion[True][1]).max()
    )
