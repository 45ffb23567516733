"""``python -m benchmarks.generation [--preset paper] [--quick]``: time the data generator end to end.

Two measurements (``make bench-data``; ``docs/benchmarks.md`` explains them):

1. **End to end**: :func:`data_gen.generate.generate` on the whole preset (every split) into a
   temporary folder with the preset's ``jobs``, exactly as ``python -m data_gen`` runs it. Timing
   wrappers (a few microseconds per call) are put around the solver, the renderer, the HDF5
   writes, the merge, the statistics and the file hashes, in the parent and in the worker
   processes, so one run gives both the wall time and where it goes.
2. **One trajectory per launch**: the same solver (:func:`data_gen.mpm.simulate`) run on a
   representative subset of the preset's trajectories, once one disc per launch and once in
   batches of ``chunk_size`` as the generator does, in this single process. The one-per-launch
   time of the whole preset is *extrapolated* as ``a + b * particles`` per trajectory, with
   ``a`` the measured cost of a launch of a one-particle disc and ``b`` the subset's time per
   particle (the particle counts of every trajectory come from the seeded initial conditions,
   which cost milliseconds to draw).

The numbers are printed as a table and stored under the key ``"data_gen"`` of
``bench/results.json`` (the other benchmark, ``python -m benchmarks.learner``, writes ``"vdgns"``).
This module never imports torch.
"""

from __future__ import annotations

import json
import os
import platform
import shutil
import sys
import tempfile
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np

from data_gen import generate as gen
from data_gen.config import ConfigError, apply_overrides, load_preset
from vdgns.config import CommandParser
from vdgns.errors import friendly

REPO = Path(__file__).resolve().parents[1]
RESULTS = REPO / "bench" / "results.json"
#: Environment variable naming the folder where worker processes leave their timings.
TIMINGS_ENV = "VDGNS_BENCH_TIMINGS"
TARGET_S = 300.0  # all three splits of the paper preset in under 5 minutes on 2 cores


# --------------------------------------------------------------------------- shared helpers


def machine_info() -> dict:
    """CPU model, core count, Python version and the load average (1, 5, 15 min)."""
    model = platform.processor() or "unknown"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return {
        "cpu": model,
        "cores": os.cpu_count(),
        "python": platform.python_version(),
        "loadavg": load_average(),
    }


def load_average() -> list[float]:
    """The 1, 5 and 15 minute load averages (empty where the OS has none)."""
    try:
        return [round(x, 2) for x in os.getloadavg()]
    except OSError:
        return []


class CpuShare:
    """How much CPU other processes took while a block ran (``with CpuShare() as c: ...``).

    ``others`` is the average number of cores busy with processes outside this one and its
    reaped children (from /proc/stat minus getrusage): the honest measure of how contended
    the timings are, which the load average (it counts this process too) is not.
    """

    def __enter__(self) -> CpuShare:
        self.t0, self.busy0, self.mine0 = time.perf_counter(), _busy_seconds(), _my_seconds()
        return self

    def __exit__(self, *exc) -> None:
        wall = max(time.perf_counter() - self.t0, 1e-9)
        busy = _busy_seconds() - self.busy0
        mine = _my_seconds() - self.mine0
        self.wall = wall
        self.mine = mine / wall
        self.others = max(busy - mine, 0.0) / wall if busy == busy else float("nan")

    def as_dict(self) -> dict:
        return {
            "wall_s": self.wall,
            "cores_this_run": self.mine,
            "cores_other_processes": self.others,
        }


def _busy_seconds() -> float:
    """CPU seconds all cores spent busy since boot (NaN where /proc/stat is missing)."""
    try:
        fields = [float(x) for x in Path("/proc/stat").read_text().split("\n")[0].split()[1:]]
    except (OSError, ValueError):
        return float("nan")
    idle = fields[3] + (fields[4] if len(fields) > 4 else 0.0)  # idle + iowait
    return (sum(fields[:8]) - idle) / os.sysconf("SC_CLK_TCK")


def _my_seconds() -> float:
    """CPU seconds of this process and its reaped children."""
    import resource

    total = 0.0
    for who in (resource.RUSAGE_SELF, resource.RUSAGE_CHILDREN):
        r = resource.getrusage(who)
        total += r.ru_utime + r.ru_stime
    return total


def update_results(section: str, data: dict, path: Path = RESULTS) -> Path:
    """Replace ``section`` of the JSON file ``path`` (other sections kept), atomically."""
    path.parent.mkdir(parents=True, exist_ok=True)
    try:
        results = json.loads(path.read_text())
    except (OSError, json.JSONDecodeError):
        results = {}
    results[section] = data
    tmp = path.with_name(path.name + ".partial")
    tmp.write_text(json.dumps(results, indent=2, default=float))
    os.replace(tmp, path)
    return path


def quick_overrides(cfg: dict) -> list[str]:
    """Overrides that shrink the preset to about 50 trajectories (``--quick``)."""
    out = []
    for split in ("train", "test"):
        if split in cfg["splits"]:
            out.append(f"splits.{split}.per_material=5")
    if "sweep" in cfg["splits"]:
        out += ["splits.sweep.n_angles=5", "splits.sweep.per_angle=2"]
    return out


# --------------------------------------------------------------------------- instrumentation


class _Clock:
    """Seconds spent in wrapped functions, by name."""

    def __init__(self) -> None:
        self.seconds: dict[str, float] = {}
        self.calls: dict[str, int] = {}

    def wrap(self, name: str, fn: Callable) -> Callable:
        def timed(*args, **kwargs):
            t0 = time.perf_counter()
            try:
                return fn(*args, **kwargs)
            finally:
                self.seconds[name] = self.seconds.get(name, 0.0) + time.perf_counter() - t0
                self.calls[name] = self.calls.get(name, 0) + 1

        timed.__wrapped__ = fn
        return timed


#: The generator functions replaced by :class:`instrumented` (in this process only).
_ORIGINAL: dict[str, Callable] = {}
_WORKER_CLOCK = _Clock()
_WORKER_ORIGINAL: dict[tuple[object, str], Callable] = {}


def _patch_worker() -> None:
    """Wrap the solver, renderer and trajectory writer of this process once."""
    if _WORKER_ORIGINAL:
        return
    from data_gen import mpm, render
    from vdgns.data import schema

    for module, attr, name in (
        (mpm, "simulate", "simulate"),
        (render, "render_video", "render"),
        (schema, "write_trajectory", "write"),
    ):
        _WORKER_ORIGINAL[(module, attr)] = getattr(module, attr)
        setattr(module, attr, _WORKER_CLOCK.wrap(name, getattr(module, attr)))


def _unpatch_worker() -> None:
    for (module, attr), fn in _WORKER_ORIGINAL.items():
        setattr(module, attr, fn)
    _WORKER_ORIGINAL.clear()


def _original(name: str) -> Callable:
    """The generator's own function ``name`` (a spawned worker imports it unpatched)."""
    return _ORIGINAL.get(name) or getattr(gen, name)


def _timed_worker_init(*args, **kwargs) -> None:
    """Pool initializer: the generator's own (Taichi init, with its arguments), timed."""
    t0 = time.perf_counter()
    start = time.time()
    _original("_worker_init")(*args, **kwargs)
    _patch_worker()
    info = {"pid": os.getpid(), "start": start, "init": time.perf_counter() - t0}
    _write_timing(f"init-{os.getpid()}", info)


def _timed_run_chunk(args):
    """The generator's chunk worker, with the time of every phase recorded."""
    _patch_worker()
    before = dict(_WORKER_CLOCK.seconds)
    start = time.time()
    result = _original("_run_chunk")(args)
    split, chunk, counts, total = result
    phases = {k: v - before.get(k, 0.0) for k, v in _WORKER_CLOCK.seconds.items()}
    _write_timing(
        f"chunk-{split}-{chunk:04d}",
        {
            "pid": os.getpid(),
            "split": split,
            "chunk": chunk,
            "trajectories": len(counts),
            "particles": int(sum(counts)),
            "start": start,
            "end": time.time(),
            "total": total,
            **phases,
        },
    )
    return result


def _write_timing(name: str, data: dict) -> None:
    folder = os.environ.get(TIMINGS_ENV)
    if folder:
        Path(folder, f"{name}.json").write_text(json.dumps(data))


class instrumented:
    """Context manager that puts timing wrappers into :mod:`data_gen.generate` and restores them.

    The worker entry points are replaced by :func:`_timed_worker_init` / :func:`_timed_run_chunk`
    (picklable by name, so "spawn" workers import them from this module); merge, metadata,
    statistics and hashing are wrapped in this process.
    """

    def __init__(self, timings_dir: Path) -> None:
        self.timings_dir = timings_dir
        self.clock = _Clock()
        self.saved: dict[str, Callable] = {}

    def __enter__(self) -> _Clock:
        names = ("_worker_init", "_run_chunk", "merge", "write_metadata")
        names += ("dataset_statistics", "file_sha256")
        for name in names:
            self.saved[name] = getattr(gen, name)
        _ORIGINAL.update(self.saved)
        gen._worker_init = _timed_worker_init
        gen._run_chunk = _timed_run_chunk
        for name in ("merge", "write_metadata", "dataset_statistics", "file_sha256"):
            setattr(gen, name, self.clock.wrap(name, self.saved[name]))
        self.old_env = os.environ.get(TIMINGS_ENV)
        os.environ[TIMINGS_ENV] = str(self.timings_dir)
        return self.clock

    def __exit__(self, *exc) -> None:
        for name, fn in self.saved.items():
            setattr(gen, name, fn)
        _ORIGINAL.clear()
        _unpatch_worker()  # jobs=1 runs the chunks in this process
        if self.old_env is None:
            os.environ.pop(TIMINGS_ENV, None)
        else:
            os.environ[TIMINGS_ENV] = self.old_env


# --------------------------------------------------------------------------- 1. end to end


def particle_substeps(cfg: dict, particles: int) -> float:
    """Particle-substeps of trajectories with ``particles`` particles in all."""
    from data_gen.mpm import MPMConfig

    return float(particles) * (cfg["n_frames"] - 1) * MPMConfig(**cfg["solver"]).substeps


def end_to_end(cfg: dict) -> dict:
    """Run the whole preset into ``cfg["out"]`` (which must be empty) and time every phase."""
    out = Path(cfg["out"])
    timings = out.parent / (out.name + "-timings")
    timings.mkdir(parents=True, exist_ok=True)
    with instrumented(timings) as clock:
        t0 = time.perf_counter()
        t0_epoch = time.time()
        summary = gen.generate(cfg, progress=False)
        wall = time.perf_counter() - t0
    chunks = [json.loads(p.read_text()) for p in sorted(timings.glob("chunk-*.json"))]
    inits = [json.loads(p.read_text()) for p in sorted(timings.glob("init-*.json"))]
    n_traj = int(summary["simulated"])
    particles = int(sum(summary["particles"]))
    jobs = max(1, min(int(cfg["jobs"]), len(chunks)))
    worker = {k: float(sum(c.get(k, 0.0) for c in chunks)) for k in ("simulate", "render", "write")}
    worker["chunks_total"] = float(sum(c["total"] for c in chunks))
    worker["other"] = worker["chunks_total"] - worker["simulate"] - worker["render"]
    worker["other"] -= worker["write"]
    worker["taichi_init"] = float(sum(i["init"] for i in inits))
    # The pool phase: from the start of generate() to the last chunk written.
    pool_wall = max(c["end"] for c in chunks) - t0_epoch if chunks else 0.0
    startup = min(c["start"] for c in chunks) - t0_epoch if chunks else 0.0
    s = clock.seconds
    merge_total = s.get("merge", 0.0)
    metadata = s.get("write_metadata", 0.0)
    stats = s.get("dataset_statistics", 0.0)
    sha = s.get("file_sha256", 0.0)
    sizes = {split: Path(path).stat().st_size for split, path in summary.get("files", {}).items()}
    return {
        "trajectories": n_traj,
        "particles": particles,
        "frames": cfg["n_frames"],
        "jobs": jobs,
        "chunk_size": cfg["chunk_size"],
        "wall_s": wall,
        "traj_per_min": 60.0 * n_traj / wall,
        "particle_substeps": particle_substeps(cfg, particles),
        "particle_substeps_per_s": particle_substeps(cfg, particles) / wall,
        "particle_substeps_per_s_per_job_in_solver": particle_substeps(cfg, particles)
        / max(worker["simulate"], 1e-9),
        "target_s": TARGET_S,
        "meets_target": wall < TARGET_S,
        "pool_startup_s": startup,
        "wall_phases_s": {
            "pool (simulate + render + write parts, in parallel)": pool_wall,
            "merge parts into split files": merge_total - metadata,
            "statistics (dataset_statistics on train.h5)": stats,
            "sha256 of split files": sha,
            "metadata other": metadata - stats - sha,
            "rest (pool teardown, checks)": wall - pool_wall - merge_total,
        },
        "worker_seconds": worker,
        "file_bytes": sizes,
    }


# --------------------------------------------------------------------------- 2. per launch


def subset_indices(n: int, k: int) -> list[int]:
    """``k`` indices spread evenly over ``range(n)`` (every material and split is covered)."""
    k = max(1, min(k, n))
    return sorted({int(round(x)) for x in np.linspace(0, n - 1, k)})


def per_launch(cfg: dict, subset: int, repeats: int = 1) -> dict:
    """One disc per solver launch vs batches of ``chunk_size`` on the same subset, one process.

    Returns the measured subset times and the one-per-launch time of the whole preset
    extrapolated as ``a + b * particles`` per trajectory: ``a`` is the measured time of a launch
    with a one-particle disc, ``b`` the subset's remaining time per particle.
    """
    from data_gen import mpm

    solver = mpm.MPMConfig(**cfg["solver"])
    specs = [s for split_specs in gen.plan(cfg).values() for s in split_specs]
    discs = [
        mpm.sample_disc(np.random.default_rng(s.seed), solver, s.material, s.friction_angle)
        for s in specs
    ]
    counts = np.array([len(d.positions) for d in discs])
    idx = subset_indices(len(discs), subset)
    chosen = [discs[i] for i in idx]
    n_frames = int(cfg["n_frames"])
    mpm.init_taichi(cfg.get("arch", "cpu"))
    t0 = time.perf_counter()
    mpm.simulate(chosen[:1], 2, solver)  # first launch: compiles the kernel
    compile_s = time.perf_counter() - t0

    single = np.zeros(len(chosen))
    batched = []
    size = int(cfg["chunk_size"])
    for _ in range(repeats):
        for j, d in enumerate(chosen):
            t0 = time.perf_counter()
            mpm.simulate([d], n_frames, solver)
            dt = time.perf_counter() - t0
            single[j] = dt if single[j] == 0 else min(single[j], dt)
        t0 = time.perf_counter()
        for c in range(0, len(chosen), size):
            mpm.simulate(chosen[c : c + size], n_frames, solver)
        batched.append(time.perf_counter() - t0)
    n_sub = counts[idx]
    # Fixed cost of a launch (399 kernel calls, grid clears, checks): a one-particle disc.
    dot = mpm.Disc("water", 45.0, np.array([0.5, 0.5]), 0.01, np.array([[0.5, 0.5]], np.float32))
    overhead = []
    for _ in range(5):
        t0 = time.perf_counter()
        mpm.simulate([dot], n_frames, solver)
        overhead.append(time.perf_counter() - t0)
    a = float(np.min(overhead))  # the least disturbed by other processes
    b = max(float(single.sum()) - a * len(idx), 0.0) / float(n_sub.sum())
    predicted_serial = float(a * len(counts) + b * counts.sum())
    jobs = int(cfg["jobs"])
    batched_s = float(min(batched))
    return {
        "subset": len(idx),
        "subset_particles": int(n_sub.sum()),
        "all_trajectories": len(counts),
        "all_particles": int(counts.sum()),
        "compile_s": compile_s,
        "subset_one_per_launch_s": float(single.sum()),
        "subset_batched_s": batched_s,
        "batched_speedup": float(single.sum()) / batched_s,
        "one_per_launch_particle_substeps_per_s": particle_substeps(cfg, int(n_sub.sum()))
        / float(single.sum()),
        "batched_particle_substeps_per_s": particle_substeps(cfg, int(n_sub.sum())) / batched_s,
        "launch_overhead_s": a,
        "seconds_per_particle": b,
        "extrapolated_one_per_launch_serial_s": predicted_serial,
        "extrapolated_one_per_launch_with_jobs_s": predicted_serial / max(jobs, 1),
        "jobs": jobs,
    }


# --------------------------------------------------------------------------- report


def format_report(res: dict) -> str:
    """The tables printed at the end."""
    e, p = res["end_to_end"], res["per_launch"]
    lines = [
        f"data generator benchmark: preset {res['preset']!r}{' (quick)' if res['quick'] else ''}",
        f"machine: {res['machine']['cpu']}, {res['machine']['cores']} cores; load average "
        f"before {res['machine']['loadavg']} after {res['loadavg_after']}",
        "",
        f"1. end to end (generate(), jobs={e['jobs']}, chunks of {e['chunk_size']}, "
        f"{e['trajectories']} trajectories x {e['frames']} frames, {e['particles']} particles)",
        f"   wall time                 {e['wall_s']:8.1f} s   (target < {e['target_s']:.0f} s: "
        f"{'met' if e['meets_target'] else 'NOT met'})",
        f"   CPU: this run {e['cpu']['cores_this_run']:.2f} cores, other processes "
        f"{e['cpu']['cores_other_processes']:.2f} cores on average (of {res['machine']['cores']})",
        f"   trajectories per minute   {e['traj_per_min']:8.0f}",
        f"   particle-substeps / s     {e['particle_substeps_per_s'] / 1e6:8.2f} M (wall, all jobs)"
        f";  {e['particle_substeps_per_s_per_job_in_solver'] / 1e6:.2f} M per job inside the "
        "solver",
        "   wall time by phase:",
    ]
    for k, v in e["wall_phases_s"].items():
        lines.append(f"     {k:<52} {v:7.2f} s  {100 * v / e['wall_s']:5.1f} %")
    lines.append(
        f"       (the pool's first chunk started {e['pool_startup_s']:.2f} s after the start: "
        "spawn, imports, Taichi init)"
    )
    w = e["worker_seconds"]
    lines.append(f"   inside the pool, worker-seconds summed over {e['jobs']} jobs:")
    for k in ("simulate", "render", "write", "other"):
        share = 100 * w[k] / max(w["chunks_total"], 1e-9)
        lines.append(f"     {k:<52} {w[k]:7.2f} s  {share:5.1f} % of chunk time")
    lines.append(
        f"     {'(outside the chunks) worker start, ti.init':<52} {w['taichi_init']:7.2f} s"
    )
    lines += [
        "",
        f"2. one trajectory per launch vs batched ({p['subset']} of {p['all_trajectories']} "
        f"trajectories, evenly spread, one process, Taichi single-threaded)",
        f"   other processes used {p['cpu']['cores_other_processes']:.2f} cores on average",
        f"   kernel compile (first launch)            {p['compile_s']:7.2f} s",
        f"   subset, one disc per launch              {p['subset_one_per_launch_s']:7.2f} s  "
        f"({p['one_per_launch_particle_substeps_per_s'] / 1e6:.2f} M particle-substeps/s)",
        f"   subset, batches of {e['chunk_size']:<2}                    "
        f"{p['subset_batched_s']:7.2f} s  ({p['batched_particle_substeps_per_s'] / 1e6:.2f} M "
        f"particle-substeps/s)  -> batching x{p['batched_speedup']:.2f}",
        f"   model: {p['launch_overhead_s'] * 1e3:.1f} ms per launch (a 1-particle disc) + "
        f"{p['seconds_per_particle'] * 1e3:.3f} ms per particle (whole trajectory, from the "
        "subset)",
        f"   EXTRAPOLATED one-per-launch solver time of all {p['all_trajectories']} trajectories: "
        f"{p['extrapolated_one_per_launch_serial_s']:.1f} s serial, "
        f"{p['extrapolated_one_per_launch_with_jobs_s']:.1f} s over {p['jobs']} jobs "
        f"(vs {w['simulate'] / max(e['jobs'], 1):.1f} s of batched solver time per job measured "
        "in 1.)",
    ]
    return "\n".join(lines)


def build_parser() -> CommandParser:
    p = CommandParser("python -m benchmarks.generation", __doc__, raw_description=True)
    p.add_option("--preset", default="paper", help="preset name or YAML file (default paper)")
    p.add_option(
        "--quick",
        action="store_true",
        help="about 50 trajectories and a subset of 8 (seconds; for checks)",
    )
    p.add_option("--jobs", type=int, help="worker processes (default: the preset's)")
    p.add_option("--subset", type=int, help="trajectories of the one-per-launch run (default 32)")
    p.add_option("--json", type=Path, default=RESULTS, help=f"results file (default {RESULTS})")
    p.add_option("--keep", action="store_true", help="keep the temporary data folder")
    p.add_option("overrides", nargs="*", metavar="key=value", help="override preset values")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    machine = machine_info()
    try:
        cfg = load_preset(args.preset)
        extra = quick_overrides(cfg) if args.quick else []
        if args.jobs is not None:
            extra.append(f"jobs={args.jobs}")
        cfg = apply_overrides(cfg, extra + args.overrides)
    except ConfigError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    tmp = Path(tempfile.mkdtemp(prefix="vdgns-bench-data-"))
    try:
        cfg = apply_overrides(cfg, [f"out={tmp / 'data'}"])
        print(f"generating preset {cfg['name']!r} into {tmp / 'data'} ...", flush=True)
        with CpuShare() as cpu_e2e:
            e2e = end_to_end(cfg)
        e2e["cpu"] = cpu_e2e.as_dict()
        print(f"  done in {e2e['wall_s']:.1f} s; one trajectory per launch ...", flush=True)
        subset = args.subset or (8 if args.quick else 32)
        with CpuShare() as cpu_launch:
            launch = per_launch(cfg, subset)
        launch["cpu"] = cpu_launch.as_dict()
    except (gen.GenerationError, ValueError) as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    finally:
        if not args.keep:
            shutil.rmtree(tmp, ignore_errors=True)
    res = {
        "preset": cfg["name"],
        "quick": args.quick,
        "machine": machine,
        "loadavg_after": load_average(),
        "end_to_end": e2e,
        "per_launch": launch,
        "time": time.strftime("%Y-%m-%d %H:%M:%S"),
    }
    print()
    print(format_report(res))
    path = update_results("data_gen", res, args.json)
    print(f"\nresults: {path} (key 'data_gen')" + (f"; data kept in {tmp}" if args.keep else ""))
    return 0


if __name__ == "__main__":
    with friendly():
        sys.exit(main())
