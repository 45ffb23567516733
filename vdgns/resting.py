"""``python -m vdgns.resting --run_id ID``: does a trained simulator keep a resting pile at rest?

From every test state of sand or snow that is at rest at frame ``start`` (2 s: no particle
faster than :data:`REST_SPEED`), the model is rolled out ``steps`` frames (300) with and without
the walls in the integrator, and every particle's largest distance from where it started is
compared with the solver's own motion over the frames the data holds after ``start``: the check
passes when no particle of the prediction moves more than :data:`TOLERANCE_FACTOR` times the
largest solver displacement of the same states (the solver keeps a pile within that).

:func:`probe` asks the model at those states what a resting pile needs: its predicted vertical
acceleration at rest, when pressed 1 cm into the floor, and when given a small downward velocity
(the solver stops that within about a frame: an upward acceleration equal to the velocity).

Prints a markdown table and writes the numbers as JSON (``--out``); logs nothing to MLflow.
"""

from __future__ import annotations

import json
import os
import sys
from collections.abc import Sequence
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from vdgns.config import (
    CommandParser,
    add_data_arguments,
    add_mirror_argument,
    add_run_arguments,
    add_tracking_argument,
)
from vdgns.data.schema import REST_SPEED

#: A pile stays at rest when no particle moves more than this times the solver's own motion.
TOLERANCE_FACTOR = 2.0
#: Downward velocities (box units per frame) given to the resting pile by :func:`probe`.
PROBE_VELOCITIES: tuple[float, ...] = (1e-4, 1e-3, 3e-3)
#: How far (box units) :func:`probe` presses the pile into the floor.
PROBE_PRESS = 0.01
#: Particles this close to the floor (box units) count as the pile's bottom in :func:`probe`.
BOTTOM = 0.03


@dataclass
class RestingResult:
    """The resting-pile check of one model on one material.

    Attributes:
        names: the at-rest test trajectories; solver_motion: ``(K,)`` each one's largest
            particle displacement from ``start`` over the frames the data holds.
        tolerance: :data:`TOLERANCE_FACTOR` x the largest solver motion.
        model_motion: ``{"walls" | "no_walls": (K,)}`` the largest predicted displacement over
            the ``steps`` frames; height_change: the same for the mean height at the last frame.
        passed: ``{"walls" | "no_walls": (K,) bool}``.
    """

    material: str
    start: int
    steps: int
    names: list[str]
    solver_frames: int
    solver_motion: np.ndarray
    tolerance: float
    model_motion: dict[str, np.ndarray]
    height_change: dict[str, np.ndarray]
    passed: dict[str, np.ndarray]
    probe: dict[str, float]


def at_rest(ds, material: str, start: int, rest_speed: float = REST_SPEED) -> list[int]:
    """Test trajectories of ``material`` with no particle faster than ``rest_speed`` at ``start``."""
    from vdgns.data.schema import MATERIALS

    out = []
    for k in np.flatnonzero(ds.material_index == MATERIALS.index(material)):
        p = ds.read_positions(k, slice(start - 1, start + 1))
        if np.linalg.norm(p[1] - p[0], axis=1).max() < rest_speed:
            out.append(int(k))
    return out


def _windows(ds, trajs: Sequence[int], start: int, c: int):
    import torch

    pos = [ds.read_positions(k, slice(start - c, start + 1)) for k in trajs]
    sizes = [p.shape[1] for p in pos]
    window = torch.from_numpy(np.concatenate(pos, axis=1)).transpose(0, 1).contiguous()
    batch = torch.repeat_interleave(torch.arange(len(trajs)), torch.tensor(sizes))
    return window, batch, np.cumsum([0, *sizes])


def encodings(model, ds, trajs: Sequence[int]):
    """(K, P) P of each trajectory: a VDGNS's, from a video of another trajectory of its
    material (drawn with seed 0, as Table 1 pairs them); the baseline's one-hot."""
    import torch

    if model.takes_video:
        from vdgns.evaluation.studies import _encode, _others_of_class, read_videos

        rng = np.random.default_rng(0)
        videos = [int(rng.choice(_others_of_class(ds.material_index, k))) for k in trajs]
        return _encode(model, read_videos(ds, videos, None))
    device = next(model.parameters()).device
    return model.material_code(torch.as_tensor(ds.material_index[list(trajs)], device=device))


def probe(model, window, batch, encoding) -> dict[str, float]:
    """Mean predicted vertical acceleration (box units per frame^2) of the pile's bottom
    particles (within :data:`BOTTOM` of the floor): at rest, pressed :data:`PROBE_PRESS` into
    the floor (the whole window moved down: same velocities, other wall distances) and moving
    down at each of :data:`PROBE_VELOCITIES` (the window's positions spread along y)."""
    import torch

    from vdgns.data.features import build_graph

    stats = model.stats
    bottom = (window[:, -1, 1] - stats.bounds[1, 0]) < BOTTOM

    def acc_y(w) -> float:
        with torch.no_grad():
            a = model.predict_acceleration(build_graph(w, batch, stats), encoding)
        return float(a[bottom, 1].mean())

    c = window.shape[1] - 1
    out = {"rest": acc_y(window), "n_bottom": int(bottom.sum())}
    pressed = window.clone()
    pressed[..., 1] -= PROBE_PRESS
    out["pressed"] = acc_y(pressed)
    age = torch.arange(c, -1, -1, dtype=window.dtype)[None]  # frames before the newest
    for v in PROBE_VELOCITIES:
        down = window.clone()
        down[..., 1] += v * age
        out[f"down_{v:g}"] = acc_y(down)
    return out


def resting_pile(
    model,
    dm,
    material: str = "sand",
    start: int = 200,
    steps: int = 300,
    max_trajectories: int | None = None,
    rest_speed: float = REST_SPEED,
    tolerance_factor: float = TOLERANCE_FACTOR,
    mirrored: bool = False,
) -> RestingResult:
    """The resting-pile check and :func:`probe` of ``model`` on the at-rest ``material`` states;
    with ``mirrored`` on their mirror images about the box's centre line (x -> lo + hi - x: the
    solver is symmetric, so its motion, a distance, is the same)."""
    from vdgns.evaluation.studies import evaluating
    from vdgns.models.rollout import rollout

    ds = dm.dataset("test")
    trajs = at_rest(ds, material, start, rest_speed)[:max_trajectories]
    if not trajs:
        from vdgns.errors import UsageError

        raise UsageError(
            f"no {material} test trajectory of {ds.path} is at rest at frame {start} (every "
            f"particle slower than {rest_speed:g} per frame): start later or raise rest_speed"
        )
    c = ds.history
    window, batch, bounds = _windows(ds, trajs, start, c)
    if mirrored:
        lo, hi = (float(b) for b in model.stats.bounds[0])
        window[..., 0] = lo + hi - window[..., 0]
    solver = []
    for k in trajs:
        p = ds.read_positions(k, slice(start, None))
        solver.append(float(np.linalg.norm(p - p[0], axis=2).max()))
    tolerance = tolerance_factor * max(solver)
    device = next(model.parameters()).device
    motion, height, passed = {}, {}, {}
    with evaluating(model):
        encoding = encodings(model, ds, trajs)
        found = probe(model, window.to(device), batch.to(device), encoding)
        for key, walls in (("no_walls", False), ("walls", True)):
            pred, _ = rollout(
                model, window.to(device), batch.to(device), encoding, steps, escape=None,
                walls=walls,
            )  # fmt: skip
            d = (pred.cpu() - window[:, -1][None]).norm(dim=2).numpy()  # (T, N)
            y = pred.cpu().numpy()[-1, :, 1]
            y0 = window[:, -1, 1].numpy()
            spans = list(zip(bounds[:-1], bounds[1:]))
            motion[key] = np.array([np.nanmax(d[:, a:b]) for a, b in spans])
            height[key] = np.array([y[a:b].mean() - y0[a:b].mean() for a, b in spans])
            passed[key] = motion[key] <= tolerance
    return RestingResult(
        material=material,
        start=int(start),
        steps=int(steps),
        names=[ds.names[k] for k in trajs],
        solver_frames=int(ds.info.n_frames - 1 - start),
        solver_motion=np.array(solver),
        tolerance=float(tolerance),
        model_motion=motion,
        height_change=height,
        passed=passed,
        probe=found,
    )


def to_markdown(results: Sequence[RestingResult]) -> str:
    """Per material: the solver's motion, the tolerance, the model's motion and height change
    (median and largest over the states), the states that pass, and the probe."""
    rows = [
        "| material | states | solver motion (median / max) | tolerance | integrator | model "
        "motion (median / max) | mean height change | pass |",
        "| --- | --- | --- | --- | --- | --- | --- | --- |",
    ]
    for r in results:
        for key in ("no_walls", "walls"):
            m = r.model_motion[key]
            rows.append(
                f"| {r.material} | {len(r.names)} | {np.median(r.solver_motion):.2e} / "
                f"{r.solver_motion.max():.2e} ({r.solver_frames} frames) | {r.tolerance:.2e} | "
                f"{key.replace('_', ' ')} | {np.median(m):.3g} / {m.max():.3g} "
                f"({r.steps} steps) | {np.mean(r.height_change[key]):+.3g} | "
                f"{int(r.passed[key].sum())}/{len(m)} |"
            )
    rows += [
        "",
        "Predicted vertical acceleration of the bottom particles [box units / frame^2] "
        "(gravity: -9.8e-4; a downward velocity v is stopped by the solver with about +v):",
        "",
        "| material | at rest | pressed 1 cm into the floor | "
        + " | ".join(f"moving down at {v:g}" for v in PROBE_VELOCITIES)
        + " |",
        "| --- | --- | --- |" + " --- |" * len(PROBE_VELOCITIES),
    ]
    for r in results:
        p = r.probe
        rows.append(
            f"| {r.material} | {p['rest']:+.2e} | {p['pressed']:+.2e} | "
            + " | ".join(f"{p[f'down_{v:g}']:+.2e}" for v in PROBE_VELOCITIES)
            + " |"
        )
    return "\n".join(rows) + "\n"


def _jsonable(r: RestingResult) -> dict:
    def conv(x):
        if isinstance(x, np.ndarray):
            return x.tolist()
        if isinstance(x, dict):
            return {k: conv(v) for k, v in x.items()}
        return x

    return conv(asdict(r))


def parse_args(argv: list[str] | None = None):
    p = CommandParser("python -m vdgns.resting", __doc__.split("\n")[0], config_file=True)
    add_run_arguments(p)
    add_mirror_argument(p)
    p.add_option("--materials", nargs="+", default=["sand", "snow"])
    p.add_option("--start", type=int, default=200, help="first frame (default 200: t = 2 s)")
    p.add_option("--steps", type=int, default=300, help="predicted frames (default 300)")
    add_data_arguments(p, verify=False)
    p.add_option("--out", type=Path, default=None, help="write the numbers as JSON here")
    add_tracking_argument(p)
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> list[RestingResult]:
    from vdgns import tracking
    from vdgns.data.datamodule import VideoStateDataModule
    from vdgns.simulate import load_trained_run

    args = parse_args(argv)
    os.environ.setdefault("MLFLOW_ENABLE_ARTIFACTS_PROGRESS_BAR", "false")
    uri = tracking.resolve_tracking_uri(args.mlflow.tracking_uri)
    trained = load_trained_run(
        uri, args.run_id, checkpoint=args.checkpoint, mirror_average=args.mirror_average
    )
    dm = VideoStateDataModule(root=str(trained.data_root(args.data.root)))
    results = [
        resting_pile(trained.model, dm, m, start=args.start, steps=args.steps)
        for m in args.materials
    ]
    mirror = ", mirror-averaged" if trained.model.option("mirror_average") else ""
    print(f"resting piles, {trained.model_name} run {args.run_id}{mirror}\n")
    print(to_markdown(results))
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps([_jsonable(r) for r in results], indent=1))
    return results


if __name__ == "__main__":
    from vdgns.errors import run_main

    sys.exit(run_main(main, None))
