"""Make the data sets of a preset: plan -> simulate + render in resumable chunks -> merge -> metadata.

The work is cut into chunks of ``chunk_size`` trajectories. Each chunk is simulated in one batched
solver launch and written atomically to ``<out>/.parts/<split>-<chunk>.h5``; a rerun skips the
chunks that exist, ``--shard I/N`` makes every N-th chunk, and the merge joins the chunks of a
split into ``<out>/<split>.h5`` (written to a ``.partial`` file, then renamed), so a killed run
never leaves a file that looks complete. Every trajectory has its own seed, derived from the
preset seed, the split and its index: the result does not depend on chunking, jobs or shards.

One writer per folder: a run (and ``--merge``) holds an exclusive ``flock`` on ``<out>/.lock`` for
its whole length, shards of one job array share it, and every chunk is made under a lock of its
own, so two shards never write the same part. The OS releases the locks when a process dies, so
a killed run never leaves a stale one. A trajectory that cannot be a simulation (see
:func:`vdgns.data.schema.check_positions`) is never written.
"""

from __future__ import annotations

import copy
import fcntl
import json
import os
import shutil
import socket
import sys
import time
from contextlib import contextmanager
from dataclasses import dataclass
from pathlib import Path

import h5py
import numpy as np

from data_gen.config import ADDED_KEYS, identity
from vdgns.data import schema
from vdgns.data.schema import file_sha256
from vdgns.data.statistics import dataset_statistics
from vdgns.tracking.version import code_version

PARTS = ".parts"
PART_FORMAT = "vdgns-part"
LOCK_FILE = ".lock"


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


def split_solver(cfg: dict, split: str) -> dict:
    """The solver settings of ``split``: ``solver`` updated by the split's own ``solver`` entry."""
    return {**cfg["solver"], **(cfg["splits"][split].get("solver") or {})}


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


# --------------------------------------------------------------------------- locks

#: Folder locks this process holds: reentrant, so ``generate`` can call ``merge`` under its own.
_HELD: dict[str, int] = {}


def _holder(path: Path, patience: float = 2.0) -> str:
    """Who holds the lock file ``path``, from what it wrote there. A holder writes it right
    after taking the lock: read again for up to ``patience`` seconds while it is still empty."""
    deadline = time.monotonic() + patience
    while True:
        try:
            info = json.loads(path.read_text())
            return f"pid {info['pid']} on {info['host']}, {info['what']}"
        except (OSError, ValueError, KeyError):
            if time.monotonic() > deadline:
                return "a process that has not written its pid yet"
            time.sleep(0.02)


@contextmanager
def output_lock(out: Path, what: str, shared: bool = False, wait: bool = False):
    """Hold ``<out>/.lock``: exclusive for a whole run or a merge, shared among shards.

    Another holder makes this stop at once with a :class:`GenerationError` that names the folder
    and the holder, or with ``wait`` says so and waits for it. ``flock`` locks die with their
    process: a killed run leaves no stale lock.
    """
    key = str(out.resolve())
    if key in _HELD:
        yield
        return
    path = out / LOCK_FILE
    try:
        out.mkdir(parents=True, exist_ok=True)
        fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
    except OSError as e:
        raise GenerationError(
            f"cannot write to the output folder {out} ({e.strerror}): choose another with "
            f"`--out DIR` (or out=DIR), or fix its permissions"
        ) from None
    mode = fcntl.LOCK_SH if shared else fcntl.LOCK_EX
    try:
        try:
            fcntl.flock(fd, mode | fcntl.LOCK_NB)
        except BlockingIOError:
            holder = _holder(path)
            if not wait:
                raise GenerationError(
                    f"another generator is writing {out} ({holder}; lock {path}): let it finish, "
                    f"or run again with --wait to start when it ends"
                ) from None
            print(
                f"waiting for the generator writing {out} ({holder}) ...",
                file=sys.stderr,
                flush=True,
            )
            fcntl.flock(fd, mode)
        info = {"pid": os.getpid(), "host": socket.gethostname(), "what": what}
        os.ftruncate(fd, 0)
        os.pwrite(fd, json.dumps(info).encode(), 0)
        _HELD[key] = fd
        try:
            yield
        finally:
            del _HELD[key]
            if not shared:
                os.ftruncate(fd, 0)
    finally:
        os.close(fd)  # releases the lock


@contextmanager
def chunk_lock(part: Path):
    """Hold the lock of one part file while it is made (blocks while another writer makes it)."""
    fd = os.open(part.with_name(part.name + ".lock"), os.O_RDWR | os.O_CREAT, 0o644)
    try:
        fcntl.flock(fd, fcntl.LOCK_EX)
        yield
    finally:
        os.close(fd)


def _remove_if_stale(partial: Path) -> None:
    """Delete ``partial`` unless a writer holds its chunk (then it is being written, not stale)."""
    fd = os.open(
        partial.with_name(partial.name.removesuffix(".partial") + ".lock"),
        os.O_RDWR | os.O_CREAT,
        0o644,
    )
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
        partial.unlink(missing_ok=True)  # under the chunk's lock: no writer can start meanwhile
    except BlockingIOError:
        pass
    finally:
        os.close(fd)


# --------------------------------------------------------------------------- one chunk (a worker)


def make_chunk(cfg: dict, split: str, chunk: int, specs: list[Spec], out: Path) -> list[int]:
    """Simulate and render the trajectories ``specs``; write their part file. Returns particle counts.

    Made under the chunk's lock: when another shard made the part meanwhile, it is kept as it is.
    """
    path = part_path(out, split, chunk)
    with chunk_lock(path):
        if path.exists():
            with h5py.File(path, "r") as f:
                return [f[k]["position"].shape[1] for k in f]
        return _make_chunk(cfg, split, chunk, specs, path)


def _make_chunk(cfg: dict, split: str, chunk: int, specs: list[Spec], path: Path) -> list[int]:
    from data_gen import mpm, render

    solver = mpm.MPMConfig(**split_solver(cfg, split))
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
    for s, pos in zip(specs, positions):
        problem = schema.check_positions(pos)
        if problem:
            raise GenerationError(
                f"trajectory {s.index} of split {split!r} (material {s.material}, friction angle "
                f"{s.friction_angle}, seed {s.seed}) {problem}: that is not a simulation, so it "
                f"was not written. Check the solver settings (gravity, dt_factor) of the preset"
            )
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
        probe = out / PARTS / f".write-test-{os.getpid()}"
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
    made, want = split_identity(info.config, split), split_identity(identity(cfg), split)
    if made != want:
        diff = sorted(_diff(made, want))
        raise GenerationError(
            f"{path} already exists and was made with another config (differs in: {', '.join(diff)}). "
            f"Nothing was overwritten: delete it or choose another output folder with --out."
        )
    return True


def split_identity(config: dict, split: str) -> dict:
    """What decides the content of ``split``'s file: the config with only that split's entry.

    Keys added to the presets after a file was made count with the value that reproduces the
    old behaviour (:data:`data_gen.config.ADDED_KEYS`), so adding a split (``val``) or an option
    at its neutral value to a preset keeps the existing files valid, bytes and hashes unchanged.
    """
    out = copy.deepcopy(config)
    for dotted, value in ADDED_KEYS.items():
        node = out
        *parents, leaf = dotted.split(".")
        for p in parents:
            node = node.setdefault(p, {})
        node.setdefault(leaf, value)
    out["splits"] = {split: out.get("splits", {}).get(split)}
    return out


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
        _remove_if_stale(p)  # a shard beside this run may be writing it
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
    """Make every missing chunk of this shard; merge and write metadata unless sharded.

    Holds the folder's lock (:func:`output_lock`, shared among shards) for the whole run.
    """
    out = Path(cfg["out"])
    check_output(out)
    what = f"python -m data_gen --shard {shard[0]}/{shard[1]}" if shard else "python -m data_gen"
    with output_lock(out, what, shared=shard is not None, wait=cfg["wait"]):
        return _generate(cfg, out, shard, progress)


def verify_existing(out: Path) -> None:
    """The files already in ``out`` must still be what its ``metadata.json`` recorded: a rerun
    would otherwise say "nothing to do" over a changed file, or bless it in a new metadata.json."""
    if not (out / schema.METADATA_FILE).exists():
        return
    try:
        schema.verify_files(out)
    except schema.SchemaError as e:
        raise GenerationError(str(e)) from None


def _generate(cfg: dict, out: Path, shard: tuple[int, int] | None, progress: bool) -> dict:
    from tqdm import tqdm

    t0 = time.perf_counter()
    verify_existing(out)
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
    """Join the part files of every split into ``<split>.h5`` and write ``metadata.json``
    (under the folder's exclusive lock: no shard may be writing)."""
    out = Path(cfg["out"])
    with output_lock(out, "python -m data_gen --merge", wait=cfg["wait"]):
        return _merge(cfg, out)


def _merge(cfg: dict, out: Path) -> dict:
    verify_existing(out)
    done = _check_parts(cfg, out) if (out / PARTS).exists() else set()
    all_chunks = chunks(cfg)
    files = {}
    meta_path = out / schema.METADATA_FILE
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
        # metadata.json describes the files: gone from the first new one until rewritten below,
        # so a run killed in between leaves none (the rerun writes it) rather than a stale one
        meta_path.unlink(missing_ok=True)
        os.replace(tmp, path)
        files[split] = path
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
            (schema.read(f[name]["position"]) for name in f),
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
    meta = {
        "format": schema.FORMAT,
        "schema_version": schema.SCHEMA_VERSION,
        "preset": cfg["name"],
        "dataset_hash": schema.dataset_hash(ident, {s: v["sha256"] for s, v in splits.items()}),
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
