"""The dataset on the real tiny data set: states paired with videos (``PairedSampler``:
class-matched, drawn anew every epoch, split over ranks), one HDF5 handle per process, and
the targets that the integrator turns back into the stored trajectory."""

from __future__ import annotations

import multiprocessing
import os

import numpy as np
import torch

from tests.conftest import batches
from vdgns.data.datamodule import VideoStateDataModule
from vdgns.data.dataset import PairedSampler
from vdgns.models import semi_implicit_euler


def pairing_codes(sampler: PairedSampler) -> np.ndarray:
    """The pairing codes a sampler yields, without the style seeds of re-rendered videos."""
    return np.array([c[0] if isinstance(c, tuple) else c for c in sampler])


def test_class_matched_pairing(dm):
    ds = dm.dataset("train")
    sampler = PairedSampler(ds, seed=0)
    pairs = []
    for epoch in range(3):
        sampler.set_epoch(epoch)
        codes = pairing_codes(sampler)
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
    codes = pairing_codes(PairedSampler(ds, seed=1))
    state, video = np.divmod(codes, ds.n_traj)
    traj = state // len(ds.frames)
    assert np.array_equal(ds.material_index[traj], ds.material_index[video])
    assert (traj == video).any()


def test_distributed_ranks_split_the_states(dm):
    ds = dm.dataset("train")
    ranks = [pairing_codes(PairedSampler(ds, seed=0, num_replicas=2, rank=r)) for r in (0, 1)]
    assert abs(len(ranks[0]) - len(ranks[1])) == 0
    states = [set(r // ds.n_traj) for r in ranks]
    assert len(states[0] & states[1]) <= 1  # disjoint (but for the padding)
    assert len(states[0] | states[1]) == len(ds)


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


def test_evaluation_splits_keep_what_they_read_and_give_the_same_samples(tiny_data):
    """An evaluation split reads each trajectory's positions and each video once and hands the
    same samples as a split that reads every sample from the file; with too small a budget it
    keeps what fits and still gives the same samples."""
    import pickle

    from vdgns.data.dataset import StateDataset

    dm = VideoStateDataModule(root=str(tiny_data))
    assert dm.dataset("train").cache_bytes == 0  # training draws over many videos: read each
    cached = dm.dataset("test")
    assert cached.cache_bytes > 0
    plain = StateDataset(cached.path, cached.history, 100, cached.video_frames)
    small = StateDataset(cached.path, cached.history, 100, cached.video_frames, cache_bytes=3 << 20)
    codes = list(PairedSampler(cached, seed=0, per_epoch=False))[:200]
    for ds in (cached, small):
        for code in codes:
            a, b = ds[code], plain[code]
            assert a.keys() == b.keys()
            for key in a:
                assert torch.equal(torch.as_tensor(a[key]), torch.as_tensor(b[key])), key
    # every trajectory and video the codes touch is held once; the small budget stops in time
    touched = {divmod(c, cached.n_traj)[0] // len(cached.frames) for c in codes}
    videos = {c % cached.n_traj for c in codes}
    assert {k for kind, k in cached._held if kind == "position"} == touched
    assert {k for kind, k in cached._held if kind == "video"} == videos
    assert 0 < small._held_bytes <= 3 << 20 and len(small._held) < len(cached._held)
    # a sample's window is its own array: changing it leaves the held positions as they were
    code = codes[0]
    cached[code]["window"].add_(1.0)
    assert torch.equal(cached[code]["window"], plain[code]["window"])
    # a DataLoader worker starts empty (no copy of the parent's arrays through pickling)
    clone = pickle.loads(pickle.dumps(cached))
    assert clone._held == {} and clone._held_bytes == 0
