"""The paper's metrics as plain numpy functions: arrays in, numbers (or small dicts) out.

One function per quantity of the paper's Table 1 and Figure 1 (see ``docs`` / REFERENCE section 6):

* :func:`one_step_mse`, :func:`one_step_mse_table`, :func:`compare_tables` - Table 1;
* :func:`wasserstein`, :func:`wasserstein_curve`, :func:`summarise_rollouts` - rollout error;
* :func:`noise_increase` - noise robustness;
* :func:`pca_2d`, :func:`kde_levels` - latent-space density;
* :func:`silhouette`, :func:`silhouette_by_length` - encoding quality vs video length;
* :func:`linearity_r2` - linearity between encodings and predicted accelerations;
* :func:`friction_sweep_mse` - one-step MSE per friction angle.

Conventions: spreads are sample standard deviations (``ddof=1``) and 95 % confidence intervals
of the mean (Student t, half-width), never the variance (the authors' "+-" was a variance).
A diverged rollout (NaN/inf positions) never raises: its Wasserstein distance is ``inf`` and the
aggregators leave it out and count it. Only numpy, scipy, scikit-learn and POT are used; POT
(which itself imports torch when installed) is imported only when an exact EMD is needed.
"""

from __future__ import annotations

import csv
import io
from collections.abc import Callable, Mapping, Sequence
from typing import Any

import numpy as np
from scipy import stats
from scipy.optimize import linear_sum_assignment
from scipy.spatial.distance import cdist
from sklearn.decomposition import PCA
from sklearn.metrics import r2_score, silhouette_score

from vdgns.schema import MATERIALS

__all__ = [
    "MATERIALS",
    "ci95_halfwidth",
    "compare_tables",
    "comparison_to_markdown",
    "encoding_variance",
    "friction_sweep_mse",
    "kde_grid",
    "kde_levels",
    "linearity_r2",
    "material_name",
    "noise_increase",
    "one_step_mse",
    "one_step_mse_table",
    "pca_2d",
    "silhouette",
    "silhouette_by_length",
    "summarise_rollouts",
    "table_to_csv",
    "table_to_markdown",
    "wasserstein",
    "wasserstein_curve",
]


# --------------------------------------------------------------------------- helpers


def material_name(m: Any) -> str:
    """Material as its name: an int (or numpy int) is a class index into :data:`MATERIALS`."""
    if isinstance(m, bytes):
        m = m.decode()
    if isinstance(m, (int, np.integer)) and not isinstance(m, bool):
        if not 0 <= int(m) < len(MATERIALS):
            raise ValueError(f"material index {m} is out of range for {MATERIALS}")
        return MATERIALS[int(m)]
    return str(m)


def _material_names(materials: Any, n: int, what: str = "materials") -> list[str]:
    seq = materials.ravel().tolist() if isinstance(materials, np.ndarray) else list(materials)
    names = [material_name(m) for m in seq]
    if len(names) != n:
        raise ValueError(f"{what} has {len(names)} entries but there are {n} samples")
    return names


def _ordered(names: Sequence[str]) -> list[str]:
    """Distinct names, paper order (:data:`MATERIALS`) first, then any others sorted."""
    present = set(names)
    return [m for m in MATERIALS if m in present] + sorted(present - set(MATERIALS))


def ci95_halfwidth(std: np.ndarray | float, n: int) -> np.ndarray | float:
    """Half-width of the 95 % confidence interval of a mean of ``n`` samples with std ``std``.

    Student t: ``t_{0.975, n-1} * std / sqrt(n)``; NaN when ``n < 2``.
    """
    if n < 2:
        return np.full_like(np.asarray(std, dtype=float), np.nan)[()]
    return stats.t.ppf(0.975, n - 1) * np.asarray(std, dtype=float) / np.sqrt(n)


def _std(x: np.ndarray, axis: int = 0) -> np.ndarray:
    """Sample standard deviation (``ddof=1``) along ``axis``; NaN with fewer than 2 samples."""
    x = np.asarray(x, dtype=float)
    if x.shape[axis] < 2:
        return np.full(np.delete(x.shape, axis), np.nan)[()]
    return x.std(axis=axis, ddof=1)


# --------------------------------------------------------------------------- one-step MSE


def one_step_mse(pred: np.ndarray, target: np.ndarray) -> float:
    """Plain mean squared error over all entries, e.g. accelerations ``(N, 2)`` per frame^2.

    Divides by the number of entries (N * 2), unlike the authors' loop, which divided by 4x too
    many and so printed an MSE 4x too low.
    """
    pred, target = np.asarray(pred, dtype=float), np.asarray(target, dtype=float)
    if pred.shape != target.shape:
        raise ValueError(f"pred has shape {pred.shape} but target has {target.shape}")
    return float(np.mean((pred - target) ** 2))


def encoding_variance(encodings: np.ndarray) -> float:
    """The paper's "encoding variance" of one material's videos, ``encodings (S_v, P)``.

    Defined here as the mean over the P dimensions of the per-dimension sample variance
    (``ddof=1``), i.e. ``trace(cov) / P``. NaN with fewer than 2 videos.
    """
    e = np.asarray(encodings, dtype=float)
    if e.ndim != 2:
        raise ValueError(f"encodings must have shape (S, P), got {e.shape}")
    if e.shape[0] < 2:
        return float("nan")
    return float(np.mean(e.var(axis=0, ddof=1)))


def one_step_mse_table(
    per_sample_mse: np.ndarray,
    materials: np.ndarray | Sequence,
    encodings: np.ndarray | None = None,
    encoding_materials: np.ndarray | Sequence | None = None,
) -> dict[str, dict[str, float]]:
    """Table 1 numbers for one model: one-step MSE per material, and (VDGNS) encoding variance.

    Args:
        per_sample_mse: ``(S,)`` one-step MSE of each test sample (state), see :func:`one_step_mse`.
        materials: ``(S,)`` material of each sample, names or class indices.
        encodings: ``(S_v, P)`` physical encodings of the test videos (VDGNS only), or None.
        encoding_materials: ``(S_v,)`` material of each video; defaults to ``materials``
            (then ``S_v`` must equal ``S``).

    Returns:
        ``{material: {"mean", "std", "ci95", "count"[, "encoding_variance"]}}`` in paper order:
        mean of the per-sample MSE, its sample std across samples (``ddof=1``), the 95 % CI
        half-width of the mean (Student t) and the number of samples; encoding variance as in
        :func:`encoding_variance`. Values are unscaled (Table 1 prints them x 1e-8).
    """
    mse = np.asarray(per_sample_mse, dtype=float).ravel()
    names = np.asarray(_material_names(materials, mse.size))
    table: dict[str, dict[str, float]] = {}
    for m in _ordered(names.tolist()):
        x = mse[names == m]
        std = float(_std(x))
        table[m] = {
            "mean": float(x.mean()),
            "std": std,
            "ci95": float(ci95_halfwidth(std, x.size)),
            "count": int(x.size),
        }
    if encodings is not None:
        enc = np.asarray(encodings, dtype=float)
        if enc.ndim != 2:
            raise ValueError(f"encodings must have shape (S_v, P), got {enc.shape}")
        enc_mat = materials if encoding_materials is None else encoding_materials
        enc_names = np.asarray(_material_names(enc_mat, enc.shape[0], "encoding_materials"))
        for m in _ordered(enc_names.tolist()):
            row = table.setdefault(m, {"mean": np.nan, "std": np.nan, "ci95": np.nan, "count": 0})
            row["encoding_variance"] = encoding_variance(enc[enc_names == m])
    return table


def _fmt(x: float, digits: int = 4) -> str:
    return "n/a" if x is None or not np.isfinite(x) else f"{x:.{digits}g}"


def table_to_markdown(table: Mapping[str, Mapping[str, float]], scale: float = 1e-8) -> str:
    """Markdown of a :func:`one_step_mse_table`; MSE columns divided by ``scale`` (x 1e-8)."""
    has_enc = any("encoding_variance" in row for row in table.values())
    unit = f"[x{scale:g}]"
    head = ["Material", "n", f"One-step MSE {unit}", f"Std {unit}", f"95% CI half-width {unit}"]
    if has_enc:
        head.append("Encoding variance")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, row in table.items():
        cells = [
            m,
            str(int(row["count"])),
            _fmt(row["mean"] / scale),
            _fmt(row["std"] / scale),
            _fmt(row["ci95"] / scale),
        ]
        if has_enc:
            cells.append(_fmt(row.get("encoding_variance", np.nan), 3))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


def table_to_csv(table: Mapping[str, Mapping[str, float]]) -> str:
    """CSV of a :func:`one_step_mse_table`, unscaled values at full precision."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["material", "count", "mse_mean", "mse_std", "mse_ci95", "encoding_variance"])
    for m, row in table.items():
        enc = row.get("encoding_variance", np.nan)
        w.writerow(
            [m, int(row["count"])]
            + [repr(float(row[k])) for k in ("mean", "std", "ci95")]
            + [repr(float(enc))]
        )
    return buf.getvalue()


def compare_tables(
    vdgns_table: Mapping[str, Mapping[str, float]],
    baseline_table: Mapping[str, Mapping[str, float]],
) -> dict[str, dict[str, float]]:
    """Table 1 side by side: per material (present in both) VDGNS and baseline MSE and their ratio.

    Returns ``{material: {"vdgns", "vdgns_std", "vdgns_ci95", "baseline", "baseline_std",
    "baseline_ci95", "ratio", "encoding_variance"}}`` with ``ratio = vdgns / baseline`` (mean
    MSEs) and the VDGNS encoding variance (NaN when the VDGNS table has none).
    """
    out: dict[str, dict[str, float]] = {}
    for m in _ordered([k for k in vdgns_table if k in baseline_table]):
        v, b = vdgns_table[m], baseline_table[m]
        out[m] = {
            "vdgns": float(v["mean"]),
            "vdgns_std": float(v["std"]),
            "vdgns_ci95": float(v["ci95"]),
            "baseline": float(b["mean"]),
            "baseline_std": float(b["std"]),
            "baseline_ci95": float(b["ci95"]),
            "ratio": float(v["mean"] / b["mean"]) if b["mean"] != 0 else float("nan"),
            "encoding_variance": float(v.get("encoding_variance", np.nan)),
        }
    return out


def comparison_to_markdown(
    comparison: Mapping[str, Mapping[str, float]], scale: float = 1e-8
) -> str:
    """Markdown in the layout of the paper's Table 1, from :func:`compare_tables`.

    Columns: System | One-step MSE [x scale] VDGNS | Baseline | Ratio | Encoding variance VDGNS;
    "a +- b" is the mean +- the 95 % CI half-width of the mean (not the variance).
    """
    unit = f"[x{scale:g}]"
    head = [
        "System",
        f"One-step MSE {unit} VDGNS",
        f"One-step MSE {unit} Baseline",
        "Ratio VDGNS / Baseline",
        "Encoding variance VDGNS",
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, r in comparison.items():
        cells = [
            m,
            f"{_fmt(r['vdgns'] / scale)} ± {_fmt(r['vdgns_ci95'] / scale, 2)}",
            f"{_fmt(r['baseline'] / scale)} ± {_fmt(r['baseline_ci95'] / scale, 2)}",
            _fmt(r["ratio"], 3),
            _fmt(r["encoding_variance"], 3),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    note = "\n± : 95% confidence interval half-width of the mean over test samples (Student t).\n"
    return "\n".join(lines) + "\n" + note


# --------------------------------------------------------------------------- rollouts


def wasserstein(x: np.ndarray, y: np.ndarray, method: str = "auto") -> float:
    """Wasserstein-1 distance between particle sets ``x (N, D)`` and ``y (M, D)``, same units.

    Uniform weights (1/N, 1/M), Euclidean ground cost. ``method``: "emd" (POT ``ot.emd2``,
    exact network simplex), "assignment" (``linear_sum_assignment``, needs N == M; the optimal
    plan between uniform equal-size sets is a permutation, so the value is the same) or "auto"
    (assignment when N == M, else emd). Returns ``inf`` when any coordinate is non-finite
    (a diverged rollout), never raises for it.
    """
    x, y = np.asarray(x, dtype=np.float64), np.asarray(y, dtype=np.float64)
    if x.ndim != 2 or y.ndim != 2 or x.shape[1] != y.shape[1]:
        raise ValueError(f"particle sets must be (N, D) and (M, D), got {x.shape} and {y.shape}")
    if len(x) == 0 or len(y) == 0:
        raise ValueError("particle sets must not be empty")
    if method not in ("auto", "emd", "assignment"):
        raise ValueError(f"method must be 'auto', 'emd' or 'assignment', got {method!r}")
    if not (np.isfinite(x).all() and np.isfinite(y).all()):
        return float("inf")
    cost = cdist(x, y, metric="euclidean")
    if method == "assignment" or (method == "auto" and len(x) == len(y)):
        if len(x) != len(y):
            raise ValueError(f"method='assignment' needs equal sizes, got {len(x)} and {len(y)}")
        rows, cols = linear_sum_assignment(cost)
        return float(cost[rows, cols].mean())
    import ot  # lazily: POT imports torch (slow) when it is installed; assignment never needs it

    a = np.full(len(x), 1.0 / len(x))
    b = np.full(len(y), 1.0 / len(y))
    return float(ot.emd2(a, b, cost, numItermax=max(100_000, 50 * len(x) * len(y))))


def wasserstein_curve(true: np.ndarray, pred: np.ndarray, method: str = "auto") -> np.ndarray:
    """Per-frame :func:`wasserstein` between ``true (T, N, D)`` and ``pred (T, M, D)`` -> ``(T,)``.

    Frames where the prediction is non-finite get ``inf``.
    """
    true, pred = np.asarray(true), np.asarray(pred)
    if true.ndim != 3 or pred.ndim != 3 or true.shape[0] != pred.shape[0]:
        raise ValueError(
            f"true and pred must be (T, N, D) with the same T, got {true.shape} and {pred.shape}"
        )
    return np.array([wasserstein(t, p, method) for t, p in zip(true, pred)], dtype=float)


def summarise_rollouts(
    curves: np.ndarray, materials: np.ndarray | Sequence, max_error: float | None = None
) -> dict[str, dict[str, Any]]:
    """Mean rollout error over time per material, leaving out diverged rollouts.

    Args:
        curves: ``(R, T)`` per-frame error of each rollout (e.g. :func:`wasserstein_curve`).
        materials: ``(R,)`` material of each rollout, names or class indices.
        max_error: a rollout with any value above this also counts as diverged (None: no limit).

    Returns:
        ``{material: {"mean", "std", "ci95": (T,) arrays, "count": rollouts kept,
        "n_diverged": rollouts left out}}`` in paper order. A rollout is diverged when any of
        its values is non-finite or above ``max_error``. ``std`` is the sample std across kept
        rollouts (``ddof=1``), ``ci95`` the Student-t 95 % half-width of the mean; both NaN
        with fewer than 2 kept rollouts, all three NaN with none.
    """
    c = np.asarray(curves, dtype=float)
    if c.ndim != 2:
        raise ValueError(f"curves must have shape (R, T), got {c.shape}")
    names = np.asarray(_material_names(materials, c.shape[0]))
    ok = np.isfinite(c).all(axis=1)
    if max_error is not None:
        ok &= ~(np.where(np.isfinite(c), c, 0.0) > max_error).any(axis=1)
    out: dict[str, dict[str, Any]] = {}
    for m in _ordered(names.tolist()):
        sel = names == m
        kept = c[sel & ok]
        n = kept.shape[0]
        nan = np.full(c.shape[1], np.nan)
        std = _std(kept) if n >= 2 else nan
        out[m] = {
            "mean": kept.mean(axis=0) if n else nan,
            "std": std,
            "ci95": ci95_halfwidth(std, n) if n >= 2 else nan,
            "count": int(n),
            "n_diverged": int((sel & ~ok).sum()),
        }
    return out


# --------------------------------------------------------------------------- noise robustness


def _mean_of(v: Any) -> float:
    return float(v["mean"]) if isinstance(v, Mapping) else float(v)


def noise_increase(
    mse_by_level: Mapping[float, Mapping[str, Any]],
) -> dict[str, dict[float, float]]:
    """Percent increase of one-step MSE over the zero-noise level, per material and noise level.

    Args:
        mse_by_level: ``{noise level (fraction of the training noise): {material: mean MSE}}``;
            each material value may also be a :func:`one_step_mse_table` row (its "mean" is used).
            Must contain level 0.

    Returns:
        ``{material: {level: 100 * (mse(level) / mse(0) - 1)}}``, levels sorted ascending
        (level 0 gives 0 %), for the materials present at level 0.
    """
    levels = sorted(float(k) for k in mse_by_level)
    by_float = {float(k): v for k, v in mse_by_level.items()}
    if 0.0 not in by_float:
        raise ValueError(f"noise_increase needs the zero-noise level 0.0, got levels {levels}")
    base = {material_name(m): _mean_of(v) for m, v in by_float[0.0].items()}
    out: dict[str, dict[float, float]] = {}
    for m in _ordered(list(base)):
        out[m] = {}
        for lv in levels:
            row = {material_name(k): v for k, v in by_float[lv].items()}
            if m in row:
                out[m][lv] = 100.0 * (_mean_of(row[m]) / base[m] - 1.0)
    return out


# --------------------------------------------------------------------------- latent space


def silhouette(encodings: np.ndarray, labels: np.ndarray | Sequence) -> float:
    """Silhouette score (sklearn, Euclidean) of encodings ``(S, P)`` with material ``labels (S,)``.

    In [-1, 1]: near 1 for well-separated material clusters, near 0 for mixed ones.
    """
    e = np.asarray(encodings, dtype=float)
    names = np.asarray(_material_names(labels, e.shape[0], "labels"))
    k = len(set(names.tolist()))
    if not 2 <= k <= e.shape[0] - 1:
        raise ValueError(
            f"silhouette needs between 2 and S-1 distinct labels, got {k} for S = {e.shape[0]}"
        )
    return float(silhouette_score(e, names, metric="euclidean"))


def silhouette_by_length(
    encodings_by_length: Mapping[int, np.ndarray], labels: np.ndarray | Sequence
) -> dict[int, float]:
    """:func:`silhouette` for each video length (frames fed to the encoder), sorted by length.

    ``encodings_by_length[L]`` is ``(S, P)``: the same S videos cut to their first L frames.
    """
    return {
        int(L): silhouette(encodings_by_length[L], labels)
        for L in sorted(encodings_by_length, key=int)
    }


def pca_2d(encodings: np.ndarray, fit_on: np.ndarray | PCA | None = None) -> tuple[np.ndarray, PCA]:
    """Project encodings ``(S, P)`` on 2 principal components -> ``((S, 2), fitted PCA)``.

    ``fit_on``: None fits on ``encodings``; an array ``(S', P)`` fits on it (e.g. project the
    friction-sweep encodings into the test videos' plane); a fitted PCA is reused as it is.
    """
    e = np.asarray(encodings, dtype=float)
    if isinstance(fit_on, PCA):
        pca = fit_on
    else:
        ref = e if fit_on is None else np.asarray(fit_on, dtype=float)
        if ref.ndim != 2 or min(ref.shape) < 2:
            raise ValueError(
                f"PCA to 2-D needs at least 2 samples of dimension >= 2, got {ref.shape}"
            )
        pca = PCA(n_components=2).fit(ref)
    return pca.transform(e), pca


def kde_grid(
    points_2d: np.ndarray, n: int = 100, pad: float = 0.25
) -> tuple[np.ndarray, np.ndarray]:
    """Meshgrid ``(X, Y)``, each ``(n, n)``, covering ``points_2d (S, 2)`` plus ``pad`` x range."""
    p = np.asarray(points_2d, dtype=float)
    p = p[np.isfinite(p).all(axis=1)]
    lo, hi = p.min(axis=0), p.max(axis=0)
    span = np.where(hi - lo > 0, hi - lo, 1.0)
    lo, hi = lo - pad * span, hi + pad * span
    return np.meshgrid(np.linspace(lo[0], hi[0], n), np.linspace(lo[1], hi[1], n))


def kde_levels(
    points_2d: np.ndarray,
    grid: tuple[np.ndarray, np.ndarray],
    quantile: float = 0.85,
    n_samples: int = 20_000,
    seed: int = 0,
) -> tuple[np.ndarray, float]:
    """Gaussian KDE of ``points_2d (S, 2)`` on ``grid = (X, Y)`` and its ``quantile`` contour level.

    The level is the density value ``c`` of the highest-density region holding ``quantile`` of the
    KDE's probability mass: ``P_kde(density > c) = quantile``, so the contour at ``c`` encloses
    85 % of the mass (the paper's "85th percentile density contour"). It is estimated by Monte
    Carlo (Hyndman 1996): ``c`` is the ``1 - quantile`` quantile of the KDE density at
    ``n_samples`` points drawn from the KDE itself (seeded), which is independent of the grid.

    Returns:
        ``(density, level)``: the density on the grid (same shape as X) and ``c``.
    """
    p = np.asarray(points_2d, dtype=float)
    if p.ndim != 2 or p.shape[1] != 2:
        raise ValueError(f"points_2d must have shape (S, 2), got {p.shape}")
    p = p[np.isfinite(p).all(axis=1)]
    if p.shape[0] < 3:
        raise ValueError(f"a 2-D KDE needs at least 3 finite points, got {p.shape[0]}")
    if not 0.0 < quantile < 1.0:
        raise ValueError(f"quantile must be in (0, 1), got {quantile}")
    try:
        kde = stats.gaussian_kde(p.T)
    except np.linalg.LinAlgError:
        raise ValueError("the points lie on a line (singular covariance): no 2-D KDE") from None
    X, Y = (np.asarray(g, dtype=float) for g in grid)
    density = kde(np.vstack([X.ravel(), Y.ravel()])).reshape(X.shape)
    samples = kde.resample(n_samples, seed=np.random.default_rng(seed))
    level = float(np.quantile(kde(samples), 1.0 - quantile))
    return density, level


# --------------------------------------------------------------------------- linearity


def linearity_r2(
    predict: Callable[[np.ndarray], np.ndarray],
    mean_encodings: np.ndarray,
    n_interp: int = 10,
    endpoints: bool = True,
) -> np.ndarray:
    """R^2 of the linear relation between encodings and predicted accelerations, ``(K, K)``.

    For each pair (i, j) of material mean encodings ``mean_encodings (K, P)``, the encodings
    ``e_a = (1 - a) e_i + a e_j`` for ``a`` in ``linspace(0, 1, n_interp)`` (endpoints a = 0 and
    a = 1 included; ``endpoints=False`` uses the ``n_interp`` interior points of
    ``linspace(0, 1, n_interp + 2)``) are fed to ``predict`` (encoding ``(P,)`` -> accelerations
    ``(N, 2)`` on fixed evaluation states). R^2 = ``r2_score(y_true, y_pred)`` on the flattened
    stack over all ``a``, with ``y_true = predict(e_a)`` (the model) and ``y_pred =
    (1 - a) predict(e_i) + a predict(e_j)`` (the linear hypothesis): the share of the variance
    of the model's predictions the linear interpolation explains.

    The matrix is symmetric (the set of ``a`` is symmetric under a -> 1 - a, so (j, i) uses
    the same encodings); it is computed for i < j and mirrored. The diagonal is 1 by definition
    (all e_a equal e_i: the prediction is trivially linear). A pair whose predictions are
    non-finite gets NaN.
    """
    E = np.asarray(mean_encodings, dtype=float)
    if E.ndim != 2:
        raise ValueError(f"mean_encodings must have shape (K, P), got {E.shape}")
    if n_interp < 1:
        raise ValueError(f"n_interp must be >= 1, got {n_interp}")
    alphas = np.linspace(0.0, 1.0, n_interp) if endpoints else np.linspace(0, 1, n_interp + 2)[1:-1]
    K = E.shape[0]
    ends = [np.asarray(predict(E[i]), dtype=float) for i in range(K)]
    r2 = np.eye(K)
    for i in range(K):
        for j in range(i + 1, K):
            model = np.stack([np.asarray(predict((1 - a) * E[i] + a * E[j])) for a in alphas])
            linear = np.stack([(1 - a) * ends[i] + a * ends[j] for a in alphas])
            if model.shape != linear.shape:
                raise ValueError(
                    f"predict returned shape {model.shape[1:]}, expected {ends[i].shape}"
                )
            if np.isfinite(model).all() and np.isfinite(linear).all():
                r2[i, j] = r2[j, i] = r2_score(model.ravel(), linear.ravel())
            else:
                r2[i, j] = r2[j, i] = np.nan
    return r2


# --------------------------------------------------------------------------- friction sweep


def friction_sweep_mse(
    per_sample_mse: np.ndarray, angles: np.ndarray
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One-step MSE per friction angle: ``(unique angles (A,) deg, mean (A,), std (A,))``.

    ``per_sample_mse (S,)`` and ``angles (S,)`` (degrees) per sample; angles equal to 1e-6 deg
    are grouped; std is the sample std across samples (``ddof=1``, NaN for a single sample).
    """
    mse = np.asarray(per_sample_mse, dtype=float).ravel()
    ang = np.round(np.asarray(angles, dtype=float).ravel(), 6)
    if mse.shape != ang.shape:
        raise ValueError(f"per_sample_mse has {mse.size} entries but angles has {ang.size}")
    uniq = np.unique(ang)
    mean = np.array([mse[ang == a].mean() for a in uniq])
    std = np.array([float(_std(mse[ang == a])) for a in uniq])
    return uniq, mean, std
