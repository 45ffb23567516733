"""``python -m benchmarks.gpu`` (``make bench-gpu``): the GPU check, beside the CPU.

On a CUDA machine: makes the tiny data set with Taichi on CUDA (and says whether Taichi really
ran there: it falls back to the CPU with only a warning), trains VDGNS and the baseline for a few
hundred steps on the GPU and a few dozen on the CPU, runs a 300-step rollout of every test
trajectory on both, and prints steps per second side by side. Not part of CI; writes
``bench/gpu.json``.
"""

from __future__ import annotations

import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch


def taichi_arch_check(out: Path) -> dict:
    """Make the tiny data set with ``arch=cuda`` in a subprocess; report the arch Taichi used."""
    code = (
        "import taichi as ti, json, time, sys\n"
        "from data_gen import mpm\n"
        "from data_gen.config import load_preset, apply_overrides\n"
        "from data_gen.generate import generate\n"
        "mpm.init_taichi('cuda')\n"
        "arch = str(ti.lang.impl.current_cfg().arch)\n"
        f"cfg = apply_overrides(load_preset('tiny'), ['out={out}', 'arch=cuda', 'jobs=1'])\n"
        "t = time.perf_counter(); generate(cfg, progress=False)\n"
        "print(json.dumps({'taichi_arch': arch, 'seconds': time.perf_counter() - t}))\n"
    )
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True)
    if proc.returncode != 0:
        return {"taichi_arch": "failed", "error": proc.stderr[-2000:]}
    result = json.loads(proc.stdout.strip().splitlines()[-1])
    result["really_cuda"] = "cuda" in result["taichi_arch"]
    return result


def train_speed(model_name: str, root: Path, accelerator: str, steps: int) -> float:
    """Optimiser steps per second (after 10 warm-up steps) of ``model_name`` on ``accelerator``."""
    import lightning as L

    from vdgns.data.datamodule import VideoStateDataModule
    from vdgns.models.simulator import MODELS

    times: list[float] = []

    class Clock(L.Callback):
        def on_train_batch_end(self, *args, **kwargs):
            if accelerator == "gpu":
                torch.cuda.synchronize()
            times.append(time.perf_counter())

    L.seed_everything(0)
    dm = VideoStateDataModule(root=str(root), batch_size=8)
    trainer = L.Trainer(
        accelerator=accelerator,
        devices=1,
        max_steps=steps,
        logger=False,
        enable_checkpointing=False,
        enable_progress_bar=False,
        enable_model_summary=False,
        limit_val_batches=0,
        callbacks=[Clock()],
    )
    trainer.fit(MODELS[model_name](), datamodule=dm)
    return (len(times) - 11) / (times[-1] - times[10])


def rollout_speed(root: Path, device: str, steps: int = 300) -> float:
    """Rollout steps per second of all test trajectories at once (an untrained VDGNS)."""
    from vdgns.data.datamodule import VideoStateDataModule
    from vdgns.models.rollout import rollout
    from vdgns.models.simulator import VDGNS

    dm = VideoStateDataModule(root=str(root))
    ds = dm.dataset("test")
    model = VDGNS().to(device).eval()
    model.set_stats(dm.stats.to(device))
    windows = [
        torch.from_numpy(ds.read_window(k, 100)[:-1]).transpose(0, 1) for k in range(ds.n_traj)
    ]
    window = torch.cat(windows).to(device)
    batch = torch.repeat_interleave(
        torch.arange(ds.n_traj), torch.tensor([len(w) for w in windows])
    )
    video = torch.stack([torch.from_numpy(ds.read_video(k)) for k in range(ds.n_traj)]).to(device)
    with torch.no_grad():
        enc = model.encode_video(video)
    rollout(model, window, batch.to(device), enc, 5)  # warm up
    if device == "cuda":
        torch.cuda.synchronize()
    t = time.perf_counter()
    rollout(model, window, batch.to(device), enc, steps)
    if device == "cuda":
        torch.cuda.synchronize()
    return steps / (time.perf_counter() - t)


def parse_args(argv: list[str] | None = None):
    from vdgns.config import CommandParser

    p = CommandParser("python -m benchmarks.gpu", __doc__, raw_description=True)
    p.add_option("--gpu_steps", type=int, default=300, help="training steps timed on the GPU")
    p.add_option("--cpu_steps", type=int, default=40, help="training steps timed on the CPU")
    return p.parse_args(argv)


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if not torch.cuda.is_available():
        print("no CUDA device: run this on a GPU machine (make bench-gpu)")
        return 0
    results: dict = {"device": torch.cuda.get_device_name(0), "torch": torch.__version__}
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp) / "tiny"
        results["data_generation"] = taichi_arch_check(root)
        if not (root / "metadata.json").exists():  # CUDA generation failed: make it on the CPU
            from data_gen.config import apply_overrides, load_preset
            from data_gen.generate import generate

            generate(apply_overrides(load_preset("tiny"), [f"out={root}"]), progress=False)
        for model in ("vdgns", "baseline"):
            results[f"train_{model}_steps_per_s"] = {
                "gpu": train_speed(model, root, "gpu", args.gpu_steps),
                "cpu": train_speed(model, root, "cpu", args.cpu_steps),
            }
        results["rollout_steps_per_s"] = {
            "gpu": rollout_speed(root, "cuda"),
            "cpu": rollout_speed(root, "cpu"),
        }
    print(json.dumps(results, indent=2))
    Path("bench").mkdir(exist_ok=True)
    Path("bench/gpu.json").write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    from vdgns.errors import friendly

    with friendly():
        sys.exit(main())
