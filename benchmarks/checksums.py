"""``python -m benchmarks.checksums [--data.root data/paper]``: what the integrity checks cost.

1. Fletcher-32: the training split rewritten twice into a temporary folder, with the layout of
   files made before the filter (contiguous datasets) and with the generator's own
   (:func:`vdgns.data.schema.write_trajectory`: chunked, Fletcher-32), then the size of each and the
   time of the reads training makes (:class:`vdgns.data.StateDataset`: a state window of C + 2
   frames, a whole video) and of a whole trajectory's positions (statistics, rollouts).
2. sha256 verification (:func:`vdgns.data.schema.verify_files`) of the data folder: the first open
   (read from disk: the files are evicted from the page cache first, where the OS allows it;
   and from the page cache), then a cached open.

Times are the best of ``--repeats`` passes (the machine may be shared).
"""

from __future__ import annotations

import os
import re
import sys
import tempfile
import time
from pathlib import Path

import h5py
import numpy as np

from vdgns.data import schema


def rewrite(src: Path, dst: Path, checksums: bool) -> None:
    """``src`` with every dataset contiguous (``checksums=False``) or as the generator writes it."""
    with h5py.File(src, "r") as s, h5py.File(dst, "w") as d:
        d.attrs.update(s.attrs)
        for name in s:
            if checksums:
                traj = schema.read_trajectory(s, name)
                schema.write_trajectory(d, int(name), traj)
            else:
                g = d.create_group(name)
                for key in s[name]:
                    g.create_dataset(key, data=schema.read(s[name][key]))
            d[name].attrs.update(s[name].attrs)


def evict(path: Path) -> bool:
    """Drop ``path`` from the page cache (its next read comes from disk); False if not possible."""
    if not hasattr(os, "posix_fadvise"):
        return False
    fd = os.open(path, os.O_RDONLY)
    try:
        os.fsync(fd)
        os.posix_fadvise(fd, 0, 0, os.POSIX_FADV_DONTNEED)
        return True
    finally:
        os.close(fd)


def read_times(
    paths: list[Path], n_windows: int, n_videos: int, repeats: int
) -> list[dict[str, float]]:
    """Best time per read of each file's datasets, the files taking turns in every pass."""
    from vdgns.data.dataset import StateDataset

    sets = [StateDataset(path) for path in paths]
    rng = np.random.default_rng(0)
    states = rng.integers(0, len(sets[0]), n_windows)
    videos = rng.integers(0, sets[0].n_traj, n_videos)
    best = [{"window": np.inf, "video": np.inf, "positions": np.inf} for _ in paths]
    for _ in range(repeats):
        for ds, b in zip(sets, best):
            t0 = time.perf_counter()
            for i in states:
                ds.read_window(*ds.state(int(i)))
            t1 = time.perf_counter()
            for k in videos:
                ds.read_video(int(k))
            t2 = time.perf_counter()
            for k in range(ds.n_traj):
                schema.read(ds.file[ds.names[k]]["position"])
            t3 = time.perf_counter()
            b["window"] = min(b["window"], (t1 - t0) / n_windows)
            b["video"] = min(b["video"], (t2 - t1) / n_videos)
            b["positions"] = min(b["positions"], (t3 - t2) / ds.n_traj)
    return best


def parse_args(argv: list[str] | None = None):
    from vdgns.config import CommandParser, add_data_arguments

    p = CommandParser("python -m benchmarks.checksums", __doc__, raw_description=True)
    add_data_arguments(p, verify=False, root="data/paper")
    p.add_option("--windows", type=int, default=5000, help="state windows read per pass")
    p.add_option("--videos", type=int, default=500, help="videos read per pass")
    p.add_option("--repeats", type=int, default=5)
    p.add_option("--sha256_only", action="store_true", help="only the sha256 verification")
    # ``--data DIR``, this command's older spelling of --data.root (a group name in jsonargparse)
    argv = list(sys.argv[1:] if argv is None else argv)
    argv = [re.sub(r"^--data(?==|$)", "--data.root", token) for token in argv]
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> None:
    a = parse_args(argv)
    root = Path(a.data.root)
    if not a.sha256_only:
        fletcher32_cost(a, root)
    sha256_cost(root)


def fletcher32_cost(a, root: Path) -> None:
    train = schema.split_path(root, "train")
    schema.validate(train)
    print(f"Fletcher-32: {train} rewritten both ways")
    print(f"  {'layout':<34} {'MB':>8} {'window':>10} {'video':>9} {'positions':>10}")
    with tempfile.TemporaryDirectory(dir=root.parent) as tmp:
        layouts = {"contiguous (before)": False, "chunked + Fletcher-32": True}
        paths = [Path(tmp) / f"{checksums}.h5" for checksums in layouts.values()]
        for path, checksums in zip(paths, layouts.values()):
            rewrite(train, path, checksums)
        times = read_times(paths, a.windows, a.videos, a.repeats)
        for label, path, t in zip(layouts, paths, times):
            size = path.stat().st_size
            print(
                f"  {label:<34} {size / 1e6:8.2f} {1e6 * t['window']:8.1f} us "
                f"{1e3 * t['video']:6.3f} ms {1e3 * t['positions']:7.3f} ms"
            )


def sha256_cost(data: Path) -> None:
    files = [data / e["file"] for e in schema.load_metadata(data)["splits"].values()]
    mb = sum(f.stat().st_size for f in files) / 1e6
    cache = data / schema.VERIFIED_FILE
    saved = cache.read_bytes() if cache.exists() else None
    print(f"sha256 verification of {data} ({len(files)} files, {mb:.0f} MB)")
    try:
        for label, cold in (("first open, from disk", True), ("first open, page cache", False)):
            cache.unlink(missing_ok=True)
            if cold and not all(evict(f) for f in files):
                continue
            v = schema.verify_files(data)
            print(f"  {label:<26} {v.seconds:8.3f} s  ({mb / v.seconds:5.0f} MB/s)")
        v = schema.verify_files(data)
        print(f"  {'cached open':<26} {1e3 * v.seconds:8.3f} ms (files hashed: {len(v.hashed)})")
    finally:
        if saved is not None:
            cache.write_bytes(saved)


if __name__ == "__main__":
    from vdgns.errors import friendly

    with friendly():
        main()
