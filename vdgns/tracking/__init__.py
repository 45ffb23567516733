"""MLflow plumbing shared by the entry points: where the store is, a fast reachability check,
the logger of a run, finding runs again (by id, or the latest of a model) and loading the
trained model of a run (:func:`load_model`)."""

from __future__ import annotations

import os
import urllib.error
import urllib.request
from dataclasses import dataclass, field
from pathlib import Path

from vdgns.errors import UsageError

DEFAULT_TRACKING_URI = "sqlite:///mlflow.db"


class TrackingError(RuntimeError):
    """The tracking store cannot be used; the message names the URI and the fix."""


@dataclass
class MLflowConfig:
    """Experiment tracking.

    Args:
        tracking_uri: MLflow store; default ``$MLFLOW_TRACKING_URI`` or ``sqlite:///mlflow.db``
            (an embedded file, nothing to start). ``http://127.0.0.1:5000`` for an ``mlflow server``.
        experiment: experiment name; baseline and VDGNS runs of one study share it.
        run_name: ``None``: ``<model>-<preset>-s<seed>``.
        tags: extra tags of the run.
    """

    tracking_uri: str | None = None
    experiment: str = "vdgns"
    run_name: str | None = None
    tags: dict[str, str] = field(default_factory=dict)


def resolve_tracking_uri(uri: str | None = None) -> str:
    return uri or os.environ.get("MLFLOW_TRACKING_URI") or DEFAULT_TRACKING_URI


def check_reachable(uri: str, timeout: float = 5.0) -> None:
    """Fail within ``timeout`` seconds, with the fix, when an HTTP tracking server does not answer."""
    if not uri.startswith(("http://", "https://")):
        return
    url = uri.rstrip("/") + "/health"
    try:
        with urllib.request.urlopen(url, timeout=timeout) as r:  # noqa: S310 - the user's own URI
            if r.status == 200:
                return
            reason = f"HTTP {r.status}"
    except (urllib.error.URLError, OSError, ValueError) as e:
        reason = str(getattr(e, "reason", e))
    raise TrackingError(
        f"the MLflow tracking server {uri} does not answer ({reason}). Start one with "
        f"`make mlflow-server` (or `mlflow server --host 127.0.0.1 --port PORT`), or log to the "
        f"embedded store instead: unset MLFLOW_TRACKING_URI / pass --mlflow.tracking_uri "
        f"{DEFAULT_TRACKING_URI}"
    )


def prepare_store(uri: str) -> None:
    """Make the store ready before a run uses it.

    HTTP: :func:`check_reachable`. SQLite: create (or migrate) the database under an exclusive
    file lock (``<db>.lock`` beside it), so that two runs started at once on a fresh store do not
    both run MLflow's schema migrations (the loser fails with ``duplicate column name``).
    """
    check_reachable(uri)
    if not uri.startswith("sqlite:///"):
        return
    import mlflow

    try:
        import fcntl
    except ImportError:  # Windows: no flock; start concurrent runs on a fresh store one by one
        mlflow.MlflowClient(tracking_uri=uri).search_experiments(max_results=1)
        return

    path = Path(uri[len("sqlite:///") :])
    if path.name in ("", ":memory:"):
        return
    path.parent.mkdir(parents=True, exist_ok=True)
    with open(path.with_name(path.name + ".lock"), "a") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)
        try:
            mlflow.MlflowClient(tracking_uri=uri).search_experiments(max_results=1)
        finally:
            fcntl.flock(lock, fcntl.LOCK_UN)


def configure_client() -> None:
    """Short HTTP retries so a server that dies mid-run fails in seconds, not minutes."""
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_MAX_RETRIES", "2")
    os.environ.setdefault("MLFLOW_HTTP_REQUEST_TIMEOUT", "30")


def get_run(uri: str, run_id: str):
    """The MLflow run ``run_id`` in ``uri``, or a :class:`TrackingError` that says where to look."""
    import mlflow
    from mlflow.exceptions import MlflowException

    client = mlflow.MlflowClient(tracking_uri=uri)
    try:
        return client.get_run(run_id)
    except MlflowException:
        raise TrackingError(
            f"there is no MLflow run {run_id!r} in {uri}: list runs with `mlflow ui "
            f"--backend-store-uri {uri}` (or check the tracking URI: MLFLOW_TRACKING_URI, "
            f"--mlflow.tracking_uri for fit, --mlflow.tracking_uri for evaluate/compare/simulate)"
        ) from None


def run_config(uri: str, run) -> dict:
    """The resolved configuration the run trained with: its ``config.yaml`` artifact (what
    ``vdgns.fit`` logs, the LightningCLI dump), as a dict with ``data``, ``model``, ``trainer``."""
    import tempfile

    import mlflow
    import yaml
    from mlflow.exceptions import MlflowException

    client = mlflow.MlflowClient(tracking_uri=uri)
    try:
        with tempfile.TemporaryDirectory() as tmp:
            path = client.download_artifacts(run.info.run_id, "config.yaml", tmp)
            text = Path(path).read_text()
    except (MlflowException, OSError):
        raise TrackingError(
            f"run {run.info.run_id} has no config.yaml artifact (runs made by `python -m "
            f"vdgns.fit` log one): evaluate a run trained with vdgns.fit"
        ) from None
    return yaml.safe_load(text) or {}


def latest_run(uri: str, experiment: str, model: str | None = None, finished_only: bool = False):
    """The most recent run of ``experiment`` (of ``model`` if given), or None."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    exp = client.get_experiment_by_name(experiment)
    if exp is None:
        return None
    filters = []
    if model:
        filters.append(f"tags.model = '{model}'")
    if finished_only:
        filters.append("attributes.status = 'FINISHED'")
    runs = client.search_runs(
        [exp.experiment_id],
        filter_string=" and ".join(filters),
        order_by=["attributes.start_time DESC"],
        max_results=1,
    )
    return runs[0] if runs else None


def load_model(uri: str, run, checkpoint: str | os.PathLike | None = None, device: str = "cpu"):
    """The trained model of ``run`` (an MLflow run or its id), on ``device``.

    ``checkpoint`` (a ``.ckpt`` of the run) when given, else the run's logged model
    (``runs:/ID/model``), else its best (or last) checkpoint artifact. A :class:`UsageError`
    says which when the checkpoint is missing or unreadable, is of another model than the run's
    ``model`` tag, or the run has neither a logged model nor a checkpoint artifact.
    """
    import mlflow
    from mlflow.exceptions import MlflowException

    if isinstance(run, str):
        run = get_run(uri, run)
    run_id, tag = run.info.run_id, run.data.tags.get("model")
    if checkpoint is not None:
        path = Path(checkpoint)
        if not path.is_file():
            raise UsageError(f"--checkpoint {path} does not exist")
        return _load_checkpoint(path, tag, run_id, f"--checkpoint {path}", device)
    mlflow.set_tracking_uri(uri)
    try:
        model = mlflow.pytorch.load_model(f"runs:/{run_id}/model", map_location=device)
    except (MlflowException, OSError):
        return _load_checkpoint_artifact(uri, run_id, tag, device)
    if tag is not None and getattr(model, "model_name", None) != tag:
        raise UsageError(f"the model of run {run_id} is not a {tag} model")
    return model


def _load_checkpoint(path: Path, tag: str | None, run_id: str, name: str, device: str):
    """The model of a Lightning checkpoint of ``vdgns.fit``, checked against the run's tag."""
    import torch

    from vdgns.models.simulator import MODELS, checkpoint_hparams

    try:
        ckpt = torch.load(path, map_location="cpu", weights_only=False)
    except Exception as e:  # noqa: BLE001 - any unreadable file gets the same answer
        raise UsageError(f"{path} is not a readable checkpoint ({type(e).__name__}: {e})") from None
    state = ckpt.get("state_dict") if isinstance(ckpt, dict) else None
    if not state:
        raise UsageError(f"{path} is not a Lightning checkpoint of vdgns.fit (no state_dict)")
    kind = "vdgns" if any(k.startswith("video_encoder.") for k in state) else "baseline"
    if tag is not None and kind != tag:
        raise UsageError(
            f"{name} is a {kind} checkpoint but run {run_id} is a {tag} run: pass a checkpoint "
            f"of this run, or the run id of that checkpoint"
        )
    saved = ckpt.get("hyper_parameters") or {}
    # options added since the checkpoint: the values it was trained with, not today's defaults
    trained = checkpoint_hparams(kind, saved)
    extra = {k: v for k, v in trained.items() if k not in saved or k == "video_encoder"}
    return MODELS[kind].load_from_checkpoint(path, map_location=device, weights_only=False, **extra)


def checkpoint_artifacts(uri: str, run_id: str) -> list[str]:
    """Names of the run's checkpoint artifacts (``checkpoints/*.ckpt``), sorted; [] when it has
    none or its artifact store cannot be reached."""
    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    try:
        names = [Path(a.path).name for a in client.list_artifacts(run_id, "checkpoints")]
    except Exception:  # noqa: BLE001 - an unreachable artifact store: no checkpoint either
        names = []
    return sorted(n for n in names if n.endswith(".ckpt"))


def download_checkpoint(uri: str, run_id: str, name: str) -> Path:
    """The run's checkpoint artifact ``name`` as a local file (a local store hands out its own)."""
    import tempfile

    import mlflow

    client = mlflow.MlflowClient(tracking_uri=uri)
    return Path(client.download_artifacts(run_id, f"checkpoints/{name}", tempfile.mkdtemp()))


def _load_checkpoint_artifact(uri: str, run_id: str, tag: str | None, device: str):
    """The model of the run's best (else last) checkpoint artifact."""
    ckpts = checkpoint_artifacts(uri, run_id)
    if not ckpts:
        raise UsageError(
            f"run {run_id} has no logged model (runs:/{run_id}/model) and no checkpoint "
            f"artifact (runs of `python -m vdgns.fit` log both): pass --checkpoint PATH"
        )
    name = next((n for n in ckpts if n.startswith("best")), ckpts[-1])
    local = download_checkpoint(uri, run_id, name)
    return _load_checkpoint(local, tag, run_id, f"checkpoint {name}", device)


def ui_command(uri: str) -> str:
    if uri.startswith(("http://", "https://")):
        return f"open {uri}"
    return f"mlflow ui --backend-store-uri {uri} --port 5000   (then open http://127.0.0.1:5000)"
