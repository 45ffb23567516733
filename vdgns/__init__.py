"""vdgns: Video-Driven Graph Network-based Simulators (Szewczyk, Louppe, Sabatelli 2024).

The package by role: :mod:`vdgns.data` (files, samples, features), :mod:`vdgns.models` (the
networks, the LightningModules, rollouts), :mod:`vdgns.evaluation` (the paper's studies, metrics,
figures, callbacks), :mod:`vdgns.tracking` (MLflow, checkpoints, code version); the modules at
the top are the commands (``python -m vdgns.fit``, ``evaluate``, ``compare``, ``simulate``,
``probe``, ``resting``).

Importing the package is cheap; torch and Lightning are imported by the submodules that need them.
"""

from __future__ import annotations

import importlib
import importlib.abc
import importlib.util
import sys
import warnings

__version__ = "0.1.0"

#: Modules of the earlier flat layout and where they live now. Their old names still import
#: (with a DeprecationWarning), so models that MLflow pickled, checkpoints and run configs
#: (``class_path: vdgns.callbacks.Rollout``) made before the move keep loading.
MOVED = {
    "vdgns.schema": "vdgns.data.schema",
    "vdgns.appearance": "vdgns.data.appearance",
    "vdgns.features": "vdgns.data.features",
    "vdgns.neighbors": "vdgns.data.neighbors",
    "vdgns.stats": "vdgns.data.statistics",
    "vdgns.modules": "vdgns.models.simulator",
    "vdgns.rollout": "vdgns.models.rollout",
    "vdgns.metrics": "vdgns.evaluation.metrics",
    "vdgns.plots": "vdgns.evaluation.plots",
    "vdgns.callbacks": "vdgns.evaluation.callbacks",
    "vdgns.logger": "vdgns.tracking.logger",
    "vdgns.checkpoint": "vdgns.tracking.checkpoint",
    "vdgns.version": "vdgns.tracking.version",
}


class _MovedModules(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Imports an old module name as the module it moved to (the same module object)."""

    def find_spec(self, name, path=None, target=None):
        return importlib.util.spec_from_loader(name, self) if name in MOVED else None

    def create_module(self, spec):
        warnings.warn(
            f"{spec.name} moved to {MOVED[spec.name]}; import it from there",
            DeprecationWarning,
            stacklevel=2,
        )
        return importlib.import_module(MOVED[spec.name])

    def exec_module(self, module) -> None:
        pass


if not any(isinstance(f, _MovedModules) for f in sys.meta_path):
    sys.meta_path.append(_MovedModules())
