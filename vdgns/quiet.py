"""Third-party messages that tell a user of vdgns nothing, each silenced where it is raised.

Every context manager drops one known message, matched by its text, around the call that
raises it; every other warning and log line (Lightning's advice on ``num_workers``, a missing
monitored metric, ...) goes through as before.
"""

from __future__ import annotations

import logging
import warnings
from collections.abc import Iterator
from contextlib import contextmanager


class _DropMessage(logging.Filter):
    """Drops the records of one logger whose message starts with ``prefix``."""

    def __init__(self, prefix: str) -> None:
        super().__init__()
        self.prefix = prefix

    def filter(self, record: logging.LogRecord) -> bool:
        return not record.getMessage().startswith(self.prefix)


@contextmanager
def _without_log(logger: logging.Logger, prefix: str) -> Iterator[None]:
    drop = _DropMessage(prefix)
    logger.addFilter(drop)
    try:
        yield
    finally:
        logger.removeFilter(drop)


@contextmanager
def no_litlogger_tip() -> Iterator[None]:
    """Around building a ``Trainer``: Lightning's advertisement for its cloud logger
    ("Tip: ... try installing litlogger"), logged by every Trainer without a LitLogger."""
    from lightning.fabric.utilities.rank_zero import rank_zero_module

    with _without_log(rank_zero_module.log, "💡 Tip: For seamless cloud logging"):
        yield


@contextmanager
def no_leafspec_warning() -> Iterator[None]:
    """Around ``trainer.fit`` / ``trainer.test``: torch's FutureWarning that ``LeafSpec`` is
    deprecated, raised by Lightning's own data loader code (``lightning.pytorch.utilities.
    _pytree``) once per stage; nothing in vdgns uses ``LeafSpec``."""
    with warnings.catch_warnings():
        warnings.filterwarnings(
            "ignore",
            message=r"`isinstance\(treespec, LeafSpec\)` is deprecated",
            category=FutureWarning,
            module=r"lightning\.pytorch\.utilities\._pytree",
        )
        yield


@contextmanager
def no_pickle_warning() -> Iterator[None]:
    """Around ``mlflow.pytorch.log_model(..., serialization_format="pickle")``: MLflow's warning
    that a pickled model runs code when it is loaded. vdgns pickles its models on purpose (a
    run's model loads by run id with the classes of this package) and loads only its own."""
    with _without_log(logging.getLogger("mlflow.pytorch"), "Saving pytorch model by Pickle"):
        yield
