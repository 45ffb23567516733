"""How the final shape of sand depends on its friction angle, with and without wall friction.

Simulates the ``sweep`` split of a preset (the same discs and seeds as ``make data``, no
rendering) once per wall-friction coefficient and prints, per friction angle, the final width of
the sand (x extent at the last frame) and its end speed (mean particle speed over the last
10 frames, box units per frame, as the GNS sees it)::

    python -m data_gen.friction_study --preset paper --wall_friction 0 0.5 [--paired]

The table (Markdown) goes to stdout; ``--json FILE`` also writes the numbers.
"""

from __future__ import annotations

import json
import time

import numpy as np

from data_gen import mpm
from data_gen.config import apply_overrides, load_preset
from data_gen.generate import plan, split_solver


def sweep_shapes(
    cfg: dict, wall_friction: float, split: str = "sweep", paired: bool = False
) -> dict[str, np.ndarray]:
    """Per trajectory of ``split``: friction angle, final width, height and end speed (solver only).

    ``paired``: every angle gets the same discs (those of the split's first angle), so that the
    differences between angles come from the angle alone, not from the disc sizes.
    """
    specs = plan(cfg)[split]
    solver_cfg = split_solver(cfg, split)
    solver_cfg["wall_friction"] = float(wall_friction)
    solver = mpm.MPMConfig(**solver_cfg)
    discs = [
        mpm.sample_disc(np.random.default_rng(s.seed), solver, s.material, s.friction_angle)
        for s in specs
    ]
    if paired:
        per_angle = int(cfg["splits"][split]["per_angle"])
        discs = [
            mpm.Disc(d.material, s.friction_angle, d.centre, d.radius, d.positions)
            for s, d in zip(specs, discs[:per_angle] * (len(specs) // per_angle))
        ]
    positions = mpm.simulate(discs, cfg["n_frames"], solver)
    width = np.array([p[-1, :, 0].max() - p[-1, :, 0].min() for p in positions])
    speed = np.array([np.linalg.norm(np.diff(p[-11:], axis=0), axis=-1).mean() for p in positions])
    height = np.array([p[-1, :, 1].max() - solver.bounds[1][0] for p in positions])
    angle = np.array([s.friction_angle for s in specs])
    return {"angle": angle, "width": width, "height": height, "speed": speed}


def table(results: dict[float, dict[str, np.ndarray]]) -> str:
    """Markdown: one row per friction angle, width / height / end speed (mean over its discs) per mu."""
    mus = list(results)
    angles = np.unique(results[mus[0]]["angle"])
    head = "| friction angle [deg] | " + " | ".join(
        f"width, height, end speed (mu = {mu:g})" for mu in mus
    )
    lines = [head + " |", "| --- |" + " --- |" * len(mus)]
    for a in angles:
        cells = []
        for mu in mus:
            r = results[mu]
            sel = r["angle"] == a
            cells.append(
                f"{r['width'][sel].mean():.3f}, {r['height'][sel].mean():.3f}, "
                f"{r['speed'][sel].mean():.1e}"
            )
        lines.append(f"| {a:.1f} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def trend(results: dict[float, dict[str, np.ndarray]]) -> str:
    """Per mu: Spearman rho of the angle with the mean final width and height over its discs,
    and how many of the steps between consecutive angles narrow the sand."""
    from scipy.stats import spearmanr

    lines = []
    for mu, r in results.items():
        angles = np.unique(r["angle"])
        width = np.array([r["width"][r["angle"] == a].mean() for a in angles])
        height = np.array([r["height"][r["angle"] == a].mean() for a in angles])
        lines.append(
            f"mu = {mu:g}: rho(angle, width) = {spearmanr(angles, width).statistic:+.2f}, "
            f"rho(angle, height) = {spearmanr(angles, height).statistic:+.2f}, "
            f"width {width.max() - width.min():.3f} from narrowest to widest, "
            f"{int((np.diff(width) < 0).sum())} of {len(width) - 1} steps narrower"
        )
    return "\n".join(lines)


def parse_args(argv: list[str] | None = None):
    from vdgns.config import CommandParser

    p = CommandParser("python -m data_gen.friction_study", __doc__.split("\n\n")[0])
    p.add_option("--preset", default="paper")
    p.add_option("--wall_friction", type=float, nargs="+", default=[0.0, 0.5])
    p.add_option("--split", default="sweep")
    p.add_option("--paired", action="store_true", help="the same discs at every angle")
    p.add_option("--json", default=None, help="also write the numbers to this JSON file")
    p.add_option("overrides", nargs="*", help="preset overrides key=value")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> dict:
    a = parse_args(argv)
    cfg = apply_overrides(load_preset(a.preset), a.overrides)
    mpm.init_taichi(cfg.get("arch", "cpu"))
    results = {}
    for mu in a.wall_friction:
        t0 = time.perf_counter()
        results[mu] = sweep_shapes(cfg, mu, a.split, a.paired)
        print(f"mu = {mu:g}: {len(results[mu]['angle'])} trajectories in "
              f"{time.perf_counter() - t0:.1f} s")  # fmt: skip
    print(table(results))
    print(trend(results))
    if a.json:
        with open(a.json, "w") as f:
            json.dump(
                {str(mu): {k: v.tolist() for k, v in r.items()} for mu, r in results.items()}, f
            )
    return results


if __name__ == "__main__":
    from vdgns.errors import friendly

    with friendly():
        main()
