"""Each plot function returns a Figure with the expected content on small synthetic inputs."""

from __future__ import annotations

import io

import numpy as np
import pytest
from matplotlib.colors import to_hex
from matplotlib.figure import Figure
from PIL import Image

from vdgns.data.schema import MATERIALS
from vdgns.evaluation import metrics as M
from vdgns.evaluation import plots as P

RNG = np.random.default_rng(0)


def _legend_texts(ax) -> list[str]:
    return [t.get_text() for t in ax.get_legend().get_texts()]


def _increase() -> dict:
    levels = {
        lv: {m: 1.0 + lv * (k + 1) for k, m in enumerate(MATERIALS)} for lv in (0.0, 0.5, 1.0)
    }
    return M.noise_increase(levels)


def _summary(T: int = 12) -> dict:
    curves = np.abs(RNG.standard_normal((8, T))).cumsum(axis=1) * 0.01
    curves[0, 5] = np.nan
    return M.summarise_rollouts(curves, np.repeat(np.arange(4), 2))


def _latent() -> tuple[np.ndarray, np.ndarray]:
    labels = np.repeat(np.arange(4), 30)
    pts = np.array([[0, 0], [3, 0], [0, 3], [3, 3]])[labels] + 0.5 * RNG.standard_normal((120, 2))
    return pts, labels


def test_material_colours_are_fixed() -> None:
    assert P.material_colour(0) == P.material_colour("water") == P.MATERIAL_COLOURS["water"]
    assert len(set(P.MATERIAL_COLOURS.values())) == len(MATERIALS)


def test_plot_noise_robustness_one_and_two_models() -> None:
    fig = P.plot_noise_robustness(_increase())
    assert isinstance(fig, Figure)
    ax = fig.axes[0]
    assert len(ax.get_lines()) == 4 + 1  # one per material + the zero line
    assert _legend_texts(ax) == list(MATERIALS)
    assert "noise" in ax.get_xlabel() and "%" in ax.get_ylabel()
    fig2 = P.plot_noise_robustness({"VDGNS": _increase(), "baseline": _increase()})
    ax2 = fig2.axes[0]
    assert len(ax2.get_lines()) == 8 + 1
    styles = {ln.get_linestyle() for ln in ax2.get_lines()[:8]}
    assert styles == {"-", "--"}
    assert _legend_texts(ax2) == [*MATERIALS, "VDGNS", "baseline"]


def test_plot_rollout_error_bands_and_colours() -> None:
    T = 12
    time = 1.0 + 0.01 * np.arange(T)
    fig = P.plot_rollout_error({"VDGNS": _summary(T), "baseline": _summary(T)}, time)
    ax = fig.axes[0]
    assert len(ax.get_lines()) == 8
    assert len(ax.collections) == 8  # one band per model and material
    assert to_hex(ax.get_lines()[0].get_color()) == P.MATERIAL_COLOURS["water"].lower()
    assert ax.get_xlabel() == "Time [s]" and "Wasserstein" in ax.get_ylabel()
    assert any("diverged" in t.get_text() for t in ax.texts)
    single = P.plot_rollout_error(_summary(T), time, band="ci95")
    assert len(single.axes[0].get_lines()) == 4
    with pytest.raises(ValueError, match="shape"):
        P.plot_rollout_error(_summary(T), time[:-1])


def test_rollout_band_is_the_bootstrap_interval() -> None:
    time = 1.0 + 0.01 * np.arange(5)
    mean = np.linspace(0.1, 0.5, 5)
    s = {"water": {"mean": mean, "std": 0.0 * mean, "ci95": 0.0 * mean, "count": 3,
                   "ci_low": mean - 0.05, "ci_high": mean + 0.2, "n_diverged": 0}}  # fmt: skip
    ax = P.plot_rollout_error(s, time).axes[0]  # band "ci95" by default: ci_low .. ci_high
    y = ax.collections[0].get_paths()[0].vertices[:, 1]
    assert y.min() == pytest.approx(0.05) and y.max() == pytest.approx(0.7)
    assert "ci95" in ax.get_title()


def test_plot_friction_sweep_band_is_the_interval() -> None:
    a = np.array([0.0, 22.5, 45.0])
    mean = 1e-8 * np.array([2.0, 3.0, 4.0])
    fig = P.plot_friction_sweep(a, mean, 1e-8 * np.ones(3), interval=(mean - 1e-9, mean + 4e-9))
    y = fig.axes[0].collections[0].get_paths()[0].vertices[:, 1]
    assert y.min() == pytest.approx(1.9) and y.max() == pytest.approx(4.4)


def test_plot_latent_kde_with_sweep_overlay() -> None:
    pts, labels = _latent()
    fig = P.plot_latent_kde(pts, labels)
    ax = fig.axes[0]
    assert len(fig.axes) == 1
    assert _legend_texts(ax) == list(MATERIALS)
    assert "PC 1" in ax.get_xlabel() and "PC 2" in ax.get_ylabel()
    # per material: scatter + filled region + thin + thick contour
    assert len(ax.collections) == 4 * 4
    extra = RNG.random((6, 2))
    fig2 = P.plot_latent_kde(
        pts, labels, extra, np.linspace(0, 45, 6), explained_variance=(0.7, 0.2)
    )
    assert len(fig2.axes) == 2  # the friction-angle colour bar
    assert fig2.axes[1].get_ylabel() == "Friction angle [deg]"
    assert "70%" in fig2.axes[0].get_xlabel()


def test_plot_latent_kde_survives_degenerate_material() -> None:
    pts, labels = _latent()
    pts[labels == 3] = 1.0  # all elastic encodings identical: no KDE, points only
    fig = P.plot_latent_kde(pts, labels)
    assert _legend_texts(fig.axes[0]) == list(MATERIALS)


def test_plot_silhouette_in_seconds() -> None:
    fig = P.plot_silhouette({10: 0.2, 20: 0.5, 40: 0.6}, fps=20)
    line = fig.axes[0].get_lines()[0]
    np.testing.assert_allclose(line.get_xdata(), [0.5, 1.0, 2.0])
    assert fig.axes[0].get_xlabel() == "Video length [s]"
    two = P.plot_silhouette({"a": {10: 0.2}, "b": {10: 0.3}})
    assert len(two.axes[0].get_lines()) == 2


def test_plot_linearity_heat_map_annotated() -> None:
    r2 = np.full((4, 4), 0.97)
    np.fill_diagonal(r2, 1.0)
    r2[0, 1] = np.nan
    fig = P.plot_linearity(r2)
    ax = fig.axes[0]
    assert len(fig.axes) == 2  # heat map + colour bar
    texts = [t.get_text() for t in ax.texts]
    assert len(texts) == 16 and texts.count("1.000") == 4 and "n/a" in texts
    assert [t.get_text() for t in ax.get_xticklabels()] == list(MATERIALS)


def test_plot_linearity_split_with_the_centred_r2() -> None:
    pooled, centred = np.full((4, 4), 0.98), np.full((4, 4), -7.25)
    np.fill_diagonal(pooled, 1.0)
    np.fill_diagonal(centred, 1.0)
    ax = P.plot_linearity(pooled, r2_centred=centred).axes[0]
    texts = np.array([t.get_text() for t in ax.texts]).reshape(4, 4)  # row by row
    assert texts[0, 1] == texts[2, 3] == "0.980"  # above the diagonal: the paper's
    assert texts[1, 0] == texts[3, 2] == "-7.250"  # below: the P-dependent part
    assert (np.diag(texts) == "1.000").all() and "P-dependent" in ax.get_title()


def test_plot_friction_sweep() -> None:
    a = np.linspace(0, 45, 15)
    fig = P.plot_friction_sweep(a, 1e-8 * (2 + a / 45), 1e-9 * np.ones(15),
                                references={"water": 2e-8, "sand": 3e-8})  # fmt: skip
    ax = fig.axes[0]
    assert len(ax.get_lines()) == 3
    np.testing.assert_allclose(ax.get_lines()[0].get_ydata(), 2 + a / 45)
    assert ax.get_xlabel() == "Friction angle [deg]" and "1e-08" in ax.get_ylabel()


def test_plot_figure1_all_and_some_panels() -> None:
    T = 12
    pts, labels = _latent()
    a = np.linspace(0, 45, 5)
    panels = {
        "noise": {"increase": _increase()},
        "rollout": {"summaries": {"VDGNS": _summary(T)}, "time": np.arange(T) * 0.01},
        "latent": {"points_2d": pts, "labels": labels},
        "silhouette": {"by_length": {10: 0.2, 20: 0.5}},
        "linearity": {"r2": np.eye(4) * 0.05 + 0.95},
        "friction": {"angles": a, "mean": 1e-8 * (1 + a), "std": 1e-9 * np.ones(5)},
    }
    fig = P.plot_figure1(panels)
    assert isinstance(fig, Figure)
    assert len(fig.axes) == 6 + 1  # six panels + the R^2 colour bar
    assert all(ax.axison for ax in fig.axes[:6])
    partial = P.plot_figure1({"noise": panels["noise"]})
    assert sum(ax.axison for ax in partial.axes) == 1
    with pytest.raises(ValueError, match="unknown"):
        P.plot_figure1({"nope": {}})
    buf = io.BytesIO()
    fig.savefig(buf, format="png")  # renders on the Agg canvas
    assert buf.getvalue()[:8] == b"\x89PNG\r\n\x1a\n"


def _moving(T: int = 40, N: int = 30) -> tuple[np.ndarray, np.ndarray]:
    start = 0.3 + 0.4 * RNG.random((N, 2))
    true = start[None] + np.linspace(0, 0.2, T)[:, None, None] * np.array([1.0, -1.0])
    pred = true + 0.02 * RNG.standard_normal(true.shape)
    pred[-3:, 0] = np.nan  # a few diverged particles must not break drawing
    return true, pred


def test_plot_rollout_frames() -> None:
    true, pred = _moving()
    fig = P.plot_rollout_frames(true, pred, [0, 10, 39], dt=0.01, t0=1.0, material="sand")
    assert len(fig.axes) == 6
    assert fig.axes[0].get_title() == "t = 1.00 s" and fig.axes[2].get_title() == "t = 1.39 s"
    assert fig.axes[0].get_xlim() == (0.0, 1.0)


def test_write_rollout_gif_is_animated(tmp_path) -> None:
    true, pred = _moving()
    path = P.write_rollout_gif(true, pred, tmp_path / "rollout.gif", stride=5, material="water")
    with Image.open(path) as im:
        assert im.format == "GIF"
        assert im.n_frames == 8 and im.is_animated
        assert im.size == (2 * 160 + 4, 160 + 12)
        assert im.info.get("loop") == 0
    assert (tmp_path / "rollout.gif").stat().st_size < 200_000
