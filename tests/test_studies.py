"""vdgns.evaluation.studies on the real tiny data set with VDGNS and baseline models trained a few steps:
shapes and keys of every result, batching against one-state graphs, rollouts against a
hand-made first step, divergence counted, the linearity matrix, the noise study."""

from __future__ import annotations

import contextlib
import copy

import numpy as np
import pytest
import torch

from tests.conftest import trained_briefly
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.dataset import collate
from vdgns.data.features import build_graph
from vdgns.data.schema import MATERIALS
from vdgns.evaluation import metrics, studies
from vdgns.models import semi_implicit_euler
from vdgns.models.simulator import VDGNS, Baseline
from vdgns.models.sparse import SPARSE_MIN_EDGES


@pytest.fixture(scope="module")
def dm(tiny_data) -> VideoStateDataModule:
    return VideoStateDataModule(root=str(tiny_data), batch_size=8)


@pytest.fixture(scope="module")
def models(dm) -> dict:
    """A VDGNS and a baseline trained for a few steps (real Trainer, no logger)."""
    return {cls.model_name: trained_briefly(cls, dm) for cls in (VDGNS, Baseline)}


@pytest.mark.parametrize("name", ["vdgns", "baseline"])
def test_one_step_shapes_and_table(name, models, dm):
    model = models[name]
    res = studies.one_step(model, dm, state_stride=40)
    ds = dm.dataset("test", 40)
    assert res.mse.shape == (len(ds),) and np.isfinite(res.mse).all() and (res.mse > 0).all()
    assert set(res.material.tolist()) == set(range(4))
    # class-matched pairing with a video of another trajectory
    assert (res.video_trajectory != res.trajectory).all()
    assert np.array_equal(ds.material_index[res.video_trajectory], res.material)
    table = res.table()
    assert list(table) == list(MATERIALS)
    assert sum(row["count"] for row in table.values()) == len(ds)
    assert all(row["std"] > 0 and row["ci95"] > 0 for row in table.values())
    # the 95 % interval: a bootstrap over the material's test trajectories (2 in tiny)
    for i, row in enumerate(table.values()):
        sel = res.material == i
        lo, hi = metrics.bootstrap_mean_ci(res.mse[sel], res.trajectory[sel])
        assert (row["ci_low"], row["ci_high"]) == (pytest.approx(lo), pytest.approx(hi))
        assert row["n_trajectories"] == 2 and row["ci_low"] <= row["mean"] <= row["ci_high"]
    if name == "vdgns":
        assert res.encodings.shape == (ds.n_traj, 4)
        assert all(row["encoding_variance"] >= 0 for row in table.values())
    else:
        assert res.encodings is None and "encoding_variance" not in table["water"]
    # the same seed pairs the same videos; the model is left in training mode as it was
    again = studies.one_step(model, dm, state_stride=40)
    np.testing.assert_array_equal(again.video_trajectory, res.video_trajectory)
    np.testing.assert_allclose(again.mse, res.mse, rtol=1e-6)
    assert model.training


@pytest.mark.parametrize("name", ["vdgns", "baseline"])
def test_batched_one_step_equals_the_training_step_of_each_state(name, models, dm):
    """Many states in one graph give each state's MSE as the module computes it alone."""
    model = models[name]
    res = studies.one_step(model, dm, state_stride=40)
    ds = dm.dataset("test", 40)
    model.eval()
    for i in (0, len(ds) // 2, len(ds) - 1):
        sample = ds[i * ds.n_traj + int(res.video_trajectory[i])]  # reads the real video
        assert sample["frame"] == res.frame[i]
        with torch.no_grad():
            _, mse = model.model_step(dm.make_batch(collate([sample])))
        np.testing.assert_allclose(res.mse[i], float(mse[0]), rtol=1e-4)
    model.train()


def _reference_mse(model, dm, ds, states, videos, table, noise, seed, max_nodes):
    """The state studies' MSE as computed before the kept edge buffer: the same batches, the same
    seeded draws, a fresh forward per batch."""
    generator = torch.Generator().manual_seed(seed) if noise is not None else None
    out, edges = np.empty(len(states)), []
    model.eval()
    with torch.no_grad():
        for index, raw in studies._state_batches(ds, states, videos, max_nodes):
            batch = dm.make_batch(raw, noise, generator, stats=model.stats)
            enc = (
                table[batch.video_trajectory]
                if table is not None
                else model.material_code(batch.material)
            )
            err = (model.predict_acceleration(batch.graph, enc) - batch.graph.target).double()
            per_node = err.pow(2).mean(1)
            count = torch.bincount(batch.graph.batch, minlength=batch.num_states)
            total = torch.zeros(batch.num_states, dtype=torch.float64)
            out[index] = (total.index_add_(0, batch.graph.batch, per_node) / count).numpy()
            edges.append(batch.graph.edge_index.shape[1])
    model.train()
    return out, edges


@pytest.mark.parametrize("name", ["vdgns", "baseline"])
def test_state_studies_equal_the_reference_path(name, models, dm):
    """One-step, noise and sweep MSEs with one kept edge buffer over batches of different sizes
    (some on the inference path's runs, some below it) equal the fresh-forward path's."""
    model, max_nodes = models[name], 200
    ds = dm.dataset("test", 40)
    res = studies.one_step(model, dm, state_stride=40, max_nodes=max_nodes)
    with torch.no_grad():
        table = studies._video_table(model.eval(), ds)
    ref, edges = _reference_mse(
        model, dm, ds, np.arange(len(ds)), res.video_trajectory, table, None, 0, max_nodes
    )
    assert len(set(edges)) > 2 and max(edges) >= SPARSE_MIN_EDGES > min(edges)
    np.testing.assert_allclose(res.mse, ref, rtol=1e-6)
    # noise: every level from its own seeded stream, as before
    noisy = studies.noise_robustness(model, dm, levels=(1.0,), state_stride=40, max_nodes=max_nodes)
    states = np.arange(len(ds))
    videos = ds.draw_videos(states, np.random.default_rng(0))
    for level in (0.0, 1.0):
        noise = dm.noise.scaled(level) if level else None
        mse, _ = _reference_mse(model, dm, ds, states, videos, table, noise, 0, max_nodes)
        material = ds.material_index[states // len(ds.frames)]
        for i, m in enumerate(MATERIALS):
            assert noisy.mse[m][noisy.levels.index(level)] == pytest.approx(
                mse[material == i].mean(), rel=1e-6
            )
    # the sweep's per-state MSE through the same path
    sweep = studies.friction_sweep(model, dm, state_stride=30, max_nodes=max_nodes)
    sweep_ds = dm.dataset("sweep", 30)
    with torch.no_grad():
        sweep_table = studies._video_table(model.eval(), sweep_ds)
    angle = np.round(sweep_ds.friction_angle, 6)
    rng = np.random.default_rng(0)
    pick = [studies._others_of_class(angle, k) for k in range(sweep_ds.n_traj)]
    states = np.arange(len(sweep_ds))
    videos = np.array([rng.choice(pick[k]) for k in states // len(sweep_ds.frames)])
    # (the baseline's one-hot of each state's class is the sand one-hot the sweep feeds it)
    ref, _ = _reference_mse(model, dm, sweep_ds, states, videos, sweep_table, None, 0, max_nodes)
    np.testing.assert_allclose(sweep.mse, ref, rtol=1e-6)


def test_studies_through_the_compiled_kernels_equal_the_torch_paths(models, dm):
    """One-step MSE, noise and rollouts of VDGNS with the compiled kernels (edge kernel, motion
    maps, neighbour search; the default where they build) and with the torch paths only: the
    same numbers to float tolerance."""
    from vdgns.models import kernels

    if kernels.edge_block() is None:
        pytest.skip("the compiled kernels are unavailable here")
    model = models["vdgns"]
    out = {}
    for name, context in (("kernels", contextlib.nullcontext), ("torch", kernels.disabled)):
        with context():
            one = studies.one_step(model, dm, state_stride=20, max_nodes=400)
            roll = studies.rollouts(model, dm, steps=12, keep=0)
        out[name] = (one.mse, roll.curves)
    np.testing.assert_allclose(out["kernels"][0], out["torch"][0], rtol=1e-5)
    np.testing.assert_allclose(out["kernels"][1], out["torch"][1], rtol=1e-4, atol=1e-6)


def test_rollout_curves_equal_the_serial_assignment(models, dm):
    """W1 of every rollout (on threads, by the faster exact solver) equals the serial assignment."""
    res = studies.rollouts(models["vdgns"], dm, steps=15, keep=8)
    assert len(res.animations) == res.curves.shape[0]
    for curve, a in zip(res.curves, res.animations):
        want = metrics.wasserstein_curve(a["true"], a["pred"], "assignment")
        np.testing.assert_allclose(curve, want, rtol=1e-10)


def test_encoding_cache_encodes_each_split_once_with_the_same_numbers(models, dm):
    model = models["vdgns"]
    cache = studies.EncodingCache()
    table = cache.table(model, dm.dataset("test"))
    assert cache.table(model, dm.dataset("test", 40)) is table  # the same videos at any stride
    assert cache.table(model, dm.dataset("test"), frames=20) is not table
    assert model.training  # left in the mode it was in
    shared = studies.one_step(model, dm, state_stride=40, encodings=cache)
    alone = studies.one_step(model, dm, state_stride=40)
    np.testing.assert_array_equal(shared.encodings, alone.encodings)
    np.testing.assert_array_equal(shared.mse, alone.mse)
    latent = studies.latent_space(model, dm, grid_size=30, encodings=cache)
    np.testing.assert_array_equal(latent.encodings, table.double().numpy())
    np.testing.assert_array_equal(
        latent.encodings, studies.encode_videos(model, dm.dataset("test"))
    )


def test_noise_robustness(models, dm):
    model = models["vdgns"]
    res = studies.noise_robustness(model, dm, levels=(1.0, 2.0), state_stride=80)
    assert res.levels == [0.0, 1.0, 2.0]  # level 0 added
    assert list(res.increase) == list(MATERIALS)
    for m in MATERIALS:
        assert res.increase[m][0] == 0.0
        assert res.mse[m][1] != res.mse[m][0]  # the noise reaches the inputs
        expected = 100 * (res.mse[m][2] / res.mse[m][0] - 1)
        assert res.increase[m][2] == pytest.approx(expected)
        # paired bootstrap over the trajectories: level 0 has no spread, the others cover theirs
        assert res.increase_ci[m][0] == pytest.approx([0.0, 0.0], abs=1e-9)
        lo, hi = res.increase_ci[m][2]
        assert lo <= res.increase[m][2] + 1e-9 and res.increase[m][2] - 1e-9 <= hi
    clean = studies.one_step(model, dm, state_stride=80).table()
    for m in MATERIALS:
        assert res.mse[m][0] == pytest.approx(clean[m]["mean"], rel=1e-6)
    again = studies.noise_robustness(model, dm, levels=(1.0, 2.0), state_stride=80)
    for m in MATERIALS:  # seeded
        assert again.mse[m] == pytest.approx(res.mse[m], rel=1e-9)


@pytest.mark.parametrize("name", ["vdgns", "baseline"])
def test_rollouts(name, models, dm):
    model = models[name]
    res = studies.rollouts(model, dm, steps=12, frame_stride=5, keep=8)
    ds = dm.dataset("test")
    assert res.curves.shape == (ds.n_traj, 4)  # frames 0, 5, 10 and the last (11)
    np.testing.assert_allclose(res.time, [1.01, 1.06, 1.11, 1.12])
    assert sorted(res.names) == sorted(ds.names)
    assert list(res.summary) == list(MATERIALS)
    assert sum(s["count"] + s["n_diverged"] for s in res.summary.values()) == ds.n_traj
    assert all(s["mean"].shape == (4,) for s in res.summary.values())
    k = [ds.names.index(n) for n in res.names]
    assert (res.video_trajectory != np.array(k)).all()  # a video of another trajectory
    assert np.array_equal(ds.material_index[res.video_trajectory], res.material)
    # the first predicted frame, by hand: x_101 = x_100 + (x_100 - x_99) + a(x_97..x_100)
    for r, a in enumerate(res.animations):
        pos = torch.from_numpy(ds.file[a["name"]]["position"][97:102])  # x_97 .. x_101
        window = pos[:4].transpose(0, 1)
        graph = build_graph(window, torch.zeros(len(window), dtype=torch.long), model.stats)
        with torch.no_grad():
            if name == "vdgns":
                video = torch.from_numpy(ds.read_video(int(res.video_trajectory[r])))[None]
                enc = model.encode_video(video)
            else:
                enc = model.material_code(torch.tensor([int(res.material[r])]))
            acc = model.predict_acceleration(graph, enc)
        first, _ = semi_implicit_euler(graph.position, graph.velocity, acc)
        np.testing.assert_allclose(a["pred"][0], first.numpy(), atol=1e-6)
        np.testing.assert_array_equal(a["true"][0], pos[4].numpy())
        # W1 of the first frame is at most the mean displacement between prediction and truth
        w1 = res.curves[r, 0]
        assert w1 == pytest.approx(metrics.wasserstein(a["true"][0], a["pred"][0]))
        assert 0 < w1 <= np.linalg.norm(a["pred"][0] - a["true"][0], axis=1).mean() + 1e-9
        assert w1 < 1e-2  # one step from the true window stays close to the truth
    assert (res.curves[:, -1] >= res.curves[:, 0]).all()  # errors grow over the rollout


def test_steps_are_cut_to_the_data(models, dm):
    res = studies.rollouts(models["baseline"], dm, start=390, steps=300, frame_stride=100)
    assert res.steps == 9 and res.time[-1] == pytest.approx(3.99)


def test_diverged_rollouts_are_counted_not_averaged(models, dm):
    wild = copy.deepcopy(models["baseline"])
    wild.acc_std.mul_(1e4)  # accelerations 1e4 times too large: particles fly out of the box
    # (without the walls in the integrator, which would keep every particle in the box)
    res = studies.rollouts(wild, dm, steps=20, frame_stride=5, keep=1, escape=0.5, walls=False)
    assert res.diverged.all()
    assert not np.isfinite(res.curves).all(axis=1).any()
    for s in res.summary.values():
        assert s["count"] == 0 and s["n_diverged"] == 2 and np.isnan(s["mean"]).all()
    # by default (as the paper) a rollout that drifts out of the box is still averaged
    drift = studies.rollouts(wild, dm, steps=20, frame_stride=5, keep=1, walls=False)
    assert not drift.diverged.any() and np.isfinite(drift.curves).all()
    assert drift.curves[:, -1].min() > 1.0  # far out of the unit box, and it shows
    assert sum(s["count"] for s in drift.summary.values()) == drift.curves.shape[0]
    # a finite rollout above max_error counts as diverged too
    calm = studies.rollouts(models["baseline"], dm, steps=20, frame_stride=5, max_error=0.0)
    assert sum(s["n_diverged"] for s in calm.summary.values()) == calm.curves.shape[0]


def test_latent_space(models, dm):
    res = studies.latent_space(models["vdgns"], dm, grid_size=30)
    assert res.encodings.shape == (8, 4) and res.points_2d.shape == (8, 2)
    assert list(res.levels) == list(MATERIALS) == list(res.encoding_variance)
    np.testing.assert_allclose(res.pca.transform(res.encodings), res.points_2d)
    with pytest.raises(ValueError, match="needs a VDGNS model"):
        studies.latent_space(models["baseline"], dm)


def test_silhouette_vs_length(models, dm):
    model = models["vdgns"]
    res = studies.silhouette_vs_length(model, dm, lengths=(5, 20, 80, 200))
    assert list(res.scores) == [5, 20, 80]  # 200 frames is longer than the videos
    assert all(-1 <= v <= 1 for v in res.scores.values()) and res.fps == 20
    # a cut video encodes as the whole one read up to that frame (the encoder is causal)
    ds = dm.dataset("test")
    full = torch.from_numpy(np.stack([ds.read_video(k) for k in range(ds.n_traj)]))
    with torch.no_grad():
        cut = model.encode_video(full[:, :20])
        by_length = model.encode_video(full, lengths=torch.full((ds.n_traj,), 20))
    torch.testing.assert_close(cut, by_length, atol=1e-5, rtol=0)
    expected = metrics.silhouette(cut.double().numpy(), ds.material_index)
    assert res.scores[20] == pytest.approx(expected, abs=1e-5)


def test_linearity(models, dm):
    res = studies.linearity(models["vdgns"], dm, n_interp=4, n_states=2)
    assert res.materials == list(MATERIALS) and res.r2.shape == (4, 4)
    np.testing.assert_array_equal(np.diag(res.r2), 1.0)
    np.testing.assert_allclose(res.r2, res.r2.T)
    assert np.isfinite(res.r2).all() and (res.r2 <= 1).all()
    assert res.off_diagonal().shape == (12,)
    assert res.mean_encodings.shape == (4, 4)
    # the R^2 of the P-dependent part: same shape and symmetry, never above the pooled one's 1
    c = res.r2_centred
    assert c.shape == (4, 4) and np.allclose(c, c.T, equal_nan=True)
    np.testing.assert_array_equal(np.diag(c), 1.0)
    assert (res.off_diagonal(centred=True)[np.isfinite(res.off_diagonal(True))] <= 1).all()


@pytest.mark.parametrize("name", ["vdgns", "baseline"])
def test_friction_sweep(name, models, dm):
    model = models[name]
    res = studies.friction_sweep(model, dm, state_stride=30)
    ds = dm.dataset("sweep", 30)
    np.testing.assert_allclose(res.angles, np.unique(ds.friction_angle))
    assert res.count.sum() == len(ds) and res.mean.shape == res.std.shape == (3,)
    assert np.isfinite(res.mean).all() and (res.mean > 0).all()
    if name == "vdgns":
        assert res.encodings.shape == (3, 4) and res.points_2d.shape == (3, 2)
        assert res.reference_points.shape == (8, 2)
    else:  # the sand one-hot at every angle: the one-step MSE of the sweep split itself
        assert res.encodings is None
        plain = studies.one_step(model, dm, split="sweep", state_stride=30)
        np.testing.assert_allclose(res.mse, plain.mse, rtol=1e-6)
