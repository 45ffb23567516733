"""Figures of the paper (Figure 1's six panels, rollout frames, rollout GIFs) from metric numbers.

Each panel function takes the numbers made by :mod:`vdgns.evaluation.metrics`, draws on ``ax`` when given
(else on a new figure) and returns the :class:`~matplotlib.figure.Figure`; callers log it
(``mlflow.log_figure``). Figures are built with :class:`~matplotlib.figure.Figure` on an Agg
canvas, never through pyplot: nothing global is switched and no figure is left open.
A material has the same colour in every plot (:data:`MATERIAL_COLOURS`); models are told apart
by line style (first solid, second dashed, ...).
"""

from __future__ import annotations

import os
from collections.abc import Mapping, Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.figure import Figure
from matplotlib.lines import Line2D
from PIL import Image, ImageDraw

from vdgns.evaluation.metrics import MATERIALS, kde_grid, kde_levels, material_name

__all__ = [
    "MATERIAL_COLOURS",
    "MODEL_LINESTYLES",
    "draw_particles",
    "material_colour",
    "plot_figure1",
    "plot_friction_sweep",
    "plot_latent_kde",
    "plot_linearity",
    "plot_noise_robustness",
    "plot_rollout_error",
    "plot_rollout_frames",
    "plot_silhouette",
    "save_gif",
    "write_rollout_gif",
]

#: One colour per material (Okabe-Ito palette, colour-blind safe), used by every plot.
MATERIAL_COLOURS: dict[str, str] = {
    "water": "#0072B2",
    "snow": "#009E73",
    "sand": "#E69F00",
    "elastic": "#CC79A7",
}
#: Line style of the 1st, 2nd, ... model on a comparison plot.
MODEL_LINESTYLES: tuple[str, ...] = ("-", "--", ":", "-.")
#: Default simulation box, ``((xmin, xmax), (ymin, ymax))``: the unit square.
UNIT_BOX: tuple[tuple[float, float], tuple[float, float]] = ((0.0, 1.0), (0.0, 1.0))
LENGTH_UNIT = "box units"  # positions live in the unit square

Bounds = Sequence[Sequence[float]]
Frame = Image.Image | np.ndarray


def material_colour(m: Any) -> str:
    """Colour of a material (name or class index); grey for an unknown name."""
    return MATERIAL_COLOURS.get(material_name(m), "#555555")


def _new_figure(figsize: tuple[float, float] = (5.0, 4.0), **kwargs: Any) -> Figure:
    fig = Figure(figsize=figsize, layout="constrained", **kwargs)
    FigureCanvasAgg(fig)
    return fig


def _axes(ax: Axes | None, figsize: tuple[float, float] = (5.0, 4.0)) -> tuple[Figure, Axes]:
    if ax is not None:
        return ax.get_figure(), ax
    fig = _new_figure(figsize)
    return fig, fig.add_subplot()


def _is_material_keyed(d: Mapping) -> bool:
    return len(d) > 0 and all(material_name(k) in MATERIALS for k in d)


def _style_legend(ax: Axes, materials: Sequence[str], models: Sequence[str]) -> None:
    """Legend with one colour entry per material and, for several models, one style per model."""
    handles = [Line2D([], [], color=material_colour(m), lw=2, label=m) for m in materials]
    if len(models) > 1 or (models and models[0]):
        handles += [
            Line2D([], [], color="black", ls=MODEL_LINESTYLES[k % len(MODEL_LINESTYLES)], label=n)
            for k, n in enumerate(models)
        ]
    ax.legend(handles=handles, fontsize="small", frameon=False)


# --------------------------------------------------------------------------- Figure 1 panels


def plot_noise_robustness(increase: Mapping[str, Any], ax: Axes | None = None) -> Figure:
    """Top-left: % increase of one-step MSE vs evaluation noise, one line per material.

    ``increase`` is :func:`vdgns.evaluation.metrics.noise_increase`'s ``{material: {level: %}}``, or
    ``{model_name: {material: {level: %}}}`` for several models (solid, dashed, ...).
    """
    fig, ax = _axes(ax)
    models = {"": increase} if _is_material_keyed(increase) else dict(increase)
    materials: list[str] = []
    for k, (_, inc) in enumerate(models.items()):
        ls = MODEL_LINESTYLES[k % len(MODEL_LINESTYLES)]
        for m, by_level in inc.items():
            m = material_name(m)
            levels = sorted(by_level)
            ax.plot(
                levels,
                [by_level[lv] for lv in levels],
                ls=ls,
                marker="o",
                ms=3,
                color=material_colour(m),
            )
            if m not in materials:
                materials.append(m)
    ax.axhline(0.0, color="0.6", lw=0.8)
    ax.set_xlabel("Evaluation noise [fraction of training noise]")
    ax.set_ylabel("One-step MSE increase [%]")
    ax.set_title("Noise robustness")
    _style_legend(ax, materials, list(models))
    return fig


def plot_rollout_error(
    summaries: Mapping[str, Any],
    time: np.ndarray,
    ax: Axes | None = None,
    band: str = "ci95",
) -> Figure:
    """Top-middle: mean Wasserstein distance vs time, with a band, per material and model.

    Args:
        summaries: ``{model_name: summary}`` with summaries from
            :func:`vdgns.evaluation.metrics.summarise_rollouts` (one summary alone is accepted too).
        time: ``(T,)`` time of each frame in seconds.
        band: "std" (mean +- sample std across rollouts), "ci95" (the 95 % interval of the
            mean, ``ci_low`` .. ``ci_high`` of the summary, else mean +- ``ci95``) or "none".
    """
    if band not in ("std", "ci95", "none"):
        raise ValueError(f"band must be 'std', 'ci95' or 'none', got {band!r}")
    fig, ax = _axes(ax)
    models = {"": summaries} if _is_material_keyed(summaries) else dict(summaries)
    time = np.asarray(time, dtype=float)
    materials: list[str] = []
    diverged: list[str] = []
    for k, (name, summary) in enumerate(models.items()):
        ls = MODEL_LINESTYLES[k % len(MODEL_LINESTYLES)]
        for m, s in summary.items():
            m = material_name(m)
            mean = np.asarray(s["mean"], dtype=float)
            if mean.shape != time.shape:
                raise ValueError(
                    f"{name or 'summary'}/{m}: mean has shape {mean.shape}, time {time.shape}"
                )
            c = material_colour(m)
            ax.plot(time, mean, ls=ls, color=c, lw=1.5)
            if band == "ci95" and "ci_low" in s and "ci_high" in s:
                lo, hi = (np.asarray(s[k], dtype=float) for k in ("ci_low", "ci_high"))
                ax.fill_between(time, lo, hi, color=c, alpha=0.15, lw=0)
            elif band != "none":
                w = np.asarray(s[band], dtype=float)
                ax.fill_between(time, mean - w, mean + w, color=c, alpha=0.15, lw=0)
            if s.get("n_diverged", 0):
                diverged.append(f"{name + ' ' if name else ''}{m}: {s['n_diverged']}")
            if m not in materials:
                materials.append(m)
    ax.set_xlabel("Time [s]")
    ax.set_ylabel(f"Wasserstein-1 distance [{LENGTH_UNIT}]")
    ax.set_title("Rollout error" + ("" if band == "none" else f" (band: {band})"))
    ax.set_ylim(bottom=0)
    _style_legend(ax, materials, list(models))
    if diverged:
        ax.text(
            0.01, 0.99, "diverged, left out: " + ", ".join(diverged), transform=ax.transAxes,
            va="top", fontsize="x-small", color="0.3",
        )  # fmt: skip
    return fig


def plot_latent_kde(
    points_2d: np.ndarray,
    labels: np.ndarray | Sequence,
    extra_points: np.ndarray | None = None,
    extra_labels: np.ndarray | None = None,
    ax: Axes | None = None,
    quantile: float = 0.85,
    grid_size: int = 100,
    explained_variance: Sequence[float] | None = None,
    show_points: bool = True,
) -> Figure:
    """Top-right: KDE per material of the 2-D (PCA) encodings; the ``quantile`` contour thick.

    Per material: the region inside the 85 % contour (see :func:`vdgns.evaluation.metrics.kde_levels`)
    lightly filled, thin contours at higher densities and the 85 % contour thick. A material
    whose points admit no 2-D KDE (< 3 points, or on a line) is drawn as points only.

    Args:
        points_2d: ``(S, 2)`` projected encodings of the test videos; ``labels (S,)`` materials.
        extra_points: ``(E, 2)`` more encodings to overlay (e.g. the friction-sweep videos),
            coloured by ``extra_labels (E,)`` (friction angle in degrees), with a colour bar.
        explained_variance: PCA explained-variance ratios, shown in the axis labels.
    """
    fig, ax = _axes(ax, (5.5, 4.5))
    p = np.asarray(points_2d, dtype=float)
    seq = labels.ravel().tolist() if isinstance(labels, np.ndarray) else list(labels)
    names = np.asarray([material_name(m) for m in seq])
    every = p if extra_points is None else np.vstack([p, np.asarray(extra_points, dtype=float)])
    X, Y = kde_grid(every, n=grid_size)
    materials = [m for m in MATERIALS if m in set(names)] + sorted(set(names) - set(MATERIALS))
    for m in materials:
        c = material_colour(m)
        pts = p[names == m]
        if show_points:
            ax.scatter(pts[:, 0], pts[:, 1], s=4, color=c, alpha=0.35, lw=0)
        try:
            density, level = kde_levels(pts, (X, Y), quantile=quantile)
        except ValueError:
            continue
        top = float(density.max())
        if not top > level:
            continue
        ax.contourf(X, Y, density, levels=[level, top], colors=[c], alpha=0.15)
        inner = np.linspace(level, top, 5)[1:-1]
        ax.contour(X, Y, density, levels=inner, colors=[c], linewidths=0.6)
        ax.contour(X, Y, density, levels=[level], colors=[c], linewidths=2.2)
    handles = [Line2D([], [], color=material_colour(m), lw=2.2, label=m) for m in materials]
    if extra_points is not None:
        e = np.asarray(extra_points, dtype=float)
        sc = ax.scatter(
            e[:, 0], e[:, 1], c=extra_labels, cmap="viridis", s=14, marker="^",
            edgecolors="black", linewidths=0.3,
        )  # fmt: skip
        if extra_labels is not None:
            fig.colorbar(sc, ax=ax, label="Friction angle [deg]")
        handles.append(
            Line2D([], [], ls="", marker="^", color="0.5", markeredgecolor="black", label="sweep")
        )
    ev = None if explained_variance is None else [float(v) for v in explained_variance]
    ax.set_xlabel("PC 1 [encoding units]" + (f" ({100 * ev[0]:.0f}% var.)" if ev else ""))
    ax.set_ylabel("PC 2 [encoding units]" + (f" ({100 * ev[1]:.0f}% var.)" if ev else ""))
    ax.set_title(f"Video encodings (thick: {100 * quantile:.0f}% contour)")
    ax.legend(handles=handles, fontsize="small", frameon=False)
    return fig


def plot_silhouette(
    by_length: Mapping[int, float] | Mapping[str, Mapping[int, float]],
    fps: float = 20.0,
    ax: Axes | None = None,
) -> Figure:
    """Bottom-left: silhouette score vs video length in seconds (``frames / fps``).

    ``by_length`` is :func:`vdgns.evaluation.metrics.silhouette_by_length`'s ``{frames: score}``, or
    ``{model_name: {frames: score}}`` for several models.
    """
    fig, ax = _axes(ax)
    first = next(iter(by_length.values()), None)
    models = dict(by_length) if isinstance(first, Mapping) else {"": by_length}
    for k, (name, scores) in enumerate(models.items()):
        lengths = sorted(scores, key=int)
        ax.plot(
            [int(L) / fps for L in lengths],
            [scores[L] for L in lengths],
            ls=MODEL_LINESTYLES[k % len(MODEL_LINESTYLES)],
            marker="o",
            color="black",
            label=name or None,
        )
    ax.set_xlabel("Video length [s]")
    ax.set_ylabel("Silhouette score")
    ax.set_title("Encoding separation vs video length")
    if len(models) > 1:
        ax.legend(fontsize="small", frameon=False)
    return fig


def plot_linearity(
    r2: np.ndarray,
    ax: Axes | None = None,
    labels: Sequence[str] | None = None,
    r2_centred: np.ndarray | None = None,
) -> Figure:
    """Bottom-middle: ``(K, K)`` R^2 heat map of :func:`vdgns.evaluation.metrics.linearity_r2`, annotated.

    With ``r2_centred`` (the R^2 of the P-dependent part, :func:`vdgns.evaluation.metrics.
    linearity_scores`) the map is split: the paper's pooled R^2 above the diagonal, the centred
    one below it (both matrices are symmetric). Colours are clipped at 0; the numbers are not.
    """
    fig, ax = _axes(ax, (5.0, 4.2))
    r2 = np.asarray(r2, dtype=float)
    K = r2.shape[0]
    if r2_centred is not None:
        lower = np.tril_indices(K, -1)
        r2 = r2.copy()
        r2[lower] = np.asarray(r2_centred, dtype=float)[lower]
    labels = list(labels) if labels is not None else list(MATERIALS[:K])
    finite = r2[np.isfinite(r2)]
    vmin = float(np.clip(finite.min(), 0.0, 0.9)) if finite.size else 0.0
    im = ax.imshow(r2, vmin=vmin, vmax=1.0, cmap="viridis")
    for i in range(K):
        for j in range(K):
            v = r2[i, j]
            dark = np.isfinite(v) and v < vmin + 0.6 * (1.0 - vmin)
            ax.text(
                j, i, "n/a" if not np.isfinite(v) else f"{v:.3f}", ha="center", va="center",
                color="white" if dark else "black", fontsize="small",
            )  # fmt: skip
    ax.set_xticks(range(K), labels)
    ax.set_yticks(range(K), labels)
    ax.set_xlabel("Interpolation end material")
    ax.set_ylabel("Interpolation start material")
    if r2_centred is None:
        ax.set_title("Linearity of predictions in the encoding")
    else:
        ax.set_title(
            "Linearity: pooled R² (paper, above), P-dependent R² (below)", fontsize="medium"
        )
    fig.colorbar(im, ax=ax, label="R² [-]")
    return fig


def plot_friction_sweep(
    angles: np.ndarray,
    mean: np.ndarray,
    std: np.ndarray | None = None,
    ax: Axes | None = None,
    scale: float = 1e-8,
    references: Mapping[str, float] | None = None,
    interval: tuple[np.ndarray, np.ndarray] | None = None,
) -> Figure:
    """Bottom-right: one-step MSE (divided by ``scale``) vs friction angle in degrees.

    ``interval`` (``(low (A,), high (A,))``, the 95 % interval of the mean over each angle's
    trajectories) draws the band; without it ``std`` draws a +- band; ``references`` (``{material: MSE}``, e.g. the water and sand test
    MSE) are drawn as dashed horizontal lines in the material colours.
    """
    fig, ax = _axes(ax)
    angles = np.asarray(angles, dtype=float)
    mean = np.asarray(mean, dtype=float) / scale
    ax.plot(angles, mean, marker="o", color="black", label="friction sweep")
    if interval is not None:
        lo, hi = (np.asarray(x, dtype=float) / scale for x in interval)
        ax.fill_between(angles, lo, hi, color="black", alpha=0.12, lw=0)
    elif std is not None:
        s = np.asarray(std, dtype=float) / scale
        ax.fill_between(angles, mean - s, mean + s, color="black", alpha=0.12, lw=0)
    for m, v in (references or {}).items():
        ax.axhline(v / scale, ls="--", color=material_colour(m), label=f"{material_name(m)} (test)")
    ax.set_xlabel("Friction angle [deg]")
    ax.set_ylabel(f"One-step MSE [x{scale:g}]")
    ax.set_title("Friction sweep (water = 0 deg, sand = 45 deg)")
    ax.legend(fontsize="small", frameon=False)
    return fig


def plot_friction_pc1(
    angles: np.ndarray,
    pc1: np.ndarray,
    rho: float,
    references: Mapping[str, float] | None = None,
    reference_std: Mapping[str, float] | None = None,
    ax: Axes | None = None,
) -> Figure:
    """The sweep videos' first principal component of P vs their friction angle (VDGNS).

    One point per sweep video (``angles (K,)`` deg, ``pc1 (K,)``), the Spearman ``rho`` in the
    title; ``references`` (``{material: mean PC1 of its test videos}``, ``reference_std`` their
    std) as dashed lines with a band in the material colours: a sweep that reads friction runs
    from the water line at 0 deg to the sand line at 45 deg.
    """
    fig, ax = _axes(ax)
    ax.scatter(angles, pc1, s=16, color="black", marker="^", label="sweep videos")
    for m, v in (references or {}).items():
        c = material_colour(m)
        ax.axhline(v, ls="--", color=c, label=f"{material_name(m)} (test videos)")
        s = (reference_std or {}).get(m)
        if s is not None and np.isfinite(s):
            ax.axhspan(v - s, v + s, color=c, alpha=0.08, lw=0)
    ax.set_xlabel("Friction angle [deg]")
    ax.set_ylabel("PC 1 of P [encoding units]")
    ax.set_title(f"Sweep videos on PC 1: Spearman rho = {rho:.2f}")
    ax.legend(fontsize="small", frameon=False)
    return fig


#: Figure 1's layout: panel key -> (row, column, drawing function).
FIGURE1_PANELS = {
    "noise": (0, 0, plot_noise_robustness),
    "rollout": (0, 1, plot_rollout_error),
    "latent": (0, 2, plot_latent_kde),
    "silhouette": (1, 0, plot_silhouette),
    "linearity": (1, 1, plot_linearity),
    "friction": (1, 2, plot_friction_sweep),
}


def plot_figure1(panels: Mapping[str, Mapping[str, Any]]) -> Figure:
    """Figure 1 as one 2x3 figure from whatever panels are available.

    ``panels`` maps a key of :data:`FIGURE1_PANELS` ("noise", "rollout", "latent",
    "silhouette", "linearity", "friction") to the keyword arguments of its panel function
    (without ``ax``), e.g. ``{"rollout": {"summaries": ..., "time": t}}``. Missing panels are
    left blank with a note.
    """
    unknown = set(panels) - set(FIGURE1_PANELS)
    if unknown:
        raise ValueError(
            f"unknown Figure 1 panels {sorted(unknown)}; known: {list(FIGURE1_PANELS)}"
        )
    fig = _new_figure((16.0, 9.0))
    grid = fig.subplots(2, 3, squeeze=False)
    for key, (r, c, draw) in FIGURE1_PANELS.items():
        ax = grid[r][c]
        if key in panels:
            draw(**dict(panels[key]), ax=ax)
        else:
            ax.set_axis_off()
            ax.text(0.5, 0.5, f"{key}: not available", ha="center", va="center", color="0.5")
    return fig


# --------------------------------------------------------------------------- rollouts


def plot_rollout_frames(
    true: np.ndarray,
    pred: np.ndarray,
    times: Sequence[int],
    bounds: Bounds = UNIT_BOX,
    dt: float = 0.01,
    t0: float = 0.0,
    colour: str | None = None,
    material: str | None = None,
) -> Figure:
    """True (top row) vs predicted (bottom row) particles ``(T, N, 2)`` at frames ``times``.

    Like the paper's appendix figure, time flows right. Titles give ``t0 + frame * dt`` seconds;
    ``bounds`` is ``((xmin, xmax), (ymin, ymax))``; colour from ``material`` unless given.
    """
    true, pred = np.asarray(true), np.asarray(pred)
    times = list(times)
    c = colour or (material_colour(material) if material else "black")
    fig = _new_figure((2.2 * len(times), 4.6))
    axes = fig.subplots(2, len(times), squeeze=False)
    for k, f in enumerate(times):
        for row, (data, name) in enumerate(((true, "true"), (pred, "predicted"))):
            ax = axes[row][k]
            ax.scatter(data[f, :, 0], data[f, :, 1], s=5, color=c, lw=0)
            ax.set_xlim(*bounds[0])
            ax.set_ylim(*bounds[1])
            ax.set_aspect("equal")
            ax.set_xticks([])
            ax.set_yticks([])
            if row == 0:
                ax.set_title(f"t = {t0 + f * dt:.2f} s", fontsize="small")
            if k == 0:
                ax.set_ylabel(name)
    if material:
        fig.suptitle(material)
    return fig


def _hex_rgb(colour: str) -> tuple[int, int, int]:
    h = colour.lstrip("#")
    return int(h[0:2], 16), int(h[2:4], 16), int(h[4:6], 16)


def draw_particles(
    draw: ImageDraw.ImageDraw,
    xy: np.ndarray,
    bounds: Bounds,
    size: int,
    x_off: int,
    fill: int | tuple[int, int, int],
    radius: float,
) -> None:
    """Draw the finite particles ``xy`` (N, 2) of the box ``bounds`` as discs of ``radius`` px
    on a ``size`` x ``size`` panel whose left edge is at ``x_off`` (y up, row 0 = top)."""
    (x0, x1), (y0, y1) = bounds
    ok = np.isfinite(xy).all(axis=1)
    u = (xy[ok, 0] - x0) / (x1 - x0) * (size - 1)
    v = (1.0 - (xy[ok, 1] - y0) / (y1 - y0)) * (size - 1)  # row 0 = top of the box
    for a, b in zip(u, v):
        if -radius <= a <= size + radius and -radius <= b <= size + radius:
            draw.ellipse(
                [x_off + a - radius, b - radius, x_off + a + radius, b + radius], fill=fill
            )


def write_rollout_gif(
    true: np.ndarray,
    pred: np.ndarray,
    path: str | os.PathLike,
    fps: float = 20.0,
    stride: int = 5,
    bounds: Bounds = UNIT_BOX,
    size: int = 160,
    colour: str | None = None,
    material: str | None = None,
    max_frames: int = 64,
) -> os.PathLike | str:
    """Animated GIF: true (left) and predicted (right) particles ``(T, N, 2)``, side by side.

    Every ``stride``-th frame (at most ``max_frames``), played at ``fps`` frames per second
    (stride 5 of 0.01 s frames at 20 fps is real time); each panel ``size`` x ``size`` px, a
    few-colour palette, looping. Non-finite particles are skipped. Returns ``path``.
    """
    true, pred = np.asarray(true, dtype=float), np.asarray(pred, dtype=float)
    if true.ndim != 3 or pred.ndim != 3 or true.shape[0] != pred.shape[0]:
        raise ValueError(
            f"true and pred must be (T, N, 2) with the same T, got {true.shape}, {pred.shape}"
        )
    fill = _hex_rgb(colour or (material_colour(material) if material else "#000000"))
    frames_idx = list(range(0, true.shape[0], max(1, int(stride))))[:max_frames]
    if len(frames_idx) < 2 and true.shape[0] >= 2:
        frames_idx = [0, true.shape[0] - 1]
    gap = 4
    radius = max(1.0, size / 100)
    # a fixed 4-colour palette: 0 background, 1 divider, 2 text, 3 particles
    palette = [255, 255, 255, 200, 200, 200, 80, 80, 80, *fill] + [0, 0, 0] * 252
    frames: list[Image.Image] = []
    for f in frames_idx:
        img = Image.new("P", (2 * size + gap, size + 12), 0)
        img.putpalette(palette)
        draw = ImageDraw.Draw(img)
        draw.rectangle([size, 0, size + gap - 1, size + 11], fill=1)
        for k, (data, name) in enumerate(((true, "true"), (pred, "predicted"))):
            x_off = k * (size + gap)
            draw.rectangle([x_off, 0, x_off + size - 1, size - 1], outline=1)  # the box walls
            draw_particles(draw, data[f], bounds, size, x_off, 3, radius)
            draw.text((x_off + 3, size), name, fill=2)
        draw.text((2 * size + gap - 34, size), f"{f:4d}", fill=2)
        frames.append(img)
    return save_gif(frames, path, fps)


def save_gif(frames: Sequence[Frame], path: str | os.PathLike, fps: float = 20.0):
    """Write ``frames`` as a looping animated GIF at ``fps`` frames per second; returns ``path``.

    The one animation writer of the project (rollouts, simulations, data previews). A frame is
    a PIL image or an ``(H, W, 3|4)`` uint8 array; each is shown ``1000 / fps`` ms (at least
    20 ms).
    """
    images = [f if isinstance(f, Image.Image) else Image.fromarray(np.asarray(f)) for f in frames]
    if not images:
        raise ValueError(f"{path}: an animation needs at least one frame")
    images[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=images[1:],
        duration=max(20, round(1000 / fps)),
        loop=0,
        optimize=True,
    )
    return path


def plot_rollout_diagnostics(
    summary: Mapping[str, Any],
    diagnostics: Mapping[str, Mapping[str, Any]],
    time: np.ndarray,
    band: str = "std",
    title: str | None = None,
) -> Figure:
    """Three panels over time, per material: W1 (:func:`plot_rollout_error`), the fraction of
    particles outside the box and the mean height error (predicted minus true mean y).

    Args:
        summary: the W1 summary of :func:`vdgns.evaluation.metrics.summarise_rollouts`.
        diagnostics: ``{"outside": summary, "height_error": summary}`` of the same rollouts.
        time: ``(T,)`` time of each frame in seconds.
    """
    fig = _new_figure((15.0, 4.0))
    axes = fig.subplots(1, 3)
    plot_rollout_error(summary, time, ax=axes[0], band=band)
    time = np.asarray(time, dtype=float)
    panels = (
        ("outside", "Particles outside the box [fraction]"),
        ("height_error", f"Mean height error, predicted - true [{LENGTH_UNIT}]"),
    )
    for ax, (key, label) in zip(axes[1:], panels):
        for m, s in diagnostics.get(key, {}).items():
            m = material_name(m)
            mean = np.asarray(s["mean"], dtype=float)
            c = material_colour(m)
            ax.plot(time, mean, color=c, lw=1.5, label=m)
            if band != "none" and band in s:
                w = np.asarray(s[band], dtype=float)
                ax.fill_between(time, mean - w, mean + w, color=c, alpha=0.15, lw=0)
        ax.set_xlabel("Time [s]")
        ax.set_ylabel(label)
        ax.legend(fontsize="small")
    axes[2].axhline(0.0, color="0.5", lw=0.8)
    if title:
        fig.suptitle(title)
    return fig
