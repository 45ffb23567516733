"""Metric functions against values worked out by hand."""

from __future__ import annotations

import numpy as np
import pytest
from scipy import stats

from vdgns import metrics as M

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
    half = stats.t.ppf(0.975, 1) * np.sqrt(2) / np.sqrt(2)
    np.testing.assert_allclose(s["water"]["ci95"], [0.0, half, half])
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
    assert "| 6 ±" in row and "| 4 ±" in row and "1.5" in row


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
