"""Tests of the batched MLS-MPM solver (data_gen/mpm.py), with the real solver.

The behaviour thresholds come from runs of this solver (n_grid=16, padding=1, defaults) on the
fixed discs of ``GEOMETRIES`` below; the measured values are written next to each threshold.
Speeds and accelerations are per frame (box units per 0.01 s), as the GNS sees them.
"""

import math
import subprocess
import sys

import numpy as np
import pytest
from scipy.spatial.distance import pdist

from data_gen import mpm
from data_gen.mpm import (
    MATERIALS,
    Disc,
    MPMConfig,
    UnstableSimulation,
    make_disc,
    sample_disc,
    simulate,
)

N_FRAMES = 400
CFG = MPMConfig()
# (centre, radius): a disc dropped from mid-height, a large one near the left wall, a small one
# dropped from high up. Particle fill seeded by the geometry index.
GEOMETRIES = [((0.5, 0.6), 0.15), ((0.3, 0.5), 0.2), ((0.7, 0.7), 0.12)]
SPECS = [
    ("water", 45.0),
    ("sand", 45.0),
    ("snow", 45.0),
    ("elastic", 45.0),
    ("sand", 0.0),
    ("sand", 22.5),
]


def _key(material: str, angle: float) -> str:
    return f"sand{angle:g}" if material == "sand" else material


@pytest.fixture(scope="module")
def runs() -> dict[str, list[np.ndarray]]:
    """All SPECS x GEOMETRIES (18 trajectories, ~1500 particles) in one batched call, 400 frames."""
    discs, keys = [], []
    for material, angle in SPECS:
        for g, (centre, radius) in enumerate(GEOMETRIES):
            rng = np.random.default_rng(g)
            discs.append(make_disc(rng, CFG, material, centre, radius, angle))
            keys.append(_key(material, angle))
    out = simulate(discs, N_FRAMES, CFG)
    res: dict[str, list[np.ndarray]] = {}
    for k, o in zip(keys, out):
        res.setdefault(k, []).append(o)
    res["_initial"] = [d.positions for d in discs]  # type: ignore[assignment]
    res["_all"] = out  # type: ignore[assignment]
    return res


# ---------------------------------------------------------------------------------------------
# metrics
# ---------------------------------------------------------------------------------------------


def _speed(o: np.ndarray, start: int, stop: int | None = None) -> float:
    """Mean particle speed (per frame) over frames [start, stop)."""
    v = np.diff(o[start:stop], axis=0)
    return float(np.linalg.norm(v, axis=2).mean())


def _flatness(o: np.ndarray, last: int = 20) -> float:
    """Robust y-extent / x-extent (2nd-98th percentiles), averaged over the last frames."""
    vals = []
    for p in o[-last:]:
        lo, hi = np.percentile(p, 2, axis=0), np.percentile(p, 98, axis=0)
        vals.append((hi[1] - lo[1]) / (hi[0] - lo[0]))
    return float(np.mean(vals))


def _shape_error(o: np.ndarray, frame: int) -> float:
    """Mean |pairwise distance change| / mean initial pairwise distance."""
    d0 = pdist(o[0])
    return float(np.abs(pdist(o[frame]) - d0).mean() / d0.mean())


def _neighbour_retention(o: np.ndarray) -> float:
    """Fraction of initial neighbour pairs (closer than dx) still closer than 1.5 dx at the end."""
    d0, de = pdist(o[0]), pdist(o[-1])
    near = d0 < CFG.dx
    return float((de[near] < 1.5 * CFG.dx).mean())


def _n_bounces(o: np.ndarray, thr: float = 1e-3) -> int:
    """Number of falling -> rising reversals of the centroid (|v_y| > thr per frame)."""
    vy = np.diff(o[:, :, 1].mean(axis=1))
    n, state = 0, 0
    for v in vy:
        if state <= 0 and v > thr:
            n, state = n + 1, 1
        elif state >= 0 and v < -thr:
            state = -1
    return n


# ---------------------------------------------------------------------------------------------
# configuration and initial conditions
# ---------------------------------------------------------------------------------------------


def test_config_defaults() -> None:
    cfg = MPMConfig()
    assert cfg.dx == pytest.approx(1 / 16)
    assert cfg.substeps == 8
    assert cfg.dt == pytest.approx(1.25e-3)
    assert cfg.bounds == ((1 / 16, 15 / 16), (1 / 16, 15 / 16))
    assert cfg.wall_friction == 0.0  # frictionless walls: the data sets made before the option
    mu0, lam0 = cfg.lame
    assert mu0 == pytest.approx(1e6 / 2.4)
    assert lam0 == pytest.approx(1e6 * 0.2 / (1.2 * 0.6))


def test_sample_disc() -> None:
    rng = np.random.default_rng(0)
    (lo, hi), _ = CFG.bounds
    counts = []
    for i in range(300):
        d = sample_disc(rng, CFG, list(MATERIALS)[i % 4], friction_angle=30.0)
        assert d.radius >= CFG.r_min
        assert np.all(d.centre >= 0.1) and np.all(d.centre <= 0.9)
        assert d.radius <= min((d.centre - lo).min(), (hi - d.centre).min()) + 1e-12
        assert d.positions.dtype == np.float32 and d.positions.shape[1] == 2
        n = round(CFG.particles_per_cell * math.pi * d.radius**2 / CFG.dx**2)
        assert len(d.positions) == n
        r = np.linalg.norm(d.positions - d.centre, axis=1)
        assert r.max() <= d.radius + 1e-6
        assert d.friction_angle == 30.0
        counts.append(n)
    # measured: min 32, median ~100, mean ~138 particles
    assert 60 < np.mean(counts) < 250
    a = sample_disc(np.random.default_rng(7), CFG, "sand")
    b = sample_disc(np.random.default_rng(7), CFG, "sand")
    assert np.array_equal(a.positions, b.positions) and a.friction_angle == 45.0


def test_unknown_material() -> None:
    with pytest.raises(ValueError, match="valid materials: water, elastic, snow, sand"):
        sample_disc(np.random.default_rng(0), CFG, "jelly")
    d = sample_disc(np.random.default_rng(0), CFG, "water")
    d.material = "lava"
    with pytest.raises(ValueError) as e:
        simulate([d], 2, CFG)
    for name in MATERIALS:
        assert name in str(e.value)
    assert "lava" in str(e.value)


def test_no_torch_import() -> None:
    code = "import sys, data_gen.mpm; assert 'torch' not in sys.modules"
    subprocess.run([sys.executable, "-c", code], check=True, capture_output=True)


# ---------------------------------------------------------------------------------------------
# output format and safety
# ---------------------------------------------------------------------------------------------


def test_output_format(runs) -> None:
    for o, p0 in zip(runs["_all"], runs["_initial"]):
        assert o.dtype == np.float32
        assert o.shape == (N_FRAMES, len(p0), 2)
        assert np.array_equal(o[0], p0)


def test_inside_box_no_nan(runs) -> None:
    (lo, hi), _ = CFG.bounds
    for o in runs["_all"]:
        assert np.isfinite(o).all()
        # particles may overshoot a wall node by a little; measured at most ~0.0005 past it
        assert o.min() >= lo - 0.25 * CFG.dx
        assert o.max() <= hi + 0.25 * CFG.dx


def test_edge_cases() -> None:
    assert simulate([], 10, CFG) == []
    d = sample_disc(np.random.default_rng(1), CFG, "snow")
    (o,) = simulate([d], 1, CFG)
    assert o.shape == (1, len(d.positions), 2) and np.array_equal(o[0], d.positions)
    with pytest.raises(ValueError):
        simulate([d], 0, CFG)


# ---------------------------------------------------------------------------------------------
# material behaviour
# ---------------------------------------------------------------------------------------------


def test_water_flat_and_flowing(runs) -> None:
    water, sand = runs["water"], runs["sand45"]
    # flatness measured 0.09-0.20 for water, 0.90-1.03 for elastic
    for o in water:
        assert _flatness(o) < 0.35
    # mean speed over frames 100-399: water 1.5e-3..2.7e-3, sand(45) 4e-6..2.9e-5
    w = min(_speed(o, 99) for o in water)
    s = max(_speed(o, 99) for o in sand)
    assert w > 1e-3 * 0.5
    assert w > 10 * s


def test_sand_comes_to_rest(runs) -> None:
    for o in runs["sand45"]:
        # mean speed over the last 50 frames: measured 1.5e-6..1.2e-5 per frame
        assert _speed(o, -51) < 1e-4
        # mean |acceleration| over frames 300-399: measured ~1e-7..1.6e-7
        a = o[300:] - 2 * o[299:-1] + o[298:-2]
        assert np.linalg.norm(a, axis=2).mean() < 1e-5


def test_elastic_keeps_shape_and_bounces(runs) -> None:
    for o in runs["elastic"]:
        # shape error at the end measured 0.004-0.006, worst frame after 1 s 0.029-0.033
        assert _shape_error(o, -1) < 0.03
        assert max(_shape_error(o, f) for f in range(100, N_FRAMES, 10)) < 0.1
        # centroid reverses from falling to rising 13-14 times in 4 s
        assert _n_bounces(o) >= 3
        # and still moves at the end (mean speed over frames 100-399 measured 4.7e-3..5.7e-3)
        assert _speed(o, 99) > 1e-3
    for o in runs["water"] + runs["sand45"]:
        assert _shape_error(o, -1) > 0.3  # measured 0.68-1.8


def test_snow_clumps_and_settles(runs) -> None:
    snow, water = runs["snow"], runs["water"]
    for o in snow:
        # neighbour pairs kept: snow 0.80-0.86, water 0.49-0.64, elastic 1.0
        assert _neighbour_retention(o) > 0.7
        # settled: mean |v_y| over the last 50 frames measured 4e-6..1.0e-5 (water 5e-5..3.3e-4);
        # a clump may still slide along the frictionless floor
        assert np.abs(np.diff(o[-51:, :, 1], axis=0)).mean() < 5e-5
        # it lies on the floor (wall at y = dx): lowest particle measured at y = 0.070-0.095
        assert o[-1, :, 1].min() < 2 * CFG.dx
    assert min(_neighbour_retention(o) for o in snow) > max(_neighbour_retention(o) for o in water)


def test_friction_zero_behaves_like_water(runs) -> None:
    for o0, ow in zip(runs["sand0"], runs["water"]):
        # speed after 1 s: sand(0)/water ratio measured 0.98-1.04
        ratio = _speed(o0, 99) / _speed(ow, 99)
        assert 0.5 < ratio < 2.0
        # flatness measured 0.085-0.23
        assert _flatness(o0) < 0.35


def test_friction_sweep_monotone(runs) -> None:
    # aggregate mean speed over frames 100-399: 0 deg 1.9e-3, 22.5 deg 6.9e-5, 45 deg 1.5e-5
    m = {a: np.mean([_speed(o, 99) for o in runs[f"sand{a:g}"]]) for a in (0.0, 22.5, 45.0)}
    assert m[0.0] > 5 * m[22.5]
    assert m[22.5] > 2 * m[45.0]


def _sliding_block(mu: float, frames: int = 41) -> np.ndarray:
    """Horizontal speed (m/s) per frame of an elastic 0.2 x 0.1 block on the floor, pushed at 1 m/s."""
    dx = CFG.dx
    xs, ys = np.arange(0.2 + dx / 4, 0.4, dx / 2), np.arange(1.25 * dx, dx + 0.1, dx / 2)
    block = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2).astype(np.float32)
    disc = Disc("elastic", 45.0, np.array([0.3, 0.1]), 0.1, block, velocity=(1.0, 0.0))
    (x,) = simulate([disc], frames, MPMConfig(wall_friction=mu))
    return np.diff(x[:, :, 0].mean(axis=1)) / CFG.frame_dt


def test_wall_friction_slows_a_sliding_block() -> None:
    free, rough = _sliding_block(0.0), _sliding_block(0.3)
    # frictionless floor: 1.000 m/s after 0.4 s (measured); nothing slows it
    assert np.allclose(free, 1.0, atol=1e-3)
    # mu = 0.3: Coulomb deceleration mu g = 2.94 m/s^2 (measured 1 - 0.395 = 0.605 m/s in 0.2 s,
    # 2.93 m/s^2), at rest from ~0.34 s (measured -0.004 m/s at 0.39 s)
    decel = (rough[0] - rough[20]) / 0.2
    assert decel == pytest.approx(0.3 * -CFG.gravity, rel=0.05)
    assert abs(rough[-1]) < 0.02
    assert np.all(np.diff(rough[:30]) < 0)  # slows monotonically until it stops


def test_wall_friction_acts_only_in_contact() -> None:
    # a disc dropped from mid-height: the same positions bit for bit until it reaches the floor
    disc = make_disc(np.random.default_rng(0), CFG, "sand", (0.5, 0.6), 0.15)
    (free,) = simulate([disc], 60, CFG)
    (rough,) = simulate([disc], 60, MPMConfig(wall_friction=0.5))
    touch = int(np.argmax(free[:, :, 1].min(axis=1) < CFG.bounds[1][0] + 2 * CFG.dx))
    assert touch > 5
    assert np.array_equal(free[: touch - 2], rough[: touch - 2])
    assert not np.array_equal(free[-1], rough[-1])
    with pytest.raises(ValueError, match="wall_friction"):
        MPMConfig(wall_friction=-0.1)


# ---------------------------------------------------------------------------------------------
# determinism, batching, compilation
# ---------------------------------------------------------------------------------------------


def _three_discs() -> list[Disc]:
    rng = np.random.default_rng(5)
    return [sample_disc(rng, CFG, m) for m in ("sand", "water", "snow")]


def test_deterministic_twice() -> None:
    discs = _three_discs()
    a = simulate(discs, 120, CFG)
    b = simulate(discs, 120, CFG)
    for x, y in zip(a, b):
        assert np.array_equal(x, y)


def test_batch_independence() -> None:
    discs = _three_discs()
    elastic = sample_disc(np.random.default_rng(11), CFG, "elastic")
    (alone,) = simulate([discs[2]], 150, CFG)
    batched = simulate(discs, 150, CFG)
    assert np.array_equal(alone, batched[2])
    # shard + merge == single run
    full = simulate(discs + [elastic], 150, CFG)
    merged = simulate(discs[:2], 150, CFG) + simulate([discs[2], elastic], 150, CFG)
    for x, y in zip(full, merged):
        assert np.array_equal(x, y)


def test_compiles_once() -> None:
    simulate(_three_discs()[:1], 2, CFG)  # warm (compiles at most once)
    rng = np.random.default_rng(3)
    discs = [sample_disc(rng, CFG, m) for m in ("water", "elastic", "sand", "snow", "water")]
    simulate(discs, 3, CFG)  # other batch size and particle count
    simulate(discs, 3, MPMConfig(n_grid=20, padding=2))  # other grid too
    compiled = mpm._advance_frame._primal.compiled_kernels
    assert len(compiled) == 1, "the frame kernel was compiled again for new sizes"


# ---------------------------------------------------------------------------------------------
# instability detection
# ---------------------------------------------------------------------------------------------


def test_unstable_simulation_index() -> None:
    # With E = 1e7 (10x, dt unchanged) water explodes by frame ~10 while sand stays stable
    # (measured: water unstable at frame 10, sand and snow stable for 60 frames).
    cfg = MPMConfig(E=1e7)
    discs = [
        make_disc(np.random.default_rng(i), cfg, m, (0.5, 0.3), 0.15)
        for i, m in enumerate(("sand", "sand", "water"))
    ]
    with pytest.raises(UnstableSimulation) as e:
        simulate(discs, 40, cfg)
    err = e.value
    assert isinstance(err, RuntimeError)
    assert err.index == 2
    assert 1 <= err.frame < 40
    assert "trajectory 2" in str(err) and f"frame {err.frame}" in str(err)


def test_unstable_initial_positions() -> None:
    discs = _three_discs()
    bad = Disc("water", 45.0, np.array([0.5, 0.5]), 0.1, discs[1].positions.copy())
    bad.positions[3] = (1.2, 0.5)
    with pytest.raises(UnstableSimulation) as e:
        simulate([discs[0], bad, discs[2]], 5, CFG)
    assert e.value.index == 1 and e.value.frame == 0
