"""The compiled CPU kernels of ``kernels.cpp``, built on first use.

* :func:`edge_block`: without gradients on the CPU, :func:`vdgns.models.factored.process` runs
  each message-passing block's edges (both gathers, the edge product, the tanh, the stored hidden
  latents and the sum at the receivers) in one pass over the edges, tile by tile in registers,
  instead of eager torch's pass per op (docs/benchmarks.md, "(c) Rollouts"): the numbers of the
  torch path up to float rounding.
* :func:`motion_maps`: the default video encoder's motion maps of uint8 videos
  (:func:`vdgns.models.video.motion_maps`) in one read of the video bytes: the same numbers
  exactly.
* :func:`radius_graph`: the particle graph's fixed-radius neighbours as a cell list
  (:func:`vdgns.data.neighbors.radius_graph`, method ``"compiled"``): the same edges in the same
  order as the other back ends.
* :func:`edge_features`: the graph's normalised edge attributes
  (:func:`vdgns.data.features.edge_features`) in one pass over the edges: the numbers of the
  torch path up to the rounding of the distance.
* :func:`w1_curves`: the exact W1 of a rollout at every frame
  (:func:`vdgns.evaluation.metrics.wasserstein_curve`), each frame's assignment started from the
  previous frame's: the same values as the other exact solvers up to float rounding.

``tests/test_kernels.py`` compares each with the torch paths.

The kernels are compiled once per machine with ``torch.utils.cpp_extension`` (a C++ compiler,
which most Linux systems have, and ``ninja``, a dependency of vdgns), for this
CPU (``-march=native``), and cached under ``$VDGNS_CACHE`` (default ``~/.cache/vdgns``) in a file
named by a hash of the source, the compiler flags, the torch version and the CPU's instruction
sets, so machines that share a home directory each get their own. A build goes to a temporary
directory and is moved into place in one rename: processes building at the same time, or a build
killed half-way, never leave a broken file. Where the build fails the torch paths serve, with one
warning saying why; ``VDGNS_KERNEL=0`` turns the kernels off.
"""

from __future__ import annotations

import contextlib
import contextvars
import functools
import hashlib
import os
import platform
import shutil
import tempfile
import warnings
from collections.abc import Callable, Iterator
from pathlib import Path

import torch

__all__ = [
    "cache_dir",
    "disabled",
    "edge_block",
    "edge_features",
    "kernel_key",
    "motion_maps",
    "radius_graph",
    "w1_curves",
]

SOURCE = Path(__file__).with_name("kernels.cpp")
FLAGS = ("-O3", "-march=native", "-fopenmp")


#: set inside :func:`disabled`
_OFF: contextvars.ContextVar[bool] = contextvars.ContextVar("vdgns_kernels_off", default=False)


@contextlib.contextmanager
def disabled() -> Iterator[None]:
    """Inside, every kernel is reported unavailable, so everything takes the torch paths (to
    compare the two, or to time them)."""
    token = _OFF.set(True)
    try:
        yield
    finally:
        _OFF.reset(token)


def _ops() -> object | None:
    return None if _OFF.get() else _load()


def cache_dir() -> Path:
    """Where built kernels are kept: ``$VDGNS_CACHE/kernels`` (default ``~/.cache/vdgns``)."""
    root = os.environ.get("VDGNS_CACHE") or Path.home() / ".cache" / "vdgns"
    return Path(root) / "kernels"


def _cpu_features() -> str:
    """The CPU's instruction-set flags (``/proc/cpuinfo``), else the platform's description."""
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith(("flags", "Features")):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return f"{platform.machine()} {platform.processor()}"


def kernel_key() -> str:
    """The hash that names this machine's build: source, flags, torch version, CPU features."""
    digest = hashlib.sha256()
    for part in (SOURCE.read_bytes(), " ".join(FLAGS).encode(), torch.__version__.encode()):
        digest.update(part)
    digest.update(_cpu_features().encode())
    return digest.hexdigest()[:16]


def _build(name: str, target: Path) -> None:
    """Compile the kernel (which also loads it) and move the library to ``target`` atomically."""
    from torch.utils import cpp_extension

    target.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=target.parent, prefix=f".{name}-") as tmp:
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cpp_extension.load(
                name,
                [str(SOURCE)],
                extra_cflags=list(FLAGS),
                build_directory=tmp,
                is_python_module=False,
                verbose=False,
            )
        partial = Path(tmp) / f"{name}.so.partial"
        shutil.copyfile(Path(tmp) / f"{name}.so", partial)
        os.replace(partial, target)


@functools.cache
def _load() -> object | None:
    """``torch.ops.vdgns`` with the kernels, or None (turned off, or not built/loaded)."""
    if os.environ.get("VDGNS_KERNEL", "1").strip().lower() in ("0", "false", "no", "off"):
        return None
    name = f"vdgns_kernels_{kernel_key()}"
    target = cache_dir() / f"{name}.so"
    try:
        if target.exists():
            torch.ops.load_library(str(target))
        else:
            _build(name, target)
        return torch.ops.vdgns
    except Exception as exc:  # noqa: BLE001 - any build failure falls back to the torch path
        warnings.warn(
            f"vdgns: the compiled kernels are unavailable ({type(exc).__name__}: "
            f"{str(exc).strip().splitlines()[-1] if str(exc).strip() else exc!r}); rollouts, "
            "evaluation and the motion maps use the torch paths (the same numbers, slower). It "
            "needs a C++ compiler, "
            f"ninja (pip install ninja) and a writable cache directory ({cache_dir()}, set "
            "VDGNS_CACHE to move it); set VDGNS_KERNEL=0 to silence this.",
            RuntimeWarning,
            stacklevel=3,
        )
        return None


def edge_block() -> Callable | None:
    """The compiled block op, built or loaded on the first call; None where it is unavailable.

    ``op(sender, receiver, src, product, pre_weight, pre_bias, senders, receivers, crow, store)
    -> summed``: for edges sorted by receiver (``crow``: ``(N + 1,)`` offsets of each receiver's
    edges), ``h_e = tanh(x_e @ product + sender[senders[e]] + receiver[receivers[e]])`` with
    ``x_e = src[e]``, or ``x_e = tanh(src[e] @ pre_weight + pre_bias)`` when a pre-layer is given
    (the edge encoder's hidden layer, ``pre_weight`` transposed ``(in, K)``); ``h_e`` is written
    to ``store[e]`` when ``store`` is given (it may be ``src`` itself); returns the ``(N, H)``
    sums of ``h_e`` at the receivers. float32, contiguous; ``H`` 16..128 in steps of 16.
    """
    ops = _ops()
    return None if ops is None else ops.edge_block


def motion_maps() -> Callable | None:
    """The compiled motion-map op, or None: ``op(video, threshold, pool) -> maps`` for a
    contiguous uint8 ``(B, F, H, W, C)`` video, an integer ``threshold`` (a change counts when it
    is larger) and a ``pool`` that divides H and W; ``(B, F, H / pool, W / pool)`` float32, the
    share of each block's pixels where a channel changed since the previous frame (0 at the first)."""
    ops = _ops()
    return None if ops is None else ops.motion_maps


def radius_graph() -> Callable | None:
    """The compiled neighbour search, or None: ``op(pos, r, batch, loop) -> edge_index`` for a
    contiguous ``(N, D)`` float32/float64 CPU tensor with ``D <= 3``, ``batch`` ``(N,)`` long or
    None; the ``(2, E)`` edges of :func:`vdgns.data.neighbors.radius_graph`, bit for bit."""
    ops = _ops()
    return None if ops is None else ops.radius_graph


def edge_features() -> Callable | None:
    """The compiled edge attributes, or None: ``op(pos, edge_index, mean, std) -> (E, D + 1)``
    ``([|d|, d] - mean) / std`` with ``d = pos[edge_index[1]] - pos[edge_index[0]]``, for a
    contiguous float32/float64 ``(N, D)`` CPU ``pos`` with ``D <= 3``, a contiguous ``(2, E)``
    long ``edge_index`` and ``(D + 1,)`` ``mean`` and ``std`` of ``pos``'s dtype."""
    ops = _ops()
    return None if ops is None else ops.edge_features


def w1_curves() -> Callable | None:
    """The compiled W1 curves, or None: ``op(truths, preds) -> curves`` for lists of contiguous
    float64 ``(T, N, D)`` CPU tensors, pair by pair of the same shape; each curve ``(T,)`` holds
    the exact W1 (uniform weights, Euclidean cost) of every frame, ``inf`` where a frame is not
    finite. The pairs run on torch's threads."""
    ops = _ops()
    return None if ops is None else ops.w1_curves
