"""Training pipeline on the real tiny data set: pairing, noise, normalisation, integrator, the
LightningModules, and ``python -m vdgns.fit`` end to end into a real MLflow store."""

from __future__ import annotations

import json
import logging
import multiprocessing
import os

import lightning as L
import mlflow
import numpy as np
import pytest
import torch

from tests.conftest import bare_trainer, fit_run
from vdgns import fit
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.dataset import DataError, PairedSampler, collate
from vdgns.data.features import NoiseConfig, build_graph
from vdgns.data.statistics import edge_attributes_np
from vdgns.models import semi_implicit_euler
from vdgns.models.simulator import VDGNS, Baseline


@pytest.fixture(scope="module")
def dm(tiny_data):
    dm = VideoStateDataModule(root=str(tiny_data), batch_size=8)
    dm.setup("fit")
    return dm


def batches(dm, loader, n):
    out = []
    for i, raw in enumerate(loader):
        if i == n:
            break
        out.append(raw)
    return out


def test_class_matched_pairing(dm):
    ds = dm.dataset("train")
    sampler = PairedSampler(ds, seed=0)
    pairs = []
    for epoch in range(3):
        sampler.set_epoch(epoch)
        codes = np.array(list(sampler))
        state, video = np.divmod(codes, ds.n_traj)
        traj = state // len(ds.frames)
        assert np.array_equal(ds.material_index[traj], ds.material_index[video])  # same material
        assert (traj != video).all()  # never its own trajectory (default pairing)
        assert len(set(state)) == len(ds)  # every state once per epoch
        pairs.append(dict(zip(state, video)))
    changed = np.mean([pairs[0][s] != pairs[1][s] for s in pairs[0]])
    assert changed > 0.3  # pairings are drawn anew every epoch
    # through the real loader too: the video's material is the state's
    for raw in batches(dm, dm.train_dataloader(), 20):
        assert torch.equal(raw["material"], raw["video_material"])
        assert (raw["trajectory"] != raw["video_trajectory"]).all()


def test_pairing_any_allows_own_trajectory(tiny_data):
    dm = VideoStateDataModule(root=str(tiny_data), pairing="any")
    ds = dm.dataset("train")
    codes = np.array(list(PairedSampler(ds, seed=1)))
    state, video = np.divmod(codes, ds.n_traj)
    traj = state // len(ds.frames)
    assert np.array_equal(ds.material_index[traj], ds.material_index[video])
    assert (traj == video).any()


def test_distributed_ranks_split_the_states(dm):
    ds = dm.dataset("train")
    ranks = [list(PairedSampler(ds, seed=0, num_replicas=2, rank=r)) for r in (0, 1)]
    assert abs(len(ranks[0]) - len(ranks[1])) == 0
    states = [set(np.array(r) // ds.n_traj) for r in ranks]
    assert len(states[0] & states[1]) <= 1  # disjoint (but for the padding)
    assert len(states[0] | states[1]) == len(ds)


def test_several_workers_give_the_same_batches(tiny_data):
    """DataLoader workers (forked after the parent opened the HDF5 file) read the same batches as
    the main process, epoch after epoch, each through its own handle."""
    out = {}
    for nw in (0, 2):
        dm = VideoStateDataModule(root=str(tiny_data), batch_size=4, num_workers=nw, seed=3)
        dm.setup("fit")
        dm.dataset("train").read_window(0, 10)  # the parent holds an open handle before forking
        loader = dm.train_dataloader()
        out[nw] = []
        for epoch in (0, 1):
            loader.sampler.set_epoch(epoch)
            out[nw] += batches(dm, loader, 3)
    assert len(out[0]) == len(out[2]) == 6
    assert not torch.equal(out[0][0]["video_trajectory"], out[0][3]["video_trajectory"])
    for a, b in zip(out[0], out[2]):
        assert a.keys() == b.keys()
        for key in a:
            assert torch.equal(a[key], b[key]), key


_FORKED: dict = {}


def _handle_pid() -> tuple[int, int]:
    ds = _FORKED["ds"]  # inherited through fork, with the parent's open handle
    ds.read_window(0, 10)
    return ds._file_pid, os.getpid()


def test_forked_process_opens_its_own_handle(dm):
    ds = dm.dataset("train")
    ds.read_window(0, 10)
    assert ds._file_pid == os.getpid()
    _FORKED["ds"] = ds
    try:
        with multiprocessing.get_context("fork").Pool(1) as pool:
            handle_pid, child_pid = pool.apply(_handle_pid)
    finally:
        _FORKED.clear()
    assert child_pid != os.getpid() and handle_pid == child_pid


def test_noise_only_in_training(dm):
    raw = collate([dm.dataset("train")[i * dm.dataset("train").n_traj] for i in range(4)])
    trainer = L.Trainer(logger=False, enable_progress_bar=False, enable_checkpointing=False)
    dm.trainer = trainer
    try:
        trainer.training = True
        noisy = dm.on_after_batch_transfer(raw, 0)
        trainer.validating = True
        clean1 = dm.on_after_batch_transfer(raw, 0)
        clean2 = dm.on_after_batch_transfer(raw, 0)
    finally:
        dm.trainer = None
    assert torch.equal(clean1.graph.x, clean2.graph.x)
    assert torch.equal(clean1.graph.edge_attr, clean2.graph.edge_attr)
    assert not torch.allclose(noisy.graph.x, clean1.graph.x)
    # the noise has the paper's size: 0.002 on raw velocities, 0.05 on normalised edges
    dv = (noisy.graph.x - clean1.graph.x)[:, :6] * dm.stats.vel_std.repeat(3)
    assert abs(dv.std().item() - 0.002) < 2e-4
    de = noisy.graph.edge_attr - clean1.graph.edge_attr
    assert abs(de.std().item() - 0.05) < 5e-3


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


def test_target_and_integrator_reproduce_the_trajectory(tiny_data, dm):
    ds = dm.dataset("test")
    k = 0
    pos = torch.from_numpy(ds.file[ds.names[k]]["position"][()]).double()
    x, v = pos[103], pos[103] - pos[102]
    for t in range(103, 398):
        sample = ds[(k * len(ds.frames) + (t - 103)) * ds.n_traj + 1]
        assert sample["frame"] == t
        one, _ = semi_implicit_euler(pos[t], pos[t] - pos[t - 1], sample["target"].double())
        torch.testing.assert_close(one, pos[t + 1], atol=1e-6, rtol=0)  # one step: float32 exact
        x, v = semi_implicit_euler(x, v, sample["target"].double())
    # 295 steps: only the float32 rounding of the stored targets accumulates
    torch.testing.assert_close(x, pos[398], atol=1e-4, rtol=0)


def test_gradients_reach_the_video_encoder(dm):
    model = VDGNS()
    model.set_stats(dm.stats)
    raw = next(iter(dm.train_dataloader()))
    batch = dm.make_batch(raw, dm.noise)
    loss, mse = model.model_step(batch)
    loss.backward()
    grads = [p.grad for p in model.video_encoder.parameters()]
    assert all(g is not None and g.abs().sum() > 0 for g in grads)
    assert mse.shape == (batch.num_states,) and torch.isfinite(mse).all()


def test_baseline_needs_no_video(dm):
    model = Baseline()
    model.set_stats(dm.stats)
    raw = next(iter(dm.val_dataloader()))
    raw["video"] = torch.empty(0)
    batch = dm.make_batch(raw)
    loss, _ = model.model_step(batch)
    assert torch.isfinite(loss)
    enc = model.physical_encoding(batch)
    assert torch.equal(enc.argmax(1), batch.material) and enc.shape[1] == 4
    assert not hasattr(model, "video_encoder")


def test_data_errors(tmp_path, tiny_data):
    with pytest.raises(Exception, match="does not exist.*make data"):
        VideoStateDataModule(root=str(tmp_path / "nowhere"))
    with pytest.raises(DataError, match="pairing='nope'"):
        VideoStateDataModule(root=str(tiny_data), pairing="nope")
    dm = VideoStateDataModule(root=str(tiny_data), first_frame=399)
    with pytest.raises(DataError, match="too few for first_frame=399"):
        dm.setup("fit")
    with pytest.raises(DataError, match="data.train_first_frame=-1"):
        VideoStateDataModule(root=str(tiny_data), train_first_frame=-1)


def test_train_first_frame_adds_early_training_states_only(tiny_data):
    """data.train_first_frame lowers the first frame of the training states (the fall and the
    impacts); validation and test keep data.first_frame, so the evaluation stays the paper's."""
    paper = VideoStateDataModule(root=str(tiny_data), verify=False)
    early = VideoStateDataModule(root=str(tiny_data), train_first_frame=0, verify=False)
    c = early.hparams.history
    assert early.dataset("train").frames[0] == c
    assert paper.dataset("train").frames[0] == paper.hparams.first_frame + c
    assert np.array_equal(early.dataset("test").frames, paper.dataset("test").frames)
    assert np.array_equal(early.dataset("val", 10).frames, paper.dataset("val", 10).frames)
    early_scale, early_n = early.material_target_scale()
    paper_scale, paper_n = paper.material_target_scale()
    assert (early_n > paper_n).all()
    # the impacts are larger accelerations than the settling after the first second
    assert (early_scale > paper_scale).all()


# ------------------------------------------------------------------------------ fit end to end


def fit_args(tiny_data, tmp_path, *extra):
    return [
        "--preset",
        "tiny",
        "--data.root",
        str(tiny_data),
        "--mlflow.tracking_uri",
        f"sqlite:///{tmp_path}/mlflow.db",
        "--checkpoint_dir",
        str(tmp_path / "checkpoints"),
        "--trainer.max_epochs",
        "1",
        "--trainer.limit_train_batches",
        "6",
        "--trainer.log_every_n_steps",
        "2",
        "--trainer.limit_val_batches",
        "2",
        "--trainer.enable_progress_bar",
        "false",
        "--evaluate",  # the evaluation callbacks are tested in test_callbacks.py
        "false",
        *extra,
    ]


@pytest.mark.parametrize("model", ["vdgns", "baseline"])
def test_fit_end_to_end(model, tiny_data, tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    run_id = fit.main(["--model", model, *fit_args(tiny_data, tmp_path)])
    out = capsys.readouterr().out
    assert run_id in out and "mlflow ui --backend-store-uri" in out
    client = mlflow.MlflowClient(tracking_uri=f"sqlite:///{tmp_path}/mlflow.db")
    run = client.get_run(run_id)
    assert run.info.status == "FINISHED"
    tags = run.data.tags
    assert tags["model"] == model and tags["preset"] == "tiny" and tags["seed"] == "0"
    meta = json.loads((tiny_data / "metadata.json").read_text())
    assert tags["dataset_hash"] == meta["dataset_hash"] and tags["code_version"]
    params = run.data.params
    assert params["model.gns.latent_size"] == "48" and params["data.batch_size"] == "8"
    assert params["model.lr"] == "0.0001" and params["data.pairing"] == "other"
    metrics = run.data.metrics
    for key in ("train/loss", "val/loss", "val/one_step_mse", "lr-Adam"):
        assert key in metrics, key
    assert any(k.startswith("val/one_step_mse/") for k in metrics)
    arts = {a.path for a in client.list_artifacts(run_id)}
    assert {"config.yaml", "metadata.json", "checkpoints"} <= arts
    loaded = mlflow.pytorch.load_model(f"runs:/{run_id}/model")
    assert type(loaded).__name__ == {"vdgns": "VDGNS", "baseline": "Baseline"}[model]
    assert bool(loaded.stats_ready)
    torch.testing.assert_close(loaded.acc_std, torch.tensor(meta["acc_std"], dtype=torch.float32))


def test_fit_output_has_no_third_party_noise(tiny_data, tmp_path, recwarn):
    """Fit, test and model logging without Lightning's litlogger tip, torch's LeafSpec
    deprecation (raised by Lightning once per stage) or MLflow's pickle warning; Lightning's
    other lines still come through."""
    from lightning.fabric.utilities.rank_zero import rank_zero_module

    records: list[logging.LogRecord] = []
    handler = logging.Handler()
    handler.emit = records.append
    loggers = [rank_zero_module.log, logging.getLogger("mlflow.pytorch")]  # where they log
    levels = [logger.level for logger in loggers]
    for logger in loggers:
        logger.addHandler(handler)
        logger.setLevel(logging.INFO)
    try:
        fit_run("baseline", tiny_data, tmp_path)
    finally:
        for logger, level in zip(loggers, levels):
            logger.removeHandler(handler)
            logger.setLevel(level)
    lines = [r.getMessage() for r in records] + [str(w.message) for w in recwarn]
    for noise in ("Tip: For seamless cloud logging", "LeafSpec", "by Pickle or CloudPickle"):
        assert not [line for line in lines if noise in line], noise
    assert any(line.startswith("GPU available") for line in lines)


def test_fit_help_and_usage_errors(capsys):
    with pytest.raises(SystemExit) as e:
        fit.main(["--model", "baseline", "--help"])
    assert e.value.code == 0
    text = capsys.readouterr().out
    for opt in (
        "--model.gns.latent_size",
        "--data.pairing",
        "--trainer.max_epochs",
        "--resume",
        "--mlflow.tracking_uri",
    ):
        assert opt in text
    with pytest.raises(
        fit.UsageError, match="--model 'vdgnz' is not known: choose one of vdgns, baseline"
    ):
        fit.main(["--model", "vdgnz"])


@pytest.mark.slow
def test_training_lowers_the_loss(tiny_data, tmp_path):
    """A few hundred steps on the tiny data set lower the training loss clearly."""
    L.seed_everything(0)
    dm = VideoStateDataModule(root=str(tiny_data), batch_size=8)
    model = VDGNS(lr=1e-3, lr_decay=1.0)
    losses = []

    class Record(L.Callback):
        def on_train_batch_end(self, trainer, module, outputs, batch, batch_idx):
            losses.append(float(outputs["loss"]))

    trainer = bare_trainer(240, callbacks=[Record()])
    trainer.fit(model, datamodule=dm)
    first, last = np.mean(losses[:30]), np.mean(losses[-30:])
    assert last < 0.7 * first, f"loss {first:.3f} -> {last:.3f}"  # measured 1.55 -> 0.84


def test_material_balance_weights_each_material_by_its_scale(tiny_data, tmp_path):
    """``model.material_balance: 1``: every material's squared error is divided by its own mean
    squared target (weights averaging 1 over the training states); the weights are computed
    from the training split at the first fit, saved in the checkpoint, and kept on reload."""
    L.seed_everything(0)
    dm = VideoStateDataModule(root=str(tiny_data), batch_size=8)
    dm.setup("fit")
    scale, count = dm.material_target_scale()
    # the same moments computed the plain way, from the states the data module trains on
    ds = dm.dataset("train")
    z2 = [[] for _ in range(4)]
    for i in range(len(ds)):
        k, t = ds.state(i)
        w = ds.read_window(k, t).astype(np.float64)
        acc = w[-1] - 2 * w[-2] + w[-3]
        z = (acc - dm.stats.acc_mean.double().numpy()) / dm.stats.acc_std.double().numpy()
        z2[ds.material_index[k]].append(np.square(z))
    plain = [np.concatenate(v).mean() for v in z2]
    np.testing.assert_allclose(scale.numpy(), plain, rtol=1e-9)
    assert count.tolist() == (np.bincount(ds.material_index, minlength=4) * len(ds.frames)).tolist()

    model = Baseline(lr=1e-3, material_balance=1.0)
    trainer = bare_trainer(2)
    trainer.fit(model, datamodule=dm)
    w = model.material_weight.double()
    np.testing.assert_allclose((w * count).sum() / count.sum(), 1.0, rtol=1e-6)
    np.testing.assert_allclose((w * scale).numpy(), (w * scale)[0].item(), rtol=1e-5)
    assert w.max() / w.min() > 3  # the materials' scales differ, so must their weights

    # the loss is the weighted mean of the squared z-scored errors
    batch = dm.make_batch(
        collate([ds[i * ds.n_traj + 1] for i in range(0, len(ds), 97)]), stats=model.stats
    )
    loss, _ = model.model_step(batch)
    with torch.no_grad():
        pred = model.predict_normalized(batch.graph, model.physical_encoding(batch))
        sq = (pred - model.stats.normalise_acc(batch.graph.target)).pow(2)
        manual = (sq * model.material_weight[batch.material[batch.graph.batch]][:, None]).mean()
    assert abs(loss.item() - manual.item()) < 1e-6 * manual.item()

    path = tmp_path / "balanced.ckpt"
    trainer.save_checkpoint(path)
    again = Baseline.load_from_checkpoint(path, weights_only=False)
    assert torch.equal(again.material_weight, model.material_weight)
    assert "material_weight" not in Baseline().state_dict()  # the pooled loss keeps its keys
    with pytest.raises(ValueError, match="material_balance"):
        Baseline(material_balance=-1.0)


def test_encoding_norm_standardises_p_over_the_batch(dm, tmp_path):
    """``model.encoding_norm``: in training P has mean 0 and std 1 over the batch's videos
    whatever the encoder outputs; in evaluation the running statistics apply (a lone video
    gets the same P alone as in a batch); checkpoints keep it; without it the keys are the
    paper's."""
    L.seed_everything(0)
    model = VDGNS(encoding_norm=True)
    raw = next(iter(dm.train_dataloader()))
    video = raw["video"]
    model.train()
    p = model.encode_video(video)
    assert torch.allclose(p.mean(0), torch.zeros(4), atol=1e-5)
    assert torch.allclose(p.std(0, unbiased=False), torch.ones(4), atol=5e-3)
    assert model.encoding_norm.num_batches_tracked.item() == 1
    model.encode_video(video[:1])  # a lone video in training: running statistics, no update
    assert model.encoding_norm.num_batches_tracked.item() == 1
    model.eval()
    with torch.no_grad():
        together = model.encode_video(video)
        alone = torch.cat([model.encode_video(video[i : i + 1]) for i in range(len(video))])
    torch.testing.assert_close(together, alone, rtol=1e-4, atol=1e-5)
    raw_p = model.video_encoder(video)
    assert raw_p.std(0).max() < 0.5  # the encoder's own P is small; the standardised one is not
    path = tmp_path / "norm.ckpt"
    torch.save({"state_dict": model.state_dict()}, path)
    again = VDGNS(encoding_norm=True)
    again.load_state_dict(torch.load(path)["state_dict"])
    assert torch.equal(again.encoding_norm.running_var, model.encoding_norm.running_var)
    assert not any("encoding_norm" in k for k in VDGNS().state_dict())


def test_a_model_pickled_before_the_newer_options_still_runs(dm):
    """An MLflow model is a pickle of the module: one logged before ``material_balance``,
    ``encoding_norm`` and the sparse first layer existed has none of their hyperparameters or
    attributes, and must still encode, predict and evaluate (the defaults apply)."""
    import pickle

    from vdgns.models.simulator import VideoEncoderConfig

    for ve in (VideoEncoderConfig(), VideoEncoderConfig(inputs="motion", pool=4)):
        model = VDGNS(video_encoder=ve)
        model.set_stats(dm.stats)
        for key in ("material_balance", "encoding_norm"):
            del model.hparams[key]
        del model.video_encoder._sparse_first_layer
        old = pickle.loads(pickle.dumps(model))
        raw = next(iter(dm.val_dataloader()))
        batch = dm.make_batch(raw, stats=old.stats)
        with torch.no_grad():
            loss, mse = old.model_step(batch)
        assert torch.isfinite(loss) and mse.shape == (batch.num_states,)
