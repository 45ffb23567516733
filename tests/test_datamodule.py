"""``VideoStateDataModule`` on the real tiny data set: loaders with workers, noise in
training only, its errors, ``train_first_frame`` and ``material_target_scale``."""

from __future__ import annotations

import lightning as L
import numpy as np
import pytest
import torch

from tests.conftest import batches
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.dataset import DataError, collate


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
