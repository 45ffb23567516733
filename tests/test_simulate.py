"""``python -m vdgns.simulate`` from real tiny runs: video in, trajectory + GIF out, clear errors."""

from __future__ import annotations

import math
import re

import h5py
import mlflow
import numpy as np
import pytest
import torch
from PIL import Image

from vdgns import simulate
from vdgns.simulate import SimulationError, to_model_video

STEPS = 10  # 0.1 s: enough to see the rollout move, cheap on a CPU


@pytest.fixture(scope="module")
def runs(tiny_data, tiny_runs) -> dict:
    return {**tiny_runs, "data": tiny_data}


def sim_args(runs, model: str, *extra) -> list[str]:
    return ["--run-id", runs[model], "--tracking-uri", runs["uri"], "--seconds", "0.1", *extra]


def check_rollout(positions: np.ndarray, diverged_frame: int, n: int) -> None:
    assert positions.shape == (STEPS, n, 2) and positions.dtype == np.float32
    if diverged_frame < 0:
        assert np.isfinite(positions).all()
    else:  # finite up to the flagged frame, NaN from it on
        assert np.isfinite(positions[:diverged_frame]).all()
        assert np.isnan(positions[diverged_frame:]).all()


def gif_frames(path) -> tuple[int, tuple[int, int]]:
    with Image.open(path) as im:
        return im.n_frames, im.size


def test_test_video_and_disc(runs, tmp_path, capsys):
    out = tmp_path / "disc.h5"
    sim = simulate.main(
        sim_args(runs, "vdgns", "--test-video", "2", "--disc", "0.5", "0.45", "0.15",
                 "--out", str(out))
    )  # fmt: skip
    text = capsys.readouterr().out
    assert "test.h5:00002/video (80 frames)" in text and str(out) in text
    assert "rollout:  10 frames (0.10 s)" in text
    # the disc is sampled like the generator's: round(4 pi r^2 / dx^2) particles, at rest
    n = round(4.0 * math.pi * 0.15**2 * 16**2)
    with h5py.File(out, "r") as f:
        positions, window = f["positions"][()], f["initial_window"][()]
        encoding, video = f["encoding"][()], f["video"][()]
        attrs = dict(f.attrs)
        check_rollout(positions, int(attrs["diverged_frame"]), n)
        assert f["time"][()] == pytest.approx(0.01 * np.arange(1, STEPS + 1))
    assert window.shape == (4, n, 2) and (window == window[:1]).all()  # C + 1 identical frames
    assert np.hypot(window[0, :, 0] - 0.5, window[0, :, 1] - 0.45).max() <= 0.15 + 1e-6
    assert attrs["run_id"] == runs["vdgns"] and attrs["model"] == "vdgns"
    assert attrs["video_source"].endswith("test.h5:00002/video") and attrs["material"] == "snow"
    # P is the encoder's output for that video
    with h5py.File(runs["data"] / "test.h5", "r") as f:
        assert np.array_equal(video, f["00002/video"][()])
    model = mlflow.pytorch.load_model(f"runs:/{runs['vdgns']}/model")
    with torch.no_grad():
        expected = model.encode_video(torch.from_numpy(video)[None])[0].numpy()
    np.testing.assert_allclose(encoding, expected, rtol=1e-5, atol=1e-6)
    np.testing.assert_allclose(sim.encoding, encoding)
    frames, size = gif_frames(out.with_suffix(".gif"))
    assert frames == 2 and size == (2 * 160 + 4, 174)  # video | predicted, every 5th frame


def test_converted_video_and_test_state(runs, tmp_path, capsys):
    grey = (np.random.default_rng(0).random((20, 32, 32)) * 255).astype(np.uint8)
    np.save(tmp_path / "grey.npy", grey)
    out, gif = tmp_path / "state.npz", tmp_path / "anim.gif"
    simulate.main(
        sim_args(runs, "vdgns", "--video", str(tmp_path / "grey.npy"), "--test-state", "1",
                 "--out", str(out), "--gif", str(gif))
    )  # fmt: skip
    text = capsys.readouterr().out
    assert "converted: grey frames (32, 32) -> RGB" in text
    assert "converted: resized 32x32 -> 64x64" in text
    assert "20 frames; the model was trained on 80-frame videos" in text
    z = np.load(out)
    with h5py.File(runs["data"] / "test.h5", "r") as f:
        true = f["00001/position"][()]
    n = true.shape[1]
    check_rollout(z["positions"], int(z["diverged_frame"]), n)
    assert np.array_equal(z["initial_window"], true[97:101])  # the state at t = 1 s, C = 3
    assert np.array_equal(z["true_positions"], true[101 : 101 + STEPS])
    assert z["error"].shape == (STEPS,) and (z["error"] >= 0).all()
    assert z["video"].shape == (20, 64, 64, 3) and z["video"].dtype == np.uint8
    assert "resized 32x32 -> 64x64" in str(z["video_notes"])
    assert str(z["material"]) == "water"
    frames, size = gif_frames(gif)
    assert frames == 2 and size == (3 * 160 + 2 * 4, 174)  # video | predicted | true


def test_baseline_takes_a_material_not_a_video(runs, tmp_path, capsys):
    with pytest.raises(SimulationError, match="is a baseline run: it takes no video.*--material"):
        simulate.main(sim_args(runs, "baseline", "--disc", "0.5", "0.5", "0.2"))
    sim = simulate.main(
        sim_args(runs, "baseline", "--disc", "0.5", "0.5", "0.2", "--material", "sand",
                 "--out", str(tmp_path / "b.h5"))
    )  # fmt: skip
    assert sim.model_name == "baseline" and sim.video is None
    np.testing.assert_array_equal(sim.encoding, [0, 0, 1, 0])
    assert sim.positions.shape[0] == STEPS
    assert "video: " in capsys.readouterr().out


def test_mirror_average_flag(runs, tmp_path, capsys):
    """``--mirror-average`` rolls the run out with ``model.mirror_average`` on: the same start,
    another trajectory, and the output says so; without it, the run's own setting (off)."""
    args = ("--disc", "0.4", "0.5", "0.2", "--material", "sand")
    plain = simulate.main(sim_args(runs, "baseline", *args, "--out", str(tmp_path / "a.h5")))
    assert "mirror-averaged" not in capsys.readouterr().out
    mirrored = simulate.main(
        sim_args(runs, "baseline", *args, "--mirror-average", "--out", str(tmp_path / "b.h5"))
    )
    assert "; mirror-averaged" in capsys.readouterr().out
    np.testing.assert_array_equal(mirrored.initial_window, plain.initial_window)
    assert np.abs(mirrored.positions - plain.positions).max() > 1e-6


def test_video_conversions():
    rgba = np.random.default_rng(1).random((5, 64, 64, 4)).astype(np.float32)
    video, notes = to_model_video(rgba)
    assert video.shape == (5, 64, 64, 3) and video.dtype == np.uint8
    assert notes == ["RGBA -> RGB (alpha dropped)", "float32 values in [0, 1] -> uint8 0..255"]
    np.testing.assert_array_equal(video, np.round(rgba[..., :3] * 255).astype(np.uint8))
    first = np.zeros((3, 3, 60, 66), dtype=np.uint8)  # channels first, nearly square
    video, notes = to_model_video(first)
    assert video.shape == (3, 64, 64, 3)
    assert notes[0].startswith("channels first") and "resized 66x60 -> 64x64" in notes[-1]
    same = np.zeros((2, 64, 64, 3), dtype=np.uint8)
    assert to_model_video(same)[1] == []


@pytest.mark.parametrize(
    "array, message",
    [
        (np.zeros(100, dtype=np.uint8), r"shape \(100,\); expected \(F, H, W, 3\)"),
        (np.zeros((0, 64, 64, 3), dtype=np.uint8), "has no frames"),
        (np.zeros((64, 64, 3), dtype=np.uint8), "that is one image"),
        (np.zeros((4, 64, 128, 3), dtype=np.uint8), "aspect ratio 2.00.*crop"),
        (np.zeros((4, 8, 8, 3), dtype=np.uint8), "too small"),
        (np.full((4, 64, 64, 3), 300, dtype=np.int32), r"values in \[300, 300\]"),
        (np.full((4, 64, 64, 3), np.nan), "NaN"),
        (np.array([["a"]]), "must be numbers"),
    ],
)
def test_bad_videos(array, message):
    with pytest.raises(SimulationError, match=message):
        to_model_video(array)


def test_video_files(tmp_path):
    frames = [Image.new("RGB", (48, 48), (10 * i, 0, 0)) for i in range(4)]
    frames[0].save(tmp_path / "a.gif", save_all=True, append_images=frames[1:], duration=50)
    raw, notes = simulate.read_video_file(tmp_path / "a.gif")
    assert raw.shape == (4, 48, 48, 3) and notes == []
    np.savez(tmp_path / "v.npz", video=np.zeros((2, 64, 64, 3), np.uint8))
    assert simulate.read_video_file(tmp_path / "v.npz")[0].shape == (2, 64, 64, 3)
    with pytest.raises(SimulationError, match="no such file"):
        simulate.read_video_file(tmp_path / "missing.npy")
    with pytest.raises(SimulationError, match="unknown format '.txt'"):
        (tmp_path / "v.txt").write_text("x")
        simulate.read_video_file(tmp_path / "v.txt")
    # an mp4 (ffmpeg, lossy): 30 fps, 96 x 96, a red square on black, read back and converted
    import imageio.v3 as iio

    movie = np.zeros((6, 96, 96, 3), np.uint8)
    movie[:, 30:66, 30:66] = [255, 0, 0]
    iio.imwrite(tmp_path / "v.mp4", movie, fps=30)
    raw, notes = simulate.read_video_file(tmp_path / "v.mp4")
    assert raw.shape == (6, 96, 96, 3) and raw.dtype == np.uint8
    assert np.abs(raw[:, 40:56, 40:56].astype(int) - [255, 0, 0]).mean() < 12
    assert raw[:, :20, :20].max() < 30 and "30 fps" in notes[0]
    video, conv = to_model_video(raw)
    assert video.shape == (6, 64, 64, 3) and any("96" in n for n in conv)
    (tmp_path / "bad.mp4").write_bytes(b"\0" * 16)
    with pytest.raises(SimulationError, match="cannot be read as a movie"):
        simulate.read_video_file(tmp_path / "bad.mp4")


def test_command_line_errors(runs, tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)  # nothing is written, but never into the repository
    np.save(tmp_path / "flat.npy", np.zeros(10, dtype=np.uint8))
    cases = [
        (["--run-id", "nope", "--tracking-uri", runs["uri"], "--test-video", "0",
          "--test-state", "0"], "there is no MLflow run 'nope'"),
        (sim_args(runs, "vdgns", "--video", str(tmp_path / "flat.npy"), "--test-state", "0"),
         r"flat.npy has shape \(10,\)"),
        (sim_args(runs, "vdgns", "--test-video", "0", "--disc", "0.9", "0.5", "0.2"),
         "leaves the box: the walls are at x in"),
        (sim_args(runs, "vdgns", "--test-video", "99", "--test-state", "0"),
         "--test_video 99 is out of range: .* holds 8 test trajectories"),
        (sim_args(runs, "vdgns", "--test-state", "0"), "add --video FILE or --test_video K"),
        (sim_args(runs, "vdgns", "--test-video", "0", "--test-state", "0", "--out", "x.txt"),
         "write .h5 or .npz"),
    ]  # fmt: skip
    for argv, message in cases:
        with pytest.raises(SystemExit) as e:
            simulate.cli_main(argv)
        err = capsys.readouterr().err
        assert e.value.code == 2, argv
        assert err.startswith("error: ") and err.count("\n") == 1, err
        assert re.search(message, err), (message, err)


def test_prints_the_material_the_video_is_nearest_to(runs, tmp_path, capsys):
    """P of the video against the P of the run's training videos: nearest mean, probabilities."""
    from vdgns.evaluation import metrics

    sim = simulate.main(
        sim_args(runs, "vdgns", "--test-video", "5", "--disc", "0.5", "0.5", "0.15",
                 "--out", str(tmp_path / "near.h5"))
    )  # fmt: skip
    text = capsys.readouterr().out
    model = mlflow.pytorch.load_model(f"runs:/{runs['vdgns']}/model")
    with h5py.File(runs["data"] / "train.h5", "r") as f:
        names = sorted(f)
        videos = np.stack([f[n]["video"][()] for n in names])
        materials = [f[n].attrs["material"] for n in names]
    with torch.no_grad():
        train = model.encode_video(torch.from_numpy(videos)).double().numpy()
    expect = metrics.nearest_material(train, materials, sim.encoding)
    assert sim.nearest["nearest"] == expect["nearest"] and sim.nearest["n_train"] == 12
    for m, p in expect["probability"].items():
        assert sim.nearest["probability"][m] == pytest.approx(p, abs=1e-4)
    line = re.search(r"material: P is nearest to (\w+) \(.* 12 training videos.*: (.*)\)", text)
    assert line and line.group(1) == expect["nearest"]
    shown = dict(kv.split() for kv in line.group(2).split(", "))
    assert list(shown) == list(expect["distance"])  # nearest first, every material
    probs = re.search(r"linear probe on those videos' P: (.*?);", text).group(1)
    shown = dict(kv.split() for kv in probs.split(", "))  # every material, as rounded
    assert shown == {m: f"{p:.2f}" for m, p in sim.nearest["probability"].items()}
    assert sum(sim.nearest["probability"].values()) == pytest.approx(1, abs=1e-6)
    # this tiny run was not evaluated with EncodingProbe: the print says how to measure it
    assert "how often it is right is not measured" in text
    with h5py.File(tmp_path / "near.h5", "r") as f:
        assert f.attrs["nearest_material"] == expect["nearest"]
        assert f.attrs["probability"] == pytest.approx(max(expect["probability"].values()), 1e-4)

    # without the training videos it says why, and still simulates
    grey = np.zeros((8, 64, 64, 3), dtype=np.uint8)
    np.save(tmp_path / "clip.npy", grey)
    sim = simulate.main(
        sim_args(runs, "vdgns", "--video", str(tmp_path / "clip.npy"), "--disc", "0.5", "0.5",
                 "0.15", "--data-root", str(tmp_path), "--out", str(tmp_path / "b.npz"))
    )  # fmt: skip
    assert sim.nearest is None and sim.positions.shape[0] == STEPS
    assert (
        f"material: not read from P ({tmp_path}/train.h5 does not exist" in capsys.readouterr().out
    )
