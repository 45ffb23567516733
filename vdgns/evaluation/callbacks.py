"""Lightning callbacks that compute the paper's Results and log them to MLflow.

One callback per result; each calls one function of :mod:`vdgns.evaluation.studies` on the data
module's datasets (not the sharded test loop), only on global rank zero, at ``on_test_end``
(``vdgns.fit`` tests the best checkpoint at the end, ``vdgns.evaluate`` re-tests a run) and,
with ``every_n_epochs=n``, also after every n-th validation during fit. Results go to the
trainer's :class:`~lightning.pytorch.loggers.MLFlowLogger` run through its ``MlflowClient``;
without one they are computed and kept on the callback (``.result``) but not logged. A result
that fails is reported as a warning and ``evaluation/errors/<key>.txt``, so a long training
still ends with its model logged. The callbacks of one round share the encodings of each
split's videos (:class:`vdgns.evaluation.studies.EncodingCache`): every video is encoded once.

Metrics (``step`` is the trainer's global step unless said otherwise):

* OneStepMSE: ``eval/one_step_mse`` (all states), ``eval/one_step_mse/<material>``,
  ``eval/one_step_mse_std/<material>``, ``eval/one_step_mse_ci95/<material>``,
  ``eval/encoding_variance/<material>`` (VDGNS);
* Rollout: ``eval/rollout_w1_final/<material>`` (W1 at the last frame, t = 3.99 s for 400-frame
  trajectories), ``eval/rollout_w1_mean/<material>`` (time mean), ``eval/rollout_diverged/<material>``
  and ``eval/rollout_diverged`` (counts);
* NoiseRobustness: ``eval/noise_increase/<material>`` [%] and ``eval/noise_mse/<material>``
  with step = index of the noise level (see ``noise.json`` for the levels);
* LatentSpace (VDGNS): ``eval/latent_explained_variance/pc1``, ``.../pc2``;
* Silhouette (VDGNS): ``eval/silhouette`` with step = video length in frames;
* EncodingProbe (VDGNS): ``eval/encoding/linear_acc_test`` (logistic regression on the
  training videos' standardised P, scored on the test videos), ``.../linear_acc_train``,
  ``.../knn_acc_test`` (k-NN, k = 5), ``.../silhouette_test``, ``.../silhouette_train``,
  ``.../chance`` (share of the most common test material),
  ``.../material_share_{test,train}`` and ``.../background_share_{test,train}`` (share of P's
  variance between materials, between background photographs) and
  ``eval/encoding/confusion/<true>/<predicted>`` (share of the true material's test videos the
  linear probe calls ``predicted``; the diagonal is the recall);
* Linearity (VDGNS): ``eval/linearity_r2_min``, ``eval/linearity_r2_mean`` (off-diagonal);
* FrictionSweep: ``eval/friction_mse`` and ``eval/friction_mse_std`` with step = angle index;
  VDGNS also ``eval/friction_pc1_spearman`` (Spearman rho of the angle with the sweep videos'
  projection on the test videos' first principal component, oriented water -> sand),
  ``eval/friction_pc1_spearman_p`` and ``eval/friction_pc1_spearman_own`` (|rho| on the sweep's
  own first component).

Artifacts, all under ``evaluation/``: ``table1.md``, ``table1.csv``, one ``<key>.png`` figure
per result (``noise``, ``rollout``, ``latent``, ``silhouette``, ``linearity``, ``friction``,
``friction_latent``, ``friction_pc1``), ``encoding.md`` (the probe and its confusion),
``figure1.png`` (the six panels, by :class:`Figure1`),
``rollouts/<i>_<material>_<trajectory>.gif`` (true | predicted) and ``.png`` (frames), and one
JSON per result, ``<key>.json``. Repeated evaluations (``every_n_epochs``) overwrite them.

JSON schemas (numbers are floats, NaN where undefined, e.g. a std of one sample; materials in
paper order, only those present; MSE in raw units, box units per frame^2, not x 1e-8):

* ``one_step.json`` - :func:`vdgns.evaluation.metrics.one_step_mse_table` plus the model name::

    {"model": "vdgns" | "baseline",
     "<material>": {"mean": float, "std": float, "ci_low": float, "ci_high": float,
                    "ci95": float, "count": int, "n_trajectories": int,
                    "trajectories": {"id": [K], "sum": [K], "count": [K]},
                    "encoding_variance": float  (VDGNS only)}, ...}

  ``std``: sample std of the per-state MSE; ``ci_low`` .. ``ci_high``: the 95 % interval of
  the mean from a bootstrap over the test trajectories (``ci95``: its half-width);
  ``trajectories``: per-trajectory MSE sums and state counts (a paired bootstrap of the
  VDGNS / baseline ratio in :mod:`vdgns.compare`).
* ``rollout.json``::

    {"model": str, "time": [s, ...] (T), "start": frame, "steps": int, "walls": bool,
     "materials": {"<material>": {"mean": [T], "std": [T], "ci_low": [T], "ci_high": [T],
                                  "ci95": [T], "count": int (rollouts averaged),
                                  "n_diverged": int}},
     "diagnostics": {"outside": {"<material>": {same keys}},
                     "height_error": {"<material>": {same keys}}}}

  W1 (box units) per time; diverged rollouts are counted, never averaged; ``ci_low`` ..
  ``ci_high``: 95 % interval of the mean from a bootstrap over the rollouts (trajectories).
  ``walls``: the integrator's walls (:func:`vdgns.models.rollout.wall_boundary`); ``outside``: the
  fraction of particles outside the box, ``height_error``: mean predicted minus mean true
  height (box units), per time (non-finite rollouts left out).
* ``noise.json``: ``{"model", "levels": [L], "mse": {m: [L]}, "increase": {m: [L] (%)},
  "increase_ci": {m: [[low, high] x L] (%)}, "count": {m: int}}``; ``increase_ci``: 95 %
  interval of the increase, a paired bootstrap over the trajectories.
* ``latent.json`` (VDGNS): ``{"model", "trajectories": [K], "materials": [K],
  "encodings": [[P] x K], "points_2d": [[2] x K], "explained_variance": [2],
  "quantile": 0.85, "kde_level": {m: float}, "encoding_variance": {m: float}}``.
* ``silhouette.json`` (VDGNS): ``{"model", "fps", "frames": [..], "seconds": [..],
  "silhouette": [..]}``.
* ``linearity.json`` (VDGNS): ``{"model", "materials": [K], "r2": [[K] x K], "r2_min",
  "r2_mean", "r2_centred": [[K] x K], "r2_centred_min", "r2_centred_mean", "n_interp",
  "endpoints", "n_states", "mean_encodings": [[P] x K]}``; ``r2``: the paper's pooled R^2,
  ``r2_centred``: the R^2 of the P-dependent part (:func:`vdgns.evaluation.metrics.linearity_scores`).
* ``friction.json``: ``{"model", "angles": [A] (deg), "mean": [A], "std": [A], "ci_low": [A],
  "ci_high": [A], "ci95": [A], "count": [A]}`` (the interval: a bootstrap over each angle's
  trajectories) plus, VDGNS, ``"video_angles": [K]``, ``"encodings": [[P] x K]``,
  ``"points_2d": [[2] x K]`` (in the test videos' PCA plane) and ``"pc1"``:
  :func:`vdgns.evaluation.metrics.friction_pc1_correlation` (``pc1 [K]``, ``rho``, ``p``, ``rho_own``,
  ``p_own``, ``reference_pc1 {m: float}``, ``reference_pc1_std``, ``explained_variance``).
  The baseline is fed the sand one-hot at every angle.
* ``encoding.json`` (VDGNS): ``{"model", "fit_split": "train", "eval_split": "test",
  "materials": [K], "linear_acc_test", "linear_acc_train", "knn_acc_test", "k",
  "silhouette_test", "silhouette_train", "chance", "confusion": [[K] x K] (counts, row: true),
  "knn_confusion", "n_train", "n_test", "material_share_test", "material_share_train",
  "background_share_test", "background_share_train", "trajectories": [S'], "true": [S'],
  "predicted": [S']}``.
"""

from __future__ import annotations

import importlib
import math
import tempfile
import time
import traceback
import weakref
from collections.abc import Mapping, Sequence
from pathlib import Path
from typing import Any, ClassVar

import numpy as np
from lightning.pytorch import Callback, LightningModule, Trainer
from lightning.pytorch.utilities import rank_zero_warn

from vdgns.evaluation import metrics, plots, studies
from vdgns.evaluation.studies import MAX_NODES, NOISE_LEVELS, VIDEO_LENGTHS
from vdgns.models.rollout import WALLS

#: Splits whose videos the latent-space callbacks can encode (the sweep holds one material).
VIDEO_SPLITS = ("test", "train")
#: The :func:`vdgns.evaluation.metrics.encoding_probe` numbers :class:`EncodingProbe` logs as
#: ``eval/encoding/<name>`` (and ``vdgns.compare`` shows).
ENCODING_METRICS = (
    "linear_acc_test",
    "linear_acc_train",
    "knn_acc_test",
    "silhouette_test",
    "silhouette_train",
    "chance",
    "material_share_test",
    "material_share_train",
    "background_share_test",
    "background_share_train",
)

__all__ = [
    "EncodingProbe",
    "EvaluationCallback",
    "Figure1",
    "FrictionSweep",
    "LatentSpace",
    "Linearity",
    "NoiseRobustness",
    "OneStepMSE",
    "Rollout",
    "Silhouette",
    "default_callbacks",
    "to_jsonable",
]

PREFIX = "evaluation"


def to_jsonable(obj: Any) -> Any:
    """Plain Python (lists, floats, ints, str keys) of numpy-laden results, for ``log_dict``."""
    if isinstance(obj, Mapping):
        return {str(k): to_jsonable(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return to_jsonable(obj.tolist())
    if isinstance(obj, (list, tuple)):
        return [to_jsonable(v) for v in obj]
    if isinstance(obj, (bool, np.bool_)):
        return bool(obj)
    if isinstance(obj, (int, np.integer)):
        return int(obj)
    if isinstance(obj, (float, np.floating)):
        return float(obj)
    return obj


class Sink:
    """Where a callback logs: one MLflow run, through its client, at one step."""

    def __init__(self, client, run_id: str, step: int) -> None:
        self.client, self.run_id, self.step = client, run_id, step
        self.logged: list[str] = []

    def metrics(self, values: Mapping[str, float], step: int | None = None) -> None:
        """Log the finite values (a NaN mean of an all-diverged material is left out)."""
        from mlflow.entities import Metric

        ts = int(time.time() * 1000)
        step = self.step if step is None else int(step)
        batch = [
            Metric(k, float(v), ts, step)
            for k, v in values.items()
            if v is not None and math.isfinite(float(v))
        ]
        for i in range(0, len(batch), 500):
            self.client.log_batch(self.run_id, metrics=batch[i : i + 500])
        self.logged += [m.key for m in batch]

    def figure(self, fig, name: str) -> None:
        path = f"{PREFIX}/{name}.png"
        self.client.log_figure(self.run_id, fig, path)
        self.logged.append(path)

    def text(self, text: str, name: str) -> None:
        path = f"{PREFIX}/{name}"
        self.client.log_text(self.run_id, text, path)
        self.logged.append(path)

    def json(self, obj: Mapping, key: str) -> None:
        path = f"{PREFIX}/{key}.json"
        self.client.log_dict(self.run_id, to_jsonable(obj), path)
        self.logged.append(path)

    def file(self, local: str | Path, folder: str) -> None:
        self.client.log_artifact(self.run_id, str(local), f"{PREFIX}/{folder}")
        self.logged.append(f"{PREFIX}/{folder}/{Path(local).name}")


def _mlflow_sink(trainer: Trainer, step: int | None = None) -> Sink | None:
    """A sink into the trainer's first MLflow logger's run (None without one)."""
    from lightning.pytorch.loggers import MLFlowLogger

    for logger in trainer.loggers:
        if isinstance(logger, MLFlowLogger):
            return Sink(
                logger.experiment, logger.run_id, trainer.global_step if step is None else step
            )
    return None


class EvaluationCallback(Callback):
    """Computes one paper result at the end of testing (and every n epochs), logs it on rank 0.

    Subclasses set :attr:`key` (the JSON / figure name) and implement :meth:`compute` (numbers
    from :mod:`vdgns.evaluation.studies`), :meth:`write` (log it) and, for a Figure 1 panel, :meth:`panel`.

    Args:
        every_n_epochs: also evaluate after every n-th validation during fit; None: only at
            the end (``on_test_end``).
    """

    key: ClassVar[str] = ""
    video_only: ClassVar[bool] = False  # applies only to a model that takes_video (VDGNS)
    #: per trainer, the videos encoded in this evaluation round (:class:`studies.EncodingCache`),
    #: shared by its callbacks; dropped when a validation or test round starts
    _rounds: ClassVar[weakref.WeakKeyDictionary] = weakref.WeakKeyDictionary()

    def __init__(self, every_n_epochs: int | None = None) -> None:
        if every_n_epochs is not None and every_n_epochs < 1:
            raise ValueError(f"every_n_epochs={every_n_epochs}: use None or a positive number")
        self.every_n_epochs = every_n_epochs
        self.result: Any = None
        self.fresh = False  # result computed in the current test / validation round
        self.seconds = 0.0  # time of the last evaluation
        self.logged: list[str] = []  # metric keys and artifact paths of the last evaluation
        self.log_step: int | None = None  # MLflow step to log at (None: the global step)

    # ------------------------------------------------------------------ when
    def due(self, trainer: Trainer) -> bool:
        """Whether this validation round is one of the every-n-epochs evaluations."""
        n = self.every_n_epochs
        return bool(n) and not trainer.sanity_checking and (trainer.current_epoch + 1) % n == 0

    def applies(self, pl_module: LightningModule) -> bool:
        return not self.video_only or pl_module.takes_video

    def on_validation_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.fresh = False
        self._rounds.pop(trainer, None)

    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.fresh = False
        self._rounds.pop(trainer, None)

    def encodings(self, trainer: Trainer) -> studies.EncodingCache:
        """The round's encodings of whole splits' videos, shared by the trainer's callbacks (a
        new cache once the global step moves: the weights changed)."""
        step, cache = self._rounds.get(trainer, (None, None))
        if cache is None or step != trainer.global_step:
            cache = studies.EncodingCache()
            self._rounds[trainer] = (trainer.global_step, cache)
        return cache

    def on_validation_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        if self.due(trainer):
            self.evaluate(trainer, pl_module)

    def on_test_end(self, trainer: Trainer, pl_module: LightningModule) -> None:
        self.evaluate(trainer, pl_module)

    # ------------------------------------------------------------------ what
    def evaluate(self, trainer: Trainer, pl_module: LightningModule) -> Any:
        """Compute and log the result once per round on global rank zero; None elsewhere."""
        if not trainer.is_global_zero or not self.applies(pl_module):
            return None
        if self.fresh:
            return self.result
        self.fresh = True
        sink = _mlflow_sink(trainer, self.log_step)
        t0 = time.perf_counter()
        self.result = None
        try:
            self.result = self.compute(trainer, pl_module)
            if sink is not None:
                self.write(sink, self.result, trainer, pl_module)
                sink.metrics({f"eval/seconds/{self.key}": time.perf_counter() - t0})
        except Exception as e:  # noqa: BLE001 - report, and let the run end with its model
            what = "computing" if self.result is None else "logging"
            rank_zero_warn(f"{type(self).__name__}: {what} failed: {type(e).__name__}: {e}")
            if sink is not None:
                try:
                    sink.text(traceback.format_exc(), f"errors/{self.key}.txt")
                except Exception:  # noqa: BLE001 - the store itself is down: the warning says it
                    pass
        self.seconds = time.perf_counter() - t0
        self.logged = [] if sink is None else sink.logged
        return self.result

    def compute(self, trainer: Trainer, pl_module: LightningModule) -> Any:
        raise NotImplementedError

    def write(self, sink: Sink, result: Any, trainer: Trainer, pl_module: LightningModule) -> None:
        """Log ``result`` (not named ``log``: Lightning sets ``callback.log`` to the module's)."""
        raise NotImplementedError

    def panel(self, result: Any, trainer: Trainer) -> dict | None:
        """Keyword arguments of this result's Figure 1 panel (None: not a panel)."""
        return None


def _sibling(trainer: Trainer, kind: type[EvaluationCallback]) -> EvaluationCallback | None:
    """The ``kind`` callback of the trainer; of several, the one on the test split (the paper's)."""
    found = [cb for cb in trainer.callbacks if isinstance(cb, kind)]
    return next((cb for cb in found if getattr(cb, "split", "test") == "test"), None) or next(
        iter(found), None
    )


def _split_suffix(split: str) -> tuple[str, str]:
    """``(split, suffix)`` of a video-split option: no suffix for the paper's test split."""
    if split not in VIDEO_SPLITS:
        raise ValueError(f"split={split!r}: choose one of {VIDEO_SPLITS}")
    return split, "" if split == "test" else f"_{split}"


class _StateSampled(EvaluationCallback):
    """A callback over every ``state_stride``-th state of a split, paired with videos by ``seed``,
    ``max_nodes`` particles per forward pass; ``function`` is the :mod:`vdgns.evaluation.studies`
    function that does the work."""

    function: Any

    def __init__(
        self,
        state_stride: int = 1,
        seed: int = 0,
        max_nodes: int = MAX_NODES,
        every_n_epochs: int | None = None,
    ) -> None:
        super().__init__(every_n_epochs)
        self.state_stride, self.seed, self.max_nodes = state_stride, seed, max_nodes

    def compute(self, trainer, pl_module):
        return self.function(
            pl_module,
            trainer.datamodule,
            state_stride=self.state_stride,
            seed=self.seed,
            max_nodes=self.max_nodes,
            encodings=self.encodings(trainer),
        )


class OneStepMSE(_StateSampled):
    """Table 1: one-step MSE per material (mean, std, 95 % CI) and the encoding variance.

    Args:
        state_stride: every n-th state of the test split (1: all, the paper's).
        seed: seed of the state-video pairing.
        max_nodes: particles per forward pass.
    """

    key = "one_step"

    function = staticmethod(studies.one_step)

    def write(self, sink, result, trainer, pl_module) -> None:
        table = result.table()
        values = {"eval/one_step_mse": float(result.mse.mean())}
        for m, row in table.items():
            values[f"eval/one_step_mse/{m}"] = row["mean"]
            values[f"eval/one_step_mse_std/{m}"] = row["std"]
            values[f"eval/one_step_mse_ci95/{m}"] = row["ci95"]
            values[f"eval/one_step_mse_ci_low/{m}"] = row["ci_low"]
            values[f"eval/one_step_mse_ci_high/{m}"] = row["ci_high"]
            if "encoding_variance" in row:
                values[f"eval/encoding_variance/{m}"] = row["encoding_variance"]
        sink.metrics(values)
        head = (
            f"# Table 1: one-step MSE of {result.model} on the {result.split} split\n\n"
            f"{len(result.mse)} states (every {self.state_stride}-th), each with a "
            f"class-matched video of another trajectory. MSE of the raw accelerations (box "
            f"units / frame^2), the plain mean over particles and dimensions; Std: sample "
            f"standard deviation over states; 95% CI of the mean: percentile bootstrap over the "
            f"trajectories ({metrics.BOOTSTRAP_RESAMPLES} resamples; the states of a trajectory "
            f"are consecutive frames, not independent).\n\n"
        )
        sink.text(head + metrics.table_to_markdown(table), "table1.md")
        sink.text(metrics.table_to_csv(table), "table1.csv")
        sink.json({"model": result.model, **table}, self.key)


class Rollout(EvaluationCallback):
    """Rollout error: W1 distance over time from t = 1 s to 4 s, and GIFs of a few rollouts.

    Args:
        start: first frame (None: the data module's first_frame, t = 1 s); the window is
            x_{start-C} .. x_start.
        steps: frames to roll out (300: to 4 s; cut to the frames the data holds).
        max_trajectories: test trajectories rolled out, balanced over materials (None: all).
        frame_stride: W1 every n-th frame (and the last one).
        n_animations: trajectories (one per material first) animated as GIFs.
        gif_stride: every n-th frame in the GIF (5: real time at 20 fps).
        band: band of the figure, "ci95" (the 95 % interval of the mean, a bootstrap over the
            trajectories) or "std" (+- the sample std across rollouts).
        max_error: a rollout with W1 above this also counts as diverged (None: no limit).
        escape: a rollout whose particles leave the box by more than this (box units) counts as
            diverged and stops (None: as the paper, every rollout is averaged however far it
            drifts; non-finite or collapsed ones always stop).
        walls: the MPM solver's walls in the integrator: a particle that a predicted step puts
            beyond a wall goes back on it, its velocity into the wall removed
            (:func:`vdgns.models.rollout.wall_boundary`); ``false``: the bare integrator.
        seed: seed of the video choice.

    Logs beside W1, per material: the fraction of particles outside the box and the mean
    height error over time (``rollout.json`` ``diagnostics``, ``rollout_diagnostics.png``,
    ``rollout_table.md``, metrics ``eval/rollout_outside_{final,max}/<material>`` and
    ``eval/rollout_height_error_{final,mean}/<material>``).
    """

    key = "rollout"

    def __init__(
        self,
        start: int | None = None,
        steps: int = 300,
        max_trajectories: int | None = None,
        frame_stride: int = 1,
        n_animations: int = 4,
        gif_stride: int = 5,
        band: str = "ci95",
        max_error: float | None = None,
        escape: float | None = None,
        walls: bool = WALLS,
        seed: int = 0,
        every_n_epochs: int | None = None,
    ) -> None:
        super().__init__(every_n_epochs)
        self.walls = bool(walls)
        if band not in ("std", "ci95"):
            raise ValueError(f"band={band!r}: choose 'std' or 'ci95'")
        self.start, self.steps, self.max_trajectories = start, steps, max_trajectories
        self.frame_stride, self.n_animations, self.gif_stride = (
            frame_stride,
            n_animations,
            gif_stride,
        )
        self.band, self.max_error, self.escape, self.seed = band, max_error, escape, seed

    def compute(self, trainer, pl_module) -> studies.RolloutResult:
        return studies.rollouts(
            pl_module,
            trainer.datamodule,
            start=self.start,
            steps=self.steps,
            max_trajectories=self.max_trajectories,
            seed=self.seed,
            frame_stride=self.frame_stride,
            keep=self.n_animations,
            max_error=self.max_error,
            escape=self.escape,
            walls=self.walls,
        )

    def write(self, sink, result, trainer, pl_module) -> None:
        values: dict[str, float] = {"eval/rollout_diverged": 0}
        for m, s in result.summary.items():
            values[f"eval/rollout_w1_final/{m}"] = s["mean"][-1]
            values[f"eval/rollout_w1_mean/{m}"] = float(np.mean(s["mean"]))
            values[f"eval/rollout_diverged/{m}"] = s["n_diverged"]
            values["eval/rollout_diverged"] += s["n_diverged"]
        diagnostics = result.diagnostics or {}
        for m, s in diagnostics.get("outside", {}).items():
            values[f"eval/rollout_outside_final/{m}"] = s["mean"][-1]
            values[f"eval/rollout_outside_max/{m}"] = float(np.max(s["mean"]))
        for m, s in diagnostics.get("height_error", {}).items():
            values[f"eval/rollout_height_error_final/{m}"] = s["mean"][-1]
            values[f"eval/rollout_height_error_mean/{m}"] = float(np.mean(s["mean"]))
        sink.metrics(values)
        sink.figure(
            plots.plot_rollout_error(result.summary, result.time, band=self.band), "rollout"
        )
        walls = "with walls" if result.walls else "without walls"
        sink.figure(
            plots.plot_rollout_diagnostics(
                result.summary, diagnostics, result.time, band=self.band,
                title=f"{result.model} rollouts, {walls}",
            ),
            "rollout_diagnostics",
        )  # fmt: skip
        sink.text(
            f"Rollouts of {result.model} ({walls}), means over the rollouts\n\n"
            + metrics.rollout_table_markdown(result.time, result.summary, diagnostics),
            "rollout_table.md",
        )
        sink.json(
            {
                "model": result.model,
                "time": result.time,
                "start": result.start,
                "steps": result.steps,
                "walls": result.walls,
                "materials": result.summary,
                "diagnostics": diagnostics,
            },
            self.key,
        )
        bounds = pl_module.stats.bounds.cpu().numpy()
        t0 = result.start * result.dt
        with tempfile.TemporaryDirectory() as tmp:
            for i, a in enumerate(result.animations):
                stem = Path(tmp) / f"{i}_{a['material']}_{a['name']}"
                plots.write_rollout_gif(
                    a["true"],
                    a["pred"],
                    stem.with_suffix(".gif"),
                    stride=self.gif_stride,
                    fps=1.0 / (result.dt * self.gif_stride),  # real time
                    bounds=bounds,
                    material=a["material"],
                )
                sink.file(stem.with_suffix(".gif"), "rollouts")
                n = len(a["true"])
                times = sorted({0, n // 4, n // 2, 3 * n // 4, n - 1})
                fig = plots.plot_rollout_frames(
                    a["true"], a["pred"], times, bounds=bounds, dt=result.dt, t0=t0 + result.dt,
                    material=a["material"],
                )  # fmt: skip
                sink.figure(fig, f"rollouts/{stem.name}")

    def panel(self, result, trainer) -> dict:
        return {"summaries": result.summary, "time": result.time, "band": self.band}


class NoiseRobustness(EvaluationCallback):
    """% increase of the one-step MSE under the training noise scaled by each level.

    Args:
        levels: fractions of the training noise (0 is always included).
        state_stride: every n-th state of the test split.
        seed: seed of the noise draws and the pairing.
    """

    key = "noise"

    def __init__(
        self,
        levels: Sequence[float] = NOISE_LEVELS,
        state_stride: int = 10,
        seed: int = 0,
        max_nodes: int = MAX_NODES,
        every_n_epochs: int | None = None,
    ) -> None:
        super().__init__(every_n_epochs)
        self.levels, self.state_stride = tuple(float(x) for x in levels), state_stride
        self.seed, self.max_nodes = seed, max_nodes

    def compute(self, trainer, pl_module) -> studies.NoiseResult:
        return studies.noise_robustness(
            pl_module,
            trainer.datamodule,
            levels=self.levels,
            state_stride=self.state_stride,
            seed=self.seed,
            max_nodes=self.max_nodes,
            encodings=self.encodings(trainer),
        )

    def write(self, sink, result, trainer, pl_module) -> None:
        for i in range(len(result.levels)):
            values = {f"eval/noise_increase/{m}": v[i] for m, v in result.increase.items()}
            values.update({f"eval/noise_mse/{m}": v[i] for m, v in result.mse.items()})
            sink.metrics(values, step=i)
        sink.figure(plots.plot_noise_robustness(result.increase_by_level()), "noise")
        sink.json(
            {
                "model": result.model,
                "levels": result.levels,
                "mse": result.mse,
                "increase": result.increase,
                "increase_ci": result.increase_ci,
                "count": result.count,
            },
            self.key,
        )

    def panel(self, result, trainer) -> dict:
        return {"increase": result.increase_by_level()}


class LatentSpace(EvaluationCallback):
    """PCA (2-D) + KDE per material of the test videos' encodings, 85 % contour (VDGNS).

    Args:
        quantile: probability mass inside the thick contour.
        grid_size: KDE grid points per axis.
        split: whose videos: ``test`` (the paper's); ``train`` shows what the encoder learned
            on the videos it saw (its artifacts and metrics then end in ``_train``).
    """

    key = "latent"
    video_only = True

    def __init__(
        self,
        quantile: float = 0.85,
        grid_size: int = 100,
        every_n_epochs: int | None = None,
        split: str = "test",
    ) -> None:
        super().__init__(every_n_epochs)
        self.quantile, self.grid_size = quantile, grid_size
        self.split, self.suffix = _split_suffix(split)
        self.key = f"{type(self).key}{self.suffix}"

    def compute(self, trainer, pl_module) -> studies.LatentResult:
        return studies.latent_space(
            pl_module,
            trainer.datamodule,
            split=self.split,
            quantile=self.quantile,
            grid_size=self.grid_size,
            encodings=self.encodings(trainer),
        )

    def write(self, sink, result, trainer, pl_module) -> None:
        ev = result.pca.explained_variance_ratio_
        sink.metrics(
            {
                f"eval/latent_explained_variance{self.suffix}/pc1": ev[0],
                f"eval/latent_explained_variance{self.suffix}/pc2": ev[1],
            }
        )
        sink.figure(plots.plot_latent_kde(**self.panel(result, trainer)), self.key)
        sink.json(
            {
                "model": result.model,
                "trajectories": result.names,
                "materials": [metrics.material_name(int(i)) for i in result.material],
                "encodings": result.encodings,
                "points_2d": result.points_2d,
                "explained_variance": ev,
                "quantile": result.quantile,
                "kde_level": result.levels,
                "encoding_variance": result.encoding_variance,
            },
            self.key,
        )

    def panel(self, result, trainer) -> dict:
        return {
            "points_2d": result.points_2d,
            "labels": result.material,
            "quantile": result.quantile,
            "grid_size": self.grid_size,
            "explained_variance": result.pca.explained_variance_ratio_,
        }


class Silhouette(EvaluationCallback):
    """Silhouette score of the encodings vs video length (VDGNS).

    Args:
        lengths: video lengths in frames (20 fps: 0.25 s to 4 s); longer than stored are skipped.
        split: whose videos: ``test`` (the paper's) or ``train`` (metric ``eval/silhouette_train``).
    """

    key = "silhouette"
    video_only = True

    def __init__(
        self,
        lengths: Sequence[int] = VIDEO_LENGTHS,
        every_n_epochs: int | None = None,
        split: str = "test",
    ) -> None:
        super().__init__(every_n_epochs)
        self.lengths = tuple(int(x) for x in lengths)
        self.split, self.suffix = _split_suffix(split)
        self.key = f"{type(self).key}{self.suffix}"

    def compute(self, trainer, pl_module) -> studies.SilhouetteResult:
        return studies.silhouette_vs_length(
            pl_module, trainer.datamodule, self.lengths, split=self.split
        )

    def write(self, sink, result, trainer, pl_module) -> None:
        for frames, score in result.scores.items():
            sink.metrics({f"eval/silhouette{self.suffix}": score}, step=frames)
        sink.figure(plots.plot_silhouette(result.scores, fps=result.fps), self.key)
        frames = list(result.scores)
        sink.json(
            {
                "model": result.model,
                "fps": result.fps,
                "frames": frames,
                "seconds": [f / result.fps for f in frames],
                "silhouette": list(result.scores.values()),
            },
            self.key,
        )

    def panel(self, result, trainer) -> dict:
        return {"by_length": result.scores, "fps": result.fps}


class EncodingProbe(EvaluationCallback):
    """Does P tell the material of videos the model never saw? (VDGNS)

    Encodes the training and the test videos, fits a linear probe (logistic regression on
    standardised P) and a k-NN vote on the training videos' P and scores both on the test
    videos' (:func:`vdgns.evaluation.studies.encoding_probe`); also the silhouettes of both sets.

    Args:
        k: neighbours of the k-NN vote.
        C: inverse L2 strength of the logistic regression.
    """

    key = "encoding"
    video_only = True

    def __init__(self, k: int = 5, C: float = 1.0, every_n_epochs: int | None = None) -> None:
        super().__init__(every_n_epochs)
        if k < 1 or not C > 0:
            raise ValueError(f"EncodingProbe: k={k} must be >= 1 and C={C} positive")
        self.k, self.C = int(k), float(C)

    def compute(self, trainer, pl_module) -> studies.EncodingProbeResult:
        return studies.encoding_probe(
            pl_module, trainer.datamodule, k=self.k, C=self.C, encodings=self.encodings(trainer)
        )

    def write(self, sink, result, trainer, pl_module) -> None:
        p = result.probe
        values = {f"eval/encoding/{name}": p[name] for name in ENCODING_METRICS}
        counts = np.asarray(p["confusion"], dtype=float)
        for i, true in enumerate(p["materials"]):
            n = counts[i].sum()
            for j, pred in enumerate(p["materials"]):
                values[f"eval/encoding/confusion/{true}/{pred}"] = counts[i, j] / n if n else None
        sink.metrics(values)
        head = (
            f"# P of unseen videos: {result.model}\n\n"
            f"A logistic regression on standardised P and a {p['k']}-NN vote, fitted on the "
            f"{p['n_train']} {result.fit_split} videos' P, scored on the {p['n_test']} "
            f"{result.eval_split} videos' P (never seen in training).\n\n"
        )
        sink.text(head + metrics.encoding_probe_to_markdown(p), "encoding.md")
        sink.json(
            {
                "model": result.model,
                "fit_split": result.fit_split,
                "eval_split": result.eval_split,
                **{k: v for k, v in p.items() if k != "predicted"},
                "trajectories": result.names,
                "true": [metrics.material_name(int(i)) for i in result.material],
                "predicted": p["predicted"],
            },
            self.key,
        )


class Linearity(EvaluationCallback):
    """R^2 between predictions at interpolated encodings and interpolated predictions (VDGNS).

    Logs the paper's pooled R^2 (``eval/linearity_r2_min|mean``) and the R^2 of the part of the
    predictions that moves with P (``eval/linearity_r2_centred_min|mean``), which can fail
    where the pooled one cannot; the heat map shows the first above the diagonal, the second
    below it.

    Args:
        n_interp: encodings per pair of material means (10).
        n_states: fixed random test states the predictions are made on.
        endpoints: include the two mean encodings among the n_interp (False: interior points).
        seed: seed of the choice of states.
    """

    key = "linearity"
    video_only = True

    def __init__(
        self,
        n_interp: int = 10,
        n_states: int = 16,
        endpoints: bool = False,
        seed: int = 0,
        every_n_epochs: int | None = None,
    ) -> None:
        super().__init__(every_n_epochs)
        self.n_interp, self.n_states, self.endpoints, self.seed = (
            n_interp,
            n_states,
            endpoints,
            seed,
        )

    def compute(self, trainer, pl_module) -> studies.LinearityResult:
        return studies.linearity(
            pl_module,
            trainer.datamodule,
            n_interp=self.n_interp,
            n_states=self.n_states,
            seed=self.seed,
            endpoints=self.endpoints,
            encodings=self.encodings(trainer),
        )

    def write(self, sink, result, trainer, pl_module) -> None:
        out: dict[str, Any] = {"model": result.model, "materials": result.materials}
        values = {}
        for suffix, centred in (("", False), ("_centred", True)):
            off = result.off_diagonal(centred)
            finite = np.isfinite(off).any()
            out[f"r2{suffix}"] = result.r2_centred if centred else result.r2
            out[f"r2{suffix}_min"] = float(np.nanmin(off)) if finite else float("nan")
            out[f"r2{suffix}_mean"] = float(np.nanmean(off)) if finite else float("nan")
            if finite:
                values[f"eval/linearity_r2{suffix}_min"] = out[f"r2{suffix}_min"]
                values[f"eval/linearity_r2{suffix}_mean"] = out[f"r2{suffix}_mean"]
        sink.metrics(values)
        sink.figure(plots.plot_linearity(**self.panel(result, trainer)), "linearity")
        sink.json(
            {
                **out,
                "n_interp": result.n_interp,
                "endpoints": result.endpoints,
                "n_states": result.n_states,
                "mean_encodings": result.mean_encodings,
            },
            self.key,
        )

    def panel(self, result, trainer) -> dict:
        return {"r2": result.r2, "labels": result.materials, "r2_centred": result.r2_centred}


class FrictionSweep(_StateSampled):
    """One-step MSE per friction angle of the sweep split (water-like 0 deg to sand 45 deg).

    The baseline gets the sand one-hot at every angle. For VDGNS the sweep videos' encodings
    are also drawn in the test videos' PCA plane (``evaluation/friction_latent.png``).

    Args:
        state_stride: every n-th state of the sweep split.
        seed: seed of the state-video pairing.
    """

    key = "friction"

    function = staticmethod(studies.friction_sweep)

    def write(self, sink, result, trainer, pl_module) -> None:
        for i in range(len(result.angles)):
            sink.metrics(
                {"eval/friction_mse": result.mean[i], "eval/friction_mse_std": result.std[i]},
                step=i,
            )
        sink.figure(plots.plot_friction_sweep(**self.panel(result, trainer)), "friction")
        out: dict[str, Any] = {
            "model": result.model,
            "angles": result.angles,
            "mean": result.mean,
            "std": result.std,
            "ci_low": result.ci_low,
            "ci_high": result.ci_high,
            "ci95": result.ci95,
            "count": result.count,
        }
        if result.encodings is not None:
            out.update(
                video_angles=result.video_angle,
                encodings=result.encodings,
                points_2d=result.points_2d,
            )
            fig = plots.plot_latent_kde(
                result.reference_points,
                result.reference_material,
                extra_points=result.points_2d,
                extra_labels=result.video_angle,
            )
            sink.figure(fig, "friction_latent")
        if result.pc1 is not None:
            c = result.pc1
            sink.metrics(
                {
                    "eval/friction_pc1_spearman": c["rho"],
                    "eval/friction_pc1_spearman_p": c["p"],
                    "eval/friction_pc1_spearman_own": c["rho_own"],
                }
            )
            fig = plots.plot_friction_pc1(
                result.video_angle, c["pc1"], c["rho"], c["reference_pc1"], c["reference_pc1_std"]
            )
            sink.figure(fig, "friction_pc1")
            out["pc1"] = c
        sink.json(out, self.key)

    def panel(self, result, trainer) -> dict:
        """The sweep curve, with the water and sand test MSE of :class:`OneStepMSE` if fresh."""
        kwargs: dict[str, Any] = {"angles": result.angles, "mean": result.mean, "std": result.std}
        if result.ci_low is not None and np.isfinite(result.ci_low).all():
            kwargs["interval"] = (result.ci_low, result.ci_high)
        one = _sibling(trainer, OneStepMSE)
        if one is not None and one.fresh and one.result is not None:
            table = one.result.table()
            kwargs["references"] = {m: table[m]["mean"] for m in ("water", "sand") if m in table}
        return kwargs


class Figure1(EvaluationCallback):
    """Figure 1: the six panels from the other evaluation callbacks of the trainer.

    At the end of testing every other evaluation callback is evaluated first (whatever their
    order); after a validation only those due then. Panels that do not apply (the baseline's
    latent studies) or are not configured are left blank. Logs ``evaluation/figure1.png``.
    """

    key = "figure1"

    def _others(self, trainer: Trainer) -> list[EvaluationCallback]:
        return [
            cb
            for cb in trainer.callbacks
            if isinstance(cb, EvaluationCallback) and not isinstance(cb, Figure1)
        ]

    def on_validation_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        super().on_validation_start(trainer, pl_module)
        self._testing = False

    def on_test_start(self, trainer: Trainer, pl_module: LightningModule) -> None:
        super().on_test_start(trainer, pl_module)
        self._testing = True

    def compute(self, trainer, pl_module) -> dict[str, dict]:
        others = self._others(trainer)
        for cb in others:  # all first: a panel may use another result (friction: Table 1)
            if getattr(self, "_testing", False) or cb.due(trainer):
                cb.evaluate(trainer, pl_module)
        panels: dict[str, dict] = {}
        for cb in others:
            if cb.fresh and cb.result is not None and cb.key in plots.FIGURE1_PANELS:
                panel = cb.panel(cb.result, trainer)
                if panel is not None:
                    panels[cb.key] = panel
        return panels

    def write(self, sink, result, trainer, pl_module) -> None:
        fig = plots.plot_figure1(result)
        fig.suptitle(f"{pl_module.model_name}: Figure 1 (step {sink.step})")
        sink.figure(fig, "figure1")


def default_callbacks(
    preset: str = "paper", config: str | Path | None = None
) -> list[EvaluationCallback]:
    """The evaluation callbacks of a preset, as configured in ``conf/fit/`` (``vdgns.fit``'s).

    Reads ``trainer.callbacks`` of ``default.yaml``, then of ``<preset>.yaml`` and of the YAML
    file ``config`` when they have one (a later list replaces the earlier one, as in
    jsonargparse), and instantiates the entries of this module: the YAML files are the one
    place the sizes are set.
    """
    from vdgns.config import fit_files, layered, section

    entries = section(layered(fit_files(None, preset, [config])), "trainer").get("callbacks") or []
    out = []
    for entry in entries:
        module, _, cls = entry["class_path"].rpartition(".")
        if module == __name__:
            out.append(
                getattr(importlib.import_module(module), cls)(**(entry.get("init_args") or {}))
            )
    return out
