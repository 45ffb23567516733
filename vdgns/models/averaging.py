"""An exponential moving average of the weights while training (``python -m vdgns.fit
--ema_decay 0.999``).

With a constant learning rate the weights that training ends on are one point of a noisy walk;
the average of the last ~1 / (1 - decay) steps' weights is a steadier estimate of the same fit
(Polyak averaging), so that validation and checkpoint choice compare fits rather than steps of
the walk. The network and its inputs are unchanged.
"""

from __future__ import annotations

from typing import Any

from lightning.pytorch.callbacks import EMAWeightAveraging
from lightning.pytorch.trainer.states import TrainerFn

from vdgns.errors import UsageError


class WeightEMA(EMAWeightAveraging):
    """Lightning's EMA callback as ``vdgns.fit`` uses it.

    Validation (so ``val/*`` and the best checkpoint), the weights at the end of fit and so
    ``trainer.test``, ``vdgns.evaluate`` and the run's logged model are the averaged weights.
    Every checkpoint holds the averaged weights as its ``state_dict`` and the current ones under
    ``current_model_state``, which ``--resume`` continues from. Buffers (the normalisation
    statistics, the material weights) are copied, not averaged.

    ``vdgns.fit`` puts it after the checkpoint writers, so that the last checkpoint of a fit is
    written before the average replaces the current weights; a checkpoint written at the end of
    a step, before this callback has seen that step, first takes the step into the average.

    Lightning's callback also restores the current weights when a checkpoint is loaded for
    ``trainer.test`` after fit, which would test the un-averaged weights; here a checkpoint
    loaded outside fit keeps its averaged ``state_dict``.

    A module may ask for some of its parts to be held at their average from some training step
    on (``parts_held_at_average()``, e.g. a VDGNS whose video encoder is held from that step):
    before each such step their parameters are copied from the average, and after it the
    average is set back to them, so that neither moves, not even by the rounding of the update.
    """

    def __init__(self, decay: float = 0.999):
        if not 0.0 < decay < 1.0:
            raise UsageError(f"--ema_decay {decay} must lie in (0, 1), e.g. 0.999")
        super().__init__(decay=decay, use_buffers=False)
        self.decay = decay
        self._held: tuple[str, ...] = ()  # the parts held at their average in this step

    def _held_pairs(self, pl_module, names: tuple[str, ...]):
        """(average, current) parameter pairs of the named parts of ``pl_module``."""
        for name in names:
            average = getattr(self._average_model.module, name)
            yield from zip(average.parameters(), getattr(pl_module, name).parameters())

    def on_train_batch_start(self, trainer, pl_module, batch, batch_idx: int) -> None:
        held = getattr(pl_module, "parts_held_at_average", None)
        self._held = held() if held is not None and self._average_model is not None else ()
        for mean, current in self._held_pairs(pl_module, self._held):
            current.data.copy_(mean.data)

    def _keep_held(self, pl_module) -> None:
        # decay * w + (1 - decay) * w rounds away from w: put the held parts back exactly
        for mean, current in self._held_pairs(pl_module, self._held):
            mean.data.copy_(current.data)

    def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx: int) -> None:
        super().on_train_batch_end(trainer, pl_module, outputs, batch, batch_idx)
        self._keep_held(pl_module)

    def on_save_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        step = trainer.global_step
        pending = step > self._latest_update_step and self.should_update(step_idx=step - 1)
        if self._average_model is not None and pending and not trainer.validating:
            self._average_model.update_parameters(pl_module)
            self._keep_held(pl_module)
            self._latest_update_step = step
            state = checkpoint.get("callbacks", {}).get(self.state_key)
            if state is not None:
                state.update(self.state_dict())
        super().on_save_checkpoint(trainer, pl_module, checkpoint)

    def on_load_checkpoint(self, trainer, pl_module, checkpoint: dict[str, Any]) -> None:
        if trainer.state.fn == TrainerFn.FITTING:
            super().on_load_checkpoint(trainer, pl_module, checkpoint)
