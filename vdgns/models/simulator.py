"""LightningModules: :class:`VDGNS` (VideoEncoder + GNS, trained end to end) and :class:`Baseline`
(the same GNS fed the one-hot material class). Both share one step implementation
(:class:`Simulator`); they differ only in where the physical encoding P comes from.
"""

from __future__ import annotations

import inspect
from dataclasses import asdict, dataclass, field

import lightning as L
import torch
import torch.nn.functional as F
from torch import Tensor, nn
from torchmetrics import MeanMetric

from vdgns.data.features import Graph, Stats, mirror_graph, node_feature_size
from vdgns.data.schema import MATERIALS, REST_SPEED
from vdgns.models import GNS, VideoEncoder

LOSSES = ("normalized", "raw")
#: Variance floor of ``VDGNS(encoding_norm=True)``: P is standardised down to a spread of 1e-4
#: (BatchNorm's default 1e-5 would leave a P of spread 1e-3 at a third of unit variance).
ENCODING_NORM_EPS = 1e-8
#: Per-step decay of ``VDGNS(material_centre=...)``'s running mean P of each material: a centre
#: follows the last ~100 training steps (~200 videos of each material at batch 8).
CENTRE_DECAY = 0.99


@dataclass
class GNSConfig:
    """GNS sizes (paper Table 2 by default).

    Args:
        latent_size: node and edge latent size (48).
        hidden_size: width of the hidden layers of every MLP (48).
        hidden_layers: hidden layers per MLP (1).
        message_passing_steps: M, processor blocks with unshared weights (3).
        activation: tanh (paper), relu, silu or gelu.
        layer_norm: LayerNorm after encoder/processor MLPs (DeepMind) - off in the paper.
        residual: "processor" (one residual around the processor, the authors'), "block"
            (per block, DeepMind) or "none".
    """

    latent_size: int = 48
    hidden_size: int = 48
    hidden_layers: int = 1
    message_passing_steps: int = 3
    activation: str = "tanh"
    layer_norm: bool = False
    residual: str = "processor"


@dataclass
class VideoEncoderConfig:
    """Video encoder sizes and inputs: the defaults are what ``vdgns.fit`` trains (motion maps,
    docs/results.md); :data:`TABLE2` is the paper's Table 2 encoder.

    Args:
        frame_layers: per-frame MLP widths (256, 192, 192), tanh.
        lstm_input: linear projection of each frame code before the LSTM (32).
        lstm_hidden: LSTM hidden size (32).
        pixel_offset: the frames enter as ``pixels / 255 - pixel_offset``: 0.5 centres them,
            which keeps Adam from moving all weights of a 12288-input layer together and the
            encoder from collapsing to one P; 0 is the authors' [0, 1].
        inputs: ``motion`` (binary maps of where the frame changed: appearance drops out),
            ``frames`` (Table 2), ``differences`` (frame differences) or ``both``.
        motion_threshold: pixel change in [0, 1] that counts as motion.
        pool: average ``pool x pool`` pixel blocks before the frame encoder (4: 16x16 maps;
            1: Table 2's 64x64x3 = 12288 inputs).
        conv_channels: 3x3 stride-2 convolutions before the frame MLP (empty: Table 2).
    """

    frame_layers: list[int] = field(default_factory=lambda: [256, 192, 192])
    lstm_input: int = 32
    lstm_hidden: int = 32
    pixel_offset: float = 0.5
    inputs: str = "motion"
    pool: int = 4
    conv_channels: list[int] = field(default_factory=list)
    motion_threshold: float = 0.02


#: The paper's Table 2 encoder: the MLP on the raw 64x64x3 frames in [0, 1]. Also what a
#: checkpoint made before an option existed had for it (:func:`vdgns.tracking.load_model`).
TABLE2 = VideoEncoderConfig(pixel_offset=0.0, inputs="frames", pool=1)


def material_weights(scale: Tensor, count: Tensor, balance: float) -> Tensor:
    """Loss weight per material, ``scale^-balance`` normalised to average 1 over ``count``
    states; a material without training states gets weight 1 (it never enters the loss)."""
    scale, count = (
        torch.as_tensor(scale, dtype=torch.float64),
        torch.as_tensor(count, dtype=torch.float64),
    )
    present = (count > 0) & (scale > 0)
    w = torch.ones_like(scale)
    w[present] = scale[present].pow(-balance)
    w[present] /= (w[present] * count[present]).sum() / count[present].sum()
    return w.float()


class Simulator(L.LightningModule):
    """What VDGNS and the baseline share: the GNS, the loss, the metrics, the optimiser.

    Args:
        gns: GNS sizes.
        encoding_dim: size of the physical encoding P (4 = number of materials, as the one-hot).
        history: C past velocities in the node features (must match data.history).
        loss: "normalized" - MSE of z-scored accelerations (DeepMind); "raw" - MSE of the raw
            accelerations (the authors'). Metrics are always in raw units.
        lr: Adam learning rate (1e-4).
        lr_decay: multiplied into the learning rate every epoch (0.95).
        material_balance: b in the weight ``w_m = s_m^-b`` of every particle's squared error,
            where ``s_m`` is the mean squared (z-scored) target acceleration of material m over
            the training states and the weights average 1 over them. 0: the paper's pooled MSE,
            which after the first second is mostly elastic's (sand and snow are nearly at
            rest); 1: each material's error relative to its own scale counts the same. The
            weights are computed from the training set at the first fit and saved with the model.
        phase_balance: with ``material_balance``, one weight per material and phase: the
            training states whose window reaches before ``data.first_frame`` (the first second:
            the fall and the impacts, in training with ``data.train_first_frame 0``) and those
            after it. Without it a material's weight is set by its impacts, and its states at
            rest (sand, snow) count for little: their error, the bias that makes a pile drift,
            is left unfitted.
        rest_weight: per material, a factor on the loss weight of its training states at rest
            (no particle of the input window faster than :data:`~vdgns.data.schema.REST_SPEED`),
            e.g. ``{snow: 20}``; materials not named keep the factor 1. A still pile's target
            is two orders of magnitude smaller than a moving state's, so where a material's
            states after the first second are mostly moving (snow), its still piles count for
            almost nothing in the loss, and their small acceleration error, which a rollout
            integrates into a drift, is left unfitted. None: no factor (the recipe).
        mirror_average: outside training (validation, test, every rollout, ``simulate``),
            predict the mean of the GNS's answer for the state and, mirrored back, for its
            mirror image (x -> x_lo + x_hi - x: the box and gravity are mirror-symmetric, so
            the solver's answer is the mirror of its answer). The prediction is then exactly
            mirror-symmetric, and where the GNS errs differently on a state and its mirror image
            the two errors partly cancel. Two GNS passes per prediction; training is as
            without (one pass), so a trained run may be evaluated either way. False: the
            paper's single pass.
    """

    model_name = "simulator"
    #: Whether P is inferred from a video (``encode_video``) rather than given by the class.
    takes_video = False
    #: In a validation or test loop, encode each video once and hand its P to every state paired
    #: with it (the weights do not change within the loop); False encodes it for every state.
    reuse_encodings = True
    _round_encodings: dict | None = None

    def __init__(
        self,
        gns: GNSConfig = GNSConfig(),  # noqa: B008
        encoding_dim: int = 4,
        history: int = 3,
        loss: str = "normalized",
        lr: float = 1e-4,
        lr_decay: float = 0.95,
        material_balance: float = 0.0,
        phase_balance: bool = False,
        rest_weight: dict[str, float] | None = None,
        mirror_average: bool = False,
    ) -> None:
        super().__init__()
        factors = torch.ones(len(MATERIALS))
        for name, factor in (rest_weight or {}).items():
            if name not in MATERIALS:
                raise ValueError(
                    f"model.rest_weight: unknown material {name!r}; choose among {MATERIALS}"
                )
            if not factor > 0:
                raise ValueError(
                    f"model.rest_weight.{name}={factor}: choose a factor > 0 (1: as moving states)"
                )
            factors[MATERIALS.index(name)] = float(factor)
        # not persistent: the factors are hyper-parameters, so checkpoints keep their keys
        self.register_buffer("rest_factor", factors, persistent=False)
        if phase_balance and not material_balance:
            raise ValueError(
                "model.phase_balance=true weights the materials' phases: set model.material_balance "
                "too (1: every material's and phase's relative error the same)"
            )
        if loss not in LOSSES:
            raise ValueError(f"model.loss={loss!r}: choose one of {LOSSES}")
        if not 0.0 <= material_balance <= 2.0:
            raise ValueError(
                f"model.material_balance={material_balance}: choose a value in [0, 2] "
                f"(0: the paper's pooled loss, 1: every material's relative error the same)"
            )
        gns = gns if isinstance(gns, GNSConfig) else GNSConfig(**gns)
        self.save_hyperparameters(logger=False)
        self.gns = GNS(node_in=node_feature_size(history) + encoding_dim, edge_in=3, **asdict(gns))
        # normalisation statistics travel with the weights, so a checkpoint or an MLflow model
        # simulates without its data set; filled from the data module at the first fit/test
        for name, shape in (("vel", 2), ("acc", 2), ("edge", 3), ("wall", 4)):
            self.register_buffer(f"{name}_mean", torch.zeros(shape))
            self.register_buffer(f"{name}_std", torch.ones(shape))
        self.register_buffer("bounds", torch.tensor([[0.0, 1.0], [0.0, 1.0]]))
        self.register_buffer("radius", torch.tensor(0.12))
        self.register_buffer("stats_ready", torch.tensor(False))
        if material_balance:  # only then, so checkpoints of the pooled loss keep their keys
            self.register_buffer("material_weight", torch.ones(len(MATERIALS)))
        if phase_balance:  # the weights of the first second's states, and its end: the first
            # state frame the paper trains on (data.first_frame + history)
            self.register_buffer("first_second_weight", torch.ones(len(MATERIALS)))
            self.register_buffer("phase_frame", torch.tensor(0))
        self.val_mse = nn.ModuleDict({m: MeanMetric() for m in MATERIALS})
        self.test_mse = nn.ModuleDict({m: MeanMetric() for m in MATERIALS})

    # ------------------------------------------------------------------ statistics
    def set_stats(self, stats: Stats) -> None:
        for name in ("vel", "acc", "edge", "wall"):
            getattr(self, f"{name}_mean").copy_(getattr(stats, f"{name}_mean"))
            getattr(self, f"{name}_std").copy_(getattr(stats, f"{name}_std"))
        self.bounds.copy_(stats.bounds)
        self.radius.fill_(stats.radius)
        self.stats_ready.fill_(True)

    @property
    def stats(self) -> Stats:
        return Stats(
            **{
                f"{n}_{s}": getattr(self, f"{n}_{s}")
                for n in ("vel", "acc", "edge", "wall")
                for s in ("mean", "std")
            },
            bounds=self.bounds,
            radius=float(self.radius),
        )

    def setup(self, stage: str) -> None:
        dm = getattr(self.trainer, "datamodule", None) if self._trainer is not None else None
        if dm is not None and not bool(self.stats_ready):
            if self.option("phase_balance"):
                first = dm.hparams.first_frame + dm.hparams.history
                scale, count = dm.material_target_scale(split_frame=first)
                w = material_weights(scale.flatten(), count.flatten(), self.material_balance)
                self.material_weight.copy_(w[: len(MATERIALS)])
                self.first_second_weight.copy_(w[len(MATERIALS) :])
                self.phase_frame.fill_(first)
            elif self.material_balance:
                scale, count = dm.material_target_scale()
                self.material_weight.copy_(material_weights(scale, count, self.material_balance))
            self.set_stats(dm.stats)
        if dm is not None and dm.hparams.history != self.hparams.history:
            raise ValueError(
                f"model.history={self.hparams.history} but data.history={dm.hparams.history}: set both to the same C"
            )

    def option(self, name: str):
        """The option ``name`` this model was made with; for a model pickled before the option
        existed, the value it had then (:data:`OPTIONS_BEFORE`)."""
        return self.hparams.get(name, OPTIONS_BEFORE[name])

    @property
    def material_balance(self) -> float:
        return float(self.option("material_balance"))

    # ------------------------------------------------------------------ the model
    def physical_encoding(self, batch) -> Tensor:
        """(S, P) physical encoding of every state of the batch."""
        raise NotImplementedError

    def predict_normalized(self, graph: Graph, encoding: Tensor) -> Tensor:
        """(N, 2) z-scored accelerations; ``encoding`` (S, P) is appended to every node of its
        state. With ``mirror_average`` outside training: the mean over the state and its mirror."""
        pred = self._gns_pass(graph, encoding)
        if self.training or not self.option("mirror_average"):
            return pred
        mirrored = self._gns_pass(mirror_graph(graph, self.stats), encoding)
        m, s = self.acc_mean[0], self.acc_std[0]
        back = torch.stack([-mirrored[:, 0] - 2 * m / s, mirrored[:, 1]], dim=1)  # (-a - m) / s
        return 0.5 * (pred + back)

    def _gns_pass(self, graph: Graph, encoding: Tensor) -> Tensor:
        x = torch.cat([graph.x, encoding[graph.batch]], dim=1)
        return self.gns(x, graph.edge_index, graph.edge_attr)

    def predict_acceleration(self, graph: Graph, encoding: Tensor) -> Tensor:
        """(N, 2) raw accelerations (box units per frame^2)."""
        return self.stats.denormalise_acc(self.predict_normalized(graph, encoding))

    def model_step(self, batch) -> tuple[Tensor, Tensor]:
        """Loss and per-state one-step MSE (raw units) of a batch."""
        encoding = self.physical_encoding(batch)
        stats = self.stats
        pred = self.predict_normalized(batch.graph, self.gns_encoding(encoding))
        target = batch.graph.target
        if self.hparams.loss == "normalized":
            sq = (pred - stats.normalise_acc(target)).pow(2)
        else:
            sq = (stats.denormalise_acc(pred) - target).pow(2)
        if self.material_balance or self.option("rest_weight"):
            sq = sq * self.state_weight(batch)[batch.graph.batch].unsqueeze(1)
        loss = sq.mean() + self.auxiliary_loss(batch, encoding)
        err = (stats.denormalise_acc(pred.detach()) - target).pow(2).mean(1)  # (N,)
        per_state = torch.zeros(batch.num_states, device=err.device).index_add_(
            0, batch.graph.batch, err
        )
        counts = torch.bincount(batch.graph.batch, minlength=batch.num_states).clamp(min=1)
        return loss, per_state / counts

    def gns_encoding(self, encoding: Tensor) -> Tensor:
        """The P the GNS reads in ``model_step``: ``encoding`` itself here."""
        return encoding

    def state_weight(self, batch) -> Tensor:
        """(S,) loss weight of every state of the batch (``material_balance``, ``rest_weight``)."""
        if not self.material_balance:
            w = torch.ones(batch.num_states, device=batch.material.device)
        else:
            w = self.material_weight[batch.material]
        if self.option("phase_balance"):
            early = batch.frame.to(w.device) < self.phase_frame
            w = torch.where(early, self.first_second_weight[batch.material], w)
        if self.option("rest_weight"):
            still = batch.speed.to(w.device) < REST_SPEED
            w = torch.where(still, w * self.rest_factor[batch.material], w)
        return w

    def auxiliary_loss(self, batch, encoding: Tensor) -> Tensor | float:
        """A term added to the GNS loss (none here)."""
        return 0.0

    def training_step(self, batch, batch_idx: int) -> Tensor:
        loss, _ = self.model_step(batch)
        self.log("train/loss", loss, prog_bar=True, batch_size=batch.num_states)
        return loss

    def _eval_step(self, batch, prefix: str, metrics: nn.ModuleDict) -> Tensor:
        loss, mse = self.model_step(batch)
        self.log(
            f"{prefix}/loss",
            loss,
            prog_bar=prefix == "val",
            batch_size=batch.num_states,
            sync_dist=True,
        )
        self.log(f"{prefix}/one_step_mse", mse.mean(), batch_size=batch.num_states, sync_dist=True)
        for i, m in enumerate(MATERIALS):
            sel = batch.material == i
            if sel.any():
                metrics[m].update(mse[sel])
        return loss

    def _log_materials(self, prefix: str, metrics: nn.ModuleDict) -> None:
        for m, metric in metrics.items():
            if metric.update_called:
                self.log(f"{prefix}/one_step_mse/{m}", metric.compute())
            metric.reset()

    def validation_step(self, batch, batch_idx: int) -> Tensor:
        return self._eval_step(batch, "val", self.val_mse)

    def on_validation_epoch_start(self) -> None:
        self._round_encodings = {} if self.reuse_encodings else None

    def on_validation_epoch_end(self) -> None:
        self._round_encodings = None
        self._log_materials("val", self.val_mse)

    def test_step(self, batch, batch_idx: int) -> Tensor:
        return self._eval_step(batch, "test", self.test_mse)

    def on_test_epoch_start(self) -> None:
        self._round_encodings = {} if self.reuse_encodings else None

    def on_test_epoch_end(self) -> None:
        self._round_encodings = None
        self._log_materials("test", self.test_mse)

    def param_groups(self) -> list[dict]:
        """Adam's parameter groups: all parameters at ``lr``."""
        return [{"params": list(self.parameters())}]

    def configure_optimizers(self):
        groups = self.param_groups()
        # fused: one kernel for all parameters (fewer passes over VDGNS's 3.3 M parameters)
        fused = all(p.device.type in ("cpu", "cuda") for g in groups for p in g["params"])
        opt = torch.optim.Adam(groups, lr=self.hparams.lr, fused=fused)
        sched = torch.optim.lr_scheduler.ExponentialLR(opt, gamma=self.hparams.lr_decay)
        return {"optimizer": opt, "lr_scheduler": {"scheduler": sched, "interval": "epoch"}}


def within_share(encoding: Tensor, material: Tensor) -> Tensor:
    """Share of the variance of the rows of ``encoding (B, P)`` within the groups ``material
    (B,)``: sum_i |p_i - mean of i's group|^2 / sum_i |p_i - mean|^2; 0 when there is no
    variance at all. A group of one row is its own mean."""
    groups, inverse = torch.unique(material, return_inverse=True)
    sums = encoding.new_zeros(len(groups), encoding.shape[1]).index_add_(0, inverse, encoding)
    counts = torch.bincount(inverse, minlength=len(groups)).to(encoding.dtype)
    within = (encoding - (sums / counts[:, None])[inverse]).pow(2).sum()
    total = (encoding - encoding.mean(0)).pow(2).sum()
    return within / total.clamp(min=torch.finfo(encoding.dtype).tiny)


def centre_distance(
    encoding: Tensor, material: Tensor, centres: Tensor, seen: Tensor, weight: Tensor
) -> Tensor:
    """Mean over the rows of ``encoding (B, P)`` of ``|weight (p - c)|^2``, ``c`` the row's
    material's centre (``centres (M, P)``, held fixed), ``weight (H, P)`` held fixed: the squared
    distance from the centre as the layer ``weight`` reads P. Rows whose material has no centre
    yet (``seen (M,)`` false) count 0."""
    known = seen[material]
    if not known.any():
        return encoding.new_zeros(())
    gap = encoding[known] - centres[material[known]]
    return (gap @ weight.detach().T).pow(2).sum(1).sum() / len(encoding)


@torch.no_grad()
def update_centres(
    centres: Tensor, seen: Tensor, encoding: Tensor, material: Tensor, decay: float
) -> None:
    """Move each material's centre toward the mean of its rows of ``encoding`` (an exponential
    moving average with ``decay`` per call; a material's first rows set its centre)."""
    m = len(centres)
    sums = encoding.new_zeros(m, encoding.shape[1]).index_add_(0, material, encoding)
    counts = torch.bincount(material, minlength=m)
    present = counts > 0
    means = sums[present] / counts[present, None].to(encoding.dtype)
    old = centres[present]
    first = ~seen[present]
    centres[present] = torch.where(first[:, None], means, decay * old + (1 - decay) * means)
    seen |= present


class VDGNS(Simulator):
    """Video-Driven GNS: P = VideoEncoder(video of another trajectory of the same material).

    Args:
        video_encoder: video encoder sizes (paper Table 2 by default).
        encoder_lr: Adam learning rate of the video encoder, decayed by ``lr_decay`` like the
            rest; 1e-3 (10x the GNS's), the rate at which the encoder learns the material when
            trained on the labels (``vdgns.probe``); ``None``: ``lr`` for all, as the paper.
        encoding_norm: standardise every dimension of P over the batch's videos before the GNS
            sees it (a ``BatchNorm1d`` without scale and shift; running statistics in
            evaluation), so that P cannot shrink to a constant the GNS ignores. ``False``: the
            paper's P, the encoder's tanh output as it is.
        phase_balance, rest_weight, mirror_average: see :class:`Simulator`.
        material_supervision: weight of a cross-entropy that asks a linear classifier to tell
            the paired video's material from P, added to the training loss. It uses no label
            the paper's training does not: the class-matched pairing already draws each video
            by the state's material. 1.0: P learns to read the material of videos it never saw
            (docs/results.md); 0: the paper, P learned through the GNS loss alone, which asks P
            for little of the material.
        material_compactness: weight of the within-material share of P's variance over the
            batch's videos (the sum of squared distances of each P to its material's mean in
            the batch, over the same sum to the batch's mean; 0 when every material's videos
            give one P), added to the training loss: asks the videos of one material for one
            P. Scale-free, so P cannot meet it by shrinking. 0: no such term.
        material_centre: weight of a centre loss in the GNS's units: each training video's
            squared distance from a running mean P of its material (over the last ~100 steps,
            :data:`CENTRE_DECAY`), as the GNS's first layer reads P (``|W_P (p - c)|^2``, W_P
            the node encoder's weights on P, held fixed in this term: it moves P, not the GNS).
            Unlike ``material_compactness``, every video counts, however many videos of its
            material the batch holds, and the spread is measured in the units the GNS answers,
            so it cannot be met by moving the materials apart. 0: no such term.
        encoding_noise: standard deviation of Gaussian noise added to every component of P
            where the GNS reads it in training (P's range is the encoder's tanh, [-1, 1]); the
            material terms and every evaluation read P without it. The GNS then learns an
            answer that holds within about that distance of a training video's P, meant for
            the P of videos it never saw, which fall off the training videos'; the encoder
            cannot outgrow the noise, P being bounded. 0: none, the paper.
        encoder_steps: train the video encoder for this many optimiser steps, then hold it:
            from that step on P is computed without gradients, the material terms are left
            out (nothing they could move is trained), and the GNS alone trains on. The P of
            unseen videos then stops drifting while the GNS goes on learning. A training
            schedule, not a model: a ``--fork`` may set it. ``None``: trained throughout.
        encoder_hold: which weights the encoder is held at (``encoder_steps``): ``"average"``,
            the exponential moving average of its weights (``--ema_decay``) at the hold step,
            copied into the encoder there, so the encoder is held at the weights that validation
            and evaluation saw up to that step (and the average stays at them); ``"trained"``,
            the weights training had reached at that step (the option's first form). Without
            ``--ema_decay`` the two are the same. A schedule option like ``encoder_steps``.
    """

    model_name = "vdgns"
    takes_video = True

    def __init__(
        self,
        gns: GNSConfig = GNSConfig(),  # noqa: B008
        video_encoder: VideoEncoderConfig = VideoEncoderConfig(),  # noqa: B008
        encoding_dim: int = 4,
        history: int = 3,
        loss: str = "normalized",
        lr: float = 1e-4,
        lr_decay: float = 0.95,
        encoder_lr: float | None = 1e-3,
        material_balance: float = 0.0,
        encoding_norm: bool = False,
        phase_balance: bool = False,
        material_supervision: float = 1.0,
        material_compactness: float = 0.0,
        material_centre: float = 0.0,
        encoding_noise: float = 0.0,
        encoder_steps: int | None = None,
        encoder_hold: str = "average",
        rest_weight: dict[str, float] | None = None,
        mirror_average: bool = False,
    ) -> None:
        super().__init__(
            gns,
            encoding_dim,
            history,
            loss,
            lr,
            lr_decay,
            material_balance,
            phase_balance,
            rest_weight,
            mirror_average,
        )
        if encoding_noise < 0:
            raise ValueError(
                f"model.encoding_noise={encoding_noise}: choose a standard deviation >= 0 "
                f"(0: the GNS reads P as it is)"
            )
        if material_supervision < 0:
            raise ValueError(
                f"model.material_supervision={material_supervision}: choose a weight >= 0 "
                f"(0: the paper, P learned through the GNS loss alone)"
            )
        if material_compactness < 0:
            raise ValueError(
                f"model.material_compactness={material_compactness}: choose a weight >= 0 "
                f"(0: no within-material term)"
            )
        if material_centre < 0:
            raise ValueError(
                f"model.material_centre={material_centre}: choose a weight >= 0 (0: no centre loss)"
            )
        if encoder_steps is not None and encoder_steps < 0:
            raise ValueError(
                f"model.encoder_steps={encoder_steps}: choose a number of steps >= 0 "
                f"(null: the encoder trains throughout)"
            )
        if encoder_hold not in ENCODER_HOLDS:
            raise ValueError(
                f"model.encoder_hold={encoder_hold!r}: choose one of {', '.join(ENCODER_HOLDS)}"
            )
        ve = (
            video_encoder
            if isinstance(video_encoder, VideoEncoderConfig)
            else VideoEncoderConfig(**video_encoder)
        )
        self.save_hyperparameters(logger=False)
        self.video_encoder = VideoEncoder(encoding_dim=encoding_dim, **asdict(ve))
        if encoding_norm:  # only then, so checkpoints without it keep their keys
            self.encoding_norm = nn.BatchNorm1d(encoding_dim, eps=ENCODING_NORM_EPS, affine=False)
        if material_supervision:  # only then, so checkpoints without it keep their keys
            self.material_head = nn.Linear(encoding_dim, len(MATERIALS))
        if material_centre:  # only then, so checkpoints without it keep their keys
            self.register_buffer("material_centres", torch.zeros(len(MATERIALS), encoding_dim))
            self.register_buffer("material_centre_seen", torch.zeros(len(MATERIALS), dtype=bool))

    def param_groups(self) -> list[dict]:
        """One group at ``lr``, or with ``encoder_lr`` the video encoder in a group of its own
        (logged as ``lr-Adam/gns`` and ``lr-Adam/video_encoder``)."""
        if self.hparams.encoder_lr is None:
            return super().param_groups()
        encoder = list(self.video_encoder.parameters())
        ids = {id(p) for p in encoder}
        rest = [p for p in self.parameters() if id(p) not in ids]
        return [
            {"params": rest, "name": "gns"},
            {"params": encoder, "lr": self.hparams.encoder_lr, "name": "video_encoder"},
        ]

    def encode_video(self, video: Tensor, lengths: Tensor | None = None) -> Tensor:
        """(B, P) physical encodings of (B, F, 64, 64, 3) uint8 videos."""
        p = self.video_encoder(video, lengths=lengths)
        if self.option("encoding_norm"):
            norm = self.encoding_norm
            if self.training and p.shape[0] > 1 and not self.encoder_held:
                return norm(p)
            # evaluation, or a lone video (an epoch's last batch): the running statistics
            return F.batch_norm(
                p, norm.running_mean, norm.running_var, training=False, eps=norm.eps
            )
        return p

    def gns_encoding(self, encoding: Tensor) -> Tensor:
        """P with ``encoding_noise`` in training, as it is otherwise."""
        sigma = self.option("encoding_noise")
        if not (self.training and sigma):
            return encoding
        return encoding + sigma * torch.randn_like(encoding)

    @property
    def encoder_held(self) -> bool:
        """In training, whether ``encoder_steps`` steps have been taken."""
        steps = self.option("encoder_steps")
        return self.training and steps is not None and self.global_step >= steps

    def parts_held_at_average(self) -> tuple[str, ...]:
        """The parts the moving average (``WeightEMA``) holds at their average in this training
        step: the video encoder and material head from the step the encoder is held with
        ``encoder_hold: average`` on; none before, or with ``encoder_hold: trained``."""
        if not self.encoder_held or self.option("encoder_hold") != "average":
            return ()
        return tuple(n for n in ("video_encoder", "material_head") if hasattr(self, n))

    def physical_encoding(self, batch) -> Tensor:
        if self.encoder_held:
            with torch.no_grad():
                return self.encode_video(batch.video)
        held = self._round_encodings
        if held is None or self.training or torch.is_grad_enabled():
            return self.encode_video(batch.video)
        # a validation or test loop: the weights are fixed, so each video is encoded once
        keys = batch.video_trajectory.tolist()
        first = {k: i for i, k in reversed(list(enumerate(keys))) if k not in held}
        if first:
            rows = list(first.values())
            held.update(zip(first, self.encode_video(batch.video[rows]).unbind(0)))
        return torch.stack([held[k] for k in keys])

    def auxiliary_loss(self, batch, encoding: Tensor) -> Tensor | float:
        """In training, ``material_supervision`` x the cross-entropy of a linear classifier of the
        paired video's material from P (logged as ``train/material_ce``) and
        ``material_compactness`` x P's within-material share of variance over the batch
        (``train/material_within_share``) and ``material_centre`` x the centre loss
        (``train/material_centre_distance``), whose running centres then move toward the batch;
        ``val/loss`` and the checkpoint choice stay the GNS loss alone; none once the encoder is
        held (``encoder_steps``)."""
        if not self.training or self.encoder_held:
            return 0.0
        loss = 0.0
        weight = self.option("material_supervision")
        if weight:
            ce = F.cross_entropy(self.material_head(encoding), batch.video_material)
            self._log_train("train/material_ce", ce, batch)
            loss = loss + weight * ce
        weight = self.option("material_compactness")
        if weight:
            share = within_share(encoding, batch.video_material)
            self._log_train("train/material_within_share", share, batch)
            loss = loss + weight * share
        weight = self.option("material_centre")
        if weight:
            centres, seen = self.material_centres, self.material_centre_seen
            reads_p = self.gns.node_encoder.linears[0].weight[:, -encoding.shape[1] :]
            distance = centre_distance(encoding, batch.video_material, centres, seen, reads_p)
            self._log_train("train/material_centre_distance", distance, batch)
            loss = loss + weight * distance
            update_centres(centres, seen, encoding.detach(), batch.video_material, CENTRE_DECAY)
        return loss

    def _log_train(self, name: str, value: Tensor, batch) -> None:
        if self._trainer is not None:
            self.log(name, value, batch_size=batch.num_states)


class Baseline(Simulator):
    """The paper's baseline: the same GNS with P = one-hot material class (4 values).

    Args (besides :class:`Simulator`'s):
        material_codes: a fixed P for some materials in place of their one-hot row, e.g.
            ``{sand: [-0.93, 0.02, 0.10, -0.92]}`` (4 values each; the others keep theirs). A
            control for VDGNS: a GNS given, for every state of a material, one code where a
            VDGNS run put that material's P, with none of the videos' spread around it.
    """

    model_name = "baseline"
    takes_video = False

    def __init__(
        self,
        gns: GNSConfig = GNSConfig(),  # noqa: B008
        history: int = 3,
        loss: str = "normalized",
        lr: float = 1e-4,
        lr_decay: float = 0.95,
        material_balance: float = 0.0,
        phase_balance: bool = False,
        material_codes: dict[str, list[float]] | None = None,
        rest_weight: dict[str, float] | None = None,
        mirror_average: bool = False,
    ) -> None:
        super().__init__(
            gns,
            len(MATERIALS),
            history,
            loss,
            lr,
            lr_decay,
            material_balance,
            phase_balance,
            rest_weight,
            mirror_average,
        )
        self.save_hyperparameters(logger=False)
        codes = torch.eye(len(MATERIALS))
        for name, code in (material_codes or {}).items():
            if name not in MATERIALS:
                raise ValueError(
                    f"model.material_codes: unknown material {name!r}; choose among {MATERIALS}"
                )
            if len(code) != len(MATERIALS):
                raise ValueError(
                    f"model.material_codes.{name}: {len(code)} values; give {len(MATERIALS)}, "
                    f"the size of the one-hot it replaces"
                )
            codes[MATERIALS.index(name)] = torch.tensor(code, dtype=torch.float32)
        # not persistent: the codes are hyper-parameters, so checkpoints keep their keys
        self.register_buffer("codes", codes, persistent=False)

    def material_code(self, material: Tensor) -> Tensor:
        """P of each material index: its one-hot row, or its ``material_codes`` entry."""
        codes = self._buffers.get("codes")  # None in a baseline pickled before material_codes
        if codes is None:
            return F.one_hot(material, len(MATERIALS)).to(self.dtype)
        return codes.to(self.dtype)[material]

    def physical_encoding(self, batch) -> Tensor:
        return self.material_code(batch.material)


MODELS: dict[str, type[Simulator]] = {"vdgns": VDGNS, "baseline": Baseline}

#: The value each option added since the first checkpoints had before it existed: a checkpoint
#: whose hyper-parameters lack one was trained so (whatever today's default is).
OPTIONS_BEFORE = {
    "material_balance": 0.0,
    "phase_balance": False,
    "encoder_lr": None,
    "encoding_norm": False,
    "material_supervision": 0.0,
    "material_compactness": 0.0,
    "material_centre": 0.0,
    "encoding_noise": 0.0,
    "material_codes": None,
    "encoder_steps": None,
    "encoder_hold": "trained",
    "rest_weight": None,
    "mirror_average": False,
}

#: Options that schedule training or evaluation without changing what is trained: a ``--fork``
#: may give them other values than its source run's.
SCHEDULE_OPTIONS = frozenset({"encoder_steps", "encoder_hold", "mirror_average"})

#: ``model.encoder_hold``'s choices.
ENCODER_HOLDS = ("average", "trained")


def checkpoint_hparams(kind: str, hparams: dict) -> dict:
    """The options a ``kind`` checkpoint was trained with, from its saved ``hparams``: those it
    lacks take :data:`OPTIONS_BEFORE`'s values, its video encoder's missing ones Table 2's."""
    accepted = inspect.signature(MODELS[kind].__init__).parameters
    out = {k: v for k, v in OPTIONS_BEFORE.items() if k in accepted and k not in hparams}
    out.update(hparams)
    if isinstance(out.get("video_encoder"), dict):
        out["video_encoder"] = {**asdict(TABLE2), **out["video_encoder"]}
    return out
