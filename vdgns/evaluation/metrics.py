"""The paper's metrics as plain numpy functions: arrays in, numbers (or small dicts) out.

One function per quantity of the paper's Table 1 and Figure 1 (see ``docs/evaluation.md``):

* :func:`one_step_mse`, :func:`one_step_mse_table`, :func:`compare_tables` - Table 1;
* :func:`wasserstein`, :func:`wasserstein_curve`, :func:`summarise_rollouts` - rollout error;
* :func:`noise_increase` - noise robustness;
* :func:`pca_2d`, :func:`kde_levels` - latent-space density;
* :func:`silhouette`, :func:`silhouette_by_length` - encoding quality vs video length;
* :func:`encoding_probe`, :func:`nearest_material` - the material read from P by classifiers
  fitted on the training videos' P (accuracy on unseen videos, confusion);
* :func:`linearity_r2`, :func:`linearity_scores` - linearity between encodings and predicted
  accelerations (the paper's pooled R^2, and the R^2 of the P-dependent part);
* :func:`friction_sweep_mse` - one-step MSE per friction angle; :func:`friction_pc1_correlation`
  - rank correlation of the angle with the sweep videos' first principal component of P.

Conventions: spreads are sample standard deviations (``ddof=1``) and 95 % intervals of the mean,
never the variance (the authors' "+-" was a variance). States of one trajectory are consecutive
frames, strongly correlated, so the intervals come from a bootstrap over trajectories
(:func:`bootstrap_mean_ci`, :func:`bootstrap_ratio_ci`); the Student t interval
(:func:`ci95_halfwidth`) only where samples are independent.
A diverged rollout (NaN/inf positions) never raises: its Wasserstein distance is ``inf`` and the
aggregators leave it out and count it. Only numpy, scipy, scikit-learn and POT are used (and,
for the W1 curves of rollouts, the compiled solver of :mod:`vdgns.models.kernels` where it is
built); POT (which itself imports torch when installed) is imported only when an exact EMD is
needed.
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
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import r2_score, silhouette_score
from sklearn.neighbors import KNeighborsClassifier
from sklearn.pipeline import Pipeline, make_pipeline
from sklearn.preprocessing import StandardScaler

from vdgns.data.schema import MATERIALS

__all__ = [
    "MATERIALS",
    "BOOTSTRAP_RESAMPLES",
    "COMPARISON_CSV_COLUMNS",
    "ONE_STEP_CSV_COLUMNS",
    "bootstrap_mean_ci",
    "bootstrap_ratio_ci",
    "bootstrap_weights",
    "ci95_halfwidth",
    "compare_tables",
    "comparison_to_markdown",
    "confusion",
    "encoding_probe",
    "encoding_probe_to_markdown",
    "encoding_variance",
    "friction_pc1_correlation",
    "friction_sweep_mse",
    "group_sums",
    "height_error_curve",
    "kde_grid",
    "kde_levels",
    "linear_probe",
    "linearity_r2",
    "linearity_scores",
    "material_name",
    "nearest_material",
    "noise_increase",
    "one_step_mse",
    "one_step_mse_table",
    "outside_fraction_curve",
    "pca_2d",
    "pairs_ratio",
    "pairs_to_markdown",
    "rollout_table_markdown",
    "silhouette",
    "silhouette_by_length",
    "summarise_rollouts",
    "table_to_csv",
    "table_to_markdown",
    "variance_share",
    "wasserstein",
    "wasserstein_curve",
    "wasserstein_curves",
]

#: Largest equal-size particle sets whose W1 :func:`wasserstein` (``method="auto"``) solves as an
#: assignment; larger ones go to POT's network simplex. Both are exact (the same value to
#: rounding); this is where the simplex becomes the faster on rollout predictions
#: (docs/benchmarks.md, "(d) Full evaluation of a paper run").
ASSIGNMENT_MAX_POINTS = 128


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


#: Resamples of :func:`bootstrap_mean_ci` (percentile interval; 2000 gives its 2.5 % and 97.5 %
#: quantiles to about +-2 % of the interval's width).
BOOTSTRAP_RESAMPLES = 2000


def group_sums(values: np.ndarray, groups: np.ndarray | Sequence) -> tuple[np.ndarray, np.ndarray]:
    """Per-group sums ``(K, ...)`` and counts ``(K,)`` of ``values (S, ...)``, groups sorted."""
    v = np.asarray(values, dtype=float)
    _, inverse = np.unique(np.asarray(groups).ravel(), return_inverse=True)
    if inverse.size != v.shape[0]:
        raise ValueError(f"groups has {inverse.size} entries but values has {v.shape[0]} rows")
    sums = np.zeros((inverse.max(initial=-1) + 1, *v.shape[1:]))
    np.add.at(sums, inverse, v)
    return sums, np.bincount(inverse, minlength=len(sums)).astype(float)


def bootstrap_weights(
    n_groups: int, n_resamples: int = BOOTSTRAP_RESAMPLES, seed: int = 0
) -> np.ndarray:
    """``(n_resamples, n_groups)`` counts: how often each group is drawn in each resample.

    A resample draws ``n_groups`` groups with replacement (a multinomial draw), seeded.
    """
    rng = np.random.default_rng(seed)
    return rng.multinomial(n_groups, np.full(n_groups, 1.0 / n_groups), size=n_resamples).astype(
        float
    )


def _percentiles(draws: np.ndarray, level: float) -> tuple[np.ndarray, np.ndarray]:
    q = 100.0 * np.array([(1.0 - level) / 2.0, (1.0 + level) / 2.0])
    lo, hi = np.nanpercentile(draws, q, axis=0)
    return lo[()], hi[()]


def bootstrap_mean_ci(
    values: np.ndarray,
    groups: np.ndarray | Sequence | None = None,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[np.ndarray | float, np.ndarray | float]:
    """Percentile bootstrap interval ``(low, high)`` of the mean of ``values`` over groups.

    ``values (S,)`` or ``(S, T)`` (a curve per row); ``groups (S,)``: the trajectory of each row
    (None: every row its own group). Each resample draws the groups with replacement and takes
    the mean over all rows of the drawn groups (the estimator that is reported: the plain mean
    over states). Rows of one trajectory are correlated (consecutive frames), so resampling
    trajectories, not rows, gives an interval of the right width. NaN with fewer than 2 groups.
    Vectorised: one ``(n_resamples, K)`` weight matrix.
    """
    v = np.asarray(values, dtype=float)
    sums, counts = group_sums(v, np.arange(v.shape[0]) if groups is None else groups)
    if len(counts) < 2:
        nan = np.full(v.shape[1:], np.nan)[()]
        return nan, nan
    w = bootstrap_weights(len(counts), n_resamples, seed)
    means = (w @ sums.reshape(len(counts), -1)) / (w @ counts)[:, None]
    lo, hi = _percentiles(means.reshape(n_resamples, *v.shape[1:]), level)
    return lo, hi


def bootstrap_ratio_ci(
    numerator: tuple[np.ndarray, np.ndarray],
    denominator: tuple[np.ndarray, np.ndarray],
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    level: float = 0.95,
    seed: int = 0,
) -> tuple[float, float]:
    """Paired bootstrap interval of ``mean(numerator) / mean(denominator)`` over shared groups.

    Each argument is ``(sums (K,), counts (K,))`` per group (:func:`group_sums`), the same K
    groups in the same order (e.g. the test trajectories evaluated by two models, or at two
    noise levels): one resample draws the same groups for both. NaN with fewer than 2 groups.
    """
    (sn, cn), (sd, cd) = (
        tuple(np.asarray(a, dtype=float) for a in x) for x in (numerator, denominator)
    )
    if not (sn.shape == cn.shape == sd.shape == cd.shape) or sn.ndim != 1:
        raise ValueError(
            f"numerator and denominator need (K,) sums and counts of the same groups, got "
            f"{sn.shape}, {cn.shape}, {sd.shape}, {cd.shape}"
        )
    if len(sn) < 2:
        return float("nan"), float("nan")
    w = bootstrap_weights(len(sn), n_resamples, seed)
    ratio = ((w @ sn) / (w @ cn)) / ((w @ sd) / (w @ cd))
    lo, hi = _percentiles(ratio, level)
    return float(lo), float(hi)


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
    groups: np.ndarray | Sequence | None = None,
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    seed: int = 0,
) -> dict[str, dict[str, float]]:
    """Table 1 numbers for one model: one-step MSE per material, and (VDGNS) encoding variance.

    Args:
        per_sample_mse: ``(S,)`` one-step MSE of each test sample (state), see :func:`one_step_mse`.
        materials: ``(S,)`` material of each sample, names or class indices.
        encodings: ``(S_v, P)`` physical encodings of the test videos (VDGNS only), or None.
        encoding_materials: ``(S_v,)`` material of each video; defaults to ``materials``
            (then ``S_v`` must equal ``S``).
        groups: ``(S,)`` trajectory of each sample: the 95 % interval of the mean is then the
            bootstrap over trajectories (:func:`bootstrap_mean_ci`, ``n_resamples``, ``seed``).
            None: samples are independent (Student t interval).

    Returns:
        ``{material: {"mean", "std", "ci95", "ci_low", "ci_high", "count"[, "n_trajectories",
        "trajectories", "encoding_variance"]}}`` in paper order: mean of the per-sample MSE, its
        sample std across samples (``ddof=1``), the 95 % interval of the mean (``ci_low`` ..
        ``ci_high``; ``ci95`` is its half-width, for a "+-") and the number of samples; with
        ``groups`` also the number of trajectories and ``trajectories = {"id", "sum", "count"}``
        (per-trajectory MSE sums and state counts, for a paired bootstrap of a ratio between two
        models, :func:`bootstrap_ratio_ci`); encoding variance as in :func:`encoding_variance`.
        Values are unscaled (Table 1 prints them x 1e-8).
    """
    mse = np.asarray(per_sample_mse, dtype=float).ravel()
    names = np.asarray(_material_names(materials, mse.size))
    table: dict[str, dict[str, float]] = {}
    traj = None if groups is None else np.asarray(groups).ravel()
    if traj is not None and traj.size != mse.size:
        raise ValueError(f"groups has {traj.size} entries but there are {mse.size} samples")
    for m in _ordered(names.tolist()):
        sel = names == m
        x = mse[sel]
        std = float(_std(x))
        row: dict[str, Any] = {"mean": float(x.mean()), "std": std}
        if traj is None:
            half = float(ci95_halfwidth(std, x.size))
            row.update(ci95=half, ci_low=row["mean"] - half, ci_high=row["mean"] + half)
        else:
            lo, hi = bootstrap_mean_ci(x, traj[sel], n_resamples, seed=seed)
            ids = np.unique(traj[sel])
            sums, counts = group_sums(x, traj[sel])
            row.update(ci95=float(hi - lo) / 2.0, ci_low=float(lo), ci_high=float(hi))
            row["n_trajectories"] = int(ids.size)
            row["trajectories"] = {
                "id": ids.tolist(), "sum": sums.tolist(), "count": counts.astype(int).tolist()
            }  # fmt: skip
        row["count"] = int(x.size)
        table[m] = row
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


def _interval(row: Mapping[str, Any], scale: float, prefix: str = "") -> str:
    """A row's 95 % interval as "[low, high]", or "+- half-width" for rows without its ends."""
    lo, hi = row.get(prefix + "ci_low"), row.get(prefix + "ci_high")
    if lo is None or hi is None:
        return "± " + _fmt(row[prefix + "ci95"] / scale, 2)
    return f"[{_fmt(lo / scale, 3)}, {_fmt(hi / scale, 3)}]"


def table_to_markdown(table: Mapping[str, Mapping[str, float]], scale: float = 1e-8) -> str:
    """Markdown of a :func:`one_step_mse_table`; MSE columns divided by ``scale`` (x 1e-8)."""
    has_enc = any("encoding_variance" in row for row in table.values())
    unit = f"[x{scale:g}]"
    head = ["Material", "n", f"One-step MSE {unit}", f"Std {unit}", f"95% CI of the mean {unit}"]
    if has_enc:
        head.append("Encoding variance")
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, row in table.items():
        cells = [
            m,
            str(int(row["count"])),
            _fmt(row["mean"] / scale),
            _fmt(row["std"] / scale),
            _interval(row, scale),
        ]
        if has_enc:
            cells.append(_fmt(row.get("encoding_variance", np.nan), 3))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines) + "\n"


#: CSV columns of a :func:`one_step_mse_table` (header -> row key).
ONE_STEP_CSV_COLUMNS: dict[str, str] = {
    "count": "count",
    "mse_mean": "mean",
    "mse_std": "std",
    "mse_ci95": "ci95",
    "encoding_variance": "encoding_variance",
    "mse_ci_low": "ci_low",
    "mse_ci_high": "ci_high",
    "n_trajectories": "n_trajectories",
}
#: CSV columns of a :func:`compare_tables` table (header = row key).
COMPARISON_CSV_COLUMNS: tuple[str, ...] = (
    "vdgns", "vdgns_std", "vdgns_ci95", "baseline", "baseline_std", "baseline_ci95", "ratio",
    "encoding_variance", "vdgns_ci_low", "vdgns_ci_high", "baseline_ci_low", "baseline_ci_high",
    "ratio_ci_low", "ratio_ci_high",
)  # fmt: skip


def table_to_csv(
    table: Mapping[str, Mapping[str, Any]],
    columns: Mapping[str, str] | Sequence[str] = ONE_STEP_CSV_COLUMNS,
) -> str:
    """CSV of a per-material table ``{material: {key: value}}``, unscaled, at full precision.

    One ``material`` column, then one per entry of ``columns`` (``{header: row key}``, or the
    keys themselves as headers): :data:`ONE_STEP_CSV_COLUMNS` for a :func:`one_step_mse_table`,
    :data:`COMPARISON_CSV_COLUMNS` for :func:`compare_tables`. Integers are written as integers,
    other numbers with ``repr(float)``, a key the row lacks as an empty cell.
    """
    if not isinstance(columns, Mapping):
        columns = {c: c for c in columns}
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    w.writerow(["material", *columns])
    for m, row in table.items():
        cells = [row.get(k) for k in columns.values()]
        w.writerow([m, *("" if v is None else _csv_number(v) for v in cells)])
    return buf.getvalue()


def _csv_number(v: Any) -> str:
    if isinstance(v, (int, np.integer)) and not isinstance(v, bool):
        return str(int(v))
    return repr(float(v))


def _shared_trajectories(a: Mapping[str, Any], b: Mapping[str, Any]) -> bool:
    """Whether two Table 1 rows carry the per-trajectory sums of the same test trajectories."""
    ta, tb = a.get("trajectories"), b.get("trajectories")
    return bool(ta and tb) and list(ta["id"]) == list(tb["id"])


def compare_tables(
    vdgns_table: Mapping[str, Mapping[str, float]],
    baseline_table: Mapping[str, Mapping[str, float]],
) -> dict[str, dict[str, float]]:
    """Table 1 side by side: per material (present in both) VDGNS and baseline MSE and their ratio.

    Returns ``{material: {"vdgns", "vdgns_std", "vdgns_ci95", "vdgns_ci_low", "vdgns_ci_high",
    "baseline", ... (the same for the baseline), "ratio", "ratio_ci_low", "ratio_ci_high",
    "encoding_variance"}}`` with ``ratio = vdgns / baseline`` (mean MSEs), its 95 % interval
    from a paired bootstrap over the test trajectories (:func:`bootstrap_ratio_ci`, when both
    tables carry the per-trajectory sums of the same trajectories, else NaN) and the VDGNS
    encoding variance (NaN when the VDGNS table has none).
    """
    out: dict[str, dict[str, float]] = {}
    for m in _ordered([k for k in vdgns_table if k in baseline_table]):
        v, b = vdgns_table[m], baseline_table[m]
        row = {}
        for name, t in (("vdgns", v), ("baseline", b)):
            row[name] = float(t["mean"])
            row[f"{name}_std"] = float(t["std"])
            row[f"{name}_ci95"] = float(t["ci95"])
            row[f"{name}_ci_low"] = float(t.get("ci_low", t["mean"] - t["ci95"]))
            row[f"{name}_ci_high"] = float(t.get("ci_high", t["mean"] + t["ci95"]))
        row["ratio"] = float(v["mean"] / b["mean"]) if b["mean"] != 0 else float("nan")
        row["ratio_ci_low"] = row["ratio_ci_high"] = float("nan")
        if _shared_trajectories(v, b):
            tv, tb = v["trajectories"], b["trajectories"]
            row["ratio_ci_low"], row["ratio_ci_high"] = bootstrap_ratio_ci(
                (tv["sum"], tv["count"]), (tb["sum"], tb["count"])
            )
        row["encoding_variance"] = float(v.get("encoding_variance", np.nan))
        out[m] = row
    return out


def comparison_to_markdown(
    comparison: Mapping[str, Mapping[str, float]], scale: float = 1e-8
) -> str:
    """Markdown in the layout of the paper's Table 1, from :func:`compare_tables`.

    Columns: System | One-step MSE [x scale] VDGNS | Baseline | Ratio | Encoding variance VDGNS;
    "a [lo, hi]" is the mean and its 95 % interval (bootstrap over the test trajectories; the
    ratio's paired), "a +- b" the mean +- the interval half-width for tables without the ends.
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
        ratio = _fmt(r["ratio"], 3)
        if np.isfinite(r.get("ratio_ci_low", np.nan)):
            ratio += f" [{_fmt(r['ratio_ci_low'], 3)}, {_fmt(r['ratio_ci_high'], 3)}]"
        cells = [
            m,
            f"{_fmt(r['vdgns'] / scale)} {_interval(r, scale, 'vdgns_')}",
            f"{_fmt(r['baseline'] / scale)} {_interval(r, scale, 'baseline_')}",
            ratio,
            _fmt(r["encoding_variance"], 3),
        ]
        lines.append("| " + " | ".join(cells) + " |")
    note = (
        "\n[lo, hi]: 95% interval of the mean, from a bootstrap over the test trajectories "
        "(the ratio's: paired, the same trajectories for both models).\n"
    )
    return "\n".join(lines) + "\n" + note


def pairs_ratio(
    pairs: Sequence[tuple[Mapping[str, Any], Mapping[str, Any]]],
    n_resamples: int = BOOTSTRAP_RESAMPLES,
    level: float = 0.95,
    seed: int = 0,
) -> dict[str, Any]:
    """VDGNS / baseline over several pairs of runs (e.g. one per training seed), one material.

    ``pairs``: ``(vdgns row, baseline row)`` of each pair, rows of :func:`one_step_mse_table`
    (``"mean"``, and ``"trajectories"`` with the per-trajectory sums where evaluated so).
    ``ratio`` is the ratio of the pairs' means (the mean over the pairs of each model's mean
    MSE, one over the other); its interval is a two-level bootstrap: each resample draws the
    pairs with replacement (the spread between training runs) and, within each drawn pair, its
    test trajectories with replacement, the same for both models (the spread of the test set).
    Where a pair lacks the per-trajectory sums of the same trajectories, only the pairs are
    drawn. NaN interval with fewer than 2 pairs. With a handful of pairs the interval is rough:
    it cannot show a spread between runs larger than the pairs it has seen.

    Returns ``{"ratio", "ci_low", "ci_high", "vdgns", "baseline", "ratios": [per pair],
    "pairs": n, "levels": "pairs and trajectories" | "pairs"}``.
    """
    v = np.array([float(a["mean"]) for a, _ in pairs])
    b = np.array([float(x["mean"]) for _, x in pairs])
    if len(pairs) == 0:
        raise ValueError("pairs_ratio needs at least one pair of runs")
    nested = all(_shared_trajectories(a, x) for a, x in pairs)
    out: dict[str, Any] = {
        "ratio": float(v.mean() / b.mean()) if b.mean() != 0 else float("nan"),
        "ci_low": float("nan"),
        "ci_high": float("nan"),
        "vdgns": float(v.mean()),
        "baseline": float(b.mean()),
        "ratios": [float(r) for r in v / b],
        "pairs": len(pairs),
        "levels": "pairs and trajectories" if nested else "pairs",
    }
    if len(pairs) < 2:
        return out
    vs = np.tile(v, (n_resamples, 1))
    bs = np.tile(b, (n_resamples, 1))
    if nested:
        for i, (a, x) in enumerate(pairs):
            ta, tb = a["trajectories"], x["trajectories"]
            w = bootstrap_weights(len(ta["id"]), n_resamples, seed + 1 + i)
            vs[:, i] = (w @ np.asarray(ta["sum"], float)) / (w @ np.asarray(ta["count"], float))
            bs[:, i] = (w @ np.asarray(tb["sum"], float)) / (w @ np.asarray(tb["count"], float))
    drawn = bootstrap_weights(len(pairs), n_resamples, seed)
    lo, hi = _percentiles((drawn * vs).sum(1) / (drawn * bs).sum(1), level)
    out["ci_low"], out["ci_high"] = float(lo), float(hi)
    return out


def pairs_to_markdown(
    table: Mapping[str, Mapping[str, Any]], labels: Sequence[str], scale: float = 1e-8
) -> str:
    """Markdown of ``{material: pairs_ratio(...)}``; ``labels`` name the pairs (e.g. run ids)."""
    unit = f"[x{scale:g}]"
    n = len(labels)
    head = [
        "System",
        f"One-step MSE {unit} VDGNS, mean of {n} runs",
        f"One-step MSE {unit} Baseline, mean of {n} runs",
        "Ratio of the means [95% CI]",
        *(f"Ratio, pair {label}" for label in labels),
    ]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for m, r in table.items():
        ratio = _fmt(r["ratio"], 3)
        if np.isfinite(r["ci_low"]):
            ratio += f" [{_fmt(r['ci_low'], 3)}, {_fmt(r['ci_high'], 3)}]"
        cells = [m, _fmt(r["vdgns"] / scale), _fmt(r["baseline"] / scale), ratio]
        lines.append("| " + " | ".join(cells + [_fmt(x, 3) for x in r["ratios"]]) + " |")
    levels = {r["levels"] for r in table.values()}
    drawn = "the pairs" if levels == {"pairs"} else "the pairs, then each pair's test trajectories"
    note = (
        f"\n[lo, hi]: 95% interval of the ratio of the means, from a bootstrap that draws "
        f"{drawn} with replacement ({BOOTSTRAP_RESAMPLES} resamples; with few pairs a rough "
        f"interval: it cannot show a spread between runs larger than the pairs it has seen).\n"
    )
    return "\n".join(lines) + "\n" + note


# --------------------------------------------------------------------------- rollouts


def wasserstein(x: np.ndarray, y: np.ndarray, method: str = "auto") -> float:
    """Wasserstein-1 distance between particle sets ``x (N, D)`` and ``y (M, D)``, same units.

    Uniform weights (1/N, 1/M), Euclidean ground cost. ``method``: "emd" (POT ``ot.emd2``,
    exact network simplex), "assignment" (``linear_sum_assignment``, needs N == M; the optimal
    plan between uniform equal-size sets is a permutation, so the value is the same) or "auto"
    (assignment when N == M <= :data:`ASSIGNMENT_MAX_POINTS`, else emd: the faster of the two).
    Returns ``inf`` when any coordinate is non-finite (a diverged rollout), never raises for it.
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
    small = len(x) == len(y) and len(x) <= ASSIGNMENT_MAX_POINTS
    if method == "assignment" or (method == "auto" and small):
        if len(x) != len(y):
            raise ValueError(f"method='assignment' needs equal sizes, got {len(x)} and {len(y)}")
        rows, cols = linear_sum_assignment(cost)
        return float(cost[rows, cols].mean())
    import ot  # lazily: POT imports torch (slow) when it is installed; assignment never needs it

    a = np.full(len(x), 1.0 / len(x))
    b = np.full(len(y), 1.0 / len(y))
    return float(ot.emd2(a, b, cost, numItermax=max(100_000, 50 * len(x) * len(y))))


def _compiled_w1(method: str, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> Callable | None:
    """The compiled W1 solver for ``pairs`` under ``method``, or None for the per-frame path."""
    if method not in ("auto", "compiled"):
        return None
    fits = all(t.ndim == 3 and t.shape == p.shape and t.shape[1] > 0 for t, p in pairs)
    from vdgns.models import kernels

    op = kernels.w1_curves() if fits else None
    if method == "compiled" and op is None:
        raise ValueError(
            "method='compiled' needs the compiled kernels (vdgns.models.kernels) and true and "
            f"predicted rollouts of the same shape, got {[(t.shape, p.shape) for t, p in pairs]}"
        )
    return op


def _w1_by_op(op: Callable, pairs: Sequence[tuple[np.ndarray, np.ndarray]]) -> list[np.ndarray]:
    import torch

    def f64(a: np.ndarray) -> torch.Tensor:
        return torch.from_numpy(np.ascontiguousarray(a, dtype=np.float64))

    curves = op([f64(t) for t, _ in pairs], [f64(p) for _, p in pairs])
    return [c.numpy() for c in curves]


def wasserstein_curve(true: np.ndarray, pred: np.ndarray, method: str = "auto") -> np.ndarray:
    """Per-frame :func:`wasserstein` between ``true (T, N, D)`` and ``pred (T, M, D)`` -> ``(T,)``.

    Frames where the prediction is non-finite get ``inf``. ``method`` as :func:`wasserstein`,
    or "compiled": the exact assignment of every frame in C++, each started from the previous
    frame's dual potentials (:func:`vdgns.models.kernels.w1_curves`; needs ``N == M``). "auto"
    takes it wherever it is built and the sizes are equal (the same values up to rounding,
    several times faster: docs/benchmarks.md, "(d) Full evaluation of a paper run").
    """
    return wasserstein_curves([(true, pred)], method)[0]


def wasserstein_curves(
    pairs: Sequence[tuple[np.ndarray, np.ndarray]], method: str = "auto", workers: int = 1
) -> list[np.ndarray]:
    """:func:`wasserstein_curve` of every ``(true, pred)`` pair, in order, on ``workers`` threads.

    The compiled solver ("auto" where it is built, "compiled") runs the pairs on torch's threads
    (``torch.get_num_threads()``); the Python solvers (scipy's assignment, POT's simplex) on
    ``workers`` threads, as they release the GIL. The values are those of the serial loop.
    """
    pairs = [(np.asarray(t), np.asarray(p)) for t, p in pairs]
    op = _compiled_w1(method, pairs)
    if op is not None:
        return _w1_by_op(op, pairs)

    def curve(tp: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
        t, p = tp
        if t.ndim != 3 or p.ndim != 3 or t.shape[0] != p.shape[0]:
            raise ValueError(
                f"true and pred must be (T, N, D) with the same T, got {t.shape} and {p.shape}"
            )
        return np.array([wasserstein(a, b, method) for a, b in zip(t, p)], dtype=float)

    if workers <= 1 or len(pairs) <= 1:
        return [curve(tp) for tp in pairs]
    from concurrent.futures import ThreadPoolExecutor

    with ThreadPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(curve, pairs))


def outside_fraction_curve(pred: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """Per frame, the fraction of the particles of ``pred (T, N, 2)`` outside the box ``bounds``
    ((2, 2): [[x_lo, x_hi], [y_lo, y_hi]]) -> ``(T,)``; NaN for frames with non-finite positions."""
    pred, b = np.asarray(pred, dtype=float), np.asarray(bounds, dtype=float)
    if pred.ndim != 3 or b.shape != (2, 2):
        raise ValueError(f"pred must be (T, N, 2) and bounds (2, 2), got {pred.shape}, {b.shape}")
    out = ((pred < b[:, 0]) | (pred > b[:, 1])).any(axis=2).mean(axis=1)
    return np.where(np.isfinite(pred).all(axis=(1, 2)), out, np.nan)


def height_error_curve(true: np.ndarray, pred: np.ndarray) -> np.ndarray:
    """Per frame, the mean height of ``pred (T, M, 2)`` minus that of ``true (T, N, 2)`` -> ``(T,)``
    (box units; negative: the prediction sinks). NaN for frames with non-finite positions."""
    true, pred = np.asarray(true, dtype=float), np.asarray(pred, dtype=float)
    if true.ndim != 3 or pred.ndim != 3 or true.shape[0] != pred.shape[0]:
        raise ValueError(
            f"true and pred must be (T, N, D) with the same T, got {true.shape} and {pred.shape}"
        )
    return pred[:, :, 1].mean(axis=1) - true[:, :, 1].mean(axis=1)


def summarise_rollouts(
    curves: np.ndarray, materials: np.ndarray | Sequence, max_error: float | None = None
) -> dict[str, dict[str, Any]]:
    """Mean rollout error over time per material, leaving out diverged rollouts.

    Args:
        curves: ``(R, T)`` per-frame error of each rollout (e.g. :func:`wasserstein_curve`).
        materials: ``(R,)`` material of each rollout, names or class indices.
        max_error: a rollout with any value above this also counts as diverged (None: no limit).

    Returns:
        ``{material: {"mean", "std", "ci_low", "ci_high", "ci95": (T,) arrays, "count":
        rollouts kept, "n_diverged": rollouts left out}}`` in paper order. A rollout is diverged
        when any of its values is non-finite or above ``max_error``. ``std`` is the sample std
        across kept rollouts (``ddof=1``); ``ci_low`` .. ``ci_high`` the 95 % interval of the
        mean from a bootstrap over the rollouts (one per trajectory, :func:`bootstrap_mean_ci`),
        ``ci95`` its half-width; NaN with fewer than 2 kept rollouts, all NaN with none.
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
        lo, hi = bootstrap_mean_ci(kept) if n >= 2 else (nan, nan)
        out[m] = {
            "mean": kept.mean(axis=0) if n else nan,
            "std": std,
            "ci_low": lo,
            "ci_high": hi,
            "ci95": (hi - lo) / 2.0,
            "count": int(n),
            "n_diverged": int((sel & ~ok).sum()),
        }
    return out


def rollout_table_markdown(
    time: np.ndarray,
    summary: Mapping[str, Mapping[str, Any]],
    diagnostics: Mapping[str, Mapping[str, Mapping[str, Any]]],
    at: Sequence[float] = (2.0, 3.0, 4.0),
) -> str:
    """Markdown table per material: W1, the fraction of particles outside the box and the mean
    height error at the frames nearest the times ``at`` (seconds; those beyond the last frame
    give the last one), means over the rollouts of :func:`summarise_rollouts` summaries."""
    time = np.asarray(time, dtype=float)
    cols = sorted({int(np.argmin(np.abs(time - t))) for t in at})
    head = " | ".join(f"t = {time[i]:.2f} s" for i in cols)
    lines = [
        f"| material | quantity | {head} |",
        "| --- | --- |" + " --- |" * len(cols),
    ]
    rows = (
        ("W1 [box units]", summary),
        ("outside the box [fraction]", diagnostics.get("outside", {})),
        ("height error [box units]", diagnostics.get("height_error", {})),
    )
    for m in _ordered([material_name(k) for k in summary]):
        for label, table in rows:
            s = {material_name(k): v for k, v in table.items()}.get(m)
            if s is None:
                continue
            mean = np.asarray(s["mean"], dtype=float)
            lines.append(f"| {m} | {label} | " + " | ".join(_fmt(mean[i]) for i in cols) + " |")
    return "\n".join(lines) + "\n"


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


# --------------------------------------------------------------------------- encoding probe


def linear_probe(encodings: np.ndarray, labels: np.ndarray | Sequence, C: float = 1.0) -> Pipeline:
    """A linear classifier of the material from P: logistic regression on standardised P.

    ``encodings (S, P)`` with material ``labels (S,)`` (names or class indices); the scaler is
    fitted on these encodings too (a constant dimension is left unscaled). ``C``: inverse L2
    strength of sklearn's :class:`~sklearn.linear_model.LogisticRegression` (lbfgs, multinomial).
    The fitted pipeline's ``classes_`` are material names; ``predict_proba`` gives the
    probability of each.
    """
    e = np.asarray(encodings, dtype=float)
    if e.ndim != 2:
        raise ValueError(f"encodings must have shape (S, P), got {e.shape}")
    names = _material_names(labels, e.shape[0], "labels")
    if len(set(names)) < 2:
        raise ValueError(f"a classifier needs at least 2 materials, got {sorted(set(names))}")
    model = make_pipeline(StandardScaler(), LogisticRegression(C=C, max_iter=5000))
    return model.fit(e, names)


def confusion(
    true: np.ndarray | Sequence, predicted: np.ndarray | Sequence, materials: Sequence[str]
) -> np.ndarray:
    """``(K, K)`` counts: row = true material, column = predicted, in the order ``materials``."""
    t = _material_names(true, len(true), "true")
    p = _material_names(predicted, len(t), "predicted")
    index = {m: i for i, m in enumerate(materials)}
    out = np.zeros((len(materials), len(materials)), dtype=int)
    for a, b in zip(t, p):
        out[index[a], index[b]] += 1
    return out


def _silhouette_or_nan(encodings: np.ndarray, labels: Sequence) -> float:
    try:
        return silhouette(encodings, labels)
    except ValueError:  # fewer than 2 materials, or as many as videos
        return float("nan")


def variance_share(encodings: np.ndarray, groups: np.ndarray | Sequence) -> float:
    """Share of the total variance of ``encodings (S, P)`` that lies between ``groups (S,)``.

    ``1 - (sum of squares within the groups) / (total sum of squares)`` (eta squared of a
    one-way analysis of variance, summed over the P dimensions): 1 when P is constant within
    each group, 0 when the group means coincide. With groups = material it says how much of P
    is the material; with groups = background photograph, how much is the photograph. NaN
    when P is constant.
    """
    e = np.asarray(encodings, dtype=float)
    g = np.asarray([str(x) for x in (groups.ravel() if isinstance(groups, np.ndarray) else groups)])
    if e.ndim != 2 or len(g) != len(e):
        raise ValueError(f"encodings (S, P) and S groups needed, got {e.shape} and {len(g)}")
    total = ((e - e.mean(0)) ** 2).sum()
    if not total > 0:
        return float("nan")
    within = sum(((e[g == k] - e[g == k].mean(0)) ** 2).sum() for k in np.unique(g))
    return float(1.0 - within / total)


def encoding_probe(
    train_encodings: np.ndarray,
    train_labels: np.ndarray | Sequence,
    test_encodings: np.ndarray,
    test_labels: np.ndarray | Sequence,
    k: int = 5,
    C: float = 1.0,
) -> dict[str, Any]:
    """How well P tells the material of videos the classifiers never saw.

    Two classifiers are fitted on the training videos' P (``train_encodings (S, P)``,
    ``train_labels (S,)``) and scored on the test videos' (``(S', P)``, ``(S',)``): the
    :func:`linear_probe` and a k-nearest-neighbour vote (Euclidean, on P standardised with the
    training scaler, ``k`` clipped to S). Silhouettes (:func:`silhouette`, raw P) of both sets.

    Returns:
        ``{"materials": [K] (rows/columns of the confusions, paper order), "linear_acc_test",
        "linear_acc_train" (on the videos it was fitted on), "knn_acc_test", "k",
        "silhouette_test", "silhouette_train", "chance" (share of the most common test
        material: what a constant guess scores), "confusion" (K, K) counts of the linear probe
        on the test videos (row: true, column: predicted), "knn_confusion" (K, K),
        "predicted" [S'] the linear probe's material per test video, "n_train", "n_test"}``.
        Silhouettes are NaN where undefined (one material, or one video per material).
    """
    tr, te = np.asarray(train_encodings, dtype=float), np.asarray(test_encodings, dtype=float)
    if tr.ndim != 2 or te.ndim != 2 or tr.shape[1] != te.shape[1]:
        raise ValueError(
            f"train and test encodings must be (S, P) with the same P, got {tr.shape} and "
            f"{te.shape}"
        )
    if k < 1:
        raise ValueError(f"k must be >= 1, got {k}")
    y_tr = _material_names(train_labels, tr.shape[0], "train_labels")
    y_te = _material_names(test_labels, te.shape[0], "test_labels")
    materials = _ordered(y_tr + y_te)
    linear = linear_probe(tr, y_tr, C)
    pred = linear.predict(te).tolist()
    k = min(int(k), tr.shape[0])
    scaler = linear[0]
    knn = KNeighborsClassifier(n_neighbors=k).fit(scaler.transform(tr), y_tr)
    knn_pred = knn.predict(scaler.transform(te)).tolist()
    counts = np.array([y_te.count(m) for m in materials])
    return {
        "materials": materials,
        "linear_acc_test": float(np.mean(np.array(pred) == np.array(y_te))),
        "linear_acc_train": float(np.mean(linear.predict(tr) == np.array(y_tr))),
        "knn_acc_test": float(np.mean(np.array(knn_pred) == np.array(y_te))),
        "k": k,
        "silhouette_test": _silhouette_or_nan(te, y_te),
        "silhouette_train": _silhouette_or_nan(tr, y_tr),
        "chance": float(counts.max() / counts.sum()),
        "confusion": confusion(y_te, pred, materials),
        "knn_confusion": confusion(y_te, knn_pred, materials),
        "predicted": pred,
        "n_train": int(tr.shape[0]),
        "n_test": int(te.shape[0]),
    }


def encoding_probe_to_markdown(probe: Mapping[str, Any]) -> str:
    """The numbers of :func:`encoding_probe` and its linear probe's confusion as Markdown."""
    rows = [
        ("linear probe accuracy, test videos", probe["linear_acc_test"]),
        ("linear probe accuracy, training videos (fitted on)", probe["linear_acc_train"]),
        (f"{probe['k']}-NN accuracy, test videos", probe["knn_acc_test"]),
        ("silhouette, test videos", probe["silhouette_test"]),
        ("silhouette, training videos", probe["silhouette_train"]),
        ("chance (most common test material)", probe["chance"]),
    ]
    for split in ("test", "train"):
        for what in ("material", "background"):
            key = f"{what}_share_{split}"
            if key in probe:
                rows.append((f"share of P's variance between {what}s, {split} videos", probe[key]))
    lines = ["| quantity | value |", "|---|---|"]
    lines += [f"| {name} | {_fmt(v, 3)} |" for name, v in rows]
    materials = list(probe["materials"])
    lines += ["", "Linear probe on the test videos (row: true material, column: predicted):", ""]
    lines += ["| true \\ predicted | " + " | ".join(materials) + " | recall |"]
    lines += ["|" + "---|" * (len(materials) + 2)]
    for m, row in zip(materials, np.asarray(probe["confusion"])):
        recall = row[materials.index(m)] / row.sum() if row.sum() else float("nan")
        lines.append(f"| {m} | " + " | ".join(str(int(c)) for c in row) + f" | {_fmt(recall, 3)} |")
    return "\n".join(lines) + "\n"


def nearest_material(
    train_encodings: np.ndarray,
    train_labels: np.ndarray | Sequence,
    encoding: np.ndarray,
    C: float = 1.0,
) -> dict[str, Any]:
    """Which material one encoding ``(P,)`` is nearest to, by the training videos' P.

    Two readings, both on P standardised with the training videos' scaler: the Euclidean
    distance to each material's mean training encoding, and the probability of each material
    under the :func:`linear_probe` fitted on the training videos.

    Returns:
        ``{"nearest": material of the closest mean, "distance": {m: float} (ascending),
        "probable": most probable material, "probability": {m: float} (descending),
        "n_train": int}``.
    """
    tr = np.asarray(train_encodings, dtype=float)
    e = np.asarray(encoding, dtype=float).reshape(1, -1)
    if tr.ndim != 2 or e.shape[1] != tr.shape[1]:
        raise ValueError(f"encoding of size {e.shape[1]} does not match training P {tr.shape}")
    names = np.asarray(_material_names(train_labels, tr.shape[0], "train_labels"))
    probe = linear_probe(tr, names, C)
    scaler = probe[0]
    z, ztr = scaler.transform(e)[0], scaler.transform(tr)
    dist = {m: float(np.linalg.norm(z - ztr[names == m].mean(0))) for m in _ordered(names)}
    prob = dict(zip(probe.classes_.tolist(), probe.predict_proba(e)[0].tolist()))
    dist = dict(sorted(dist.items(), key=lambda kv: kv[1]))
    prob = dict(sorted(prob.items(), key=lambda kv: -kv[1]))
    return {
        "nearest": next(iter(dist)),
        "distance": dist,
        "probable": next(iter(prob)),
        "probability": prob,
        "n_train": int(tr.shape[0]),
    }


def friction_pc1_correlation(
    sweep_encodings: np.ndarray,
    angles: np.ndarray | Sequence,
    reference_encodings: np.ndarray,
    reference_labels: np.ndarray | Sequence,
) -> dict[str, Any]:
    """Spearman rank correlation of the friction angle with the sweep videos' first PC of P.

    The first principal component is that of ``reference_encodings (S, P)`` (the test videos
    of the four materials, the plane the latent panels draw), oriented so that the mean of the
    sand videos lies above that of the water videos (when both are present): a positive
    ``rho`` says P moves from water towards sand as the friction grows, as the paper's sweep
    (0 deg: water-like, 45 deg: sand) should. The sweep's own first PC (fitted on
    ``sweep_encodings (K, P)`` alone) is also given, as ``rho_own`` = |rho| (its sign is
    arbitrary): whether P orders the angles along any one direction at all.

    Returns:
        ``{"pc1": (K,) sweep projections on the reference PC1, "rho", "p" (two-sided),
        "rho_own", "p_own", "reference_pc1": {material: mean projection of its reference
        videos}, "reference_pc1_std": {material: sample std}, "explained_variance": float
        (of PC1 in the reference)}``; rho NaN when the projections are constant.
    """
    sw = np.asarray(sweep_encodings, dtype=float)
    ref = np.asarray(reference_encodings, dtype=float)
    ang = np.asarray(angles, dtype=float).ravel()
    if sw.ndim != 2 or ref.ndim != 2 or sw.shape[1] != ref.shape[1] or len(ang) != len(sw):
        raise ValueError(
            f"sweep encodings (K, P) with K angles and reference encodings (S, P) needed, got "
            f"{sw.shape}, {ang.shape} angles and {ref.shape}"
        )
    names = np.asarray(_material_names(reference_labels, ref.shape[0], "reference_labels"))
    with np.errstate(invalid="ignore", divide="ignore"):  # a collapsed P: no variance to explain
        pca = PCA(n_components=1).fit(ref)
    ref_pc1 = pca.transform(ref)[:, 0]
    if {"water", "sand"} <= set(names.tolist()):
        if ref_pc1[names == "sand"].mean() < ref_pc1[names == "water"].mean():
            ref_pc1 = -ref_pc1
            pca.components_ = -pca.components_
    pc1 = pca.transform(sw)[:, 0]
    varies = len(sw) >= 2 and bool(np.ptp(sw, axis=0).any())
    own = PCA(n_components=1).fit_transform(sw)[:, 0] if varies else np.zeros(len(sw))

    def spearman(x: np.ndarray) -> tuple[float, float]:
        if len(x) < 3 or np.ptp(x) == 0 or np.ptp(ang) == 0:
            return float("nan"), float("nan")
        r = stats.spearmanr(x, ang)
        return float(r.statistic), float(r.pvalue)

    rho, p = spearman(pc1)
    rho_own, p_own = spearman(own)
    return {
        "pc1": pc1,
        "rho": rho,
        "p": p,
        "rho_own": abs(rho_own),
        "p_own": p_own,
        "reference_pc1": {m: float(ref_pc1[names == m].mean()) for m in _ordered(names)},
        "reference_pc1_std": {m: float(_std(ref_pc1[names == m])) for m in _ordered(names)},
        "explained_variance": float(pca.explained_variance_ratio_[0]),
    }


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

    This pooled R^2 divides by a variance made mostly of differences between particles, which
    do not depend on P at all; :func:`linearity_scores` adds the R^2 of the P-dependent part.
    """
    return linearity_scores(predict, mean_encodings, n_interp, endpoints)["pooled"]


def linearity_scores(
    predict: Callable[[np.ndarray], np.ndarray],
    mean_encodings: np.ndarray,
    n_interp: int = 10,
    endpoints: bool = True,
) -> dict[str, np.ndarray]:
    """The paper's pooled R^2 and the R^2 of the P-dependent part, ``(K, K)`` each.

    ``"pooled"``: :func:`linearity_r2`. ``"centred"``: the same residuals, divided by the
    variance of the predictions along the interpolation path only: each particle's (and
    dimension's) prediction is centred on its mean over the ``a`` of the path before R^2, so the
    differences between particles, which P does not change, no longer count. It is 1 when the
    response to P is linear, 0 when the linear interpolation explains none of how the
    prediction moves with P, negative when it is worse than that mean. A response with no
    linear part (``base + 0.2 h sin(pi a)``) keeps a pooled R^2 near 0.98 and gets a centred
    one far below 0. A pair whose predictions do not move with P (by less than 1e-10 of their
    size) has a centred R^2 of NaN (nothing to explain). Same symmetry, diagonal (1) and NaN rules as :func:`linearity_r2`.
    """
    E = np.asarray(mean_encodings, dtype=float)
    if E.ndim != 2:
        raise ValueError(f"mean_encodings must have shape (K, P), got {E.shape}")
    if n_interp < 1:
        raise ValueError(f"n_interp must be >= 1, got {n_interp}")
    alphas = np.linspace(0.0, 1.0, n_interp) if endpoints else np.linspace(0, 1, n_interp + 2)[1:-1]
    K = E.shape[0]
    ends = [np.asarray(predict(E[i]), dtype=float) for i in range(K)]
    r2, centred = np.eye(K), np.eye(K)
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
                residual = np.sum((model - linear) ** 2)
                path = np.sum((model - model.mean(axis=0, keepdims=True)) ** 2)
                # a path along which the prediction moves by rounding errors only (< 1e-10 of
                # its size) has nothing to explain
                moves = path > 1e-20 * np.sum(model**2)
                centred[i, j] = centred[j, i] = 1.0 - residual / path if moves else np.nan
            else:
                r2[i, j] = r2[j, i] = centred[i, j] = centred[j, i] = np.nan
    return {"pooled": r2, "centred": centred}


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
