"""Metric functions against values worked out by hand."""

from __future__ import annotations

import contextlib

import numpy as np
import pytest
from scipy import stats

from vdgns.evaluation import metrics as M
from vdgns.models import kernels

# --------------------------------------------------------------------------- Wasserstein


@pytest.mark.parametrize("method", ["emd", "assignment", "auto"])
def test_wasserstein_of_shifted_set_is_shift_length(method: str) -> None:
    x = np.array([[0.0, 0.0], [1.0, 0.0], [0.0, 2.0], [3.0, 1.0]])
    s = np.array([0.3, -0.4])  # |s| = 0.5
    # shift smaller than half the minimum pair distance: the identity plan is optimal
    assert M.wasserstein(x, x + s, method) == pytest.approx(0.5, abs=1e-12)
    assert M.wasserstein(x, x, method) == pytest.approx(0.0, abs=1e-12)


def test_wasserstein_is_order_free_and_sizes_may_differ() -> None:
    x = np.array([[0.0, 0.0], [1.0, 0.0]])
    assert M.wasserstein(x, x[::-1]) == pytest.approx(0.0, abs=1e-12)
    # two points at 0 and 1 vs one point at 0.5: each unit of mass travels 0.5
    assert M.wasserstein(x, np.array([[0.5, 0.0]])) == pytest.approx(0.5)
    # 1 vs 2 points: emd is used, assignment is refused
    with pytest.raises(ValueError, match="equal sizes"):
        M.wasserstein(x, x[:1], "assignment")


def test_wasserstein_pot_and_assignment_agree_on_random_sets() -> None:
    rng = np.random.default_rng(0)
    for n in (5, 30, 80):
        x, y = rng.random((n, 2)), rng.random((n, 2)) * 0.5 + 0.2
        assert M.wasserstein(x, y, "emd") == pytest.approx(
            M.wasserstein(x, y, "assignment"), rel=1e-9
        )


def test_wasserstein_auto_takes_the_simplex_above_the_threshold_with_the_same_value() -> None:
    """Above ASSIGNMENT_MAX_POINTS "auto" solves by POT's simplex: the assignment's value."""
    rng = np.random.default_rng(2)
    for n in (M.ASSIGNMENT_MAX_POINTS, M.ASSIGNMENT_MAX_POINTS + 1, 300):
        x = rng.random((n, 2))
        y = x + 0.05 * rng.standard_normal((n, 2))  # a prediction near the truth, as in rollouts
        assert M.wasserstein(x, y) == pytest.approx(M.wasserstein(x, y, "assignment"), rel=1e-12)
        assert M.wasserstein(x, y) == pytest.approx(M.wasserstein(x, y, "emd"), rel=1e-12)


def test_wasserstein_curves_on_threads_equal_the_serial_curves() -> None:
    rng = np.random.default_rng(3)
    pairs = []
    for n in (7, 40, 150, 40, 3):  # sizes on both sides of ASSIGNMENT_MAX_POINTS
        true = rng.random((6, n, 2))
        pairs.append((true, true + 0.1 * rng.standard_normal(true.shape)))
    pairs[1][1][4, 0, 0] = np.nan  # a diverged frame stays inf
    serial = [M.wasserstein_curve(t, p, "assignment") for t, p in pairs]
    for torch_paths in (False, True):  # the compiled solver where it is built, and without it
        with kernels.disabled() if torch_paths else contextlib.nullcontext():
            for workers in (1, 2, 4):
                curves = M.wasserstein_curves(pairs, workers=workers)
                assert len(curves) == len(pairs)
                for got, want in zip(curves, serial):
                    np.testing.assert_allclose(got, want, rtol=1e-12)
                assert np.isinf(curves[1][4]) and np.isfinite(curves[1][:4]).all()


def test_wasserstein_of_diverged_prediction_is_inf_and_curve_shape() -> None:
    rng = np.random.default_rng(1)
    true = rng.random((5, 10, 2))
    pred = true + np.array([0.0, 0.1])
    pred[3, 2, 0] = np.nan
    pred[4, 0, 1] = np.inf
    curve = M.wasserstein_curve(true, pred)
    assert curve.shape == (5,)
    np.testing.assert_allclose(curve[:3], 0.1, atol=1e-12)
    assert np.isinf(curve[3]) and np.isinf(curve[4])


# --------------------------------------------------------------------------- rollouts


def test_summarise_rollouts_leaves_out_and_counts_diverged() -> None:
    curves = np.array(
        [
            [0.0, 1.0, 2.0],  # water
            [0.0, 3.0, 4.0],  # water
            [0.0, np.nan, np.nan],  # water, diverged
            [1.0, 1.0, 1.0],  # sand
            [1.0, 50.0, 1.0],  # sand, above max_error
        ]
    )
    mats = ["water", "water", "water", 2, 2]
    s = M.summarise_rollouts(curves, mats, max_error=10.0)
    assert list(s) == ["water", "sand"]
    np.testing.assert_allclose(s["water"]["mean"], [0.0, 2.0, 3.0])
    np.testing.assert_allclose(s["water"]["std"], [0.0, np.sqrt(2), np.sqrt(2)])
    # bootstrap over the two kept rollouts: the resampled mean is 1, 2 or 3 at t = 1 (P 1/4,
    # 1/2, 1/4), so the 95 % interval runs from the lowest to the highest
    np.testing.assert_allclose(s["water"]["ci_low"], [0.0, 1.0, 2.0])
    np.testing.assert_allclose(s["water"]["ci_high"], [0.0, 3.0, 4.0])
    np.testing.assert_allclose(s["water"]["ci95"], [0.0, 1.0, 1.0])
    assert (s["water"]["count"], s["water"]["n_diverged"]) == (2, 1)
    assert (s["sand"]["count"], s["sand"]["n_diverged"]) == (1, 1)
    np.testing.assert_allclose(s["sand"]["mean"], [1.0, 1.0, 1.0])
    assert np.isnan(s["sand"]["std"]).all()
    # without a threshold only non-finite rollouts are diverged
    assert M.summarise_rollouts(curves, mats)["sand"]["n_diverged"] == 0


def test_summarise_rollouts_all_diverged_gives_nan() -> None:
    s = M.summarise_rollouts(np.full((2, 4), np.inf), ["elastic", "elastic"])
    assert s["elastic"]["count"] == 0 and s["elastic"]["n_diverged"] == 2
    assert np.isnan(s["elastic"]["mean"]).all()


# --------------------------------------------------------------------------- intervals


def _correlated_states(rng, n_traj: int = 30, n_states: int = 296, between: float = 1.0):
    """Per-state values of ``n_traj`` trajectories: a level per trajectory (std ``between``),
    then an AR(1) walk around it (consecutive frames, correlation 0.95); true mean 0."""
    level = between * rng.standard_normal(n_traj)
    eps = 0.3 * rng.standard_normal((n_traj, n_states))
    x = np.empty_like(eps)
    x[:, 0] = eps[:, 0]
    for t in range(1, n_states):
        x[:, t] = 0.95 * x[:, t - 1] + eps[:, t]
    return (level[:, None] + x).ravel(), np.repeat(np.arange(n_traj), n_states)


def test_trajectory_bootstrap_is_wider_than_iid_and_covers_the_mean() -> None:
    rng = np.random.default_rng(0)
    covered_boot = covered_iid = 0
    widths = []
    n_rep = 200
    for rep in range(n_rep):
        values, groups = _correlated_states(rng)
        lo, hi = M.bootstrap_mean_ci(values, groups, n_resamples=1000, seed=rep)
        half = M.ci95_halfwidth(values.std(ddof=1), values.size)
        widths.append((hi - lo) / (2 * half))
        covered_boot += lo <= 0.0 <= hi
        covered_iid += abs(values.mean()) <= half
    # 8880 states of 30 trajectories: the i.i.d. interval is too narrow (median ratio of the
    # widths measured 12.9)
    assert np.median(widths) > 8
    # 200 repetitions: a 95 % interval covers 190 +- 3 times; measured 0.945 for the bootstrap
    # over trajectories, 0.16 for the i.i.d. Student t interval
    assert 0.88 <= covered_boot / n_rep <= 0.99
    assert covered_iid / n_rep < 0.4


def test_bootstrap_of_independent_states_matches_student_t() -> None:
    rng = np.random.default_rng(1)
    x = rng.standard_normal(400)
    lo, hi = M.bootstrap_mean_ci(x)  # every state its own group
    half = M.ci95_halfwidth(x.std(ddof=1), x.size)
    assert (hi - lo) / 2 == pytest.approx(half, rel=0.1)
    assert (lo + hi) / 2 == pytest.approx(x.mean(), abs=0.1 * half)
    # seeded: the same interval twice; curves (S, T) give one interval per column
    assert M.bootstrap_mean_ci(x) == M.bootstrap_mean_ci(x)
    lo2, hi2 = M.bootstrap_mean_ci(np.stack([x, 2 * x], axis=1))
    np.testing.assert_allclose(lo2, [lo, 2 * lo]) and np.testing.assert_allclose(hi2, [hi, 2 * hi])
    assert np.isnan(M.bootstrap_mean_ci(x, np.zeros(400))[0])  # one group: no interval


def test_paired_ratio_interval() -> None:
    rng = np.random.default_rng(2)
    values, groups = _correlated_states(rng, between=1.0)
    base = 10.0 + values  # two models on the same trajectories: one 1.2x the other, plus noise
    other = 1.2 * base + 0.05 * rng.standard_normal(base.size)
    lo, hi = M.bootstrap_ratio_ci(M.group_sums(other, groups), M.group_sums(base, groups))
    assert lo < other.mean() / base.mean() < hi and hi - lo < 0.01  # pairing removes the levels
    # unpaired, the trajectory levels would dominate: the two means' own intervals are wide
    b_lo, b_hi = M.bootstrap_mean_ci(base, groups)
    assert (b_hi - b_lo) / base.mean() > 10 * (hi - lo)
    with pytest.raises(ValueError, match="same groups"):
        M.bootstrap_ratio_ci((np.ones(3), np.ones(3)), (np.ones(2), np.ones(2)))


def test_one_step_table_with_trajectories_uses_the_bootstrap() -> None:
    rng = np.random.default_rng(3)
    values, groups = _correlated_states(rng, n_traj=10, n_states=50)
    mse = 1e-8 * (5.0 + values)
    mats = np.zeros(mse.size, dtype=int)
    t = M.one_step_mse_table(mse, mats, groups=groups)["water"]
    lo, hi = M.bootstrap_mean_ci(mse, groups)
    assert (t["ci_low"], t["ci_high"]) == (pytest.approx(lo), pytest.approx(hi))
    assert t["ci95"] == pytest.approx((hi - lo) / 2)
    assert t["n_trajectories"] == 10 and t["count"] == 500
    assert t["trajectories"]["id"] == list(range(10)) and sum(t["trajectories"]["count"]) == 500
    assert np.sum(t["trajectories"]["sum"]) == pytest.approx(mse.sum())
    iid = M.one_step_mse_table(mse, mats)["water"]
    assert t["ci95"] > 3 * iid["ci95"] and t["std"] == iid["std"]
    # the comparison: a paired interval of the ratio, in the Markdown too
    b = M.one_step_mse_table(mse / 1.5, mats, groups=groups)
    c = M.compare_tables(t and {"water": t}, b)["water"]
    assert c["ratio"] == pytest.approx(1.5)
    assert c["ratio_ci_low"] == pytest.approx(1.5) and c["ratio_ci_high"] == pytest.approx(1.5)
    md = M.comparison_to_markdown({"water": c})
    assert "1.5 [1.5, 1.5]" in md and "bootstrap over the test trajectories" in md
    assert f"[{lo / 1e-8:.3g}, {hi / 1e-8:.3g}]" in md


# --------------------------------------------------------------------------- Table 1


def test_one_step_mse_is_plain_mean() -> None:
    pred = np.zeros((3, 2))
    target = np.array([[1.0, 0.0], [0.0, 2.0], [0.0, 1.0]])
    assert M.one_step_mse(pred, target) == pytest.approx((1 + 4 + 1) / 6)


def test_one_step_mse_table_against_hand_computation() -> None:
    mse = np.array([1.0, 2.0, 3.0, 10.0, 14.0])
    mats = np.array([0, 0, 0, 3, 3])
    enc = np.array([[0.0, 0.0], [2.0, 4.0], [10.0, 10.0], [10.0, 12.0]])
    enc_mats = ["water", "water", "elastic", "elastic"]
    t = M.one_step_mse_table(mse, mats, enc, enc_mats)
    assert list(t) == ["water", "elastic"]
    w, e = t["water"], t["elastic"]
    assert w["mean"] == pytest.approx(2.0) and w["count"] == 3
    assert w["std"] == pytest.approx(1.0)  # sqrt(((1-2)^2 + 0 + (3-2)^2) / 2)
    assert w["ci95"] == pytest.approx(4.302652729911275 / np.sqrt(3))  # t_{0.975, 2}
    assert e["mean"] == pytest.approx(12.0) and e["std"] == pytest.approx(np.sqrt(8))
    assert e["ci95"] == pytest.approx(12.706204736174707 * np.sqrt(8) / np.sqrt(2))
    # per-dimension sample variances: water (2, 8) -> 5; elastic (0, 2) -> 1
    assert w["encoding_variance"] == pytest.approx(5.0)
    assert e["encoding_variance"] == pytest.approx(1.0)
    assert "encoding_variance" not in M.one_step_mse_table(mse, mats)["water"]


def test_table_markdown_and_csv_contain_the_numbers() -> None:
    t = M.one_step_mse_table(np.array([1e-8, 3e-8]), ["snow", "snow"], np.eye(2), ["snow", "snow"])
    md = M.table_to_markdown(t, scale=1e-8)
    row = next(line for line in md.splitlines() if line.startswith("| snow"))
    cells = [c.strip() for c in row.strip("|").split("|")]
    assert cells[:3] == ["snow", "2", "2"]  # n, mean x1e-8
    assert float(cells[3]) == pytest.approx(np.sqrt(2), rel=1e-3)  # std
    assert float(cells[5]) == pytest.approx(0.5)  # encoding variance (0.5, 0.5)
    assert "x1e-08" in md.splitlines()[0]
    csv_lines = M.table_to_csv(t).splitlines()
    assert csv_lines[0].startswith("material,count,mse_mean")
    fields = csv_lines[1].split(",")
    assert fields[0] == "snow" and int(fields[1]) == 2
    assert float(fields[2]) == pytest.approx(2e-8) and float(fields[5]) == pytest.approx(0.5)


def test_compare_tables_ratio_and_markdown() -> None:
    v = M.one_step_mse_table(
        np.array([6e-8, 6e-8, 12e-8, 12e-8]), [0, 0, 2, 2], np.eye(4), [0, 0, 2, 2]
    )
    b = M.one_step_mse_table(np.array([4e-8, 4e-8, 6e-8]), [0, 0, 1])
    c = M.compare_tables(v, b)
    assert list(c) == ["water"]  # only materials in both tables
    assert c["water"]["ratio"] == pytest.approx(1.5)
    assert c["water"]["vdgns"] == pytest.approx(6e-8) and c["water"]["baseline"] == pytest.approx(
        4e-8
    )
    assert c["water"]["encoding_variance"] == pytest.approx(0.25)  # variances (0.5, 0.5, 0, 0)
    md = M.comparison_to_markdown(c)
    assert "VDGNS" in md and "Baseline" in md
    row = next(line for line in md.splitlines() if line.startswith("| water"))
    assert "| 6 [6, 6] |" in row and "| 4 [4, 4] |" in row and "1.5" in row  # Student t: 0 wide


# --------------------------------------------------------------------------- noise


def test_noise_increase_percent() -> None:
    inc = M.noise_increase({0.0: {"water": 1.0, "sand": 2.0}, 0.5: {"water": 1.5, "sand": 2.0},
                            1.0: {"water": {"mean": 3.0}, "sand": 1.0}})  # fmt: skip
    assert inc["water"] == pytest.approx({0.0: 0.0, 0.5: 50.0, 1.0: 200.0})
    assert inc["sand"] == pytest.approx({0.0: 0.0, 0.5: 0.0, 1.0: -50.0})
    with pytest.raises(ValueError, match="zero-noise"):
        M.noise_increase({0.5: {"water": 1.0}})


# --------------------------------------------------------------------------- latent space


def test_silhouette_separated_vs_mixed() -> None:
    rng = np.random.default_rng(0)
    labels = np.repeat(np.arange(4), 25)
    centres = np.eye(4) * 10.0
    separated = centres[labels] + 0.05 * rng.standard_normal((100, 4))
    assert M.silhouette(separated, labels) > 0.95
    mixed = rng.standard_normal((100, 4))
    assert abs(M.silhouette(mixed, labels)) < 0.1
    by_len = M.silhouette_by_length({40: mixed, 10: separated}, labels)
    assert list(by_len) == [10, 40] and by_len[10] > 0.95


def test_pca_2d_and_reuse() -> None:
    rng = np.random.default_rng(0)
    e = rng.standard_normal((50, 4)) * np.array([5.0, 2.0, 0.1, 0.1])
    pts, pca = M.pca_2d(e)
    assert pts.shape == (50, 2)
    assert pca.explained_variance_ratio_.sum() > 0.99
    other, same = M.pca_2d(e[:5], fit_on=pca)
    assert same is pca
    np.testing.assert_allclose(other, pts[:5])


def test_kde_85_level_encloses_85_percent() -> None:
    rng = np.random.default_rng(0)
    pts = rng.standard_normal((300, 2)) * np.array([1.0, 0.5])
    grid = M.kde_grid(pts, n=60)
    density, level = M.kde_levels(pts, grid, quantile=0.85)
    assert density.shape == (60, 60) and density.max() > level > 0
    # fraction of a fresh sample of the KDE's own distribution inside the contour
    kde = stats.gaussian_kde(pts.T)
    fresh = kde.resample(20_000, seed=np.random.default_rng(123))
    assert np.mean(kde(fresh) > level) == pytest.approx(0.85, abs=0.015)
    # and the grid mass above the level agrees
    cell = (grid[0][0, 1] - grid[0][0, 0]) * (grid[1][1, 0] - grid[1][0, 0])
    assert (density[density > level].sum() * cell) == pytest.approx(0.85, abs=0.03)
    with pytest.raises(ValueError, match="line"):
        M.kde_levels(np.c_[np.arange(5.0), np.arange(5.0)], grid)


# --------------------------------------------------------------------------- linearity


def test_linearity_r2_linear_and_nonlinear() -> None:
    rng = np.random.default_rng(0)
    A = rng.standard_normal((2, 4))
    b = 0.1 * rng.standard_normal((20, 2))
    E = rng.standard_normal((4, 4))
    r2 = M.linearity_r2(lambda e: (A @ e)[None, :] + b, E)
    assert r2.shape == (4, 4)
    np.testing.assert_allclose(r2, 1.0, atol=1e-9)

    nonlinear = M.linearity_r2(lambda e: np.sin(6.0 * (A @ e))[None, :] + b, E)
    np.testing.assert_allclose(np.diag(nonlinear), 1.0)
    off = nonlinear[~np.eye(4, dtype=bool)]
    assert off.max() < 0.9
    np.testing.assert_allclose(nonlinear, nonlinear.T)
    assert M.linearity_r2(lambda e: (A @ e)[None, :] + b, E, endpoints=False).shape == (4, 4)


def test_centred_linearity_fails_on_a_response_with_no_linear_part() -> None:
    """base + 0.2 h sin(pi a): the paper's pooled R^2 stays ~0.98, the centred one fails."""
    rng = np.random.default_rng(0)
    n = 200
    base, h = rng.standard_normal((n, 2)), rng.standard_normal((n, 2))
    E = np.eye(4)  # one-hot material means: along the path i -> j, e_i = 1 - a and e_j = a

    def sine(e: np.ndarray) -> np.ndarray:  # sin(pi (1 - a)) + sin(pi a) = 2 sin(pi a)
        return base + 0.1 * h * np.sin(np.pi * e).sum()

    s = M.linearity_scores(sine, E, n_interp=10, endpoints=False)
    off = ~np.eye(4, dtype=bool)
    # the 10 interior points of the paper: pooled R^2 measured 0.979 on every pair
    assert s["pooled"][off].min() > 0.97
    np.testing.assert_allclose(s["pooled"], M.linearity_r2(sine, E, 10, endpoints=False))
    # centred: 1 - mean(sin^2) / var(sin) over the path, measured -7.2: worse than no model
    assert s["centred"][off].max() < 0.0
    np.testing.assert_allclose(np.diag(s["centred"]), 1.0)
    # a response linear in P passes both, however large the particle differences
    A = rng.standard_normal((2, 4))
    lin = M.linearity_scores(lambda e: 10 * base + 0.01 * (A @ e)[None, :], E, 10, False)
    np.testing.assert_allclose(lin["pooled"], 1.0, atol=1e-9)
    np.testing.assert_allclose(lin["centred"], 1.0, atol=1e-6)
    # a response that ignores P: nothing to explain along the path
    flat = M.linearity_scores(lambda e: base, E, 10, False)
    assert np.isnan(flat["centred"][off]).all() and np.allclose(flat["pooled"], 1.0)


def test_linearity_r2_nan_for_diverged_predictions() -> None:
    E = np.eye(2)
    r2 = M.linearity_r2(lambda e: np.full((3, 2), np.nan) if e[0] == 0.5 else np.ones((3, 2)), E, 3)
    assert np.isnan(r2[0, 1]) and r2[0, 0] == 1.0


# --------------------------------------------------------------------------- friction sweep


def test_friction_sweep_mse() -> None:
    angles = np.array([0.0, 0.0, 45.0, 22.5, 22.5, 22.5, 45.0])
    mse = np.array([1.0, 3.0, 10.0, 4.0, 5.0, 6.0, 20.0])
    a, mean, std = M.friction_sweep_mse(mse, angles)
    np.testing.assert_allclose(a, [0.0, 22.5, 45.0])
    np.testing.assert_allclose(mean, [2.0, 5.0, 15.0])
    np.testing.assert_allclose(std, [np.sqrt(2), 1.0, np.sqrt(50)])


# --------------------------------------------------------------------------- encoding probe


def _videos(rng, per_material: int, spread: float, dim: int = 8) -> tuple[np.ndarray, np.ndarray]:
    """Encodings of ``per_material`` videos per material around one centre each (separation 6)."""
    labels = np.repeat(np.arange(4), per_material)
    centres = 6.0 * np.eye(4, dim)
    return centres[labels] + spread * rng.standard_normal((len(labels), dim)), labels


def test_encoding_probe_separable_encodings_are_read() -> None:
    rng = np.random.default_rng(0)
    train, y_train = _videos(rng, 30, 1.0)
    test, y_test = _videos(rng, 30, 1.0)
    p = M.encoding_probe(train, y_train, test, y_test, k=5)
    assert p["materials"] == list(M.MATERIALS) and p["n_train"] == p["n_test"] == 120
    assert p["linear_acc_test"] > 0.95 and p["knn_acc_test"] > 0.95
    assert p["linear_acc_train"] > 0.95 and p["silhouette_test"] > 0.3
    assert p["chance"] == 0.25
    conf = np.asarray(p["confusion"])
    assert conf.sum() == 120 and (conf.sum(1) == 30).all()  # row: the 30 videos of a material
    assert np.trace(conf) / 120 == pytest.approx(p["linear_acc_test"])
    assert np.trace(np.asarray(p["knn_confusion"])) / 120 == pytest.approx(p["knn_acc_test"])
    assert p["predicted"][:3] == ["water"] * 3 and p["predicted"][-1] == "elastic"


def test_encoding_probe_inseparable_encodings_give_chance() -> None:
    rng = np.random.default_rng(1)
    y = np.repeat(np.arange(4), 200)
    train, test = rng.standard_normal((800, 8)), rng.standard_normal((800, 8))
    p = M.encoding_probe(train, y, test, y, k=5)
    # 800 test videos: the accuracy of a chance-level classifier has std 0.015 around 0.25
    assert abs(p["linear_acc_test"] - 0.25) < 0.06 and abs(p["knn_acc_test"] - 0.25) < 0.06
    assert abs(p["silhouette_test"]) < 0.05
    # a collapsed encoder (one P for every video) reads nothing, and says so without failing
    one = np.ones((120, 8))
    y = np.repeat(np.arange(4), 30)
    p = M.encoding_probe(one, y, one, y)
    assert p["linear_acc_test"] == p["knn_acc_test"] == p["chance"] == 0.25
    assert p["silhouette_test"] == 0.0


def test_encoding_probe_memorised_training_videos_show_the_gap() -> None:
    """Training videos that are told apart by something the test videos lack: train >> test."""
    rng = np.random.default_rng(2)
    y = np.repeat(np.arange(4), 10)
    train = rng.standard_normal((40, 60))  # 60 dimensions for 40 videos: linearly separable
    test = rng.standard_normal((40, 60))
    p = M.encoding_probe(train, y, test, y, k=1, C=1e4)
    assert p["linear_acc_train"] == 1.0 and p["linear_acc_test"] < 0.5


def test_encoding_probe_markdown_and_bad_input() -> None:
    rng = np.random.default_rng(3)
    train, y = _videos(rng, 5, 0.5)
    p = M.encoding_probe(train, y, train[::5], y[::5], k=50)
    assert p["k"] == 20  # clipped to the training videos
    md = M.encoding_probe_to_markdown(p)
    assert "| linear probe accuracy, test videos | 1 |" in md
    assert "| water | 1 | 0 | 0 | 0 | 1 |" in md and "recall" in md
    with pytest.raises(ValueError, match="same P"):
        M.encoding_probe(train, y, train[:, :3], y)
    with pytest.raises(ValueError, match="at least 2 materials"):
        M.linear_probe(train[:5], y[:5])
    with pytest.raises(ValueError, match="k must be >= 1"):
        M.encoding_probe(train, y, train, y, k=0)


def test_nearest_material() -> None:
    rng = np.random.default_rng(4)
    train, y = _videos(rng, 30, 1.0)
    near = M.nearest_material(train, y, 6.0 * np.eye(4, 8)[2])  # the sand centre
    assert near["nearest"] == near["probable"] == "sand" and near["n_train"] == 120
    assert list(near["distance"])[0] == "sand" and set(near["distance"]) == set(M.MATERIALS)
    assert sum(near["probability"].values()) == pytest.approx(1.0)
    assert near["probability"]["sand"] > 0.9
    assert list(near["probability"].values()) == sorted(near["probability"].values())[::-1]
    half = M.nearest_material(train, y, 3.0 * (np.eye(4, 8)[0] + np.eye(4, 8)[3]))
    assert set(list(half["probability"])[:2]) == {"water", "elastic"}  # between two materials
    assert max(half["probability"].values()) < 0.9
    with pytest.raises(ValueError, match="does not match"):
        M.nearest_material(train, y, np.zeros(3))


def test_friction_pc1_correlation() -> None:
    rng = np.random.default_rng(5)
    # the test videos' P: water and sand at the two ends of the widest axis, snow and elastic
    # on a narrower one (so PC 1 is the water - sand axis)
    y = np.repeat(np.arange(4), 30)
    centres = np.zeros((4, 8))
    centres[0, 0], centres[2, 0], centres[1, 1], centres[3, 1] = -6.0, 6.0, 2.0, -2.0
    ref = centres[y] + 0.5 * rng.standard_normal((120, 8))
    water, sand = centres[0], centres[2]
    angles = np.repeat(np.linspace(0.0, 45.0, 15), 4)
    along = water + (sand - water) * (angles[:, None] / 45.0) + 0.2 * rng.standard_normal((60, 8))
    c = M.friction_pc1_correlation(along, angles, ref, y)
    assert c["rho"] > 0.9 and c["p"] < 1e-10 and c["rho_own"] > 0.9  # water -> sand: positive
    assert c["reference_pc1"]["sand"] > c["reference_pc1"]["water"]
    assert c["pc1"].shape == (60,) and 0 < c["explained_variance"] <= 1
    # the same sweep backwards (sand-like at 0 deg) is negative whatever sign the PCA took
    back = M.friction_pc1_correlation(along[::-1], angles, ref, y)
    assert back["rho"] == pytest.approx(-c["rho"]) and back["rho_own"] == pytest.approx(
        c["rho_own"]
    )
    noise = M.friction_pc1_correlation(rng.standard_normal((60, 8)), angles, ref, y)
    assert abs(noise["rho"]) < 0.4 and noise["p"] > 1e-3
    flat = M.friction_pc1_correlation(np.ones((60, 8)), angles, ref, y)
    assert np.isnan(flat["rho"]) and np.isnan(flat["rho_own"])  # P constant: no ordering


def test_variance_share() -> None:
    rng = np.random.default_rng(6)
    material = np.repeat(np.arange(4), 20)
    background = np.tile(np.arange(5), 16)  # crossed with the materials
    by_background = 3.0 * np.eye(5, 6)[background] + 0.1 * rng.standard_normal((80, 6))
    assert M.variance_share(by_background, background) > 0.95
    assert M.variance_share(by_background, material) < 0.1
    names = [M.MATERIALS[i] for i in material]  # names or indices: the same groups
    assert M.variance_share(by_background, names) == M.variance_share(by_background, material)
    assert np.isnan(M.variance_share(np.ones((80, 6)), material))
    with pytest.raises(ValueError, match="S groups"):
        M.variance_share(by_background, material[:10])


def test_pairs_ratio_draws_the_pairs_and_their_trajectories():
    """The ratio of the pairs' means; its interval widens with the spread between pairs and
    with the spread of the trajectories within them; one pair: no interval."""
    rng = np.random.default_rng(0)

    def row(scale, spread):
        per_traj = scale * np.exp(spread * rng.standard_normal(30))
        counts = np.full(30, 10.0)
        return {
            "mean": float(per_traj.mean()),
            "trajectories": {"id": list(range(30)), "sum": per_traj * counts, "count": counts},
        }

    same = [(row(1.0, 0.1), row(1.0, 0.1)) for _ in range(4)]
    spread = [(row(s, 0.1), row(1.0, 0.1)) for s in (0.6, 0.9, 1.2, 1.5)]
    a, b = M.pairs_ratio(same), M.pairs_ratio(spread)
    v = np.mean([p[0]["mean"] for p in spread])
    w = np.mean([p[1]["mean"] for p in spread])
    assert b["ratio"] == pytest.approx(v / w) and b["pairs"] == 4
    assert b["levels"] == "pairs and trajectories"
    assert a["ci_low"] < a["ratio"] < a["ci_high"] and b["ci_low"] < b["ratio"] < b["ci_high"]
    assert (b["ci_high"] - b["ci_low"]) > 3 * (a["ci_high"] - a["ci_low"])
    # without per-trajectory sums only the pairs are drawn: identical pairs, no width
    bare = [({"mean": 2.0}, {"mean": 1.0})] * 3
    c = M.pairs_ratio(bare)
    assert c["levels"] == "pairs" and c["ci_low"] == c["ci_high"] == c["ratio"] == 2.0
    one = M.pairs_ratio(spread[:1])
    assert np.isnan(one["ci_low"]) and one["ratios"] == [pytest.approx(one["ratio"])]
    md = M.pairs_to_markdown({"water": b}, ["s0", "s1", "s2", "s3"])
    assert "Ratio, pair s3" in md and "mean of 4 runs" in md
