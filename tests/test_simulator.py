"""The LightningModules ``VDGNS`` and ``Baseline`` on the real tiny data set: the loss and
its gradients, ``material_balance``, ``phase_balance``, ``rest_weight``, ``material_supervision``,
``material_compactness``, ``material_centre``, ``encoding_noise``, ``encoding_norm``, the
baseline's ``material_codes``, models pickled before the newer options, and a few hundred training
steps lowering the loss."""

from __future__ import annotations

import lightning as L
import numpy as np
import pytest
import torch

from tests.conftest import bare_trainer, batches, trained_briefly
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.dataset import collate
from vdgns.data.schema import MATERIALS, REST_SPEED
from vdgns.models.simulator import (
    CENTRE_DECAY,
    TABLE2,
    VDGNS,
    Baseline,
    centre_distance,
    update_centres,
    within_share,
)
from vdgns.tracking import _load_checkpoint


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


def test_phase_balance_weights_each_material_and_phase(tiny_data, tmp_path):
    """``model.phase_balance``: with the first second in training, one weight per material
    within the first second and one after it, each group's mean squared target times its weight
    the same; a state takes its phase's weight by its frame; checkpoints keep them."""
    L.seed_everything(0)
    dm = VideoStateDataModule(root=str(tiny_data), batch_size=8, train_first_frame=0)
    dm.setup("fit")
    split = dm.hparams.first_frame + dm.hparams.history
    scale, count = dm.material_target_scale(split_frame=split)
    assert scale.shape == count.shape == (2, 4)
    ds = dm.dataset("train")
    z2 = {}
    for i in range(len(ds)):
        k, t = ds.state(i)
        w = ds.read_window(k, t).astype(np.float64)
        acc = w[-1] - 2 * w[-2] + w[-3]
        z = (acc - dm.stats.acc_mean.double().numpy()) / dm.stats.acc_std.double().numpy()
        z2.setdefault((int(t < split), ds.material_index[k]), []).append(np.square(z))
    for (phase, m), v in z2.items():
        np.testing.assert_allclose(scale[phase, m].item(), np.concatenate(v).mean(), rtol=1e-9)
        assert count[phase, m] == len(v)
    # the pooled scale is the two phases' together
    pooled, _ = dm.material_target_scale()
    np.testing.assert_allclose(pooled, (scale * count).sum(0) / count.sum(0), rtol=1e-9)

    model = Baseline(lr=1e-3, material_balance=1.0, phase_balance=True)
    trainer = bare_trainer(2)
    trainer.fit(model, datamodule=dm)
    w = torch.stack([model.material_weight, model.first_second_weight]).double()
    np.testing.assert_allclose((w * count).sum() / count.sum(), 1.0, rtol=1e-6)
    np.testing.assert_allclose((w * scale).numpy(), (w * scale)[0, 0].item(), rtol=1e-5)
    assert (model.first_second_weight < model.material_weight).all()  # impacts are larger
    assert int(model.phase_frame) == split

    picks = [ds.n_traj * j + k for k in range(ds.n_traj) for j in (0, len(ds.frames) - 1)]
    batch = dm.make_batch(collate([ds[i] for i in picks]), stats=model.stats)
    early = batch.frame < split
    assert early.any() and (~early).any()
    expect = torch.where(
        early, model.first_second_weight[batch.material], model.material_weight[batch.material]
    )
    assert torch.equal(model.state_weight(batch), expect)

    path = tmp_path / "phases.ckpt"
    trainer.save_checkpoint(path)
    again = Baseline.load_from_checkpoint(path, weights_only=False)
    assert torch.equal(again.first_second_weight, model.first_second_weight)
    assert "first_second_weight" not in Baseline(material_balance=1.0).state_dict()
    with pytest.raises(ValueError, match="material_balance"):
        Baseline(phase_balance=True)


def test_rest_weight_multiplies_the_weight_of_states_at_rest(tiny_data, tmp_path):
    """``model.rest_weight``: a state's speed is its window's fastest particle velocity before
    the noise; a state of a named material slower than ``REST_SPEED`` has its loss weight
    multiplied by the factor (with and without ``material_balance``); the loss is the weighted
    mean; the factors are hyper-parameters, not checkpoint keys; a bad factor stops loudly."""
    L.seed_everything(0)
    dm = VideoStateDataModule(root=str(tiny_data), batch_size=8, train_first_frame=0)
    dm.setup("fit")
    ds = dm.dataset("train")
    last = len(ds.frames) - 1
    picks = [
        (k * len(ds.frames) + j) * ds.n_traj + int(ds.candidates[k][0])
        for k in range(ds.n_traj)
        for j in (0, last)
    ]
    samples = [ds[i] for i in picks]
    for s in samples[::3]:  # hold every third state still: its window is its newest frame
        s["window"][:] = s["window"][:, -1:].clone()
    raw = collate(samples)
    batch = dm.make_batch(raw, dm.noise, stats=dm.stats)
    plain = torch.tensor(
        [(s["window"][:, 1:] - s["window"][:, :-1]).norm(dim=2).max().item() for s in samples]
    )
    assert torch.allclose(batch.speed, plain)  # the clean window's, not the noisy one's
    still = batch.speed < REST_SPEED
    name = MATERIALS[int(batch.material[0])]
    named = batch.material == MATERIALS.index(name)
    assert (still & named).any() and (~still & named).any() and (still & ~named).any()

    path = tmp_path / "rest.ckpt"
    for balance in (0.0, 1.0):
        ref = Baseline(lr=1e-3, material_balance=balance, phase_balance=bool(balance))
        model = Baseline(
            lr=1e-3,
            material_balance=balance,
            phase_balance=bool(balance),
            rest_weight={name: 20.0},
        )
        if balance:
            trainer = bare_trainer(2)
            trainer.fit(model, datamodule=dm)
            trainer.save_checkpoint(path)
            ref.load_state_dict(model.state_dict())  # the same keys: the factors are not saved
            base = ref.state_weight(batch)
        else:
            model.set_stats(dm.stats)
            base = torch.ones(batch.num_states)
        expect = torch.where(still & named, 20.0 * base, base)
        assert torch.equal(model.state_weight(batch), expect)
        batch = dm.make_batch(raw, None, stats=model.stats)
        loss, _ = model.model_step(batch)
        with torch.no_grad():
            pred = model.predict_normalized(batch.graph, model.physical_encoding(batch))
            sq = (pred - model.stats.normalise_acc(batch.graph.target)).pow(2)
            manual = (sq * model.state_weight(batch)[batch.graph.batch][:, None]).mean()
        assert abs(loss.item() - manual.item()) < 1e-6 * manual.item()
    again = Baseline.load_from_checkpoint(path, weights_only=False)
    assert torch.equal(again.rest_factor, model.rest_factor)
    assert again.rest_factor[MATERIALS.index(name)] == 20.0
    for bad, match in (({"mud": 2.0}, "unknown material 'mud'"), ({"snow": 0.0}, "snow=0.0")):
        with pytest.raises(ValueError, match=match):
            Baseline(rest_weight=bad)


def test_material_supervision_trains_p_to_tell_the_material(dm):
    """``model.material_supervision``: a linear classifier of the paired video's material from
    P adds its cross-entropy to the training loss (its gradient reaches the encoder, not the
    GNS); evaluation and ``val/loss`` keep the GNS loss alone."""
    L.seed_everything(0)
    model = VDGNS(material_supervision=0.5)
    model.set_stats(dm.stats)
    batch = dm.make_batch(next(iter(dm.train_dataloader())), dm.noise)
    model.train()
    loss, _ = model.model_step(batch)
    with torch.no_grad():
        p = model.physical_encoding(batch)
        pred = model.predict_normalized(batch.graph, p)
        gns = (pred - model.stats.normalise_acc(batch.graph.target)).pow(2).mean()
        ce = torch.nn.functional.cross_entropy(model.material_head(p), batch.video_material)
    assert abs(loss.item() - (gns + 0.5 * ce).item()) < 1e-5 * loss.item()
    loss.backward()
    assert model.material_head.weight.grad.abs().sum() > 0
    model.eval()
    evaluated, _ = model.model_step(batch)
    assert abs(evaluated.item() - gns.item()) < 1e-5 * gns.item()
    assert "material_head.weight" not in VDGNS(material_supervision=0.0).state_dict()
    with pytest.raises(ValueError, match="material_supervision"):
        VDGNS(material_supervision=-1.0)


def test_material_compactness_asks_one_material_for_one_p(dm):
    """``model.material_compactness``: P's within-material share of variance over the batch's
    videos, added to the training loss; 0 for materials that each give one P, 1 for groups that
    share one mean, unchanged by P's scale; evaluation keeps the GNS loss alone."""
    material = torch.tensor([0, 0, 1, 1, 2])
    apart = torch.tensor([[1.0, 0], [1, 0], [0, 1], [0, 1], [-1, -1]])
    assert within_share(apart, material).item() == 0.0
    same_mean = torch.tensor([[1.0, 0], [-1, 0], [0, 1], [0, -1], [0, 0]])
    assert abs(within_share(same_mean, material).item() - 1.0) < 1e-6
    p = torch.randn(8, 4, generator=torch.Generator().manual_seed(0))
    m = torch.tensor([0, 1, 0, 2, 1, 3, 3, 0])
    assert abs(within_share(3.0 * p, m) - within_share(p, m)) < 1e-6
    assert within_share(torch.zeros(3, 4), torch.tensor([0, 1, 1])).item() == 0.0

    L.seed_everything(0)
    model = VDGNS(material_supervision=0.0, material_compactness=2.0)
    model.set_stats(dm.stats)
    batch = dm.make_batch(next(iter(dm.train_dataloader())), dm.noise)
    model.train()
    loss, _ = model.model_step(batch)
    with torch.no_grad():
        p = model.physical_encoding(batch)
        pred = model.predict_normalized(batch.graph, p)
        gns = (pred - model.stats.normalise_acc(batch.graph.target)).pow(2).mean()
        share = within_share(p, batch.video_material)
    assert 0 < share < 1
    assert abs(loss.item() - (gns + 2.0 * share).item()) < 1e-5 * loss.item()
    model.eval()
    evaluated, _ = model.model_step(batch)
    assert abs(evaluated.item() - gns.item()) < 1e-5 * gns.item()
    with pytest.raises(ValueError, match="material_compactness"):
        VDGNS(material_compactness=-1.0)


def test_material_centre_pulls_every_video_to_its_materials_running_mean(dm):
    """``model.material_centre``: each video's squared distance to its material's running mean
    P as the GNS's first layer reads P; every video counts, even one alone in the batch; the
    centres follow the batches; the term moves P, not the GNS; evaluation keeps the GNS loss
    alone and the centres still."""
    centres = torch.tensor([[1.0, 0], [0, 1], [-1, -1], [0, 0]])
    seen = torch.tensor([True, True, True, False])
    reads = torch.tensor([[2.0, 0], [0, 1], [1, 1]])  # (H, P)
    material = torch.tensor([0, 1, 2, 3])
    assert centre_distance(centres.clone(), material, centres, seen, reads).item() == 0.0
    lone = torch.tensor([[1.0, 1.0]])  # one video of material 0, (0, 1) from its centre
    assert centre_distance(lone, torch.tensor([0]), centres, seen, reads).item() == 2.0
    wide = torch.tensor([[2.0, 0.0], [9.0, 9.0]])  # (1, 0) off: read twice; material 3: no centre
    assert centre_distance(wide, torch.tensor([0, 3]), centres, seen, reads).item() == 2.5
    blind = torch.tensor([[0.0, 0], [0, 0], [0, 0]])
    assert centre_distance(lone, torch.tensor([0]), centres, seen, blind).item() == 0.0
    none = torch.zeros(4, dtype=bool)
    assert centre_distance(lone, torch.tensor([0]), centres, none, reads).item() == 0.0

    c, s = torch.zeros(4, 2), torch.zeros(4, dtype=bool)
    update_centres(c, s, torch.tensor([[1.0, 2], [3, 4], [5, 6]]), torch.tensor([0, 0, 2]), 0.9)
    assert torch.equal(s, torch.tensor([True, False, True, False]))
    assert torch.allclose(c[0], torch.tensor([2.0, 3])) and torch.allclose(
        c[2], torch.tensor([5.0, 6])
    )
    update_centres(c, s, torch.tensor([[12.0, 13]]), torch.tensor([0]), 0.9)
    assert torch.allclose(c[0], torch.tensor([3.0, 4])) and torch.allclose(
        c[2], torch.tensor([5.0, 6])
    )

    L.seed_everything(0)
    model = VDGNS(material_supervision=0.0, material_centre=2.0)
    model.set_stats(dm.stats)
    assert "material_centres" in model.state_dict()
    assert "material_centres" not in VDGNS().state_dict()
    batch = dm.make_batch(next(iter(dm.train_dataloader())), dm.noise)
    model.train()
    with torch.no_grad():
        p = model.physical_encoding(batch)
        pred = model.predict_normalized(batch.graph, p)
        gns = (pred - model.stats.normalise_acc(batch.graph.target)).pow(2).mean()
    first, _ = model.model_step(batch)  # no centres yet: the GNS loss alone, then the centres
    assert abs(first.item() - gns.item()) < 1e-5 * gns.item()
    present = torch.unique(batch.video_material)
    assert len(present) >= 2 and model.material_centre_seen[present].all()
    held = model.material_centres.clone()
    reads = model.gns.node_encoder.linears[0].weight[:, -4:]
    distance = centre_distance(p, batch.video_material, held, model.material_centre_seen, reads)
    assert distance > 0
    second, _ = model.model_step(batch)
    assert abs(second.item() - (gns + 2.0 * distance).item()) < 1e-5 * second.item()
    model.zero_grad()
    term = centre_distance(
        model.physical_encoding(batch),
        batch.video_material,
        held,
        model.material_centre_seen,
        reads,
    )
    term.backward()
    assert model.gns.node_encoder.linears[0].weight.grad is None  # the GNS is not moved
    assert any(
        q.grad is not None and q.grad.abs().sum() > 0 for q in model.video_encoder.parameters()
    )
    assert torch.allclose(model.material_centres, held, atol=1e-6)  # the same videos again
    shifted = p + 1.0
    update_centres(
        model.material_centres,
        model.material_centre_seen,
        shifted,
        batch.video_material,
        CENTRE_DECAY,
    )
    assert torch.allclose(
        model.material_centres[present], held[present] + (1 - CENTRE_DECAY), atol=1e-6
    )
    held = model.material_centres.clone()
    model.eval()
    evaluated, _ = model.model_step(batch)
    assert abs(evaluated.item() - gns.item()) < 1e-5 * gns.item()
    assert torch.equal(model.material_centres, held)
    with pytest.raises(ValueError, match="material_centre"):
        VDGNS(material_centre=-1.0)


def test_encoding_noise_reaches_the_gns_in_training_only(dm):
    """``model.encoding_noise``: in training the GNS reads P plus Gaussian noise of that std
    (the material term reads P itself); in evaluation, and at 0, the GNS reads P as it is."""
    L.seed_everything(0)
    model = VDGNS(encoding_noise=0.3)
    model.set_stats(dm.stats)
    batch = dm.make_batch(next(iter(dm.train_dataloader())), dm.noise)
    model.train()
    with torch.no_grad():
        p = model.physical_encoding(batch)
        target = model.stats.normalise_acc(batch.graph.target)
        clean = (model.predict_normalized(batch.graph, p) - target).pow(2).mean()
        ce = torch.nn.functional.cross_entropy(model.material_head(p), batch.video_material)
        torch.manual_seed(7)
        noise = torch.randn_like(p)
        noisy = (model.predict_normalized(batch.graph, p + 0.3 * noise) - target).pow(2).mean()
        torch.manual_seed(7)
        loss, _ = model.model_step(batch)
        assert abs(loss.item() - (noisy + ce).item()) < 1e-5 * loss.item()
        assert abs(noisy.item() - clean.item()) > 1e-3 * clean.item()  # the noise is felt
        torch.manual_seed(8)
        other, _ = model.model_step(batch)
        assert other.item() != loss.item()  # a new draw every step
        model.eval()
        evaluated, _ = model.model_step(batch)
        assert abs(evaluated.item() - clean.item()) < 1e-5 * clean.item()
        model.train()
        model.hparams.encoding_noise = 0.0
        quiet, _ = model.model_step(batch)
        assert abs(quiet.item() - (clean + ce).item()) < 1e-5 * quiet.item()
    assert "encoding_noise" not in {k for k in VDGNS().state_dict()}
    with pytest.raises(ValueError, match="encoding_noise"):
        VDGNS(encoding_noise=-0.1)


@pytest.mark.parametrize("kind", ["baseline", "vdgns"])
def test_mirror_average_makes_predictions_mirror_symmetric_outside_training(dm, kind):
    """``model.mirror_average``: in evaluation the prediction for a mirrored state is the
    mirror of the prediction for the state, and it is the mean of the two single passes; in
    training, and without the option, it is the single pass."""
    from vdgns.data.features import mirror_graph

    L.seed_everything(0)
    model = (VDGNS if kind == "vdgns" else Baseline)(mirror_average=True)
    model.set_stats(dm.stats)
    batch = dm.make_batch(next(iter(dm.val_dataloader())))
    g, gm = batch.graph, mirror_graph(batch.graph, model.stats)
    flip = torch.tensor([-1.0, 1.0])
    with torch.no_grad():
        p = model.physical_encoding(batch)
        model.eval()
        acc, acc_m = model.predict_acceleration(g, p), model.predict_acceleration(gm, p)
        torch.testing.assert_close(acc_m, acc * flip, atol=1e-9, rtol=1e-4)
        model.hparams.mirror_average = False
        single, single_m = model.predict_acceleration(g, p), model.predict_acceleration(gm, p)
        torch.testing.assert_close(acc, 0.5 * (single + single_m * flip), atol=1e-9, rtol=1e-4)
        assert not torch.allclose(single_m, single * flip, rtol=1e-3)  # the GNS alone is not
        model.hparams.mirror_average = True
        model.train()
        torch.testing.assert_close(model.predict_acceleration(g, p), single)
    assert "mirror_average" not in VDGNS().state_dict()


def test_encoding_norm_standardises_p_over_the_batch(dm, tmp_path):
    """``model.encoding_norm``: in training P has mean 0 and std 1 over the batch's videos
    whatever the encoder outputs; in evaluation the running statistics apply (a lone video
    gets the same P alone as in a batch); checkpoints keep it; without it the keys are the
    paper's."""
    L.seed_everything(0)
    model = VDGNS(encoding_norm=True, video_encoder=TABLE2)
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
    again = VDGNS(encoding_norm=True, video_encoder=TABLE2)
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
    baseline = Baseline()
    del baseline._buffers["codes"], baseline.hparams["material_codes"]
    old = pickle.loads(pickle.dumps(baseline))
    assert torch.equal(old.material_code(torch.arange(4)), torch.eye(4))


def test_material_codes_replace_the_one_hot_rows_given(dm, tmp_path):
    """``material_codes`` gives the baseline a fixed P for a material: the GNS reads that code for
    every state of it, the other materials keep their one-hot, and a code of the wrong size or
    an unknown material is refused by name."""
    sand = [-0.93, 0.02, 0.10, -0.92]
    model = Baseline(material_codes={"sand": sand})
    model.set_stats(dm.stats)
    codes = model.material_code(torch.arange(4))
    expected = torch.eye(4)
    expected[MATERIALS.index("sand")] = torch.tensor(sand)
    assert torch.equal(codes, expected)
    batch = dm.make_batch(next(iter(dm.val_dataloader())), stats=model.stats)
    p = model.physical_encoding(batch)
    assert torch.equal(p, expected[batch.material])
    assert (batch.material == MATERIALS.index("sand")).any()
    assert "codes" not in model.state_dict()  # a hyper-parameter: checkpoints keep their keys
    path = tmp_path / "codes.ckpt"
    torch.save(
        {
            "state_dict": model.state_dict(),
            "hyper_parameters": dict(model.hparams),
            "pytorch-lightning_version": L.__version__,
        },
        path,
    )
    again = _load_checkpoint(path, "baseline", "r", path.name, "cpu")  # as evaluate loads it
    assert torch.equal(again.material_code(torch.arange(4)), expected)
    with pytest.raises(ValueError, match="model.material_codes.sand: 3 values"):
        Baseline(material_codes={"sand": [0.0, 0.0, 0.0]})
    with pytest.raises(ValueError, match="unknown material 'clay'"):
        Baseline(material_codes={"clay": sand})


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


def test_validation_and_test_loops_encode_each_video_once(dm):
    """In Lightning's validation and test loops VDGNS encodes each paired video once and gives
    the same metrics as encoding it for every state; training still encodes every batch."""
    model = trained_briefly(VDGNS, dm, steps=4)
    encoded: list[int] = []
    encode = model.encode_video
    model.encode_video = lambda video, lengths=None: (
        encoded.append(len(video)) or encode(video, lengths)
    )
    results = {}
    for reuse in (True, False):
        model.reuse_encodings = reuse
        encoded.clear()
        trainer = L.Trainer(
            logger=False,
            enable_progress_bar=False,
            enable_model_summary=False,
            limit_test_batches=30,
            limit_val_batches=30,
        )
        (results[reuse],) = trainer.test(model, datamodule=dm, verbose=False)
        (val,) = trainer.validate(model, datamodule=dm, verbose=False)
        results[reuse].update(val)
        results[reuse]["encoded"] = sum(encoded)
        assert model._round_encodings is None  # nothing held once a loop ends
    videos, states = 0, 0
    for loader in (dm.test_dataloader(), dm.val_dataloader()):
        drawn = [raw["video_trajectory"] for raw in batches(dm, loader, 30)]
        videos += len(torch.cat(drawn).unique())
        states += sum(map(len, drawn))
    assert results[True].pop("encoded") == videos < states
    assert results[False].pop("encoded") == states
    assert results[True].keys() == results[False].keys() and len(results[True]) >= 10
    for key, value in results[True].items():
        assert value == pytest.approx(results[False][key], rel=1e-5, abs=1e-12), key
