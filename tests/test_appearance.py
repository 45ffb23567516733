"""Appearance randomisation (``data.appearance``): training videos re-rendered at every draw
through the generator's renderer, deterministic per (seed, epoch, sample)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch

from data_gen.render import BACKGROUND_DIR
from vdgns.data.appearance import AppearanceConfig
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.dataset import DataError, PairedSampler, StateDataset
from vdgns.data.schema import split_path

RANDOM = {"kind": "random"}


def train_set(data, **appearance) -> StateDataset:
    return StateDataset(
        split_path(data, "train"), appearance=AppearanceConfig(**{**RANDOM, **appearance})
    )


def test_stored_style_gives_the_stored_video(tiny_data):
    """One renderer: drawn with the style it was stored with, a video is the stored one."""
    ds = train_set(tiny_data)
    for k in range(ds.n_traj):
        group = ds.file[ds.names[k]]
        video = ds.restyler.render(k, group, ds.restyler.stored_style(group))
        assert np.array_equal(video, group["video"][: ds.video_frames]), ds.names[k]


def test_restyled_videos_show_the_same_motion(tiny_data):
    """A fresh draw changes the look, never where the blob is (mirrored: mirrored blob)."""
    ds = train_set(tiny_data)
    r = ds.restyler
    group = ds.file[ds.names[0]]
    stored = group["video"][: ds.video_frames]
    looks = set()
    for seed in range(12):
        style = r.draw(np.random.default_rng(seed))
        video = r.render(0, group, style)
        background = r.images[style.background][:, :: -1 if style.mirror else 1]
        blob = (video != background).any(-1)  # the blob: wherever the frame is not background
        mask = r.mask(0, group)[:, :, ::-1] if style.mirror else r.mask(0, group)
        assert not (blob & ~mask).any()  # nothing drawn outside the trajectory's blob
        assert blob.sum() >= 0.9 * mask.sum()  # (a blob pixel may equal the background by chance)
        looks.add((video.tobytes() == stored.tobytes(), style.mirror, style.background))
    assert len(looks) > 3 and any(m for _, m, _ in looks) and not all(m for _, m, _ in looks)


def test_same_seed_same_videos_in_workers_and_epochs(tiny_data):
    """The look is fixed by (seed, epoch, sample): the same in 0 and 2 workers, new each epoch,
    and the pairing is the one without re-rendering (class-matched, never the own trajectory)."""
    out = {}
    for nw in (0, 2):
        dm = VideoStateDataModule(
            root=str(tiny_data), batch_size=4, num_workers=nw, seed=3, appearance=RANDOM
        )
        loader = dm.train_dataloader()
        out[nw] = []
        for epoch in (0, 1):
            loader.sampler.set_epoch(epoch)
            for i, raw in enumerate(loader):
                if i == 3:
                    break
                out[nw].append(raw)
    for a, b in zip(out[0], out[2], strict=True):
        for key in a:
            assert torch.equal(a[key], b[key]), key
    for raw in out[0]:
        assert torch.equal(raw["material"], raw["video_material"])
        assert (raw["trajectory"] != raw["video_trajectory"]).all()
    # the same pairing as with the stored videos, other pixels
    plain = VideoStateDataModule(
        root=str(tiny_data), batch_size=4, seed=3, appearance=AppearanceConfig(kind="stored")
    )
    first = next(iter(plain.train_dataloader()))
    assert torch.equal(first["video_trajectory"], out[0][0]["video_trajectory"])
    assert not torch.equal(first["video"], out[0][0]["video"])
    assert not torch.equal(out[0][0]["video"], out[0][3]["video"])  # epoch 1 looks other


def test_ranks_see_their_share_of_the_same_draws(tiny_data):
    ds = train_set(tiny_data)
    whole = list(PairedSampler(ds, seed=0))
    ranks = [list(PairedSampler(ds, seed=0, num_replicas=2, rank=r)) for r in (0, 1)]
    assert ranks[0] == whole[0::2][: len(ranks[0])] and ranks[1] == whole[1::2][: len(ranks[1])]
    assert all(isinstance(c, tuple) and len(c) == 2 for c in ranks[0])


def test_validation_and_test_videos_are_never_restyled(tiny_data):
    dm = VideoStateDataModule(root=str(tiny_data), appearance=RANDOM)
    assert dm.dataset("train").restyler is not None
    for split in ("test", "sweep"):
        ds = dm.dataset(split)
        assert ds.restyler is None
        assert isinstance(next(iter(PairedSampler(ds, per_epoch=False))), int)


def test_held_out_backgrounds_are_never_drawn(tiny_data):
    ds = train_set(tiny_data, held_out_backgrounds=4)
    r = ds.restyler
    assert len(r.held_out) == 4 and r.held_out == r.names[-4:]
    drawn = {r.names[r.draw(np.random.default_rng(s)).background] for s in range(300)}
    assert drawn == set(r.names[:-4])


def test_bad_appearance_options(tiny_data, tmp_path):
    empty = tmp_path / "empty"
    empty.mkdir()
    with pytest.raises(DataError, match=r"data\.appearance\.backgrounds.*holds no image"):
        train_set(tiny_data, backgrounds=str(empty))
    with pytest.raises(DataError, match=r"held_out_backgrounds=10 leaves no background.*10 photo"):
        train_set(tiny_data, held_out_backgrounds=10)
    with pytest.raises(DataError, match=r"data\.appearance\.kind='fancy'"):
        VideoStateDataModule(root=str(tiny_data), appearance={"kind": "fancy"})
    # a larger pool of one's own photographs
    own = tmp_path / "own"
    shutil.copytree(BACKGROUND_DIR, own)
    ds = train_set(tiny_data, backgrounds=str(own), held_out_backgrounds=9)
    assert ds.restyler.n_drawn == 1
