"""The MLflow logger of ``vdgns.fit``: Lightning's, made safe to resume.

A run killed at step K and resumed from its last checkpoint at step S < K replays steps S+1..K.
Those metric points are already in the run, so :class:`ResumableMLFlowLogger` drops every point
whose step is not past the last step already stored for its key: the history of a resumed run
has each step once, nothing duplicated, nothing lost.
"""

from __future__ import annotations

from collections.abc import Mapping

from lightning.fabric.utilities.rank_zero import rank_zero_only
from lightning.pytorch.loggers import MLFlowLogger


class ResumableMLFlowLogger(MLFlowLogger):
    """``MLFlowLogger`` that, continuing an existing run, skips metric points it already has."""

    def __init__(self, *args, resume: bool = False, **kwargs) -> None:
        super().__init__(*args, **kwargs)
        self._resume = resume
        self._last_step: dict[str, int] | None = None

    def _stored_steps(self) -> dict[str, int]:
        if self._last_step is None:
            self._last_step = {}
            if self._resume:
                client, run_id = self.experiment, self.run_id
                for key in client.get_run(run_id).data.metrics:
                    history = client.get_metric_history(run_id, key)
                    self._last_step[key] = max((m.step for m in history), default=-1)
        return self._last_step

    @rank_zero_only
    def log_metrics(self, metrics: Mapping[str, float], step: int | None = None) -> None:
        stored = self._stored_steps()
        s = step or 0
        fresh = {k: v for k, v in metrics.items() if s > stored.get(self._prefixed(k), -1)}
        if fresh:
            super().log_metrics(fresh, step)

    def _prefixed(self, key: str) -> str:
        return f"{self._prefix}{self.LOGGER_JOIN_CHAR}{key}" if self._prefix else key
