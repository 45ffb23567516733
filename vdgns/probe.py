"""``python -m vdgns.probe [--data.root data/paper] [--steps 3000] [...]``

Can the video encoder tell the materials apart at all? VDGNS learns P only through the one-step
loss of the GNS; this probe gives the same encoder (``conf/model/vdgns.yaml``'s
``video_encoder``, or any size on the command line) the strongest signal there is: the material
label itself, with cross-entropy through a linear layer on P. What it reaches on the test videos
bounds what VDGNS can learn from the same videos; the gap between training and test accuracy
says whether the data set has enough videos for the encoder to generalise.

Logs a run (tag ``kind=probe``) to MLflow: accuracy and silhouette of P on both splits every
``--eval_every`` steps (``probe/*``), and the final confusion matrix (``probe/confusion.md``,
``probe/probe.json``). Examples::

    python -m vdgns.probe                                       # the paper data, 3000 steps
    python -m vdgns.probe --data.root data/tiny --steps 20 --eval_every 10
    python -m vdgns.probe --video_encoder.pixel_offset 0 --lr 1e-5
    python -m vdgns.probe --data.appearance.kind random          # re-render every draw
    python -m vdgns.probe --data.appearance.kind random --data.appearance.held_out_backgrounds 3

With ``--data.appearance.kind random`` (:mod:`vdgns.data.appearance`) every training video drawn is
re-rendered with a random colour, opacity, background and mirror image, as training does with
the same option; with held-out backgrounds the accuracy on the test videos that show one of them
is reported apart (``probe/test_accuracy_held_out_backgrounds``).
"""

from __future__ import annotations

import json
import sys
import tempfile
import time
from dataclasses import asdict, fields
from pathlib import Path

import mlflow
import numpy as np
import torch
import torch.nn.functional as F
from mlflow.entities import Metric, Param
from sklearn.metrics import confusion_matrix

from vdgns import tracking
from vdgns.config import CommandParser, add_data_arguments, add_tracking_argument, boolean
from vdgns.data import schema
from vdgns.data.appearance import KINDS, AppearanceConfig
from vdgns.data.dataset import DataError, StateDataset, resolve_root
from vdgns.data.schema import MATERIALS
from vdgns.errors import UsageError, run_main
from vdgns.evaluation import metrics
from vdgns.evaluation.studies import read_videos
from vdgns.models.simulator import VideoEncoderConfig
from vdgns.models.video import VideoEncoder


def load_videos(
    root: Path, split: str, frames: int | None = None
) -> tuple[torch.Tensor, np.ndarray]:
    """All videos of a split as one ``(K, F, H, W, C)`` uint8 tensor and their material indices
    (read and checked as training reads them: :class:`vdgns.data.dataset.StateDataset`)."""
    path = schema.split_path(root, split)
    if not path.exists():
        raise DataError(f"{path} is missing: {schema.REGENERATE}")
    ds = StateDataset(path, video_frames=frames)
    return torch.from_numpy(read_videos(ds, range(ds.n_traj), None)), ds.material_index


def test_backgrounds(root: Path) -> list[str]:
    """The background photograph of every test video, in trajectory order."""
    return schema.validate(schema.split_path(root, "test")).backgrounds


def motion_features(root: Path, split: str, first_frame: int = 100) -> np.ndarray:
    """Six numbers per trajectory from its true particle positions: the final extent in x and y,
    their ratio, and the mean speed, mean |acceleration| and late mean speed after ``first_frame``."""
    ds = StateDataset(schema.split_path(root, split), history=1, first_frame=0, pairing="any")
    rows = []
    for k in range(ds.n_traj):
        p = ds.read_positions(k)
        v = np.diff(p[first_frame:], axis=0)
        w, h = np.ptp(p[-1, :, 0]), np.ptp(p[-1, :, 1])
        late = np.abs(v[-len(v) // 3 :]).mean()
        rows.append(
            [w, h, h / max(w, 1e-6), np.abs(v).mean(), np.abs(np.diff(v, axis=0)).mean(), late]
        )
    return np.array(rows)


def motion_reference(
    root: Path, train_y: np.ndarray, test_y: np.ndarray, first_frame: int = 100
) -> float:
    """Test accuracy of a logistic regression on :func:`motion_features`: how far the materials
    can be told apart from the motion the videos show, without any pixels."""
    from sklearn.linear_model import LogisticRegression
    from sklearn.pipeline import make_pipeline
    from sklearn.preprocessing import StandardScaler

    clf = make_pipeline(StandardScaler(), LogisticRegression(max_iter=5000))
    clf.fit(motion_features(root, "train", first_frame), train_y)
    return float(clf.score(motion_features(root, "test", first_frame), test_y))


def _layered(cls, keys: tuple[str, ...], overrides: dict, config: Path | None):
    """``cls`` from the section ``keys`` of VDGNS's layered configuration (``conf/``, then
    ``config``), then ``overrides`` (None values left out)."""
    from vdgns.config import fit_files, layered, section

    base = section(layered(fit_files("vdgns", "paper", [config])), *keys)
    base.update({k: v for k, v in overrides.items() if v is not None})
    return cls(**base)


def appearance_config(overrides: dict, config: Path | None = None) -> AppearanceConfig:
    """The ``data.appearance`` of ``vdgns.fit --model vdgns`` (and ``config``), then ``overrides``."""
    return _layered(AppearanceConfig, ("data", "appearance"), overrides, config)


def encoder_config(overrides: dict, config: Path | None = None) -> VideoEncoderConfig:
    """The ``model.video_encoder`` of ``vdgns.fit --model vdgns`` (and ``config``), then ``overrides``."""
    return _layered(VideoEncoderConfig, ("model", "video_encoder"), overrides, config)


def _int_list(text: str | list[int]) -> list[int]:
    if isinstance(text, list):
        return [int(x) for x in text]
    return [int(x) for x in text.split(",") if x.strip()]


def parse_args(argv: list[str]):
    p = CommandParser("python -m vdgns.probe", __doc__.split("\n\n")[1], raw_description=True)
    add_data_arguments(p, root="data/paper")
    p.add_option(
        "--config",
        type=Path,
        default=None,
        help="a vdgns.fit config file whose model.video_encoder and data.appearance apply "
        "(e.g. conf/paper_exact.yaml); options given here override it",
    )
    p.add_option("--steps", type=int, default=3000, help="optimiser steps")
    p.add_option("--batch_size", type=int, default=8, help="videos per step (the paper's 8)")
    p.add_option("--lr", type=float, default=1e-4, help="Adam learning rate (VDGNS's 1e-4)")
    p.add_option("--eval_every", type=int, default=500, help="steps between evaluations")
    p.add_option("--video_frames", type=int, default=None, help="first frames of each video")
    p.add_option("--seed", type=int, default=0)
    add_tracking_argument(p, experiment="vdgns-probe", run_name=True)
    for f in fields(VideoEncoderConfig):
        layers = f.name in ("frame_layers", "conv_channels")
        kind = {"pixel_offset": float, "motion_threshold": float, "inputs": str}.get(
            f.name, _int_list if layers else int
        )
        p.add_option(
            f"--video_encoder.{f.name}",
            type=kind,
            default=None,
            help=f"video encoder {f.name}{' as 256,192,192' if layers else ''}"
            " (default: conf/model/vdgns.yaml)",
        )
    p.add_option("--data.appearance.kind", choices=KINDS, default=None)
    p.add_option("--data.appearance.mirror", type=boolean, default=None, metavar="BOOL")
    p.add_option("--data.appearance.backgrounds", default=None)
    p.add_option("--data.appearance.held_out_backgrounds", type=int)
    a = p.parse_args(argv)
    for name in ("steps", "batch_size", "eval_every"):
        if getattr(a, name) < 1:
            raise UsageError(f"--{name} must be >= 1, got {getattr(a, name)}")
    if a.video_frames is not None and a.video_frames < 1:
        raise UsageError(
            f"--video_frames must be >= 1 (or left out: every frame), got {a.video_frames}"
        )
    return a


def evaluate(encoder, head, videos: torch.Tensor, labels: np.ndarray, chunk: int = 40) -> dict:
    """Accuracy, silhouette of P and the predicted classes of every video."""
    with torch.no_grad():
        p = torch.cat([encoder(videos[i : i + chunk]) for i in range(0, len(videos), chunk)])
        pred = head(p).argmax(1).numpy()
    enc = p.double().numpy()
    sil = metrics.silhouette(enc, labels) if enc.std() > 0 else float("nan")
    return {"accuracy": float((pred == labels).mean()), "silhouette": sil, "pred": pred}


def confusion_markdown(labels: np.ndarray, pred: np.ndarray) -> tuple[str, list[list[int]]]:
    present = sorted(set(labels) | set(pred))
    cm = confusion_matrix(labels, pred, labels=present)
    names = [MATERIALS[i] for i in present]
    lines = ["| true \\ predicted | " + " | ".join(names) + " |", "|---" * (len(names) + 1) + "|"]
    lines += [f"| {n} | " + " | ".join(str(v) for v in row) + " |" for n, row in zip(names, cm)]
    return "\n".join(lines) + "\n", cm.tolist()


def main(argv: list[str] | None = None) -> dict:
    a = parse_args(sys.argv[1:] if argv is None else argv)
    root = resolve_root(a.data.root)
    meta = schema.load_metadata(root)
    verification = schema.verify_files(root, meta, skip=a.data.verify is False)
    train_v, train_y = load_videos(root, "train", a.video_frames)
    test_v, test_y = load_videos(root, "test", a.video_frames)
    ve = encoder_config(
        {f.name: a.video_encoder[f.name] for f in fields(VideoEncoderConfig)}, a.config
    )
    ap = appearance_config(
        {f.name: a.data.appearance.get(f.name) for f in fields(AppearanceConfig)}, a.config
    )
    # the training videos as training re-renders them (None: the stored ones)
    train_ds = StateDataset(
        schema.split_path(root, "train"), video_frames=a.video_frames, appearance=ap
    )
    restyler = train_ds.restyler
    held_out = np.zeros(len(test_y), dtype=bool)
    if restyler is not None and restyler.held_out:
        held_out = np.array(test_backgrounds(root)) == np.array(restyler.held_out)[:, None]
        held_out = held_out.any(0)
    torch.manual_seed(a.seed)
    n_classes = len(MATERIALS)
    size, channels = tuple(train_v.shape[2:4]), int(train_v.shape[4])
    encoder = VideoEncoder(image_size=size, channels=channels, **asdict(ve))
    head = torch.nn.Linear(encoder.encoding_dim, n_classes)
    opt = torch.optim.Adam([*encoder.parameters(), *head.parameters()], lr=a.lr)
    gen = torch.Generator().manual_seed(a.seed)
    y = torch.from_numpy(train_y)

    uri = tracking.resolve_tracking_uri(a.mlflow.tracking_uri)
    tracking.prepare_store(uri)
    from vdgns.tracking.version import code_version

    # the client, not MLflow's fluent API: no process-wide active run or experiment is left
    # behind for a later command in the same process (a notebook, a test)
    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(a.mlflow.experiment)
    exp_id = exp.experiment_id if exp is not None else client.create_experiment(a.mlflow.experiment)
    name = a.mlflow.run_name or f"probe-{meta.get('name', root.name)}-s{a.seed}"
    history = []
    tags = {
        "kind": "probe",
        "model": "probe",
        "dataset": str(root),
        "dataset_hash": verification.dataset_hash,
        "dataset_verified": str(verification.verified).lower(),
        "code_version": code_version(),
        "seed": str(a.seed),
    }
    run = client.create_run(exp_id, tags=tags, run_name=name)
    run_id = run.info.run_id

    def log_metrics(values: dict, step: int = 0) -> None:
        now = int(time.time() * 1000)
        client.log_batch(
            run_id, metrics=[Metric(k, float(v), now, step) for k, v in values.items()]
        )

    status = "FAILED"
    try:
        params = {k: v for k, v in vars(a).items() if not k.startswith(("ve_", "ap_"))}
        params = {
            **params,
            **{f"video_encoder.{k}": v for k, v in asdict(ve).items()},
            **{f"data.appearance.{k}": v for k, v in asdict(ap).items()},
        }
        client.log_batch(run_id, params=[Param(k, str(v)) for k, v in params.items()])
        t0 = time.perf_counter()
        for step in range(a.steps + 1):
            if step % a.eval_every == 0 or step == a.steps:
                encoder.eval()
                tr = evaluate(encoder, head, train_v, train_y)
                te = evaluate(encoder, head, test_v, test_y)
                encoder.train()
                row = {
                    "step": step,
                    "train_accuracy": tr["accuracy"],
                    "test_accuracy": te["accuracy"],
                    "train_silhouette": tr["silhouette"],
                    "test_silhouette": te["silhouette"],
                    "seconds": time.perf_counter() - t0,
                }
                if held_out.any():
                    row["test_accuracy_held_out_backgrounds"] = float(
                        (te["pred"][held_out] == test_y[held_out]).mean()
                    )
                history.append(row)
                logged = {f"probe/{k}": v for k, v in row.items() if k != "step"}
                log_metrics(logged, step=step)
                print(
                    f"step {step:>6}  accuracy train {tr['accuracy']:.2f} test {te['accuracy']:.2f}"
                    f"  silhouette train {tr['silhouette']:+.2f} test {te['silhouette']:+.2f}"
                    f"  ({row['seconds']:.0f} s)",
                    flush=True,
                )
            if step == a.steps:
                break
            i = torch.randint(0, len(train_v), (a.batch_size,), generator=gen)
            if restyler is None:
                videos = train_v[i]
            else:
                seeds = torch.randint(0, 2**62, (a.batch_size,), generator=gen).tolist()
                videos = torch.from_numpy(
                    np.stack([train_ds.read_video(k, s) for k, s in zip(i.tolist(), seeds)])
                )
            loss = F.cross_entropy(head(encoder(videos)), y[i])
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            if not torch.isfinite(loss):
                raise RuntimeError(f"the probe's loss is {loss.item()} at step {step}: lower --lr")
        table, cm = confusion_markdown(test_y, te["pred"])
        chance = float(np.bincount(test_y).max() / len(test_y))
        motion = motion_reference(root, train_y, test_y, int(meta.get("first_frame", 100)))
        log_metrics({"probe/motion_reference_accuracy": motion})
        result = {
            "run_id": run_id,
            "chance": chance,
            "motion_reference_accuracy": motion,
            "history": history,
            "test_confusion": cm,
            "materials": [MATERIALS[i] for i in sorted(set(test_y) | set(te["pred"]))],
        }
        with tempfile.TemporaryDirectory() as tmp:
            md = Path(tmp) / "confusion.md"
            md.write_text(
                f"# Material probe, test videos, step {a.steps}\n\naccuracy {te['accuracy']:.3f}"
                f" (chance {chance:.3f}; a logistic regression on six motion features of the"
                f" true trajectories: {motion:.3f})\n\n{table}"
            )
            (Path(tmp) / "probe.json").write_text(json.dumps(result, indent=1))
            client.log_artifacts(run_id, tmp, "probe")
        status = "FINISHED"
    finally:
        client.set_terminated(run_id, status)
    print(
        f"\ntest videos, step {a.steps} (chance {chance:.2f}; from the true motion: {motion:.2f}):"
    )
    print(table)
    print(f"run {run_id} in {uri}; open it with: {tracking.ui_command(uri)}")
    return result


def cli_main() -> int:
    return run_main(main)


if __name__ == "__main__":
    sys.exit(cli_main())
