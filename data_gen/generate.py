"""Make the data sets of a preset: plan -> simulate + render in resumable chunks -> merge -> metadata.

The work is cut into chunks of ``chunk_size`` trajectories. Each chunk is simulated in one batched
solver launch and written atomically to ``<out>/.parts/<split>-<chunk>.h5``; a rerun skips the
chunks that exist, ``--shard I/N`` makes every N-th chunk, and the merge joins the chunks of a
split into ``<out>/<split>.h5`` (written to a ``.partial`` file, then renamed), so a killed run
never leaves a file that looks complete. Every trajectory has its own seed, derived from the
preset seed, the split and its index: the result does not depend on chunking, jobs or shards.
"""

from __future__ import annotations

import json
import os
import shutil
import time
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from data_gen.config import identity
from vdgns import schema
from vdgns.stats import dataset_statistics, file_sha256
from vdgns.version import code_version

PARTS = ".parts"
PART_FORMAT = "vdgns-part"


class GenerationError(RuntimeError):
    """A failure of the generator that names what failed and what to do."""


@dataclass(frozen=True)
class Spec:
    """One trajectory to make."""

    split: str
    index: int
    material: str
    friction_angle: float
    seed: int


def trajectory_seed(seed: int, split: str, index: int) -> int:
    """A 32-bit seed of its own for every trajectory; splits never share seeds."""
    ss = np.random.SeedSequence([seed, schema.SPLITS.index(split), index])
    return int(ss.generate_state(1)[0])


def plan(cfg: dict) -> dict[str, list[Spec]]:
    """The trajectories of every split of the preset ``cfg``."""
    specs: dict[str, list[Spec]] = {}
    for split, sc in cfg["splits"].items():
        if split not in schema.SPLITS:
            raise GenerationError(f"unknown split {split!r} in the preset; valid: {schema.SPLITS}")
        if split == "sweep":
            angles = np.linspace(sc["angle_start"], sc["angle_stop"], sc["n_angles"])
            items = [(sc["material"], float(a)) for a in angles for _ in range(sc["per_angle"])]
        else:
            items = [
                (m, float(sc["friction_angle"]))
                for m in cfg["materials"]
                for _ in range(sc["per_material"])
            ]
        specs[split] = [
            Spec(split, i, m, a, trajectory_seed(cfg["seed"], split, i))
            for i, (m, a) in enumerate(items)
        ]
    return specs


def chunks(cfg: dict) -> list[tuple[str, int, list[Spec]]]:
    size = int(cfg["chunk_size"])
    out = []
    for split, specs in plan(cfg).items():
        for c in range(0, len(specs), size):
            out.append((split, c // size, specs[c : c + size]))
    return out


def part_path(out: Path, split: str, chunk: int) -> Path:
    return out / PARTS / f"{split}-{chunk:04d}.h5"


def _config_json(cfg: dict) -> str:
    return json.dumps(identity(cfg), sort_keys=True)


# --------------------------------------------------------------------------- one chunk (a worker)


def make_chunk(cfg: dict, split: str, chunk: int, specs: list[Spec], out: Path) -> list[int]:
    """Simulate and render the trajectories ``specs``; write their part file. Returns particle counts."""
    from data_gen import mpm, render

    solver = mpm.MPMConfig(**cfg["solver"])
    vc = cfg["video"]
    backgrounds = _backgrounds(vc["backgrounds"], vc["size"])
    discs, styles = [], []
    for s in specs:
        rng = np.random.default_rng(s.seed)
        discs.append(mpm.sample_disc(rng, solver, s.material, s.friction_angle))
        styles.append(render.random_style(rng, len(backgrounds)))
    try:
        positions = mpm.simulate(discs, cfg["n_frames"], solver)
    except mpm.UnstableSimulation as e:
        s = specs[e.index]
        raise GenerationError(
            f"trajectory {s.index} of split {split!r} (material {s.material}, friction angle "
            f"{s.friction_angle}, seed {s.seed}) went unstable at frame {e.frame}: NaN or a particle "
            f"outside the box. Try a smaller solver.dt_factor or another seed."
        ) from e
    path = part_path(out, split, chunk)
    tmp = path.with_name(path.name + ".partial")
    with h5py.File(tmp, "w") as f:
        f.attrs.update(format=PART_FORMAT, config=_config_json(cfg), split=split, chunk=chunk)
        for s, disc, pos, (colour, opacity, bg) in zip(specs, discs, positions, styles):
            name, image = backgrounds[bg]
            video = render.render_video(
                pos,
                colour,
                opacity,
                image,
                stride=vc["stride"],
                size=vc["size"],
                particle_radius_px=vc["particle_radius_px"],
                closing=vc["closing"],
            )
            traj = schema.Trajectory(
                position=pos,
                video=video,
                material=s.material,
                friction_angle=s.friction_angle,
                seed=s.seed,
                centre=disc.centre,
                radius=disc.radius,
                colour=colour,
                opacity=opacity,
                background=name,
                video_stride=vc["stride"],
            )
            schema.write_trajectory(f, s.index, traj)
    os.replace(tmp, path)
    return [len(p[0]) for p in positions]


_BACKGROUNDS: dict = {}


def _backgrounds(directory, size):
    from data_gen import render

    key = (directory, size)
    if key not in _BACKGROUNDS:
        _BACKGROUNDS[key] = render.load_backgrounds(directory, size)
    return _BACKGROUNDS[key]


def _worker_init(arch: str = "cpu") -> None:
    from data_gen import mpm

    mpm.init_taichi(arch)


def _run_chunk(args):
    cfg, split, chunk, specs, out = args
    t0 = time.perf_counter()
    counts = make_chunk(cfg, split, chunk, specs, out)
    return split, chunk, counts, time.perf_counter() - t0


# --------------------------------------------------------------------------- the whole run


def check_output(out: Path) -> None:
    """Fail early, with the fix, when ``out`` cannot be written."""
    try:
        (out / PARTS).mkdir(parents=True, exist_ok=True)
        probe = out / PARTS / ".write-test"
        probe.write_text("ok")
        probe.unlink()
    except OSError as e:
        raise GenerationError(
            f"cannot write to the output folder {out} ({e.strerror}): choose another with "
            f"`--out DIR` (or out=DIR), or fix its permissions"
        ) from None


def check_existing(cfg: dict, out: Path, split: str) -> bool:
    """True when ``<out>/<split>.h5`` is complete and made by this config; error when it is foreign."""
    path = schema.split_path(out, split)
    if not path.exists():
        return False
    try:
        info = schema.validate(path)
    except schema.SchemaError as e:
        raise GenerationError(
            f"{path} already exists and is not a complete data file of this version ({e}). "
            f"Move or delete it, or choose another output folder with --out."
        ) from None
    if info.config != identity(cfg):
        diff = sorted(_diff(info.config, identity(cfg)))
        raise GenerationError(
            f"{path} already exists and was made with another config (differs in: {', '.join(diff)}). "
            f"Nothing was overwritten: delete it or choose another output folder with --out."
        )
    return True


def _diff(a, b, prefix=""):
    if isinstance(a, dict) and isinstance(b, dict):
        for k in set(a) | set(b):
            yield from _diff(a.get(k), b.get(k), prefix + k + ".")
    elif a != b:
        yield prefix.rstrip(".")


def _check_parts(cfg: dict, out: Path) -> set[tuple[str, int]]:
    """The chunks already made (removing leftovers of killed writes)."""
    done = set()
    want = _config_json(cfg)
    for p in sorted((out / PARTS).glob("*.partial")):
        p.unlink()
    for p in sorted((out / PARTS).glob("*.h5")):
        try:
            with h5py.File(p, "r") as f:
                ok = f.attrs.get("format") == PART_FORMAT
                config = f.attrs.get("config")
                split, chunk = str(f.attrs["split"]), int(f.attrs["chunk"])
        except (OSError, KeyError):
            p.unlink()  # unreadable: a part is only renamed into place once complete, so it is stale
            continue
        if not ok or config != want:
            raise GenerationError(
                f"{p} was left by a run with another config: delete {out / PARTS} to start over, "
                f"or run again with that run's preset and overrides"
            )
        done.add((split, chunk))
    return done


def generate(cfg: dict, shard: tuple[int, int] | None = None, progress: bool = True) -> dict:
    """Make every missing chunk of this shard; merge and write metadata unless sharded."""
    from tqdm import tqdm

    out = Path(cfg["out"])
    check_output(out)
    t0 = time.perf_counter()
    finished = {s for s in cfg["splits"] if check_existing(cfg, out, s)}
    done = _check_parts(cfg, out)
    work = [
        (cfg, split, c, specs, out)
        for i, (split, c, specs) in enumerate(chunks(cfg))
        if split not in finished
        and (split, c) not in done
        and (shard is None or i % shard[1] == shard[0])
    ]
    n_traj = sum(len(w[3]) for w in work)
    counts: list[int] = []
    jobs = max(1, min(int(cfg["jobs"]), len(work)))
    bar = tqdm(total=n_traj, unit="traj", desc=f"simulating {cfg['name']}", disable=not progress)
    if jobs == 1:
        _worker_init(cfg.get("arch", "cpu"))
        results = map(_run_chunk, work)
        for _split, _c, cs, _dt in results:
            counts += cs
            bar.update(len(cs))
    else:
        import multiprocessing as mp

        with mp.get_context("spawn").Pool(
            jobs, initializer=_worker_init, initargs=(cfg.get("arch", "cpu"),)
        ) as pool:
            for _split, _c, cs, _dt in pool.imap_unordered(_run_chunk, work):
                counts += cs
                bar.update(len(cs))
    bar.close()
    sim_time = time.perf_counter() - t0
    summary = {"simulated": n_traj, "particles": counts, "sim_time": sim_time, "shard": shard}
    if shard is None:
        summary.update(merge(cfg))
    summary["time"] = time.perf_counter() - t0
    return summary


def merge(cfg: dict) -> dict:
    """Join the part files of every split into ``<split>.h5`` and write ``metadata.json``."""
    out = Path(cfg["out"])
    done = _check_parts(cfg, out) if (out / PARTS).exists() else set()
    all_chunks = chunks(cfg)
    files = {}
    for split in cfg["splits"]:
        if check_existing(cfg, out, split):
            continue
        mine = [(c, specs) for s, c, specs in all_chunks if s == split]
        missing = [str(part_path(out, split, c)) for c, _ in mine if (split, c) not in done]
        if missing:
            raise GenerationError(
                f"cannot merge split {split!r}: {len(missing)} of {len(mine)} parts are missing "
                f"({', '.join(missing[:3])}{' ...' if len(missing) > 3 else ''}). Run the missing "
                f"shards (`--shard I/N`) or run without --shard to make them."
            )
        path = schema.split_path(out, split)
        tmp = path.with_name(path.name + ".partial")
        n = sum(len(specs) for _, specs in mine)
        with h5py.File(tmp, "w") as dst:
            for c, _ in mine:
                with h5py.File(part_path(out, split, c), "r") as src:
                    for name in src:
                        src.copy(src[name], dst, name)
            schema.write_file_attrs(dst, split, n, identity(cfg), code_version())
        os.replace(tmp, path)
        files[split] = path
    meta_path = out / schema.METADATA_FILE
    meta = (
        write_metadata(cfg)
        if files or not meta_path.exists()
        else json.loads(meta_path.read_text())
    )
    shutil.rmtree(out / PARTS, ignore_errors=True)
    return {"files": {s: str(schema.split_path(out, s)) for s in cfg["splits"]}, "metadata": meta}


def write_metadata(cfg: dict) -> dict:
    """Normalisation statistics of the training split and the GNS-ecosystem fields."""
    from data_gen.mpm import MPMConfig

    out = Path(cfg["out"])
    solver = MPMConfig(**cfg["solver"])
    st = cfg["stats"]
    train = schema.split_path(out, "train")
    with h5py.File(train, "r") as f:
        stats = dataset_statistics(
            (f[name]["position"][()] for name in f),
            solver.bounds,
            st["radius"],
            st["history"],
            st["first_frame"],
            st["state_stride"],
        )
    splits = {}
    for split in cfg["splits"]:
        path = schema.split_path(out, split)
        with h5py.File(path, "r") as f:
            n = int(f.attrs["n_trajectories"])
        splits[split] = {"file": path.name, "n_trajectories": n, "sha256": file_sha256(path)}
    ident = identity(cfg)
    dataset_hash = json.dumps(
        {"config": ident, "files": {s: v["sha256"] for s, v in splits.items()}}, sort_keys=True
    )
    import hashlib

    meta = {
        "format": schema.FORMAT,
        "schema_version": schema.SCHEMA_VERSION,
        "preset": cfg["name"],
        "dataset_hash": hashlib.sha256(dataset_hash.encode()).hexdigest()[:16],
        "code_version": code_version(),
        "bounds": [list(b) for b in solver.bounds],
        "sequence_length": cfg["n_frames"],
        "default_connectivity_radius": st["radius"],
        "dim": 2,
        "dt": solver.frame_dt,
        "first_frame": st["first_frame"],
        "history": st["history"],
        "materials": list(schema.MATERIALS),
        "video": {
            "fps": round(1.0 / (solver.frame_dt * cfg["video"]["stride"])),
            "stride": cfg["video"]["stride"],
            "size": cfg["video"]["size"],
            "n_frames": len(range(0, cfg["n_frames"], cfg["video"]["stride"])),
        },
        **stats,
        "splits": splits,
        "config": ident,
    }
    schema.atomic_write_text(out / schema.METADATA_FILE, json.dumps(meta, indent=2))
    return meta


def summary_text(cfg: dict, summary: dict) -> str:
    """The one-screen summary printed at the end of a run."""
    out = Path(cfg["out"])
    lines = [f"vdgns data set {cfg['name']!r} in {out}/"]
    if summary.get("shard"):
        i, n = summary["shard"]
        lines.append(
            f"  shard {i}/{n}: made {summary['simulated']} trajectories in "
            f"{summary['time']:.1f} s; join all shards with `python -m data_gen --preset "
            f"{cfg['name']} --merge`"
        )
        return "\n".join(lines)
    lines.append(
        f"  {'split':<6} {'traj':>5} {'particles min/mean/max':>24} {'frames':>7} {'video':>7} {'MB':>7}"
    )
    for split in cfg["splits"]:
        path = schema.split_path(out, split)
        with h5py.File(path, "r") as f:
            ns = [f[k]["position"].shape[1] for k in f]
            t = f[next(iter(f))]["position"].shape[0]
            fv = f[next(iter(f))]["video"].shape[0]
        lines.append(
            f"  {split:<6} {len(ns):>5} {min(ns):>8} / {np.mean(ns):5.0f} / {max(ns):<6} {t:>7} "
            f"{fv:>7} {path.stat().st_size / 1e6:>7.1f}"
        )
    n = summary["simulated"]
    if n:
        solver_substeps = round(
            cfg["solver"]["frame_dt"] / (cfg["solver"]["dt_factor"] / cfg["solver"]["n_grid"])
        )
        ps = sum(summary["particles"]) * (cfg["n_frames"] - 1) * solver_substeps
        lines.append(
            f"  made {n} trajectories in {summary['time']:.1f} s "
            f"({60 * n / summary['time']:.0f} traj/min, {ps / summary['sim_time'] / 1e6:.1f} M particle-substeps/s, "
            f"jobs={cfg['jobs']})"
        )
    else:
        lines.append("  nothing to do: every split is complete (delete a file to remake it)")
    lines.append(
        f"  metadata: {out / schema.METADATA_FILE}; preview: python -m data_gen.preview "
        f"{schema.split_path(out, 'train')} --trajectory 0"
    )
    return "\n".join(lines)
